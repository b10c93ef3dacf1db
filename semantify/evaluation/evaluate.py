"""The paper's evaluation of a bundle: coverage / overlap, expressiveness, render-and-recover.

**Coverage and overlap** (paper, Sec. 5.1). For each descriptor the mapper runs twice, with
that descriptor's score low and then high (the ends of its slider range) and the others at
their defaults. The per-vertex displacement ``||v_low - v_high||`` is normalised by its
maximum over the mesh; a vertex is *covered* by the descriptor when that value is above
``theta`` (0.3 in the paper's tables). Then

- ``coverage`` = covered vertices (union over descriptors) / all vertices;
- ``overlap_iou`` = the mean over descriptor pairs of the intersection-over-union of their
  covered sets: the paper's wording ("the overlap between two descriptors ... the
  intersection-over-union of their covered vertices");
- ``overlap_shared`` = ``1 - |union| / sum_i |covered_i|``: what the public code
  (``evaluate_performance.py``) reports as overlap, the share of covered-vertex hits that
  are repeats. 0 when the covered sets are disjoint, approaching 1 when all are equal.

**Expressiveness** (Sec. 5.2). For held-out target shapes sampled from the model, the
descriptor values are optimised (Adam on ``bundle.predict_torch``) so that the mesh matches
the target, within the slider ranges; the error is the mean vertex distance in millimetres,
the steps are those until the error stopped improving. The baseline optimises the raw
coefficients within their slider ranges (the sampler's bounds) in the same way.

**Slider fidelity** (:mod:`semantify.evaluation.fidelity`). Each slider swept over its range, the meshes
scored again by the bundle's own scorer: own slope, cross-effects, steps the right way, and
whether coefficients stay inside the model's bounds.

**Render-and-recover** (CLIP bundles). Held-out shapes are rendered, the renders go through
zero-shot image-to-shape, and the recovered mesh is compared with the rendered one. The
error of the neutral mesh is given beside it, as the score to beat.

The maths are small pure functions on arrays; :func:`evaluate_bundle` puts them together.
The report's files (``evaluation.json``, the ``coverage.png`` heatmap) are written by
:mod:`semantify.evaluation.report`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from semantify.errors import InputError
from semantify.limits import (
    MAX_STARTS,
    MAX_STEPS,
    MAX_SWEEP_SHAPES,
    MAX_SWEEP_STEPS,
    MAX_TARGETS,
    check_count,
    check_number,
    check_seed,
)
from semantify.models.sampling import held_out_coefficients
from semantify.progress import Progress, in_stage

if TYPE_CHECKING:  # pragma: no cover
    from semantify.mapping.bundle import Bundle


# --------------------------------------------------------------------------------------------
# Coverage and overlap (pure maths)
# --------------------------------------------------------------------------------------------
def normalised_displacement(v_low: np.ndarray, v_high: np.ndarray) -> np.ndarray:
    """``(..., V)`` per-vertex ``||v_low - v_high||`` divided by its maximum (0 where nothing moves)."""
    d = np.linalg.norm(np.asarray(v_high, np.float64) - np.asarray(v_low, np.float64), axis=-1)
    peak = d.max(axis=-1, keepdims=True)
    return np.divide(d, peak, out=np.zeros_like(d), where=peak > 0)


def covered_sets(delta: np.ndarray, theta: float) -> np.ndarray:
    """``(K, V)`` bool: vertex ``v`` is covered by descriptor ``k`` when ``delta[k, v] > theta``."""
    if not 0.0 <= theta < 1.0:
        raise InputError(f"theta must be within [0, 1) (the paper uses 0.3), not {theta}")
    return np.asarray(delta) > theta


def iou_matrix(covered: np.ndarray) -> np.ndarray:
    """``(K, K)`` intersection-over-union of the covered sets (0 where both are empty)."""
    c = np.asarray(covered, bool).astype(np.float64)
    inter = c @ c.T
    sizes = c.sum(axis=1)
    union = sizes[:, None] + sizes[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


@dataclass
class CoverageResult:
    """Coverage and overlap of a bundle's descriptors (fractions in [0, 1])."""

    descriptors: list[str]
    theta: float
    num_vertices: int
    covered: list[float]  # per descriptor: covered vertices / all vertices
    exclusive: list[float]  # per descriptor: share of its covered vertices no other descriptor covers
    mean_iou_with_others: list[float]  # per descriptor
    iou: list[list[float]]  # (K, K)
    coverage: float  # union / all vertices
    overlap_iou: float  # mean pairwise IoU (paper)
    overlap_shared: float  # 1 - |union| / sum |covered_i| (public code)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def coverage_overlap(delta: np.ndarray, theta: float = 0.3, descriptors: Sequence[str] | None = None) -> CoverageResult:
    """Coverage and both overlaps from ``(K, V)`` normalised displacements."""
    delta = np.asarray(delta, np.float64)
    if delta.ndim != 2:
        raise ValueError(f"delta must be (descriptors, vertices), got shape {delta.shape}")
    k, v = delta.shape
    names = list(descriptors) if descriptors is not None else [f"descriptor {i}" for i in range(k)]
    cov = covered_sets(delta, theta)
    sizes = cov.sum(axis=1)
    union = cov.any(axis=0)
    counts = cov.sum(axis=0)
    iou = iou_matrix(cov)
    pairs = [(i, j) for i in range(k) for j in range(i + 1, k)]
    overlap_iou = float(np.mean([iou[i, j] for i, j in pairs])) if pairs else 0.0
    total = float(sizes.sum())
    overlap_shared = 1.0 - float(union.sum()) / total if total > 0 else 0.0
    exclusive = [
        float((cov[i] & (counts == 1)).sum() / sizes[i]) if sizes[i] else 0.0 for i in range(k)
    ]
    mean_iou = [float(np.mean([iou[i, j] for j in range(k) if j != i])) if k > 1 else 0.0 for i in range(k)]
    return CoverageResult(
        descriptors=names,
        theta=float(theta),
        num_vertices=int(v),
        covered=[float(s / v) for s in sizes],
        exclusive=exclusive,
        mean_iou_with_others=mean_iou,
        iou=iou.tolist(),
        coverage=float(union.sum() / v),
        overlap_iou=overlap_iou,
        overlap_shared=max(0.0, overlap_shared),
    )


def descriptor_displacements(bundle: Bundle, pose: Any = None) -> np.ndarray:
    """``(K, V)`` normalised displacement per descriptor: its score at the low and at the high
    end of its slider range, the others at their defaults."""
    low, high = [], []
    for name in bundle.descriptors:
        lo, hi = bundle.ranges[name]
        low.append({**bundle.defaults, name: float(lo)})
        high.append({**bundle.defaults, name: float(hi)})
    scores = np.array([[vals[d] for d in bundle.descriptors] for vals in low + high], np.float32)
    coefficients = np.asarray(bundle.predict_batch(scores), np.float32)
    vertices = bundle.model.vertices_array(pose=pose, **{bundle.space: coefficients})
    k = len(bundle.descriptors)
    return normalised_displacement(vertices[:k], vertices[k:])


# --------------------------------------------------------------------------------------------
# Expressiveness: fit descriptor values (or raw coefficients) to target meshes
# --------------------------------------------------------------------------------------------
@dataclass
class FitResult:
    """One optimisation per target: the best parameters, their vertex error and the steps taken."""

    parameters: np.ndarray  # (N, P) in the optimised units (scores or coefficients)
    coefficients: np.ndarray  # (N, D)
    error_mm: np.ndarray  # (N,) mean vertex distance in millimetres
    steps: np.ndarray  # (N,) steps until the error stopped improving

    def summary(self) -> dict[str, float]:
        return {
            "error_mm_mean": float(self.error_mm.mean()),
            "error_mm_median": float(np.median(self.error_mm)),
            "error_mm_max": float(self.error_mm.max()),
            "steps_mean": float(self.steps.mean()),
            "steps_median": float(np.median(self.steps)),
        }


def optimise_to_targets(
    to_coefficients: Callable[[Any], Any],
    to_vertices: Callable[[Any], Any],
    targets: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    start: np.ndarray,
    *,
    steps: int = 1000,
    lr: float = 0.05,
    tol: float = 1e-3,
    atol: float = 1e-5,
    patience: int = 50,
    progress: Progress | None = None,
) -> FitResult:
    """Adam on parameters kept inside ``[low, high]`` (optimised in units of the half range), so
    that ``to_vertices(to_coefficients(p))`` matches ``targets`` ``(N, V, 3)``.

    Targets are independent (the loss is a sum of per-target terms and Adam is per element).
    A target has converged when its error (mean vertex distance, metres) has not improved by
    more than ``max(tol * error, atol)`` for ``patience`` steps; its step count is the step of
    its last such improvement (``atol`` = 0.01 mm: finer gains are not counted as steps).
    """
    import torch

    targets_t = torch.as_tensor(np.asarray(targets, np.float32))
    n = targets_t.shape[0]
    lo = torch.as_tensor(np.asarray(low, np.float32))
    hi = torch.as_tensor(np.asarray(high, np.float32))
    center, half = (lo + hi) / 2, torch.clamp((hi - lo) / 2, min=1e-8)
    start_t = torch.as_tensor(np.broadcast_to(np.asarray(start, np.float32), (n, lo.shape[0])).copy())
    z = ((start_t - center) / half).clamp(-1, 1).clone().requires_grad_(True)
    opt = torch.optim.Adam([z], lr=lr)
    best = torch.full((n,), math.inf)
    best_z = z.detach().clone()
    last_improved = torch.zeros(n, dtype=torch.long)
    for step in range(steps):
        opt.zero_grad(set_to_none=True)
        verts = to_vertices(to_coefficients(center + half * z))
        dist = torch.linalg.vector_norm(verts - targets_t, dim=-1)  # (N, V)
        loss = (dist**2).mean(dim=1).sum()
        with torch.no_grad():
            err = dist.mean(dim=1)
            improved = err < best - torch.clamp(best * tol, min=atol)
            better = err < best
            best_z[better] = z.detach()[better]
            best = torch.where(better, err, best)
            last_improved = torch.where(improved, torch.full_like(last_improved, step), last_improved)
            if bool(((step - last_improved) >= patience).all()):
                break
        loss.backward()
        opt.step()
        with torch.no_grad():
            z.clamp_(-1, 1)
        if progress is not None:
            progress(step + 1, steps)
    with torch.no_grad():
        params = center + half * best_z
        coefficients = to_coefficients(params)
    return FitResult(
        parameters=params.numpy(),
        coefficients=coefficients.detach().numpy(),
        error_mm=best.numpy() * 1000.0,
        steps=(last_improved + 1).numpy(),
    )


def _torch_vertices(model: Any, space: str, pose: Any = None) -> Callable[[Any], Any]:
    def to_vertices(coefficients):
        return model.vertices(pose=pose, **{space: coefficients})

    return to_vertices


def fit_descriptors(
    bundle: Bundle, targets: np.ndarray, pose: Any = None, start: np.ndarray | None = None, **options: Any
) -> FitResult:
    """Optimise descriptor values (within their slider ranges) to match ``(N, V, 3)`` targets,
    starting from ``start`` (``(K,)`` or ``(N, K)``; the defaults if not given)."""
    lo = np.array([bundle.ranges[d][0] for d in bundle.descriptors], np.float32)
    hi = np.array([bundle.ranges[d][1] for d in bundle.descriptors], np.float32)
    if start is None:
        start = np.array([bundle.defaults[d] for d in bundle.descriptors], np.float32)
    return optimise_to_targets(
        bundle.predict_torch, _torch_vertices(bundle.model, bundle.space, pose), targets, lo, hi, start, **options
    )


def fit_raw_coefficients(
    model: Any, space: str, targets: np.ndarray, pose: Any = None, **options: Any
) -> FitResult:
    """The baseline: optimise the raw coefficients (within the sampler's bounds) to match the targets."""
    coefficient_space = model.spaces[space]
    lo, hi = coefficient_space.sampler.bounds()
    return optimise_to_targets(
        lambda c: c, _torch_vertices(model, space, pose), targets, lo, hi,
        coefficient_space.neutral_array(), **options,
    )


def mean_vertex_error_mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(N,)`` mean per-vertex distance between ``(N, V, 3)`` meshes, in millimetres."""
    return np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64), axis=-1).mean(axis=-1) * 1000.0


# --------------------------------------------------------------------------------------------
# The whole evaluation
# --------------------------------------------------------------------------------------------
@dataclass
class EvaluationReport:
    bundle: str
    model: dict[str, Any]
    space: str
    scorer: dict[str, Any]
    coverage: CoverageResult
    expressiveness: dict[str, Any] = field(default_factory=dict)
    render_and_recover: dict[str, Any] | None = None
    fidelity: dict[str, Any] | None = None
    files: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    #: ``(K, V)`` normalised displacements, for the heatmap (not written to the JSON)
    delta: np.ndarray | None = field(default=None, repr=False)

    def to_json(self) -> dict[str, Any]:
        return {
            "format": "semantify-evaluation",
            "format_version": 1,
            "bundle": self.bundle,
            "model": self.model,
            "space": self.space,
            "scorer": self.scorer,
            "coverage": self.coverage.to_json(),
            "expressiveness": self.expressiveness,
            "render_and_recover": self.render_and_recover,
            "fidelity": self.fidelity,
            "files": self.files,
            "notes": self.notes,
        }


def check_evaluation_settings(*, theta: float, targets: int, steps: int, seed: int, recover_targets: int,
                              fidelity_steps: int, fidelity_shapes: int, fidelity_starts: int) -> None:
    """The counts of an evaluation within :mod:`semantify.limits`, checked before a mesh is made;
    one :class:`InputError` line naming the option."""
    check_number(theta, "--theta", 0.0, 1.0)
    check_count(targets, "--targets", 0, MAX_TARGETS)
    check_count(steps, "--steps", 1, MAX_STEPS)
    check_seed(seed)
    check_count(recover_targets, "recover targets", 0, MAX_TARGETS)
    check_count(fidelity_steps, "--fidelity-steps", 2, MAX_SWEEP_STEPS)
    check_count(fidelity_shapes, "--fidelity-shapes", 0, MAX_SWEEP_SHAPES)
    check_count(fidelity_starts, "--fidelity-starts", 0, MAX_STARTS)


def evaluate_bundle(
    bundle: Bundle,
    *,
    theta: float = 0.3,
    targets: int = 16,
    steps: int = 1000,
    lr: float = 0.05,
    seed: int = 0,
    recover: bool | None = None,
    recover_targets: int = 8,
    renderer: Any = None,
    pose: Any = None,
    fidelity: bool = True,
    fidelity_steps: int = 21,
    fidelity_shapes: int = 3,
    fidelity_starts: int = 50,
    progress: Progress | None = None,
) -> EvaluationReport:
    """Coverage/overlap, expressiveness (+ raw baseline), slider fidelity and, for CLIP bundles,
    render-and-recover.

    :param fidelity: sweep the sliders and score their meshes again (:mod:`semantify.evaluation.fidelity`)
    :param fidelity_starts: reachable starting bodies every slider also steps from (0: none)
    :param recover: run render-and-recover; ``None`` = only for bundles whose scorer reads images
    :param renderer: a renderer name or instance for render-and-recover (``None``: the dataset's)
    :param progress: ``progress(done, total, stage=...)`` (see :mod:`semantify.progress`)
    """
    check_evaluation_settings(theta=theta, targets=targets, steps=steps, seed=seed, recover_targets=recover_targets,
                              fidelity_steps=fidelity_steps, fidelity_shapes=fidelity_shapes,
                              fidelity_starts=fidelity_starts)
    model = bundle.model
    delta = descriptor_displacements(bundle, pose)
    coverage = coverage_overlap(delta, theta, bundle.descriptors)
    report = EvaluationReport(
        bundle=str(getattr(bundle, "path", "")),
        model=dict(bundle.model_reference or {}),
        space=bundle.space,
        scorer=dict(bundle.scorer_reference or {}),
        coverage=coverage,
        delta=delta,
    )
    if targets > 0:
        report.expressiveness = expressiveness(bundle, targets, steps=steps, lr=lr, seed=seed, pose=pose,
                                               progress=progress)
    if fidelity:
        from semantify.errors import SemantifyError
        from semantify.evaluation.fidelity import bundle_fidelity

        try:
            report.fidelity = bundle_fidelity(bundle, steps=fidelity_steps, shapes=fidelity_shapes, seed=seed,
                                              starts=fidelity_starts, renderer=renderer, progress=in_stage(progress, "slider fidelity"))
        except SemantifyError as exc:
            report.notes.append(f"slider fidelity skipped: {exc}")
    if recover is None:
        recover = bundle.needs_images
    if recover and recover_targets > 0:
        report.render_and_recover = render_and_recover(
            bundle, held_out_coefficients(model, bundle.space, recover_targets, seed + 1),
            renderer=renderer, pose=pose,
        )
    elif not recover:
        scorer_name = (bundle.scorer_reference or {}).get("name", "?")
        why = (f"the bundle's scorer {scorer_name!r} scores meshes, not images" if not bundle.needs_images
               else "--no-recover was given")
        report.notes.append(f"render-and-recover skipped: {why}")
    return report


def expressiveness(
    bundle: Bundle, targets: int, *, steps: int = 1000, lr: float = 0.05, seed: int = 0, pose: Any = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Fit descriptor values, and the raw coefficients as the baseline, to ``targets`` held-out
    shapes; the errors (mm), steps and coefficient errors of both, beside the neutral mesh's."""
    model = bundle.model
    coefficients = held_out_coefficients(model, bundle.space, targets, seed)
    target_vertices = model.vertices_array(pose=pose, **{bundle.space: coefficients})
    options = {"steps": steps, "lr": lr}
    sem = fit_descriptors(bundle, target_vertices, pose, progress=in_stage(progress, "expressiveness: descriptors"), **options)
    raw = fit_raw_coefficients(model, bundle.space, target_vertices, pose, progress=in_stage(progress, "expressiveness: raw"), **options)
    neutral = mean_vertex_error_mm(model.neutral_vertices()[None], target_vertices)
    return {
        "targets": int(targets),
        "seed": int(seed),
        "max_steps": int(steps),
        "lr": float(lr),
        "descriptors": {
            **sem.summary(),
            "count": len(bundle.descriptors),
            "coefficient_error_mean": float(np.linalg.norm(sem.coefficients - coefficients, axis=1).mean()),
        },
        "raw_coefficients": {
            **raw.summary(),
            "count": int(coefficients.shape[1]),
            "coefficient_error_mean": float(np.linalg.norm(raw.coefficients - coefficients, axis=1).mean()),
        },
        "neutral_error_mm_mean": float(neutral.mean()),
    }


def render_and_recover(
    bundle: Bundle,
    coefficients: np.ndarray,
    renderer: Any = None,
    scorer: Any = None,
    views: Sequence[str] | None = None,
    size: int | None = None,
    pose: Any = None,
) -> dict[str, Any]:
    """Render ``(N, D)`` shapes (as the bundle's dataset was, when it records how; else soft,
    front, the scorer's size), run image-to-shape on the renders, compare meshes (mm)."""
    from semantify.mapping.zero_shot import fit_renders

    model = bundle.model
    target_vertices = model.vertices_array(pose=pose, **{bundle.space: coefficients})
    fits, used_views = fit_renders(bundle, target_vertices, renderer=renderer, scorer=scorer, views=views, size=size)
    recovered = np.stack([f.vertices for f in fits])
    error = mean_vertex_error_mm(recovered, target_vertices)
    neutral = mean_vertex_error_mm(model.neutral_vertices()[None], target_vertices)
    return {
        "targets": int(len(coefficients)),
        "views": list(used_views),
        "error_mm_mean": float(error.mean()),
        "error_mm_median": float(np.median(error)),
        "neutral_error_mm_mean": float(neutral.mean()),
    }
