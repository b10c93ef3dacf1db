"""Descriptor selection: a few descriptors that cover the shape space and are least entangled.

The paper's descriptor selection (``docs/selection.md`` walks through it), one small
function per step:

1. :func:`cluster_features` + :func:`choose_clusters`: K-means on the sample embeddings
   (averaged over views), K chosen by silhouette score over ``k_range`` (default 2..10), seeded;
   above ``CLUSTER_SAMPLES`` (10,000) samples on a seeded subsample, every sample then joining
   its nearest centre (:func:`~semantify.selection.clusters.cluster_samples`).
2. :func:`vote_matrix`: every sample votes for its ``top`` (5) best-scoring descriptors; the
   votes are summed per cluster and divided by the cluster's size.
3. :func:`assign_clusters`: each descriptor goes to the cluster with most votes. A descriptor
   no sample voted for is dropped ("no votes"): it is never among any sample's best matches,
   so it describes none of them well; it can still come back through ``num_descriptors`` or
   ``include``.
4. :func:`greedy_pick` per cluster: descriptors sorted by score variance (descending); take
   the first, drop the rest that are its synonyms or antonyms or whose |correlation| with it
   exceeds the threshold; repeat until the list is empty.
5. The clusters' picks are merged, sorted by variance and filtered again the same way.
6. :func:`meet_count`: a requested count is met by cutting the lowest-variance picks or adding
   back dropped descriptors in variance order (flat ones and synonyms/antonyms of a pick
   last); ``include`` words are always kept.

Besides the paper: a descriptor whose score standard deviation is below ``flat_ratio`` (1%) of
the largest is dropped as "flat" (it does not respond to the shape), and the default threshold,
the median of all pairwise |r|, is never below ``min_threshold`` (0.3), so that unrelated
descriptors (|r| near 0) are not taken for correlated ones. Correlations and variances are
computed on scores averaged over views. See ``docs/selection.md``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from semantify.errors import SelectionError
from semantify.limits import check_seed
from semantify.progress import Status
from semantify.selection.clusters import (
    DEFAULT_K_RANGE,
    Clusters,
    cluster_samples,
    parse_k_range,
)
from semantify.selection.relations import Relations, find_relations

#: the correlation threshold rule: the median of all pairwise |r| (at least MIN_THRESHOLD)
DEFAULT_THRESHOLD = "median"
TOP_VOTES = 5
FLAT_RATIO = 0.01
MIN_THRESHOLD = 0.3


# --------------------------------------------------------------------------------------------
# Checks
# --------------------------------------------------------------------------------------------
def check_scores(scores: np.ndarray, descriptors: Sequence[str]) -> np.ndarray:
    """``(N, K)`` float64 scores; one-line :class:`SelectionError` for wrong shapes or NaN."""
    s = np.asarray(scores, np.float64)
    if s.ndim != 2 or s.shape[1] != len(descriptors):
        raise SelectionError(f"scores must be (samples, {len(descriptors)} descriptors), got shape {s.shape}")
    if len(set(descriptors)) != len(descriptors):
        dup = next(d for d in descriptors if list(descriptors).count(d) > 1)
        raise SelectionError(f"descriptor {dup!r} appears twice; keep one")
    bad = ~np.isfinite(s)
    if bad.any():
        col = int(np.nonzero(bad.any(0))[0][0])
        row = int(np.nonzero(bad[:, col])[0][0])
        raise SelectionError(
            f"scores of {descriptors[col]!r} contain {int(bad[:, col].sum())} NaN/inf values "
            f"(first at sample row {row}); regenerate the dataset or drop those samples"
        )
    return s


# --------------------------------------------------------------------------------------------
# 2-3. Votes and assignment
# --------------------------------------------------------------------------------------------
def standardise(scores: np.ndarray) -> np.ndarray:
    """Per-descriptor z-scores (a constant column stays zero)."""
    s = np.asarray(scores, np.float64)
    std = s.std(0)
    return (s - s.mean(0)) / np.where(std > 1e-12, std, 1.0)


def vote_matrix(scores: np.ndarray, labels: np.ndarray, k: int, top: int = TOP_VOTES) -> np.ndarray:
    """``(k, K)`` votes: each sample votes for its ``top`` best-scoring descriptors; per cluster,
    votes are summed and divided by the cluster's size (so each entry is in [0, 1]).

    Rows are ranked in blocks, so memory stays near the scores' own size with 10,000 words.
    """
    s = np.asarray(scores, np.float64)
    labels = np.asarray(labels)
    top = min(int(top), s.shape[1])
    votes = np.zeros((k, s.shape[1]))
    block = max(1, (1 << 22) // max(s.shape[1], 1))
    for start in range(0, len(s), block):
        best = np.argsort(-s[start : start + block], axis=1, kind="stable")[:, :top]
        np.add.at(votes, (np.repeat(labels[start : start + block], top), best.ravel()), 1.0)
    sizes = np.bincount(labels, minlength=k).astype(np.float64)
    return votes / np.maximum(sizes, 1.0)[:, None]


def assign_clusters(votes: np.ndarray, scores: np.ndarray | None = None, labels: np.ndarray | None = None) -> np.ndarray:
    """``(K,)`` cluster per descriptor (the most votes), ``-1`` for a descriptor with no votes.

    Ties (e.g. every descriptor in every sample's top 5 when there are 5 or fewer) go to the
    cluster where the descriptor's mean z-score is highest, when scores and labels are given.
    """
    v = np.asarray(votes, np.float64)
    out = np.full(v.shape[1], -1, np.int64)
    z_means = None
    if scores is not None and labels is not None:
        z = standardise(scores)
        z_means = np.stack([z[labels == c].mean(0) if (labels == c).any() else np.full(z.shape[1], -np.inf)
                            for c in range(v.shape[0])])
    for j in range(v.shape[1]):
        col = v[:, j]
        if col.max() <= 0:
            continue
        tied = np.nonzero(np.isclose(col, col.max()))[0]
        if len(tied) > 1 and z_means is not None:
            out[j] = int(tied[np.argmax(z_means[tied, j])])
        else:
            out[j] = int(tied[0])
    return out


# --------------------------------------------------------------------------------------------
# 4. Variance, correlation, relations, the greedy pick
# --------------------------------------------------------------------------------------------
def correlation_matrix(scores: np.ndarray) -> np.ndarray:
    """``(K, K)`` Pearson correlation of score columns; a constant column correlates 0 (1 with itself)."""
    c = np.array(scores, np.float64)  # one copy, centred and scaled in place
    c -= c.mean(0)
    norm = np.linalg.norm(c, axis=0)
    ok = norm > 1e-12
    c /= np.where(ok, norm, 1.0)
    r = c.T @ c
    del c
    np.clip(r, -1.0, 1.0, out=r)
    r[~ok, :] = 0.0
    r[:, ~ok] = 0.0
    np.fill_diagonal(r, 1.0)
    return r


def median_threshold(corr: np.ndarray, min_threshold: float = MIN_THRESHOLD) -> float:
    """The median of all pairwise |r| (upper triangle), but at least ``min_threshold``."""
    r = np.asarray(corr)
    n = len(r)
    if n < 2:
        return float(min_threshold)
    values = np.empty(n * (n - 1) // 2)  # gathered row by row: no K x K temporaries
    pos = 0
    for i in range(n - 1):
        row = r[i, i + 1 :]
        np.abs(row, out=values[pos : pos + len(row)])
        pos += len(row)
    return max(float(np.median(values, overwrite_input=True)), float(min_threshold))


def greedy_pick(
    order: Sequence[int],
    corr: np.ndarray,
    names: Sequence[str],
    threshold: float,
    relations: Relations | None = None,
    forced: Iterable[int] = (),
) -> tuple[list[int], dict[int, str]]:
    """The paper's greedy filter over descriptor indices in ``order`` (highest variance first).

    Forced indices are taken first, in the order given, and never dropped. Returns the kept
    indices (in pick order) and ``{dropped index: reason}``. Each pick drops its correlated
    followers in one array operation, so 10,000 candidates take seconds.
    """
    forced = list(dict.fromkeys(forced))
    forced_set = set(forced)
    queue = np.array(forced + [i for i in order if i not in forced_set], dtype=np.int64)
    alive = np.ones(len(queue), bool)
    droppable = ~np.isin(queue, np.array(forced, dtype=np.int64))
    position = {int(i): p for p, i in enumerate(queue)}
    index_of = {n: i for i, n in enumerate(names)}
    partners = relations.partners() if relations else {}
    kept: list[int] = []
    dropped: dict[int, str] = {}
    for p in range(len(queue)):
        if not alive[p]:
            continue
        head = int(queue[p])
        kept.append(head)
        later = np.nonzero(alive[p + 1 :] & droppable[p + 1 :])[0] + p + 1
        if not len(later):
            continue
        for other, kind in partners.get(names[head], {}).items():
            q = position.get(index_of[other]) if other in index_of else None
            if q is not None and q > p and alive[q] and droppable[q]:
                dropped[int(queue[q])] = f"{kind} of {names[head]}"
                alive[q] = False
        later = later[alive[later]]
        r = corr[head, queue[later]]
        hit = np.abs(r) > threshold
        for q, value in zip(later[hit], r[hit], strict=True):
            dropped[int(queue[q])] = f"correlated with {names[head]} at r={value:.2f}"
        alive[later[hit]] = False
    return kept, dropped


def meet_count(
    kept: Sequence[int],
    variance: np.ndarray,
    candidates: Sequence[int],
    count: int | None,
    forced: Iterable[int] = (),
    last: Iterable[int] = (),
) -> tuple[list[int], list[int], list[int]]:
    """Cut the lowest-variance picks or add back other candidates by variance to reach ``count``.

    Candidates in ``last`` (synonyms/antonyms of picks, flat ones) are added back only after
    all others. Returns ``(selected, cut, added)``. Forced indices are never cut.
    """
    last = set(last)
    forced = list(forced)
    selected = list(kept)
    if count is None:
        return selected, [], []
    if count < len(forced):
        raise SelectionError(f"{len(forced)} descriptors are forced in with --include but only {count} asked for")
    cut: list[int] = []
    added: list[int] = []
    if len(selected) > count:
        removable = sorted((i for i in selected if i not in forced), key=lambda i: variance[i])
        cut = removable[: len(selected) - count]
        selected = [i for i in selected if i not in cut]
    elif len(selected) < count:
        pool = sorted((i for i in candidates if i not in selected), key=lambda i: (i in last, -variance[i]))
        added = pool[: count - len(selected)]
        selected += added
    return selected, cut, added


# --------------------------------------------------------------------------------------------
# The whole selection
# --------------------------------------------------------------------------------------------
@dataclass
class SelectionResult:
    """What :func:`select_descriptors` returns; ``report`` is what ``selection.json`` holds."""

    selected: list[str]
    report: dict[str, Any]
    candidates: list[str]
    correlation: np.ndarray
    clusters: Clusters
    features: np.ndarray
    assignment: np.ndarray

    def write(self, folder: str | Path, plots: bool = True) -> dict[str, Path]:
        """Write ``selection.json`` (+ ``correlation.png`` and ``clusters.png``) atomically."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        out = {"selection.json": folder / "selection.json"}
        _write_json(out["selection.json"], self.report)
        if plots:
            from semantify.selection.plots import plot_clusters, plot_correlation

            out["correlation.png"] = plot_correlation(self, folder / "correlation.png")
            out["clusters.png"] = plot_clusters(self, folder / "clusters.png")
        return out


def select_descriptors(
    scores: np.ndarray,
    descriptors: Sequence[str],
    embeddings: np.ndarray,
    *,
    num_descriptors: int | None = None,
    include: Sequence[str] = (),
    threshold: float | str = DEFAULT_THRESHOLD,
    min_threshold: float = MIN_THRESHOLD,
    k_range: tuple[int, int] | str = DEFAULT_K_RANGE,
    top: int = TOP_VOTES,
    flat_ratio: float = FLAT_RATIO,
    synonyms: Iterable[Sequence[str]] = (),
    antonyms: Iterable[Sequence[str]] = (),
    use_wordnet: bool = True,
    standardise_votes: bool = False,
    rank_by: str = "variance",
    seed: int = 0,
    progress: Status | None = None,
) -> SelectionResult:
    """Run the whole selection on ``(N, K)`` scores (averaged over views) and ``(N, views, E)``
    embeddings (an array, or a dataset's :meth:`~semantify.data.dataset.Dataset.column`, read one
    shard at a time).

    For scorers whose descriptors are in different units (measurements: metres, m^2, m^3),
    ``standardise_votes`` ranks z-scores rather than raw scores when voting, and
    ``rank_by="relative"`` orders descriptors by their squared coefficient of variation
    (variance / mean^2, unit-free) instead of the paper's raw score variance.
    """
    names = [str(d) for d in descriptors]
    check_seed(seed)
    s, forced = _check_inputs(scores, names, embeddings, include, num_descriptors, rank_by)

    def step(msg: str) -> None:
        if progress is not None:
            progress(msg)

    step("clustering samples")
    features, clusters = cluster_samples(embeddings, parse_k_range(k_range), seed=seed)
    step("voting")
    vote_scores = standardise(s) if standardise_votes else s
    votes = vote_matrix(vote_scores, clusters.labels, clusters.k, top=top)
    assignment = assign_clusters(votes, s, clusters.labels)
    raw_variance = s.var(0)
    if rank_by == "relative":
        variance = raw_variance / np.maximum(s.mean(0) ** 2, 1e-24)
    else:
        variance = raw_variance
    corr = correlation_matrix(s)
    thr, thr_rule = _threshold(corr, threshold, min_threshold)
    step("synonyms and antonyms")
    relations = find_relations(names, synonyms, antonyms, use_wordnet)

    eligible, reasons, stage = _prefilter(len(names), forced, variance, assignment, flat_ratio, top, rank_by)

    def by_variance(idx: Iterable[int]) -> list[int]:
        return sorted(idx, key=lambda i: (-variance[i], i))

    step("greedy pick per cluster")
    cluster_picks: dict[int, list[int]] = {}
    for c in range(clusters.k):
        members = [i for i in eligible if assignment[i] == c and i not in forced]
        kept, dropped = greedy_pick(by_variance(members), corr, names, thr, relations)
        cluster_picks[c] = kept
        for i, why in dropped.items():
            reasons[i], stage[i] = why, "cluster"
    merged = by_variance({i for ks in cluster_picks.values() for i in ks})
    kept, dropped = greedy_pick(merged, corr, names, thr, relations, forced=forced)
    for i, why in dropped.items():
        reasons[i], stage[i] = why, "merge"
    # forced descriptors without a cluster
    for i in forced:
        if i not in kept:
            kept.append(i)
    # add-back prefers descriptors dropped for correlation (or no votes) over flat ones and
    # synonyms/antonyms of a pick, which would give two sliders for one word or its opposite
    partners = relations.partners()
    index_of = {n: i for i, n in enumerate(names)}
    related = {index_of[o] for k in kept for o in partners.get(names[k], {}) if o in index_of}
    last = related | {i for i, st in stage.items() if st == "variance"}
    selected, cut, added = meet_count(kept, variance, by_variance(range(len(names))), num_descriptors, forced, last)
    for i in cut:
        reasons[i], stage[i] = f"cut to meet --num-descriptors {num_descriptors} (lowest variance)", "count"
    for i in added:
        reasons[i] = f"added back to meet --num-descriptors {num_descriptors} (was: {reasons.get(i, '?')})"
        stage[i] = "count"
    for i in selected:
        if i in forced:
            reasons[i], stage[i] = "forced in with --include", "include"
        elif i not in added:
            reasons[i], stage[i] = "kept", "merge"
    # order the result by variance (forced first) for a stable slider order
    selected = [i for i in forced] + by_variance(i for i in selected if i not in forced)

    report = _report(
        names, selected, s, raw_variance, variance, votes, assignment, reasons, stage, clusters, k_range, top,
        standardise_votes, thr, thr_rule, flat_ratio, rank_by, relations, cluster_picks, num_descriptors, include, corr,
    )
    return SelectionResult([names[i] for i in selected], report, names, corr, clusters, features, assignment)


def _check_inputs(scores, names, embeddings, include, num_descriptors, rank_by) -> tuple[np.ndarray, list[int]]:
    """The checked ``(N, K)`` scores and the indices of the ``include`` descriptors."""
    if rank_by not in ("variance", "relative"):
        raise SelectionError(f"rank_by must be 'variance' or 'relative', not {rank_by!r}")
    s = check_scores(scores, names)
    if len(embeddings) != len(s):
        raise SelectionError(f"{len(s)} score rows for {len(embeddings)} embeddings; they must match")
    missing = [w for w in include if w not in names]
    if missing:
        raise SelectionError(f"--include {missing[0]!r} is not among the descriptors scored: {', '.join(names)}")
    if num_descriptors is not None and num_descriptors < 1:
        raise SelectionError(f"--num-descriptors must be at least 1, got {num_descriptors}")
    if num_descriptors is not None and num_descriptors > len(names):
        raise SelectionError(f"--num-descriptors {num_descriptors} is more than the {len(names)} candidates")
    return s, [names.index(w) for w in dict.fromkeys(include)]


def _threshold(corr: np.ndarray, threshold: float | str, min_threshold: float) -> tuple[float, str]:
    """The correlation threshold and the rule that gave it."""
    if isinstance(threshold, str):
        if threshold != "median":
            raise SelectionError(f"threshold must be a number in (0, 1] or 'median', not {threshold!r}")
        return median_threshold(corr, min_threshold), f"median of pairwise |r|, at least {min_threshold}"
    thr = float(threshold)
    if not 0.0 < thr <= 1.0:
        raise SelectionError(f"threshold must be in (0, 1], got {thr}")
    return thr, "given"


def _prefilter(count, forced, variance, assignment, flat_ratio, top, rank_by):
    """Descriptors that may be picked (forced ones always), and why the others may not: flat
    (their spread is below ``flat_ratio`` of the largest) or without votes."""
    reasons: dict[int, str] = {}
    stage: dict[int, str] = {}
    spread = np.sqrt(variance)
    flat_limit = flat_ratio * float(spread.max()) if len(spread) else 0.0
    eligible: list[int] = []
    for i in range(count):
        if i in forced:
            eligible.append(i)
        elif spread[i] <= flat_limit:
            what = "score standard deviation" if rank_by == "variance" else "coefficient of variation"
            reasons[i] = f"flat: {what} {spread[i]:.3g} is below {flat_ratio:.0%} of the largest ({spread.max():.3g})"
            stage[i] = "variance"
        elif assignment[i] < 0:
            reasons[i] = f"no votes: never among any sample's top {min(top, count)} descriptors"
            stage[i] = "votes"
        else:
            eligible.append(i)
    return eligible, reasons, stage


def _report(names, selected, s, raw_variance, variance, votes, assignment, reasons, stage, clusters, k_range, top,
            standardise_votes, thr, thr_rule, flat_ratio, rank_by, relations, cluster_picks, num_descriptors, include,
            corr) -> dict[str, Any]:
    """What ``selection.json`` holds: every candidate with its cluster, votes, variance and why it
    was kept or dropped, and the settings that decided it."""
    candidates_report = []
    for i, name in enumerate(names):
        c = int(assignment[i])
        candidates_report.append(
            {
                "descriptor": name,
                "cluster": c if c >= 0 else None,
                "votes": float(votes[c, i]) if c >= 0 else 0.0,
                "votes_per_cluster": [round(float(v), 6) for v in votes[:, i]],
                "variance": float(raw_variance[i]),
                "rank_value": float(variance[i]),
                "mean": float(s[:, i].mean()),
                "kept": i in selected,
                "stage": stage.get(i, ""),
                "reason": reasons.get(i, ""),
            }
        )
    report = {
        "format": "semantify-selection",
        "format_version": 1,
        "selected": [names[i] for i in selected],
        "samples": int(len(s)),
        "clusters": {
            "k": clusters.k,
            "k_range": list(parse_k_range(k_range)),
            "silhouette": {str(k): v for k, v in clusters.silhouette.items()},
            "sizes": clusters.sizes(),
            "features": "embeddings averaged over views",
            "fitted_on": int(len(s) if clusters.rows is None else len(clusters.rows)),
            "fit": "K-means on every sample" if clusters.rows is None else
                   f"K-means on a seeded random subsample of {len(clusters.rows)} of {len(s)} samples; "
                   "every sample joins its nearest centre",
        },
        "votes": {"top": min(top, len(names)), "standardised": bool(standardise_votes), "normalised_by": "cluster size"},
        "threshold": {"value": thr, "rule": thr_rule, "uses": "absolute Pearson correlation |r| of scores averaged over views"},
        "flat_ratio": flat_ratio,
        "rank_by": "score variance" if rank_by == "variance" else "relative variance (variance / mean^2)",
        "relations": relations.to_json(),
        "cluster_picks": {str(c): [names[i] for i in v] for c, v in cluster_picks.items()},
        "num_descriptors": num_descriptors,
        "include": list(dict.fromkeys(include)),
        "candidates": candidates_report,
        "correlation": _correlation_report(corr, names, selected),
    }
    return report


# --------------------------------------------------------------------------------------------
# Files (the plots are in semantify.selection.plots)
# --------------------------------------------------------------------------------------------
#: the report keeps the whole correlation matrix up to this many candidates (else the selected ones')
REPORT_CORRELATION_MAX = 300


def _correlation_report(corr: np.ndarray, names: Sequence[str], selected: Sequence[int]) -> dict[str, Any]:
    if len(names) <= REPORT_CORRELATION_MAX:
        return {"descriptors": list(names), "r": np.round(corr, 4).tolist()}
    idx = list(selected)
    return {"descriptors": [names[i] for i in idx], "r": np.round(corr[np.ix_(idx, idx)], 4).tolist(),
            "note": f"among the selected only: {len(names)} candidates are too many for the whole matrix"}


def _write_json(path: Path, data: Mapping[str, Any]) -> None:
    from semantify.io.atomic import write_json

    write_json(path, data, ensure_ascii=True)
