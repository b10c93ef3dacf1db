"""Slider fidelity: does each slider do what its name says, over its whole range?

The bundle's scorer scores the mapper's meshes again (the ``measure`` scorer measures them; an
image scorer such as CLIP sees them rendered as the dataset's samples were), and the scores
are compared with the values the sliders asked for.

**Sweeps.** For each slider ``k`` and each *base* setting (the defaults, and the scores of a
few held-out shapes of the model, clamped to the slider ranges), slider ``k`` moves over its
whole range in ``steps`` equal steps while the others keep the base's values. Every setting
goes through the mapper and the model, and is scored again. Per slider:

- ``own_slope``: least-squares slope of the re-scored value of ``k`` against the requested
  value (1 = the slider moves its word by exactly what it says; 0 = it does nothing), the
  mean over bases (``own_slope_min``: the worst base);
- ``cross``: row ``k`` of the cross-effect matrix: the slope of every other descriptor ``l``
  against slider ``k``, both in units of their slider ranges (``slope * range_k / range_l``),
  so 0.5 means that sweeping ``k`` over its range moves ``l`` by half of ``l``'s range;
- ``right_way``: the share of steps that move ``k``'s re-scored value the way the slider
  moved (up), over all bases;
- ``requested`` / ``measured``: the sweep at the defaults, for the response-curve plot.

**Bounds.** Every setting's coefficients are checked against the model's declared bounds
(:meth:`~semantify.interfaces.CoefficientSpace.coefficient_bounds`): the share of settings
with a coefficient outside and the largest excess. ``random`` settings (what the sliders'
random button gives) and settings drawn uniformly over the whole slider box are checked too,
and the box settings' re-scored values give the mean consistency error (in units of the
ranges).

**From many starting bodies** (:func:`start_responses`). Sweeps through the defaults cannot see
corners of the slider box the model cannot make. So from random *reachable* settings (real
samples' scores inside the ranges: the random pool), each slider steps by 10% of its range (up,
or down where up leaves its reachable range at that start, see ``Bundle.reachable``) with the
others held, and the meshes are scored again: the *own response* (measured change / asked
change, 1 = honest) and the *cross response* (another descriptor's change, in units of its
range, per unit step in units of the slider's range) per slider, as median, p5 and p95; and
the consistency error of the starting settings themselves (|measured - asked| in units of the
ranges, mean and p95). :data:`START_TARGETS` are what the main job is held to.

Pure functions on arrays (:func:`sweep_settings`, :func:`sweep_metrics`) do the maths;
:func:`measure_fidelity` runs them for a mapper given as functions, and
:func:`bundle_fidelity` for a bundle.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from semantify.data.rescore import Rescore, rescore_in_chunks
from semantify.errors import InputError
from semantify.progress import Progress

if TYPE_CHECKING:  # pragma: no cover
    from semantify.mapping.bundle import Bundle

#: settings per sweep (the range cut into ``steps - 1`` equal steps)
DEFAULT_STEPS = 21
#: held-out shapes whose scores are the other sliders' values in the extra sweeps
DEFAULT_SHAPES = 3
#: settings drawn uniformly over the whole slider box (bounds and consistency)
DEFAULT_BOX = 64
#: the targets the main job is held to (docs/apps.md)
TARGETS = {"own_slope_min": 0.9, "max_abs_cross": 0.15, "right_way_min": 0.95}
#: starting bodies the steps start from, and settings the consistency error is measured on
DEFAULT_STARTS = 50
DEFAULT_CONSISTENCY_SETTINGS = 128
#: a step from a starting body, as a share of the slider's range
START_STEP = 0.1
#: the targets from many starting bodies (issue 18; docs/apps.md)
START_TARGETS = {"own_p5_min": 0.8, "own_median_low": 0.9, "own_median_high": 1.1, "cross_p95_max": 0.15,
                 "consistency_mean_max": 0.03, "consistency_p95_max": 0.08, "outside_max": 0.0}



# --------------------------------------------------------------------------------------------
# Pure maths
# --------------------------------------------------------------------------------------------
def sweep_settings(bases: np.ndarray, low: np.ndarray, high: np.ndarray, steps: int) -> np.ndarray:
    """``(n_bases, K, steps, K)`` settings: slider ``k`` over ``[low_k, high_k]``, others at the base."""
    bases = np.asarray(bases, np.float64)
    if steps < 2:
        raise InputError(f"a sweep needs at least 2 steps, got {steps}")
    n, k = bases.shape
    out = np.repeat(np.repeat(bases[:, None, None, :], k, 1), steps, 2)
    for j in range(k):
        out[:, j, :, j] = np.linspace(low[j], high[j], steps)
    return out


def _slopes(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Least-squares slopes of ``y[..., steps, L]`` against ``x[steps]``: ``(..., L)``."""
    xc = x - x.mean()
    denom = float((xc**2).sum())
    yc = y - y.mean(axis=-2, keepdims=True)
    return np.einsum("s,...sl->...l", xc, yc) / max(denom, 1e-30)


def sweep_metrics(settings: np.ndarray, measured: np.ndarray, low: np.ndarray, high: np.ndarray) -> dict[str, Any]:
    """Own slopes, cross-effects and right-way shares from ``(n_bases, K, steps, K)`` settings
    and the ``(n_bases, K, steps, K)`` scores measured on their meshes."""
    settings = np.asarray(settings, np.float64)
    measured = np.asarray(measured, np.float64)
    n, k, steps, _ = settings.shape
    span = np.maximum(np.asarray(high, np.float64) - np.asarray(low, np.float64), 1e-12)
    slopes = np.zeros((n, k, k))
    right = np.zeros((n, k))
    for j in range(k):
        x = settings[0, j, :, j]
        slopes[:, j, :] = _slopes(x, measured[:, j]) * span[j] / span[None, :]
        dx = np.sign(np.diff(x))
        right[:, j] = (np.sign(np.diff(measured[:, j, :, j], axis=-1)) == dx).mean(-1)
    own = np.stack([slopes[:, j, j] for j in range(k)], 1)  # (n, k)
    cross = slopes.mean(0)  # (k, k), diagonal = own slope
    off = cross.copy()
    np.fill_diagonal(off, 0.0)
    return {
        "own_slope": own.mean(0),
        "own_slope_min": own.min(0),
        "own_slope_per_base": own.T,  # (k, n)
        "cross": cross,
        "max_abs_cross": np.abs(off).max(1) if k > 1 else np.zeros(k),
        "right_way": right.mean(0),
    }


def bounds_violations(coefficients: np.ndarray, low: np.ndarray | None, high: np.ndarray | None,
                      tol: float = 1e-6) -> dict[str, float]:
    """Share of ``(B, D)`` coefficient rows with a value outside ``[low, high]`` and the largest excess."""
    c = np.asarray(coefficients, np.float64).reshape(-1, np.shape(coefficients)[-1])
    if low is None or high is None or len(c) == 0:
        return {"settings": int(len(c)), "outside": 0.0, "max_excess": 0.0}
    excess = np.maximum(np.asarray(low) - c, 0.0) + np.maximum(c - np.asarray(high), 0.0)
    return {
        "settings": int(len(c)),
        "outside": float((excess.max(1) > tol).mean()),
        "max_excess": float(excess.max()),
    }


# --------------------------------------------------------------------------------------------
# A mapper given as functions
# --------------------------------------------------------------------------------------------
def measure_fidelity(
    predict: Callable[[np.ndarray], np.ndarray],
    rescore: Rescore,
    descriptors: Sequence[str],
    low: np.ndarray,
    high: np.ndarray,
    defaults: np.ndarray,
    *,
    shapes: np.ndarray | None = None,
    bounds: tuple[np.ndarray, np.ndarray] | None = None,
    random_settings: np.ndarray | None = None,
    steps: int = DEFAULT_STEPS,
    box: int = DEFAULT_BOX,
    seed: int = 0,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """The fidelity report (JSON-able) of ``predict: (B, K) scores -> (B, D) coefficients``.

    :param rescore: ``(B, D)`` coefficients -> ``(B, K)`` scores measured on their meshes
    :param shapes: ``(S, K)`` scores of held-out shapes: extra bases (clamped to the ranges)
    :param bounds: the model's ``(low, high)`` coefficient bounds, if it declares them
    :param random_settings: ``(R, K)`` settings the random button gives, checked against the bounds
    """
    names = [str(d) for d in descriptors]
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    bases = [np.asarray(defaults, np.float64)]
    if shapes is not None and len(shapes):
        bases += list(np.clip(np.asarray(shapes, np.float64), low, high))
    bases_arr = np.stack(bases)
    settings = sweep_settings(bases_arr, low, high, steps)
    flat = settings.reshape(-1, len(names))
    rng = np.random.default_rng(seed)
    box_settings = rng.uniform(low, high, size=(int(box), len(names))) if box > 0 else np.zeros((0, len(names)))
    everything = np.concatenate([flat, box_settings])
    coefficients = np.asarray(predict(everything.astype(np.float32)), np.float64)
    measured = rescore_in_chunks(rescore, coefficients, progress)
    n_sweep = len(flat)
    m = sweep_metrics(settings, measured[:n_sweep].reshape(settings.shape), low, high)
    b_low, b_high = (None, None) if bounds is None else (np.asarray(bounds[0]), np.asarray(bounds[1]))
    span = np.maximum(high - low, 1e-12)
    sliders = {}
    for j, name in enumerate(names):
        sliders[name] = {
            "own_slope": float(m["own_slope"][j]),
            "own_slope_min": float(m["own_slope_min"][j]),
            "own_slope_per_base": [float(v) for v in m["own_slope_per_base"][j]],
            "right_way": float(m["right_way"][j]),
            "max_abs_cross": float(m["max_abs_cross"][j]),
            "cross": {names[i]: float(m["cross"][j, i]) for i in range(len(names)) if i != j},
            "range": [float(low[j]), float(high[j])],
            "requested": [float(v) for v in settings[0, j, :, j]],
            "measured": {names[i]: [float(v) for v in measured[:n_sweep].reshape(settings.shape)[0, j, :, i]]
                         for i in range(len(names))},
            "bounds": bounds_violations(coefficients[:n_sweep].reshape(*settings.shape[:3], -1)[:, j], b_low, b_high),
        }
    box_error = np.abs(measured[n_sweep:] - box_settings) / span if box > 0 else np.zeros((0, len(names)))
    report: dict[str, Any] = {
        "steps": int(steps),
        "bases": ["defaults"] + [f"held-out shape {i + 1}" for i in range(len(bases) - 1)],
        "base_values": [[float(v) for v in b] for b in bases_arr],
        "descriptors": names,
        "sliders": sliders,
        "cross": [[float(v) for v in row] for row in m["cross"]],
        "bounds": {
            "declared": bounds is not None,
            "low": None if b_low is None else [float(v) for v in b_low],
            "high": None if b_high is None else [float(v) for v in b_high],
            "sweeps": bounds_violations(coefficients[:n_sweep], b_low, b_high),
            "box": bounds_violations(coefficients[n_sweep:], b_low, b_high),
        },
        "box": {
            "settings": int(box),
            "consistency_error_mean": float(box_error.mean()) if box > 0 else None,
            "consistency_error_max": float(box_error.max()) if box > 0 else None,
            "consistency_error_per_descriptor": {names[i]: float(box_error[:, i].mean()) for i in range(len(names))}
            if box > 0 else {},
        },
    }
    if random_settings is not None and len(random_settings):
        rc = np.asarray(predict(np.asarray(random_settings, np.float32)), np.float64)
        report["bounds"]["random"] = bounds_violations(rc, b_low, b_high)
    report["summary"] = summarise(report)
    return report


def summarise(report: dict[str, Any]) -> dict[str, Any]:
    """The worst slider on each figure, and whether the targets (:data:`TARGETS`) are met."""
    s = report["sliders"].values()
    summary = {
        "own_slope_min": float(min(v["own_slope"] for v in s)),
        "own_slope_max": float(max(v["own_slope"] for v in s)),
        "max_abs_cross": float(max(v["max_abs_cross"] for v in s)),
        "right_way_min": float(min(v["right_way"] for v in s)),
        "bounds_outside": float(max(report["bounds"][k]["outside"] for k in ("sweeps", "box", "random")
                                    if k in report["bounds"])),
    }
    summary["targets"] = dict(TARGETS)
    summary["targets_met"] = bool(
        summary["own_slope_min"] >= TARGETS["own_slope_min"]
        and summary["max_abs_cross"] <= TARGETS["max_abs_cross"]
        and summary["right_way_min"] >= TARGETS["right_way_min"]
    )
    return summary


def start_responses(
    predict: Callable[[np.ndarray], np.ndarray],
    rescore: Rescore,
    descriptors: Sequence[str],
    low: np.ndarray,
    high: np.ndarray,
    settings: np.ndarray,
    *,
    reachable: Callable[[np.ndarray], np.ndarray] | None = None,
    starts: int = DEFAULT_STARTS,
    step: float = START_STEP,
    bounds: tuple[np.ndarray, np.ndarray] | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Own and cross responses of a ``step`` (share of the range) of each slider from the first
    ``starts`` of ``settings`` (reachable ``(S, K)`` settings), and the consistency error of
    every setting; see the module docstring.

    :param reachable: ``(K,)`` setting -> ``(K, 2)`` reachable low/high of each slider there
        (None: the whole ranges)
    """
    names = [str(d) for d in descriptors]
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    span = np.maximum(high - low, 1e-12)
    base = np.clip(np.asarray(settings, np.float64), low, high)
    n, k = len(base), len(names)
    first = base[: min(int(starts), n)]
    stepped, signs = [], []
    for s0 in first:
        reach = np.stack([low, high], 1) if reachable is None else np.asarray(reachable(s0), np.float64)
        for j in range(k):
            up = s0[j] + step * span[j] <= reach[j, 1] + 1e-9 or s0[j] - step * span[j] < reach[j, 0] - 1e-9
            sign = 1.0 if up else -1.0
            s1 = s0.copy()
            s1[j] += sign * step * span[j]
            stepped.append(s1)
            signs.append(sign)
    asked = np.concatenate([base, np.asarray(stepped).reshape(-1, k)])
    coefficients = np.asarray(predict(asked.astype(np.float32)), np.float64)
    measured = rescore_in_chunks(rescore, coefficients, progress)
    m0, m1 = measured[:n], measured[n:].reshape(len(first), k, k)
    sign = np.asarray(signs).reshape(len(first), k)
    change = (m1 - m0[: len(first), None, :]) / span  # (S, K stepped, K measured), in range units
    consistency = np.abs(m0 - base) / span
    b_low, b_high = (None, None) if bounds is None else (np.asarray(bounds[0]), np.asarray(bounds[1]))
    sliders = {}
    for j, name in enumerate(names):
        own = change[:, j, j] * sign[:, j] / step
        cross = np.abs(np.delete(change[:, j, :], j, axis=1)) / step
        sliders[name] = {
            "own_median": float(np.median(own)), "own_p5": float(np.percentile(own, 5)),
            "own_p95": float(np.percentile(own, 95)), "own_min": float(own.min()),
            "cross_p95": float(np.percentile(cross, 95)) if cross.size else 0.0,
            "cross_max": float(cross.max()) if cross.size else 0.0,
            "steps_down": int((sign[:, j] < 0).sum()),
        }
    report = {
        "starts": int(len(first)), "step": float(step), "settings": int(n), "sliders": sliders,
        "consistency_error_mean": float(consistency.mean()), "consistency_error_p95": float(np.percentile(consistency, 95)),
        "consistency_error_per_descriptor": {names[i]: float(consistency[:, i].mean()) for i in range(k)},
        "bounds": bounds_violations(coefficients, b_low, b_high),
        "targets": dict(START_TARGETS),
    }
    report["targets_met"] = start_targets_met(report)
    return report


def start_targets_met(report: dict[str, Any]) -> dict[str, bool]:
    """Which of :data:`START_TARGETS` a :func:`start_responses` report meets."""
    t, s = START_TARGETS, report["sliders"].values()
    return {
        "own_p5": all(v["own_p5"] >= t["own_p5_min"] for v in s),
        "own_median": all(t["own_median_low"] <= v["own_median"] <= t["own_median_high"] for v in s),
        "cross_p95": all(v["cross_p95"] <= t["cross_p95_max"] for v in s),
        "consistency_mean": report["consistency_error_mean"] <= t["consistency_mean_max"],
        "consistency_p95": report["consistency_error_p95"] <= t["consistency_p95_max"],
        "bounds": report["bounds"]["outside"] <= t["outside_max"],
    }


def reachable_settings(bundle: Any, count: int, seed: int) -> np.ndarray:
    """``(count, K)`` settings the model can make, inside the slider ranges: real samples' scores
    (the random pool; the reachable points or, for an old bundle, the box where it has none)."""
    names = list(bundle.descriptors)
    low = np.array([bundle.ranges[d][0] for d in names], np.float64)
    high = np.array([bundle.ranges[d][1] for d in names], np.float64)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 18]))
    for pool in (random_pool(bundle), getattr(bundle, "reach_points", None)):
        if pool is None:
            continue
        pool = np.asarray(pool, np.float64)
        pool = pool[np.all((pool >= low) & (pool <= high), axis=1)]
        if len(pool):
            return pool[rng.choice(len(pool), size=int(count), replace=len(pool) < count)]
    return rng.uniform(low, high, size=(int(count), len(names)))


def rescorer(bundle: Bundle, scorer: Any = None, renderer: Any = None) -> Rescore:
    """``(B, D)`` coefficients of the bundle's space -> ``(B, K)`` scores of its descriptors,
    measured on the meshes as the bundle's dataset was scored (:mod:`semantify.data.rescore`)."""
    from semantify.data.rescore import MeshScorer

    scorer = scorer if scorer is not None else bundle.scorer()
    facts = bundle.dataset_facts() if getattr(scorer, "needs_images", True) else {}
    mesh = MeshScorer.from_facts(bundle.model, bundle.space, scorer, facts, renderer)
    return mesh.rescore(bundle.descriptors, bundle.templates)


def bundle_fidelity(
    bundle: Bundle,
    *,
    steps: int = DEFAULT_STEPS,
    shapes: int = DEFAULT_SHAPES,
    box: int = DEFAULT_BOX,
    starts: int = DEFAULT_STARTS,
    seed: int = 0,
    scorer: Any = None,
    renderer: Any = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """:func:`measure_fidelity` of a bundle through its own scorer, and (``starts`` > 0)
    :func:`start_responses` from that many reachable starting bodies, as ``report["starts"]``
    (see the module docstring)."""
    from semantify.models.sampling import held_out_coefficients

    rescore = rescorer(bundle, scorer, renderer)
    names = list(bundle.descriptors)
    low = np.array([bundle.ranges[d][0] for d in names], np.float64)
    high = np.array([bundle.ranges[d][1] for d in names], np.float64)
    defaults = np.array([bundle.defaults[d] for d in names], np.float64)
    shape_scores = None
    if shapes > 0:  # far from the sweeps' seeds: the targets of expressiveness use seed, these seed + 2
        shape_scores = rescore(held_out_coefficients(bundle.model, bundle.space, shapes, seed + 2))
    bounds = coefficient_bounds(bundle)
    random_settings = random_pool(bundle)
    report = measure_fidelity(
        bundle.predict_batch, rescore, names, low, high, defaults, shapes=shape_scores, bounds=bounds,
        random_settings=random_settings, steps=steps, box=box, seed=seed, progress=progress,
    )
    if starts > 0:
        def reach(values: np.ndarray) -> np.ndarray:
            r = bundle.reachable(dict(zip(names, (float(v) for v in values), strict=True)))
            return np.array([r[d] for d in names], np.float64)

        settings = reachable_settings(bundle, max(int(starts), DEFAULT_CONSISTENCY_SETTINGS), seed)
        report["starts"] = start_responses(bundle.predict_batch, rescore, names, low, high, settings,
                                           reachable=reach, starts=starts, bounds=bounds, progress=progress)
    report["scorer"] = dict(bundle.scorer_reference or {})
    return report


def coefficient_bounds(bundle: Bundle) -> tuple[np.ndarray, np.ndarray] | None:
    """The bounds of the bundle's coefficients: what it stores, else what its model declares."""
    stored = getattr(bundle, "bounds", None)
    if stored is not None:
        return stored
    space = bundle.model.spaces[bundle.space]
    getter = getattr(space, "coefficient_bounds", None)
    return getter() if callable(getter) else None


def random_pool(bundle: Bundle) -> np.ndarray | None:
    """``(R, K)`` settings the sliders' random button picks from, when the bundle stores them."""
    pool = getattr(bundle, "random_pool", None)
    return None if pool is None else np.asarray(pool, np.float64)


# --------------------------------------------------------------------------------------------
# The response-curve plot
# --------------------------------------------------------------------------------------------
def write_curves(report: dict[str, Any], path: str | Path, title: str = "") -> Path:
    """A PNG: one panel per slider, the re-scored value of every descriptor (in units of its
    range) as the slider sweeps its range from the defaults; the dashed diagonal is honest."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = report["descriptors"]
    k = len(names)
    cols = min(k, 4)
    rows = (k + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(3.3 * cols + 0.4, 3.1 * rows + 0.6), squeeze=False)
    cmap = plt.get_cmap("tab10")
    for j, name in enumerate(names):
        ax = axes[j // cols][j % cols]
        s = report["sliders"][name]
        lo, hi = s["range"]
        x = (np.asarray(s["requested"]) - lo) / max(hi - lo, 1e-12)
        ax.plot([0, 1], [0, 1], ls="--", color="0.6", lw=1)
        for i, other in enumerate(names):
            olo, ohi = report["sliders"][other]["range"]
            y = (np.asarray(s["measured"][other]) - olo) / max(ohi - olo, 1e-12)
            ax.plot(x, y, color=cmap(i % 10), lw=2.4 if i == j else 1.2, alpha=1.0 if i == j else 0.8,
                    label=other)
        ax.set_title(f"{name}\nslope {s['own_slope']:.2f}, |cross| <= {s['max_abs_cross']:.2f}, "
                     f"{s['right_way']:.0%} right way", fontsize=8)
        ax.set_xlabel(f"requested {name} (share of its range)", fontsize=7)
        ax.set_ylabel("measured (share of each range)", fontsize=7)
        ax.tick_params(labelsize=7)
        ax.set_xlim(0, 1)
        if j == 0:
            ax.legend(fontsize=6, loc="best")
    for j in range(k, rows * cols):
        axes[j // cols][j % cols].axis("off")
    fig.suptitle(title or "slider response at the defaults (dashed: what the slider asks for)", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)
    return path
