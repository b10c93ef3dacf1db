"""Slider fidelity: the measurement itself, toy bundles pinned, and consistency training fixing
a planted entangled case that plain regression leaves entangled."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import cached_property
from typing import Any

import numpy as np
import pytest

from semantify.evaluation.fidelity import bounds_violations, measure_fidelity, sweep_metrics, sweep_settings
from semantify.models.sampling import Sampler, sample_rngs


def mesh_score_fn(model: Any, space: str, descriptors: Sequence[str]) -> Callable[[Any], Any]:
    """The exact score function for ``measure`` descriptors that can be measured differentiably:
    the model's vertices, then :func:`~semantify.scoring.measure.measure_torch` (no surrogate)."""
    from semantify.scoring.measure import measure_torch, normalise_name

    names = [normalise_name(d) for d in descriptors]
    faces = np.asarray(model.faces)

    def score(coefficients):
        return measure_torch(model.vertices(**{space: coefficients}), faces, names, model.up, model.front)

    return score


# -- the maths -------------------------------------------------------------------------------
def test_an_honest_response_has_slope_one_no_cross_effect_and_every_step_the_right_way():
    low, high = np.array([0.0, 10.0]), np.array([1.0, 30.0])
    settings = sweep_settings(np.array([[0.5, 20.0]]), low, high, steps=11)
    m = sweep_metrics(settings, settings.copy(), low, high)
    np.testing.assert_allclose(m["own_slope"], [1.0, 1.0])
    np.testing.assert_allclose(m["max_abs_cross"], [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(m["right_way"], [1.0, 1.0])



# -- the maths -------------------------------------------------------------------------------
def test_a_slider_that_drags_another_shows_in_the_cross_matrix_in_units_of_the_ranges():
    low, high = np.array([0.0, 10.0]), np.array([1.0, 30.0])
    settings = sweep_settings(np.array([[0.5, 20.0]]), low, high, steps=11)
    measured = settings.copy()
    # sweeping slider 0 over its range moves descriptor 1 by half of descriptor 1's range (10 of 20)
    measured[:, 0, :, 1] += 10.0 * (settings[:, 0, :, 0] - 0.5)
    measured[:, 1, :, 1] = 20.0  # slider 1 does nothing
    m = sweep_metrics(settings, measured, low, high)
    assert m["cross"][0, 1] == pytest.approx(0.5)
    assert m["own_slope"][1] == pytest.approx(0.0) and m["right_way"][1] == 0.0


def test_bounds_violations_count_settings_outside_and_the_largest_excess():
    c = np.array([[0.5, 0.5], [1.2, 0.5], [-0.1, 0.9]])
    v = bounds_violations(c, np.zeros(2), np.ones(2))
    assert v["outside"] == pytest.approx(2 / 3) and v["max_excess"] == pytest.approx(0.2)


# -- a toy bundle trained the default way, re-measured ---------------------------------------
@pytest.fixture(scope="module")
def toy_run(tmp_path_factory):
    """The toy model's measures (1,200 samples) and its default bundle: controllable selection,
    consistency training over the honest ranges."""
    from semantify.data.generate import generate
    from semantify.pipeline import default_descriptor_set, run_selection, run_training

    root = tmp_path_factory.mktemp("toy-fidelity")
    ds = generate(root / "dataset", model="toy", scorer="measure", samples=1200, seed=0, size=32)  # a small contact sheet
    selection = run_selection(ds, default_descriptor_set(ds), use_wordnet=False, k_range="2..4")
    path, _ = run_training(ds, selection.selected, root / "bundle", selection=selection, epochs=40,
                           batch_size=128, lr=2e-3, hidden=(128, 128))
    return ds, selection, path


def test_toy_default_bundle_sliders_are_honest(toy_run):
    from semantify.evaluation.fidelity import bundle_fidelity
    from semantify.mapping.bundle import load_bundle

    _, selection, path = toy_run
    bundle = load_bundle(path)
    report = bundle_fidelity(bundle, steps=11, shapes=2, box=32)
    assert len(bundle.descriptors) >= 3  # the toy's measures are independent: several sliders
    for name, s in report["sliders"].items():
        assert s["own_slope"] >= 0.9, name
        assert s["max_abs_cross"] <= 0.1, name
        assert s["right_way"] >= 0.9, name
    assert report["bounds"]["sweeps"]["outside"] == 0.0 and report["bounds"]["box"]["outside"] == 0.0
    assert report["box"]["consistency_error_mean"] < 0.05
    # on the toy every slider reaches (nearly) its whole data range alone
    assert min(bundle.meta["honest"]["reach"].values()) > 0.8


def test_selection_report_says_why_each_descriptor_was_kept(toy_run):
    _, selection, _ = toy_run
    report = selection.report
    assert report["method"] == "controllable" and report["paper_selected"]
    for c in report["candidates"]:
        if c["kept"]:
            assert c["reason"].startswith("kept: reaches")
        else:
            assert c["reason"] and c["reason"] != "kept"


# -- the planted entangled case ---------------------------------------------------------------
class BodySize(Sampler):
    """Toy shapes that all follow one "body size": coefficient i = 1.2 size + 0.25 noise_i."""

    def __init__(self, dim: int):
        self.dim = dim

    def sample(self, indices, seed):
        out = np.empty((len(indices), self.dim))
        for row, rng in enumerate(sample_rngs(indices, seed)):
            out[row] = np.clip(1.2 * rng.standard_normal() + 0.25 * rng.standard_normal(self.dim), -2, 2)
        return out.astype(np.float32)

    def describe(self):
        return {"kind": "body size", "dim": self.dim}

    def bounds(self):
        return np.full(self.dim, -2.0, np.float32), np.full(self.dim, 2.0, np.float32)


def size_toy():
    from semantify.default_plugins.toy import ToyModel
    from semantify.interfaces import CoefficientSpace

    class SizeToy(ToyModel):
        @cached_property
        def spaces(self):
            spaces = dict(super().spaces)
            spaces["shape"] = CoefficientSpace("shape", 4, BodySize(4), spaces["shape"].labels)
            return spaces

    return SizeToy(rings=24, segments=16)


def test_consistency_training_fixes_a_planted_entangled_case_plain_regression_leaves(tmp_path):
    import torch

    from semantify.mapping.consistency import train_consistent
    from semantify.mapping.mapper import train_mapper
    from semantify.scoring.measure import measure_meshes

    model = size_toy()
    names = ["height", "width"]  # both follow body size in the data: r = 0.85
    coefficients = model.spaces["shape"].sampler.sample(np.arange(600), 0)
    vertices = model.vertices(shape=coefficients).detach().numpy()
    scores = measure_meshes(vertices, model.faces, model.up, model.front, names)
    assert np.corrcoef(scores.T)[0, 1] > 0.8
    low, high = np.percentile(scores, 1, 0), np.percentile(scores, 99, 0)
    bounds = model.spaces["shape"].coefficient_bounds()

    def rescore(c):
        with torch.no_grad():
            v = model.vertices(shape=torch.as_tensor(np.asarray(c, np.float32))).numpy()
        return measure_meshes(v, model.faces, model.up, model.front, names)

    shapes = rescore(model.spaces["shape"].sampler.sample(np.arange(10**7, 10**7 + 2), 0))
    options = {"hidden": (64, 64), "epochs": 30, "batch_size": 64, "lr": 3e-3}

    def fidelity(mapper):
        return measure_fidelity(mapper.predict, rescore, names, low, high, np.median(scores, 0), shapes=shapes,
                                bounds=bounds, steps=11, box=32)

    plain = fidelity(train_mapper(scores, coefficients, bounds=bounds, **options).mapper)
    honest_result, _ = train_consistent(scores, coefficients, names, low, high, bounds, box_batch=64,
                                        score_fn=mesh_score_fn(model, "shape", names), **options)
    honest = fidelity(honest_result.mapper)
    # plain regression: the width slider does a fraction of what it says and drags height along
    assert plain["sliders"]["width"]["own_slope"] < 0.8 or plain["summary"]["max_abs_cross"] > 0.15
    assert plain["box"]["consistency_error_mean"] > 0.08
    # consistency training: both sliders move their own measure, and only it
    for name in names:
        assert honest["sliders"][name]["own_slope"] >= 0.9, name
        assert honest["sliders"][name]["max_abs_cross"] <= 0.08, name
    assert honest["box"]["consistency_error_mean"] < 0.5 * plain["box"]["consistency_error_mean"]
    assert honest["summary"]["bounds_outside"] == 0.0


def test_fidelity_of_a_clip_bundle_scores_renders_made_as_its_dataset_was(clip_app_bundle):
    from semantify.evaluation.fidelity import bundle_fidelity
    from semantify.mapping.bundle import load_bundle

    bundle = load_bundle(clip_app_bundle.path)
    assert bundle.needs_images
    report = bundle_fidelity(bundle, steps=3, shapes=1, box=4)
    assert set(report["sliders"]) == set(clip_app_bundle.descriptors)
    measured = np.array(report["sliders"]["tall"]["measured"]["tall"])
    assert np.isfinite(measured).all() and np.ptp(measured) > 0  # the renders changed, and so did CLIP's scores
    assert report["scorer"]["name"] == "clip" and len(report["bases"]) == 2


def test_consistency_training_reports_one_progress_total_over_its_rounds():
    """The CLI's training bar: every report has the whole epoch count as its total, and the
    epochs count up to it (a bar that showed 150/75 after the real re-scoring rounds)."""
    from semantify.mapping.consistency import train_consistent

    rng = np.random.default_rng(0)
    coefficients = rng.uniform(-1, 1, (200, 2)).astype(np.float32)
    scores = np.stack([coefficients[:, 0] + 0.5 * coefficients[:, 1], coefficients[:, 1]], 1)
    seen = []
    train_consistent(scores, coefficients, ["a", "b"], scores.min(0), scores.max(0),
                     (np.full(2, -1.0), np.full(2, 1.0)), rescore=lambda c: np.stack([c[:, 0] + 0.5 * c[:, 1], c[:, 1]], 1),
                     rounds=2, round_settings=16, epochs=6, hidden=(16,), batch_size=64,
                     progress=lambda epoch, total, **losses: seen.append((epoch, total)))
    assert {total for _, total in seen} == {6}
    assert [epoch for epoch, _ in seen] == sorted(epoch for epoch, _ in seen) and seen[-1][0] == 6
