"""Zero-shot image to shape: a photo is scored like the dataset's renders, then mapped to a mesh."""

from __future__ import annotations

import html
import json

import numpy as np
import pytest

from semantify.apps.image_to_shape import image_to_shape_files, load_image, save_png
from semantify.data.rescore import render_meshes
from semantify.errors import InputError
from semantify.mapping.bundle import load_bundle
from semantify.mapping.zero_shot import fit_images, square_image
from tests.fixtures.cli import one_line_error, run_cli


@pytest.fixture(scope="module")
def clip_bundle(clip_app_bundle):
    return load_bundle(clip_app_bundle.path)


@pytest.fixture(scope="module")
def photo(tmp_path_factory, clip_bundle):
    """A non-square "photo": a soft render of a toy shape on a wider canvas."""
    import semantify

    model = clip_bundle.model
    v = model.vertices(shape=np.array([[1.5, 1.0, -0.5, 0.5]], np.float32)).numpy()
    render = render_meshes(model, v, ("front",), size=96, renderer=semantify.get_renderer("soft", antialias=1))[0, 0]
    canvas = np.full((96, 150, 3), 255, np.uint8)
    canvas[:, 27:123] = render
    return save_png(tmp_path_factory.mktemp("photos") / "person.png", canvas)


def test_a_dataset_render_fits_to_what_the_mapper_gives_for_its_dataset_scores(clip_app_bundle, clip_bundle):
    """The photo path (load, square, embed, score) is the dataset's path: same scores, same shape."""
    import semantify
    from semantify.data.dataset import open_dataset

    ds = open_dataset(clip_app_bundle.dataset)
    model = clip_bundle.model
    picks = [0, 7, 42]
    verts = model.vertices(shape=ds.coefficients[picks]).numpy()
    renders = render_meshes(model, verts, ds.views, size=clip_app_bundle.size,
                            renderer=semantify.get_renderer("soft", antialias=1),
                            margin=ds.manifest["camera"]["margin"])[:, 0]
    fits = fit_images(clip_bundle, list(renders), clamp=False)
    expected = ds.scores(list(clip_bundle.descriptors))[picks]
    got = np.array([[f.scores[d] for d in clip_bundle.descriptors] for f in fits])
    np.testing.assert_allclose(got, expected, atol=1e-3)
    np.testing.assert_allclose(np.stack([f.coefficients for f in fits]), clip_bundle.predict_batch(expected), atol=1e-3)


def test_photo_gives_scores_coefficients_mesh_and_side_by_side_png(clip_bundle, photo, tmp_path):
    from PIL import Image

    from semantify.apps.export import read_mesh_vertices

    results = image_to_shape_files(clip_bundle, [photo], tmp_path / "out")
    r = results[0]
    doc = json.loads((tmp_path / "out" / "person.json").read_text())
    assert set(doc["scores"]) == set(clip_bundle.descriptors) and len(doc["coefficients"]) == 4
    for d in clip_bundle.descriptors:  # the values fed to the mapper lie within the sliders
        lo, hi = clip_bundle.ranges[d]
        assert lo <= doc["values"][d] <= hi
    np.testing.assert_allclose(doc["coefficients"], clip_bundle.predict(doc["values"]), atol=1e-5)
    np.testing.assert_allclose(read_mesh_vertices(r.files["mesh"]), clip_bundle.vertices(doc["values"]), atol=1e-6)
    png = np.asarray(Image.open(r.files["png"]).convert("RGB"))
    assert png.shape[0] == 256 and png.shape[1] > 2 * 150  # the photo (scaled to 256 high) and a 256 render
    render_half = png[:, -256:]
    assert (render_half.sum(axis=2) < 600).mean() > 0.03  # the render shows a mesh, not a blank square


def test_cli_image_to_shape_writes_results(clip_app_bundle, photo, tmp_path):
    out = tmp_path / "cli"
    result = run_cli("image-to-shape", str(clip_app_bundle.path), str(photo), "--out", str(out), "--format", "glb")
    assert result.returncode == 0, result.stderr
    assert sorted(p.name for p in out.iterdir()) == ["person.glb", "person.json", "person.png"]
    assert "tall" in result.stdout


def test_measure_bundle_cannot_read_photos(toy_app_bundle, photo, tmp_path):
    bundle = load_bundle(toy_app_bundle.path)
    with pytest.raises(InputError, match="'measure' scores.*CLIP"):
        image_to_shape_files(bundle, [photo], tmp_path / "out")
    assert not (tmp_path / "out").exists()
    result = run_cli("image-to-shape", toy_app_bundle.path, photo, "--out", tmp_path / "cli")
    one_line_error(result, "needs a bundle trained on CLIP scores")


def test_unreadable_image_is_one_clear_error_and_nothing_is_written(clip_app_bundle, photo, tmp_path):
    bad = tmp_path / "holiday.jpg"
    bad.write_text("not a picture")
    out = tmp_path / "out"
    result = run_cli("image-to-shape", clip_app_bundle.path, photo, bad, "--out", out)
    one_line_error(result, "cannot read image", "holiday.jpg")
    assert not out.exists()  # every image is checked before any result is written
    with pytest.raises(InputError, match="does not exist"):
        load_image(tmp_path / "missing.png")


def test_square_image_pads_instead_of_cropping():
    tall = np.full((100, 40, 3), 255, np.uint8)
    tall[:5] = (255, 0, 0)  # a red band at the very top (the head would be there)
    out = square_image(tall, 64)
    assert out.shape == (64, 64, 3)
    red = (out[..., 0] > 200) & (out[..., 1] < 80)
    assert red[:4].any()  # still in the picture
    assert (out[:, :10] > 240).all()  # padded with the border colour at the sides


def test_render_and_recover_reports_errors_next_to_the_neutral_mesh(clip_bundle):
    from semantify.evaluation.evaluate import evaluate_bundle

    report = evaluate_bundle(clip_bundle, targets=0, recover_targets=3)
    rr = report.render_and_recover
    assert rr["targets"] == 3 and rr["views"] == ["front"]
    assert np.isfinite(rr["error_mm_mean"]) and rr["neutral_error_mm_mean"] > 0


def test_sliders_start_from_a_photo(clip_bundle, photo):
    from semantify.apps.slider_session import SliderSession

    session = SliderSession(clip_bundle)
    scores = session.load_photo(photo)
    fit = fit_images(clip_bundle, [load_image(photo)])[0]
    assert scores == pytest.approx(fit.scores)
    assert session.values == pytest.approx(fit.values)
    np.testing.assert_allclose(session.vertices, fit.vertices, atol=1e-5)


def test_the_sliders_page_says_a_clip_bundles_sliders_are_words_scored_on_pictures(clip_bundle):
    from semantify.apps.slider_session import intro_text

    assert clip_bundle.needs_images and not clip_bundle.units
    assert intro_text(clip_bundle) == ("each slider is a word: move it to make the shape more or less so, "
                                       "as the scorer sees it in pictures of the shape")


def test_unreadable_upload_in_the_sliders_page_is_shown_and_the_app_keeps_running(clip_bundle, photo):
    import socket

    from viser import UploadedFile

    from semantify.apps.sliders import SlidersApp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    app = SlidersApp([clip_bundle], port=port, shared=True).start()
    try:
        name = app.names[0]
        app._photo(name, UploadedFile("holiday.png", b"not a picture"))
        assert "cannot read image 'holiday.png'" in app.errors[-1]
        assert app._controls[name].status.content.startswith("**error:**")
        app._photo(name, UploadedFile("person.png", photo.read_bytes()))  # a good one still works
        fit = fit_images(clip_bundle, [load_image(photo)])[0]
        np.testing.assert_allclose(app.mesh_vertices(), fit.vertices, atol=1e-5)
        assert "person.png" in html.unescape(app._controls[name].status.content)  # the page shows it as text
    finally:
        app.stop()


@pytest.mark.parametrize("shared", [True, False], ids=["shared", "per-tab"])
def test_sliders_command_can_start_from_a_photo(clip_app_bundle, clip_bundle, photo, shared, viser_tabs):
    import socket

    from semantify.apps.sliders import serve

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    app = serve([clip_app_bundle.path], port=port, image=photo, torch_threads=None, shared=shared)
    try:
        tab, = viser_tabs(app.url, 1)  # per tab: a page made after the photo was fitted starts from it too
        assert shared or app.wait_for_clients(1)
        fit = fit_images(clip_bundle, [load_image(photo)])[0]
        tab.wait(lambda: all(tab.has_slider(d) for d in fit.values), "the sliders")
        assert {d: tab.slider(d)["value"] for d in fit.values} == pytest.approx(fit.values, abs=1e-6)
        assert app.sessions[app.names[0]].values == pytest.approx(fit.values)
        shown = {d: h.value for d, h in app._controls[app.names[0]].sliders.items()}
        assert shown == pytest.approx(fit.values, abs=1e-6)
        np.testing.assert_allclose(app.mesh_vertices(), fit.vertices, atol=1e-5)
    finally:
        app.stop()


def test_render_settings_come_from_the_dataset_manifest_when_the_bundle_lacks_them(clip_app_bundle, tmp_path):
    import shutil

    copy = tmp_path / "bundle"
    shutil.copytree(clip_app_bundle.path, copy)
    meta = json.loads((copy / "mapper.json").read_text())
    meta["dataset"] = {"path": str(clip_app_bundle.dataset), "samples": 120}  # only where the dataset is
    (copy / "mapper.json").write_text(json.dumps(meta))
    facts = load_bundle(copy).dataset_facts()
    assert facts["size"] == clip_app_bundle.size and [v["name"] for v in facts["views"]] == ["front"]
    assert facts["renderer"]["name"] == "soft" and facts["renderer"]["options"]["antialias"] == 1
