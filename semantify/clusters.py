"""Step 1 of descriptor selection: K-means on the samples' embeddings, K chosen by silhouette
(see :mod:`semantify.selection` for the whole algorithm)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from semantify.errors import SelectionError

DEFAULT_K_RANGE = (2, 10)


def parse_k_range(text: str | Sequence[int]) -> tuple[int, int]:
    """``"2..10"``, ``"4"`` or ``(2, 10)`` -> ``(2, 10)``; both ends included."""
    if isinstance(text, str):
        parts = text.replace("-", "..").split("..") if ".." in text or "-" in text else [text, text]
        try:
            lo, hi = (int(p) for p in parts)
        except ValueError:
            raise SelectionError(f"k range {text!r} is not LOW..HIGH, e.g. 2..10") from None
    else:
        lo, hi = (int(v) for v in text)
    if lo < 2 or hi < lo:
        raise SelectionError(f"k range {lo}..{hi} is invalid; clusters need 2 <= low <= high, e.g. 2..10")
    return lo, hi


def cluster_features(embeddings: np.ndarray) -> np.ndarray:
    """``(N, n_views, E)`` (or ``(N, E)``) embeddings -> ``(N, E)`` features for K-means.

    Views are averaged. Embeddings that are unit vectors (CLIP) are averaged as unit vectors and
    renormalised, so K-means works on cosine geometry; others (measurements in their own units)
    are standardised per column so that no unit dominates.
    """
    e = np.asarray(embeddings, np.float64)
    if e.ndim == 2:
        e = e[:, None]
    if e.ndim != 3:
        raise SelectionError(f"embeddings must be (samples, views, dim), got shape {e.shape}")
    if not np.isfinite(e).all():
        raise SelectionError("embeddings contain NaN/inf values; regenerate the dataset")
    norms = np.linalg.norm(e, axis=-1)
    if np.allclose(norms, 1.0, atol=1e-3):
        f = e.mean(1)
        return f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)
    f = e.mean(1)
    std = f.std(0)
    return (f - f.mean(0)) / np.where(std > 1e-12, std, 1.0)


@dataclass
class Clusters:
    """K-means result: ``labels`` (N,), the chosen ``k`` and the silhouette score per k tried."""

    k: int
    labels: np.ndarray
    silhouette: dict[int, float]

    def sizes(self) -> list[int]:
        return np.bincount(self.labels, minlength=self.k).tolist()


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
    for k in range(lo, hi + 1):
        labels = KMeans(n_clusters=k, n_init=4, random_state=seed).fit_predict(x)
        if len(np.unique(labels)) < 2:  # all samples identical
            scores[k] = -1.0
            continue
        sample = min(n, silhouette_samples)
        scores[k] = float(silhouette_score(x, labels, sample_size=sample if sample < n else None, random_state=seed))
        if best is None or scores[k] > scores[best.k]:
            best = Clusters(k, labels.astype(np.int64), scores)
    if best is None:
        raise SelectionError("the samples' embeddings are all identical; nothing to cluster (check the renderer)")
    best.silhouette = scores
    return best
