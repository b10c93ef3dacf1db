"""A differentiable stand-in for "build the mesh, then score it": coefficients -> scores.

The dataset holds, for every sample, its coefficients and its scores, so the scorer's response
to the model can be learnt directly: a small smooth MLP (SiLU) from the coefficients of one
space to the scores of any descriptors. It is what lets training and selection ask "what
would these coefficients score?" thousands of times a second, for any scorer (measurements,
CLIP), without building meshes or rendering: a real re-score costs milliseconds to seconds
per mesh on a CPU, the surrogate microseconds.

It is only trusted where the data lives: inside the model's coefficient bounds, which are the
sampler's support. Its hold-out error (per descriptor, in units of the slider range) is kept
with it and reported, and :func:`semantify.evaluation.fidelity.bundle_fidelity` always re-scores real
meshes, so nothing is judged by the surrogate alone.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from semantify.errors import InputError

HIDDEN = (64, 64)
#: rows the score model learns from at most: a seeded random subsample of a larger dataset
#: (full-batch Adam on a million rows would take hours; a smooth map needs far fewer)
MAX_ROWS = 20_000


def build_surrogate(coefficient_dim: int, num_scores: int, hidden: Sequence[int] = HIDDEN):
    """``(B, D) coefficients -> (B, M) scores``: standardise, SiLU MLP, un-standardise."""
    import torch
    from torch import nn

    from semantify.nets import mlp

    class SurrogateNet(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = mlp(coefficient_dim, hidden, num_scores, nn.SiLU)
            for name, n in (("c_mean", coefficient_dim), ("c_std", coefficient_dim), ("s_mean", num_scores),
                            ("s_std", num_scores)):
                self.register_buffer(name, torch.zeros(n) if "mean" in name else torch.ones(n))

        def forward(self, coefficients: torch.Tensor) -> torch.Tensor:
            z = self.net((coefficients - self.c_mean) / self.c_std)
            return z * self.s_std + self.s_mean

    return SurrogateNet()


@dataclass
class Surrogate:
    """A trained score model: ``predict`` (numpy) and ``network`` (torch, differentiable)."""

    network: Any
    descriptors: list[str]
    coefficient_dim: int
    hidden: tuple[int, ...] = HIDDEN
    #: hold-out mean absolute error per descriptor, in units of its 1..99th percentile range
    holdout_error: dict[str, float] = field(default_factory=dict)

    def predict(self, coefficients: np.ndarray) -> np.ndarray:
        import torch

        with torch.no_grad():
            x = torch.from_numpy(np.ascontiguousarray(np.asarray(coefficients, np.float32)))
            return self.network(x).numpy().astype(np.float64)

    def subset(self, names: Sequence[str]) -> list[int]:
        missing = [n for n in names if n not in self.descriptors]
        if missing:
            raise InputError(f"the score model has no descriptor {missing[0]!r}; it has {', '.join(self.descriptors)}")
        return [self.descriptors.index(n) for n in names]

    def columns(self, indices: Sequence[int]):
        """The torch network giving only the scores at ``indices``: its last layer cut to those
        rows, so a search over a few descriptors of thousands costs what a few do."""
        import copy

        import torch
        from torch import nn

        index = torch.as_tensor(list(indices), dtype=torch.long)
        net = copy.deepcopy(self.network)
        last = net.net[-1]
        cut = nn.Linear(last.in_features, len(index))
        with torch.no_grad():
            cut.weight.copy_(last.weight[index])
            cut.bias.copy_(last.bias[index])
        net.net[-1] = cut
        net.s_mean = net.s_mean[index].clone()
        net.s_std = net.s_std[index].clone()
        return net.eval()

    def restricted(self, names: Sequence[str]) -> Surrogate:
        """The same model giving only the scores of ``names`` (in that order): a surrogate of
        their shape (its last layer cut to their rows, :meth:`columns`), which a refit on those
        descriptors can start from."""
        return Surrogate(self.columns(self.subset(names)), [str(n) for n in names], self.coefficient_dim, self.hidden,
                         {n: self.holdout_error[n] for n in names if n in self.holdout_error})


def same_shape(surrogate: Surrogate | None, coefficient_dim: int, num_scores: int, hidden: Sequence[int] = HIDDEN) -> bool:
    """Whether ``surrogate`` is a network :func:`fit_surrogate` can start from for this shape."""
    return (surrogate is not None and hasattr(getattr(surrogate, "network", None), "net")
            and (surrogate.coefficient_dim, len(surrogate.descriptors), tuple(surrogate.hidden))
            == (int(coefficient_dim), int(num_scores), tuple(int(h) for h in hidden)))


def fit_surrogate(
    coefficients: np.ndarray,
    scores: np.ndarray,
    descriptors: Sequence[str],
    *,
    hidden: Sequence[int] = HIDDEN,
    steps: int = 800,
    lr: float = 3e-3,
    holdout: float = 0.1,
    seed: int = 0,
    start: Surrogate | None = None,
) -> Surrogate:
    """Fit the surrogate on ``(N, D)`` coefficients and ``(N, M)`` scores (full-batch Adam,
    seeded, cosine-decayed learning rate); ``holdout`` of the rows measure its error. Above
    ``MAX_ROWS`` samples it learns from a seeded random ``MAX_ROWS`` of them. ``start``: a
    surrogate of the same shape whose weights training starts from (a refit on data that grew a
    little needs a fraction of the steps)."""
    import torch

    c = np.asarray(coefficients, np.float32)
    s = np.asarray(scores, np.float32)
    if c.ndim != 2 or s.ndim != 2 or len(c) != len(s):
        raise InputError(f"coefficients (N, D) and scores (N, M) must have the same rows, got {c.shape} and {s.shape}")
    if len(c) < 10:
        raise InputError(f"{len(c)} samples are too few to learn how the scores follow the coefficients")
    order = np.random.default_rng(np.random.SeedSequence([int(seed), 11])).permutation(len(c))[:MAX_ROWS]
    n_hold = int(round(len(order) * holdout)) if len(order) >= 50 else 0
    hold, train = order[:n_hold], order[n_hold:]
    torch.manual_seed(int(seed))
    net = build_surrogate(c.shape[1], s.shape[1], hidden)
    if start is not None:
        if not same_shape(start, c.shape[1], s.shape[1], hidden):
            raise InputError("a surrogate starts only from one of the same shape")
        net.net.load_state_dict(start.network.net.state_dict())
    c_std = c[train].std(0)
    s_std = s[train].std(0)
    net.c_mean.copy_(torch.from_numpy(c[train].mean(0)))
    net.c_std.copy_(torch.from_numpy(np.where(c_std > 1e-8, c_std, 1.0).astype(np.float32)))
    net.s_mean.copy_(torch.from_numpy(s[train].mean(0)))
    net.s_std.copy_(torch.from_numpy(np.where(s_std > 1e-8, s_std, 1.0).astype(np.float32)))
    x = (torch.from_numpy(c[train]) - net.c_mean) / net.c_std  # the network's input, standardised once
    y = (torch.from_numpy(s[train]) - net.s_mean) / net.s_std
    # foreach: one call per Adam operation over all the layers (the same arithmetic and bits)
    opt = torch.optim.Adam(net.net.parameters(), lr=lr, foreach=True)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps, eta_min=lr * 0.02)
    for _ in range(int(steps)):
        loss = torch.mean((net.net(x) - y) ** 2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    net.eval()
    names = [str(d) for d in descriptors]
    result = Surrogate(net, names, c.shape[1], tuple(int(h) for h in hidden))
    if n_hold:
        span = np.percentile(s, 99, axis=0) - np.percentile(s, 1, axis=0)
        err = np.abs(result.predict(c[hold]) - s[hold]) / np.maximum(span, 1e-12)
        result.holdout_error = {d: float(err[:, i].mean()) for i, d in enumerate(names)}
    return result
