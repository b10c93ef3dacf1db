"""The paper's evaluation: coverage / overlap (both definitions), expressiveness, the CLI report."""

from __future__ import annotations

import json

import numpy as np
import pytest

from semantify.evaluation.evaluate import (
    coverage_overlap,
    descriptor_displacements,
    evaluate_bundle,
    fit_descriptors,
    normalised_displacement,
)
from semantify.mapping.bundle import load_bundle
from semantify.models.sampling import held_out_coefficients
from tests.fixtures.cli import one_line_error, run_cli


# -- the maths on plain arrays ---------------------------------------------------------------
def test_disjoint_covered_sets_have_no_overlap_and_coverage_is_their_union():
    delta = np.zeros((2, 10))
    delta[0, :3] = 1.0
    delta[1, 5:9] = [1.0, 0.8, 0.5, 0.31]
    r = coverage_overlap(delta, theta=0.3, descriptors=["a", "b"])
    assert r.overlap_iou == 0.0 and r.overlap_shared == 0.0
    assert r.coverage == pytest.approx(0.7) and r.covered == pytest.approx([0.3, 0.4])
    assert r.exclusive == [1.0, 1.0]


def test_identical_covered_sets_overlap_fully_under_both_definitions():
    delta = np.tile(np.array([1.0, 0.9, 0.0, 0.0]), (3, 1))
    r = coverage_overlap(delta, theta=0.3)
    assert r.overlap_iou == pytest.approx(1.0)  # paper: mean pairwise IoU
    assert r.overlap_shared == pytest.approx(1 - 2 / 6)  # public code: 1 - |union| / sum |covered|
    assert r.coverage == pytest.approx(0.5) and r.exclusive == [0.0, 0.0, 0.0]


def test_partial_overlap_matches_hand_computed_iou():
    covered = np.array([[1, 1, 1, 0, 0], [0, 1, 1, 1, 0]], float)  # |A∩B| = 2, |A∪B| = 4
    r = coverage_overlap(covered, theta=0.5)
    assert r.iou[0][1] == pytest.approx(0.5) and r.overlap_iou == pytest.approx(0.5)
    assert r.overlap_shared == pytest.approx(1 - 4 / 6)


def test_displacement_is_normalised_by_its_maximum_and_threshold_is_strict():
    low = np.zeros((4, 3))
    high = np.array([[2.0, 0, 0], [0, 1.0, 0], [0, 0, 0.6], [0, 0, 0]])
    d = normalised_displacement(low, high)
    assert d == pytest.approx([1.0, 0.5, 0.3, 0.0])
    assert coverage_overlap(d[None], theta=0.3).covered == [0.5]  # 0.3 itself is not covered


# -- on trained toy bundles ------------------------------------------------------------------
def test_descriptors_moving_disjoint_parts_have_near_zero_overlap(disjoint_app_bundle):
    from semantify.default_plugins.toy import HEIGHT

    bundle = load_bundle(disjoint_app_bundle.path)
    delta = descriptor_displacements(bundle)
    r = coverage_overlap(delta, theta=0.3, descriptors=bundle.descriptors)
    assert r.overlap_iou < 0.02 and r.overlap_shared < 0.02
    assert r.coverage == pytest.approx(sum(r.covered), abs=0.01)  # the union: nothing counted twice
    y = bundle.model.neutral_vertices()[:, 1] / HEIGHT
    shoulders, hips = delta[0] > 0.3, delta[1] > 0.3
    assert y[shoulders].min() > 0.45 and y[shoulders].max() < 0.83  # the shoulder-girth band
    assert y[hips].min() > 0.07 and y[hips].max() < 0.5  # the hip-girth band
    assert shoulders.mean() > 0.15 and hips.mean() > 0.15


def test_expressiveness_fits_targets_far_better_than_the_neutral_mesh(toy_app_bundle):
    bundle = load_bundle(toy_app_bundle.path)
    report = evaluate_bundle(bundle, targets=4, steps=300, recover=False)
    e = report.expressiveness
    assert e["descriptors"]["error_mm_mean"] < 0.1 * e["neutral_error_mm_mean"]
    assert e["raw_coefficients"]["error_mm_mean"] < 0.05  # the baseline can match exactly
    assert 1 <= e["descriptors"]["steps_mean"] <= 300 and e["descriptors"]["count"] == 4


def test_held_out_targets_are_not_the_training_samples(toy_app_bundle):
    bundle = load_bundle(toy_app_bundle.path)
    held = held_out_coefficients(bundle.model, "shape", 5, seed=0)
    train = bundle.model.spaces["shape"].sampler.sample(np.arange(800), 0)
    assert not any(np.allclose(h, t) for h in held for t in train)


def test_descriptor_fit_stays_within_the_slider_ranges(toy_app_bundle):
    bundle = load_bundle(toy_app_bundle.path)
    huge = bundle.model.vertices(shape=np.array([[6.0, 0, 0, 0]]))[0].numpy()  # beyond any slider
    fit = fit_descriptors(bundle, huge[None], steps=300)
    lo, hi = bundle.ranges["tall"]
    assert lo - 1e-4 <= fit.parameters[0, 0] <= hi + 1e-4
    assert fit.parameters[0, 0] == pytest.approx(hi, abs=0.05 * (hi - lo))  # pushed to the end


def test_cli_evaluate_prints_tables_and_writes_json_and_heatmap(toy_app_bundle, tmp_path):
    out = tmp_path / "eval"
    result = run_cli("evaluate", str(toy_app_bundle.path), "--targets", "3", "--steps", "150", "--out", str(out))
    assert result.returncode == 0, result.stderr
    for text in ("coverage / overlap", "broad shoulders", "mean pairwise IoU", "expressiveness", "raw coefficients"):
        assert text in result.stdout
    doc = json.loads((out / "evaluation.json").read_text())
    assert doc["format"] == "semantify-evaluation"
    assert set(doc["coverage"]) >= {"coverage", "overlap_iou", "overlap_shared", "covered", "iou"}
    assert doc["coverage"]["descriptors"] == list(toy_app_bundle.descriptors)
    png = out / "coverage.png"
    assert png.stat().st_size > 5000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_evaluate_json_is_parseable(toy_app_bundle, tmp_path):
    result = run_cli("evaluate", toy_app_bundle.path, "--targets", "0", "--json", "--out", tmp_path)
    assert result.returncode == 0, result.stderr
    doc = json.loads(result.stdout)
    assert 0.0 < doc["coverage"]["coverage"] <= 1.0 and doc["expressiveness"] == {}
    assert doc == json.loads((tmp_path / "evaluation.json").read_text())


def test_bundle_from_a_newer_format_is_one_clear_error(toy_app_bundle, tmp_path):
    import shutil

    newer = tmp_path / "newer"
    shutil.copytree(toy_app_bundle.path, newer)
    meta = json.loads((newer / "mapper.json").read_text())
    meta["format_version"] = 99
    (newer / "mapper.json").write_text(json.dumps(meta))
    one_line_error(run_cli("evaluate", newer), "newer semantify (format 99", "upgrade")
