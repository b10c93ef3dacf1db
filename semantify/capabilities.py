"""What a scorer or renderer can do, as data: never inferred from its name.

A capability is a plain attribute of the object (``Scorer.needs_images``, ``Renderer.differentiable``)
or, when no object is at hand (reading files written earlier, listing plugins), an extra field
the plugin registered with it (``register("girth", make_girth_scorer, needs_images=False)``) or an
attribute of the class it registered. Datasets and bundles store the capabilities of the parts
that made them (``"capabilities"`` in the manifest and in ``mapper.json``); for files written
before they did, :func:`of_manifest` and :func:`of_bundle_meta` read them from what those files do
record.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

#: every capability a part may declare, with the value assumed when it declares nothing
DEFAULTS: dict[str, dict[str, bool]] = {
    "scorer": {"needs_images": True},
    "renderer": {"differentiable": False},
}


def of_object(kind: str, obj: Any) -> dict[str, bool]:
    """The capabilities of a built scorer or renderer (its attributes; defaults where it has none)."""
    return {key: bool(getattr(obj, key, default)) for key, default in DEFAULTS[kind].items()}


def of_registered(kind: str, name: str | None) -> dict[str, bool] | None:
    """The capabilities the plugin registered ``name`` with (extra fields of its registry entry,
    else attributes of its factory, e.g. a class); ``None`` when ``name`` is not registered."""
    if not name:
        return None
    from semantify.plugins import registry

    reg = registry(kind)
    if name not in reg:
        return None
    entry = reg.entry(name)
    out = {}
    for key, default in DEFAULTS[kind].items():
        value = entry.extra.get(key, getattr(entry.factory, key, default))
        out[key] = bool(value)
    return out


def complete(kind: str, values: Mapping[str, Any] | None) -> dict[str, bool]:
    """``values`` with every capability of ``kind`` present (defaults filled in)."""
    values = dict(values or {})
    return {key: bool(values.get(key, default)) for key, default in DEFAULTS[kind].items()}


def of_manifest(manifest: Mapping[str, Any]) -> dict[str, dict[str, bool] | None]:
    """The capabilities a dataset manifest records; for a manifest written before they were
    recorded, inferred from it: a dataset of an image-free scorer has no renderer (its
    ``renderer`` is null), else from what the plugins registered."""
    stored = manifest.get("capabilities")
    if isinstance(stored, Mapping):
        renderer = stored.get("renderer")
        return {"scorer": complete("scorer", stored.get("scorer")),
                "renderer": complete("renderer", renderer) if renderer is not None else None}
    return _inferred(manifest.get("scorer"), manifest.get("renderer"), "renderer" in manifest)


def of_bundle_meta(meta: Mapping[str, Any]) -> dict[str, dict[str, bool] | None]:
    """The capabilities a bundle's ``mapper.json`` records; for a bundle written before they were
    recorded, inferred from the dataset facts it keeps (as :func:`of_manifest`)."""
    stored = meta.get("capabilities")
    if isinstance(stored, Mapping):
        return of_manifest({"capabilities": stored})
    dataset = meta.get("dataset") if isinstance(meta.get("dataset"), Mapping) else {}
    return _inferred(meta.get("scorer"), dataset.get("renderer"), "renderer" in dataset)


def _inferred(scorer_ref: Any, renderer_ref: Any, renderer_known: bool) -> dict[str, dict[str, bool] | None]:
    scorer_name = scorer_ref.get("name") if isinstance(scorer_ref, Mapping) else None
    renderer_name = renderer_ref.get("name") if isinstance(renderer_ref, Mapping) else None
    scorer = of_registered("scorer", scorer_name) or complete("scorer", None)
    if renderer_known:  # datasets were rendered exactly when their scorer needed images
        scorer["needs_images"] = renderer_ref is not None
    renderer = None
    if renderer_ref is not None:
        renderer = of_registered("renderer", renderer_name) or complete("renderer", None)
    return {"scorer": scorer, "renderer": renderer}
