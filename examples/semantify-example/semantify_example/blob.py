"""The blob: an icosphere whose vertices move along three smooth fields (stretch, flatten, dent)."""

from __future__ import annotations

import numpy as np

from semantify.errors import InputError
from semantify.interfaces import CoefficientSpace, MorphableModel
from semantify.models.sampling import ClippedNormal


def icosphere(subdivisions: int = 3) -> tuple[np.ndarray, np.ndarray]:
    t = (1 + 5**0.5) / 2
    v = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t),
         (0, -1, -t), (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    f = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4),
         (11, 10, 2), (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8),
         (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    verts = [np.asarray(p, float) / np.linalg.norm(p) for p in v]
    faces = f
    for _ in range(subdivisions):
        cache: dict[tuple[int, int], int] = {}

        def mid(a, b, cache=cache):
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        new = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new
    return np.asarray(verts, np.float32) * 0.5, np.asarray(faces, np.int64)


class BlobModel(MorphableModel):
    """A 1 m sphere with three deformation fields: stretch (up), flatten (front), dent (top)."""

    name = "blob"
    homepage = "examples/semantify-example"

    def __init__(self, subdivisions: int = 3):
        self.subdivisions = int(subdivisions)
        if not 0 <= self.subdivisions <= 7:  # each one makes four times the faces: 7 is 163,842 vertices
            raise InputError(f"the blob model's subdivisions must be from 0 to 7, not {self.subdivisions}")
        self.v_template, self._faces = icosphere(self.subdivisions)
        x, y, z = self.v_template.T
        stretch = np.stack([np.zeros_like(y), y, np.zeros_like(y)], 1)
        flatten = np.stack([np.zeros_like(z), np.zeros_like(z), -z], 1)
        dent = np.stack([np.zeros_like(y), -np.clip(y, 0, None) ** 4, np.zeros_like(y)], 1)
        self.shapedirs = (np.stack([stretch, flatten, dent], -1) * 0.1).astype(np.float32)  # (V, 3, 3)

    @property
    def faces(self):
        return self._faces

    @property
    def spaces(self):
        return {"shape": CoefficientSpace("shape", 3, ClippedNormal(3, k=2.0), ("stretch", "flatten", "dent"))}

    @property
    def options(self):
        return {"subdivisions": self.subdivisions}

    def _vertices(self, coefficients, pose=None):
        import torch

        dirs = torch.from_numpy(self.shapedirs)
        return torch.from_numpy(self.v_template)[None] + torch.einsum("vck,bk->bvc", dirs, coefficients["shape"])
