"""Named registries of lazy factories (models, renderers, scorers, descriptor sets).

A registry maps a name to a factory (a class or any callable) together with the plugin that
registered it. Nothing is constructed until :meth:`Registry.create` is called, so a plugin can
register a model whose files are large without loading them.
"""

from __future__ import annotations

import difflib
import fnmatch
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

from semantify.errors import DuplicateNameError, InputError, UnknownNameError


@dataclass(frozen=True)
class Entry:
    """One registered name: its factory, the plugin that registered it, and a one-line summary."""

    kind: str
    name: str
    factory: Callable[..., Any]
    plugin: str
    summary: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


class Registry:
    """Names of one kind of thing (``kind`` is e.g. ``"model"``) mapped to :class:`Entry`."""

    def __init__(self, kind: str):
        self.kind = kind
        self._entries: dict[str, Entry] = {}
        #: set by the plugin manager: which plugins failed to load (they may have provided the name)
        self.broken_plugins = ""

    def add(
        self,
        name: str,
        factory: Callable[..., Any],
        plugin: str,
        summary: str = "",
        **extra: Any,
    ) -> Entry:
        """Register ``name``; a name already taken raises :class:`DuplicateNameError`."""
        if not isinstance(name, str) or not name.strip():
            raise ValueError(f"plugin {plugin!r} registered a {self.kind} with an empty name")
        if name in self._entries:
            other = self._entries[name].plugin
            raise DuplicateNameError(
                f"{self.kind} name {name!r} is registered by both plugin {other!r} and plugin "
                f"{plugin!r}; uninstall or block one of them"
            )
        if not summary:
            doc = getattr(factory, "__doc__", None) or ""
            summary = doc.strip().splitlines()[0] if doc.strip() else ""
        entry = Entry(self.kind, name, factory, plugin, summary, dict(extra))
        self._entries[name] = entry
        return entry

    def entry(self, name: str) -> Entry:
        """The entry for ``name``; an unknown name lists the registered ones."""
        try:
            return self._entries[name]
        except KeyError:
            raise UnknownNameError(self.unknown_message(name)) from None

    def unknown_message(self, name: str) -> str:
        names = self.names()
        by_plugin = [e.name for e in self if e.plugin == name or e.plugin.rsplit(".", 1)[-1] == name]
        if by_plugin:  # a plugin's name given where one of its models' is wanted
            hint = f" (it is a plugin; its {self.kind}s: {', '.join(by_plugin)}: did you mean {by_plugin[0]!r}?)"
        else:
            close = difflib.get_close_matches(name, names, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
        available = ", ".join(names) if names else "none"
        broken = f"; {self.broken_plugins}" if self.broken_plugins else ""
        return f"unknown {self.kind} {name!r}{hint}; available: {available}{broken}"

    def create(self, name: str, /, **options: Any) -> Any:
        """Call the factory registered as ``name`` with ``options``; an option the factory does
        not take is an :class:`InputError` listing those it takes (``--gender`` for the toy)."""
        entry = self.entry(name)
        check_options(self.kind, name, entry.factory, options, entry)
        return entry.factory(**options)

    def names(self, pattern: str | None = None) -> list[str]:
        """Sorted names, optionally filtered by a glob such as ``"smpl*"``."""
        names = sorted(self._entries)
        if pattern:
            names = [n for n in names if fnmatch.fnmatchcase(n, pattern)]
        return names

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self) -> Iterator[Entry]:
        return iter(self._entries[n] for n in self.names())

    def __len__(self) -> int:
        return len(self._entries)


def parameters(entry: Entry) -> dict[str, Any] | None:
    """The constructor options ``entry``'s factory takes (``{name: inspect.Parameter or None}``):
    what its plugin registered (``register(name, factory, options=(...))``), else the named
    parameters of its signature; ``None`` when that cannot be told."""
    import inspect

    if "options" in entry.extra:
        return {str(o): None for o in entry.extra["options"]}
    for eval_str in (True, False):  # annotations as types when they can be evaluated, else as text
        try:
            params = inspect.signature(entry.factory, eval_str=eval_str).parameters.values()
            break
        except (TypeError, ValueError, NameError, SyntaxError):
            continue
    else:
        return None
    named = {p.name: p for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    return named or None


def takes_any_option(factory: Callable[..., Any]) -> bool:
    """Whether ``factory`` has a ``**options`` parameter (it then rejects what it does not know itself)."""
    import inspect

    try:
        return any(p.kind is inspect.Parameter.VAR_KEYWORD for p in inspect.signature(factory).parameters.values())
    except (TypeError, ValueError):
        return True


def check_options(kind: str, name: str, factory: Callable[..., Any], options: dict[str, Any],
                  entry: Entry | None = None) -> None:
    """Raise :class:`InputError` for options the factory takes no parameter for."""
    entry = entry or Entry(kind, name, factory, "?")
    known = parameters(entry)
    if known is None or ("options" not in entry.extra and takes_any_option(factory)):
        return
    unknown = [k for k in options if k not in known]
    if unknown:
        flag = "--" + unknown[0].replace("_", "-")
        takes = ", ".join(k for k in known if k != "model_path") or "none"
        raise InputError(f"{kind} {name!r} has no option {unknown[0]!r} ({flag}); its options: {takes}")
