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

import contextlib
from collections.abc import Iterator, Sequence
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
    if len(sides) == 0:
        return np.zeros((0, 2), np.int64), np.zeros((0, 3), np.int64)
    # each side as one number, (first - lowest) * n + (second - lowest): their order is the
    # pairs' order, and a 1-D unique is ten times faster than np.unique(axis=0) (0.007 against
    # 0.073 s for Anny's 27,420 faces, which every measuring worker binds), with the same edges
    lowest = int(sides.min())
    n = int(sides.max()) - lowest + 1
    if n > 3_000_000_000:  # n * n would not fit in int64
        edges, inverse = np.unique(sides, axis=0, return_inverse=True)
        return edges, inverse.reshape(-1, 3)
    keys, inverse = np.unique((sides[:, 0] - lowest) * n + (sides[:, 1] - lowest), return_inverse=True)
    edges = np.stack([keys // n + lowest, keys % n + lowest], 1)
    return edges, inverse.reshape(-1, 3)


#: meshes whose volume and area are computed at once: their per-face arrays then stay in the
#: CPU's caches (32 Anny bodies in pieces of 4 took 0.08 s against 0.12 s at once, the same
#: numbers bit for bit: each mesh's sums are its own)
VOLUME_MESHES = 4


def _cross_into(a: Sequence[np.ndarray], b: Sequence[np.ndarray], scratch: np.ndarray,
                out: Sequence[np.ndarray]) -> tuple[np.ndarray, ...]:
    """The cross product of vectors given as their three component arrays: ``np.cross``'s
    products in its order, on contiguous components, into the three ``out`` arrays through one
    ``scratch`` array (``np.cross`` on ``(B, F, 3)`` arrays was most of the time of a batch's
    measures). ``out`` may not be ``a`` or ``b``."""
    a0, a1, a2 = a
    b0, b1, b2 = b
    for c, (u, v, w, z) in zip(out, ((a1, b2, a2, b1), (a2, b0, a0, b2), (a0, b1, a1, b0)), strict=True):
        np.multiply(u, v, out=c)
        np.multiply(w, z, out=scratch)
        np.subtract(c, scratch, out=c)
    return tuple(out)


def volume_and_area(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Enclosed volume (absolute) and surface area of ``(B, V, 3)`` meshes, :data:`VOLUME_MESHES`
    at a time, every piece through the same work memory (new arrays for each piece cost the page
    faults of fresh memory: a third of the time)."""
    v = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    work = np.empty(8 * 3 * len(faces) * min(len(v), VOLUME_MESHES))
    volume, area = np.empty(len(v)), np.empty(len(v))
    for i in range(0, len(v), VOLUME_MESHES):
        piece = slice(i, i + VOLUME_MESHES)
        volume[piece], area[piece] = _volume_and_area(v[piece], faces, work)
    return volume, area


def _volume_and_area(v: np.ndarray, faces: np.ndarray, memory: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every per-face array is laid out face by face, the meshes innermost (``(3, F, B)`` in
    memory, used as ``(3, B, F)``): the layout fancy indexing gave them, so each mesh's sums over
    its faces add in the same order, to the same bits."""
    n, count = v.shape[0], len(faces)
    work = memory[: 8 * 3 * count * n].reshape(8, 3, count, n).transpose(0, 1, 3, 2)  # (8, 3, B, F) views
    corners = np.ascontiguousarray(v.transpose(2, 1, 0))  # (3, V, B)
    p0, p1, p2, e1, e2, c, d = (work[k] for k in range(7))
    scratch = work[7, 0]
    for k, p in enumerate((p0, p1, p2)):
        np.take(corners, faces[:, k], axis=1, out=p.transpose(0, 2, 1))
    np.subtract(p1, p0, out=e1)
    np.subtract(p2, p0, out=e2)
    cx, cy, cz = _cross_into(e1, e2, scratch, c)
    for x in (cx, cy, cz):  # |c|^2 summed in the order cx^2 + cy^2 + cz^2
        np.multiply(x, x, out=x)
    np.add(cx, cy, out=cx)
    np.add(cx, cz, out=cx)
    area = 0.5 * np.sqrt(cx, out=cx).sum(1)
    dx, dy, dz = _cross_into(p1, p2, scratch, d)
    for p, x in zip(p0, (dx, dy, dz), strict=True):
        np.multiply(p, x, out=x)
    np.add(dx, dy, out=dx)
    np.add(dx, dz, out=dx)
    volume = np.abs(dx.sum(1)) / 6.0
    return volume, area


class HeightSpans:
    """Where each edge lies in height on a batch of meshes, for finding the edges a cut may cross
    without testing every edge of every mesh: a vertex's height as a fraction of its mesh's
    (``(h - lowest) / extent``), and per edge the least and greatest fraction of its two ends
    over the batch. A plane at fraction ``f`` of a mesh's height can cross only edges whose span
    holds ``f``: on Anny a few hundredths of the edges near a level, not all 41,000."""

    def __init__(self, height: np.ndarray, edges: np.ndarray):
        self.lowest = height.min(1)
        self.extent = height.max(1) - self.lowest
        self.usable = bool(np.all(self.extent > 0) and np.all(np.isfinite(self.extent)))
        if self.usable:
            u = (height - self.lowest[:, None]) / self.extent[:, None]
            low, high = u.min(0), u.max(0)
            self.low = np.minimum(low[edges[:, 0]], low[edges[:, 1]])
            self.high = np.maximum(high[edges[:, 0]], high[edges[:, 1]])

    def candidates(self, levels: np.ndarray) -> np.ndarray | None:
        """Edges (ascending) that may cross the meshes' planes at ``levels``; None: test them all.
        The fractions are computed as the vertices' are (rounding keeps their order), and a
        margin of 1e-9 of the height is added besides."""
        if not self.usable:
            return None
        f = (np.asarray(levels, np.float64) - self.lowest) / self.extent
        return np.flatnonzero((self.low <= f.max() + 1e-9) & (self.high >= f.min() - 1e-9))


def section_girths(
    coords: np.ndarray, edges: np.ndarray, face_edges: np.ndarray, levels: np.ndarray,
    spans: HeightSpans | None = None,
) -> np.ndarray:
    """Girth of each of ``(B, V, 3)`` meshes at its height ``levels[b]``, all meshes at once.

    The cut of a mesh by a horizontal plane is a set of loops: the edges it crosses, joined
    through the faces it cuts. The girth is the convex-hull perimeter of the loop enclosing the
    largest area (0 where the plane cuts nothing). Only the edges the plane may cross
    (:class:`HeightSpans`, made here when not given) and the faces with one of them are tested.

    :param coords: vertex coordinates in the ``right, up, front`` frame
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import ConvexHull, QhullError

    B = coords.shape[0]
    out = np.zeros(B, np.float64)
    height = coords[:, :, 1]
    levels = np.asarray(levels, np.float64)
    count = len(edges)
    spans = spans if spans is not None else HeightSpans(height, edges)
    near = spans.candidates(levels)
    if near is None:
        near = np.arange(count)
    # crossing[b, k]: the plane crosses edge near[k] of mesh b; column len(near): any other edge (never)
    crossing = np.zeros((B, len(near) + 1), bool)
    crossing[:, :-1] = (height[:, edges[near, 0]] >= levels[:, None]) != (height[:, edges[near, 1]] >= levels[:, None])
    column = np.full(count, len(near))
    column[near] = np.arange(len(near))
    node_b, node_k = np.nonzero(crossing)  # every cut edge of every mesh, mesh by mesh, in edge order
    if len(node_b) == 0:
        return out
    node_e = near[node_k]
    # a plane cuts none or two of a triangle's edges, so a face is cut where its first or second
    # is; only faces with one of the near edges can be
    faces_near = np.flatnonzero((column[face_edges[:, 0]] < len(near)) | (column[face_edges[:, 1]] < len(near)))
    first, second = column[face_edges[faces_near, 0]], column[face_edges[faces_near, 1]]
    face_b, face_k = np.nonzero(crossing[:, first] | crossing[:, second])
    sides = face_edges[faces_near[face_k]]  # (cut faces, 3)
    cut = crossing[face_b[:, None], column[sides]]
    pairs = sides[cut].reshape(-1, 2)  # the two cut edges of each cut face, in the face's order
    # each cut edge's number in (node_b, node_e), which np.nonzero gave in row-major order
    flat = node_b * count + node_e
    a = np.searchsorted(flat, face_b * count + pairs[:, 0])
    b = np.searchsorted(flat, face_b * count + pairs[:, 1])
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


def measure_meshes(
    vertices: np.ndarray,
    faces: np.ndarray,
    up: Sequence[float] = (0.0, 1.0, 0.0),
    front: Sequence[float] = (0.0, 0.0, 1.0),
    names: Sequence[str] = tuple(MEASURES),
    topology: tuple[np.ndarray, np.ndarray] | None = None,
    workers: MeasureWorkers | None = None,
) -> np.ndarray:
    """``(B, len(names))`` float32 measures of ``(B, V, 3)`` meshes (metres, m^2, m^3).

    Meshes are measured :data:`CHUNK` at a time: a large batch's per-face arrays leave the CPU's
    caches (256 Anny bodies at once took 3.4x as long as in chunks of 32); the chunks go to
    ``workers`` (worker processes, :class:`MeasureWorkers`) when given, else are measured on this
    thread. Threads of one process do not pay: numpy's many mid-sized arrays wait for each other's
    allocations and page faults (Anny bodies in calls of 32 took 6.2 ms each on two threads, 4.3 ms
    on one). Each mesh's measures are its own, so they have the same bits however the meshes are
    split."""
    topology = topology if topology is not None else unique_edges(faces)
    if workers is not None and np.ndim(vertices) == 3 and len(vertices) > 1:
        return workers.measure(vertices, faces, up, front, names, topology)
    v = np.asarray(vertices, np.float64)
    if v.ndim == 2:
        v = v[None]
    if v.shape[0] > CHUNK:
        return np.concatenate([_measure_chunk(v[i : i + CHUNK], faces, up, front, names, topology)
                               for i in range(0, v.shape[0], CHUNK)])
    return _measure_chunk(v, faces, up, front, names, topology)


def _measure_chunk(v: np.ndarray, faces: np.ndarray, up: Sequence[float], front: Sequence[float],
                   names: Sequence[str], topology: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """:func:`measure_meshes` of at most :data:`CHUNK` meshes, on this thread."""
    frame = axes(up, front)
    coords = v @ frame.T  # (B, V, 3): right, up, front
    # the extremes over each mesh's vertices, axis by axis: reduced along a contiguous copy (3 rows
    # per mesh), ten times quicker than along the interleaved axis 1 (a tenth of all measuring)
    rows = np.ascontiguousarray(coords.transpose(0, 2, 1))
    lo, hi = rows.min(2), rows.max(2)
    extent = hi - lo
    out = np.zeros((v.shape[0], len(names)), np.float64)
    need_va = any(n in ("volume", "surface area") for n in names)
    volume, area = volume_and_area(v, faces) if need_va else (None, None)
    edges, face_edges = topology
    spans = HeightSpans(coords[:, :, 1], edges) if any(n in GIRTH_LEVELS for n in names) else None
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
            out[:, j] = section_girths(coords, edges, face_edges, lo[:, 1] + GIRTH_LEVELS[name] * extent[:, 1], spans)
        else:  # pragma: no cover - names are checked by the scorer
            raise ScorerError(f"unknown measure {name!r}; measures: {', '.join(MEASURES)}")
    return out.astype(np.float32)


#: worker processes of a large measuring job (:class:`MeasureWorkers`): numpy's work on a chunk
#: of meshes is many mid-sized arrays, whose allocations and page faults threads of one process
#: wait for each other on (256 Anny bodies took 1.88 s on two threads against 2.05 s on one);
#: two processes measured them in 1.05 s
PROCESSES = 2
#: the fewest meshes a job (:meth:`MeasureScorer.parallel`) must measure for worker processes
#: to pay for their start (each imports numpy and scipy: about a second of CPU)
PROCESS_MIN_MESHES = 1000


def _send(stream, header: dict[str, Any], arrays: Sequence[np.ndarray] = ()) -> None:
    """One message on a worker's pipe: a JSON header (the arrays' dtypes and shapes), then the
    arrays' bytes, each with its length first."""
    import json
    import struct

    header = {**header, "arrays": [[a.dtype.str, list(a.shape)] for a in arrays]}
    text = json.dumps(header).encode()
    stream.write(struct.pack("<Q", len(text)) + text)
    for a in arrays:
        stream.write(memoryview(np.ascontiguousarray(a)).cast("B"))
    stream.flush()


def _receive(stream) -> tuple[dict[str, Any], list[np.ndarray]] | None:
    """The message :func:`_send` wrote (None at the end of the stream): plain numbers only,
    nothing that runs code when read."""
    import json
    import struct

    size = stream.read(8)
    if len(size) < 8:
        return None
    header = json.loads(_read_exactly(stream, struct.unpack("<Q", size)[0]))
    arrays = []
    for dtype, shape in header.pop("arrays"):
        a = np.empty(shape, np.dtype(dtype))
        if a.nbytes:
            view = memoryview(a).cast("B")
            got = 0
            while got < a.nbytes:
                n = stream.readinto(view[got:])
                if not n:
                    raise EOFError("a measuring worker's pipe ended inside a message")
                got += n
        arrays.append(a)
    return header, arrays


def _read_exactly(stream, n: int) -> bytes:
    data = stream.read(n)
    if len(data) < n:
        raise EOFError("a measuring worker's pipe ended inside a message")
    return data


def worker_main() -> None:
    """A measuring worker process (:class:`MeasureWorkers`): reads a mesh (its faces and edges),
    then chunks of its vertices, from stdin, and writes each chunk's measures to stdout, until
    stdin ends. Ctrl-C is the job's to handle: the job stops its workers."""
    import os
    import signal
    import sys
    import traceback

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    code = 0
    try:
        _serve(sys.stdin.buffer, sys.stdout.buffer)
    except (OSError, EOFError):  # the job closed the pipes: it has stopped, or was stopped
        pass
    except BaseException:  # noqa: BLE001 - a bug: said on stderr, and the job measures here instead
        traceback.print_exc()
        code = 1
    os._exit(code)  # nothing to flush into a closed pipe


def _serve(stdin, stdout) -> None:
    mesh = None
    while (message := _receive(stdin)) is not None:
        header, arrays = message
        if header["kind"] == "mesh":
            faces, edges, face_edges = arrays
            mesh = (faces, (edges, face_edges))
            continue
        try:
            if mesh is None:
                raise ScorerError("a measuring worker was sent vertices before its mesh")
            out = _measure_chunk(np.asarray(arrays[0], np.float64), mesh[0], header["up"], header["front"],
                                 header["names"], mesh[1])
            _send(stdout, {"ok": True}, [out])
        except Exception as exc:  # noqa: BLE001 - told to the job, which raises it
            _send(stdout, {"ok": False, "error": f"{type(exc).__name__}: {exc}"})


class MeasureWorkers:
    """``count`` worker processes that measure chunks of meshes, for a job of many batches (see
    :meth:`MeasureScorer.parallel`); the caller's thread waits while they measure.

    Each is a fresh interpreter (``python -c`` running :func:`worker_main`): it copies nothing
    of this process (threads, torch, the caller's script), and the pipes carry only arrays'
    bytes and JSON headers. A worker is sent the mesh's faces and edges once, then only vertices.
    A worker that stops is replaced by measuring here (the same measures). Use as a ``with``
    block, or call :meth:`close`."""

    def __init__(self, count: int = PROCESSES):
        import subprocess
        import sys
        from pathlib import Path

        from semantify.nets import add_helper_process

        root = str(Path(__file__).resolve().parents[2])  # the folder that holds the semantify package
        code = f"import sys; sys.path.insert(0, {root!r}); from semantify.scoring.measure import worker_main; worker_main()"
        self._procs: list[subprocess.Popen] = []
        self._meshes: list[int | None] = []  # the mesh each worker has (see _mesh_key)
        self._mesh: tuple[np.ndarray, tuple[np.ndarray, np.ndarray]] | None = None
        self._mesh_key = 0
        try:
            for _ in range(max(1, int(count))):
                proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
                add_helper_process(proc.pid)
                self._procs.append(proc)
                self._meshes.append(None)
        except BaseException:
            self.close()
            raise

    @property
    def count(self) -> int:
        """Workers still running."""
        return sum(p is not None for p in self._procs)

    def _key(self, faces: np.ndarray, topology: tuple[np.ndarray, np.ndarray]) -> int:
        """The number of this mesh (the same objects as the last call's keep their number)."""
        if self._mesh is None or self._mesh[0] is not faces or self._mesh[1] is not topology:
            self._mesh, self._mesh_key = (faces, topology), self._mesh_key + 1
        return self._mesh_key

    def measure(self, vertices: np.ndarray, faces: np.ndarray, up, front, names,
                topology: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """:func:`measure_meshes` of ``(B, V, 3)`` vertices, in chunks of at most :data:`CHUNK`
        meshes, each sent to the next free worker."""
        import selectors

        key = self._key(faces, topology)
        vertices = np.asarray(vertices)  # as given: float32 vertices travel as float32
        step = min(CHUNK, -(-len(vertices) // max(1, self.count)))
        parts = [vertices[i : i + step] for i in range(0, len(vertices), step)]
        header = {"kind": "vertices", "up": [float(x) for x in up], "front": [float(x) for x in front],
                  "names": list(names)}
        results: list[np.ndarray | None] = [None] * len(parts)
        todo = list(range(len(parts)))[::-1]
        busy: dict[int, int] = {}  # worker -> part
        with selectors.DefaultSelector() as waiting:
            while todo or busy:
                for w in range(len(self._procs)):
                    if todo and w not in busy and self._procs[w] is not None:
                        part = todo.pop()
                        if self._start(w, key, header, parts[part]):
                            busy[w] = part
                            waiting.register(self._procs[w].stdout, selectors.EVENT_READ, w)
                        else:
                            todo.append(part)
                if not busy:  # no worker left: the rest is measured here
                    for part in todo:
                        results[part] = _measure_chunk(np.asarray(parts[part], np.float64), faces, up, front,
                                                       names, topology)
                    todo = []
                    break
                for event, _ in waiting.select():
                    w = event.data
                    waiting.unregister(event.fileobj)
                    part = busy.pop(w)
                    results[part] = self._finish(w)
                    if results[part] is None:  # the worker stopped: its part is done by another, or here
                        todo.append(part)
        return np.concatenate(results)

    def _start(self, w: int, key: int, header: dict[str, Any], part: np.ndarray) -> bool:
        """Send worker ``w`` its part (and the mesh first, when it has another); False when it stopped."""
        proc = self._procs[w]
        try:
            if self._meshes[w] != key:
                faces, (edges, face_edges) = self._mesh
                _send(proc.stdin, {"kind": "mesh"}, [np.asarray(faces, np.int64), edges, face_edges])
                self._meshes[w] = key
            _send(proc.stdin, header, [part])
            return True
        except OSError:  # a broken pipe: the worker has stopped
            self._drop(w)
            return False

    def _finish(self, w: int) -> np.ndarray | None:
        """Worker ``w``'s measures of its part; None when it stopped. A worker's error is raised."""
        try:
            message = _receive(self._procs[w].stdout)
        except (OSError, EOFError, ValueError):
            message = None
        if message is None:
            self._drop(w)
            return None
        header, arrays = message
        if not header.get("ok"):  # a bug, not a stopped worker: the others' replies are dropped with them
            self.close()
            raise ScorerError(f"measuring failed in a worker process: {header.get('error')}")
        return arrays[0]

    def _drop(self, w: int) -> None:
        proc, self._procs[w] = self._procs[w], None
        if proc is not None:
            _stop(proc)

    def close(self) -> None:
        """Stop the workers (each ends when its input does) and wait for them."""
        for proc in self._procs:
            if proc is not None:
                _stop(proc)
        self._procs = []

    def __enter__(self) -> MeasureWorkers:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _stop(proc) -> None:
    """End a worker: its input closed, then a moment to finish its chunk, then killed."""
    import subprocess

    from semantify.nets import remove_helper_process

    for stream in (proc.stdin, proc.stdout):
        try:
            stream.close()
        except OSError:
            pass
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    remove_helper_process(proc.pid)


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
        self._workers: MeasureWorkers | None = None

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
        values = measure_meshes(v, self._faces, self.up, self.front, tuple(MEASURES), self._topology, self._workers)
        return values[:, None, :]

    @contextlib.contextmanager
    def parallel(self, samples: int) -> Iterator[None]:
        """Inside it, batches are measured in :data:`PROCESSES` worker processes
        (:class:`MeasureWorkers`) when there are at least :data:`PROCESS_MIN_MESHES` samples to
        measure and the cores are free when it starts; the same measures, bit for bit."""
        from semantify.nets import cores_taken, usable_cores

        count = min(PROCESSES, usable_cores())
        if self._workers is not None or int(samples) < PROCESS_MIN_MESHES or count < 2 or cores_taken():
            yield
            return
        self._workers = MeasureWorkers(count)
        try:
            yield
        finally:
            workers, self._workers = self._workers, None
            workers.close()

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
        measured = measure_meshes(v, self._faces, self.up, self.front, base, self._topology, self._workers)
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
