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
  ``calf girth`` 0.19;
- scale-free ratios of those (unit ``ratio``, see :data:`RATIOS`): ``waist to height``,
  ``waist to hip``, ``hip to height``, ``width to height``, ``depth to height`` and ``build
  index`` (volume / height^3). Every absolute measure follows body size; these do not, so a
  ratio slider held while height moves keeps the body's build instead of its girth.

The embeddings hold the base measures (:data:`MEASURES`); a ratio is computed from them when
scored (:meth:`MeasureScorer.scores`), so datasets made before the ratios existed score them too.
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


#: scale-free measure -> (numerator, denominator, power of the denominator, definition)
RATIOS: dict[str, tuple[str, str, int, str]] = {
    "waist to height": ("waist girth", "height", 1, "waist girth / height"),
    "waist to hip": ("waist girth", "hip girth", 1, "waist girth / hip girth"),
    "hip to height": ("hip girth", "height", 1, "hip girth / height"),
    "width to height": ("width", "height", 1, "width (fingertip to fingertip in Anny's pose) / height"),
    "depth to height": ("depth", "height", 1, "depth (back to front) / height"),
    "build index": ("volume", "height", 3, "volume / height^3: how heavily built, whatever the size"),
}

#: every name the scorer knows, base measures first (their order is the embeddings' columns)
VOCABULARY: tuple[str, ...] = (*MEASURES, *RATIOS)
#: every name's unit
UNITS: dict[str, str] = {**{name: unit for name, (unit, _) in MEASURES.items()}, **{name: "ratio" for name in RATIOS}}


def ratio_scores(base: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """``(..., len(names))`` scores from ``(..., len(MEASURES))`` base measures (in
    :data:`MEASURES` order): a base measure is its column, a ratio is computed from two."""
    base = np.asarray(base, np.float64)
    column = {name: base[..., i] for i, name in enumerate(MEASURES)}
    out = []
    for name in names:
        if name in RATIOS:
            top, bottom, power, _ = RATIOS[name]
            out.append(column[top] / np.maximum(column[bottom], 1e-9) ** power)
        else:
            out.append(column[name])
    return np.stack(out, -1) if out else np.zeros((*base.shape[:-1], 0))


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


#: meshes whose volume and area are computed at once: their per-face arrays then stay in the
#: CPU's caches (32 Anny bodies in pieces of 4 took 0.08 s against 0.12 s at once, the same
#: numbers bit for bit: each mesh's sums are its own)
VOLUME_MESHES = 4


def _cross_into(a: Sequence[np.ndarray], b: Sequence[np.ndarray], scratch: np.ndarray) -> tuple[np.ndarray, ...]:
    """The cross product of vectors given as their three component arrays: ``np.cross``'s
    products in its order, on contiguous components, into new arrays through one ``scratch``
    array (``np.cross`` on ``(B, F, 3)`` arrays was most of the time of a batch's measures)."""
    a0, a1, a2 = a
    b0, b1, b2 = b
    out = []
    for u, v, w, z in ((a1, b2, a2, b1), (a2, b0, a0, b2), (a0, b1, a1, b0)):
        c = np.multiply(u, v)
        np.multiply(w, z, out=scratch)
        out.append(np.subtract(c, scratch, out=c))
    return tuple(out)


def volume_and_area(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Enclosed volume (absolute) and surface area of ``(B, V, 3)`` meshes, :data:`VOLUME_MESHES`
    at a time."""
    v = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    if len(v) <= VOLUME_MESHES:
        return _volume_and_area(v, faces)
    parts = [_volume_and_area(v[i : i + VOLUME_MESHES], faces) for i in range(0, len(v), VOLUME_MESHES)]
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def _volume_and_area(v: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    comp = np.ascontiguousarray(np.moveaxis(v, -1, 0))  # (3, B, V)
    p0, p1, p2 = (comp[:, :, faces[:, k]] for k in range(3))  # (3, B, F) each
    scratch = np.empty_like(p0[0])
    cx, cy, cz = _cross_into(p1 - p0, p2 - p0, scratch)
    for c in (cx, cy, cz):  # |c|^2 summed in the order cx^2 + cy^2 + cz^2
        np.multiply(c, c, out=c)
    np.add(cx, cy, out=cx)
    np.add(cx, cz, out=cx)
    area = 0.5 * np.sqrt(cx, out=cx).sum(1)
    dx, dy, dz = _cross_into(p1, p2, scratch)
    for p, d in zip(p0, (dx, dy, dz), strict=True):
        np.multiply(p, d, out=d)
    np.add(dx, dy, out=dx)
    np.add(dx, dz, out=dx)
    volume = np.abs(dx.sum(1)) / 6.0
    return volume, area


def section_girths(
    coords: np.ndarray, edges: np.ndarray, face_edges: np.ndarray, levels: np.ndarray
) -> np.ndarray:
    """Girth of each of ``(B, V, 3)`` meshes at its height ``levels[b]``, all meshes at once.

    The cut of a mesh by a horizontal plane is a set of loops: the edges it crosses, joined
    through the faces it cuts. The girth is the convex-hull perimeter of the loop enclosing the
    largest area (0 where the plane cuts nothing).

    :param coords: vertex coordinates in the ``right, up, front`` frame
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import ConvexHull, QhullError

    B = coords.shape[0]
    out = np.zeros(B, np.float64)
    height = coords[:, :, 1]
    above = height >= np.asarray(levels, np.float64)[:, None]
    crossing = above[:, edges[:, 0]] != above[:, edges[:, 1]]  # (B, E)
    node_b, node_e = np.nonzero(crossing)  # every cut edge of every mesh, mesh by mesh
    if len(node_b) == 0:
        return out
    # a plane cuts none or two of a triangle's edges, so a face is cut where its first or second is
    face_b, face_f = np.nonzero(crossing[:, face_edges[:, 0]] | crossing[:, face_edges[:, 1]])
    sides = face_edges[face_f]  # (cut faces, 3)
    cut = crossing[face_b[:, None], sides]
    pairs = sides[cut].reshape(-1, 2)  # the two cut edges of each cut face, in the face's order
    # each cut edge's number in (node_b, node_e), which np.nonzero gave in row-major order
    flat = node_b * crossing.shape[1] + node_e
    a = np.searchsorted(flat, face_b * crossing.shape[1] + pairs[:, 0])
    b = np.searchsorted(flat, face_b * crossing.shape[1] + pairs[:, 1])
    n = len(node_b)
    _, labels = connected_components(coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n)), directed=False)
    e0, e1 = edges[node_e, 0], edges[node_e, 1]
    c0, c1 = coords[node_b, e0], coords[node_b, e1]
    h0, h1 = c0[:, 1], c1[:, 1]
    level = np.asarray(levels, np.float64)[node_b]
    t = (level - h0) / np.where(h1 - h0 == 0, 1e-12, h1 - h0)
    p2 = (c0 + t[:, None] * (c1 - c0))[:, [0, 2]]
    order = np.argsort(labels, kind="stable")  # each loop's points in cut-edge order
    starts = np.flatnonzero(np.r_[True, labels[order][1:] != labels[order][:-1]])
    stops = np.r_[starts[1:], n]
    # A loop's hull encloses no more than its bounding box: per mesh, loops are tried largest box
    # first, and once a box is smaller than the largest hull found no later loop can win. The
    # girth is the same as trying every loop (the first of equal hulls, in cut-edge order, wins).
    points = p2[order]
    box = ((np.maximum.reduceat(points[:, 0], starts) - np.minimum.reduceat(points[:, 0], starts))
           * (np.maximum.reduceat(points[:, 1], starts) - np.minimum.reduceat(points[:, 1], starts)))
    loop_mesh = node_b[order[starts]]
    best = np.full(B, -1.0)
    first = np.full(B, np.iinfo(np.int64).max)
    for i in np.lexsort((np.arange(len(starts)), -box, loop_mesh)):
        start, stop, mesh = starts[i], stops[i], loop_mesh[i]
        if stop - start < 3 or box[i] < best[mesh]:
            continue
        try:
            hull = ConvexHull(points[start:stop])
        except QhullError:
            continue
        # in 2-D, volume is the area and area the perimeter
        if hull.volume > best[mesh] or (hull.volume == best[mesh] and i < first[mesh]):
            best[mesh], out[mesh], first[mesh] = float(hull.volume), float(hull.area), i
    return out


#: meshes measured at once (see :func:`measure_meshes`)
CHUNK = 32
#: threads a batch of meshes is measured on when the machine's cores are free (numpy's array work
#: releases the GIL: 256 Anny bodies took 1.09 s on two threads against 2.30 s on one, the same
#: measures bit for bit, since each mesh's measures never depend on the others in its chunk)
THREADS = 2


def measure_threads(count: int) -> int:
    """Threads for measuring ``count`` meshes: :data:`THREADS`, at most the cores this process may
    use, one when the cores are taken by other work (:func:`semantify.nets.cores_taken`)."""
    from semantify.nets import cores_taken, usable_cores

    cores = usable_cores()
    if count < 2 or cores < 2 or cores_taken():
        return 1
    return min(THREADS, cores, count)


def measure_meshes(
    vertices: np.ndarray,
    faces: np.ndarray,
    up: Sequence[float] = (0.0, 1.0, 0.0),
    front: Sequence[float] = (0.0, 0.0, 1.0),
    names: Sequence[str] = tuple(MEASURES),
    topology: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """``(B, len(names))`` float32 measures of ``(B, V, 3)`` meshes (metres, m^2, m^3).

    Meshes are measured :data:`CHUNK` at a time: a large batch's per-face arrays leave the CPU's
    caches (256 Anny bodies at once took 3.4x as long as in chunks of 32); the chunks go to
    :func:`measure_threads` threads."""
    v = np.asarray(vertices, np.float64)
    if v.ndim == 2:
        v = v[None]
    topology = topology if topology is not None else unique_edges(faces)
    threads = measure_threads(v.shape[0])
    if v.shape[0] > CHUNK or threads > 1:
        step = min(CHUNK, -(-v.shape[0] // threads))
        parts = [v[i : i + step] for i in range(0, v.shape[0], step)]
        if threads == 1:
            return np.concatenate([_measure_chunk(part, faces, up, front, names, topology) for part in parts])
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(threads) as pool:
            return np.concatenate(list(pool.map(
                lambda part: _measure_chunk(part, faces, up, front, names, topology), parts)))
    return _measure_chunk(v, faces, up, front, names, topology)


def _measure_chunk(v: np.ndarray, faces: np.ndarray, up: Sequence[float], front: Sequence[float],
                   names: Sequence[str], topology: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """:func:`measure_meshes` of at most :data:`CHUNK` meshes, on this thread."""
    frame = axes(up, front)
    coords = v @ frame.T  # (B, V, 3): right, up, front
    lo, hi = coords.min(1), coords.max(1)
    extent = hi - lo
    out = np.zeros((v.shape[0], len(names)), np.float64)
    need_va = any(n in ("volume", "surface area") for n in names)
    volume, area = volume_and_area(v, faces) if need_va else (None, None)
    edges, face_edges = topology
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
            out[:, j] = section_girths(coords, edges, face_edges, lo[:, 1] + GIRTH_LEVELS[name] * extent[:, 1])
        else:  # pragma: no cover - names are checked by the scorer
            raise ScorerError(f"unknown measure {name!r}; measures: {', '.join(MEASURES)}")
    return out.astype(np.float32)


class MeasureScorer(Scorer):
    """Geometric measures of the mesh (height, girths, volume...) in metres; no weights needed."""

    name = "measure"
    needs_images = False
    vocabulary = VOCABULARY
    units = UNITS
    definitions = {**{name: text for name, (_, text) in MEASURES.items()}, **{name: ratio[3] for name, ratio in RATIOS.items()}}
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
        values = measure_meshes(v, self._faces, self.up, self.front, tuple(MEASURES), self._topology)
        return values[:, None, :]

    def _names(self, descriptors) -> list[str]:
        names = [normalise_name(str(word)) for word in descriptors]
        for word, key in zip(descriptors, names, strict=True):
            if key not in self.units:
                raise ScorerError(
                    f"the measure scorer has no measure {word!r}; it knows: {', '.join(self.vocabulary)}"
                )
        return names

    def embed_descriptors(self, descriptors, templates=None) -> np.ndarray:
        """One-hot rows selecting each named base measure; ``templates`` are ignored. A ratio
        is not a linear function of the measures: :meth:`scores` computes it."""
        index = {name: i for i, name in enumerate(MEASURES)}
        rows = np.zeros((len(descriptors), len(MEASURES)), np.float32)
        for k, key in enumerate(self._names(descriptors)):
            if key in RATIOS:
                raise ScorerError(f"{key!r} is a ratio of two measures, not a column of the embeddings; "
                                  "score it with scorer.scores(embeddings, names)")
            rows[k, index[key]] = 1.0
        return rows

    def scores(self, sample_embeddings, descriptors, templates=None) -> np.ndarray:
        """``(B, K)`` measures and ratios of ``(B, views, len(MEASURES))`` embeddings."""
        names = self._names(descriptors)
        emb = np.asarray(sample_embeddings, np.float64)
        if emb.shape[-1] != len(MEASURES):
            raise ScorerError(f"measure embeddings hold {len(MEASURES)} measures, got {emb.shape[-1]} columns")
        return ratio_scores(emb, names).mean(axis=1).astype(np.float32)

    def mesh_scores(self, vertices, faces, descriptors) -> np.ndarray:
        """``(B, K)`` measures and ratios of meshes, measuring only the base measures they need
        (a bundle's three sliders need no girth): the same numbers as :meth:`scores` of
        :meth:`embed_samples`, which measures everything."""
        names = self._names(descriptors)
        needed = {n for name in names for n in ((RATIOS[name][0], RATIOS[name][1]) if name in RATIOS else (name,))}
        base = [n for n in MEASURES if n in needed]
        self._set_faces(faces)
        v = vertices.detach().cpu().numpy() if hasattr(vertices, "detach") else np.asarray(vertices)
        measured = measure_meshes(v, self._faces, self.up, self.front, base, self._topology)
        full = np.zeros((measured.shape[0], 1, len(MEASURES)), np.float32)
        for k, n in enumerate(base):
            full[:, 0, list(MEASURES).index(n)] = measured[:, k]
        return self.scores(full, descriptors)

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
