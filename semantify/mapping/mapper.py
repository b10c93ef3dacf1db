"""The mapper (descriptor scores -> coefficients) and its training; the bundle on disk is
:mod:`semantify.mapping.bundle`.

The mapper is the paper's MLP: ``K descriptors -> 800 -> 500 -> D coefficients`` with ReLU,
trained with an L2 loss and Adam (paper defaults: 50 epochs, batch 1500, lr 1e-4, 80/20 split).
Scores are standardised per descriptor before the first layer (mean and standard deviation
of the training scores, stored with the weights). Coefficients are standardised as well
(``standardize_outputs=True``, the default) so that the loss weighs every coefficient alike
whatever its units; the network's last layer undoes it, so the mapper outputs raw coefficients.

See ``docs/selection.md``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from semantify.errors import InputError
from semantify.limits import MAX_EPOCHS, MAX_TRAIN_BATCH, check_count, check_network, check_seed
from semantify.nets import forward_rows, mlp
from semantify.progress import Progress

if TYPE_CHECKING:  # pragma: no cover
    import torch

    from semantify.interfaces import MorphableModel



# --------------------------------------------------------------------------------------------
# The network
# --------------------------------------------------------------------------------------------
def build_network(
    num_descriptors: int,
    coefficient_dim: int,
    hidden: Sequence[int] = (800, 500),
    score_mean: np.ndarray | None = None,
    score_std: np.ndarray | None = None,
    coef_mean: np.ndarray | None = None,
    coef_std: np.ndarray | None = None,
    bounds: tuple[np.ndarray, np.ndarray] | None = None,
    output: str = "bounded",
):
    """A torch module ``(B, K) scores -> (B, D) coefficients`` with the normalisation built in.

    With ``bounds`` (the model's valid coefficients) the output never leaves them:
    ``output="bounded"`` squashes smoothly (``centre + half * tanh((c - centre) / half)``: the
    identity near the centre, flat at the bounds, so training still has gradients), and
    ``"clamp"`` cuts (for bundles trained before bounds existed). The bounds are not weights:
    they travel in ``mapper.json``.
    """
    import torch
    from torch import nn

    if output not in ("bounded", "clamp"):
        raise InputError(f"mapper output must be 'bounded' or 'clamp', not {output!r}")

    class MapperNet(nn.Module):
        """Standardise scores, MLP with ReLU, un-standardise coefficients, keep them in bounds."""

        def __init__(self):
            super().__init__()
            self.net = mlp(num_descriptors, hidden, coefficient_dim, nn.ReLU)

            def buf(value, n, fill):
                arr = np.full(n, fill, np.float32) if value is None else np.asarray(value, np.float32).reshape(n)
                return torch.from_numpy(arr.copy())

            self.register_buffer("score_mean", buf(score_mean, num_descriptors, 0.0))
            self.register_buffer("score_std", buf(score_std, num_descriptors, 1.0))
            self.register_buffer("coef_mean", buf(coef_mean, coefficient_dim, 0.0))
            self.register_buffer("coef_std", buf(coef_std, coefficient_dim, 1.0))
            self.output = output if bounds is not None else None
            if bounds is not None:
                low, high = (buf(b, coefficient_dim, 0.0) for b in bounds)
                if not bool(torch.all(high > low)):
                    raise InputError("coefficient bounds must have every high above its low")
                self.register_buffer("coef_low", low, persistent=False)
                self.register_buffer("coef_high", high, persistent=False)

        def forward_normalised(self, scores: torch.Tensor) -> torch.Tensor:
            """Standardised coefficients (what the loss sees)."""
            if self.output is None:
                return self.net((scores - self.score_mean) / self.score_std)
            return (self.forward(scores) - self.coef_mean) / self.coef_std

        def forward(self, scores: torch.Tensor) -> torch.Tensor:
            c = self.net((scores - self.score_mean) / self.score_std) * self.coef_std + self.coef_mean
            if self.output == "bounded":
                centre, half = (self.coef_high + self.coef_low) / 2, (self.coef_high - self.coef_low) / 2
                return centre + half * torch.tanh((c - centre) / half)
            if self.output == "clamp":
                return torch.maximum(torch.minimum(c, self.coef_high), self.coef_low)
            return c

    return MapperNet()


def safe_std(x: np.ndarray) -> np.ndarray:
    std = x.std(axis=0).astype(np.float32)
    return np.where(std > 1e-8, std, 1.0).astype(np.float32)


@dataclass
class Mapper:
    """A trained mapper: the torch module plus what it needs to be rebuilt."""

    network: Any  # MapperNet (torch.nn.Module)
    num_descriptors: int
    coefficient_dim: int
    hidden: tuple[int, ...] = (800, 500)
    standardize_outputs: bool = True
    bounds: tuple[np.ndarray, np.ndarray] | None = None

    def predict(self, scores: np.ndarray) -> np.ndarray:
        """``(B, K)`` scores -> ``(B, D)`` float32 coefficients (no gradients)."""
        import torch

        arr = np.asarray(scores, np.float32)
        if arr.ndim != 2 or arr.shape[1] != self.num_descriptors:
            raise InputError(f"the mapper takes (B, {self.num_descriptors}) scores, got shape {arr.shape}")
        with torch.no_grad():
            return forward_rows(self.network, torch.from_numpy(np.ascontiguousarray(arr))).numpy().astype(np.float32)

    def state_dict(self) -> dict[str, Any]:
        return {k: v.detach().cpu().contiguous() for k, v in self.network.state_dict().items()}

    def normalisation(self) -> dict[str, list[float]]:
        sd = self.network.state_dict()
        return {k: sd[k].tolist() for k in ("score_mean", "score_std", "coef_mean", "coef_std")}


@dataclass
class TrainResult:
    """What :func:`train_mapper` returns.

    ``history`` has one dict per epoch (``epoch``, ``train_loss``, ``val_loss``: mean squared
    error of standardised coefficients, as the loss). ``val_rmse``/``val_mse`` are in raw
    coefficient units on the validation split; ``baseline_val_*`` are the same errors for
    always predicting the training mean (the "mean shape").
    """

    mapper: Mapper
    history: list[dict[str, float]]
    train_indices: np.ndarray
    val_indices: np.ndarray
    val_mse: float
    val_rmse: float
    baseline_val_mse: float
    baseline_val_rmse: float
    settings: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """JSON-able summary for ``mapper.json``."""
        return {
            "settings": self.settings,
            "samples_train": int(len(self.train_indices)),
            "samples_val": int(len(self.val_indices)),
            "val_mse": self.val_mse,
            "val_rmse": self.val_rmse,
            "baseline_val_mse": self.baseline_val_mse,
            "baseline_val_rmse": self.baseline_val_rmse,
            "final_train_loss": self.history[-1]["train_loss"] if self.history else None,
            "final_val_loss": self.history[-1]["val_loss"] if self.history else None,
        }


def split_indices(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A seeded random split of ``range(n)`` into (train, val); val has ``round(n*fraction)`` rows."""
    if not 0.0 <= val_fraction < 1.0:
        raise InputError(f"val_fraction must be in [0, 1), got {val_fraction}")
    order = np.random.default_rng(np.random.SeedSequence([int(seed), 7])).permutation(n)
    n_val = int(round(n * val_fraction))
    if n - n_val < 1:
        raise InputError(f"{n} samples leave none for training; generate more samples")
    return np.sort(order[n_val:]), np.sort(order[:n_val])


def check_training_inputs(scores: np.ndarray, coefficients: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validate shapes and values; returns float32 arrays. Raises :class:`InputError` in one line."""
    s = np.asarray(scores, np.float32)
    c = np.asarray(coefficients, np.float32)
    if s.ndim != 2 or c.ndim != 2:
        raise InputError(f"scores must be (N, K) and coefficients (N, D), got shapes {s.shape} and {c.shape}")
    if s.shape[0] != c.shape[0]:
        raise InputError(f"{s.shape[0]} score rows for {c.shape[0]} coefficient rows; they must match")
    if s.shape[0] < 2:
        raise InputError(f"{s.shape[0]} samples are too few to train a mapper; generate more")
    if s.shape[1] < 1:
        raise InputError("no descriptors to train on; give at least one")
    for name, arr in (("scores", s), ("coefficients", c)):
        bad = ~np.isfinite(arr)
        if bad.any():
            rows = np.unique(np.nonzero(bad)[0])
            raise InputError(
                f"{name} contain {int(bad.sum())} NaN/inf values (first in sample row {int(rows[0])}); "
                "regenerate or drop those samples"
            )
    return s, c


def check_training_settings(epochs: int, batch_size: int, lr: float, seed: int = 0) -> None:
    """One-line :class:`InputError` for an epoch count, batch size, learning rate or seed that
    cannot train (or is beyond :mod:`semantify.limits`)."""
    check_count(epochs, "--epochs", 1, MAX_EPOCHS)
    check_count(batch_size, "--batch-size", 1, MAX_TRAIN_BATCH)
    check_seed(seed)
    if isinstance(lr, bool) or not isinstance(lr, (int, float)) or not 0 < lr < math.inf:
        raise InputError(f"--lr must be a positive finite number, not {lr} (the paper's is 1e-4)")


def train_mapper(
    scores: np.ndarray,
    coefficients: np.ndarray,
    *,
    hidden: Sequence[int] = (800, 500),
    epochs: int = 50,
    batch_size: int = 1500,
    lr: float = 1e-4,
    val_fraction: float = 0.2,
    seed: int = 0,
    standardize_outputs: bool = True,
    bounds: tuple[np.ndarray, np.ndarray] | None = None,
    extra_loss: Callable[[Any], Any] | None = None,
    progress: Progress | None = None,
) -> TrainResult:
    """Train the mapper on ``(N, K)`` scores and ``(N, D)`` coefficients (seeded, CPU).

    ``bounds``: the model's coefficient bounds, which the output never leaves (see
    :func:`build_network`). ``extra_loss(net)`` is added to every batch's loss (the consistency
    loss of :mod:`semantify.mapping.consistency`). ``progress(epoch, epochs, train_loss=...,
    val_loss=...)`` is called after each epoch (:mod:`semantify.progress`).
    """
    import torch

    s, c = check_training_inputs(scores, coefficients)
    check_training_settings(epochs, batch_size, lr, seed)
    hidden = check_network(s.shape[1], hidden, c.shape[1])  # before a weight is allocated
    train_idx, val_idx = split_indices(len(s), val_fraction, seed)
    s_tr, c_tr = s[train_idx], c[train_idx]
    coef_mean = c_tr.mean(0) if standardize_outputs else np.zeros(c.shape[1], np.float32)
    coef_std = safe_std(c_tr) if standardize_outputs else np.ones(c.shape[1], np.float32)

    torch.manual_seed(int(seed))
    gen = torch.Generator().manual_seed(int(seed))
    net = build_network(s.shape[1], c.shape[1], hidden, s_tr.mean(0), safe_std(s_tr), coef_mean, coef_std, bounds)
    xs, ys = torch.from_numpy(s_tr), torch.from_numpy((c_tr - coef_mean) / coef_std)
    xv = torch.from_numpy(s[val_idx])
    yv = torch.from_numpy((c[val_idx] - coef_mean) / coef_std)
    history = fit_network(net, xs, ys, xv, yv, epochs=epochs, batch_size=batch_size, lr=lr, generator=gen, progress=progress,
                   extra_loss=extra_loss)
    mapper = Mapper(net, s.shape[1], c.shape[1], tuple(int(h) for h in hidden), standardize_outputs, bounds)
    val_mse, base_mse = validation_errors(mapper, s, c, val_idx, c_tr.mean(0))
    settings = {
        "hidden": list(mapper.hidden),
        "epochs": int(epochs),
        "batch_size": int(batch_size),
        "lr": float(lr),
        "val_fraction": float(val_fraction),
        "seed": int(seed),
        "standardize_outputs": bool(standardize_outputs),
        "bounded": bounds is not None,
        "loss": "mse" if extra_loss is None else "mse + consistency",
        "optimizer": "adam",
    }
    return TrainResult(
        mapper, history, train_idx, val_idx, val_mse, math.sqrt(val_mse), base_mse, math.sqrt(base_mse), settings
    )


def fit_network(net, xs, ys, xv, yv, *, epochs, batch_size, lr, generator, progress, extra_loss=None) -> list[dict[str, float]]:
    """Adam on the standardised coefficients' MSE (+ ``extra_loss(net)``); one history record per epoch."""
    import torch

    # foreach: one call per Adam operation over all the tensors instead of one per tensor (the
    # same arithmetic, so the same bits; a fifth less time per step on a CPU's small networks)
    opt = torch.optim.Adam(net.parameters(), lr=float(lr), foreach=True)
    history: list[dict[str, float]] = []
    for epoch in range(1, epochs + 1):
        net.train()
        order = torch.randperm(len(xs), generator=generator)
        total = 0.0
        for start in range(0, len(xs), batch_size):
            batch = order[start : start + batch_size]
            loss = torch.mean((net.forward_normalised(xs[batch]) - ys[batch]) ** 2)
            if extra_loss is not None:
                loss = loss + extra_loss(net)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(batch)
        net.eval()
        with torch.no_grad():
            val_loss = float(torch.mean((forward_rows(net.forward_normalised, xv) - yv) ** 2)) if len(xv) else math.nan
        record = {"epoch": epoch, "train_loss": total / len(xs), "val_loss": val_loss}
        if not math.isfinite(record["train_loss"]) or not all(bool(p.isfinite().all()) for p in net.parameters()):
            raise InputError(
                f"training diverged at epoch {epoch} (loss {record['train_loss']:.3g}); lower --lr "
                f"(it was {lr:g}; the paper's is 1e-4) and train again"
            )
        history.append(record)
        if progress is not None:
            progress(epoch, epochs, train_loss=record["train_loss"], val_loss=record["val_loss"])
    return history


def validation_errors(mapper: Mapper, s: np.ndarray, c: np.ndarray, val_idx: np.ndarray, train_mean: np.ndarray):
    """Validation MSE in raw coefficient units, of the mapper and of the training mean."""
    if not len(val_idx):
        return math.nan, math.nan
    err = mapper.predict(s[val_idx]) - c[val_idx]
    base = train_mean - c[val_idx]
    return float(np.mean(err**2)), float(np.mean(base**2))


# --------------------------------------------------------------------------------------------
# Errors on the mesh
# --------------------------------------------------------------------------------------------
def vertex_error_mm(
    model: MorphableModel,
    space: str,
    predicted: np.ndarray,
    target: np.ndarray,
    batch_size: int = 256,
) -> float:
    """Mean per-vertex distance in millimetres between the meshes of two ``(B, D)`` coefficient sets.

    Other spaces stay neutral. Vertices are in metres, so the distance is multiplied by 1000.
    """
    p, t = np.asarray(predicted, np.float32), np.asarray(target, np.float32)
    if p.shape != t.shape or p.ndim != 2:
        raise InputError(f"predicted {p.shape} and target {t.shape} must be the same (B, D) shape")
    return vertex_errors_mm(model, space, t, [p], batch_size)[0]


def vertex_errors_mm(
    model: MorphableModel,
    space: str,
    target: np.ndarray,
    predictions: Sequence[np.ndarray],
    batch_size: int = 256,
) -> list[float]:
    """:func:`vertex_error_mm` of each of ``predictions`` against one ``(B, D)`` ``target``, whose
    meshes are made once. A prediction is ``(B, D)``, or ``(D,)``: one shape for every sample (a
    baseline such as the mean shape), whose mesh is made once."""
    import torch

    t = np.asarray(target, np.float32)
    preds = [np.asarray(p, np.float32) for p in predictions]
    for p in preds:
        if p.shape != t.shape and p.shape != t.shape[1:]:
            raise InputError(f"a prediction {p.shape} must be the target's (B, D) shape {t.shape} or one (D,) shape")
    if t.ndim != 2:
        raise InputError(f"the target must be (B, D) coefficients, got shape {t.shape}")
    if len(t) == 0:
        return [math.nan] * len(preds)
    totals = [0.0] * len(preds)
    count = 0
    with torch.no_grad():
        single = {k: model.vertices(**{space: p[None]}) for k, p in enumerate(preds) if p.ndim == 1}
        for i in range(0, len(t), batch_size):
            vt = model.vertices(**{space: t[i : i + batch_size]})
            for k, p in enumerate(preds):
                vp = single[k] if k in single else model.vertices(**{space: p[i : i + batch_size]})
                totals[k] += float(torch.linalg.norm(vp - vt, dim=-1).sum())  # (b, V) distances
            count += vt.shape[0] * vt.shape[1]
    return [1000.0 * total / count for total in totals]
