"""The files of an evaluation: ``evaluation.json`` and the ``coverage.png`` heatmap, and the
rows the CLI's table shows (see :mod:`semantify.evaluation.evaluate` for what is measured)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from semantify.evaluation.evaluate import EvaluationReport


def heatmap_colors(delta: np.ndarray, cmap: str = "YlOrRd") -> np.ndarray:
    """``(..., 3)`` uint8 colours of normalised displacements (darker red = moved more)."""
    import matplotlib

    colors = matplotlib.colormaps[cmap](np.clip(np.asarray(delta), 0, 1))[..., :3]
    return (colors * 255).round().astype(np.uint8)


#: the coverage heatmap draws at most this many descriptors (one column, and one render, each)
HEATMAP_MAX = 24


def write_heatmap(
    path: str | Path,
    model: Any,
    delta: np.ndarray,
    descriptors: Sequence[str],
    theta: float,
    renderer: Any = None,
    views: Sequence[str] = ("front", "side"),
    size: int = 200,
) -> Path:
    """A PNG grid: one column per descriptor, one row per view, the neutral mesh coloured by
    how much the descriptor moves each vertex. ``renderer``: a name, a Renderer, or ``None`` for
    the preview renderer (:data:`semantify.render.PREVIEW_RENDERER`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from semantify.data.rescore import render_meshes
    from semantify.plugins import rebuild
    from semantify.render import PREVIEW_RENDERER

    if renderer is None or isinstance(renderer, str):
        renderer = rebuild("renderer", PREVIEW_RENDERER if renderer is None else {"name": renderer})
    neutral = model.neutral_vertices()
    images = np.stack(
        [render_meshes(model, neutral[None], views=views, size=size, renderer=renderer, colors=heatmap_colors(d))[0]
         for d in delta]
    )  # (K, n_views, H, W, 3)
    k, nv = images.shape[:2]
    fig, axes = plt.subplots(nv, k, figsize=(2.2 * k + 0.6, 2.4 * nv + 0.4), squeeze=False)
    for i in range(k):
        for j in range(nv):
            ax = axes[j][i]
            ax.imshow(images[i, j])
            ax.set_xticks([])
            ax.set_yticks([])
            if j == 0:
                covered = float((delta[i] > theta).mean())
                ax.set_title(f"{descriptors[i]}\n{covered:.0%} covered", fontsize=9)
            if i == 0:
                ax.set_ylabel(views[j], fontsize=9)
    fig.suptitle(f"vertex displacement per descriptor (covered: > {theta})", fontsize=10)
    fig.tight_layout()
    from semantify.io.atomic import atomic_path

    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=100, format="png")
    finally:
        plt.close(fig)
    return path


def write_report(report: EvaluationReport, out: str | Path, model: Any = None, renderer: Any = None) -> EvaluationReport:
    """Write ``evaluation.json``, ``coverage.png`` and (with a fidelity report) ``fidelity.png``
    into ``out`` (replacing earlier ones; ``out`` must be new, empty, or an evaluation folder)."""
    from semantify.io.folders import check_replaceable, folder_lock

    out = Path(out).expanduser()
    with folder_lock(out):
        check_replaceable(out, "evaluation", "evaluate --out")  # never over a user's folder
        out.mkdir(parents=True, exist_ok=True)
        return _write_report(report, out, model, renderer)


def _write_report(report: EvaluationReport, out: Path, model: Any, renderer: Any) -> EvaluationReport:
    from semantify.errors import SemantifyError
    from semantify.io.atomic import write_json
    from semantify.io.schema import jsonable

    delta = report.delta
    if delta is not None and model is not None:
        names = list(report.coverage.descriptors)
        if len(names) > HEATMAP_MAX:  # the figure grows by a column per descriptor: draw the first ones
            delta, names = delta[:HEATMAP_MAX], names[:HEATMAP_MAX]
            report.notes.append(f"coverage.png shows the first {HEATMAP_MAX} of {len(report.coverage.descriptors)} descriptors")
        try:
            png = write_heatmap(out / "coverage.png", model, delta, names, report.coverage.theta, renderer=renderer)
            report.files["heatmap"] = str(png)
        except SemantifyError as exc:
            report.notes.append(f"no heatmap: {exc}")
    if report.fidelity is not None:
        from semantify.evaluation.fidelity import write_curves

        title = (f"slider response of {report.model.get('name', 'model')} + {report.scorer.get('name', 'scorer')} "
                 "at the defaults (dashed: what each slider asks for)")
        report.files["fidelity"] = str(write_curves(report.fidelity, out / "fidelity.png", title=title))
    report.files["json"] = str(out / "evaluation.json")
    write_json(out / "evaluation.json", jsonable(report.to_json()), overwrite=True)  # no value: null
    return report


def summary_rows(report: EvaluationReport) -> list[Mapping[str, Any]]:
    """Table rows (descriptor, covered, exclusive, mean IoU with others) plus an overall row."""
    c = report.coverage
    rows = [
        {"descriptor": d, "covered": c.covered[i], "exclusive": c.exclusive[i], "iou": c.mean_iou_with_others[i]}
        for i, d in enumerate(c.descriptors)
    ]
    rows.append({"descriptor": "all", "covered": c.coverage, "exclusive": None, "iou": c.overlap_iou})
    return rows
