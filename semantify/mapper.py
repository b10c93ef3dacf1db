"""The mapper (descriptor scores -> coefficients), its training, and the bundle on disk.

The mapper is the paper's MLP: ``K descriptors -> 800 -> 500 -> D coefficients`` with ReLU,
trained with an L2 loss and Adam (paper defaults: 50 epochs, batch 1500, lr 1e-4, 80/20 split).
Scores are standardised per descriptor before the first layer (mean and standard deviation
of the training scores, stored with the weights). Coefficients are standardised as well
(``standardize_outputs=True``, the default) so that the loss weighs every coefficient alike
whatever its units; the network's last layer undoes it, so the mapper outputs raw coefficients.

A **bundle** is a folder::

    mapper.safetensors   weights + normalisation tensors (no pickle)
    mapper.json          format, descriptors, normalisation, slider ranges, defaults, model and
                         scorer references, space, templates, training summary, versions
    selection.json       why each descriptor was kept or dropped (when selection ran)
    *.png                plots (correlation heatmap, clusters), when given

:func:`load_bundle` rebuilds everything without the dataset. See ``docs/selection.md``.
"""

from __future__ import annotations

import json
import math
import shutil
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from semantify.atomic import atomic_dir, replace_dir  # noqa: F401 - replace_dir: re-exported, it lived here
from semantify.errors import BundleError, InputError

if TYPE_CHECKING:  # pragma: no cover
    import torch

    from semantify.interfaces import MorphableModel, Scorer

FORMAT = "semantify-bundle"
FORMAT_VERSION = 1
WEIGHTS_FILE = "mapper.safetensors"
META_FILE = "mapper.json"
SELECTION_FILE = "selection.json"
#: slider ranges are these percentiles of the dataset's scores; the default is the median
RANGE_PERCENTILES = (1.0, 99.0)

Progress = Callable[[int, int, dict[str, float]], None]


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
):
    """A torch module ``(B, K) scores -> (B, D) coefficients`` with the normalisation built in."""
    import torch
    from torch import nn

    class MapperNet(nn.Module):
        """Standardise scores, MLP with ReLU, un-standardise coefficients."""

        def __init__(self):
            super().__init__()
            layers: list[nn.Module] = []
            width = num_descriptors
            for h in hidden:
                layers += [nn.Linear(width, int(h)), nn.ReLU()]
                width = int(h)
            layers.append(nn.Linear(width, coefficient_dim))
            self.net = nn.Sequential(*layers)

            def buf(value, n, fill):
                arr = np.full(n, fill, np.float32) if value is None else np.asarray(value, np.float32).reshape(n)
                return torch.from_numpy(arr.copy())

            self.register_buffer("score_mean", buf(score_mean, num_descriptors, 0.0))
            self.register_buffer("score_std", buf(score_std, num_descriptors, 1.0))
            self.register_buffer("coef_mean", buf(coef_mean, coefficient_dim, 0.0))
            self.register_buffer("coef_std", buf(coef_std, coefficient_dim, 1.0))

        def forward_normalised(self, scores: torch.Tensor) -> torch.Tensor:
            """Standardised coefficients (what the loss sees)."""
            return self.net((scores - self.score_mean) / self.score_std)

        def forward(self, scores: torch.Tensor) -> torch.Tensor:
            return self.forward_normalised(scores) * self.coef_std + self.coef_mean

    return MapperNet()


def _safe_std(x: np.ndarray) -> np.ndarray:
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

    def predict(self, scores: np.ndarray) -> np.ndarray:
        """``(B, K)`` scores -> ``(B, D)`` float32 coefficients (no gradients)."""
        import torch

        arr = np.asarray(scores, np.float32)
        if arr.ndim != 2 or arr.shape[1] != self.num_descriptors:
            raise InputError(f"the mapper takes (B, {self.num_descriptors}) scores, got shape {arr.shape}")
        with torch.no_grad():
            return self.network(torch.from_numpy(np.ascontiguousarray(arr))).numpy().astype(np.float32)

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
    progress: Progress | None = None,
) -> TrainResult:
    """Train the mapper on ``(N, K)`` scores and ``(N, D)`` coefficients (seeded, CPU).

    ``progress(epoch, epochs, {"train_loss":..., "val_loss":...})`` is called after each epoch.
    """
    import torch

    s, c = check_training_inputs(scores, coefficients)
    if epochs < 1 or batch_size < 1 or not lr > 0:
        raise InputError(f"epochs, batch size and lr must be positive (got {epochs}, {batch_size}, {lr})")
    train_idx, val_idx = split_indices(len(s), val_fraction, seed)
    s_tr, c_tr = s[train_idx], c[train_idx]
    coef_mean = c_tr.mean(0) if standardize_outputs else np.zeros(c.shape[1], np.float32)
    coef_std = _safe_std(c_tr) if standardize_outputs else np.ones(c.shape[1], np.float32)

    torch.manual_seed(int(seed))
    gen = torch.Generator().manual_seed(int(seed))
    net = build_network(s.shape[1], c.shape[1], hidden, s_tr.mean(0), _safe_std(s_tr), coef_mean, coef_std)
    opt = torch.optim.Adam(net.parameters(), lr=float(lr))
    xs, ys = torch.from_numpy(s_tr), torch.from_numpy((c_tr - coef_mean) / coef_std)
    xv = torch.from_numpy(s[val_idx])
    yv = torch.from_numpy((c[val_idx] - coef_mean) / coef_std)
    history: list[dict[str, float]] = []
    for epoch in range(1, epochs + 1):
        net.train()
        order = torch.randperm(len(xs), generator=gen)
        total = 0.0
        for start in range(0, len(xs), batch_size):
            batch = order[start : start + batch_size]
            loss = torch.mean((net.forward_normalised(xs[batch]) - ys[batch]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(batch)
        net.eval()
        with torch.no_grad():
            val_loss = float(torch.mean((net.forward_normalised(xv) - yv) ** 2)) if len(xv) else math.nan
        record = {"epoch": epoch, "train_loss": total / len(xs), "val_loss": val_loss}
        history.append(record)
        if progress is not None:
            progress(epoch, epochs, record)
    mapper = Mapper(net, s.shape[1], c.shape[1], tuple(int(h) for h in hidden), standardize_outputs)
    if len(val_idx):
        err = mapper.predict(s[val_idx]) - c[val_idx]
        base = c_tr.mean(0) - c[val_idx]
        val_mse, base_mse = float(np.mean(err**2)), float(np.mean(base**2))
    else:
        val_mse = base_mse = math.nan
    settings = {
        "hidden": list(mapper.hidden),
        "epochs": int(epochs),
        "batch_size": int(batch_size),
        "lr": float(lr),
        "val_fraction": float(val_fraction),
        "seed": int(seed),
        "standardize_outputs": bool(standardize_outputs),
        "loss": "mse",
        "optimizer": "adam",
    }
    return TrainResult(
        mapper, history, train_idx, val_idx, val_mse, math.sqrt(val_mse), base_mse, math.sqrt(base_mse), settings
    )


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
    import torch

    p, t = np.asarray(predicted, np.float32), np.asarray(target, np.float32)
    if p.shape != t.shape or p.ndim != 2:
        raise InputError(f"predicted {p.shape} and target {t.shape} must be the same (B, D) shape")
    if len(p) == 0:
        return math.nan
    total, count = 0.0, 0
    with torch.no_grad():
        for i in range(0, len(p), batch_size):
            vp = model.vertices(**{space: p[i : i + batch_size]})
            vt = model.vertices(**{space: t[i : i + batch_size]})
            d = torch.linalg.norm(vp - vt, dim=-1)  # (b, V)
            total += float(d.sum())
            count += d.numel()
    return 1000.0 * total / count


# --------------------------------------------------------------------------------------------
# Bundles
# --------------------------------------------------------------------------------------------
def score_ranges(
    scores: np.ndarray, descriptors: Sequence[str], percentiles: tuple[float, float] = RANGE_PERCENTILES
) -> tuple[dict[str, tuple[float, float]], dict[str, float]]:
    """Slider ranges (percentiles of each descriptor's scores) and defaults (medians)."""
    s = np.asarray(scores, np.float64)
    lo = np.percentile(s, percentiles[0], axis=0)
    hi = np.percentile(s, percentiles[1], axis=0)
    med = np.median(s, axis=0)
    ranges = {d: (float(lo[i]), float(hi[i])) for i, d in enumerate(descriptors)}
    defaults = {d: float(med[i]) for i, d in enumerate(descriptors)}
    return ranges, defaults


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None  # JSON has no NaN
    if isinstance(obj, Path):
        return str(obj)
    return obj


def save_bundle(
    path: str | Path,
    *,
    mapper: Mapper | TrainResult,
    descriptors: Sequence[str],
    scores: np.ndarray,
    model_reference: Mapping[str, Any],
    space: str,
    scorer_reference: Mapping[str, Any] | None,
    templates: Sequence[str] = (),
    selection: Mapping[str, Any] | None = None,
    extra: Mapping[str, Any] | None = None,
    plots: Mapping[str, str | Path] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write a bundle folder atomically (a temporary folder beside it, then a rename).

    :param scores: the ``(N, K)`` dataset scores of ``descriptors``; they give the slider
        ranges (1st..99th percentile) and the defaults (medians)
    :param selection: the selection report (written as ``selection.json``)
    :param extra: more JSON-able facts for ``mapper.json`` (e.g. the training summary, errors)
    :param plots: ``{"file name.png": source path}`` copied into the bundle
    :param overwrite: replace an existing bundle; otherwise an existing folder raises BundleError
    """
    from safetensors.torch import save_file

    from semantify.version import __version__

    train = mapper if isinstance(mapper, TrainResult) else None
    m = train.mapper if train is not None else mapper
    descriptors = [str(d) for d in descriptors]
    if len(descriptors) != m.num_descriptors:
        raise InputError(f"{len(descriptors)} descriptor names for a mapper of {m.num_descriptors} inputs")
    if len(set(descriptors)) != len(descriptors):
        raise InputError("descriptor names in a bundle must be unique")
    s = np.asarray(scores, np.float32)
    if s.ndim != 2 or s.shape[1] != len(descriptors):
        raise InputError(f"scores must be (N, {len(descriptors)}), got shape {s.shape}")
    if not np.isfinite(s).all():
        raise InputError("scores contain NaN/inf values; regenerate or drop those samples")
    final = Path(path).expanduser()
    if final.exists() and not overwrite:
        raise BundleError(f"{str(final)!r} already exists; choose another folder or pass --overwrite to replace it")
    ranges, defaults = score_ranges(s, descriptors)
    meta: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "semantify_version": __version__,
        "descriptors": descriptors,
        "templates": list(templates),
        "space": str(space),
        "coefficient_dim": int(m.coefficient_dim),
        "hidden": list(m.hidden),
        "standardize_outputs": bool(m.standardize_outputs),
        "normalisation": m.normalisation(),
        "ranges": {d: list(r) for d, r in ranges.items()},
        "range_percentiles": list(RANGE_PERCENTILES),
        "defaults": defaults,
        "model": _jsonable(dict(model_reference)),
        "scorer": _jsonable(dict(scorer_reference)) if scorer_reference is not None else None,
        "weights_file": WEIGHTS_FILE,
    }
    if train is not None:
        meta["training"] = _jsonable(train.summary())
    if extra:
        meta.update(_jsonable(dict(extra)))
    with atomic_dir(final) as tmp:
        save_file(m.state_dict(), str(tmp / WEIGHTS_FILE), metadata={"format": FORMAT, "format_version": str(FORMAT_VERSION)})
        (tmp / META_FILE).write_text(json.dumps(meta, indent=2, allow_nan=False) + "\n", encoding="utf-8")
        if selection is not None:
            (tmp / SELECTION_FILE).write_text(json.dumps(_jsonable(dict(selection)), indent=2) + "\n", encoding="utf-8")
        for name, src in (plots or {}).items():
            shutil.copyfile(src, tmp / Path(name).name)
    return final


class Bundle:
    """A loaded bundle: the mapper plus what the apps need (descriptors, ranges, the model).

    ``bundle.predict({"tall": 0.3})`` gives ``(D,)`` coefficients of ``bundle.space``;
    ``bundle.vertices(...)`` gives the ``(V, 3)`` mesh.
    """

    def __init__(self, path: Path, meta: dict[str, Any], network: Any, model_path: str | Path | None = None):
        self.path = path
        self.meta = meta
        self.network = network
        self.model_path = model_path
        self.warnings: list[str] = []
        self.descriptors: list[str] = list(meta["descriptors"])
        self.ranges: dict[str, tuple[float, float]] = {d: (float(a), float(b)) for d, (a, b) in meta["ranges"].items()}
        self.defaults: dict[str, float] = {d: float(v) for d, v in meta["defaults"].items()}
        self.space: str = str(meta["space"])
        self.coefficient_dim: int = int(meta["coefficient_dim"])
        self.model_reference: dict[str, Any] = dict(meta["model"])
        self.scorer_reference: dict[str, Any] | None = meta.get("scorer")
        self.templates: tuple[str, ...] = tuple(meta.get("templates", ()))

    def __repr__(self) -> str:
        return f"Bundle({str(self.path)!r}, model={self.model_reference.get('name')!r}, descriptors={self.descriptors})"

    @cached_property
    def selection(self) -> dict[str, Any] | None:
        """The selection report, if the bundle has one."""
        p = self.path / SELECTION_FILE
        if not p.is_file():
            return None
        try:
            return json.loads(p.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise BundleError(f"{p}: the selection report is damaged ({exc})") from None

    @cached_property
    def capabilities(self) -> dict[str, Any]:
        """What the scorer and renderer of its dataset can do (``capabilities["scorer"]["needs_images"]``),
        as ``mapper.json`` records it, or inferred for a bundle written before it did."""
        from semantify.capabilities import of_bundle_meta

        return of_bundle_meta(self.meta)

    @property
    def reads_images(self) -> bool:
        """Whether its scores come from images, so photos and renders can be fitted."""
        return bool(self.capabilities["scorer"]["needs_images"])

    @cached_property
    def model(self) -> MorphableModel:
        """The model the bundle was trained for; warns when its files' hash differs."""
        from semantify.plugins import rebuild

        ref = self.model_reference
        options = dict(ref.get("options") or {})
        model = rebuild("model", ref, model_path=self.model_path)
        want, have = ref.get("file_hash"), model.file_hash
        if want and have and want != have:
            msg = (
                f"model {ref['name']!r} files differ from those the bundle {str(self.path)!r} was trained on "
                f"(file hash {have} here, {want} in the bundle); its sliders may not mean the same"
            )
            self.warnings.append(msg)
            warnings.warn(msg, stacklevel=2)
        if self.space not in model.spaces:
            raise BundleError(f"bundle {str(self.path)!r} drives space {self.space!r}, which model {ref['name']!r} lacks")
        if model.spaces[self.space].dim != self.coefficient_dim:
            raise BundleError(
                f"bundle {str(self.path)!r} predicts {self.coefficient_dim} {self.space} coefficients but the model "
                f"has {model.spaces[self.space].dim}; rebuild it with the bundle's options {options}"
            )
        return model

    def scorer(self, **overrides: Any) -> Scorer:
        """The scorer the bundle's scores came from, rebuilt (options can be overridden, e.g. device)."""
        from semantify.plugins import rebuild

        if not self.scorer_reference:
            raise BundleError(f"bundle {str(self.path)!r} records no scorer")
        return rebuild("scorer", self.scorer_reference, model=lambda: self.model, **overrides)

    def values_vector(self, values: Mapping[str, float] | None = None) -> np.ndarray:
        """``(K,)`` scores in the bundle's order; missing descriptors take their default."""
        values = dict(values or {})
        unknown = [k for k in values if k not in self.defaults]
        if unknown:
            raise InputError(f"bundle has no descriptor {unknown[0]!r}; its descriptors: {', '.join(self.descriptors)}")
        vec = np.array([float(values.get(d, self.defaults[d])) for d in self.descriptors], np.float32)
        if not np.isfinite(vec).all():
            raise InputError("descriptor values must be finite numbers")
        return vec

    def predict(self, values: Mapping[str, float] | None = None) -> np.ndarray:
        """``(D,)`` float32 coefficients for descriptor values (missing ones take their default)."""
        return self.predict_batch(self.values_vector(values)[None])[0]

    def predict_batch(self, scores: np.ndarray) -> np.ndarray:
        """``(B, K)`` scores (bundle's descriptor order) -> ``(B, D)`` float32 coefficients."""
        import torch

        arr = np.asarray(scores, np.float32)
        if arr.ndim != 2 or arr.shape[1] != len(self.descriptors):
            raise InputError(f"scores must be (B, {len(self.descriptors)}) in the order {self.descriptors}, got {arr.shape}")
        with torch.no_grad():
            return self.network(torch.from_numpy(np.ascontiguousarray(arr))).numpy().astype(np.float32)

    def predict_torch(self, scores: torch.Tensor) -> torch.Tensor:
        """Differentiable ``(B, K) -> (B, D)`` (for optimising descriptor values)."""
        return self.network(scores.to(self.network.score_mean.dtype))

    def vertices(self, values: Mapping[str, float] | None = None, pose: Any = None) -> np.ndarray:
        """``(V, 3)`` float32 vertices of the mesh for descriptor values; other spaces neutral."""
        return self.model.vertices_array(pose=pose, **{self.space: self.predict(values)[None]})[0]


def load_bundle(path: str | Path, model_path: str | Path | None = None) -> Bundle:
    """Open a bundle folder; :class:`BundleError` if it is missing, damaged or of a newer format."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    folder = Path(path).expanduser()
    meta_path = folder / META_FILE
    if not folder.is_dir():
        raise BundleError(f"no bundle at {str(folder)!r}; train one with `semantify train` or `semantify fit-model`")
    if not meta_path.is_file():
        raise BundleError(f"{str(folder)!r} is not a bundle (no {META_FILE}); point at a folder written by `semantify train`")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BundleError(f"{meta_path} is damaged ({exc}); retrain the bundle") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise BundleError(f"{meta_path} is not a semantify bundle description (format is not {FORMAT!r})")
    version = meta.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise BundleError(
            f"bundle {str(folder)!r} has format version {version}, newer than this semantify reads "
            f"({FORMAT_VERSION}); upgrade semantify"
        )
    try:
        descriptors = list(meta["descriptors"])
        dim = int(meta["coefficient_dim"])
        hidden = tuple(int(h) for h in meta.get("hidden", (800, 500)))
        for key in ("ranges", "defaults", "space", "model"):
            meta[key]  # noqa: B018 - presence check
    except (KeyError, TypeError, ValueError) as exc:
        raise BundleError(f"{meta_path} is missing or has a bad entry {exc}; retrain the bundle") from None
    weights = folder / meta.get("weights_file", WEIGHTS_FILE)
    if not weights.is_file():
        raise BundleError(f"bundle {str(folder)!r} has no {weights.name}; it is incomplete, retrain it")
    try:
        state = load_file(str(weights))
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise BundleError(f"{weights} is damaged ({exc}); retrain the bundle") from None
    network = build_network(len(descriptors), dim, hidden)
    try:
        network.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()
        raise BundleError(f"{weights} does not match {META_FILE} ({first[-1].strip() if first else exc}); retrain") from None
    network.eval()
    return Bundle(folder, meta, network, model_path)
