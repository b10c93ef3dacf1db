"""Every command on the real Anny model: generate, select, train, fit-model, evaluate, export,
image-to-shape, and both tabs of the sliders (through the app's own update functions).

Sample counts and epochs are small (the sliders mean little), but every step is the real one.
"""

from __future__ import annotations

import json
import shutil
import socket

import numpy as np
import pytest

from tests.fixtures.cli import one_line_error, run_cli

pytest.importorskip("anny")

pytestmark = pytest.mark.slow


def ok(result):
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    return result


@pytest.fixture(scope="module")
def anny_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("anny") / "dataset"
    r = ok(run_cli("generate", "--plugin", "anny", "--scorer", "measure", "--samples", "60", "--size", "32",
                   "--out", out))  # measured, not rendered: the contact sheet is drawn small
    assert "60" in r.stdout + r.stderr
    return out


@pytest.fixture(scope="module")
def anny_selection(anny_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("anny-select")
    ok(run_cli("select", anny_dataset, "--k-range", "2..3", "--no-wordnet", "--out", out))
    return out / "selection.json"


@pytest.fixture(scope="module")
def anny_bundle(anny_dataset, anny_selection, tmp_path_factory):
    out = tmp_path_factory.mktemp("anny-train") / "bundle"
    r = ok(run_cli("train", anny_dataset, "--descriptors", anny_selection, "--epochs", "3", "--batch-size", "32",
                   "--hidden", "32,32", "--out", out))
    assert "slider " in r.stdout and "per-vertex error" in r.stdout
    return out


def test_generate_measures_anny_bodies_in_metres(anny_dataset):
    from semantify.data.dataset import open_dataset

    ds = open_dataset(anny_dataset)
    assert ds.num_samples == 60 and ds.space == "phenotype"
    assert ds.manifest["units"]["volume"] == "m^3" and ds.manifest["units"]["height"] == "m"
    heights = ds.scores(["height"])[:, 0]
    assert 0.3 < heights.min() and heights.max() < 2.6  # people, in metres


def test_select_keeps_descriptors_anny_can_move_independently(anny_selection):
    report = json.loads(anny_selection.read_text())
    assert report["method"] == "controllable" and report["selected"]
    assert report["paper_selected"]  # what the paper's algorithm would have kept, for comparison
    kept = [c for c in report["candidates"] if c["kept"]]
    assert {c["descriptor"] for c in kept} == set(report["selected"])
    assert all(c["reason"].startswith(("kept: reaches", "forced")) for c in kept)
    assert all(c["reason"] for c in report["candidates"] if not c["kept"])


def test_train_writes_a_bounded_bundle_with_units_and_real_random_bodies(anny_bundle):
    from semantify.mapping.bundle import load_bundle

    bundle = load_bundle(anny_bundle)
    low, high = bundle.bounds
    assert low.tolist() == [0.0] * 6 and high.tolist() == [1.0] * 6
    assert bundle.meta["format_version"] == 3 and bundle.meta["honest"]["consistency"]
    assert all(bundle.units[d] in ("m", "m^2", "m^3") for d in bundle.descriptors)
    extreme = np.array([[bundle.ranges[d][i] * f for d in bundle.descriptors] for i in (0, 1) for f in (0.2, 5.0)])
    c = bundle.predict_batch(extreme.astype(np.float32))  # far outside the slider box
    assert c.min() >= 0.0 and c.max() <= 1.0
    assert bundle.random_pool is not None and len(bundle.random_pool) > 5


def test_fit_model_on_anny_reuses_a_dataset_and_writes_a_bundle(anny_dataset, tmp_path):
    shutil.copytree(anny_dataset, tmp_path / "run" / "dataset")
    r = ok(run_cli("fit-model", "--plugin", "anny", "--scorer", "measure", "--samples", "60", "--size", "32", "--epochs", "3",
                   "--hidden", "32,32", "--k-range", "2..3", "--no-wordnet", "--selection", "paper",
                   "--no-consistency", "--out", tmp_path / "run"))
    assert "selected (" in r.stdout and "done in" in r.stdout
    meta = json.loads((tmp_path / "run" / "bundle" / "mapper.json").read_text())
    assert meta["honest"] == {"consistency": False}
    assert meta["ranges"] == meta["data_ranges"]  # the paper's ranges: the data's percentiles


def test_evaluate_an_anny_bundle_runs_expressiveness_and_fidelity(anny_bundle, tmp_path):
    out = tmp_path / "eval"
    r = ok(run_cli("evaluate", anny_bundle, "--targets", "2", "--steps", "15", "--fidelity-steps", "5",
                   "--fidelity-shapes", "1", "--out", out))
    assert "Traceback" not in r.stderr and "slider fidelity" in r.stdout
    report = json.loads((out / "evaluation.json").read_text())
    assert report["expressiveness"]["descriptors"]["error_mm_mean"] > 0
    fidelity = report["fidelity"]
    assert set(fidelity["sliders"]) == set(json.loads((anny_bundle / "mapper.json").read_text())["descriptors"])
    assert fidelity["summary"]["bounds_outside"] == 0.0
    assert (out / "fidelity.png").stat().st_size > 5000 and (out / "coverage.png").is_file()


def test_export_an_anny_body_and_refuse_a_coefficient_outside_its_bounds(anny_bundle, tmp_path):
    from semantify.apps.export import read_mesh_vertices
    from semantify.mapping.bundle import load_bundle

    bundle = load_bundle(anny_bundle)
    name = bundle.descriptors[0]
    lo, hi = bundle.reachable()[name]  # the top of what the model makes at the other defaults
    ok(run_cli("export", anny_bundle, "--set", f"{name}={hi}", "--out", tmp_path / "body.obj"))
    params = json.loads((tmp_path / "body.json").read_text())
    assert all(0.0 <= c <= 1.0 for c in params["coefficients"]["phenotype"])
    np.testing.assert_allclose(read_mesh_vertices(tmp_path / "body.obj"), bundle.vertices({name: hi}), atol=1e-5)
    one_line_error(run_cli("export", anny_bundle, "--raw", "age=1.5", "--out", tmp_path / "bad.obj"),
                   "outside the model's valid range for 'age'")
    assert not (tmp_path / "bad.obj").exists()


def test_image_to_shape_on_a_measure_bundle_explains_why_not(anny_bundle, tmp_path):
    from PIL import Image

    photo = tmp_path / "photo.png"
    Image.new("RGB", (32, 32), (200, 180, 160)).save(photo)
    one_line_error(run_cli("image-to-shape", anny_bundle, photo, "--out", tmp_path / "fits"),
                   "cannot be read from a photo")
    assert not (tmp_path / "fits").exists()


def test_image_to_shape_on_an_anny_clip_bundle(tiny_clip, tmp_path):
    import semantify
    from semantify.data.rescore import render_meshes

    run = tmp_path / "clip"
    ok(run_cli("fit-model", "--plugin", "anny", "--scorer", "clip", "--clip-model", tiny_clip.model,
               "--clip-weights", tiny_clip.weights, "--samples", "24", "--views", "front", "--size",
               tiny_clip.image_size, "--k-range", "2..3", "--num-descriptors", "2", "--epochs", "2",
               "--hidden", "32,32", "--no-wordnet", "--no-consistency", "--out", run))  # what is tested is reading a photo
    bundle = semantify.load_bundle(run / "bundle")
    image = render_meshes(bundle.model, bundle.vertices()[None], ("front",), size=96)[0, 0]
    from PIL import Image

    Image.fromarray(image).save(tmp_path / "body.png")
    ok(run_cli("image-to-shape", run / "bundle", tmp_path / "body.png", "--out", tmp_path / "fits"))
    fit = json.loads((tmp_path / "fits" / "body.json").read_text())
    assert set(fit["values"]) == set(bundle.descriptors)
    assert all(0.0 <= c <= 1.0 for c in fit["coefficients"])
    assert (tmp_path / "fits" / "body.obj").is_file() and (tmp_path / "fits" / "body.png").is_file()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_sliders_both_tabs_on_anny(anny_bundle):
    from semantify.apps.sliders import SlidersApp
    from semantify.mapping.bundle import load_bundle

    bundle = load_bundle(anny_bundle)
    app = SlidersApp([bundle], port=free_port(), shared=True).start()
    try:
        name = app.names[0]
        session = app.sessions[name]
        controls = app._controls[name]
        descriptor = bundle.descriptors[0]
        assert controls.folder.label == "anny + measure"  # the panel names the model and scorer
        unit = bundle.units[descriptor].replace("^3", "\u00b3").replace("^2", "\u00b2")
        assert controls.sliders[descriptor].label == f"{descriptor} ({unit})"
        before = app.mesh_vertices()
        app.set_value(descriptor, bundle.ranges[descriptor][1])  # the descriptors tab
        assert not np.allclose(before, app.mesh_vertices()) and not app.errors
        np.testing.assert_allclose([h.value for h in controls.raw], session.coefficients, atol=1e-5)
        app.set_raw("age", 0.8)  # the raw-coefficient tab: the descriptor values follow by a fit
        assert not app.errors, app.errors
        assert session.coefficients[1] == pytest.approx(0.8) and session.fit_error_mm is not None
        assert [h.min for h in controls.raw] == [0.0] * 6 and [h.max for h in controls.raw] == [1.0] * 6
        app._button(name, "random")
        assert not app.errors
        values = np.array([session.values[d] for d in bundle.descriptors])
        assert np.any(np.all(np.isclose(bundle.random_pool, values[None], atol=1e-6), axis=1))  # a real body
        assert session.coefficients.min() >= 0.0 and session.coefficients.max() <= 1.0
        app._button(name, "raw random")
        assert not app.errors and session.coefficients.min() >= 0.0
    finally:
        app.stop()
