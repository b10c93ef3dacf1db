"""``toy``: a procedurally made capsule "figure" with a few orthonormal deformation bases.

It needs no files and is fully deterministic, so the whole pipeline can run and be tested
anywhere. The figure stands 1.7 m tall along +y and faces +z. Its bases are local, like the
regions a body model's components move:

- ``shape`` (4): height (vertical stretch), shoulder girth (upper trunk), hip girth (lower
  trunk), belly (a forward bump at mid height);
- ``expression`` (2): nose (a forward bump on the head), head height (the head cap stretched).

The bases are orthonormal as flattened ``(V*3)`` vectors, then scaled so that one unit moves
the most-moved vertex by ``SCALE`` metres: one unit of a coefficient is one standard deviation.
"""

from __future__ import annotations

import hashlib
from functools import cached_property, lru_cache

import numpy as np

from semantify.errors import InputError
from semantify.hookspecs import hookimpl
from semantify.interfaces import CoefficientSpace, MorphableModel
from semantify.models.sampling import ClippedNormal

HEIGHT = 1.7
RADIUS = 0.22
SCALE = {"shape": 0.06, "expression": 0.03}
SHAPE_LABELS = ("height", "shoulder girth", "hip girth", "belly")
EXPRESSION_LABELS = ("nose", "head height")


def capsule(rings: int = 48, segments: int = 40, height: float = HEIGHT, radius: float = RADIUS):
    """Vertices and faces of a closed capsule along +y, from y=0 to ``height``, with a neck."""
    ys = np.linspace(0.0, 1.0, rings)
    profile = []
    for t in ys:
        # body radius profile: round feet, trunk, a narrowing neck, a round head
        trunk = radius * np.sqrt(max(0.0, 1 - ((t - 0.42) / 0.44) ** 2)) if t < 0.8 else 0.0
        head = 0.11 * np.sqrt(max(0.0, 1 - ((t - 0.91) / 0.09) ** 2)) if t > 0.8 else 0.0
        profile.append(max(trunk, head, 0.0))
    profile = np.asarray(profile)
    profile[0] = profile[-1] = 0.0
    verts = [np.array([0.0, 0.0, 0.0])]
    for i in range(1, rings - 1):
        for j in range(segments):
            a = 2 * np.pi * j / segments
            r = max(profile[i], 0.035)
            verts.append(np.array([r * np.sin(a), ys[i] * height, r * np.cos(a)]))
    verts.append(np.array([0.0, height, 0.0]))
    verts = np.asarray(verts)
    faces = []
    top = len(verts) - 1

    def ring(i, j):
        return 1 + (i - 1) * segments + (j % segments)

    for j in range(segments):
        faces.append([0, ring(1, j + 1), ring(1, j)])
        faces.append([top, ring(rings - 2, j), ring(rings - 2, j + 1)])
    for i in range(1, rings - 2):
        for j in range(segments):
            a, b, c, d = ring(i, j), ring(i, j + 1), ring(i + 1, j), ring(i + 1, j + 1)
            faces.append([a, b, d])
            faces.append([a, d, c])
    return verts.astype(np.float64), np.asarray(faces, np.int64)


def _bases(v: np.ndarray) -> dict[str, np.ndarray]:
    y = v[:, 1] / HEIGHT
    radial = np.stack([v[:, 0], np.zeros(len(v)), v[:, 2]], 1)
    radial_n = radial / np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-9)
    zeros = np.zeros_like(v)

    def smooth_band(lo, hi, soft=0.04):
        return np.clip((y - lo) / soft, 0, 1) * np.clip((hi - y) / soft, 0, 1)

    height = zeros.copy()
    height[:, 1] = v[:, 1]
    shoulders = radial_n * smooth_band(0.5, 0.78)[:, None]
    hips = radial_n * smooth_band(0.12, 0.45)[:, None]
    front = np.clip(v[:, 2] / RADIUS, 0, None)
    belly = zeros.copy()
    belly[:, 2] = front * np.exp(-(((y - 0.5) / 0.06) ** 2))
    nose = zeros.copy()
    nose[:, 2] = np.clip(v[:, 2] / 0.11, 0, None) ** 4 * np.exp(-(((y - 0.9) / 0.025) ** 2))
    head = zeros.copy()
    head[:, 1] = np.clip((y - 0.84) / 0.16, 0, None) * HEIGHT * 0.16
    return {"shape": np.stack([height, shoulders, hips, belly]), "expression": np.stack([nose, head])}


def orthonormal(bases: np.ndarray) -> np.ndarray:
    """Gram-Schmidt on flattened bases, keeping each one's direction and order."""
    flat = bases.reshape(len(bases), -1)
    q, r = np.linalg.qr(flat.T)
    q = q * np.sign(np.diag(r))
    return q.T.reshape(bases.shape)


@lru_cache(maxsize=8)
def _toy_arrays(rings: int, segments: int) -> tuple[np.ndarray, ...]:
    """The toy's template ``(V, 3)``, faces ``(F, 3)``, shape ``(V, 3, 4)`` and expression
    ``(V, 3, 2)`` directions, made once per mesh size (13 ms each; a command builds the toy
    several times, the suite hundreds); read-only, :class:`ToyModel` copies them."""
    verts, faces = capsule(rings, segments)
    dirs = {}
    for space, b in _bases(verts).items():
        q = orthonormal(b)
        peak = np.linalg.norm(q, axis=2).max(axis=1)  # the most-moved vertex per basis
        dirs[space] = (q / peak[:, None, None] * SCALE[space]).astype(np.float32)
    arrays = (verts.astype(np.float32), faces, np.ascontiguousarray(dirs["shape"].transpose(1, 2, 0)),
              np.ascontiguousarray(dirs["expression"].transpose(1, 2, 0)))
    for a in arrays:
        a.flags.writeable = False
    return arrays


class ToyModel(MorphableModel):
    """A deterministic capsule figure with shape (4) and expression (2) spaces; no files needed."""

    name = "toy"
    homepage = "built in"

    def __init__(self, rings: int = 48, segments: int = 40, model_path: str | None = None):
        # model_path is accepted (and unused) so the toy takes the options every model takes
        self._rings, self._segments = int(rings), int(segments)
        for option, value in (("rings", self._rings), ("segments", self._segments)):
            if not 4 <= value <= 512:  # the mesh has rings x segments vertices
                raise InputError(f"the toy model's {option} must be from 4 to 512, not {value}")
        # each model its own arrays (a caller may change them), copied from the ones made once
        self.v_template, self._faces, self.shapedirs, self.exprdirs = (
            a.copy() for a in _toy_arrays(self._rings, self._segments))

    @property
    def faces(self) -> np.ndarray:
        return self._faces

    @cached_property
    def spaces(self) -> dict[str, CoefficientSpace]:
        return {
            "shape": CoefficientSpace("shape", 4, ClippedNormal(4, k=2.0), SHAPE_LABELS,
                                      description="height, shoulder girth, hip girth, belly"),
            "expression": CoefficientSpace("expression", 2, ClippedNormal(2, k=4.0), EXPRESSION_LABELS,
                                           description="nose, head height"),
        }

    @property
    def options(self):
        return {"rings": self._rings, "segments": self._segments}

    @property
    def file_hash(self) -> str:
        h = hashlib.sha256(self.v_template.tobytes())
        h.update(self.shapedirs.tobytes())
        h.update(self.exprdirs.tobytes())
        return "sha256:" + h.hexdigest()[:16]

    def _vertices(self, coefficients, pose=None):
        import torch

        v = torch.from_numpy(self.v_template)[None]
        v = v + torch.einsum("vck,bk->bvc", torch.from_numpy(self.shapedirs), coefficients["shape"])
        v = v + torch.einsum("vck,bk->bvc", torch.from_numpy(self.exprdirs), coefficients["expression"])
        return v


@hookimpl
def register_models(register):
    register("toy", ToyModel, summary="built-in capsule figure with 4 shape and 2 expression bases")
