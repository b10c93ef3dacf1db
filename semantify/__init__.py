"""Semantify: a few meaningful, disentangled sliders for any 3D morphable model.

The public API is re-exported here; heavy modules load on first use.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from semantify.hookspecs import hookimpl
from semantify.version import __version__

__all__ = [
    "__version__",
    "hookimpl",
    "list_models",
    "get_model",
    "list_renderers",
    "get_renderer",
    "list_scorers",
    "get_scorer",
    "list_descriptor_sets",
    "get_descriptor_set",
    "load_bundle",
    "open_dataset",
]

if TYPE_CHECKING:  # pragma: no cover
    from semantify.interfaces import DescriptorSet, MorphableModel, Renderer, Scorer


def _registry(kind: str):
    from semantify.plugins import registry

    return registry(kind)


def list_models(pattern: str | None = None) -> list[str]:
    """Registered model names, optionally filtered by a glob (``"smpl*"``)."""
    return _registry("model").names(pattern)


def get_model(name: str, /, **options: Any) -> MorphableModel:
    """Build a model, e.g. ``get_model("smplx", model_path="~/models", gender="neutral")``."""
    return _registry("model").create(name, **options)


def list_renderers(pattern: str | None = None) -> list[str]:
    return _registry("renderer").names(pattern)


def get_renderer(name: str, /, **options: Any) -> Renderer:
    return _registry("renderer").create(name, **options)


def list_scorers(pattern: str | None = None) -> list[str]:
    return _registry("scorer").names(pattern)


def get_scorer(name: str, /, **options: Any) -> Scorer:
    return _registry("scorer").create(name, **options)


def list_descriptor_sets(pattern: str | None = None) -> list[str]:
    return _registry("descriptor_set").names(pattern)


def get_descriptor_set(name_or_path: str) -> DescriptorSet:
    """A preset by name (``"smpl-male"``) or a text/JSON file by path."""
    from semantify.selection.descriptors import get_descriptor_set as _get

    return _get(name_or_path)


def load_bundle(path: str, **options: Any):
    """Load a trained mapper bundle (see :mod:`semantify.mapping.bundle`)."""
    from semantify.mapping.bundle import load_bundle as _load

    return _load(path, **options)


def open_dataset(path: str):
    """Open a dataset folder written by ``semantify generate`` (see :mod:`semantify.data.dataset`)."""
    from semantify.data.dataset import open_dataset as _open

    return _open(path)
