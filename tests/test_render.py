"""Renderers: what a user sees in the images (fixed camera, views, colours), soft and pyrender."""

from __future__ import annotations

import numpy as np
import pytest

from semantify.render import contact_sheet, model_cameras, parse_views
from semantify.render.camera import View

SIZE = 96


def silhouette(images: np.ndarray) -> np.ndarray:
    """Pixels that are not the white background."""
    return (images < 250).any(-1)


def rows_covered(mask: np.ndarray) -> int:
    return int(mask.any(-1).sum())


def columns_covered(mask: np.ndarray) -> int:
    return int(mask.any(-2).sum())


@pytest.fixture(scope="module")
def soft():
    from semantify.render.soft import SoftRenderer

    return SoftRenderer()


@pytest.fixture(scope="module")
def gl():
    from semantify.errors import RendererError
    from semantify.render.gl import PyrenderRenderer

    try:
        renderer = PyrenderRenderer()
        renderer.render(np.zeros((1, 3, 3), np.float32), np.array([[0, 1, 2]]), [], 8)
    except RendererError as exc:
        pytest.skip(f"no offscreen OpenGL platform starts here: {exc}")
    yield renderer
    renderer.close()


@pytest.fixture(params=["soft", "pyrender"])
def renderer(request):
    return request.getfixturevalue("soft" if request.param == "soft" else "gl")


def test_renders_are_uint8_images_per_sample_and_view(renderer, toy_model):
    cams = model_cameras(toy_model, "front,side,back")
    images = renderer.render(toy_model.vertices(shape=np.zeros((2, 4))), toy_model.faces, cams, SIZE)
    assert images.shape == (2, 3, SIZE, SIZE, 3) and images.dtype == np.uint8
    assert (images[:, :, 0, 0] >= 250).all(), "the corners show the white background"
    fill = silhouette(images).mean()
    assert 0.05 < fill < 0.6, "the figure is drawn, framed inside the image"


def test_taller_shape_covers_more_rows_because_the_camera_stays_fixed(renderer, toy_model):
    cams = model_cameras(toy_model, "front,side")
    coeffs = np.zeros((3, 4), np.float32)
    coeffs[1, 0], coeffs[2, 0] = 1.5, -1.5  # the toy's first shape coefficient is height
    images = renderer.render(toy_model.vertices(shape=coeffs), toy_model.faces, cams, SIZE)
    for view in range(2):
        neutral, tall, short = (rows_covered(silhouette(images[i, view])) for i in range(3))
        assert tall > neutral + 2 > short + 4


def test_side_view_is_the_figure_turned_a_quarter_about_up(renderer, toy_model):
    cams = model_cameras(toy_model, "front,side")
    coeffs = np.zeros((2, 4), np.float32)
    coeffs[1, 3] = 2.0  # belly: a bump towards the front (+z)
    images = renderer.render(toy_model.vertices(shape=coeffs), toy_model.faces, cams, SIZE)
    front_gain = columns_covered(silhouette(images[1, 0])) - columns_covered(silhouette(images[0, 0]))
    side_gain = columns_covered(silhouette(images[1, 1])) - columns_covered(silhouette(images[0, 1]))
    assert side_gain >= 3, "a forward bump widens the side silhouette"
    assert front_gain <= 1, "but not the front one"


def test_vertex_colors_tint_the_mesh(renderer, toy_model):
    cams = model_cameras(toy_model, "front")
    red = np.tile(np.array([[220, 30, 30]], np.uint8), (toy_model.num_vertices, 1))
    images = renderer.render(toy_model.vertices(), toy_model.faces, cams, SIZE, colors=red)
    body = images[0, 0][silhouette(images[0, 0])].astype(float)
    assert body[:, 0].mean() > 2 * body[:, 1].mean()


def test_soft_and_pyrender_draw_the_same_silhouette(soft, gl, toy_model):
    cams = model_cameras(toy_model, "front,side,30:20")
    verts = toy_model.vertices(shape=np.array([[1.0, -1.0, 0.5, 1.0]], np.float32))
    a = silhouette(soft.render(verts, toy_model.faces, cams, SIZE))
    b = silhouette(gl.render(verts, toy_model.faces, cams, SIZE))
    iou = (a & b).sum() / (a | b).sum()
    assert iou > 0.93


def test_pyrender_keeps_one_gl_context_for_a_run(gl, toy_model):
    cams = model_cameras(toy_model, "front")
    gl.render(toy_model.vertices(), toy_model.faces, cams, 32)
    context = gl._renderer
    gl.render(toy_model.vertices(shape=np.ones((3, 4))), toy_model.faces, cams, 32)
    assert gl._renderer is context


def test_soft_renderer_is_deterministic_and_batch_independent(soft, toy_model):
    cams = model_cameras(toy_model, "front")
    coeffs = np.random.default_rng(1).standard_normal((4, 4)).astype(np.float32)
    together = soft.render(toy_model.vertices(shape=coeffs), toy_model.faces, cams, 64)
    alone = soft.render(toy_model.vertices(shape=coeffs[2:3]), toy_model.faces, cams, 64)
    np.testing.assert_array_equal(together[2], alone[0])


def test_views_parse_by_name_and_by_angles():
    views = parse_views("front,side,three-quarter,30:10")
    assert [(v.azimuth, v.elevation) for v in views] == [(0, 0), (90, 0), (45, 0), (30, 10)]
    assert parse_views([View("x", 10.0, 5.0)])[0].azimuth == 10.0


def test_contact_sheet_places_each_sample_with_its_views_side_by_side():
    images = np.zeros((5, 2, 10, 12, 3), np.uint8)
    sheet = contact_sheet(images, columns=3, gap=2)
    assert sheet.shape == (2 * (10 + 2) + 2, 3 * (2 * 12 + 2) + 2, 3)
    assert (sheet[2:12, 2:26] < 200).all()  # the first sample's two views, drawn


def test_renderers_are_registered_lazily(fresh_plugins):
    import semantify

    assert {"soft", "pyrender"} <= set(semantify.list_renderers())
    assert semantify.get_renderer("soft", antialias=1).options["antialias"] == 1


OSMESA_THEN_CLIP = """
import numpy as np
from semantify.default_plugins.toy import ToyModel
from semantify.render import model_cameras
from semantify.render.gl import PyrenderRenderer

model = ToyModel(rings=16, segments=12)
renderer = PyrenderRenderer()
images = renderer.render(model.vertices().numpy(), model.faces, model_cameras(model, "front"), size=48)
import open_clip  # imports torchvision -> torch._dynamo -> triton, after Mesa is loaded
print("OSMESA_OK", renderer.platform, int((images < 250).any(-1).sum()))
"""


def test_osmesa_fallback_renders_and_survives_importing_clip_afterwards():
    """Machines without EGL fall back to OSMesa; a CLIP import after it must not crash the process."""
    import ctypes.util
    import os
    import subprocess
    import sys

    if ctypes.util.find_library("OSMesa") is None:
        pytest.skip("libOSMesa is not installed (Debian: libosmesa6)")
    env = {**os.environ, "PYOPENGL_PLATFORM": "osmesa"}
    result = subprocess.run([sys.executable, "-c", OSMESA_THEN_CLIP], capture_output=True, text=True,
                            env=env, timeout=900)
    assert result.returncode == 0, result.stderr[-2000:]
    line = [ln for ln in result.stdout.splitlines() if ln.startswith("OSMESA_OK")][0]
    _, platform, pixels = line.split()
    assert platform == "osmesa" and int(pixels) > 50  # the figure is drawn


def test_soft_rasteriser_draws_the_nearest_triangle_at_every_pixel_centre():
    """Random overlapping triangles of every size (a pixel to larger than the image) on a
    non-square image against a direct point-in-triangle test: every pixel centre that is clearly
    inside or outside each triangle gets the nearest covering one, whatever the slicing."""
    import torch

    from semantify.render.soft import nearest_faces

    rng = np.random.default_rng(3)
    h, w, n, per_image = 70, 96, 2, 90
    centres = rng.uniform([-10, -10], [w + 10, h + 10], (n, per_image, 1, 2))
    spans = np.exp(rng.uniform(np.log(0.8), np.log(160), (n, per_image, 1, 1)))
    corners = centres + spans * rng.uniform(-1, 1, (n, per_image, 3, 2))  # (N, T, 3, 2)
    depth = np.repeat(rng.uniform(-0.95, 0.95, (n, per_image, 1)), 3, -1)  # flat triangles, distinct depths
    faces = np.arange(3 * per_image).reshape(per_image, 3)
    px = torch.tensor(corners[..., 0].reshape(n, -1), dtype=torch.float32)
    py = torch.tensor(corners[..., 1].reshape(n, -1), dtype=torch.float32)
    pz = torch.tensor(depth.reshape(n, -1), dtype=torch.float32)
    tri = torch.as_tensor(faces)
    drawn = [nearest_faces(px, py, pz, tri, h, w, max_fragments=m)[0].numpy() for m in (64, 1 << 15, 10**8)]
    assert all(np.array_equal(drawn[0], d) for d in drawn[1:])

    c = np.stack([px.numpy().reshape(n, per_image, 3), py.numpy().reshape(n, per_image, 3)], -1).astype(np.float64)
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    p = np.stack([xx, yy], -1)[None, None]  # (1, 1, H, W, 2)

    def edge(a, b):  # signed area of (a, b, p), normalised by the edge length: pixels from the edge
        a, b = a[:, :, None, None], b[:, :, None, None]
        cross = (b[..., 0] - a[..., 0]) * (p[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (p[..., 0] - a[..., 0])
        return cross / np.maximum(np.hypot(*(b - a).transpose(4, 0, 1, 2, 3)), 1e-12)

    e = np.stack([edge(c[:, :, 0], c[:, :, 1]), edge(c[:, :, 1], c[:, :, 2]), edge(c[:, :, 2], c[:, :, 0])])
    u, v = c[:, :, 1] - c[:, :, 0], c[:, :, 2] - c[:, :, 0]
    e = e * np.sign(u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0])[None, :, :, None, None]  # positive inside
    inside, near_edge = (e > 1e-3).all(0), (np.abs(e) <= 1e-3).any(0) & (e > -1e-3).all(0)
    clear = ~near_edge.any(1)  # (N, H, W): no triangle has an edge through the pixel centre
    z = np.where(inside, depth[:, :, 0, None, None], np.inf)
    expected = np.where(np.isinf(z.min(1)), -1, z.argmin(1))
    assert clear.mean() > 0.9 and (expected[clear] >= 0).mean() > 0.5
    np.testing.assert_array_equal(drawn[0][clear], expected[clear])
