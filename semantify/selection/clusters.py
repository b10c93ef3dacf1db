"""Step 1 of descriptor selection: K-means on the samples' embeddings, K chosen by silhouette
(see :mod:`semantify.selection.select` for the whole algorithm).

Above ``CLUSTER_SAMPLES`` samples, :func:`cluster_samples` fits K-means on a seeded random
subsample of that size and gives every sample the cluster of its nearest centre, reading the
embeddings one shard at a time (a million samples never sit in memory at once)."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from semantify.errors import SelectionError
from semantify.limits import MAX_CLUSTERS

DEFAULT_K_RANGE = (2, 10)
#: above this many samples K-means runs on a seeded random subsample of this size and every
#: sample joins its nearest centre (:func:`cluster_samples`; docs/selection.md)
CLUSTER_SAMPLES = 10_000


def parse_k_range(text: str | Sequence[int]) -> tuple[int, int]:
    """``"2..10"``, ``"4"`` or ``(2, 10)`` -> ``(2, 10)``; both ends included."""
    try:
        if isinstance(text, str):
            if len(text) > 100:
                raise ValueError(text)
            parts = text.replace("-", "..").split("..") if ".." in text or "-" in text else [text, text]
            lo, hi = (int(p) for p in parts)
        else:
            lo, hi = (_whole(v) for v in text)
    except (TypeError, ValueError, OverflowError):
        shown = text if isinstance(text, str) and len(text) <= 100 else f"{str(text)[:40]}..."
        raise SelectionError(f"k range {shown!r} is not LOW..HIGH, e.g. 2..10") from None
    if lo < 2 or hi < lo or hi > MAX_CLUSTERS:
        raise SelectionError(f"k range {lo}..{hi} is invalid; clusters need 2 <= low <= high <= {MAX_CLUSTERS:,}, "
                             "e.g. --k-range 2..10")
    return lo, hi


def _whole(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer)) or int(value) != value:
        raise ValueError(value)
    return int(value)


def cluster_features(embeddings: np.ndarray) -> np.ndarray:
    """``(N, n_views, E)`` (or ``(N, E)``) embeddings -> ``(N, E)`` features for K-means.

    Views are averaged. Embeddings that are unit vectors (CLIP) are averaged as unit vectors and
    renormalised, so K-means works on cosine geometry; others (measurements in their own units)
    are standardised per column so that no unit dominates.
    """
    return _feature_map(embeddings)[0]


def _checked(embeddings: np.ndarray) -> np.ndarray:
    e = np.asarray(embeddings, np.float64)
    if e.ndim == 2:
        e = e[:, None]
    if e.ndim != 3:
        raise SelectionError(f"embeddings must be (samples, views, dim), got shape {e.shape}")
    if not np.isfinite(e).all():
        raise SelectionError("embeddings contain NaN/inf values; regenerate the dataset")
    return e


def _feature_map(embeddings: np.ndarray) -> tuple[np.ndarray, Callable[[np.ndarray], np.ndarray]]:
    """The features of ``embeddings``, and the same map for other rows of the same dataset."""
    e = _checked(embeddings)
    if np.allclose(np.linalg.norm(e, axis=-1), 1.0, atol=1e-3):
        def transform(x: np.ndarray) -> np.ndarray:
            f = _checked(x).mean(1)
            return f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)
    else:
        f = e.mean(1)
        mean, std = f.mean(0), f.std(0)
        std = np.where(std > 1e-12, std, 1.0)

        def transform(x: np.ndarray) -> np.ndarray:
            return (_checked(x).mean(1) - mean) / std
    return transform(e), transform


def _row_chunks(embeddings: Any, rows: int = 8192) -> Iterator[tuple[int, np.ndarray]]:
    """``(start, rows)`` pieces of an array, or the shards of a dataset column."""
    if hasattr(embeddings, "chunks"):
        yield from zip(embeddings.starts, embeddings.chunks(), strict=False)
        return
    for start in range(0, len(embeddings), rows):
        yield start, embeddings[start : start + rows]


def cluster_samples(
    embeddings: Any, k_range: tuple[int, int] = DEFAULT_K_RANGE, seed: int = 0, max_samples: int | None = None
) -> tuple[np.ndarray, Clusters]:
    """Features and clusters of every sample of ``(N, n_views, E)`` embeddings: an array, or a
    dataset column read shard by shard (:meth:`semantify.data.dataset.Dataset.column`).

    Up to ``max_samples`` (default ``CLUSTER_SAMPLES``) samples this is :func:`cluster_features`
    and :func:`choose_clusters` on all of them. Above, K-means runs on ``max_samples`` rows
    drawn without replacement with ``seed`` (``clusters.rows``), and every other sample, mapped
    to features the same way one shard at a time, joins the cluster of its nearest centre. The
    features returned are those of the rows K-means ran on, so memory does not grow with the
    embeddings.
    """
    n = len(embeddings)
    max_samples = CLUSTER_SAMPLES if max_samples is None else int(max_samples)
    if n <= max_samples:
        features = cluster_features(np.asarray(embeddings))
        return features, choose_clusters(features, k_range, seed=seed)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 11]))
    rows = np.sort(rng.choice(n, max_samples, replace=False))
    features, transform = _feature_map(embeddings.take(rows, axis=0))
    fitted = choose_clusters(features, k_range, seed=seed)
    centres = fitted.centres
    labels = np.empty(n, np.int64)
    for start, chunk in _row_chunks(embeddings):
        f = transform(chunk)
        dist = (f**2).sum(1, keepdims=True) - 2.0 * f @ centres.T + (centres**2).sum(1)[None]
        labels[start : start + len(f)] = dist.argmin(1)
    labels[rows] = fitted.labels  # the rows K-means ran on keep its own labels
    return features, Clusters(fitted.k, labels, fitted.silhouette, rows=rows, centres=centres)


@dataclass
class Clusters:
    """K-means result: ``labels`` (N,), the chosen ``k`` and the silhouette score per k tried;
    ``centres`` (k, E); ``rows``: the samples K-means ran on when it ran on a subsample."""

    k: int
    labels: np.ndarray
    silhouette: dict[int, float]
    rows: np.ndarray | None = None
    centres: np.ndarray | None = None

    def sizes(self) -> list[int]:
        return np.bincount(self.labels, minlength=self.k).tolist()


#: K-means on fewer values than this (rows x embedding size) runs on one thread
SMALL_KMEANS = 8_000_000


def choose_clusters(
    features: np.ndarray,
    k_range: tuple[int, int] = DEFAULT_K_RANGE,
    seed: int = 0,
    silhouette_samples: int = 2000,
) -> Clusters:
    """K-means for each k in ``k_range`` (clipped to N-1); the k with the best silhouette wins.

    Raises :class:`SelectionError` when there are fewer samples than the smallest k + 1.
    """
    from sklearn.cluster import KMeans
    from sklearn.metrics import silhouette_score
    from threadpoolctl import threadpool_limits

    x = np.asarray(features, np.float64)
    lo, hi = parse_k_range(k_range)
    n = len(x)
    if n < lo + 1:
        raise SelectionError(
            f"{n} samples are too few for {lo} clusters (silhouette needs at least {lo + 1}); "
            "generate more samples or lower --k-range"
        )
    hi = min(hi, n - 1)
    best: Clusters | None = None
    scores: dict[int, float] = {}
    # a small K-means (thousands of rows) is fastest on one thread: OpenMP's start-up and, on a
    # busy machine, its waiting cost 100 times the work (300 samples: 20 s on 2 busy cores, 0.2 s on one)
    small = n * x.shape[1] < SMALL_KMEANS
    for k in range(lo, hi + 1):
        km = KMeans(n_clusters=k, n_init=4, random_state=seed)
        with threadpool_limits(1 if small else None):
            labels = km.fit_predict(x)
        if len(np.unique(labels)) < 2:  # all samples identical
            scores[k] = -1.0
            continue
        sample = min(n, silhouette_samples)
        with threadpool_limits(1 if small else None):  # its distances too (BLAS): the same waiting
            scores[k] = float(silhouette_score(x, labels, sample_size=sample if sample < n else None,
                                               random_state=seed))
        if best is None or scores[k] > scores[best.k]:
            best = Clusters(k, labels.astype(np.int64), scores, centres=km.cluster_centers_)
    if best is None:
        raise SelectionError("the samples' embeddings are all identical; nothing to cluster (check the renderer)")
    best.silhouette = scores
    return best
