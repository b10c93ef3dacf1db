"""The sliders of one bundle without any GUI: values -> coefficients -> vertices.

:class:`SliderSession` sets descriptor values or raw coefficients (the two stay in sync: a raw
change refits the descriptor values through the mapper), resets, randomises, fits a photo, takes
a pose and saves the mesh with its parameters. The web app (:mod:`semantify.apps.sliders`) holds
one per bundle; tests and scripts drive it directly.

Two more things follow every change of the values:

- what the model can reach: ``reach`` (per slider, the part of its range the others leave
  reachable, :meth:`~semantify.mapping.bundle.Bundle.reachable`) and ``notice`` (one line when
  a value asked for is outside it). The body is then made at the nearest reachable value
  (``body_values``), so the figure shown is always one the model makes; the slider keeps the
  value asked for.
- the exact body: the mapper's body comes at once; :meth:`SliderSession.make_exact` (the app
  runs it in the background) replaces it by the body :meth:`~semantify.mapping.bundle.Bundle.solve`
  finds, which *measures* the values, where the bundle's scorer measures meshes (``measure``).

What the page writes is plain functions too, for the sliders app and the static page alike:
values and ranges in the unit's precision (:func:`format_value`, :func:`range_text`), the
introduction that says what the bundle's sliders are (:func:`intro_text`), and the translation
that stands the body on the ground plane (:func:`ground_offset`).
"""

from __future__ import annotations

import datetime
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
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


@dataclass(frozen=True)
class ExactBody:
    """What :meth:`SliderSession.solve_exact` found for the values of one state of a session."""

    generation: int  # the session's state it was solved for
    values: dict[str, float]  # the values asked (the session's ``body_values``)
    coefficients: np.ndarray
    measured: dict[str, float]  # what its mesh measures


# --------------------------------------------------------------------------------------------
# What the page writes (plain functions: the sliders app and the static page both use them)
# --------------------------------------------------------------------------------------------
#: decimals for values of these units, whatever the range: lengths to the centimetre
UNIT_DECIMALS = {"m": 2}
#: significant digits of a slider range's span that its values are written with (units not
#: in ``UNIT_DECIMALS``: ratios, indices, areas, volumes, unitless scores)
SPAN_DIGITS = 3


def pretty_unit(unit: str) -> str:
    """``"m^3"`` -> ``"m³"``."""
    return unit.replace("^2", "\u00b2").replace("^3", "\u00b3")


def value_decimals(unit: str | None, span: float) -> int:
    """How many decimals a value of ``unit`` on a range ``span`` wide is written with: metres to
    the centimetre (``UNIT_DECIMALS``); anything else to :data:`SPAN_DIGITS` significant digits of
    the span (a build index on 0.005 .. 0.018: four decimals; a score on 15 .. 30: one)."""
    if unit in UNIT_DECIMALS:
        return UNIT_DECIMALS[unit]
    span = abs(float(span))
    if not math.isfinite(span) or span <= 0:
        return SPAN_DIGITS
    return max(0, SPAN_DIGITS - 1 - math.floor(math.log10(span)))


def format_value(value: float, unit: str | None = None, span: float | None = None) -> str:
    """``0.73 m``: a value with the unit's precision (:func:`value_decimals`; ``span``: the width of
    its slider's range, else the value's own size) and the unit as the labels write it."""
    decimals = value_decimals(unit, abs(float(value)) if span is None else span)
    text = f"{float(value):.{decimals}f}"
    if text.lstrip("-").strip("0.") == "":  # no "-0.00"
        text = text.lstrip("-")
    return f"{text} {pretty_unit(unit)}" if unit else text


def range_text(lo: float, hi: float, unit: str | None = None, span: float | None = None) -> str:
    """``0.73 m .. 2.09 m``: a range's ends, to the precision of its unit and span (``span``: of
    the slider's whole range, for a part of it)."""
    span = float(hi) - float(lo) if span is None else span
    return f"{format_value(lo, unit, span)} .. {format_value(hi, unit, span)}"


def intro_text(bundle: Bundle) -> str:
    """What the bundle's sliders are, in one sentence, from what its scores are (never its
    scorer's name): descriptors with units are measurements of the body (the ``measure`` scorer's
    metres, m³, ratios), unitless ones are words (CLIP's, scored on pictures of the shape when the
    scorer reads images)."""
    units = dict(getattr(bundle, "units", {}) or {})
    measured = [d for d in bundle.descriptors if units.get(d)]
    if measured:
        listed = ", ".join(f"{d} as a ratio" if units[d] == "ratio" else f"{d} in {pretty_unit(units[d])}"
                           for d in measured[:3])
        more = ", ..." if len(measured) > 3 else ""
        words = len(measured) < len(bundle.descriptors)
        return (f"{'the sliders with a unit are' if words else 'each slider is'} a measurement of the body in "
                f"its unit ({listed}{more}): set it to ask for a body that measures that"
                + ("; the others are words" if words else ""))
    seen = ", as the scorer sees it in pictures of the shape" if getattr(bundle, "needs_images", False) else ""
    return f"each slider is a word: move it to make the shape more or less so{seen}"


def ground_offset(vertices: np.ndarray, up_axis: Sequence[float]) -> np.ndarray:
    """``(3,)``: the translation that stands a mesh on the ground plane (height 0 along
    ``up_axis``): its lowest vertex along the model's up axis goes to 0, nothing else moves."""
    up = np.asarray(up_axis, np.float64)
    up = up / np.linalg.norm(up)
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    return -float((v @ up).min()) * up if len(v) else np.zeros(3)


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
    :param exact: show the body that measures the values (:meth:`make_exact`); ``None``: where the
        bundle's scorer measures meshes (reads no images), so solving is a few scorings of a mesh
    """

    def __init__(self, bundle: Bundle, pose: Any = None, seed: int = 0, name: str | None = None,
                 exact: bool | None = None):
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
        #: the values the body is made from: ``values`` with the first one out of reach (the one just
        #: moved is looked at first) moved to the nearest the others leave it; ``values`` when all are in reach
        self.body_values: dict[str, float] = dict(self.defaults)
        #: per slider, the ``(low, high)`` it can reach with the others at ``values``
        self.reach: dict[str, tuple[float, float]] = dict(self.ranges)
        #: one line when a value asked for is out of reach (as ``Bundle.unreachable`` says it), else None
        self.notice: str | None = None
        #: whether the body is corrected to measure the values; see :meth:`make_exact`
        self.exact = (not bundle.needs_images and bundle.scorer_reference is not None) if exact is None else bool(exact)
        #: why exact bodies were turned off (the bundle's scorer could not measure its descriptors)
        self.exact_error: str | None = None
        #: what the body shown measures, once it is the exact one (None: the mapper's body)
        self.measured: dict[str, float] | None = None
        #: counts the changes of the body asked for; an exact body found for an older one is dropped
        self.generation = 0
        self._from_values = True  # the body comes from the descriptor values (not raw coefficients)
        self._exact_ready = False  # the bundle's scorer is built and measures its descriptors
        self._scorer = None  # built on the first photo
        self._predict()

    # -- the fast path -------------------------------------------------------------------
    def _predict(self, first: str | None = None) -> None:
        """The mapper's body for ``values`` (moved into reach; ``first``: the value just asked)."""
        import torch

        self._follow_reach(first)
        with torch.inference_mode():
            for i, d in enumerate(self.descriptors):
                self._scores[0, i] = self.body_values[d]
            coefs = self.bundle.network(self._scores)
            self.coefficients = coefs[0].numpy().astype(np.float32, copy=True)
            self.vertices = self.model.vertices(pose=self.pose, **{self.space: coefs})[0].numpy()
        self.fit_error_mm = None
        self._changed_body(from_values=True)

    def _follow_reach(self, first: str | None = None, report: bool = True) -> None:
        """``reach``, ``notice`` and ``body_values`` for the current ``values``."""
        self.reach = self.bundle.reachable(self.values)
        asked = {d: self.values[d] for d in ([first] if first in self.values else []) + self.descriptors}
        lines = self.bundle.unreachable(asked) if report else []
        self.notice = lines[0] if lines else None
        self.body_values = self.bundle.nearest_reachable(self.values, first=first) if lines else dict(self.values)

    def _changed_body(self, from_values: bool) -> None:
        self.generation += 1
        self.measured = None
        self._from_values = from_values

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

    def value_text(self, name: str, value: float) -> str:
        """``1.51 m``: a value of the descriptor with its unit's precision over its slider range."""
        lo, hi = self.ranges[name]
        return format_value(value, self.units.get(name), hi - lo)

    def reach_text(self, name: str, lo: float, hi: float) -> str:
        """``0.73 m .. 2.09 m``: a part of the descriptor's range, to the precision of the whole."""
        return range_text(lo, hi, self.units.get(name), self.ranges[name][1] - self.ranges[name][0])

    def clamp(self, name: str, value: float) -> float:
        lo, hi = self.ranges[name]
        return float(min(max(finite(value, name), lo), hi))

    def set_value(self, name: str, value: float) -> np.ndarray:
        """Set one descriptor (clamped to its slider range); returns the new vertices (the
        mapper's body, at the nearest reachable value when this one is out of reach)."""
        self.check_name(name)
        self.values[name] = self.clamp(name, value)
        self._predict(first=name)
        return self.vertices

    def set_values(self, values: Mapping[str, float], moved: str | None = None) -> np.ndarray:
        """Set several descriptors; ``moved``: the one the user just moved (its value is the one
        kept, and reported, when the values cannot all be made together)."""
        for name in values:
            self.check_name(name)
        for name, value in values.items():
            self.values[name] = self.clamp(name, value)
        self._predict(first=moved)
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
        self._raw_changed(fit)
        return self.vertices

    def _raw_changed(self, fit: bool) -> None:
        """The body comes from raw coefficients: no request to report, nothing to solve."""
        self._vertices_from_coefficients()
        if fit:
            self.fit_values_to_mesh()
        self._follow_reach(report=False)
        self._changed_body(from_values=False)

    def set_coefficients(self, coefficients: Sequence[float], fit: bool = True) -> np.ndarray:
        c = np.asarray([finite(v, "a coefficient") for v in np.asarray(coefficients, np.float64).reshape(-1)], np.float32)
        if c.shape[0] != len(self.coefficient_names):
            raise InputError(f"{len(c)} coefficients given; the {self.space!r} space has {len(self.coefficient_names)}")
        low, high = np.array(self.raw_ranges, np.float32).T
        self.coefficients = np.clip(c, low, high).astype(np.float32)
        self._raw_changed(fit)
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

    # -- the exact body ------------------------------------------------------------------
    def exact_request(self) -> tuple[int, dict[str, float]] | None:
        """``(generation, values)`` to solve for, or None when there is nothing to do: the body
        shown is exact already, it came from raw coefficients, or exact bodies are off."""
        if not self.exact or not self._from_values or self.measured is not None:
            return None
        return self.generation, dict(self.body_values)

    def solve_exact(self, request: tuple[int, dict[str, float]],
                    stop: Callable[[], bool] | None = None) -> ExactBody | None:
        """The body that measures ``request``'s values (:meth:`~semantify.mapping.bundle.Bundle.solve`,
        as ``export --exact``); changes nothing here. A scorer that cannot measure the bundle's
        descriptors turns exact bodies off (``exact_error`` says why) and gives None."""
        generation, values = request
        if not self.prepare_exact():
            return None
        try:
            coefficients, measured = self.bundle.solve(values, stop=stop)
        except Exception as exc:  # noqa: BLE001 - the mapper's body stays; the page says why
            self._exact_failed(exc)
            return None
        return ExactBody(generation, values, np.asarray(coefficients, np.float32).copy(), measured)

    def prepare_exact(self) -> bool:
        """Build the bundle's scorer and score the body once (seconds, the first time; the app
        does it outside the bundle's lock); False, and exact bodies off, where that fails (a
        scorer that has no measure of one of the bundle's descriptors)."""
        if not self.exact:
            return False
        if not self._exact_ready:
            try:
                self.bundle.rescore(self.coefficients.copy()[None])
            except Exception as exc:  # noqa: BLE001 - the mapper's body stays; the page says why
                self._exact_failed(exc)
                return False
            self._exact_ready = True
        return True

    def _exact_failed(self, exc: Exception) -> None:
        from semantify.errors import SemantifyError

        self.exact = False
        self.exact_error = str(exc) if isinstance(exc, SemantifyError) else f"{type(exc).__name__}: {exc}"

    def show_exact(self, found: ExactBody | None) -> bool:
        """Show ``found`` when it was solved for the body asked now (no change since); else False."""
        if found is None or found.generation != self.generation or not self._from_values:
            return False
        self.coefficients = found.coefficients.copy()
        self._vertices_from_coefficients()
        self.measured = dict(found.measured)
        return True

    def make_exact(self, stop: Callable[[], bool] | None = None) -> bool:
        """Replace the mapper's body by the one that measures the values (where ``exact``);
        True when the body shown changed. The app does this in the background after each move."""
        request = self.exact_request()
        return request is not None and self.show_exact(self.solve_exact(request, stop=stop))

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

        extra: dict[str, Any] = {}
        if self.body_values != self.values:  # out of reach: the body was made at the nearest values
            extra["requested"] = {d: float(self.values[d]) for d in self.descriptors}
        if self.measured is not None:
            extra["measured"] = {d: float(self.measured[d]) for d in self.descriptors}
        return parameters_document(self.bundle, self.body_values, self.coefficients, pose=self.pose, extra=extra)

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
