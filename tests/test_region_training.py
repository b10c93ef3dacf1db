"""Consistency training over the bodies the model makes (issue 18): its settings come from the
reachable region, not the slider box's corners, and the rounds scored for real ask there too."""

from __future__ import annotations

import numpy as np
import pytest

from semantify.mapping.consistency import (
    BOX_SHARE,
    REGION_JITTER,
    draw_settings,
    region_points,
    train_consistent,
)


def corner_case(n: int = 400, seed: int = 0):
    """Two sliders over a box whose high-high corner no body reaches: s1 = c1, s2 = c2 * (1 - c1 / 2)."""
    rng = np.random.default_rng(seed)
    c = rng.uniform(0, 1, (n, 2)).astype(np.float32)

    def score(coefficients):
        coefficients = np.asarray(coefficients, np.float64)
        return np.stack([coefficients[:, 0], coefficients[:, 1] * (1 - coefficients[:, 0] / 2)], 1).astype(np.float32)

    return c, score(c), score


def test_settings_are_drawn_near_the_bodies_the_model_makes_with_a_share_over_the_box():
    _, scores, _ = corner_case()
    low, high = np.zeros(2), np.ones(2)
    s = draw_settings(scores, low, high, 4000, np.random.default_rng(1))
    assert s.shape == (4000, 2) and (s >= low).all() and (s <= high).all()
    # the corner no body reaches (s1 > 0.9 and s2 > 0.7) is asked only by the box share
    corner = (s[:, 0] > 0.9) & (s[:, 1] > 0.7)
    uniform_corner = 0.1 * 0.3  # its share of the box
    assert corner.mean() < BOX_SHARE * uniform_corner * 2
    # the rest lie within a few jitters of a real body's scores
    near = s[: int(round(4000 * (1 - BOX_SHARE)))]
    gap = np.abs(near[:, None, :] - scores[None]).max(-1).min(1)
    assert np.percentile(gap, 95) < 3 * REGION_JITTER


def test_region_points_keep_the_bodies_inside_the_slider_ranges():
    points = np.array([[0.5, 0.5], [1.5, 0.5], [0.5, -0.1]])
    np.testing.assert_array_equal(region_points(points, np.zeros(2), np.ones(2)), points[:1])
    assert region_points(points[1:], np.zeros(2), np.ones(2)) is None


def test_training_over_the_region_scores_its_rounds_and_records_how_settings_were_drawn():
    """Each round scores its settings' meshes for real, and the training settings record that
    the settings came from the region (a box-trained mapper records the box)."""
    c, scores, score = corner_case()
    asked = []

    def spy_rescore(coefficients):
        asked.append(np.asarray(coefficients))
        return score(coefficients)

    result, _ = train_consistent(scores, c, ["a", "b"], np.zeros(2), np.ones(2), (np.zeros(2), np.ones(2)),
                                 rescore=spy_rescore, rounds=2, round_settings=64, region=scores, epochs=6,
                                 hidden=(16,), batch_size=64, seed=0)
    drawn = result.settings["consistency"]["settings_drawn"]
    assert drawn == {"region_points": len(scores), "jitter": REGION_JITTER, "box_share": BOX_SHARE}
    assert len(asked) == 2 and all(len(a) == 64 for a in asked)
    box, _ = train_consistent(scores, c, ["a", "b"], np.zeros(2), np.ones(2), (np.zeros(2), np.ones(2)),
                              rescore=score, rounds=1, round_settings=32, epochs=4, hidden=(16,), batch_size=64)
    assert box.settings["consistency"]["settings_drawn"] == "box"


@pytest.mark.parametrize("region", [None, "scores"])
def test_a_region_with_no_body_inside_the_ranges_falls_back_to_the_box(region):
    c, scores, score = corner_case(100)
    far = scores + 5.0 if region else None
    result, _ = train_consistent(scores, c, ["a", "b"], np.zeros(2), np.ones(2), (np.zeros(2), np.ones(2)),
                                 rescore=score, rounds=1, round_settings=32, region=far, epochs=2,
                                 hidden=(8,), batch_size=64)
    assert result.settings["consistency"]["settings_drawn"] == "box"


def test_rounds_measured_by_worker_processes_train_the_mapper_bit_for_bit(toy_model, monkeypatch):
    """The rounds' meshes of a large job are measured in the ``measure`` scorer's worker
    processes (started for the rounds, stopped after them): the mapper's weights are those of
    rounds measured in this process."""
    import torch

    import semantify
    from semantify import nets
    from semantify.data.rescore import MeshScorer
    from semantify.scoring import measure

    words = ["height", "build index"]
    coefficients = toy_model.spaces["shape"].sampler.sample(np.arange(300), 2).astype(np.float32)
    scorer = semantify.get_scorer("measure")
    scorer.bind(toy_model)
    rescore = MeshScorer(toy_model, "shape", scorer).rescore(words)
    scores = rescore(coefficients).astype(np.float32)
    low, high = scores.min(0), scores.max(0)
    bounds = (np.full(coefficients.shape[1], -3.0), np.full(coefficients.shape[1], 3.0))

    def train():
        result, _ = train_consistent(scores, coefficients, words, low, high, bounds, rescore=rescore, rounds=2,
                                     round_settings=64, epochs=4, hidden=(16,), batch_size=64, seed=0)
        return result.mapper.network.state_dict()

    monkeypatch.setattr(nets, "usable_cores", lambda: 2)
    monkeypatch.setattr(nets, "cores_taken", lambda: False)
    here = train()
    monkeypatch.setattr(measure, "PROCESS_MIN_MESHES", 100)
    used = []
    real = measure.MeasureWorkers.measure
    monkeypatch.setattr(measure.MeasureWorkers, "measure", lambda self, *a: used.append(len(a[0])) or real(self, *a))
    there = train()
    assert used == [64, 64] and scorer._workers is None
    assert here.keys() == there.keys() and all(torch.equal(here[k], there[k]) for k in here)
