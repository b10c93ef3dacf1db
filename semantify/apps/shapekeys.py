"""Semantic shape keys: a bundle's sliders as glTF morph targets for Blender, three.js, game engines.

A glTF morph target is linear: ``mesh = base + sum_i weight_i * target_i``. A bundle is not (the
mapper is an MLP, and most models are non-linear in their coefficients), so the targets are a
least-squares linear fit of the bundle's own meshes:

- ``base`` is the bundle's mesh with every slider at its default, so weight 0 is exact;
- slider values are drawn uniformly in the box of the bundle's slider ranges (seeded);
- a slider value ``s`` of a descriptor with default ``m`` and range ``[lo, hi]`` becomes the weight
  ``(s - m) / (hi - m)``: weight 1 is the slider's top end, and its bottom end is the negative
  weight ``(lo - m) / (hi - m)``. With ``both_directions``, each descriptor has a second target
  ``"<descriptor> (low)"`` with weight ``(m - s) / (m - lo)`` for ``s`` below the default (and the
  first one's weight is then ``max(0, ...)``), so weight 1 of that target is the bottom end and
  each half of the slider gets its own straight line;
- the targets minimise the squared vertex error over those samples (no intercept: the base is
  not refitted).

How faithful that is, in millimetres, is measured on meshes the fit did not see: per target, a
sweep of its weight over its range with the other sliders at their defaults; overall, slider
values drawn in the box with every target set. :func:`write_shape_keys` writes the GLB and that
report as JSON beside it. The mesh's vertices stay in the model's coordinates and order; the
node carries the rotation that stands the model up in glTF's +Y-up, +Z-front convention and the
translation that puts the lowest point of the base mesh (the feet) on y = 0 (see
:func:`standing_node`; ``semantify export --out x.glb`` writes its mesh the same way).
"""

from __future__ import annotations

import datetime
import json
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from semantify.errors import InputError
from semantify.limits import MAX_MESH_BYTES, MAX_SHAPE_KEY_SAMPLES, check_count, check_seed
from semantify.progress import Progress

if TYPE_CHECKING:  # pragma: no cover
    from semantify.mapping.bundle import Bundle

#: slider settings drawn in the box to fit the targets, and drawn again (another seed) to measure them
DEFAULT_SAMPLES = 512
EVAL_SAMPLES = 128
#: weights at which each target's sweep is measured (from its bottom to its top, evenly)
SWEEP_STEPS = 21
LOW_SUFFIX = " (low)"
#: skin-like base colour (linear RGB) for models without vertex colours
SKIN = (0.62, 0.42, 0.33, 1.0)



# --------------------------------------------------------------------------------------------
# The fit
# --------------------------------------------------------------------------------------------
@dataclass
class ShapeKey:
    """One morph target: ``base + weight * offsets`` approximates the slider moved to
    ``default + weight * (end - default)``."""

    name: str
    descriptor: str
    direction: str  # "high": towards the top of the range; "low": towards the bottom
    default: float  # the slider value at weight 0
    end: float  # the slider value at weight 1
    weight_range: tuple[float, float]  # the weights that stay inside the slider's range
    offsets: np.ndarray  # (V, 3) float32 displacement at weight 1
    error_mm_mean: float = math.nan
    error_mm_max: float = math.nan
    moves_mm_max: float = math.nan  # the largest vertex displacement of the true meshes in the sweep
    sweep: list[tuple[float, float]] = field(default_factory=list)  # (weight, mean error mm) along the sweep

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "descriptor": self.descriptor,
            "direction": self.direction,
            "slider_at_weight_0": self.default,
            "slider_at_weight_1": self.end,
            "weight_range": list(self.weight_range),
            "error_mm": {"mean": self.error_mm_mean, "max": self.error_mm_max},
            "moves_mm_max": self.moves_mm_max,
            "error_mm_by_weight": [[w, e] for w, e in self.sweep],
        }


@dataclass
class ShapeKeys:
    """What :func:`fit_shape_keys` returns: the base mesh, the targets and their errors."""

    base: np.ndarray  # (V, 3) float32: the mesh at the defaults
    faces: np.ndarray  # (F, 3) int64
    keys: list[ShapeKey]
    defaults: dict[str, float]
    coefficients: np.ndarray  # (D,) the base mesh's coefficients
    error_mm_mean: float
    error_mm_max: float
    moves_mm_mean: float  # how far the evaluation meshes are from the base, on average
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def names(self) -> list[str]:
        return [k.name for k in self.keys]

    def weights(self, values: dict[str, float]) -> np.ndarray:
        """``(T,)`` target weights for slider values (missing descriptors at their defaults)."""
        return np.array([_weight(k, float(values.get(k.descriptor, k.default))) for k in self.keys], np.float32)

    def mesh(self, weights: Sequence[float]) -> np.ndarray:
        """``base + sum_i w_i * target_i`` (what a glTF viewer shows for those weights)."""
        w = np.asarray(weights, np.float32).reshape(-1)
        if len(w) != len(self.keys):
            raise InputError(f"{len(w)} weights for {len(self.keys)} shape keys")
        return self.base + np.tensordot(w, np.stack([k.offsets for k in self.keys]), axes=1)


def _weight(key: ShapeKey, value: float) -> float:
    w = (value - key.default) / (key.end - key.default)
    return w if key.weight_range[0] < 0 else max(0.0, w)


def plan_keys(bundle: Bundle, both_directions: bool = False) -> list[ShapeKey]:
    """The targets a bundle gets (offsets still empty); a slider with no range above (or, with
    ``both_directions``, below) its default is an :class:`InputError`."""
    keys = []
    for d in bundle.descriptors:
        lo, hi = bundle.ranges[d]
        m = bundle.defaults[d]
        spread = max(hi - lo, 1e-12)
        if hi - m <= 1e-6 * spread or (both_directions and m - lo <= 1e-6 * spread):
            side = "above" if hi - m <= 1e-6 * spread else "below"
            raise InputError(
                f"slider {d!r} has no range {side} its default ({lo:.4g}..{hi:.4g}, default {m:.4g}); "
                "it cannot be a shape key: retrain the bundle without it"
            )
        if both_directions:
            keys.append(ShapeKey(d, d, "high", m, hi, (0.0, 1.0), np.zeros(0)))
            keys.append(ShapeKey(d + LOW_SUFFIX, d, "low", m, lo, (0.0, 1.0), np.zeros(0)))
        else:
            keys.append(ShapeKey(d, d, "high", m, hi, ((lo - m) / (hi - m), 1.0), np.zeros(0)))
    names = [k.name for k in keys]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise InputError(f"two shape keys would be named {dup!r}; export without --both-directions")
    return keys


def box_samples(bundle: Bundle, count: int, seed: int) -> np.ndarray:
    """``(count, K)`` slider values drawn uniformly in the box of the bundle's ranges."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 13]))
    lo = np.array([bundle.ranges[d][0] for d in bundle.descriptors])
    hi = np.array([bundle.ranges[d][1] for d in bundle.descriptors])
    return (lo + rng.random((int(count), len(lo))) * (hi - lo)).astype(np.float32)


def weight_matrix(keys: Sequence[ShapeKey], descriptors: Sequence[str], values: np.ndarray) -> np.ndarray:
    """``(N, T)`` target weights of ``(N, K)`` slider values."""
    column = {d: i for i, d in enumerate(descriptors)}
    w = np.zeros((len(values), len(keys)), np.float64)
    for t, key in enumerate(keys):
        s = np.asarray(values[:, column[key.descriptor]], np.float64)
        w[:, t] = (s - key.default) / (key.end - key.default)
        if key.weight_range[0] >= 0:
            w[:, t] = np.maximum(w[:, t], 0.0)
    return w


def bundle_meshes(bundle: Bundle, values: np.ndarray, batch_size: int = 64, progress: Progress | None = None,
                  done: int = 0, total: int | None = None) -> np.ndarray:
    """``(N, V, 3)`` float32 meshes of the bundle for ``(N, K)`` slider values, in batches."""
    values = np.asarray(values, np.float32)
    total = len(values) if total is None else total
    out = []
    for start in range(0, len(values), batch_size):
        coefficients = bundle.predict_batch(values[start : start + batch_size])
        out.append(bundle.model.vertices_array(**{bundle.space: coefficients}))
        if progress is not None:
            progress(done + min(start + batch_size, len(values)), total)
    return np.concatenate(out) if out else np.zeros((0, bundle.model.num_vertices, 3), np.float32)


def _distances_mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return 1000.0 * np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64), axis=-1)


def fit_shape_keys(
    bundle: Bundle,
    *,
    both_directions: bool = False,
    samples: int = DEFAULT_SAMPLES,
    eval_samples: int = EVAL_SAMPLES,
    seed: int = 0,
    progress: Progress | None = None,
) -> ShapeKeys:
    """Fit one morph target per descriptor (two with ``both_directions``) and measure them.

    ``progress(done, total)`` counts meshes computed (fit samples, evaluation samples, sweeps).
    """
    samples = check_count(samples, "--samples", 1, MAX_SHAPE_KEY_SAMPLES)
    check_count(eval_samples, "evaluation samples", 1, MAX_SHAPE_KEY_SAMPLES)
    check_seed(seed)
    keys = plan_keys(bundle, both_directions)
    mesh_bytes = samples * bundle.model.num_vertices * 3 * 4  # the fit's meshes are held together
    if mesh_bytes > MAX_MESH_BYTES:
        most = MAX_MESH_BYTES // (bundle.model.num_vertices * 12)
        size = f"{mesh_bytes / 1e9:.1f} GB" if mesh_bytes >= 1e9 else f"{mesh_bytes / 1e6:.0f} MB"
        raise InputError(f"--samples {samples:,} meshes of {bundle.model.num_vertices:,} vertices would take {size}; "
                         f"use at most {most:,}")
    if samples < len(keys) * 4:
        raise InputError(f"--samples {samples} is too few to fit {len(keys)} shape keys; use at least {len(keys) * 4}")
    names = list(bundle.descriptors)
    defaults = np.array([bundle.defaults[d] for d in names], np.float32)
    sweeps = [_sweep(key, names, defaults) for key in keys]
    total = 1 + samples + eval_samples + sum(len(s) for s in sweeps)
    base = bundle_meshes(bundle, defaults[None])[0]
    coefficients = bundle.predict_batch(defaults[None])[0]
    if progress is not None:
        progress(1, total)
    done = 1

    fit_values = box_samples(bundle, samples, seed)
    fit_meshes = bundle_meshes(bundle, fit_values, progress=progress, done=done, total=total)
    done += samples
    w = weight_matrix(keys, names, fit_values)
    offsets = (np.linalg.pinv(w).astype(np.float32) @ (fit_meshes - base).reshape(samples, -1))
    offsets = offsets.reshape(len(keys), *base.shape)
    del fit_meshes
    for key, off in zip(keys, offsets, strict=True):
        key.offsets = np.ascontiguousarray(off, np.float32)

    eval_values = box_samples(bundle, eval_samples, seed + 1_000_003)
    eval_meshes = bundle_meshes(bundle, eval_values, progress=progress, done=done, total=total)
    done += eval_samples
    approx = base + np.tensordot(weight_matrix(keys, names, eval_values).astype(np.float32), offsets, axes=1)
    overall = _distances_mm(approx, eval_meshes)
    moves = _distances_mm(eval_meshes, base[None])

    for key, values in zip(keys, sweeps, strict=True):
        _measure_sweep(key, names, base, values, bundle_meshes(bundle, values, progress=progress, done=done, total=total))
        done += len(values)

    settings = {
        "method": "least squares, no intercept, over slider values uniform in the box of the bundle's ranges",
        "samples": int(samples),
        "eval_samples": int(eval_samples),
        "sweep_steps": SWEEP_STEPS,
        "seed": int(seed),
        "both_directions": bool(both_directions),
    }
    return ShapeKeys(
        base=base, faces=np.asarray(bundle.model.faces, np.int64), keys=keys,
        defaults={d: float(bundle.defaults[d]) for d in names}, coefficients=np.asarray(coefficients, np.float32),
        error_mm_mean=float(overall.mean()), error_mm_max=float(overall.max()), moves_mm_mean=float(moves.mean()),
        settings=settings,
    )


def _measure_sweep(key: ShapeKey, names: Sequence[str], base: np.ndarray, values: np.ndarray, meshes: np.ndarray) -> None:
    """Set ``key``'s errors from the bundle's ``meshes`` along its sweep ``values``."""
    weights = weight_matrix([key], names, values)[:, 0].astype(np.float32)
    err = _distances_mm(base + weights[:, None, None] * key.offsets, meshes)
    key.error_mm_mean, key.error_mm_max = float(err.mean()), float(err.max())
    key.sweep = [(round(float(w), 6), float(e)) for w, e in zip(weights, err.mean(1), strict=True)]
    key.moves_mm_max = float(_distances_mm(meshes, base[None]).max())


def _sweep(key: ShapeKey, names: Sequence[str], defaults: np.ndarray) -> np.ndarray:
    """``(SWEEP_STEPS, K)`` slider values moving only ``key``'s descriptor over its weight range."""
    w = np.linspace(key.weight_range[0], key.weight_range[1], SWEEP_STEPS)
    values = np.repeat(defaults[None], len(w), 0).astype(np.float64)
    values[:, list(names).index(key.descriptor)] = key.default + w * (key.end - key.default)
    return values.astype(np.float32)


# --------------------------------------------------------------------------------------------
# glTF
# --------------------------------------------------------------------------------------------
def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``(V, 3)`` unit normals: the area-weighted sum of the faces around each vertex."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    face_n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for corner in range(3):
        np.add.at(n, f[:, corner], face_n)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return (n / np.where(length > 0, length, 1.0)).astype(np.float32)


def up_rotation(up: Sequence[float], front: Sequence[float]) -> list[float] | None:
    """The glTF node rotation (quaternion x, y, z, w) taking the model's up to +Y and its front
    to +Z; None when the model already stands that way."""
    u = np.asarray(up, np.float64)
    u = u / np.linalg.norm(u)
    f = np.asarray(front, np.float64)
    f = f - u * (f @ u)
    f = f / np.linalg.norm(f)
    r = np.stack([np.cross(u, f), u, f])  # rows: where right, up and front go
    if np.allclose(r, np.eye(3)):
        return None
    # rotation matrix -> quaternion (Shepperd's method, the branch with the largest diagonal)
    trace = np.trace(r)
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        q = [0.0, 0.0, 0.0, (r[k, j] - r[j, k]) / s]
        q[i] = s / 4
        q[j] = (r[j, i] + r[i, j]) / s
        q[k] = (r[k, i] + r[i, k]) / s
    return [float(x) for x in q]


def standing_node(vertices: np.ndarray, up: Sequence[float], front: Sequence[float]) -> dict[str, list[float]]:
    """The glTF node transform that stands a model's mesh on the ground: ``rotation`` takes its
    up to +Y and its front to +Z (absent when it already stands that way), ``translation`` puts
    the mesh's lowest point along its up (the feet) on y = 0."""
    u = np.asarray(up, np.float64)
    lowest = float((np.asarray(vertices, np.float64) @ (u / np.linalg.norm(u))).min())
    node: dict[str, list[float]] = {"translation": [0.0, -lowest, 0.0]}
    rotation = up_rotation(up, front)
    if rotation is not None:
        node["rotation"] = rotation
    return node


def _srgb_to_linear(colors: np.ndarray) -> np.ndarray:
    c = np.asarray(colors, np.float64)[:, :3] / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


class _Buffer:
    """The binary chunk of a GLB: views and accessors appended in order, 4-byte aligned."""

    def __init__(self):
        self.data = bytearray()
        self.views: list[dict[str, Any]] = []
        self.accessors: list[dict[str, Any]] = []

    def add(self, array: np.ndarray, kind: str, target: int, bounds: bool = False) -> int:
        a = np.ascontiguousarray(array)
        component = {np.dtype(np.float32): 5126, np.dtype(np.uint32): 5125}[a.dtype]
        while len(self.data) % 4:
            self.data.append(0)
        self.views.append({"buffer": 0, "byteOffset": len(self.data), "byteLength": a.nbytes, "target": target})
        self.data += a.tobytes()
        accessor: dict[str, Any] = {"bufferView": len(self.views) - 1, "componentType": component,
                                    "count": int(a.shape[0] if kind != "SCALAR" else a.size), "type": kind}
        if bounds:
            accessor["min"] = [float(x) for x in a.min(0)]
            accessor["max"] = [float(x) for x in a.max(0)]
        self.accessors.append(accessor)
        return len(self.accessors) - 1


def glb_bytes(
    base: np.ndarray,
    faces: np.ndarray,
    targets: Sequence[tuple[str, np.ndarray]],
    *,
    colors: np.ndarray | None = None,
    rotation: Sequence[float] | None = None,
    translation: Sequence[float] | None = None,
    name: str = "semantify",
    extras: dict[str, Any] | None = None,
) -> bytes:
    """A binary glTF 2.0 file: one mesh (positions, normals, optional colours) with one morph
    target per ``(name, offsets)``, named in the mesh's ``extras.targetNames``; its node has the
    ``rotation`` (quaternion x, y, z, w) and ``translation`` given (see :func:`standing_node`)."""
    from semantify.version import __version__

    base = np.asarray(base, np.float32)
    faces = np.asarray(faces)
    if faces.size and (faces.min() < 0 or faces.max() >= len(base)):
        raise InputError(f"faces index vertices outside 0..{len(base) - 1}")
    buf = _Buffer()
    ARRAY, ELEMENTS = 34962, 34963
    normals = vertex_normals(base, faces)
    attributes = {"POSITION": buf.add(base, "VEC3", ARRAY, bounds=True), "NORMAL": buf.add(normals, "VEC3", ARRAY)}
    if colors is not None:
        attributes["COLOR_0"] = buf.add(_srgb_to_linear(colors), "VEC3", ARRAY)
    primitive: dict[str, Any] = {
        "attributes": attributes,
        "indices": buf.add(faces.astype(np.uint32).reshape(-1), "SCALAR", ELEMENTS),
        "material": 0,
        "mode": 4,
        "targets": [],
    }
    for _, offsets in targets:
        offsets = np.asarray(offsets, np.float32)
        if offsets.shape != base.shape:
            raise InputError(f"a morph target has shape {offsets.shape}, the mesh {base.shape}")
        normal_delta = vertex_normals(base + offsets, faces) - normals
        primitive["targets"].append({"POSITION": buf.add(offsets, "VEC3", ARRAY, bounds=True),
                                     "NORMAL": buf.add(normal_delta, "VEC3", ARRAY)})
    if not primitive["targets"]:
        del primitive["targets"]
    mesh: dict[str, Any] = {"name": name, "primitives": [primitive]}
    if targets:
        mesh["weights"] = [0.0] * len(targets)
        mesh["extras"] = {"targetNames": [str(n) for n, _ in targets]}
    node: dict[str, Any] = {"name": name, "mesh": 0}
    if rotation is not None:
        node["rotation"] = [float(x) for x in rotation]
    if translation is not None:
        node["translation"] = [float(x) for x in translation]
    while len(buf.data) % 4:
        buf.data.append(0)
    document = {
        "asset": {"version": "2.0", "generator": f"semantify {__version__}", **({"extras": extras} if extras else {})},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [node],
        "meshes": [mesh],
        "materials": [{"name": "skin", "doubleSided": True, "pbrMetallicRoughness": {
            "baseColorFactor": [1.0, 1.0, 1.0, 1.0] if colors is not None else list(SKIN),
            "metallicFactor": 0.0, "roughnessFactor": 0.8}}],
        "buffers": [{"byteLength": len(buf.data)}],
        "bufferViews": buf.views,
        "accessors": buf.accessors,
    }
    text = json.dumps(document, separators=(",", ":"), allow_nan=False).encode("utf-8")
    text += b" " * (-len(text) % 4)
    total = 12 + 8 + len(text) + 8 + len(buf.data)
    return b"".join([
        struct.pack("<4sII", b"glTF", 2, total),
        struct.pack("<I4s", len(text), b"JSON"), text,
        struct.pack("<I4s", len(buf.data), b"BIN\x00"), bytes(buf.data),
    ])


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------
def report_document(bundle: Bundle, keys: ShapeKeys, mesh_path: Path) -> dict[str, Any]:
    """The JSON written beside the GLB: what each target means and how faithful it is."""
    from semantify.version import __version__

    return {
        "format": "semantify-shape-keys",
        "format_version": 1,
        "mesh": mesh_path.name,
        "bundle": str(getattr(bundle, "path", "")),
        "model": bundle.model_reference,
        "space": bundle.space,
        "defaults": keys.defaults,
        "ranges": {d: list(bundle.ranges[d]) for d in bundle.descriptors},
        "coefficients_at_defaults": {bundle.space: [float(c) for c in keys.coefficients]},
        "weights": "weight 0 = every slider at its default; weight 1 = the slider at slider_at_weight_1",
        "targets": [k.to_json() for k in keys.keys],
        "error_mm": {"mean": keys.error_mm_mean, "max": keys.error_mm_max,
                     "measured_on": f"{keys.settings['eval_samples']} slider settings uniform in the box, every target set"},
        "moves_mm_mean": keys.moves_mm_mean,
        "fit": keys.settings,
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "semantify_version": __version__,
    }


@dataclass
class ShapeKeyExport:
    mesh_path: Path
    report_path: Path
    keys: ShapeKeys
    report: dict[str, Any]


def write_shape_keys(
    bundle: Bundle,
    out: str | Path,
    *,
    both_directions: bool = False,
    samples: int = DEFAULT_SAMPLES,
    seed: int = 0,
    overwrite: bool = False,
    progress: Progress | None = None,
) -> ShapeKeyExport:
    """Fit the shape keys of ``bundle`` and write ``out`` (a ``.glb``) and its report beside it.

    Existing files are kept unless ``overwrite``; both files are written under temporary names
    and renamed, after the fit, so a failed fit leaves nothing behind.
    """
    from semantify.io.atomic import check_writable, write_bytes, write_json

    out = Path(out).expanduser()
    if out.suffix.lower() != ".glb":
        raise InputError(f"shape keys are written as glTF binary: name the file .glb, not {out.name!r}")
    report = out.with_suffix(".json")  # body.glb -> body.json beside it
    check_writable(out, "--out")  # before the fit, not after it
    for p in (out, report):
        if p.exists() and not overwrite:
            raise InputError(f"{str(p)!r} already exists; choose another name or pass --force to replace it")
    keys = fit_shape_keys(bundle, both_directions=both_directions, samples=samples, seed=seed, progress=progress)
    model = bundle.model
    document = report_document(bundle, keys, out)
    extras = {"semantify": {"format": "semantify-shape-keys", "targets": [
        {k: t[k] for k in ("name", "descriptor", "slider_at_weight_0", "slider_at_weight_1")} for t in document["targets"]]}}
    data = glb_bytes(keys.base, keys.faces, [(k.name, k.offsets) for k in keys.keys], colors=model.vertex_colors,
                     **standing_node(keys.base, model.up, model.front),
                     name=str(bundle.model_reference.get("name", "mesh")), extras=extras)
    write_bytes(out, data)
    write_json(report, document)
    return ShapeKeyExport(out, report, keys, document)
