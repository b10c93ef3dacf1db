"""The plots of a selection: the candidates' score correlations and the clusters of samples.

Each takes a :class:`~semantify.selection.select.SelectionResult` and writes one PNG atomically.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np


def _save_figure(fig: Any, path: Path) -> Path:
    import matplotlib.pyplot as plt

    from semantify.io.atomic import atomic_path

    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    finally:
        plt.close(fig)
    return path


#: the heatmap draws at most this many descriptors (the selected ones first, then by variance)
PLOT_MAX = 60


def _plotted(result: Any, most: int = PLOT_MAX) -> list[int]:
    """Candidate indices the heatmap shows: all of them, or the selected then the highest-variance."""
    names = result.candidates
    if len(names) <= most:
        return list(range(len(names)))
    index_of = {n: i for i, n in enumerate(names)}
    chosen = [index_of[w] for w in result.selected][:most]
    variance = {c["descriptor"]: c["variance"] for c in result.report["candidates"]}
    taken = set(chosen)
    rest = sorted((i for i in range(len(names)) if i not in taken), key=lambda i: -variance[names[i]])
    return sorted(chosen + rest[: most - len(chosen)])


def plot_correlation(result: Any, path: str | Path) -> Path:
    """A heatmap of the candidates' score correlations; selected descriptors in bold."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = _plotted(result)
    names = [result.candidates[i] for i in shown]
    n = len(names)
    corr = result.correlation[np.ix_(shown, shown)]
    size = max(4.0, 0.38 * n + 2.0)
    fig, ax = plt.subplots(figsize=(size + 1.0, size))
    im = ax.imshow(corr, vmin=-1, vmax=1, cmap="RdBu_r")
    ax.set_xticks(range(n), names, rotation=60, ha="right", fontsize=8)
    ax.set_yticks(range(n), names, fontsize=8)
    chosen = set(result.selected)
    for lab in [*ax.get_xticklabels(), *ax.get_yticklabels()]:
        if lab.get_text() in chosen:
            lab.set_fontweight("bold")
            lab.set_color("darkgreen")
    if n <= 20:
        for i in range(n):
            for j in range(n):
                ax.text(j, i, f"{corr[i, j]:.2f}", ha="center", va="center", fontsize=6)
    fig.colorbar(im, ax=ax, fraction=0.046, label="Pearson r")
    part = "" if n == len(result.candidates) else f", {n} of {len(result.candidates)} shown"
    ax.set_title(f"score correlation (selected in green{part}); threshold |r| > {result.report['threshold']['value']:.2f}")
    return _save_figure(fig, Path(path))


def plot_clusters(result: Any, path: str | Path) -> Path:
    """The samples in 2-D (PCA of the clustering features), coloured by cluster, with the
    descriptors each cluster was assigned."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from threadpoolctl import threadpool_limits

    x = result.features - result.features.mean(0)
    if x.shape[1] >= 2:
        # at most K-means' subsample of rows: one BLAS thread does it in 0.02 s (300 x 512), where
        # two on a busy 2-core machine wait for each other for 1 to 3 s; the same numbers either way
        with threadpool_limits(1):
            _, _, vt = np.linalg.svd(x, full_matrices=False)
        xy = x @ vt[:2].T
    else:
        xy = np.concatenate([x, np.zeros_like(x)], 1)
    rows = result.clusters.rows  # K-means ran on a subsample: its features are those rows'
    labels = result.clusters.labels if rows is None else result.clusters.labels[rows]
    sizes = result.clusters.sizes()
    fig, ax = plt.subplots(figsize=(7, 6))
    cmap = plt.get_cmap("tab10")
    for c in range(result.clusters.k):
        m = labels == c
        words = [result.candidates[i] for i in np.nonzero(result.assignment == c)[0]]
        text = ", ".join(words[:6]) + ("..." if len(words) > 6 else "")
        ax.scatter(xy[m, 0], xy[m, 1], s=6, color=cmap(c % 10), label=f"{c} ({sizes[c]}): {text}")
    ax.set_xlabel("PC 1")
    ax.set_ylabel("PC 2")
    sil = result.clusters.silhouette.get(result.clusters.k, math.nan)
    ax.set_title(f"K-means clusters, k={result.clusters.k} (silhouette {sil:.2f})")
    ax.legend(fontsize=7, loc="best", markerscale=2)
    return _save_figure(fig, Path(path))
