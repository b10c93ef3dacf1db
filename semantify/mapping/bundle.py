"""The bundle on disk: a trained mapper plus what the apps need, in a folder::

    mapper.safetensors   weights + normalisation tensors (no pickle)
    mapper.json          format, descriptors, normalisation, slider ranges, defaults, model and
                         scorer references, capabilities, space, templates, training summary, versions
    selection.json       why each descriptor was kept or dropped (when selection ran)
    *.png                plots (correlation heatmap, clusters), when given

:func:`load_bundle` rebuilds everything without the dataset. See ``docs/selection.md``.
"""

from __future__ import annotations

import json
import math
import shutil
import warnings
from collections.abc import Callable, Mapping, Sequence
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from semantify.errors import BundleError, InputError
from semantify.io.atomic import atomic_dir
from semantify.io.folders import check_replaceable, folder_lock, recover, remove_stale_writes
from semantify.io.schema import jsonable
from semantify.mapping.mapper import Mapper, TrainResult, build_network
from semantify.nets import forward_rows

if TYPE_CHECKING:  # pragma: no cover
    import torch

    from semantify.interfaces import MorphableModel, Scorer

FORMAT = "semantify-bundle"
#: 2: the mapper's output is bounded (``bounds`` in mapper.json); 3: ``reachable`` (the bodies
#: the model can make, in score space, for :meth:`Bundle.reachable`); older bundles still load
FORMAT_VERSION = 3
#: a slider's reachable range is the span of the reachable points whose other sliders lie
#: within this share of their ranges of the values asked for
REACH_TOLERANCE = 0.03
#: ... or, where fewer points lie that close, of this many nearest points
REACH_MIN_POINTS = 5
#: :meth:`Bundle.solve` stops when every measured value is this close to the one asked (share of its range)
SOLVE_TOLERANCE = 0.002
#: ... or after this many corrections
SOLVE_ITERATIONS = 6
WEIGHTS_FILE = "mapper.safetensors"
META_FILE = "mapper.json"
SELECTION_FILE = "selection.json"
#: slider ranges are these percentiles of the dataset's scores; the default is the median
RANGE_PERCENTILES = (1.0, 99.0)


def score_ranges(
    scores: np.ndarray, descriptors: Sequence[str], percentiles: tuple[float, float] = RANGE_PERCENTILES
) -> tuple[dict[str, tuple[float, float]], dict[str, float]]:
    """Slider ranges (percentiles of each descriptor's scores) and defaults (medians)."""
    s = np.asarray(scores, np.float64)
    lo = np.percentile(s, percentiles[0], axis=0)
    hi = np.percentile(s, percentiles[1], axis=0)
    med = np.median(s, axis=0)
    ranges = {d: (float(lo[i]), float(hi[i])) for i, d in enumerate(descriptors)}
    defaults = {d: float(med[i]) for i, d in enumerate(descriptors)}
    return ranges, defaults


def save_bundle(
    path: str | Path,
    *,
    mapper: Mapper | TrainResult,
    descriptors: Sequence[str],
    scores: np.ndarray,
    model_reference: Mapping[str, Any],
    space: str,
    scorer_reference: Mapping[str, Any] | None,
    templates: Sequence[str] = (),
    selection: Mapping[str, Any] | None = None,
    extra: Mapping[str, Any] | None = None,
    plots: Mapping[str, str | Path] | None = None,
    overwrite: bool = False,
    ranges: Mapping[str, Sequence[float]] | None = None,
    random_pool: np.ndarray | None = None,
    units: Mapping[str, str] | None = None,
    reachable: np.ndarray | None = None,
) -> Path:
    """Write a bundle folder atomically (a temporary folder beside it, then a rename).

    :param scores: the ``(N, K)`` dataset scores of ``descriptors``; they give the slider
        ranges (1st..99th percentile) and the defaults (medians)
    :param selection: the selection report (written as ``selection.json``)
    :param extra: more JSON-able facts for ``mapper.json`` (e.g. the training summary, errors)
    :param plots: ``{"file name.png": source path}`` copied into the bundle
    :param overwrite: replace an existing bundle (only a bundle semantify wrote: see
        :func:`semantify.io.folders.check_replaceable`); otherwise an existing folder raises BundleError
    :param ranges: slider ranges to use instead of the scores' percentiles (e.g. the part of
        them each slider can sweep alone); the percentiles are kept as ``data_ranges``
    :param random_pool: ``(R, K)`` real samples' scores the random button picks from
    :param units: descriptor -> unit of its scores (``"m"``, ``"m^3"``), shown in the apps
    :param reachable: ``(R, K)`` scores of bodies the model makes (real samples, and more scored
        by the score model): what :meth:`Bundle.reachable` reads the reachable ranges from
    """
    train = mapper if isinstance(mapper, TrainResult) else None
    m = train.mapper if train is not None else mapper
    descriptors = [str(d) for d in descriptors]
    s = _check_scores(m, descriptors, scores)
    bad = [k for k, v in m.state_dict().items() if v.is_floating_point() and not bool(v.isfinite().all())]
    if bad:
        raise InputError(f"the mapper's {bad[0]} holds NaN or infinite values (training diverged); nothing was written")
    final = Path(path).expanduser()
    meta = bundle_meta(m, descriptors, s, model_reference, space, scorer_reference, templates, ranges)
    if random_pool is not None and len(random_pool):
        pool = np.asarray(random_pool, np.float64)
        if pool.ndim != 2 or pool.shape[1] != len(descriptors):
            raise InputError(f"the random pool must be (R, {len(descriptors)}) scores, got shape {pool.shape}")
        meta["random_pool"] = [[float(v) for v in row] for row in pool]
    if reachable is not None and len(reachable):
        points = np.asarray(reachable, np.float64)
        if points.ndim != 2 or points.shape[1] != len(descriptors) or not np.isfinite(points).all():
            raise InputError(f"the reachable points must be finite (R, {len(descriptors)}) scores, got shape {points.shape}")
        meta["reachable"] = {"points": [[float(f"{v:.5g}") for v in row] for row in points],
                             "tolerance": REACH_TOLERANCE, "min_points": REACH_MIN_POINTS,
                             "source": "the dataset's samples and bodies sampled in the model's bounds, "
                                       "scored by the score model"}
    if units:
        meta["units"] = {d: str(units[d]) for d in descriptors if units.get(d)}
    if train is not None:
        meta["training"] = jsonable(train.summary())
    if extra:
        meta.update(jsonable(dict(extra)))
    with folder_lock(final):  # one run per bundle; nothing but a bundle is replaced
        if final.exists() and not overwrite:
            raise BundleError(f"{str(final)!r} already exists; choose another folder or pass --overwrite to replace it")
        check_replaceable(final, "bundle")
        remove_stale_writes(final, "bundle")  # left by a killed run (we hold the lock)
        with atomic_dir(final) as tmp:
            (tmp / WEIGHTS_FILE).write_bytes(weights_bytes(m.state_dict()))
            (tmp / META_FILE).write_text(json.dumps(meta, indent=2, allow_nan=False) + "\n", encoding="utf-8")
            if selection is not None:
                (tmp / SELECTION_FILE).write_text(json.dumps(jsonable(dict(selection)), indent=2, allow_nan=False) + "\n",
                                                  encoding="utf-8")
            for name, src in (plots or {}).items():
                shutil.copyfile(src, tmp / Path(name).name)
    return final


def weights_bytes(state: dict[str, Any]) -> bytes:
    """``mapper.safetensors``'s bytes, the same for the same weights: safetensors writes its
    ``__metadata__`` keys in a random order (a hash map), so they are put in sorted order in the
    header, whose length and tensor offsets do not change."""
    import struct

    from safetensors.torch import save

    raw = save(state, metadata={"format": FORMAT, "format_version": str(FORMAT_VERSION)})
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    header["__metadata__"] = dict(sorted(header.get("__metadata__", {}).items()))
    text = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    if len(text) > n:  # never: the same keys and values in another order
        return raw
    return raw[:8] + text.ljust(n, b" ") + raw[8 + n :]


def _check_scores(m: Mapper, descriptors: list[str], scores: np.ndarray) -> np.ndarray:
    if len(descriptors) != m.num_descriptors:
        raise InputError(f"{len(descriptors)} descriptor names for a mapper of {m.num_descriptors} inputs")
    if len(set(descriptors)) != len(descriptors):
        raise InputError("descriptor names in a bundle must be unique")
    s = np.asarray(scores, np.float32)
    if s.ndim != 2 or s.shape[1] != len(descriptors):
        raise InputError(f"scores must be (N, {len(descriptors)}), got shape {s.shape}")
    if not np.isfinite(s).all():
        raise InputError("scores contain NaN/inf values; regenerate or drop those samples")
    return s


def bundle_meta(
    m: Mapper,
    descriptors: list[str],
    scores: np.ndarray,
    model_reference: Mapping[str, Any],
    space: str,
    scorer_reference: Mapping[str, Any] | None,
    templates: Sequence[str] = (),
    ranges: Mapping[str, Sequence[float]] | None = None,
) -> dict[str, Any]:
    """``mapper.json`` without the training summary and extras: the network's shape,
    normalisation and bounds, the slider ranges (``ranges`` where given, else the percentiles
    of ``scores``, which are kept as ``data_ranges``) and defaults, what to rebuild."""
    from semantify.version import __version__

    data_ranges, defaults = score_ranges(scores, descriptors)
    slider_ranges = dict(data_ranges)
    for d, r in (ranges or {}).items():
        if d not in slider_ranges:
            raise InputError(f"a range is given for {d!r}, which is not among the descriptors {descriptors}")
        lo, hi = float(r[0]), float(r[1])
        if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
            raise InputError(f"the range of {d!r} must be two finite numbers, low below high; got {r}")
        slider_ranges[d] = (lo, hi)
        defaults[d] = float(min(max(defaults[d], lo), hi))
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "semantify_version": __version__,
        "descriptors": descriptors,
        "templates": list(templates),
        "space": str(space),
        "coefficient_dim": int(m.coefficient_dim),
        "hidden": list(m.hidden),
        "standardize_outputs": bool(m.standardize_outputs),
        "normalisation": m.normalisation(),
        "ranges": {d: list(r) for d, r in slider_ranges.items()},
        "data_ranges": {d: list(r) for d, r in data_ranges.items()},
        "range_percentiles": list(RANGE_PERCENTILES),
        "defaults": defaults,
        "model": jsonable(dict(model_reference)),
        "scorer": jsonable(dict(scorer_reference)) if scorer_reference is not None else None,
        "weights_file": WEIGHTS_FILE,
    }
    if m.bounds is not None:
        meta["bounds"] = {"low": [float(v) for v in m.bounds[0]], "high": [float(v) for v in m.bounds[1]],
                          "output": "bounded"}
    return meta


def stored_bounds(meta: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, str] | None:
    """``(low, high, output)`` of a bundle's coefficients: its ``bounds``, or for a version-1
    bundle (trained before bounds) the support of the sampler its dataset recorded, cut
    (``"clamp"``); None when neither is known."""
    dim = int(meta["coefficient_dim"])
    b = meta.get("bounds")
    if isinstance(b, Mapping):
        try:
            low, high = np.asarray(b["low"], np.float32), np.asarray(b["high"], np.float32)
        except (KeyError, TypeError, ValueError):
            return None
        if low.shape == high.shape == (dim,):
            return low, high, str(b.get("output", "bounded"))
        return None
    dataset = meta.get("dataset")
    sampler = dataset.get("sampler") if isinstance(dataset, Mapping) else None
    if not isinstance(sampler, Mapping):
        return None
    kind = sampler.get("kind")
    try:
        if kind == "uniform":
            low = np.broadcast_to(np.asarray(sampler["low"], np.float32), (dim,)).copy()
            high = np.broadcast_to(np.asarray(sampler["high"], np.float32), (dim,)).copy()
        elif kind == "clipped_normal":
            k = float(sampler["k"])
            low, high = np.full(dim, -k, np.float32), np.full(dim, k, np.float32)
        else:
            return None
    except (KeyError, TypeError, ValueError):
        return None
    return (low, high, "clamp") if np.all(high > low) else None


class Bundle:
    """A loaded bundle: the mapper plus what the apps need (descriptors, ranges, the model).

    ``bundle.predict({"tall": 0.3})`` gives ``(D,)`` coefficients of ``bundle.space``;
    ``bundle.vertices(...)`` gives the ``(V, 3)`` mesh.
    """

    def __init__(self, path: Path, meta: dict[str, Any], network: Any, model_path: str | Path | None = None):
        self.path = path
        self.meta = meta
        self.network = network
        self.model_path = model_path
        self.warnings: list[str] = []
        self.descriptors: list[str] = list(meta["descriptors"])
        self.ranges: dict[str, tuple[float, float]] = {d: (float(a), float(b)) for d, (a, b) in meta["ranges"].items()}
        self.defaults: dict[str, float] = {d: float(v) for d, v in meta["defaults"].items()}
        self.space: str = str(meta["space"])
        self.coefficient_dim: int = int(meta["coefficient_dim"])
        self.model_reference: dict[str, Any] = dict(meta["model"])
        self.scorer_reference: dict[str, Any] | None = meta.get("scorer")
        self.templates: tuple[str, ...] = tuple(meta.get("templates", ()))
        self.data_ranges: dict[str, tuple[float, float]] = {
            d: (float(a), float(b)) for d, (a, b) in (meta.get("data_ranges") or meta["ranges"]).items()}
        bounds = stored_bounds(meta)
        #: the coefficients' ``(low, high)``: the mapper's output never leaves them (None: unknown)
        self.bounds: tuple[np.ndarray, np.ndarray] | None = None if bounds is None else bounds[:2]
        pool = meta.get("random_pool")
        #: ``(R, K)`` real samples' scores inside the slider ranges, for the random button
        self.random_pool: np.ndarray | None = np.asarray(pool, np.float64) if pool else None
        #: descriptor -> unit of its scores (``"m"``, ``"m^3"``), where it has one
        self.units: dict[str, str] = {str(k): str(v) for k, v in (meta.get("units") or {}).items()}
        reach = meta.get("reachable") or {}
        #: ``(R, K)`` scores of bodies the model makes (None: a bundle written before format 3)
        self.reach_points: np.ndarray | None = np.asarray(reach["points"], np.float64) if reach else None
        self.reach_tolerance = float(reach.get("tolerance", REACH_TOLERANCE))
        self.reach_min_points = int(reach.get("min_points", REACH_MIN_POINTS))

    def __repr__(self) -> str:
        return f"Bundle({str(self.path)!r}, model={self.model_reference.get('name')!r}, descriptors={self.descriptors})"

    @cached_property
    def selection(self) -> dict[str, Any] | None:
        """The selection report, if the bundle has one."""
        from semantify.io.schema import AnyValue, Map, read_checked

        p = self.path / SELECTION_FILE
        if not p.is_file():
            return None
        return read_checked(p, Map(AnyValue()), BundleError, "retrain the bundle", "selection report")

    @cached_property
    def capabilities(self) -> dict[str, Any]:
        """What the scorer and renderer of its dataset can do (``capabilities["scorer"]["needs_images"]``),
        as ``mapper.json`` records it, or inferred for a bundle written before it did."""
        from semantify.capabilities import of_bundle_meta

        return of_bundle_meta(self.meta)

    @property
    def needs_images(self) -> bool:
        """Whether its scorer reads images (the scorer's ``needs_images`` capability, as the bundle
        records it), so photos and renders can be fitted."""
        return bool(self.capabilities["scorer"]["needs_images"])

    def dataset_facts(self) -> dict[str, Any]:
        """What the bundle records of its dataset (``views``, ``size``, ``renderer``, ``camera``;
        see :mod:`semantify.data.rescore`): ``mapper.json`` under ``"dataset"`` (or at its top
        level), else the manifest of the dataset at ``dataset.path`` when it is still there."""
        from semantify.data.rescore import facts_of
        from semantify.errors import SemantifyError
        from semantify.io.schema import DATASET_FACTS, read_json, validate

        meta = self.meta or {}
        facts: dict[str, Any] = {}
        dataset = meta.get("dataset") if isinstance(meta.get("dataset"), dict) else {}
        manifest_path = Path(str(dataset.get("path", ""))) / "manifest.json" if dataset.get("path") else None
        sources: list[Any] = [meta, dataset]
        if manifest_path is not None and manifest_path.is_file():  # the dataset is still where it was made
            try:
                manifest = read_json(manifest_path, BundleError, "")
                sources.insert(1, validate(facts_of(manifest), DATASET_FACTS, str(manifest_path), BundleError, ""))
            except SemantifyError:
                pass  # a damaged manifest: the bundle's own record is used
        for source in sources:
            facts.update(facts_of(source))
        return validate(facts, DATASET_FACTS, f"{self.path}/mapper.json", BundleError, "retrain the bundle")

    @cached_property
    def model(self) -> MorphableModel:
        """The model the bundle was trained for; warns when its files' hash differs."""
        from semantify.plugins import rebuild

        ref = self.model_reference
        options = dict(ref.get("options") or {})
        model = rebuild("model", ref, model_path=self.model_path)
        want, have = ref.get("file_hash"), model.file_hash
        if want and have and want != have:
            msg = (
                f"model {ref['name']!r} files differ from those the bundle {str(self.path)!r} was trained on "
                f"(file hash {have} here, {want} in the bundle); its sliders may not mean the same"
            )
            self.warnings.append(msg)
            warnings.warn(msg, stacklevel=2)
        if self.space not in model.spaces:
            raise BundleError(f"bundle {str(self.path)!r} drives space {self.space!r}, which model {ref['name']!r} lacks")
        if model.spaces[self.space].dim != self.coefficient_dim:
            raise BundleError(
                f"bundle {str(self.path)!r} predicts {self.coefficient_dim} {self.space} coefficients but the model "
                f"has {model.spaces[self.space].dim}; rebuild it with the bundle's options {options}"
            )
        return model

    def scorer(self, **overrides: Any) -> Scorer:
        """The scorer the bundle's scores came from, rebuilt (options can be overridden, e.g. device)."""
        from semantify.plugins import rebuild

        if not self.scorer_reference:
            raise BundleError(f"bundle {str(self.path)!r} records no scorer")
        return rebuild("scorer", self.scorer_reference, model=lambda: self.model, **overrides)

    def values_vector(self, values: Mapping[str, float] | None = None) -> np.ndarray:
        """``(K,)`` scores in the bundle's order; missing descriptors take their default."""
        values = dict(values or {})
        unknown = [k for k in values if k not in self.defaults]
        if unknown:
            raise InputError(f"bundle has no descriptor {unknown[0]!r}; its descriptors: {', '.join(self.descriptors)}")
        vec = np.array([float(values.get(d, self.defaults[d])) for d in self.descriptors], np.float32)
        if not np.isfinite(vec).all():
            raise InputError("descriptor values must be finite numbers")
        return vec

    def reachable(self, values: Mapping[str, float] | None = None) -> dict[str, tuple[float, float]]:
        """For each slider, the part of its range the model can reach with the other sliders at
        ``values`` (missing ones at their defaults): the span of the bodies it makes whose
        other scores lie within :data:`REACH_TOLERANCE` of their ranges of ``values`` (or of the
        :data:`REACH_MIN_POINTS` nearest, where fewer lie that close), cut to the slider range.
        A bundle without reachable points (written before format 3) reaches its whole ranges."""
        vec = self.values_vector(values).astype(np.float64)
        if self.reach_points is None:
            return dict(self.ranges)
        low = np.array([self.ranges[d][0] for d in self.descriptors])
        high = np.array([self.ranges[d][1] for d in self.descriptors])
        gap = np.abs(self.reach_points - vec) / np.maximum(high - low, 1e-12)  # (R, K)
        out: dict[str, tuple[float, float]] = {}
        for k, name in enumerate(self.descriptors):
            others = np.delete(gap, k, axis=1)
            far = others.max(1) if others.shape[1] else np.zeros(len(gap))
            near = far <= self.reach_tolerance
            if near.sum() < self.reach_min_points:
                near = np.argsort(far, kind="stable")[: self.reach_min_points]
            column = self.reach_points[near, k]
            lo, hi = max(float(column.min()), low[k]), min(float(column.max()), high[k])
            out[name] = (lo, hi) if hi >= lo else (float(np.clip(column.mean(), low[k], high[k])),) * 2
        return out

    def unreachable(self, values: Mapping[str, float]) -> list[str]:
        """One line for each value in ``values`` outside its reachable range (see :meth:`reachable`),
        e.g. ``waist girth 1.10 m is not possible at height 1.20 m: nearest 0.78 m``; empty when
        every value can be made."""
        reach = self.reachable(values)
        full = {**self.defaults, **{k: float(v) for k, v in values.items()}}
        lines = []
        for name in values:
            lo, hi = reach[name]
            value = float(values[name])
            if lo - 1e-9 <= value <= hi + 1e-9:
                continue
            others = ", ".join(f"{d} {self.format_value(d, full[d])}" for d in self.descriptors if d != name)
            nearest = min(max(value, lo), hi)
            lines.append(f"{name} {self.format_value(name, value)} is not possible"
                         f"{' at ' + others if others else ''}: nearest {self.format_value(name, nearest)}")
        return lines

    def nearest_reachable(self, values: Mapping[str, float] | None = None, first: str | None = None) -> dict[str, float]:
        """``values`` (missing ones at their defaults) with the first of them that is out of
        reach (:meth:`reachable`; ``first``, the one just asked for, is looked at first, then the
        bundle's order) moved to the nearest value the others leave it, and the others kept: the
        body :meth:`unreachable`'s first line names as nearest (the sliders page shows it). A
        reachable request comes back unchanged."""
        self.values_vector(values)  # names and numbers checked
        full = {d: float((values or {}).get(d, self.defaults[d])) for d in self.descriptors}
        reach = self.reachable(full)
        for name in ([first] if first in full else []) + [d for d in self.descriptors if d != first]:
            lo, hi = reach[name]
            if not lo - 1e-9 <= full[name] <= hi + 1e-9:
                full[name] = float(min(max(full[name], lo), hi))
                break
        return full

    @cached_property
    def rescore(self) -> Any:
        """``(B, D)`` coefficients -> ``(B, K)`` scores measured on their meshes by the bundle's
        own scorer (rendered as its dataset was, for an image scorer)."""
        from semantify.data.rescore import MeshScorer

        scorer = self.scorer()
        facts = self.dataset_facts() if getattr(scorer, "needs_images", True) else {}
        return MeshScorer.from_facts(self.model, self.space, scorer, facts).rescore(self.descriptors, self.templates)

    def solve(self, values: Mapping[str, float] | None = None, iterations: int = SOLVE_ITERATIONS,
              tolerance: float = SOLVE_TOLERANCE, stop: Callable[[], bool] | None = None,
              ) -> tuple[np.ndarray, dict[str, float]]:
        """``(D,)`` coefficients whose mesh *measures* what ``values`` ask (others at their
        defaults), and what it measures: the mapper's answer, then the request corrected by
        what the mesh missed (``asked + (asked - measured)``, at most ``iterations`` times, the
        best kept), until every descriptor is within ``tolerance`` of its range. The mapper is
        close to honest, so this converges where the values are reachable; it scores one mesh
        a step with the bundle's scorer (a few tens of ms for Anny's ``measure``). ``stop``,
        asked before each correction, ends it early (the best so far is returned): the sliders
        page stops a solve whose values a newer move has replaced."""
        target = self.values_vector(values).astype(np.float64)
        span = np.array([max(self.ranges[d][1] - self.ranges[d][0], 1e-12) for d in self.descriptors])
        request = target.copy()
        best: tuple[float, np.ndarray, np.ndarray] | None = None
        for _ in range(int(iterations) + 1):
            coefficients = self.predict_batch(request[None])[0]
            measured = np.asarray(self.rescore(coefficients[None]), np.float64)[0]
            miss = (measured - target) / span
            error = float(np.abs(miss).max())
            if best is None or error < best[0]:
                best = (error, coefficients, measured)
            if error <= tolerance or (stop is not None and stop()):
                break
            request = request - miss * span
        _, coefficients, measured = best
        return coefficients, {d: float(measured[i]) for i, d in enumerate(self.descriptors)}

    def format_value(self, name: str, value: float) -> str:
        """``1.2 m``, ``0.45 ratio``: a value with its unit, three decimals."""
        unit = self.units.get(name, "")
        return f"{value:.3f}{' ' + unit if unit else ''}"

    def predict(self, values: Mapping[str, float] | None = None) -> np.ndarray:
        """``(D,)`` float32 coefficients for descriptor values (missing ones take their default)."""
        return self.predict_batch(self.values_vector(values)[None])[0]

    def predict_batch(self, scores: np.ndarray) -> np.ndarray:
        """``(B, K)`` scores (bundle's descriptor order) -> ``(B, D)`` float32 coefficients."""
        import torch

        arr = np.asarray(scores, np.float32)
        if arr.ndim != 2 or arr.shape[1] != len(self.descriptors):
            raise InputError(f"scores must be (B, {len(self.descriptors)}) in the order {self.descriptors}, got {arr.shape}")
        with torch.no_grad():
            return forward_rows(self.network, torch.from_numpy(np.ascontiguousarray(arr))).numpy().astype(np.float32)

    def predict_torch(self, scores: torch.Tensor) -> torch.Tensor:
        """Differentiable ``(B, K) -> (B, D)`` (for optimising descriptor values)."""
        return self.network(scores.to(self.network.score_mean.dtype))

    def vertices(self, values: Mapping[str, float] | None = None, pose: Any = None) -> np.ndarray:
        """``(V, 3)`` float32 vertices of the mesh for descriptor values; other spaces neutral."""
        return self.model.vertices_array(pose=pose, **{self.space: self.predict(values)[None]})[0]


def load_bundle(path: str | Path, model_path: str | Path | None = None) -> Bundle:
    """Open a bundle folder; :class:`BundleError` if it is missing, damaged or of a newer format."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from semantify.io.schema import bundle_meta as bundle_schema
    from semantify.io.schema import read_checked, regular_file

    folder = Path(path).expanduser()
    recover(folder, "bundle", delete=False)  # a replacement killed half-way: the old bundle comes back
    meta_path = folder / META_FILE
    if not folder.is_dir():
        raise BundleError(f"no bundle at {str(folder)!r}; train one with `semantify train` or `semantify fit-model`")
    if not meta_path.is_file():
        raise BundleError(f"{str(folder)!r} is not a bundle (no {META_FILE}); point at a folder written by `semantify train`")
    schema = bundle_schema(FORMAT_VERSION, f"bundle {str(folder)!r}", BundleError, "upgrade semantify")
    meta = read_checked(meta_path, schema, BundleError, "retrain the bundle", "bundle description")
    descriptors = list(meta["descriptors"])
    dim = int(meta["coefficient_dim"])
    hidden = tuple(int(h) for h in meta.get("hidden", (800, 500)))
    weights = folder / meta.get("weights_file", WEIGHTS_FILE)
    if not weights.exists() and not weights.is_symlink():
        raise BundleError(f"bundle {str(folder)!r} has no {weights.name}; it is incomplete, retrain it")
    regular_file(weights, BundleError, "weights file", "; retrain the bundle")  # no FIFO, device or dangling link
    widths = [len(descriptors), *hidden, dim]
    parameters = sum((a + 1) * b for a, b in zip(widths, widths[1:], strict=False))
    if 4 * parameters > weights.stat().st_size:  # float32: checked before the network is built
        raise BundleError(
            f"{meta_path} describes a network of {parameters:,} weights but {weights.name} holds "
            f"{weights.stat().st_size:,} bytes; the bundle is damaged, retrain it"
        )
    try:
        state = load_file(str(weights))
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise BundleError(f"{weights} is damaged ({exc}); retrain the bundle") from None
    bad = [name for name, t in state.items() if t.is_floating_point() and not bool(t.isfinite().all())]
    if bad:
        raise BundleError(
            f"{weights} holds NaN or infinite values (in {bad[0]}): its training diverged; retrain it with a lower --lr"
        )
    bounds = stored_bounds(meta)
    try:
        network = build_network(len(descriptors), dim, hidden, bounds=None if bounds is None else bounds[:2],
                                output="bounded" if bounds is None else bounds[2])
    except InputError as exc:
        raise BundleError(f"{meta_path} has bad coefficient bounds ({exc}); retrain the bundle") from None
    try:
        network.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()
        raise BundleError(f"{weights} does not match {META_FILE} ({first[-1].strip() if first else exc}); retrain") from None
    network.eval()
    return Bundle(folder, meta, network, model_path)
