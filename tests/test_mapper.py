"""The mapper, its training and the bundle on disk (plain arrays and the toy model)."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings

import numpy as np
import pytest

from semantify.errors import BundleError, InputError
from semantify.mapping.bundle import FORMAT_VERSION, load_bundle, save_bundle, score_ranges
from semantify.mapping.mapper import split_indices, train_mapper, vertex_error_mm


def linear_problem(n=600, k=3, d=4, seed=0, noise=0.01):
    """Scores that are a noisy linear function of coefficients, so the inverse is learnable."""
    rng = np.random.default_rng(seed)
    coefficients = rng.standard_normal((n, d)).astype(np.float32)
    mixing = np.linalg.qr(rng.standard_normal((max(d, k), max(d, k))))[0][:d, :k].astype(np.float32)  # well conditioned
    scores = coefficients @ mixing * 3.0 + 20.0 + noise * rng.standard_normal((n, k)).astype(np.float32)
    return scores, coefficients


@pytest.fixture(scope="module")
def toy_bundle(tmp_path_factory):
    """A small bundle for the toy model's shape space: 4 descriptors that see the 4 coefficients."""
    from semantify.default_plugins.toy import ToyModel

    model = ToyModel()
    rng = np.random.default_rng(1)
    coefficients = np.clip(rng.standard_normal((500, 4)), -2, 2).astype(np.float32)
    scores = coefficients @ np.diag([2.0, 1.0, 1.5, 0.5]).astype(np.float32) + 10.0
    result = train_mapper(scores, coefficients, epochs=60, batch_size=64, lr=1e-3, seed=0)
    path = save_bundle(
        tmp_path_factory.mktemp("bundles") / "toy",
        mapper=result,
        descriptors=["tall", "broad shoulders", "wide hips", "belly"],
        scores=scores,
        model_reference=model.reference(),
        space="shape",
        scorer_reference={"name": "measure", "options": {}},
        templates=(),
        selection={"kept": ["tall"]},
    )
    return path, result, scores


def test_training_learns_the_inverse_of_a_linear_scoring():
    scores, coefficients = linear_problem(k=4, d=4)
    result = train_mapper(scores, coefficients, epochs=30, batch_size=240, lr=3e-3, seed=0)
    assert result.val_rmse < 0.25 * result.baseline_val_rmse
    assert len(result.history) == 30
    assert result.history[-1]["val_loss"] < result.history[0]["val_loss"]
    assert len(result.val_indices) == 120 and len(result.train_indices) == 480
    assert not set(result.val_indices) & set(result.train_indices)


def test_training_with_the_same_seed_gives_the_same_mapper():
    scores, coefficients = linear_problem(n=200)
    a = train_mapper(scores, coefficients, epochs=3, batch_size=50, seed=3)
    b = train_mapper(scores, coefficients, epochs=3, batch_size=50, seed=3)
    c = train_mapper(scores, coefficients, epochs=3, batch_size=50, seed=4)
    assert np.array_equal(a.mapper.predict(scores[:5]), b.mapper.predict(scores[:5]))
    assert not np.array_equal(a.mapper.predict(scores[:5]), c.mapper.predict(scores[:5]))


def test_paper_architecture_is_the_default():
    scores, coefficients = linear_problem(n=100, k=3, d=10)
    result = train_mapper(scores, coefficients, epochs=1)
    shapes = [tuple(v.shape) for k, v in result.mapper.state_dict().items() if k.endswith("weight")]
    assert shapes == [(800, 3), (500, 800), (10, 500)]
    assert result.settings["batch_size"] == 1500 and result.settings["lr"] == 1e-4


def test_nan_scores_are_refused_with_the_row():
    scores, coefficients = linear_problem(n=50)
    scores[7, 1] = np.nan
    with pytest.raises(InputError, match="NaN.*row 7"):
        train_mapper(scores, coefficients, epochs=1)


def test_mismatched_rows_are_refused():
    scores, coefficients = linear_problem(n=50)
    with pytest.raises(InputError, match="must match"):
        train_mapper(scores[:40], coefficients, epochs=1)


def test_split_is_seeded_and_complete():
    tr, va = split_indices(100, 0.2, seed=5)
    tr2, va2 = split_indices(100, 0.2, seed=5)
    assert np.array_equal(va, va2) and len(va) == 20
    assert sorted(np.concatenate([tr, va]).tolist()) == list(range(100))


def test_ranges_are_percentiles_and_defaults_medians():
    s = np.arange(101, dtype=np.float32)[:, None]
    ranges, defaults = score_ranges(s, ["x"])
    assert ranges["x"] == pytest.approx((1.0, 99.0))
    assert defaults["x"] == pytest.approx(50.0)


def test_bundle_reproduces_the_trained_mapper(toy_bundle):
    path, result, scores = toy_bundle
    bundle = load_bundle(path)
    assert np.allclose(bundle.predict_batch(scores[:10]), result.mapper.predict(scores[:10]), atol=0)
    assert bundle.descriptors == ["tall", "broad shoulders", "wide hips", "belly"]
    assert bundle.space == "shape" and bundle.coefficient_dim == 4
    assert bundle.meta["format_version"] == FORMAT_VERSION
    assert bundle.selection == {"kept": ["tall"]}
    lo, hi = bundle.ranges["tall"]
    assert lo < bundle.defaults["tall"] < hi


def test_the_same_weights_give_the_same_weights_file_bytes(toy_bundle):
    """safetensors orders its metadata by a hash map; the file's bytes must not depend on it."""
    import struct

    from safetensors.torch import load_file

    from semantify.mapping.bundle import WEIGHTS_FILE, weights_bytes

    path, result, _ = toy_bundle
    state = result.mapper.network.state_dict()
    files = {weights_bytes(state) for _ in range(12)}
    assert len(files) == 1
    raw = files.pop()
    (n,) = struct.unpack("<Q", raw[:8])
    assert raw[8 : 8 + n].startswith(b'{"__metadata__":{"format":"semantify-bundle","format_version":')
    assert raw == (path / WEIGHTS_FILE).read_bytes()
    loaded = load_file(str(path / WEIGHTS_FILE))
    assert all(np.array_equal(loaded[k].numpy(), v.numpy()) for k, v in state.items())


def test_bundle_predict_fills_missing_descriptors_with_defaults(toy_bundle):
    bundle = load_bundle(toy_bundle[0])
    full = bundle.predict(bundle.defaults)
    assert np.array_equal(bundle.predict(), full)
    taller = bundle.predict({"tall": bundle.ranges["tall"][1]})
    assert taller[0] > full[0] + 1.0  # the height coefficient rises with "tall"


def test_bundle_rejects_unknown_descriptor_listing_its_own(toy_bundle):
    bundle = load_bundle(toy_bundle[0])
    with pytest.raises(InputError, match="no descriptor 'fat'.*tall, broad shoulders"):
        bundle.predict({"fat": 1.0})


def test_bundle_vertices_move_with_the_sliders(toy_bundle):
    bundle = load_bundle(toy_bundle[0])
    short = bundle.vertices({"tall": bundle.ranges["tall"][0]})
    tall = bundle.vertices({"tall": bundle.ranges["tall"][1]})
    assert short.shape == tall.shape == (bundle.model.num_vertices, 3)
    assert tall[:, 1].max() - short[:, 1].max() > 0.1  # metres


def test_predict_torch_is_differentiable(toy_bundle):
    import torch

    bundle = load_bundle(toy_bundle[0])
    x = torch.tensor(bundle.values_vector()[None], requires_grad=True)
    bundle.predict_torch(x).sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def test_bundle_written_here_gives_identical_outputs_in_another_process(toy_bundle):
    path, _, scores = toy_bundle
    probe = scores[:6]
    code = (
        "import sys, json, numpy as np\n"
        "from semantify.mapping.bundle import load_bundle\n"
        "b = load_bundle(sys.argv[1])\n"
        "x = np.array(json.loads(sys.argv[2]), np.float32)\n"
        "print(json.dumps(b.predict_batch(x).astype(float).tolist()))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(path), json.dumps(probe.astype(float).tolist())],
        capture_output=True, text=True, check=True,
    )
    other = np.array(json.loads(out.stdout), np.float32)
    here = load_bundle(path).predict_batch(probe)
    assert np.array_equal(other, here)


def test_bundle_for_a_model_whose_files_differ_warns(toy_bundle, tmp_path):
    import shutil

    path = tmp_path / "copy"
    shutil.copytree(toy_bundle[0], path)
    meta = json.loads((path / "mapper.json").read_text())
    meta["model"]["file_hash"] = "sha256:0000000000000000"
    (path / "mapper.json").write_text(json.dumps(meta))
    bundle = load_bundle(path)
    with pytest.warns(UserWarning, match="files differ.*sha256:0000000000000000"):
        _ = bundle.model
    assert bundle.warnings and "file hash" in bundle.warnings[0]


def test_bundle_for_the_same_model_does_not_warn(toy_bundle):
    bundle = load_bundle(toy_bundle[0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _ = bundle.model
    assert bundle.warnings == []


def test_missing_damaged_and_newer_bundles_raise_bundle_error(toy_bundle, tmp_path):
    import shutil

    with pytest.raises(BundleError, match="no bundle at"):
        load_bundle(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BundleError, match="not a bundle"):
        load_bundle(tmp_path / "empty")
    newer = tmp_path / "newer"
    shutil.copytree(toy_bundle[0], newer)
    meta = json.loads((newer / "mapper.json").read_text())
    meta["format_version"] = FORMAT_VERSION + 1
    (newer / "mapper.json").write_text(json.dumps(meta))
    with pytest.raises(BundleError, match="newer.*upgrade"):
        load_bundle(newer)
    damaged = tmp_path / "damaged"
    shutil.copytree(toy_bundle[0], damaged)
    (damaged / "mapper.safetensors").write_bytes(b"\x00" * 20)
    with pytest.raises(BundleError, match="damaged"):
        load_bundle(damaged)


def test_save_bundle_does_not_overwrite_silently(toy_bundle):
    path, result, scores = toy_bundle
    kwargs = dict(
        mapper=result, descriptors=["a", "b", "c", "d"], scores=scores,
        model_reference={"name": "toy", "options": {}, "file_hash": None}, space="shape", scorer_reference=None,
    )
    with pytest.raises(BundleError, match="already exists.*--overwrite"):
        save_bundle(path, **kwargs)
    before = load_bundle(path).descriptors
    assert before == ["tall", "broad shoulders", "wide hips", "belly"]
    assert not [p for p in path.parent.iterdir() if p.name.startswith(".")]  # no temp folders left


def test_vertex_error_is_zero_for_equal_and_grows_with_offset(toy_model):
    c = np.zeros((3, 4), np.float32)
    assert vertex_error_mm(toy_model, "shape", c, c) == 0.0
    off = c.copy()
    off[:, 0] = 1.0
    err = vertex_error_mm(toy_model, "shape", off, c)
    assert 1.0 < err < 60.0  # one unit moves the most-moved vertex 60 mm


def test_vertex_errors_against_one_target_equal_each_prediction_alone(toy_model):
    """The evaluation's two errors (the mapper's, the mean shape's) against one target set: a
    (D,) baseline is the error of that shape repeated for every sample."""
    from semantify.mapping.mapper import vertex_errors_mm

    sampler = toy_model.spaces["shape"].sampler
    target, predicted = sampler.sample(np.arange(40), 1), sampler.sample(np.arange(40), 2)
    mean = target.mean(0)
    mapped, baseline = vertex_errors_mm(toy_model, "shape", target, [predicted, mean], batch_size=16)
    assert mapped == pytest.approx(vertex_error_mm(toy_model, "shape", predicted, target), rel=1e-6)
    assert baseline == pytest.approx(vertex_error_mm(toy_model, "shape", np.repeat(mean[None], 40, 0), target), rel=1e-6)
    assert 0 < baseline and mapped > baseline  # random shapes are further off than their mean
    with pytest.raises(InputError, match="prediction"):
        vertex_errors_mm(toy_model, "shape", target, [predicted[:3]])


def test_bundle_without_a_validation_split_still_saves(tmp_path):
    scores, coefficients = linear_problem(n=50)
    result = train_mapper(scores, coefficients, epochs=2, val_fraction=0.0)
    path = save_bundle(tmp_path / "b", mapper=result, descriptors=["x", "y", "z"], scores=scores,
                       model_reference={"name": "toy", "options": {}, "file_hash": None}, space="shape",
                       scorer_reference=None)
    assert load_bundle(path).meta["training"]["val_rmse"] is None
