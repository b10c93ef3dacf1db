"""Consistency training: the mapper's meshes, scored again, give back the values asked for.

Plain regression (the paper) fits the mapper to the dataset's samples only. When the
descriptors correlate, the samples lie along a narrow band of the slider box, and one slider
moved with the others held leaves that band: there the network extrapolates, and the mesh it
makes scores something else (on Anny, a smaller volume at the same girths made a larger body).

The consistency loss asks, on slider settings, that the scores of the predicted coefficients
equal the requested ones (errors in units of each slider's range)::

    loss = mse(regression on the samples)
         + weight * mean(((score(mapper(s)) - s) / range) ** 2)        s ~ the reachable region
         + prior * mean(((mapper(s) - mean) / std) ** 2)

The settings ``s`` are drawn over the bodies the model makes (:func:`draw_settings`: reachable
points moved a little, and a share uniform over the box), not uniformly over the slider box:
the box's corners hold bodies the model cannot make, and fitting them there cost accuracy
where a user's bodies are (on Anny, from real samples, a height step moved height by half of
what it asked; docs/selection.md has the measurements). The weight is large: the regression
answer ``E[c | s]`` does not score ``s`` when scores are not linear in ``c``, so the regression
term only chooses among the coefficients that score right.

``score`` is a :class:`~semantify.selection.surrogate.Surrogate` learnt from the dataset (coefficients ->
scores) or any differentiable ``(B, D) -> (B, K)`` torch function, e.g. the model's vertices
through :func:`semantify.scoring.measure.measure_torch`. The regression term and the small
prior choose, among the coefficients that score right, the typical ones, and the mapper's
bounded output keeps every coefficient inside the model's bounds.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from semantify.limits import MAX_BOX_BATCH, check_count, check_network, check_number
from semantify.progress import Progress, Status, Tally

#: weight of the consistency term against the regression term
WEIGHT = 3000.0
#: weight of the typicality prior (standardised coefficients, squared)
PRIOR = 0.01
#: slider settings drawn per training batch
BOX_BATCH = 256
#: rounds of scoring the mapper's meshes for real and learning the surrogate again
ROUNDS = 4
#: steps of a round's score-model refit (it starts from the score model it replaces: the
#: selection's, cut to the sliders, or the last round's; the data grew by a quarter)
REFIT_STEPS = 200
#: slider settings whose meshes each round scores for real (at most; see :func:`round_size`)
ROUND_SETTINGS = 256
#: the fewest settings a round scores for real
MIN_ROUND_SETTINGS = 32
#: with a region, settings are its points moved by this much (share of each range, Gaussian)
REGION_JITTER = 0.05
#: with a region, this share of the settings is still drawn uniformly over the whole box
BOX_SHARE = 0.25


def round_size(samples: int) -> int:
    """Settings scored for real per round: a quarter of the dataset, from 32 to 256. The pairs
    they add weigh a quarter of the dataset; a small dataset gets fewer meshes built, scored
    (and rendered, for an image scorer) instead of a round that outweighs its data."""
    return int(min(ROUND_SETTINGS, max(MIN_ROUND_SETTINGS, int(samples) // 4)))


def check_consistency_settings(weight: float, prior: float, box_batch: int, rounds: int = ROUNDS,
                               round_settings: int | None = None) -> None:
    """One-line :class:`InputError` for consistency settings that cannot train or would allocate
    without bound (:mod:`semantify.limits`)."""
    check_number(weight, "consistency weight", 0.0, 1e6)
    check_number(prior, "consistency prior", 0.0, 1e6)
    check_count(box_batch, "consistency box_batch", 1, MAX_BOX_BATCH)
    check_count(rounds, "consistency rounds", 0, 100)
    if round_settings is not None:
        check_count(round_settings, "consistency round_settings", 1, MAX_BOX_BATCH)


def consistency_term(
    score_fn: Callable[[Any], Any],
    low: np.ndarray,
    high: np.ndarray,
    *,
    weight: float = WEIGHT,
    prior: float = PRIOR,
    batch: int = BOX_BATCH,
    coef_mean: np.ndarray | None = None,
    coef_std: np.ndarray | None = None,
    region: np.ndarray | None = None,
    seed: int = 0,
) -> Callable[[Any], Any]:
    """``extra_loss(net)`` for :func:`semantify.mapping.mapper.train_mapper` (see the module
    docstring); with ``region`` the settings come from :func:`draw_settings` instead of the box."""
    import torch

    lo = torch.as_tensor(np.asarray(low, np.float32))
    span = torch.clamp(torch.as_tensor(np.asarray(high, np.float32)) - lo, min=1e-12)
    mean = None if coef_mean is None else torch.as_tensor(np.asarray(coef_mean, np.float32))
    std = None if coef_std is None else torch.as_tensor(np.asarray(coef_std, np.float32))
    points = None if region is None else torch.as_tensor(np.asarray(region, np.float32))
    gen = torch.Generator().manual_seed(int(seed) + 101)
    check_consistency_settings(weight, prior, batch)

    def extra_loss(net):
        if points is None:
            s = lo + span * torch.rand(int(batch), lo.shape[0], generator=gen)
        else:
            s = draw_settings_torch(points, lo, span, int(batch), gen)
        c = net(s)
        loss = weight * torch.mean(((score_fn(c) - s) / span) ** 2)
        if prior > 0 and mean is not None and std is not None:
            loss = loss + prior * torch.mean(((c - mean) / std) ** 2)
        return loss

    return extra_loss


def draw_settings(region: np.ndarray, low: np.ndarray, high: np.ndarray, count: int,
                  rng: np.random.Generator) -> np.ndarray:
    """``(count, K)`` slider settings over the part of the box the model can make: points of
    ``region`` (scores of bodies it makes, inside the box) moved by :data:`REGION_JITTER` of
    each range, and :data:`BOX_SHARE` of them uniform over the box (so the mapper stays sane
    where a user asks for a body it cannot make)."""
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    span = np.maximum(high - low, 1e-12)
    box = int(round(BOX_SHARE * count))
    near = region[rng.integers(0, len(region), count - box)] + REGION_JITTER * span * rng.standard_normal((count - box, len(span)))
    return np.clip(np.concatenate([near, rng.uniform(low, high, size=(box, len(span)))]), low, high).astype(np.float32)


def draw_settings_torch(points: Any, lo: Any, span: Any, count: int, gen: Any) -> Any:
    """:func:`draw_settings` with torch tensors and generator (drawn each training step)."""
    import torch

    box = int(round(BOX_SHARE * count))
    pick = torch.randint(0, points.shape[0], (count - box,), generator=gen)
    near = points[pick] + REGION_JITTER * span * torch.randn(count - box, points.shape[1], generator=gen)
    uniform = lo + span * torch.rand(box, points.shape[1], generator=gen)
    return torch.minimum(torch.maximum(torch.cat([near, uniform]), lo), lo + span)


def region_points(scores: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray | None:
    """The rows of ``(N, K)`` scores inside the box ``[low, high]`` (None when none are)."""
    s = np.asarray(scores, np.float64)
    inside = s[np.all((s >= low) & (s <= high), axis=1)]
    return inside if len(inside) else None


def train_consistent(
    scores: np.ndarray,
    coefficients: np.ndarray,
    descriptors: Sequence[str],
    low: np.ndarray,
    high: np.ndarray,
    bounds: tuple[np.ndarray, np.ndarray],
    *,
    score_fn: Callable[[Any], Any] | None = None,
    weight: float = WEIGHT,
    prior: float = PRIOR,
    box_batch: int = BOX_BATCH,
    surrogate: Any = None,
    rescore: Callable[[np.ndarray], np.ndarray] | None = None,
    rounds: int = ROUNDS,
    round_settings: int | None = None,
    region: np.ndarray | None = None,
    seed: int = 0,
    epochs: int = 50,
    progress: Progress | None = None,
    **train_options: Any,
):
    """Train the mapper with the consistency loss over the box ``[low, high]``.

    Without ``score_fn`` a surrogate is learnt from ``(coefficients, scores)`` (or ``surrogate``
    is used). With ``rescore`` (coefficients -> scores measured on real meshes), half of the
    epochs run first; then, ``rounds`` times, ``round_settings`` settings (default:
    :func:`round_size` of the dataset) drawn over the box go
    through the mapper, their meshes are scored for real, the surrogate learns again with those
    pairs added (where the mapper goes is where it must be right: the consistency loss otherwise
    finds the places the surrogate is wrong), and training goes on. Returns the
    :class:`~semantify.mapping.mapper.TrainResult`, with the consistency settings (and the surrogate's
    error at the mapper's outputs, per round) in its settings, and the surrogate (or None).

    With ``region`` (``(R, K)`` scores of bodies the model makes, e.g. the reachable points) the
    settings of the loss and of the rounds are drawn over that region (:func:`draw_settings`)
    rather than uniformly over the box, whose corners hold bodies the model cannot make.
    """
    import torch

    from semantify.mapping.mapper import (
        check_training_settings,
        fit_network,
        safe_std,
        split_indices,
        train_mapper,
        validation_errors,
    )
    from semantify.nets import torch_threads
    from semantify.selection.surrogate import fit_surrogate, same_shape

    s = np.asarray(scores, np.float32)
    c = np.asarray(coefficients, np.float32)
    check_consistency_settings(weight, prior, box_batch, rounds, round_settings)  # before anything is learnt
    check_training_settings(epochs, train_options.get("batch_size", 1500), train_options.get("lr", 1e-4), seed)
    if s.ndim == 2 and c.ndim == 2:
        check_network(s.shape[1], train_options.get("hidden", (800, 500)), c.shape[1])
    if score_fn is None and surrogate is None:
        surrogate = fit_surrogate(c, s, descriptors, seed=seed)
    given = score_fn is not None
    rounds = int(rounds) if rescore is not None and not given else 0
    round_settings = round_size(len(s)) if round_settings is None else int(round_settings)
    val_fraction = float(train_options.get("val_fraction", 0.2))
    train_idx, _ = split_indices(len(s), val_fraction, seed)
    prior_args = {"coef_mean": c[train_idx].mean(0), "coef_std": safe_std(c[train_idx])}

    region = None if region is None else region_points(region, np.asarray(low), np.asarray(high))

    def term(fn, round_: int):
        return consistency_term(fn, low, high, weight=weight, prior=prior, batch=box_batch, seed=seed + 1000 * round_,
                                region=region, **prior_args)

    first = epochs if rounds == 0 else max(1, epochs // 2)

    tally = Tally(progress, epochs)  # one bar over every phase: each counts on from the last
    # the rounds' meshes are one job for the scorer: measure's worker processes start here, during
    # the first epochs, and are ready for the first round
    parallel = getattr(rescore, "parallel", None) if rounds else None
    with parallel(rounds * round_settings) if parallel is not None else contextlib.nullcontext():
        result = train_mapper(s, c, bounds=bounds, extra_loss=term(score_fn or surrogate.network, 0), seed=seed,
                              epochs=first, progress=tally.part(0), **train_options)
        span = np.maximum(np.asarray(high, np.float64) - np.asarray(low, np.float64), 1e-12)
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 17]))
        rounds_report = []
        seen_c, seen_s = [c], [s]
        done = first
        # the later epochs' data: the first epochs' split, standardised as the network does
        net = result.mapper.network
        xs, xv = torch.from_numpy(s[result.train_indices]), torch.from_numpy(s[result.val_indices])
        mean, std = net.coef_mean.numpy(), net.coef_std.numpy()
        ys = torch.from_numpy((c[result.train_indices] - mean) / std)
        yv = torch.from_numpy((c[result.val_indices] - mean) / std)
        for round_ in range(1, rounds + 1):
            if region is None:
                settings = rng.uniform(low, high, size=(int(round_settings), len(span))).astype(np.float32)
            else:
                settings = draw_settings(region, low, high, int(round_settings), rng)
            predicted = result.mapper.predict(settings)
            measured = np.asarray(rescore(predicted), np.float32)
            before = np.abs(surrogate.predict(predicted) - measured) / span
            rounds_report.append({"surrogate_error_at_outputs": float(before.mean()),
                                  "consistency_error": float((np.abs(measured - settings) / span).mean())})
            repeat = max(1, len(s) // (4 * len(predicted)))  # the new pairs weigh a quarter of the dataset
            seen_c += [predicted] * repeat
            seen_s += [measured] * repeat
            # the surrogate has these descriptors' shape (the selection's, cut to them, or the last
            # round's): the refit starts from it; a small network, so on one thread
            warm = same_shape(surrogate, c.shape[1], s.shape[1])
            with torch_threads(1):
                surrogate = fit_surrogate(np.concatenate(seen_c), np.concatenate(seen_s), descriptors, seed=seed + round_,
                                          start=surrogate if warm else None, **({"steps": REFIT_STEPS} if warm else {}))
            count = (epochs - first) // rounds + (1 if round_ <= (epochs - first) % rounds else 0)
            if count < 1:
                continue
            history = fit_network(net, xs, ys, xv, yv, epochs=count, batch_size=train_options.get("batch_size", 1500),
                           lr=train_options.get("lr", 1e-4), generator=torch.Generator().manual_seed(seed + round_),
                           progress=tally.part(done), extra_loss=term(surrogate.network, round_))
            result.history += [{**h, "epoch": h["epoch"] + done} for h in history]
            done += count
    if rounds:
        val_mse, base_mse = validation_errors(result.mapper, s, c, result.val_indices, c[result.train_indices].mean(0))
        result.val_mse, result.val_rmse = val_mse, float(np.sqrt(val_mse))
        result.settings["epochs"] = int(done)
    result.settings["consistency"] = {
        "weight": float(weight),
        "prior": float(prior),
        "box_batch": int(box_batch),
        "box": {"low": [float(v) for v in low], "high": [float(v) for v in high]},
        "settings_drawn": "box" if region is None else {"region_points": int(len(region)), "jitter": REGION_JITTER,
                                                         "box_share": BOX_SHARE},
        "score_model": "given" if given else "surrogate",
        "surrogate_holdout_error": dict(surrogate.holdout_error) if surrogate is not None else None,
        "rescoring_rounds": rounds_report,
        "round_settings": int(round_settings) if rounds else 0,
    }
    return result, surrogate


def score_model_for(selection: Any, words: Sequence[str], coefficients: np.ndarray, scores: np.ndarray, seed: int,
                    status: Status | None = None) -> Any:
    """The selection's score model restricted to ``words`` when it has them all (the
    controllable selection learnt one for every candidate), else a new one."""
    from semantify.selection.surrogate import fit_surrogate

    known = getattr(selection, "surrogate", None)
    if known is not None and all(w in known.descriptors for w in words):
        return known.restricted(words)
    if status is not None:
        status("learning how the scores follow the coefficients")
    return fit_surrogate(coefficients, scores, words, seed=seed)
