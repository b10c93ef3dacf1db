"""``soft``: a batched z-buffer rasteriser in torch, for machines without OpenGL.

Every triangle of every image in a batch is expanded into the pixel centres of its bounding box
at once; barycentric coordinates decide which lie inside, and one ``scatter_reduce(amin)`` over
``(depth, triangle)`` keys keeps the nearest triangle per pixel. Shading is smooth (interpolated
vertex normals) and two-sided, with a key, a fill and an ambient light fixed to the camera, and
optional supersampling (``antialias=2`` renders at twice the size and averages).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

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
    rows = [torch.stack(r, -1) for r in ((a0, b0, c0), (a1, b1, c1), (a2, b2, c2), (az, bz, cz))]
    return torch.stack(rows, -2).float(), ok


def rasterize(px, py, depth, faces, height: int, width: int, max_fragments: int = 1_000_000):
    """Nearest triangle per pixel for ``N`` images of one mesh topology.

    :param px, py, depth: ``(N, V)`` pixel coordinates and NDC depth (-1 near, 1 far)
    :param faces: ``(F, 3)`` int64 torch tensor
    :returns: ``face (N, H, W)`` int64 (-1 where nothing is drawn) and ``bary (N, H, W, 3)``
    """
    import torch

    n = px.shape[0]
    tx, ty, tz = px[:, faces], py[:, faces], depth[:, faces]  # (N, F, 3)
    xmin = torch.ceil(tx.min(-1).values - 0.5).clamp(0, width - 1).long()
    xmax = torch.floor(tx.max(-1).values - 0.5).clamp(-1, width - 1).long()
    ymin = torch.ceil(ty.min(-1).values - 0.5).clamp(0, height - 1).long()
    ymax = torch.floor(ty.max(-1).values - 0.5).clamp(-1, height - 1).long()
    bw = (xmax - xmin + 1).clamp(min=0)
    bh = (ymax - ymin + 1).clamp(min=0)
    coef, ok = plane_coefficients(tx, ty, tz, xmin, ymin)
    visible = ok & (tz.min(-1).values <= 1) & (tz.max(-1).values >= -1)
    counts = torch.where(visible, bw * bh, torch.zeros_like(bw))  # (N, F)
    face_out = torch.full((n, height, width), -1, dtype=torch.long)
    per_image = counts.sum(1).tolist()
    start = 0
    while start < n:  # chunks of whole images with a bounded number of fragments
        stop, total = start + 1, per_image[start]
        while stop < n and total + per_image[stop] <= max_fragments:
            total += per_image[stop]
            stop += 1
        sl = slice(start, stop)
        face_out[sl] = _rasterize_chunk(coef[sl], xmin[sl], ymin[sl], bw[sl], counts[sl], height, width)
        start = stop
    bary = barycentric_at(face_out, coef, xmin, ymin)
    return face_out, bary


def _rasterize_chunk(coef, xmin, ymin, bw, counts, height, width):
    import torch

    n, f = counts.shape
    flat_counts = counts.reshape(-1)
    total = int(flat_counts.sum())
    if total == 0:
        return torch.full((n, height, width), -1, dtype=torch.long)
    keep = flat_counts > 0  # expand only triangles that cover pixel centres
    faces_kept = torch.nonzero(keep).squeeze(1)
    kept_counts = flat_counts[faces_kept]
    gface = torch.repeat_interleave(faces_kept, kept_counts)  # image * F + face
    first = torch.repeat_interleave(torch.cumsum(kept_counts, 0) - kept_counts, kept_counts)
    offset = torch.arange(total) - first
    w = torch.repeat_interleave(bw.reshape(-1)[faces_kept], kept_counts)
    ly = torch.div(offset, w, rounding_mode="floor")
    lx = offset - ly * w
    c = torch.repeat_interleave(coef.reshape(-1, 12)[faces_kept], kept_counts, dim=0)  # (M, 12)
    fx, fy = lx.float() + 0.5, ly.float() + 0.5
    w0 = c[:, 0] * fx + c[:, 1] * fy + c[:, 2]
    w1 = c[:, 3] * fx + c[:, 4] * fy + c[:, 5]
    w2 = c[:, 6] * fx + c[:, 7] * fy + c[:, 8]
    z = c[:, 9] * fx + c[:, 10] * fy + c[:, 11]
    inside = torch.nonzero((w0 >= -1e-5) & (w1 >= -1e-5) & (w2 >= -1e-5) & (z >= -1) & (z <= 1)).squeeze(1)
    gface, z = gface[inside], z[inside]
    x = xmin.reshape(-1)[gface] + lx[inside]
    y = ymin.reshape(-1)[gface] + ly[inside]
    image = torch.div(gface, f, rounding_mode="floor")
    pixel = (image * height + y) * width + x
    zq = ((z + 1) * 0.5 * (_DEPTH_LEVELS - 1)).long()
    key = (zq << _FACE_BITS) | (gface - image * f)
    empty = torch.iinfo(torch.long).max
    zbuf = torch.full((n * height * width,), empty, dtype=torch.long)
    zbuf.scatter_reduce_(0, pixel, key, reduce="amin")
    face = torch.where(zbuf == empty, torch.full_like(zbuf, -1), zbuf & ((1 << _FACE_BITS) - 1))
    return face.reshape(n, height, width)


def barycentric_at(face, coef, xmin, ymin):
    """Barycentric weights ``(N, H, W, 3)`` of each pixel centre in its drawn triangle (0 elsewhere)."""
    import torch

    n, h, w = face.shape
    bary = torch.zeros((n, h, w, 3))
    hit = face >= 0
    if not bool(hit.any()):
        return bary
    img, yy, xx = torch.nonzero(hit, as_tuple=True)
    fid = face[hit]
    pts = torch.stack([(xx - xmin[img, fid]).float() + 0.5, (yy - ymin[img, fid]).float() + 0.5,
                       torch.ones(len(fid))], -1)
    b = torch.einsum("mij,mj->mi", coef[img, fid, :3], pts).clamp(0, 1)
    bary[hit] = b / b.sum(-1, keepdim=True).clamp(min=1e-12)
    return bary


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
        max_fragments: int = 1_000_000,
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
                face, bary = rasterize(px, py, depth, f, s, s, self.max_fragments)
                rot = torch.as_tensor(cam.world_to_camera()[:3, :3], dtype=torch.float32)
                n_cam = normals @ rot.T  # (B, V, 3)
                hit = face >= 0
                img = bg.expand(b, s, s, 3).clone()
                if bool(hit.any()):
                    bi = torch.nonzero(hit, as_tuple=True)[0]
                    tri = f[face[hit]]  # (P, 3)
                    w = bary[hit][..., None]  # (P, 3, 1)
                    nrm = (n_cam[bi[:, None], tri] * w).sum(1)
                    nrm = torch.nn.functional.normalize(nrm, dim=-1, eps=1e-12)
                    col = (base[tri] * w).sum(1)
                    img[hit] = shade(nrm, col, (KEY_LIGHT, FILL_LIGHT), AMBIENT).clamp(0, 1)
                if self.antialias > 1:
                    img = torch.nn.functional.avg_pool2d(img.permute(0, 3, 1, 2), self.antialias).permute(0, 2, 3, 1)
                out[:, j] = (img * 255 + 0.5).clamp(0, 255).to(torch.uint8)
            return out.numpy()
