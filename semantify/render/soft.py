"""``soft``: a batched z-buffer rasteriser in torch, for machines without OpenGL.

The triangles of every image in a batch are grouped by the size of their bounding box, and each
group is tested on a dense grid of its boxes' pixel centres (a few tens of thousands at a time,
so the arrays stay in the processor's cache); barycentric coordinates decide which lie inside,
and ``scatter_reduce(amin)`` over ``(depth, triangle)`` keys keeps the nearest triangle per
pixel. Only the pixels drawn are shaded. Shading is smooth (interpolated vertex normals) and
two-sided, with a key, a fill and an ambient light fixed to the camera, and optional
supersampling (``antialias=2`` renders at twice the size and averages).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from semantify.errors import RendererError
from semantify.interfaces import Renderer
from semantify.render import AMBIENT, DEFAULT_BACKGROUND, DEFAULT_COLOR, FILL_LIGHT, KEY_LIGHT, vertex_batch
from semantify.render.camera import Camera

_FACE_BITS = 32
_DEPTH_LEVELS = 2**30


def vertex_normals(vertices, faces):
    """Area-weighted unit vertex normals of ``(B, V, 3)`` torch vertices and ``(F, 3)`` faces."""
    import torch

    tri = vertices[:, faces]  # (B, F, 3, 3)
    fn = torch.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0], dim=-1)
    vn = torch.zeros_like(vertices)
    for k in range(3):
        vn.index_add_(1, faces[:, k], fn)
    return torch.nn.functional.normalize(vn, dim=-1, eps=1e-12)


def project(vertices, camera: Camera, size: int):
    """Pixel x, y (0 at the top-left corner), NDC depth and camera-space coordinates of ``(B, V, 3)``."""
    import torch

    w2c = torch.as_tensor(camera.world_to_camera(), dtype=torch.float32)
    proj = torch.as_tensor(camera.projection(1.0), dtype=torch.float32)
    cam = vertices @ w2c[:3, :3].T + w2c[:3, 3]
    clip = cam @ proj[:3, :3].T + proj[:3, 3]
    wc = (cam @ proj[3, :3]) + proj[3, 3]
    wc = torch.where(wc.abs() < 1e-9, torch.full_like(wc, 1e-9), wc)
    ndc = clip / wc[..., None]
    px = (ndc[..., 0] + 1) * 0.5 * size
    py = (1 - ndc[..., 1]) * 0.5 * size
    return px, py, ndc[..., 2], wc


def plane_coefficients(tx, ty, tz, x_origin, y_origin):
    """Per triangle, the linear functions ``a*x + b*y + c`` of its barycentric weights and depth.

    Coordinates are taken relative to ``(x_origin, y_origin)`` (each triangle's bounding-box
    corner) so that float32 keeps sub-pixel precision. Returns ``(..., 4, 3)``: rows ``w0, w1,
    w2, z`` with columns ``a, b, c``, and a mask of non-degenerate triangles.
    """
    import torch

    x = tx.double() - x_origin.double()[..., None]
    y = ty.double() - y_origin.double()[..., None]
    x0, x1, x2 = x.unbind(-1)
    y0, y1, y2 = y.unbind(-1)
    area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    ok = area.abs() > 1e-9
    inv = 1.0 / torch.where(ok, area, torch.ones_like(area))
    a0, b0, c0 = (y1 - y2) * inv, (x2 - x1) * inv, (x1 * y2 - x2 * y1) * inv
    a1, b1, c1 = (y2 - y0) * inv, (x0 - x2) * inv, (x2 * y0 - x0 * y2) * inv
    a2, b2, c2 = -(a0 + a1), -(b0 + b1), 1 - (c0 + c1)
    z = tz.double()
    az = a0 * z[..., 0] + a1 * z[..., 1] + a2 * z[..., 2]
    bz = b0 * z[..., 0] + b1 * z[..., 1] + b2 * z[..., 2]
    cz = c0 * z[..., 0] + c1 * z[..., 1] + c2 * z[..., 2]
    out = torch.empty((*area.shape, 4, 3))
    for i, row in enumerate(((a0, b0, c0), (a1, b1, c1), (a2, b2, c2), (az, bz, cz))):
        for j, value in enumerate(row):
            out[..., i, j] = value  # rounded to float32 as .float() would
    return out, ok


class Planes(NamedTuple):
    """The drawn triangles' planes, as :func:`nearest_faces` returns them: ``coef (K, 4, 3)``
    (:func:`plane_coefficients`, relative to each box's corner), ``slot (N * F,)`` (the row of
    ``coef`` of image ``i``'s triangle ``t`` at ``i * F + t``; -1 for one never drawn), the
    boxes' corners ``xmin, ymin (N * F,)`` and ``F``, the triangles of one image."""

    coef: Any
    slot: Any
    xmin: Any
    ymin: Any
    per_image: int


#: bounding-box sides (pixels) that triangles are grouped by: a triangle is tested on the pixel
#: centres of the smallest listed width x height that holds its box (at most 1.25x it per side)
_BOX_SIDES = (1, 2, 3, 4, 5, 6, 7, 8, 10, 12, 14, 16, 20, 24, 28, 32)
#: candidate pixels tested at once: their arrays stay in the processor's cache
SLICE_FRAGMENTS = 1 << 15


def _box_sides(size: int):
    import torch

    sides = list(_BOX_SIDES)
    while sides[-1] < size:
        sides.append(sides[-1] + sides[-1] // 4)
    return torch.tensor(sides)


def nearest_faces(px, py, depth, faces, height: int, width: int, max_fragments: int = SLICE_FRAGMENTS):
    """Nearest triangle per pixel for ``N`` images of one mesh topology: ``face (N, H, W)`` int64
    (-1 where nothing is drawn), and the drawn triangles' :class:`Planes`, which
    :func:`hit_barycentric` reads.

    :param px, py, depth: ``(N, V)`` pixel coordinates and NDC depth (-1 near, 1 far)
    :param faces: ``(F, 3)`` int64 torch tensor
    :param max_fragments: candidate pixels tested at once (memory, not the result)

    Triangles are grouped by the size of their bounding box; a group's triangles are tested on
    a dense ``(triangles, rows, columns)`` grid of pixel centres at once (broadcast products, no
    per-pixel gathers), and each pixel inside keeps the nearest ``(depth, triangle)`` key with
    one ``scatter_reduce(amin)``: exact integers, so neither the grouping nor the slicing
    changes a pixel.
    """
    import torch

    n, f = px.shape[0], faces.shape[0]
    corners = faces.reshape(-1)
    tx, ty, tz = (a.index_select(1, corners).reshape(n, f, 3) for a in (px, py, depth))  # (N, F, 3)
    xmin = torch.ceil(_least(tx) - 0.5).clamp(0, width - 1).long()
    xmax = torch.floor(_most(tx) - 0.5).clamp(-1, width - 1).long()
    ymin = torch.ceil(_least(ty) - 0.5).clamp(0, height - 1).long()
    ymax = torch.floor(_most(ty) - 0.5).clamp(-1, height - 1).long()
    bw, bh = (xmax - xmin + 1).clamp(min=0).reshape(-1), (ymax - ymin + 1).clamp(min=0).reshape(-1)
    xmin, ymin = xmin.reshape(-1), ymin.reshape(-1)
    # triangles whose box holds a pixel centre, within the depth range, and not degenerate
    some = torch.nonzero((bw > 0) & (bh > 0) & (_least(tz) <= 1).reshape(-1) & (_most(tz) >= -1).reshape(-1))
    some = some.squeeze(1)  # image * F + face
    coef, ok = plane_coefficients(*(t.reshape(-1, 3)[some] for t in (tx, ty, tz)), xmin[some], ymin[some])
    kept, coef = some[ok], coef[ok]
    slot = torch.full((n * f,), -1, dtype=torch.long)
    slot[kept] = torch.arange(len(kept))
    empty = torch.iinfo(torch.long).max
    zbuf = torch.full((n * height * width,), empty, dtype=torch.long)
    if len(kept):
        sides = _box_sides(max(height, width))
        kbw, kbh = bw[kept], bh[kept]
        group = torch.searchsorted(sides, kbh) * len(sides) + torch.searchsorted(sides, kbw)
        order = torch.argsort(group, stable=True)
        kept, group, kbw, kbh = kept[order], group[order], kbw[order], kbh[order]
        planes = coef.reshape(-1, 12)[order].T.contiguous()  # (12, K): one row per coefficient
        image = torch.div(kept, f, rounding_mode="floor")
        face_id = kept - image * f
        corner = (image * height + ymin[kept]) * width + xmin[kept]
        ids, sizes = torch.unique_consecutive(group, return_counts=True)
        side, start = sides.tolist(), 0
        for gid, count in zip(ids.tolist(), sizes.tolist(), strict=True):
            gh, gw = side[gid // len(side)], side[gid % len(side)]
            _draw_group(zbuf, planes, kbw, kbh, corner, face_id, start, start + count, gh, gw, width,
                        max(1, int(max_fragments) // (gh * gw)))
            start += count
    face = torch.where(zbuf == empty, torch.full_like(zbuf, -1), zbuf & ((1 << _FACE_BITS) - 1))
    return face.reshape(n, height, width), Planes(coef, slot, xmin, ymin, f)


def _least(t):
    """The smallest of each triangle's three values, ``(..., 3) -> (...)``."""
    import torch

    return torch.minimum(torch.minimum(t[..., 0], t[..., 1]), t[..., 2])


def _most(t):
    """The largest of each triangle's three values, ``(..., 3) -> (...)``."""
    import torch

    return torch.maximum(torch.maximum(t[..., 0], t[..., 1]), t[..., 2])


def _weighted(values, w):
    """``sum_k values[:, k] * w[:, k]`` over a triangle's three corners, in that order."""
    p = values * w
    return p[:, 0] + p[:, 1] + p[:, 2]


def _draw_group(zbuf, planes, bw, bh, corner, face_id, first, stop, gh, gw, width, per_slice):
    """Triangles ``first:stop`` (boxes of at most ``gh`` x ``gw`` pixels) into ``zbuf``,
    ``per_slice`` triangles at a time."""
    import torch

    fx = torch.arange(gw).float() + 0.5  # pixel centres, relative to each box's corner
    fy = (torch.arange(gh).float() + 0.5)[:, None]
    gx, gy = torch.arange(gw), torch.arange(gh)[:, None]
    cells = gh * gw
    for a in range(first, stop, per_slice):
        b = min(a + per_slice, stop)
        c = planes[:, a:b, None, None]  # (12, T, 1, 1)
        inside = (c[0] * fx + c[1] * fy + c[2]) >= -1e-5
        inside &= (c[3] * fx + c[4] * fy + c[5]) >= -1e-5
        inside &= (c[6] * fx + c[7] * fy + c[8]) >= -1e-5
        z = c[9] * fx + c[10] * fy + c[11]  # (T, gh, gw)
        inside &= (z >= -1) & (z <= 1)
        inside &= gx < bw[a:b, None, None]
        inside &= gy < bh[a:b, None, None]
        at = torch.nonzero(inside.reshape(-1)).squeeze(1)
        tri = torch.div(at, cells, rounding_mode="floor")
        cell = at - tri * cells
        row = torch.div(cell, gw, rounding_mode="floor")
        tri += a
        pixel = corner[tri] + row * width + (cell - row * gw)
        zq = ((z.reshape(-1)[at] + 1) * 0.5 * (_DEPTH_LEVELS - 1)).long()
        zbuf.scatter_reduce_(0, pixel, (zq << _FACE_BITS) | face_id[tri], reduce="amin")


def hit_barycentric(hits, image, fid, planes: Planes, height: int, width: int):
    """Barycentric weights ``(P, 3)`` of drawn pixels in their triangles: ``hits`` are the pixels'
    flat indices in ``face (N, height, width)``, ``image`` and ``fid`` their image and triangle."""
    import torch

    pixel = hits - image * (height * width)
    yy = torch.div(pixel, width, rounding_mode="floor")
    xx = pixel - yy * width
    tri = image * planes.per_image + fid
    pts = torch.stack([(xx - planes.xmin[tri]).float() + 0.5, (yy - planes.ymin[tri]).float() + 0.5,
                       torch.ones(len(tri))], -1)
    weights = planes.coef[:, :3].reshape(-1, 3, 3)[planes.slot[tri]]
    b = torch.einsum("mij,mj->mi", weights, pts).clamp(0, 1)
    return b / (b[:, 0] + b[:, 1] + b[:, 2]).clamp(min=1e-12)[:, None]


def shade(normals, colors, light_dirs: Sequence[tuple[Sequence[float], float]], ambient: float):
    """Two-sided Lambert shading of camera-space unit normals ``(..., 3)`` and colours ``(..., 3)``."""
    import torch

    n = torch.where(normals[..., 2:3] < 0, -normals, normals)  # towards the camera
    light = torch.full(n.shape[:-1], ambient)
    for direction, intensity in light_dirs:
        d = torch.nn.functional.normalize(torch.tensor(direction, dtype=torch.float32), dim=0)
        light = light + intensity * (n @ d).clamp(min=0)
    return colors * light[..., None]


class SoftRenderer(Renderer):
    """Pure torch z-buffer rasteriser with smooth two-sided shading; no OpenGL needed."""

    name = "soft"

    def __init__(
        self,
        antialias: int = 2,
        color: Sequence[float] = DEFAULT_COLOR,
        background: Sequence[float] = DEFAULT_BACKGROUND,
        max_fragments: int = SLICE_FRAGMENTS,
    ):
        if int(antialias) < 1:
            raise RendererError("antialias must be 1 (off) or more (supersampling factor)")
        self.antialias = int(antialias)
        self.color = tuple(float(c) for c in color)
        self.background = tuple(float(c) for c in background)
        self.max_fragments = int(max_fragments)

    @property
    def options(self) -> dict[str, Any]:
        return {"antialias": self.antialias, "color": list(self.color), "background": list(self.background)}

    def render(self, vertices, faces, cameras, size=224, colors=None) -> np.ndarray:
        import torch

        with torch.no_grad():
            v = vertex_batch(vertices)
            f = torch.as_tensor(np.asarray(faces, np.int64))
            b, nv = v.shape[0], v.shape[1]
            s = int(size) * self.antialias
            normals = vertex_normals(v, f)
            if colors is not None:
                base = torch.as_tensor(np.asarray(colors, np.float32) / 255.0)
                if base.shape != (nv, 3):
                    raise RendererError(f"colors must be (V, 3) uint8 for {nv} vertices, got {tuple(base.shape)}")
            else:
                base = torch.tensor(self.color, dtype=torch.float32).expand(nv, 3)
            bg = torch.tensor(self.background, dtype=torch.float32)
            out = torch.empty((b, len(cameras), int(size), int(size), 3), dtype=torch.uint8)
            for j, cam in enumerate(cameras):
                px, py, depth, _ = project(v, cam, s)
                face, planes = nearest_faces(px, py, depth, f, s, s, self.max_fragments)
                rot = torch.as_tensor(cam.world_to_camera()[:3, :3], dtype=torch.float32)
                n_cam = (normals @ rot.T).reshape(-1, 3)  # (B * V, 3)
                img = bg.expand(b, s, s, 3).clone()
                flat = face.reshape(-1)
                hits = torch.nonzero(flat >= 0).squeeze(1)
                if len(hits):
                    image, fid = torch.div(hits, s * s, rounding_mode="floor"), flat[hits]
                    tri = f[fid]  # (P, 3)
                    w = hit_barycentric(hits, image, fid, planes, s, s)[..., None]  # (P, 3, 1)
                    nrm = _weighted(n_cam[image[:, None] * nv + tri], w)
                    nrm = torch.nn.functional.normalize(nrm, dim=-1, eps=1e-12)
                    col = _weighted(base[tri], w)
                    img.view(-1, 3)[hits] = shade(nrm, col, (KEY_LIGHT, FILL_LIGHT), AMBIENT).clamp(0, 1)
                if self.antialias > 1:
                    img = torch.nn.functional.avg_pool2d(img.permute(0, 3, 1, 2), self.antialias).permute(0, 2, 3, 1)
                out[:, j] = (img * 255 + 0.5).clamp(0, 255).to(torch.uint8)
            return out.numpy()
