"""The plugin manager: built-ins by module name, then ``semantify`` entry points.

A plugin that fails to import (or whose hook raises) is recorded with its error and the rest
keep working; ``SEMANTIFY_STRICT_PLUGINS=1`` re-raises instead. Duplicate names always fail,
naming both plugins. Hooks with no specification (misspelt names) are caught per plugin.
"""

from __future__ import annotations

import difflib
import importlib
import importlib.metadata
import os
import pkgutil
import traceback
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import pluggy

import semantify.hookspecs as hookspecs
from semantify.errors import DuplicateNameError, InputError, PluginLoadError
from semantify.registry import Registry
from semantify.version import DISTRIBUTION, __version__

ENTRY_POINT_GROUP = "semantify"
KINDS = {
    "model": "register_models",
    "renderer": "register_renderers",
    "scorer": "register_scorers",
    "descriptor_set": "register_descriptor_sets",
}


def builtin_plugin_modules() -> list[str]:
    """Module names of the built-in plugins (every module in ``semantify.default_plugins``)."""
    import semantify.default_plugins as package

    return sorted(
        f"{package.__name__}.{info.name}"
        for info in pkgutil.iter_modules(package.__path__)
        if not info.name.startswith("_") and not info.ispkg
    )


@dataclass
class PluginInfo:
    """What ``semantify plugins`` shows for one plugin."""

    name: str
    module: str
    distribution: str
    version: str
    builtin: bool
    error: str | None = None

    @property
    def status(self) -> str:
        return "ok" if self.error is None else "error"


def strict() -> bool:
    return os.environ.get("SEMANTIFY_STRICT_PLUGINS", "").strip().lower() in {"1", "true", "yes"}


class Plugins:
    """A pluggy manager plus the registries its plugins fill, built on first use."""

    def __init__(self, load_entry_points: bool = True, load_builtins: bool = True):
        self.pm = pluggy.PluginManager(ENTRY_POINT_GROUP)
        self.pm.add_hookspecs(hookspecs)
        self.info: dict[str, PluginInfo] = {}
        self._registries: dict[str, Registry] | None = None
        if load_builtins:
            for module_name in builtin_plugin_modules():
                self._load_module(module_name, module_name, DISTRIBUTION, __version__, True)
        if load_entry_points:
            self._load_entry_points()

    # -- loading -------------------------------------------------------------------------
    def _record_error(self, name: str, exc: BaseException) -> None:
        if strict():
            if isinstance(exc, PluginLoadError):
                raise exc
            raise PluginLoadError(f"plugin {name!r} failed: {exc}") from exc
        self.info[name].error = "".join(traceback.format_exception_only(type(exc), exc)).strip()

    def _load_module(self, name, module_name, distribution, version, builtin) -> None:
        self.info[name] = PluginInfo(name, module_name, distribution, version, builtin)
        try:
            module = importlib.import_module(module_name)
        except Exception as exc:  # noqa: BLE001 - a broken plugin must not break the CLI
            self._record_error(name, exc)
            return
        self.register(module, name, _info=self.info[name])

    def _load_entry_points(self) -> None:
        for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
            if ep.name in self.info or self.pm.is_blocked(ep.name):
                continue
            dist = getattr(ep, "dist", None)
            distribution = dist.metadata["Name"] if dist is not None else "?"
            version = dist.version if dist is not None else "?"
            self.info[ep.name] = PluginInfo(ep.name, ep.value, distribution, version, False)
            try:
                module = ep.load()
            except Exception as exc:  # noqa: BLE001
                self._record_error(ep.name, exc)
                continue
            self.register(module, ep.name, _info=self.info[ep.name])

    def register(self, plugin: Any, name: str, _info: PluginInfo | None = None) -> None:
        """Register a plugin object (a module or any object with hookimpls) under ``name``."""
        if _info is None:
            module = getattr(plugin, "__name__", type(plugin).__name__)
            _info = PluginInfo(name, module, "(registered at run time)", "", False)
        self.info[name] = _info
        self._registries = None
        try:
            self.pm.register(plugin, name)
        except Exception as exc:  # noqa: BLE001 - e.g. a hookimpl with unknown arguments
            self._record_error(name, exc)
            return
        unknown = [h.name for h in self.pm.get_hookcallers(plugin) or [] if h.spec is None]
        if unknown:
            self.pm.unregister(plugin)
            specs = list(KINDS.values()) + ["register_commands"]
            parts = []
            for hook in unknown:
                close = difflib.get_close_matches(hook, specs, n=1)
                parts.append(f"{hook!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
            self._record_error(
                name, PluginLoadError(f"plugin {name!r} defines unknown hook {', '.join(parts)}")
            )

    def unregister(self, name: str) -> None:
        """Remove a plugin registered under ``name`` (tests use this to clean up)."""
        plugin = self.pm.get_plugin(name)
        if plugin is not None:
            self.pm.unregister(plugin)
        self.info.pop(name, None)
        self._registries = None

    # -- registries ----------------------------------------------------------------------
    def registries(self) -> dict[str, Registry]:
        if self._registries is None:
            self._registries = self._build_registries()
        return self._registries

    def _build_registries(self) -> dict[str, Registry]:
        registries = {kind: Registry(kind.replace("_", " ")) for kind in KINDS}
        for kind, hook_name in KINDS.items():
            caller = getattr(self.pm.hook, hook_name)
            for impl in caller.get_hookimpls():  # registration order
                name = impl.plugin_name
                registry = registries[kind]

                def register(entry_name, factory, summary="", _reg=registry, _p=name, **extra):
                    _reg.add(entry_name, factory, _p, summary, **extra)

                try:
                    _call(impl, register=register)
                except DuplicateNameError:
                    raise
                except Exception as exc:  # noqa: BLE001
                    if name in self.info:
                        self._record_error(name, exc)
                    else:
                        raise
        failed = [i for i in self.info.values() if i.error is not None]
        if failed:
            parts = [f"plugin {i.name!r} failed to load ({i.error.splitlines()[-1][:120]})" for i in failed[:3]]
            note = "; ".join(parts) + (f" and {len(failed) - 3} more" if len(failed) > 3 else "")
            for reg in registries.values():
                reg.broken_plugins = note + " (see `semantify plugins`)"
        return registries

    def registry(self, kind: str) -> Registry:
        return self.registries()[kind]

    def register_commands(self, app: Any) -> None:
        for impl in self.pm.hook.register_commands.get_hookimpls():
            try:
                _call(impl, app=app)
            except Exception as exc:  # noqa: BLE001
                self._record_error(impl.plugin_name, exc)


def _call(impl: Any, **kwargs: Any) -> Any:
    """Call one hook implementation with the arguments it asks for (it may take fewer)."""
    return impl.function(**{name: kwargs[name] for name in impl.argnames if name in kwargs})


_plugins: Plugins | None = None


def get_plugins() -> Plugins:
    """The process-wide plugin manager, loaded on first use."""
    global _plugins
    if _plugins is None:
        _plugins = Plugins()
    return _plugins


def reset_plugins(plugins: Plugins | None = None) -> Plugins | None:
    """Replace the process-wide manager (``None``: reload on next use); returns the old one."""
    global _plugins
    old, _plugins = _plugins, plugins
    return old


def registry(kind: str) -> Registry:
    return get_plugins().registry(kind)


def accepted_options(kind: str, name: str) -> list[str] | None:
    """The constructor options the ``kind`` registered as ``name`` takes: what its plugin
    registered (``register(name, factory, options=(...))``), else the named parameters of the
    factory's signature (a class's ``__init__``); ``None`` when that cannot be told (a factory
    that takes only ``**options``)."""
    params = _parameters(kind, name)
    return None if params is None else list(params)


def _parameters(kind: str, name: str) -> dict[str, Any] | None:
    from semantify.registry import parameters

    return parameters(registry(kind).entry(name))


def coerce_options(kind: str, name: str, raw: Mapping[str, str], option: str = "--model-option") -> dict[str, Any]:
    """Constructor options given as text (``{"num_betas": "20"}``) converted to the types the
    factory's parameters are annotated with, or of their defaults (``int``, ``float``, ``bool``,
    ``str``; ``none`` for an optional one). An option the factory does not take is an
    :class:`InputError` listing those it takes; when they cannot be told, the text is passed on."""
    params = _parameters(kind, name)
    if params is None:
        return dict(raw)
    takes = [p for p in params if p != "model_path"]
    out: dict[str, Any] = {}
    for key, text in raw.items():
        if key not in params or key == "model_path":
            hint = "; give files with --model-path" if key == "model_path" else ""
            raise InputError(
                f"{option} {key}: {kind} {name!r} has no option {key!r}; its options: {', '.join(takes) or 'none'}{hint}"
            )
        out[key] = _coerce(text, params[key], f"{option} {key}={text}")
    return out


def _option_type(param: Any) -> tuple[type | None, bool]:
    """``(bool/int/float/str, optional)`` a constructor parameter is annotated with or defaults
    to; the type is None when neither tells."""
    import inspect
    import types
    import typing

    if param is None:
        return None, False
    ann, default = param.annotation, param.default
    if isinstance(ann, str):  # not evaluable: read the names in it
        names = [a.strip() for a in ann.split("|")]
        lookup = {"int": int, "float": float, "bool": bool, "str": str}
        return next((lookup[n] for n in names if n in lookup), None), "None" in names
    if ann is not inspect.Parameter.empty:
        args = typing.get_args(ann) if isinstance(ann, types.UnionType) or typing.get_origin(ann) is typing.Union else ()
        choices = [a for a in args if a is not type(None)] or [ann]
        return next((a for a in choices if a in (bool, int, float, str)), None), type(None) in args
    if default is not inspect.Parameter.empty and default is not None:
        return (type(default) if type(default) in (bool, int, float, str) else None), False
    return None, default is None


def _coerce(text: str, param: Any, where: str) -> Any:
    target, optional = _option_type(param)
    target = target or str
    value = str(text).strip()
    if optional and value.lower() in ("none", "null"):
        return None
    if target is bool:
        lowered = value.lower()
        if lowered in ("1", "true", "yes", "on"):
            return True
        if lowered in ("0", "false", "no", "off"):
            return False
        raise InputError(f"{where}: give true or false")
    if target in (int, float):
        try:
            return target(value)
        except ValueError:
            kind = "a whole number" if target is int else "a number"
            raise InputError(f"{where}: give {kind}") from None
    return value


def rebuild(kind: str, reference: Mapping[str, Any], /, *, model: Any = None, **overrides: Any) -> Any:
    """Build a part again from the ``{"name", "options"}`` reference a dataset or bundle stores
    (``model.reference()``, ``renderer.reference()``, ``scorer.reference()``).

    ``overrides`` replace stored options (``None`` values are ignored, e.g. no ``model_path``);
    for a scorer, ``model`` (a model, or a function that builds it, called only when needed) is
    given to a scorer that overrides :meth:`~semantify.interfaces.Scorer.bind`.
    """
    stored = dict(reference.get("options") or {})
    check_stored_options(kind, str(reference["name"]), stored)
    options = {**stored, **{k: v for k, v in overrides.items() if v is not None}}
    part = build(kind, str(reference["name"]), **options)
    if model is not None and _binds(part):
        part.bind(model() if callable(model) else model)
    return part


def check_stored_options(kind: str, name: str, options: Mapping[str, Any]) -> None:
    """Options read from a file (a manifest, a bundle) must have the types the constructor's
    parameters say (``rings: "abc"`` is an :class:`InputError` naming it, not a traceback)."""
    if name not in registry(kind):
        return  # the unknown name is reported, with the alternatives, when it is built
    params = _parameters(kind, name) or {}
    for key, value in options.items():
        target, optional = _option_type(params.get(key))
        if target is None or (value is None and optional):
            continue
        ok = isinstance(value, bool) if target is bool else (
            isinstance(value, (int, float)) and not isinstance(value, bool) and (target is float or float(value).is_integer())
            if target in (int, float) else isinstance(value, str))
        if not ok:
            what = {bool: "true or false", int: "a whole number", float: "a number", str: "text"}[target]
            raise InputError(f"the stored {kind} {name!r} has option {key}={value!r}, which must be {what}; "
                             "the file that records it is damaged")


def _binds(part: Any) -> bool:
    from semantify.interfaces import Scorer

    bind = getattr(type(part), "bind", None)
    return bind is not None and bind is not Scorer.bind


def build(kind: str, name: str, /, **options: Any) -> Any:
    """Build the ``kind`` (``"model"``, ``"renderer"``, ``"scorer"``...) registered as ``name``.

    What ``semantify.get_model`` and its siblings do, for library modules, which do not import
    the package's public API."""
    return registry(kind).create(name, **options)
