"""Renderers and the small helpers they share (shading colours, normals, PNG output).

- :mod:`semantify.render.soft`: ``soft``, a batched z-buffer rasteriser in torch; needs no OpenGL.
- :mod:`semantify.render.gl`: ``pyrender``, offscreen OpenGL (EGL, else OSMesa).

Both draw the same look: a light clay-coloured mesh (or its vertex colours) lit by a key light
from the camera's upper left plus a fill and ambient light, on a plain white background, which
suits CLIP. Cameras come from :func:`semantify.render.camera.frame_cameras`, framed once from the
model's neutral mesh and never moved, so size differences between samples stay visible.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from semantify.render.camera import DEFAULT_MARGIN, Camera, View, check_view_count, frame_cameras

if TYPE_CHECKING:  # pragma: no cover
    from semantify.interfaces import MorphableModel

#: the renderer used when none is named (datasets, apps, render-and-recover of old bundles)
DEFAULT_RENDERER = "soft"
#: the renderer of previews whose colours are smooth already (coverage heatmaps): no supersampling, 4x faster
PREVIEW_RENDERER = {"name": "soft", "options": {"antialias": 1}}

#: default mesh colour (linear RGB in 0..1): a light, neutral clay
DEFAULT_COLOR = (0.78, 0.74, 0.70)
#: default background (RGB 0..1): white
DEFAULT_BACKGROUND = (1.0, 1.0, 1.0)
#: light directions in camera coordinates (x right, y up, z towards the viewer) and intensities
KEY_LIGHT = ((-0.45, 0.55, 0.70), 0.75)
FILL_LIGHT = ((0.55, 0.10, 0.80), 0.25)
AMBIENT = 0.22


def model_cameras(
    model: MorphableModel, views: Sequence[View | str] | str, margin: float = DEFAULT_MARGIN
) -> list[Camera]:
    """Cameras for ``views`` framed once from ``model``'s neutral mesh (kept fixed for all samples)."""
    return frame_cameras(model.neutral_vertices(), parse_views(views), up=model.up, front=model.front, margin=margin)


def framing_margin(
    neutral: np.ndarray,
    probe: np.ndarray | None,
    views: Sequence[View],
    up: Sequence[float] = (0.0, 1.0, 0.0),
    front: Sequence[float] = (0.0, 0.0, 1.0),
    yfov: float = math.radians(30.0),
    fill: float = 0.9,
) -> float:
    """The ``margin`` for :func:`frame_cameras` that makes the meshes fill ``fill`` of the view.

    The cameras stay centred on the neutral mesh and share one distance for every view (so one
    metre has the same size in every view), fixed for all samples; that distance is the
    smallest at which the neutral mesh and the ``probe`` meshes (some samples) fit every view
    with ``fill`` of the half-field of view, instead of the neutral bounding sphere's (loose
    for a body in A-pose, too tight for the tallest samples of a wide sampler).

    :param neutral: ``(V, 3)`` neutral vertices; ``probe``: ``(B, V, 3)`` sample vertices or None
    """
    neutral = np.asarray(neutral, np.float64)
    center = (neutral.min(0) + neutral.max(0)) / 2
    radius = float(np.linalg.norm(neutral - center, axis=1).max())
    pts = neutral if probe is None else np.concatenate([neutral, np.asarray(probe, np.float64).reshape(-1, 3)])
    rel = pts - center
    up_v = np.asarray(up, np.float64) / np.linalg.norm(up)
    front_v = np.asarray(front, np.float64)
    front_v = front_v - up_v * (front_v @ up_v)
    front_v /= np.linalg.norm(front_v)
    right_v = np.cross(up_v, front_v)
    tan_half = math.tan(yfov / 2) * fill
    distance = 0.0
    for view in views:
        az, el = math.radians(view.azimuth), math.radians(view.elevation)
        horizontal = math.cos(az) * front_v + math.sin(az) * right_v
        direction = math.cos(el) * horizontal + math.sin(el) * up_v
        side = np.cross(up_v, direction)
        if np.linalg.norm(side) < 1e-8:
            side = right_v
        side /= np.linalg.norm(side)
        vertical = np.cross(direction, side)
        toward = rel @ direction  # how far each point comes towards the camera
        lateral = np.maximum(np.abs(rel @ side), np.abs(rel @ vertical))
        need = toward + lateral / tan_half
        distance = max(distance, float(need.max()), float(toward.max()) + 0.5 * radius)
    return round(distance * math.sin(yfov / 2) / max(radius, 1e-12), 4)


def vertex_batch(vertices):
    """``(B, V, 3)`` float32 CPU torch tensor from vertices given as numpy or torch, ``(V, 3)`` or
    ``(B, V, 3)``; anything else is a :class:`RendererError`."""
    import torch

    from semantify.errors import RendererError

    v = vertices if torch.is_tensor(vertices) else torch.as_tensor(np.asarray(vertices))
    v = v.detach().to("cpu", torch.float32)
    if v.ndim == 2:
        v = v[None]
    if v.ndim != 3 or v.shape[-1] != 3:
        raise RendererError(f"vertices must be (B, V, 3), got {tuple(v.shape)}")
    return v


def parse_views(views: Sequence[View | str] | str) -> list[View]:
    """``"front,side"``, ``["front", "30:10"]``, View objects or their JSON records
    (``{"name", "azimuth", "elevation"}``, as a manifest stores them), as a list of :class:`View`."""
    if isinstance(views, str):
        return View.parse_list(views)
    views = list(views)
    check_view_count(len(views))
    out = [_one_view(v) for v in views]
    if not out:
        return View.parse_list([])
    return out


def _one_view(view: Any) -> View:
    if isinstance(view, View):
        return view
    if isinstance(view, dict):
        return View(str(view.get("name", "view")), float(view.get("azimuth", 0.0)), float(view.get("elevation", 0.0)))
    return View.parse(str(view))


def save_png(path: str | Path, image: np.ndarray) -> Path:
    """Write an ``(H, W, 3)`` uint8 image atomically (temp name, then rename)."""
    from PIL import Image

    from semantify.io.atomic import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp:
        Image.fromarray(np.ascontiguousarray(image)).save(tmp, format="PNG")
    return path


def contact_sheet(
    images: np.ndarray,
    labels: Sequence[str] | None = None,
    columns: int | None = None,
    gap: int = 4,
) -> np.ndarray:
    """One ``(H, W, 3)`` image of ``(B, n_views, h, w, 3)`` renders: a grid with one cell per
    sample, its views side by side, and an optional label under each cell."""
    images = np.asarray(images, np.uint8)
    b, n_views, h, w, _ = images.shape
    columns = columns or max(1, int(np.ceil(np.sqrt(b * 1.0 / n_views * 1.6))))
    columns = min(columns, b)
    rows = int(np.ceil(b / columns))
    label_h = 14 if labels else 0
    cell_w, cell_h = n_views * w + gap, h + label_h + gap
    sheet = np.full((rows * cell_h + gap, columns * cell_w + gap, 3), 255, np.uint8)
    for i in range(b):
        r, c = divmod(i, columns)
        y0, x0 = gap + r * cell_h, gap + c * cell_w
        for j in range(n_views):
            sheet[y0 : y0 + h, x0 + j * w : x0 + (j + 1) * w] = images[i, j]
        if gap >= 2:  # a thin line between samples
            sep = x0 + n_views * w + gap // 2
            sheet[y0 : y0 + h, sep : sep + 1] = 200
    if labels:
        from PIL import Image, ImageDraw

        pil = Image.fromarray(sheet)
        draw = ImageDraw.Draw(pil)
        for i, text in enumerate(labels[:b]):
            r, c = divmod(i, columns)
            draw.text((gap + c * cell_w + 2, gap + r * cell_h + h + 1), str(text), fill=(60, 60, 60))
        sheet = np.asarray(pil)
    return sheet
