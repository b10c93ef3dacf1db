"""``measure``: geometric measurements of the mesh itself, in metres, as a closed vocabulary.

It needs no weights and no images, so a whole pipeline runs offline and its sliders are metric
("height" in metres). Axes come from the model (:meth:`MeasureScorer.bind`): *up* is
``model.up``, *front* is ``model.front`` made perpendicular to up, *right* is ``up x front``.

Measures (see :data:`MEASURES`):

- ``height``, ``width``, ``depth``: extent of the mesh along up, right and front (m);
- ``volume``: enclosed volume (m^3, divergence theorem; meaningful for closed meshes);
- ``surface area``: total triangle area (m^2);
- girths (m): the mesh is cut by a horizontal plane (perpendicular to up) at a fixed fraction of
  its height above its lowest point; among the closed loops of the cut, the one enclosing the
  largest area is kept (the trunk rather than an arm; one leg for the thigh), and its girth is
  the perimeter of its convex hull, as a tape measure would read it. Fractions (of the sample's
  own height) follow standing adult proportions: ``head girth`` 0.94, ``neck girth`` 0.85,
  ``chest girth`` 0.72, ``waist girth`` 0.62, ``hip girth`` 0.51, ``thigh girth`` 0.42,
  ``calf girth`` 0.19.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from semantify.errors import ScorerError
from semantify.interfaces import MorphableModel, Scorer

#: girth name -> fraction of the sample's height (above its lowest point) where the cut is made
GIRTH_LEVELS: dict[str, float] = {
    "head girth": 0.94,
    "neck girth": 0.85,
    "chest girth": 0.72,
    "waist girth": 0.62,
    "hip girth": 0.51,
    "thigh girth": 0.42,
    "calf girth": 0.19,
}

#: every measure with its unit and a one-line definition
MEASURES: dict[str, tuple[str, str]] = {
    "height": ("m", "extent of the mesh along the model's up axis"),
    "width": ("m", "extent along the right axis (up x front), shoulder to shoulder for a body"),
    "depth": ("m", "extent along the model's front axis, back to front"),
    "volume": ("m^3", "enclosed volume of the mesh (divergence theorem)"),
    "surface area": ("m^2", "total area of the mesh's triangles"),
    **{
        name: ("m", f"convex-hull perimeter of the largest loop of a horizontal cut at {frac:.2f} of the height")
        for name, frac in GIRTH_LEVELS.items()
    },
}


def normalise_name(text: str) -> str:
    """``"Waist_Girth"`` -> ``"waist girth"``."""
    return " ".join(text.strip().lower().replace("_", " ").replace("-", " ").split())


def axes(up: Sequence[float], front: Sequence[float]) -> np.ndarray:
    """Rows ``right, up, front``: an orthonormal frame from a model's view hints."""
    u = np.asarray(up, np.float64)
    u = u / np.linalg.norm(u)
    f = np.asarray(front, np.float64)
    f = f - u * (f @ u)
    f = f / np.linalg.norm(f)
    return np.stack([np.cross(u, f), u, f])


def unique_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges ``(E, 2)`` and, per face side, its edge index ``(F, 3)``."""
    faces = np.asarray(faces, np.int64)
    sides = np.stack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]], 1).reshape(-1, 2)
    sides.sort(axis=1)
    edges, inverse = np.unique(sides, axis=0, return_inverse=True)
    return edges, inverse.reshape(-1, 3)


def volume_and_area(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Enclosed volume (absolute) and surface area of ``(B, V, 3)`` meshes."""
    tri = vertices[:, faces].astype(np.float64)  # (B, F, 3, 3)
    cross = np.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0])
    area = 0.5 * np.linalg.norm(cross, axis=-1).sum(1)
    volume = np.abs(np.einsum("bfi,bfi->b", tri[:, :, 0], np.cross(tri[:, :, 1], tri[:, :, 2]))) / 6.0
    return volume, area


def section_girth(
    coords: np.ndarray, edges: np.ndarray, face_edges: np.ndarray, level: float
) -> float:
    """Girth of one mesh at height ``level``.

    :param coords: ``(V, 3)`` vertex coordinates in the ``right, up, front`` frame
    :returns: convex-hull perimeter of the cut loop enclosing the largest area (0 if no cut)
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import ConvexHull, QhullError

    height = coords[:, 1]
    above = height >= level
    crossing = above[edges[:, 0]] != above[edges[:, 1]]
    if not crossing.any():
        return 0.0
    fc = crossing[face_edges]  # (F, 3)
    two = fc.sum(1) == 2
    if not two.any():
        return 0.0
    pairs = face_edges[two][fc[two]].reshape(-1, 2)  # the two cut edges of each cut face
    ids = np.flatnonzero(crossing)
    local = np.full(len(edges), -1, np.int64)
    local[ids] = np.arange(len(ids))
    a, b = local[pairs[:, 0]], local[pairs[:, 1]]
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(len(ids), len(ids)))
    n_comp, labels = connected_components(graph, directed=False)
    e = edges[ids]
    h0, h1 = height[e[:, 0]], height[e[:, 1]]
    t = (level - h0) / np.where(h1 - h0 == 0, 1e-12, h1 - h0)
    p = coords[e[:, 0]] + t[:, None] * (coords[e[:, 1]] - coords[e[:, 0]])
    p2 = p[:, [0, 2]]
    best_area, best_perimeter = -1.0, 0.0
    for k in range(n_comp):
        pts = p2[labels == k]
        if len(pts) < 3:
            continue
        try:
            hull = ConvexHull(pts)
        except QhullError:
            continue
        if hull.volume > best_area:  # in 2-D, volume is the area and area the perimeter
            best_area, best_perimeter = float(hull.volume), float(hull.area)
    return best_perimeter


def measure_meshes(
    vertices: np.ndarray,
    faces: np.ndarray,
    up: Sequence[float] = (0.0, 1.0, 0.0),
    front: Sequence[float] = (0.0, 0.0, 1.0),
    names: Sequence[str] = tuple(MEASURES),
    topology: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """``(B, len(names))`` float32 measures of ``(B, V, 3)`` meshes (metres, m^2, m^3)."""
    v = np.asarray(vertices, np.float64)
    if v.ndim == 2:
        v = v[None]
    frame = axes(up, front)
    coords = v @ frame.T  # (B, V, 3): right, up, front
    lo, hi = coords.min(1), coords.max(1)
    extent = hi - lo
    out = np.zeros((v.shape[0], len(names)), np.float64)
    need_va = any(n in ("volume", "surface area") for n in names)
    volume, area = volume_and_area(v, faces) if need_va else (None, None)
    edges, face_edges = topology if topology is not None else unique_edges(faces)
    for j, name in enumerate(names):
        if name == "height":
            out[:, j] = extent[:, 1]
        elif name == "width":
            out[:, j] = extent[:, 0]
        elif name == "depth":
            out[:, j] = extent[:, 2]
        elif name == "volume":
            out[:, j] = volume
        elif name == "surface area":
            out[:, j] = area
        elif name in GIRTH_LEVELS:
            frac = GIRTH_LEVELS[name]
            for i in range(v.shape[0]):
                level = lo[i, 1] + frac * extent[i, 1]
                out[i, j] = section_girth(coords[i], edges, face_edges, level)
        else:  # pragma: no cover - names are checked by the scorer
            raise ScorerError(f"unknown measure {name!r}; measures: {', '.join(MEASURES)}")
    return out.astype(np.float32)


class MeasureScorer(Scorer):
    """Geometric measures of the mesh (height, girths, volume...) in metres; no weights needed."""

    name = "measure"
    needs_images = False
    vocabulary = tuple(MEASURES)
    units = {name: unit for name, (unit, _) in MEASURES.items()}
    scale = 1.0

    def __init__(self):
        self.up: tuple[float, ...] = (0.0, 1.0, 0.0)
        self.front: tuple[float, ...] = (0.0, 0.0, 1.0)
        self._faces: np.ndarray | None = None
        self._topology: tuple[np.ndarray, np.ndarray] | None = None

    def bind(self, model: MorphableModel) -> None:
        """Take the model's up and front axes and its faces."""
        self.up, self.front = tuple(model.up), tuple(model.front)
        self._set_faces(model.faces)

    def _set_faces(self, faces: np.ndarray) -> None:
        faces = np.asarray(faces, np.int64)
        if self._faces is None or self._faces.shape != faces.shape or not np.array_equal(self._faces, faces):
            self._faces = faces
            self._topology = unique_edges(faces)

    def embed_samples(self, images=None, vertices=None, faces=None) -> np.ndarray:
        """``(B, 1, M)``: every measure of each mesh (one "view": the mesh itself)."""
        if vertices is None:
            raise ScorerError("the measure scorer scores meshes: pass vertices (B, V, 3), not images")
        if faces is not None:
            self._set_faces(faces)
        if self._faces is None:
            raise ScorerError("the measure scorer needs the mesh faces: call scorer.bind(model) or pass faces")
        v = vertices.detach().cpu().numpy() if hasattr(vertices, "detach") else np.asarray(vertices)
        values = measure_meshes(v, self._faces, self.up, self.front, self.vocabulary, self._topology)
        return values[:, None, :]

    def embed_descriptors(self, descriptors, templates=None) -> np.ndarray:
        """One-hot rows selecting each named measure; ``templates`` are ignored."""
        index = {name: i for i, name in enumerate(self.vocabulary)}
        rows = np.zeros((len(descriptors), len(self.vocabulary)), np.float32)
        for k, word in enumerate(descriptors):
            key = normalise_name(str(word))
            if key not in index:
                raise ScorerError(
                    f"the measure scorer has no measure {word!r}; it knows: {', '.join(self.vocabulary)}"
                )
            rows[k, index[key]] = 1.0
        return rows

    @property
    def options(self) -> dict[str, Any]:
        return {}


#: the measures :func:`measure_torch` computes differentiably (a girth's cut is not differentiable)
DIFFERENTIABLE = ("height", "width", "depth", "volume", "surface area")


def measure_torch(vertices: Any, faces: np.ndarray, names: Sequence[str], up: Sequence[float] = (0.0, 1.0, 0.0),
                  front: Sequence[float] = (0.0, 0.0, 1.0)) -> Any:
    """``(B, len(names))`` measures of ``(B, V, 3)`` torch vertices, differentiable in them, equal
    to :func:`measure_meshes` for the measures in :data:`DIFFERENTIABLE`."""
    import torch

    unknown = [n for n in names if n not in DIFFERENTIABLE]
    if unknown:
        raise ScorerError(f"{unknown[0]!r} cannot be measured differentiably; these can: {', '.join(DIFFERENTIABLE)}")
    frame = torch.as_tensor(axes(up, front), dtype=vertices.dtype)
    coords = vertices @ frame.T  # right, up, front
    extent = coords.amax(1) - coords.amin(1)
    f = torch.as_tensor(np.asarray(faces, np.int64))
    tri = vertices[:, f]  # (B, F, 3, 3)
    cross = torch.linalg.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0], dim=-1)
    columns = []
    for name in names:
        if name == "height":
            columns.append(extent[:, 1])
        elif name == "width":
            columns.append(extent[:, 0])
        elif name == "depth":
            columns.append(extent[:, 2])
        elif name == "volume":
            columns.append((tri[:, :, 0] * torch.linalg.cross(tri[:, :, 1], tri[:, :, 2], dim=-1)).sum((1, 2)).abs() / 6.0)
        else:
            columns.append(0.5 * torch.linalg.norm(cross, dim=-1).sum(1))
    return torch.stack(columns, 1)
