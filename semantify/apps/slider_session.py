"""The sliders of one bundle without any GUI: values -> coefficients -> vertices.

:class:`SliderSession` sets descriptor values or raw coefficients (the two stay in sync: a raw
change refits the descriptor values through the mapper), resets, randomises, fits a photo, takes
a pose and saves the mesh with its parameters. The web app (:mod:`semantify.apps.sliders`) holds
one per bundle; tests and scripts drive it directly.
"""

from __future__ import annotations

import datetime
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from semantify.errors import InputError

if TYPE_CHECKING:  # pragma: no cover
    from semantify.mapping.bundle import Bundle


def finite(value: Any, name: str) -> float:
    """``value`` as a finite float; NaN, infinity or text from a client is an :class:`InputError`."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name}: {value!r} is not a number") from None
    if not math.isfinite(number):
        raise InputError(f"{name}: {value!r} is not a finite number; slider values must be finite")
    return number
def bundle_title(bundle: Bundle) -> str:
    """What a bundle's panel is called: its model and scorer (``anny + measure``)."""
    model = (getattr(bundle, "model_reference", None) or {}).get("name") or "model"
    scorer = (getattr(bundle, "scorer_reference", None) or {}).get("name")
    return f"{model} + {scorer}" if scorer else str(model)


class SliderSession:
    """The sliders of one bundle: values -> coefficients -> vertices, with no GUI.

    :param bundle: a loaded :class:`~semantify.mapping.bundle.Bundle`
    :param pose: one of ``bundle.model.poses`` or ``None``
    :param seed: seeds the random button
    """

    def __init__(self, bundle: Bundle, pose: Any = None, seed: int = 0, name: str | None = None):
        import torch

        self.bundle = bundle
        self.name = name or Path(str(bundle.path)).name
        self.model = bundle.model
        self.space = bundle.space
        self.descriptors = list(bundle.descriptors)
        self.ranges = {d: tuple(map(float, bundle.ranges[d])) for d in self.descriptors}
        self.defaults = {d: float(bundle.defaults[d]) for d in self.descriptors}
        space = self.model.spaces[self.space]
        self.coefficient_names = space.coefficient_names()
        low, high = bundle.bounds if getattr(bundle, "bounds", None) is not None else space.coefficient_bounds()
        #: the raw sliders' ranges: the model's bounds, which the mapper never leaves either
        self.raw_ranges = [(float(a), float(b)) for a, b in zip(low, high, strict=True)]
        self.units: dict[str, str] = dict(getattr(bundle, "units", {}) or {})
        self.title = bundle_title(bundle)
        pool = getattr(bundle, "random_pool", None)
        self._pool = None if pool is None or not len(pool) else np.asarray(pool, np.float64)
        self.faces = np.asarray(self.model.faces)
        self._sampler = space.sampler
        self._rng = np.random.default_rng(seed)
        self._scores = torch.zeros(1, len(self.descriptors), dtype=torch.float32)
        self._coefs = torch.zeros(1, space.dim, dtype=torch.float32)
        self._check_pose(pose)
        self.pose = pose
        self.values: dict[str, float] = dict(self.defaults)
        self.coefficients = np.zeros(space.dim, np.float32)
        self.vertices = np.zeros((0, 3), np.float32)
        self.fit_error_mm: float | None = None  # of the descriptor values after a raw change
        self._scorer = None  # built on the first photo
        self._predict()

    # -- the fast path -------------------------------------------------------------------
    def _predict(self) -> None:
        import torch

        with torch.inference_mode():
            for i, d in enumerate(self.descriptors):
                self._scores[0, i] = self.values[d]
            coefs = self.bundle.network(self._scores)
            self.coefficients = coefs[0].numpy().astype(np.float32, copy=True)
            self.vertices = self.model.vertices(pose=self.pose, **{self.space: coefs})[0].numpy()
        self.fit_error_mm = None

    def _vertices_from_coefficients(self) -> None:
        import torch

        with torch.inference_mode():
            self._coefs[0] = torch.from_numpy(self.coefficients)
            self.vertices = self.model.vertices(pose=self.pose, **{self.space: self._coefs})[0].numpy()

    # -- descriptor values ---------------------------------------------------------------
    def check_name(self, name: str) -> None:
        if name not in self.ranges:
            raise InputError(
                f"the bundle has no descriptor {name!r}; its descriptors: " + ", ".join(repr(d) for d in self.descriptors)
            )

    def clamp(self, name: str, value: float) -> float:
        lo, hi = self.ranges[name]
        return float(min(max(finite(value, name), lo), hi))

    def set_value(self, name: str, value: float) -> np.ndarray:
        """Set one descriptor (clamped to its slider range); returns the new vertices."""
        self.check_name(name)
        self.values[name] = self.clamp(name, value)
        self._predict()
        return self.vertices

    def set_values(self, values: Mapping[str, float]) -> np.ndarray:
        for name in values:
            self.check_name(name)
        for name, value in values.items():
            self.values[name] = self.clamp(name, value)
        self._predict()
        return self.vertices

    def reset(self) -> np.ndarray:
        """Every descriptor back to its default."""
        self.values = dict(self.defaults)
        self._predict()
        return self.vertices

    def randomize(self) -> np.ndarray:
        """A plausible body: the scores of one of the real samples the bundle keeps (each
        descriptor uniform in its range, for bundles that keep none)."""
        if self._pool is not None:
            row = self._pool[int(self._rng.integers(0, len(self._pool)))]
            self.values = {d: self.clamp(d, float(row[i])) for i, d in enumerate(self.descriptors)}
        else:
            self.values = {d: float(self._rng.uniform(*self.ranges[d])) for d in self.descriptors}
        self._predict()
        return self.vertices

    # -- raw coefficients (the baseline mode) --------------------------------------------
    def coefficient_index(self, name: str | int) -> int:
        from semantify.apps.export import coefficient_index

        return coefficient_index(self.bundle, name)

    def set_raw(self, name: str | int, value: float, fit: bool = True) -> np.ndarray:
        """Set one raw coefficient (clamped to the model's bounds); the descriptor values follow
        (a short fit) when ``fit``."""
        index = self.coefficient_index(name)
        self.coefficients = self.coefficients.copy()
        lo, hi = self.raw_ranges[index]
        self.coefficients[index] = float(min(max(finite(value, self.coefficient_names[index]), lo), hi))
        self._vertices_from_coefficients()
        if fit:
            self.fit_values_to_mesh()
        return self.vertices

    def set_coefficients(self, coefficients: Sequence[float], fit: bool = True) -> np.ndarray:
        c = np.asarray([finite(v, "a coefficient") for v in np.asarray(coefficients, np.float64).reshape(-1)], np.float32)
        if c.shape[0] != len(self.coefficient_names):
            raise InputError(f"{len(c)} coefficients given; the {self.space!r} space has {len(self.coefficient_names)}")
        low, high = np.array(self.raw_ranges, np.float32).T
        self.coefficients = np.clip(c, low, high).astype(np.float32)
        self._vertices_from_coefficients()
        if fit:
            self.fit_values_to_mesh()
        return self.vertices

    def reset_raw(self) -> np.ndarray:
        """Every coefficient back to the model's neutral value (the descriptor values follow)."""
        return self.set_coefficients(self.model.spaces[self.space].neutral_array())

    def randomize_raw(self) -> np.ndarray:
        """Coefficients drawn by the model's sampler (as the dataset's were)."""
        index = int(self._rng.integers(0, 2**31 - 1))
        return self.set_coefficients(self._sampler.sample([index], seed=int(self._rng.integers(0, 2**31 - 1)))[0])

    def fit_values_to_mesh(self, steps: int = 100, lr: float = 0.1) -> float:
        """Descriptor values (within their ranges) whose mesh is closest to the current one,
        warm-started from the current values. Returns the remaining error in mm."""
        from semantify.evaluation.evaluate import fit_descriptors

        start = np.array([self.values[d] for d in self.descriptors], np.float32)
        result = fit_descriptors(self.bundle, self.vertices[None], pose=self.pose, start=start,
                                 steps=steps, lr=lr, patience=15)
        self.values = {d: self.clamp(d, float(v)) for d, v in zip(self.descriptors, result.parameters[0], strict=True)}
        self.fit_error_mm = float(result.error_mm[0])
        return self.fit_error_mm

    # -- pose, photo, saving -------------------------------------------------------------
    def _check_pose(self, pose: Any) -> None:
        if pose is not None and pose not in self.model.poses:
            have = ", ".join(self.model.poses) if self.model.poses else "none"
            raise InputError(f"model {self.model.name!r} has no pose {pose!r}; its poses: {have}")

    def set_pose(self, pose: Any) -> np.ndarray:
        """A named pose of the model (``None``: its rest pose); the shape stays."""
        self._check_pose(pose)
        self.pose = pose
        self._vertices_from_coefficients()
        return self.vertices

    def load_photo(
        self, image: str | Path | bytes | np.ndarray, scorer: Any = None, name: str | None = None
    ) -> dict[str, float]:
        """Start from a photo's zero-shot fit (CLIP bundles); returns the photo's raw scores.
        ``name`` labels file bytes in error messages."""
        from semantify.apps.image_to_shape import load_image
        from semantify.mapping.zero_shot import fit_images, image_scorer

        photo = image if isinstance(image, np.ndarray) else load_image(image, name=name)
        if scorer is None:  # built once (CLIP weights take seconds to load), kept for the next photo
            if self._scorer is None:
                self._scorer = image_scorer(self.bundle)
            scorer = self._scorer
        fit = fit_images(self.bundle, [photo], scorer=scorer)[0]
        self.set_values(fit.values)
        return fit.scores

    def parameters(self) -> dict[str, Any]:
        from semantify.apps.export import parameters_document

        return parameters_document(self.bundle, self.values, self.coefficients, pose=self.pose)

    def save(self, folder: str | Path, formats: Sequence[str] = ("glb",), stem: str | None = None) -> list[Path]:
        """Write the current mesh (one file per format) and its parameters JSON into ``folder``."""
        from semantify.apps.export import MESH_FORMATS, write_json, write_mesh

        folder = Path(folder).expanduser()
        for fmt in formats:
            if fmt not in MESH_FORMATS:
                raise InputError(f"cannot save as {fmt!r}; use one of {', '.join(MESH_FORMATS)}")
        if stem is None:
            stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
            stem = f"{self.name}-{stamp}"
            n = 1
            while any((folder / f"{stem}.{ext}").exists() for ext in (*formats, "json")):
                n += 1
                stem = f"{self.name}-{stamp}-{n}"
        written = [write_mesh(folder / f"{stem}.{fmt}", self.vertices, self.faces, self.model.vertex_colors,
                              model=self.model)
                   for fmt in formats]
        written.append(write_json(folder / f"{stem}.json", self.parameters()))
        return written
