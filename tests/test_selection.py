"""Descriptor selection on score matrices built so that the right answer is known."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from semantify.errors import SelectionError
from semantify.selection import wordnet
from semantify.selection.clusters import choose_clusters, cluster_features, parse_k_range
from semantify.selection.relations import find_relations
from semantify.selection.select import (
    assign_clusters,
    correlation_matrix,
    greedy_pick,
    median_threshold,
    meet_count,
    select_descriptors,
    vote_matrix,
)

GROUPS = ("a", "b", "c")


def latent_problem(n=600, seed=0):
    """Three latent signals, each copied (noisily, at falling strength) into three descriptors;
    "tall" follows a fourth signal, its declared antonym "short" a fifth (so only the antonym
    rule can drop it), and "flat" barely moves. Embeddings see the first three signals."""
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((n, 5))
    names, cols = [], []
    for g, gi in zip(GROUPS, range(3), strict=True):
        for j in range(3):
            names.append(f"{g}{j}")
            cols.append(20 + (1.5 - 0.3 * j) * z[:, gi] + 0.25 * rng.standard_normal(n))
    names += ["tall", "short", "flat"]
    cols += [20 + 1.2 * z[:, 3], 20 + 1.1 * z[:, 4], 20 + 1e-3 * rng.standard_normal(n)]
    emb = np.concatenate([z[:, :3], 0.1 * rng.standard_normal((n, 2))], 1)[:, None, :]
    return np.stack(cols, 1).astype(np.float32), names, emb.astype(np.float32)


@pytest.fixture(scope="module")
def problem():
    return latent_problem()


def run(problem, **kw):
    scores, names, emb = problem
    kw.setdefault("antonyms", [("tall", "short")])
    kw.setdefault("use_wordnet", False)
    return select_descriptors(scores, names, emb, seed=0, **kw)


def group_of(name):
    return name[0] if name[0] in GROUPS and name[1:].isdigit() else name


def reason(result, name):
    return next(c["reason"] for c in result.report["candidates"] if c["descriptor"] == name)


def test_selection_keeps_one_descriptor_per_latent_signal(problem):
    result = run(problem)
    groups = [group_of(n) for n in result.selected]
    assert sorted(groups) == ["a", "b", "c", "tall"]
    # the strongest copy of each signal wins (highest variance)
    assert {"a0", "b0", "c0"} <= set(result.selected)


def test_selection_drops_the_declared_antonym_and_says_why(problem):
    result = run(problem)
    assert "short" not in result.selected
    assert reason(result, "short") == "antonym of tall"


def test_selection_drops_the_flat_descriptor(problem):
    result = run(problem)
    assert "flat" not in result.selected
    assert reason(result, "flat").startswith("flat")


def test_dropped_copies_name_their_kept_twin_and_r(problem):
    result = run(problem)
    why = reason(result, "a1")
    assert why.startswith("correlated with a") and "r=0.9" in why


def test_include_forces_a_weaker_copy_in_and_its_twin_out(problem):
    result = run(problem, include=["b2"])
    assert "b2" in result.selected and "b0" not in result.selected
    assert reason(result, "b2") == "forced in with --include"
    assert "correlated with b2" in reason(result, "b0")


def test_num_descriptors_cuts_the_lowest_variance_picks(problem):
    full = run(problem)
    result = run(problem, num_descriptors=2)
    assert len(result.selected) == 2
    variance = dict(zip(problem[1], problem[0].var(0), strict=True))
    assert set(result.selected) == set(sorted(full.selected, key=lambda n: -variance[n])[:2])
    dropped = [n for n in full.selected if n not in result.selected]
    assert all("cut to meet --num-descriptors 2" in reason(result, n) for n in dropped)


def test_num_descriptors_adds_back_filtered_descriptors_by_variance(problem):
    result = run(problem, num_descriptors=6)
    assert len(result.selected) == 6
    added = [c for c in result.report["candidates"] if c["reason"].startswith("added back")]
    assert len(added) == 2
    assert {c["descriptor"] for c in added} == {"a1", "b1"}  # the two largest variances left


def test_include_and_num_descriptors_together_keep_the_forced_word(problem):
    result = run(problem, include=["c2"], num_descriptors=1)
    assert result.selected == ["c2"]


def test_report_describes_every_candidate(problem, tmp_path):
    result = run(problem)
    files = result.write(tmp_path)
    report = json.loads(Path(files["selection.json"]).read_text())
    assert [c["descriptor"] for c in report["candidates"]] == problem[1]
    for c in report["candidates"]:
        assert set(c) >= {"cluster", "votes", "variance", "kept", "reason"}
        assert c["reason"]
    assert report["selected"] == result.selected
    assert report["relations"]["sources"][0].startswith("pairs declared")
    for png in ("correlation.png", "clusters.png"):
        data = Path(files[png]).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_selection_is_seeded(problem):
    a, b = run(problem), run(problem)
    assert a.selected == b.selected and a.report["clusters"] == b.report["clusters"]


def test_nan_scores_are_a_one_line_error(problem):
    scores, names, emb = problem
    bad = scores.copy()
    bad[3, 4] = np.nan
    with pytest.raises(SelectionError, match="scores of 'b1' contain 1 NaN.*row 3"):
        select_descriptors(bad, names, emb, use_wordnet=False)


def test_fewer_samples_than_clusters_is_a_clear_error(problem):
    scores, names, emb = problem
    with pytest.raises(SelectionError, match="2 samples are too few for 2 clusters"):
        select_descriptors(scores[:2], names, emb[:2], use_wordnet=False)
    with pytest.raises(SelectionError, match="too few for 5 clusters"):
        select_descriptors(scores[:5], names, emb[:5], k_range="5..8", use_wordnet=False)


def test_include_of_an_unscored_word_is_an_error(problem):
    with pytest.raises(SelectionError, match="--include 'giant' is not among"):
        run(problem, include=["giant"])


# ---- the steps -----------------------------------------------------------------------------
def test_k_by_silhouette_finds_well_separated_blobs():
    rng = np.random.default_rng(0)
    centres = np.array([[0, 0], [10, 0], [0, 10], [10, 10]], float)
    x = np.concatenate([c + 0.3 * rng.standard_normal((50, 2)) for c in centres])
    clusters = choose_clusters(x, (2, 8), seed=0)
    assert clusters.k == 4
    assert sorted(clusters.sizes()) == [50, 50, 50, 50]
    assert set(clusters.silhouette) == set(range(2, 9))


def test_cluster_features_average_views_and_keep_unit_vectors_on_the_sphere():
    rng = np.random.default_rng(0)
    e = rng.standard_normal((10, 2, 8))
    e /= np.linalg.norm(e, axis=-1, keepdims=True)
    f = cluster_features(e)
    assert f.shape == (10, 8)
    assert np.allclose(np.linalg.norm(f, axis=1), 1.0)
    measures = np.array([[1.7, 0.8], [1.6, 0.9], [1.8, 0.7]])[:, None]
    assert np.allclose(cluster_features(measures).std(0), 1.0)  # units do not dominate


def test_votes_are_top_k_per_sample_normalised_by_cluster_size():
    scores = np.array([[3, 2, 1, 0], [3, 2, 1, 0], [0, 1, 2, 3]], float)
    labels = np.array([0, 0, 1])
    votes = vote_matrix(scores, labels, 2, top=2)
    assert np.allclose(votes, [[1, 1, 0, 0], [0, 0, 1, 1]])
    assert assign_clusters(votes).tolist() == [0, 0, 1, 1]


def test_descriptor_without_votes_gets_no_cluster():
    scores = np.array([[3, 2, 0], [3, 2, 0]], float)
    votes = vote_matrix(scores, np.array([0, 1]), 2, top=2)
    assert assign_clusters(votes).tolist()[2] == -1


def test_correlation_of_a_constant_column_is_zero():
    s = np.stack([np.arange(5.0), -np.arange(5.0), np.ones(5)], 1)
    r = correlation_matrix(s)
    assert r[0, 1] == pytest.approx(-1.0) and r[0, 2] == 0.0 and r[2, 2] == 1.0


def test_median_threshold_has_a_floor():
    r = np.array([[1, 0.9, 0.8], [0.9, 1, 0.7], [0.8, 0.7, 1]])
    assert median_threshold(r) == pytest.approx(0.8)
    assert median_threshold(np.eye(3) + 0.01) == pytest.approx(0.3)


def test_greedy_pick_uses_absolute_correlation():
    r = np.array([[1, -0.9, 0.1], [-0.9, 1, 0.0], [0.1, 0.0, 1]])
    kept, dropped = greedy_pick([0, 1, 2], r, ["x", "y", "z"], 0.5)
    assert kept == [0, 2] and dropped == {1: "correlated with x at r=-0.90"}


def test_meet_count_never_cuts_a_forced_descriptor():
    var = np.array([5.0, 4.0, 1.0])
    selected, cut, added = meet_count([0, 1, 2], var, [0, 1, 2], 1, forced=[2])
    assert selected == [2] and sorted(cut) == [0, 1] and added == []
    with pytest.raises(SelectionError, match="forced in"):
        meet_count([0, 1], var, [0, 1], 1, forced=[0, 1])


def test_k_range_parsing():
    assert parse_k_range("2..10") == (2, 10)
    assert parse_k_range("4") == (4, 4)
    with pytest.raises(SelectionError, match="LOW..HIGH"):
        parse_k_range("two")
    with pytest.raises(SelectionError, match="invalid"):
        parse_k_range("1..3")


# ---- WordNet -------------------------------------------------------------------------------
def test_lexnames_file_lists_the_45_lexicographer_files():
    lines = wordnet.lexnames_text().splitlines()
    assert len(lines) == 45
    assert lines[0] == "00\tadj.all\t3" and lines[3] == "03\tnoun.Tops\t1" and lines[44] == "44\tadj.ppl\t3"


def test_without_wordnet_only_declared_pairs_are_used_and_reported(monkeypatch):
    monkeypatch.setenv("SEMANTIFY_WORDNET", "off")
    wordnet.open_wordnet.cache_clear()
    try:
        rel = find_relations(["tall", "short", "fat", "thin"], antonyms=[("tall", "short")])
    finally:
        wordnet.open_wordnet.cache_clear()
    assert rel.relation("tall", "short") == "antonym"
    assert rel.relation("fat", "thin") is None
    assert "WordNet not found" in rel.sources[-1]


def _system_wordnet():
    return next((d for d in wordnet.candidate_dirs() if wordnet.is_wordnet_dir(d)), None)


@pytest.mark.skipif(_system_wordnet() is None, reason="no WordNet database (apt-get install wordnet-base)")
def test_wordnet_from_a_system_folder_finds_antonyms_and_synonyms(tmp_path, monkeypatch):
    source = _system_wordnet()
    root = wordnet.shadow_dir(source, cache=tmp_path)
    assert (root / "lexnames").read_text() == wordnet.lexnames_text()
    reader = wordnet._reader(root)
    found = wordnet.relations(reader, ["tall", "short", "fat", "thin", "big", "large", "long legs"])
    assert ("short", "tall") in found["antonyms"] and ("fat", "thin") in found["antonyms"]
    assert ("big", "large") in found["synonyms"]
    assert not any("long legs" in p for p in found["synonyms"] + found["antonyms"])


@pytest.mark.skipif(_system_wordnet() is None, reason="no WordNet database (apt-get install wordnet-base)")
def test_selection_with_wordnet_drops_an_undeclared_antonym():
    rng = np.random.default_rng(1)
    z = rng.standard_normal((300, 2))
    scores = np.stack([20 + 2 * z[:, 0], 20 + 1.5 * z[:, 1]], 1)
    result = select_descriptors(scores, ["fat", "thin"], z[:, None], use_wordnet=True, seed=0)
    assert result.selected == ["fat"]
    assert reason(result, "thin") == "antonym of fat"
    assert any("WordNet" in s for s in result.report["relations"]["sources"])


def test_add_back_takes_an_antonym_or_flat_descriptor_only_when_nothing_else_is_left(problem):
    result = run(problem, num_descriptors=10)
    added = [c["descriptor"] for c in result.report["candidates"] if c["reason"].startswith("added back")]
    assert "short" not in added and "flat" not in added
    everything = run(problem, num_descriptors=12)
    assert {"short", "flat"} <= set(everything.selected)


def test_a_sets_reach_is_the_same_alone_or_among_others_and_on_the_restricted_score_model():
    """The selection tries many sets at once on the score model of every candidate; the slider
    ranges compute the chosen set alone on its words' columns: the same set gets one figure."""
    import torch

    from semantify.selection.controllable import independent_reach

    mix = torch.tensor([[1.0, 0.6, 0.0], [0.3, 1.0, 0.5], [0.0, 0.7, 1.0]])

    def scores(c):
        return torch.tanh(c @ mix)

    base, low, high = np.zeros(3), np.full(3, -0.8), np.full(3, 0.8)
    bounds = (np.full(3, -0.6), np.full(3, 0.6))  # too tight to reach every end; 60 steps: not converged
    among = independent_reach(scores, [[1, 2], [0, 1], [0, 2]], base, low, high, bounds, steps=60)[2]
    alone = independent_reach(lambda c: scores(c)[:, [0, 2]], [[0, 1]], base[[0, 2]], low[[0, 2]], high[[0, 2]],
                              bounds, steps=60)[0]
    assert among.shape == (2, 2) and not np.allclose(among, [[0.0, 1.0], [0.0, 1.0]])  # a real limit
    np.testing.assert_allclose(alone, among, atol=1e-4)


def test_the_reach_search_on_a_few_columns_of_many_gives_what_the_whole_score_model_gives():
    """With thousands of candidates the reach search computes only the columns it tries (the
    score model's last layer cut to them): the same reach as through the whole model."""
    import torch

    from semantify.selection.controllable import independent_reach
    from semantify.selection.surrogate import fit_surrogate

    rng = np.random.default_rng(0)
    c = rng.uniform(-1, 1, (200, 4))
    s = np.concatenate([np.sin(c @ rng.normal(size=(4, 20))), (c @ rng.normal(size=(4, 20))) ** 2], axis=1)
    model = fit_surrogate(c, s, [f"w{i}" for i in range(40)], steps=100)
    x = torch.from_numpy(rng.uniform(-1, 1, (8, 4)).astype(np.float32))
    with torch.no_grad():
        np.testing.assert_allclose(model.columns([3, 27])(x).numpy(), model.network(x)[:, [3, 27]].numpy(), atol=1e-5)
    lo, hi, base = np.percentile(s, 1, axis=0), np.percentile(s, 99, axis=0), np.median(s, axis=0)
    bounds = (np.full(4, -1.0), np.full(4, 1.0))
    sets = [[3, 27], [5], [27, 30, 3]]
    whole = independent_reach(model.network, sets, base, lo, hi, bounds, starts=4, steps=60)
    cut = independent_reach(model.network, sets, base, lo, hi, bounds, starts=4, steps=60, restrict=model.columns)
    for a, b in zip(whole, cut, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-3)
