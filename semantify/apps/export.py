"""Export the mesh a bundle gives for some slider values, with the parameters beside it.

The mesh is the one the sliders show: descriptor values (missing ones take the bundle's
defaults) go through the mapper to coefficients; ``raw`` overrides set single coefficients
afterwards (the raw-coefficient mode of the sliders); the model turns the coefficients into
vertices, optionally in one of its named poses.

OBJ and PLY files are written with trimesh, with ``process=False`` so the vertex order and count
stay exactly those of the model (a user can index vertices of the exported file as the model's),
in the model's coordinates. A GLB is written as the shape-key GLB is
(:func:`semantify.apps.shapekeys.glb_bytes`): the vertices in the model's coordinates and order,
the node's transform standing the body up in glTF's +Y-up convention with its feet on y = 0,
and the same material (the model's vertex colours, else a skin colour).
Every file is written to a temporary name in the same folder and renamed, so nothing
half-written is left behind; an existing file is only replaced when ``overwrite`` is given.
"""

from __future__ import annotations

import datetime
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from semantify.errors import InputError
from semantify.io.atomic import check_writable, write_bytes
from semantify.io.atomic import write_json as _write_json

if TYPE_CHECKING:  # pragma: no cover
    from semantify.mapping.bundle import Bundle

MESH_FORMATS = ("obj", "ply", "glb")


# --------------------------------------------------------------------------------------------
# Parsing user input
# --------------------------------------------------------------------------------------------
def parse_assignments(items: Sequence[str], option: str = "--set") -> dict[str, float]:
    """``["fat=30", "long legs=25"]`` -> ``{"fat": 30.0, "long legs": 25.0}``.

    The name may contain spaces and ``=`` (the value is after the last ``=``).
    """
    out: dict[str, float] = {}
    for item in items:
        name, sep, value = str(item).rpartition("=")
        name = name.strip()
        if not sep or not name:
            raise InputError(f"{option} {item!r} is not NAME=VALUE; write e.g. {option} \"long legs\"=25")
        try:
            out[name] = float(value)
        except ValueError:
            raise InputError(f"{option} {item!r}: {value.strip()!r} is not a number") from None
        if not np.isfinite(out[name]):
            raise InputError(f"{option} {item!r}: the value must be a finite number")
    return out


def coefficient_names(bundle: Bundle) -> list[str]:
    """Names of the bundle's coefficients, e.g. ``["shape0", ...]`` or a space's labels."""
    space = bundle.model.spaces[bundle.space]
    return space.coefficient_names()


def coefficient_index(bundle: Bundle, name: str | int) -> int:
    """Index of one coefficient, given as a label, as ``<space><i>`` (``shape3``, ``betas3``) or as ``i``."""
    names = coefficient_names(bundle)
    dim = len(names)
    if isinstance(name, (int, np.integer)):
        index = int(name)
    else:
        text = str(name).strip()
        lowered = [n.lower() for n in names]
        if text.lower() in lowered:
            return lowered.index(text.lower())
        digits = text.lstrip("abcdefghijklmnopqrstuvwxyz_ABCDEFGHIJKLMNOPQRSTUVWXYZ")
        prefix = text[: len(text) - len(digits)].lower()
        allowed = {"", bundle.space.lower(), "beta", "betas", "coefficient", "c"}
        if not digits.isdigit() or prefix not in allowed:
            raise InputError(
                f"the bundle's {bundle.space!r} space has no coefficient {text!r}; "
                f"its coefficients: {', '.join(names)} (or {bundle.space}0..{bundle.space}{dim - 1})"
            )
        index = int(digits)
    if not 0 <= index < dim:
        raise InputError(f"coefficient index {index} is out of range; the {bundle.space!r} space has {dim} (0..{dim - 1})")
    return index


# --------------------------------------------------------------------------------------------
# Computing the mesh
# --------------------------------------------------------------------------------------------
def check_descriptors(bundle: Bundle, values: Mapping[str, float] | None) -> dict[str, float]:
    """Every name in ``values`` must be one of the bundle's descriptors (message lists them)."""
    values = dict(values or {})
    unknown = [name for name in values if name not in bundle.descriptors]
    if unknown:
        raise InputError(
            f"the bundle has no descriptor {unknown[0]!r}; its descriptors: "
            + ", ".join(repr(d) for d in bundle.descriptors)
        )
    return values


def check_in_range(bundle: Bundle, values: Mapping[str, float] | None, option: str = "--set") -> None:
    """An :class:`InputError` for a descriptor value outside the bundle's slider range."""
    for name, value in check_descriptors(bundle, values).items():
        lo, hi = bundle.ranges[name]
        if not lo <= float(value) <= hi:
            raise InputError(
                f"{option} {name}={value:g} is outside the slider's range {lo:.4g} .. {hi:.4g} (the scores it was "
                "trained on); give a value in it, or pass --extrapolate to use it anyway"
            )
    check_reachable(bundle, values, option)


def check_reachable(bundle: Any, values: Mapping[str, float] | None, option: str = "--set") -> None:
    """An :class:`InputError` for values the model cannot make together (outside the reachable
    range the other values leave, :meth:`~semantify.mapping.bundle.Bundle.reachable`)."""
    lines = bundle.unreachable(dict(values or {})) if values else []
    if lines:
        raise InputError(f"{option}: {lines[0]} (the model makes no such body; give a value in reach, "
                         "or pass --extrapolate to use it anyway)")


def resolve_coefficients(
    bundle: Bundle,
    values: Mapping[str, float] | None = None,
    raw: Mapping[str | int, float] | None = None,
    exact: bool = False,
) -> tuple[dict[str, float], np.ndarray]:
    """Full descriptor values (defaults filled in) and the ``(D,)`` coefficients they give,
    with ``raw`` coefficient overrides applied after the mapper. ``exact``: the coefficients of
    :meth:`~semantify.mapping.bundle.Bundle.solve`, whose mesh measures what was asked."""
    values = check_descriptors(bundle, values)
    full = {name: float(values.get(name, bundle.defaults[name])) for name in bundle.descriptors}
    found = bundle.solve(full)[0] if exact else bundle.predict(full)
    coefficients = np.asarray(found, np.float32).reshape(-1).copy()
    bounds = getattr(bundle, "bounds", None)
    for name, value in (raw or {}).items():
        index = coefficient_index(bundle, name)
        if bounds is not None and not float(bounds[0][index]) <= float(value) <= float(bounds[1][index]):
            label = coefficient_names(bundle)[index]
            raise InputError(
                f"--raw {label}={float(value):g} is outside the model's valid range for {label!r} "
                f"({float(bounds[0][index]):g} .. {float(bounds[1][index]):g}); give a value inside it"
            )
        coefficients[index] = float(value)
    return full, coefficients


# --------------------------------------------------------------------------------------------
# Writing files
# --------------------------------------------------------------------------------------------
def mesh_format(path: str | Path) -> str:
    fmt = Path(path).suffix.lower().lstrip(".")
    if fmt not in MESH_FORMATS:
        raise InputError(f"cannot write {str(path)!r}: use a .obj, .ply or .glb file name")
    return fmt


#: glTF's axes (+Y up, +Z front): a model that stands this way needs no rotation
GLTF_UP, GLTF_FRONT = (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)


def mesh_bytes(vertices: np.ndarray, faces: np.ndarray, fmt: str, colors: np.ndarray | None = None,
               up: Sequence[float] = GLTF_UP, front: Sequence[float] = GLTF_FRONT) -> bytes:
    """The file contents of a mesh in ``obj``, ``ply`` or ``glb``; vertices kept in order. A GLB
    stands on y = 0, +Y up (the model's ``up`` and ``front`` say how it stands)."""
    import trimesh

    if fmt == "glb":
        from semantify.apps.shapekeys import glb_bytes, standing_node

        return glb_bytes(vertices, faces, [], colors=colors, **standing_node(vertices, up, front))
    mesh = trimesh.Trimesh(
        vertices=np.asarray(vertices, np.float64),
        faces=np.asarray(faces, np.int64),
        vertex_colors=None if colors is None else np.asarray(colors),
        process=False,
        validate=False,
    )
    if fmt == "obj":
        # no normals or texture coordinates: a reader then has nothing to split vertices on
        data = trimesh.exchange.obj.export_obj(mesh, include_normals=False, include_texture=False, digits=8)
    else:
        data = mesh.export(file_type=fmt)
    return data.encode("utf-8") if isinstance(data, str) else bytes(data)


def write_mesh(
    path: str | Path,
    vertices: np.ndarray,
    faces: np.ndarray,
    colors: np.ndarray | None = None,
    overwrite: bool = False,
    model: Any = None,
) -> Path:
    """Write a mesh (format from the suffix: .obj, .ply, .glb) atomically; NaN vertices are an
    error. ``model`` (its ``up`` and ``front``) stands a GLB up in glTF's axes."""
    fmt = mesh_format(path)
    if not np.isfinite(np.asarray(vertices, np.float64)).all():
        raise InputError(f"the mesh for {str(path)!r} has NaN or infinite vertices (a damaged bundle?); nothing was written")
    axes = {"up": tuple(model.up), "front": tuple(model.front)} if model is not None else {}
    return write_bytes(Path(path), mesh_bytes(vertices, faces, fmt, colors, **axes), overwrite)


def write_json(path: str | Path, document: Mapping[str, Any], overwrite: bool = False) -> Path:
    """Write a JSON document atomically (an existing file only with ``overwrite``; NaN is an error)."""
    return _write_json(path, document, overwrite)


def read_mesh_vertices(path: str | Path) -> np.ndarray:
    """Vertices of an exported file as trimesh reads them (``process=False``), in file order and
    in the file's own coordinates (the model's: a GLB's node transform is not applied)."""
    import trimesh

    loaded = trimesh.load(str(path), process=False, force="scene")
    meshes = list(loaded.geometry.values())
    if len(meshes) != 1:
        raise InputError(f"{str(path)!r} holds {len(meshes)} meshes; an exported file holds one")
    return np.asarray(meshes[0].vertices, np.float64)


def parameters_document(
    bundle: Bundle,
    values: Mapping[str, float],
    coefficients: np.ndarray,
    raw: Mapping[str | int, float] | None = None,
    pose: Any = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """What was set, and what it gave: enough to rebuild the mesh with any 3DMM toolkit."""
    from semantify.version import __version__

    names = coefficient_names(bundle)
    doc: dict[str, Any] = {
        "format": "semantify-parameters",
        "format_version": 1,
        "bundle": str(getattr(bundle, "path", "")),
        "model": bundle.model_reference,
        "space": bundle.space,
        "descriptors": {name: float(values[name]) for name in bundle.descriptors if name in values},
        "raw_overrides": {str(k): float(v) for k, v in (raw or {}).items()},
        "coefficients": {bundle.space: [float(c) for c in np.asarray(coefficients).reshape(-1)]},
        "coefficient_names": names,
        "pose": pose if isinstance(pose, (str, type(None))) else "custom",
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "semantify_version": __version__,
    }
    if extra:
        doc.update(extra)
    return doc


def parameters_path(mesh_path: str | Path) -> Path:
    """``body.glb`` -> ``body.json`` beside it."""
    return Path(mesh_path).with_suffix(".json")


@dataclass
class ExportResult:
    mesh_path: Path
    parameters_path: Path
    values: dict[str, float]
    coefficients: np.ndarray
    vertices: np.ndarray


def export_mesh(
    bundle: Bundle,
    out: str | Path,
    values: Mapping[str, float] | None = None,
    raw: Mapping[str | int, float] | None = None,
    pose: Any = None,
    overwrite: bool = False,
    extrapolate: bool = False,
    exact: bool = False,
) -> ExportResult:
    """Write the mesh for ``values`` (+ ``raw`` overrides, ``pose``) to ``out`` and its
    parameters to ``out`` with a ``.json`` suffix. Returns what was written.

    A value outside its slider's range (the scores the mapper was trained on) is an error
    unless ``extrapolate``: ``height=28`` in metres is not a CLIP score. ``exact``: the request
    is corrected until the mesh measures it (:meth:`~semantify.mapping.bundle.Bundle.solve`)."""
    out = Path(out).expanduser()
    mesh_format(out)
    if not extrapolate:
        check_in_range(bundle, values)
    params_path = parameters_path(out)
    check_writable(out, "--out")
    for p in (out, params_path):
        if p.is_dir():  # --force replaces files, never a folder
            raise InputError(f"{str(p)!r} is a folder; give --out a file name, e.g. {str(out / 'body.glb')!r}")
        if p.exists() and not overwrite:
            raise InputError(f"{str(p)!r} already exists; choose another name or pass --force to replace it")
    full, coefficients = resolve_coefficients(bundle, values, raw, exact)
    model = bundle.model
    vertices = model.vertices_array(pose=pose, **{bundle.space: coefficients[None]})[0]
    write_mesh(out, vertices, model.faces, model.vertex_colors, overwrite=overwrite, model=model)
    write_json(params_path, parameters_document(bundle, full, coefficients, raw, pose), overwrite=overwrite)
    return ExportResult(out, params_path, full, coefficients, vertices)
