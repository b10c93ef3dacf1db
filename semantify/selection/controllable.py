"""Which descriptors can the model move independently? (the controllable selection)

On a real model the candidates often all correlate (on Anny every measure follows body size),
and the paper's greedy filter, which only looks at correlation, then keeps descriptors that
cannot be moved one at a time: asking for a smaller volume at the same girths asks for a body
that does not exist, and the slider cannot be honest.

**Independent reach.** For a set of descriptors and one member ``k``: holding the others at
their defaults, how much of ``k``'s slider range can the model reach with coefficients inside
its bounds? Answered on the :mod:`surrogate <semantify.selection.surrogate>` (coefficients -> scores):
for each end of the range, Adam on the coefficients (kept in bounds by a sigmoid) minimises
the distance of ``k``'s score to that end plus a heavy penalty on the others' distance to
their defaults, from several starts; the reach is the share of the range between the two
ends reached with the others within ``tolerance`` (3% of their ranges). 1 means the slider
can sweep its whole range alone.

**Selection** (:func:`select_controllable`). Candidates are those the paper's filters leave
eligible (not flat, not a synonym or antonym of a pick) and whose score the surrogate predicts
within ``max_noise`` of the range (a score that jumps between neighbouring shapes, like a
girth whose cut switches between one leg and two, cannot move smoothly). Greedily, the
candidate that keeps the worst independent reach of the set highest joins it, as long as that
reach stays at least ``min_reach`` (ties: the paper's rank). The report says, for every
descriptor, its reach in the final set or why it was left out.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from semantify.progress import Status

#: the worst independent reach (share of its data range) a selected descriptor may have
MIN_REACH = 0.7
#: the others may drift this much (share of their ranges) while one is swept
TOLERANCE = 0.03
#: candidates the surrogate cannot predict within this share of their range are left out
MAX_NOISE = 0.02
#: the controllable selection tries at most this many steady candidates (the best-ranked by the
#: paper's order), and starts from the best pair among the first MAX_PAIRED of them
MAX_TRIED = 48
MAX_PAIRED = 16


def independent_reach(
    score_fn: Callable[[Any], Any],
    sets: Sequence[Sequence[int]],
    base: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    bounds: tuple[np.ndarray, np.ndarray],
    *,
    starts: int = 12,
    steps: int = 500,
    lr: float = 0.1,
    penalty: float = 30.0,
    tolerance: float = TOLERANCE,
    seed: int = 0,
    restrict: Callable[[list[int]], Callable[[Any], Any]] | None = None,
) -> list[np.ndarray]:
    """For each set (indices into the score columns) the ends of the range each member reaches
    with the others held: ``(len(set), 2)`` shares of its slider range, in [0, 1].

    :param restrict: ``columns -> score_fn`` giving only those columns' scores; the search then
        computes only the columns the sets hold (among 1,500 candidates, a few dozen)

    :param score_fn: torch ``(B, D) coefficients -> (B, M) scores`` (differentiable)
    :param base: ``(M,)`` the values the other members are held at (the defaults)
    :param low, high: ``(M,)`` slider ranges
    :param bounds: the model's coefficient bounds ``(D,)``, ``(D,)``
    """
    import torch

    union = sorted({int(k) for members in sets for k in members})
    if restrict is not None and len(union) < len(np.asarray(base)):
        where = {k: i for i, k in enumerate(union)}
        return independent_reach(restrict(union), [[where[int(k)] for k in members] for members in sets],
                                 np.asarray(base)[union], np.asarray(low)[union], np.asarray(high)[union], bounds,
                                 starts=starts, steps=steps, lr=lr, penalty=penalty, tolerance=tolerance, seed=seed)
    base_t = torch.as_tensor(np.asarray(base, np.float32))
    lo_t = torch.as_tensor(np.asarray(low, np.float32))
    span = torch.clamp(torch.as_tensor(np.asarray(high, np.float32)) - lo_t, min=1e-12)
    blo = torch.as_tensor(np.asarray(bounds[0], np.float32))
    bhi = torch.as_tensor(np.asarray(bounds[1], np.float32))
    m = base_t.shape[0]
    # one problem per (set, member, end); each runs from `starts` starting points
    member, target, mask, owner = [], [], [], []
    for s_i, members in enumerate(sets):
        for k in members:
            for end in (0.0, 1.0):
                row = torch.zeros(m)
                row[[j for j in members if j != k]] = 1.0
                member.append(k)
                target.append(float(low[k] + end * (high[k] - low[k])))
                mask.append(row)
                owner.append(s_i)
    if not member:
        return [np.zeros(0) for _ in sets]
    p = len(member)
    member_t = torch.as_tensor(member).repeat_interleave(starts)
    target_t = torch.as_tensor(target, dtype=torch.float32).repeat_interleave(starts)
    mask_t = torch.stack(mask).repeat_interleave(starts, 0)
    # every set starts from the same draws (its members in order), so a set's reach does not
    # depend on the other sets computed with it: the selection (trying many sets at once) and
    # the slider ranges (the chosen set alone) give the chosen set the same figures
    draws = []
    for members in sets:
        gen = torch.Generator().manual_seed(int(seed))
        draws.append(torch.randn(len(members) * 2 * starts, blo.shape[0], generator=gen))
    z = (torch.cat(draws) * 1.5).requires_grad_(True)
    opt = torch.optim.Adam([z], lr=lr)
    rows = torch.arange(p * starts)
    for _ in range(int(steps)):
        c = blo + (bhi - blo) * torch.sigmoid(z)
        g = score_fn(c)
        own = ((g[rows, member_t] - target_t) / span[member_t]) ** 2
        drift = (((g - base_t) / span) ** 2 * mask_t).sum(1)
        loss = (own + penalty * drift).sum()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    with torch.no_grad():
        g = score_fn(blo + (bhi - blo) * torch.sigmoid(z))
        drift = ((g - base_t).abs() / span * mask_t).amax(1)
        reached = ((g[rows, member_t] - lo_t[member_t]) / span[member_t]).clamp(0, 1)
        ok = drift <= tolerance
        reached = reached.view(p, starts)
        ok = ok.view(p, starts)
        low_end = torch.where(ok, reached, torch.full_like(reached, np.inf)).amin(1)  # end 0: lowest reached
        high_end = torch.where(ok, reached, torch.full_like(reached, -np.inf)).amax(1)
    out: list[list[tuple[float, float]]] = [[] for _ in sets]
    for i in range(0, p, 2):  # (end 0, end 1) pairs of one member
        lo_reach, hi_reach = float(low_end[i]), float(high_end[i + 1])
        base_k = float(((base_t[member[i]] - lo_t[member[i]]) / span[member[i]]).clamp(0, 1))
        lo_reach = min(lo_reach, base_k) if np.isfinite(lo_reach) else base_k
        hi_reach = max(hi_reach, base_k) if np.isfinite(hi_reach) else base_k
        out[owner[i]].append((lo_reach, hi_reach))
    return [np.asarray(v, np.float64).reshape(-1, 2) for v in out]


def reach_share(ends: np.ndarray) -> np.ndarray:
    """``(n, 2)`` reached ends (shares of the ranges) -> ``(n,)`` share of each range reached."""
    return np.maximum(ends[:, 1] - ends[:, 0], 0.0)


def select_controllable(
    names: Sequence[str],
    eligible: Sequence[int],
    rank: Sequence[int],
    score_fn: Callable[[Any], Any],
    noise: np.ndarray,
    base: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    bounds: tuple[np.ndarray, np.ndarray],
    *,
    forced: Sequence[int] = (),
    count: int | None = None,
    min_reach: float = MIN_REACH,
    max_noise: float = MAX_NOISE,
    max_count: int | None = None,
    seed: int = 0,
    progress: Status | None = None,
    restrict: Callable[[list[int]], Callable[[Any], Any]] | None = None,
) -> tuple[list[int], dict[int, str], dict[int, float]]:
    """Greedy controllable selection (see the module docstring).

    :param eligible: candidate indices the paper's filters left
    :param rank: every index in the paper's order (highest rank value first), for ties
    :param noise: ``(M,)`` the surrogate's hold-out error per candidate (share of its range)
    :param count: stop at this many (``--num-descriptors``), even below ``min_reach``
    :param max_count: never more than this (the number of coefficients)
    :param restrict: passed to :func:`independent_reach` (the score model cut to some columns)
    :returns: the picks (in pick order), ``{index: reason}`` for those left out, and each
        pick's reach in the final set
    """
    order = {i: r for r, i in enumerate(rank)}
    reasons: dict[int, str] = {}
    candidates = [i for i in eligible if i not in forced]
    # noisy scorers (CLIP) miss every descriptor by more: the limit is relative to the steadiest
    steadiest = min((float(noise[i]) for i in candidates), default=0.0)
    limit_noise = max(max_noise, 1.5 * steadiest)
    pool = [i for i in candidates if noise[i] <= limit_noise]
    unsteady = sorted((i for i in candidates if noise[i] > limit_noise), key=lambda i: noise[i])
    picked = list(forced)
    reach_of: dict[int, float] = {i: 1.0 for i in picked}
    limit = max_count if max_count is not None else len(names)
    if count is not None:
        limit = min(limit, count)
    # a requested count is met with the steadiest of the unsteady ones, if it must be
    wanted = (limit if count is not None else 1) - len(picked)
    while unsteady and len(pool) < wanted:
        pool.append(unsteady.pop(0))
    # the reach search costs per candidate tried: only the best-ranked steady ones are tried
    pool.sort(key=lambda i: order.get(i, 0))
    for i in pool[MAX_TRIED:]:
        reasons[i] = f"not tried: the controllable selection tries the {MAX_TRIED} best-ranked steady candidates"
    pool = pool[:MAX_TRIED]
    for i in unsteady:
        reasons[i] = (f"unsteady: its score jumps between similar shapes (the score model misses it by "
                      f"{noise[i]:.1%} of its range, more than {limit_noise:.1%})")
    if not picked and len(pool) >= 2 and limit >= 2:
        # every descriptor alone reaches its whole range: start from the best pair instead
        # (among the MAX_PAIRED best-ranked: the pairs grow with the square of the pool)
        paired = pool[:MAX_PAIRED]
        pairs = [[a, b] for i, a in enumerate(paired) for b in paired[i + 1:]]
        if progress is not None:
            progress(f"controllable selection: trying {len(pairs)} pairs")
        reaches = [reach_share(e) for e in independent_reach(score_fn, pairs, base, low, high, bounds, seed=seed,
                                                             restrict=restrict)]
        best = max(range(len(pairs)), key=lambda t: (round(float(reaches[t].min()), 2),
                                                     -min(order.get(j, 0) for j in pairs[t])))
        if float(reaches[best].min()) >= min_reach or count is not None:
            picked = list(pairs[best])
            pool = [c for c in pool if c not in picked]
            reach_of = dict(zip(picked, (float(v) for v in reaches[best]), strict=True))
        else:  # no two can be moved independently: keep the paper's first
            first = min(pool, key=lambda j: order.get(j, 0))
            picked, pool = [first], [c for c in pool if c != first]
    while pool and len(picked) < limit:
        if progress is not None:
            progress(f"controllable selection: trying {len(pool)} candidates with {len(picked)} picked")
        trials = [picked + [c] for c in pool]
        reaches = [reach_share(e) for e in independent_reach(score_fn, trials, base, low, high, bounds, seed=seed,
                                                             restrict=restrict)]
        worst = [float(r.min()) for r in reaches]
        best = max(range(len(pool)), key=lambda t: (round(worst[t], 2), -order.get(pool[t], 0)))
        if worst[best] < min_reach and (count is None or len(picked) >= count):
            for t, c in enumerate(pool):
                weakest = trials[t][int(np.argmin(reaches[t]))]
                reasons[c] = (f"not independent of {', '.join(names[j] for j in picked)}: with it, "
                              f"{names[weakest]} reaches only {worst[t]:.0%} of its range with the others held "
                              f"(needs {min_reach:.0%})")
            pool = []
            break
        chosen = pool.pop(best)
        picked.append(chosen)
        reach_of = dict(zip(trials[best], (float(v) for v in reaches[best]), strict=True))
    for c in pool:  # left when the count was met
        reasons[c] = f"not needed: {limit} descriptors picked"
    return picked, reasons, reach_of


def slider_ranges(
    score_fn: Callable[[Any], Any],
    scores: np.ndarray,
    bounds: tuple[np.ndarray, np.ndarray],
    percentiles: tuple[float, float] = (1.0, 99.0),
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Honest slider ranges: the data's percentiles of each score, cut to the part each slider
    reaches with the others at their defaults (the medians). ``score_fn`` gives the ``K``
    scores of ``(N, K)`` ``scores``' columns. Returns ``(low, high, reach)``, reach being each
    range's share of its data range."""
    s = np.asarray(scores, np.float64)
    lo, hi = np.percentile(s, percentiles[0], axis=0), np.percentile(s, percentiles[1], axis=0)
    base = np.median(s, axis=0)
    k = s.shape[1]
    if k < 2:
        return lo, hi, np.ones(k)
    ends = independent_reach(score_fn, [list(range(k))], base, lo, hi, bounds, seed=seed)[0]
    span = hi - lo
    return lo + ends[:, 0] * span, lo + ends[:, 1] * span, reach_share(ends)


def apply_to_selection(
    result: Any,
    scores: np.ndarray,
    coefficients: np.ndarray,
    bounds: tuple[np.ndarray, np.ndarray],
    *,
    num_descriptors: int | None = None,
    include: Sequence[str] = (),
    min_reach: float = MIN_REACH,
    max_noise: float = MAX_NOISE,
    seed: int = 0,
    progress: Status | None = None,
) -> Any:
    """Turn the paper's :class:`~semantify.selection.select.SelectionResult` (same candidates and
    ``(N, M)`` scores) into the controllable selection: same filters for flat descriptors, no
    votes and synonyms/antonyms, then :func:`select_controllable`. The report keeps what the
    paper would have picked (``paper_selected``) and says why each descriptor was kept or left
    out; ``result.surrogate`` is the score model of every candidate (for training)."""
    from semantify.nets import torch_threads
    from semantify.selection.surrogate import fit_surrogate

    names = list(result.candidates)
    report = result.report
    s = np.asarray(scores, np.float64)
    if progress is not None:
        progress("learning how the scores follow the coefficients")
    with torch_threads(1):  # small networks, small batches: one thread is fastest (and on a busy machine, by far)
        surrogate = fit_surrogate(coefficients, s, names, seed=seed)
    noise = np.array([surrogate.holdout_error.get(n, 0.0) for n in names])
    cand = report["candidates"]
    forced = [names.index(w) for w in dict.fromkeys(include)]
    eligible = [i for i, c in enumerate(cand) if c["stage"] not in ("variance", "votes")] + \
        [i for i in forced if cand[i]["stage"] in ("variance", "votes")]
    rank = sorted(range(len(names)), key=lambda i: (-cand[i]["rank_value"], i))
    related = {frozenset(p) for kind in ("synonyms", "antonyms") for p in report["relations"][kind]}
    lo, hi = np.percentile(s, 1.0, axis=0), np.percentile(s, 99.0, axis=0)
    base = np.median(s, axis=0)
    dim = int(np.asarray(coefficients).shape[1])
    with torch_threads(1):
        picked, reasons, reach = select_controllable(
            names, [i for i in eligible if not any(frozenset((names[i], names[f])) in related for f in forced)],
            rank, surrogate.network, noise, base, lo, hi, bounds, forced=forced, count=num_descriptors,
            min_reach=min_reach, max_noise=max_noise, max_count=max(dim, len(forced)), seed=seed, progress=progress,
            restrict=surrogate.columns,
        )
    # a synonym/antonym of a pick would be a second slider for one word: say so rather than reach
    for i in list(reasons):
        partner = next((names[p] for p in picked if frozenset((names[i], names[p])) in related), None)
        if partner is not None:
            reasons[i] = f"synonym or antonym of {partner}"
    paper_selected = list(result.selected)
    for i, c in enumerate(cand):
        c["paper_kept"], c["paper_reason"] = c["kept"], c["reason"]
        c["noise"] = float(noise[i])
        c["kept"] = i in picked
        if i in forced:
            c["stage"], c["reason"] = "include", "forced in with --include"
        elif i in picked:
            c["stage"] = "controllable"
            c["reason"] = (f"kept: reaches {reach.get(i, 1.0):.0%} of its range with the others held; "
                           f"score model error {noise[i]:.1%} of its range")
        elif c["stage"] in ("variance", "votes") or i not in reasons:
            c["reason"] = c["reason"] or "left out"
        else:
            c["stage"], c["reason"] = "controllable", reasons[i]
    report["method"] = "controllable"
    report["paper_selected"] = paper_selected
    report["selected"] = [names[i] for i in picked]
    report["controllable"] = {
        "min_reach": min_reach, "max_noise": max_noise, "tolerance": TOLERANCE,
        "reach": {names[i]: float(reach.get(i, 1.0)) for i in picked},
        "score_model_error": {n: float(noise[i]) for i, n in enumerate(names)},
        "rule": "greedy: the candidate that keeps the worst independent reach of the set highest, while it "
                "stays at least min_reach; candidates whose score the score model misses by more than "
                "max_noise of its range are left out as unsteady",
    }
    result.selected = [names[i] for i in picked]
    result.surrogate = surrogate
    return result
