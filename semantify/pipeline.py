"""fit-model as a library: the candidate descriptors for a dataset, selection, training and
evaluation, and the bundle. No printing; the CLI (``semantify.commands.fit``) shows progress.
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from semantify.errors import BundleError, DescriptorSetError, InputError
from semantify.limits import (
    MAX_CANDIDATES,
    check_candidates,
    check_count,
    check_hidden,
    check_network,
    check_seed,
)
from semantify.progress import Progress, Status
from semantify.selection.clusters import DEFAULT_K_RANGE, parse_k_range
from semantify.selection.select import DEFAULT_THRESHOLD

if TYPE_CHECKING:  # pragma: no cover
    from semantify.data.dataset import Dataset
    from semantify.data.settings import GenerationSettings
    from semantify.interfaces import DescriptorSet
    from semantify.selection.select import SelectionResult

#: fit-model's training defaults: the paper's 50 epochs at batch 1500 and lr 1e-4 take only ~100
#: optimiser steps on a few thousand samples and underfit; these converge (see docs/selection.md)
FIT_EPOCHS, FIT_BATCH_SIZE, FIT_LR = 75, 256, 1e-3
PAPER_EPOCHS, PAPER_BATCH_SIZE, PAPER_LR = 50, 1500, 1e-4
#: validation samples whose meshes give the per-vertex error (evenly spread over the split)
EVAL_MESHES = 10_000
#: selection's defaults, for the library and for ``semantify select`` and ``fit-model`` alike
SELECTION_DEFAULTS: dict[str, Any] = {
    "threshold": DEFAULT_THRESHOLD,
    "k_range": f"{DEFAULT_K_RANGE[0]}..{DEFAULT_K_RANGE[1]}",
    "use_wordnet": True,
}
#: selection methods: descriptors the model can move independently (default), or the paper's
SELECTION_METHODS = ("controllable", "paper")
#: real samples' scores kept in a bundle for the sliders' random button
RANDOM_POOL = 256


# --------------------------------------------------------------------------------------------
# Library: descriptors for a dataset
# --------------------------------------------------------------------------------------------
def read_selection_report(path: Path) -> dict[str, Any] | None:
    """A checked ``selection.json`` (its ``selected`` words, ``templates``...), or None if
    ``path`` is not such a report (another JSON file, e.g. a descriptor list, is not one)."""
    from semantify.errors import SelectionError
    from semantify.io.schema import read_json, selection_report, validate

    if path.suffix.lower() != ".json" or not os.path.isfile(path):  # a long comma list is no file (no OSError)
        return None
    fix = "run `semantify select` again to rewrite it"
    data = read_json(path, SelectionError, fix, "selection report")
    if not isinstance(data, dict) or data.get("format") != "semantify-selection":
        return None
    return validate(data, selection_report(str(path), SelectionError), str(path), SelectionError, fix)


def default_descriptor_set(dataset: Dataset) -> DescriptorSet:
    """A closed-vocabulary scorer's vocabulary, else the registered set that fits the dataset's
    model, space and variant best (``smplx`` + ``gender=male`` -> ``smplx-male``)."""
    from semantify.interfaces import DescriptorSet
    from semantify.plugins import registry

    if dataset.vocabulary is not None:
        return DescriptorSet(name=f"{dataset.manifest['scorer']['name']} vocabulary", descriptors=tuple(dataset.vocabulary))
    model = dataset.manifest["model"]
    name, options, space = model["name"], dict(model.get("options") or {}), dataset.space
    best, best_rank = None, None
    for entry in registry("descriptor_set"):
        try:
            ds = entry.factory()
        except Exception:  # noqa: BLE001 - a broken preset must not hide the others
            continue
        if not isinstance(ds, DescriptorSet) or name not in ds.models:
            continue
        if ds.spaces and space not in ds.spaces:
            continue
        if any(str(options.get(k)) != str(v) for k, v in ds.variant.items()):
            continue
        rank = (len(ds.variant), bool(ds.spaces), entry.name == name)
        if best_rank is None or rank > best_rank:
            best, best_rank = ds, rank
    if best is None:
        raise DescriptorSetError(
            f"no descriptor set is registered for model {name!r} (space {space!r}); "
            "give --descriptors SET, a text file, or a comma-separated list"
        )
    return best


def resolve_descriptors(dataset: Dataset, spec: str | None) -> DescriptorSet:
    """``--descriptors``: a preset, a file, ``a,b,c``, a ``selection.json``, or None for the default."""
    from semantify.interfaces import DescriptorSet
    from semantify.selection.descriptors import parse_descriptor_list

    if spec is None:
        return default_descriptor_set(dataset)
    report = read_selection_report(Path(spec).expanduser())
    if report is not None:
        selected = report["selected"]
        if not selected:
            raise DescriptorSetError(f"selection report {spec!r} selected no descriptors")
        return DescriptorSet(name=f"selection {spec}", descriptors=tuple(selected))
    return parse_descriptor_list(spec)


def check_vocabulary(dataset: Dataset, words: Sequence[str]) -> list[str]:
    """For a closed-vocabulary scorer: the words as it names them; a missing one is an InputError."""
    vocab = dataset.vocabulary
    if vocab is None:
        return list(words)

    def key(w: str) -> str:
        return " ".join(w.strip().lower().replace("_", " ").replace("-", " ").split())

    by_key = {key(v): v for v in vocab}
    out = []
    for w in words:
        if key(w) not in by_key:
            scorer = dataset.manifest["scorer"]["name"]
            raise InputError(
                f"descriptor {w!r} cannot be scored: the {scorer!r} scorer of this dataset knows only "
                f"{', '.join(vocab)}; pick from those or generate with --scorer clip"
            )
        out.append(by_key[key(w)])
    return out


def dataset_scores(dataset: Dataset, words: Sequence[str], templates: Sequence[str] = ()) -> Any:
    """``(N, K)`` scores, checked: NaN/inf is a one-line error naming the descriptor."""
    import numpy as np

    scores = dataset.scores(list(words), list(templates) or None)
    bad = ~np.isfinite(scores)
    if bad.any():
        col = int(np.nonzero(bad.any(0))[0][0])
        raise InputError(
            f"scores of {words[col]!r} contain {int(bad[:, col].sum())} NaN/inf values; "
            "the dataset or scorer is broken, regenerate it"
        )
    return scores


def check_dataset(dataset: Dataset) -> None:
    from semantify.errors import DatasetError

    if dataset.num_samples == 0:
        raise DatasetError(f"dataset {dataset.path} has no samples yet; finish it with `semantify generate`")


# --------------------------------------------------------------------------------------------
# Library: select, train, evaluate
# --------------------------------------------------------------------------------------------
def run_selection(
    dataset: Dataset,
    descriptor_set: DescriptorSet,
    *,
    num_descriptors: int | None = None,
    include: Sequence[str] = (),
    threshold: float | str = SELECTION_DEFAULTS["threshold"],
    k_range: str | tuple[int, int] = SELECTION_DEFAULTS["k_range"],
    seed: int = 0,
    use_wordnet: bool = SELECTION_DEFAULTS["use_wordnet"],
    method: str = "controllable",
    progress: Status | None = None,
) -> SelectionResult:
    """Descriptor selection on a dataset (scores averaged over views, embeddings of every view).

    ``include`` words that are not candidates are added to them (when the scorer can score them).
    A closed-vocabulary scorer (measurements in mixed units) votes on z-scores and ranks by
    relative variance; CLIP votes on raw scores and ranks by variance, as the paper.
    ``method="controllable"`` (the default) then keeps the descriptors the model can move
    independently (:mod:`semantify.selection.controllable`); ``"paper"`` stops at the paper's pick.
    """
    from semantify.selection.select import select_descriptors

    k_range = check_selection_settings(num_descriptors, k_range, seed, method)
    check_dataset(dataset)
    words = check_vocabulary(dataset, descriptor_set.descriptors)
    include = check_vocabulary(dataset, include)
    words += [w for w in include if w not in words]
    check_candidates(len(words), dataset.num_samples)  # before the (N, K) scores are allocated
    scores = dataset_scores(dataset, words, descriptor_set.templates)
    closed = dataset.vocabulary is not None
    result = select_descriptors(
        scores, words, dataset.column("embeddings"),
        num_descriptors=num_descriptors, include=include, threshold=threshold, k_range=k_range,
        synonyms=descriptor_set.synonyms, antonyms=descriptor_set.antonyms, use_wordnet=use_wordnet,
        standardise_votes=closed, rank_by="relative" if closed else "variance", seed=seed, progress=progress,
    )
    if method == "controllable":
        from semantify.selection.controllable import apply_to_selection

        result = apply_to_selection(result, scores, dataset.coefficients, model_bounds(dataset.model(), dataset.space),
                                    num_descriptors=num_descriptors, include=include, seed=seed, progress=progress)
    else:
        result.report["method"] = "paper"
    result.report["dataset"] = str(dataset.path)
    result.report["descriptor_set"] = descriptor_set.name
    result.report["templates"] = list(descriptor_set.templates)
    return result


def check_selection_settings(num_descriptors: int | None, k_range: str | tuple[int, int], seed: int,
                             method: str) -> tuple[int, int]:
    """What selection can check before a score is computed: the count, the cluster counts
    (returned parsed), the seed and the method; one :class:`InputError` line each."""
    if method not in SELECTION_METHODS:
        raise InputError(f"selection method {method!r} is unknown; use one of {', '.join(SELECTION_METHODS)}")
    if num_descriptors is not None:
        check_count(num_descriptors, "--num-descriptors", 1, MAX_CANDIDATES)
    check_seed(seed)
    return parse_k_range(k_range)


def model_bounds(model: Any, space: str) -> tuple[Any, Any]:
    """The coefficient bounds the model declares for ``space`` (or its sampler's)."""
    return model.spaces[space].coefficient_bounds()


def dataset_units(dataset: Dataset, words: Sequence[str]) -> dict[str, str]:
    """The unit of each word's scores: the manifest's, else (older datasets) an image-free
    closed-vocabulary scorer's own."""
    units = dataset.manifest.get("units")
    if units is None and dataset.vocabulary is not None:
        try:
            units = dict(getattr(dataset.scorer(), "units", {}) or {})
        except Exception:  # noqa: BLE001 - units are a nicety; a scorer that cannot be built has none
            units = {}
    return {w: str(units[w]) for w in words if units and units.get(w)}


def random_pool(scores: Any, ranges: dict[str, tuple[float, float]], words: Sequence[str], seed: int,
                count: int = RANDOM_POOL) -> Any:
    """Up to ``count`` real samples' scores inside every slider range (seeded choice)."""
    import numpy as np

    s = np.asarray(scores, np.float64)
    lo = np.array([ranges[w][0] for w in words])
    hi = np.array([ranges[w][1] for w in words])
    inside = np.flatnonzero(np.all((s >= lo) & (s <= hi), axis=1))
    if len(inside) == 0:
        return None
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 13]))
    pick = np.sort(rng.choice(inside, size=min(count, len(inside)), replace=False))
    return s[pick]


#: bodies sampled in the model's bounds and scored by the score model for the reachable ranges
REACH_SAMPLES = 12_000
#: consistency training draws its settings over the bodies the model makes (the reachable
#: points), not uniformly over the slider box (docs/selection.md has the measurements)
CONSISTENCY_REGION = True


def reachable_points(scores: Any, surrogate: Any, bodies: Any) -> Any:
    """``(N + len(bodies), K)`` scores of bodies the model makes: the dataset's own, and those of
    ``bodies`` (:func:`reach_bodies`) by the score model (the bundle's reachable ranges,
    :meth:`semantify.mapping.bundle.Bundle.reachable`)."""
    import numpy as np

    return np.concatenate([np.asarray(scores, np.float64), np.asarray(surrogate.predict(bodies), np.float64)])


def reach_bodies(model: Any, space: str, seed: int, count: int = REACH_SAMPLES) -> Any:
    """``(count, D)`` coefficients the space's sampler draws at indices no dataset uses: the bodies
    whose scores by the score model, with the dataset's, are the reachable points. Drawn once per
    training: the consistency region and the bundle's points score the same bodies (12,000 draws
    take about 0.3 s)."""
    from semantify.models.sampling import held_out_coefficients

    return held_out_coefficients(model, space, count, int(seed) + 11)


def evaluate(dataset: Dataset, train_result: Any, scores: Any, model: Any = None) -> dict[str, float]:
    """Validation errors: coefficient RMSE and mean per-vertex distance (mm), and the same for
    always predicting the training mean (the "mean shape" baseline)."""
    import numpy as np

    from semantify.mapping.mapper import vertex_errors_mm

    model = model if model is not None else dataset.model()
    c = dataset.coefficients
    val, tr = train_result.val_indices, train_result.train_indices
    if len(val) == 0:
        return {}
    # meshes of at most EVAL_MESHES validation samples, evenly spread (a million would take hours)
    mesh_val = val if len(val) <= EVAL_MESHES else val[np.linspace(0, len(val) - 1, EVAL_MESHES).astype(np.int64)]
    pred = train_result.mapper.predict(scores[mesh_val])
    mapped, mean_shape = vertex_errors_mm(model, dataset.space, c[mesh_val], [pred, c[tr].mean(0)])
    return {
        "val_samples": int(len(val)),
        "coefficient_rmse": float(train_result.val_rmse),
        "coefficient_rmse_mean_baseline": float(train_result.baseline_val_rmse),
        "vertex_error_mm": mapped,
        "vertex_error_mm_mean_baseline": mean_shape,
        "vertex_error_samples": int(len(mesh_val)),
    }


def check_bundle_out(out: str | Path, overwrite: bool, note: str = "") -> Path:
    """The bundle folder ``out``, if it may be written: absent, or with ``overwrite`` a bundle
    semantify wrote (never a dataset or a user's folder: see ``semantify.io.folders``)."""
    from semantify.io.folders import check_replaceable

    out = Path(out).expanduser()
    if out.exists() and not overwrite:
        raise BundleError(f"{str(out)!r} already exists; choose another --out or pass --overwrite to replace it{note}")
    check_replaceable(out, "bundle")
    return out


def run_training(
    dataset: Dataset,
    descriptors: Sequence[str],
    out: str | Path,
    *,
    templates: Sequence[str] = (),
    epochs: int = PAPER_EPOCHS,
    batch_size: int = PAPER_BATCH_SIZE,
    lr: float = PAPER_LR,
    hidden: Sequence[int] = (800, 500),
    seed: int = 0,
    selection: SelectionResult | str | Path | None = None,
    overwrite: bool = False,
    model_path: str | None = None,
    consistency: bool = True,
    progress: Progress | None = None,
    status: Status | None = None,
) -> tuple[Path, dict[str, Any]]:
    """Train the mapper on a dataset's scores of ``descriptors`` and write a bundle to ``out``.

    ``selection`` (a result, or the path of a ``selection.json``) is stored in the bundle with
    its plots. With ``consistency`` (the default) the slider ranges are the data's 1st..99th
    percentiles cut to what each slider reaches alone, and the mapper is trained so that its
    meshes score what was asked (:mod:`semantify.mapping.consistency`); without it, plain regression
    on the percentiles (the paper). Either way its output stays inside the model's bounds.
    Returns the bundle path and the evaluation (see :func:`evaluate`).
    """
    from semantify.mapping.bundle import save_bundle, score_ranges
    from semantify.mapping.mapper import check_training_settings, train_mapper

    check_training_settings(epochs, batch_size, lr, seed)  # before the scorer is built
    check_dataset(dataset)
    words = check_vocabulary(dataset, list(dict.fromkeys(descriptors)))
    if not words:
        raise InputError("no descriptors to train on; give --descriptors")
    check_network(len(words), hidden, dataset.manifest["sampler"]["dim"])
    out = check_bundle_out(out, overwrite)  # fail before training, not after
    scores = dataset_scores(dataset, words, templates)
    model = dataset.model(model_path)
    bounds = model_bounds(model, dataset.space)
    t0 = time.perf_counter()
    options = {"hidden": hidden, "epochs": epochs, "batch_size": batch_size, "lr": lr, "progress": progress}
    ranges: dict[str, tuple[float, float]] | None = None
    honest: dict[str, Any] = {"consistency": bool(consistency)}
    if consistency:
        from semantify.mapping.consistency import score_model_for, train_consistent
        from semantify.selection.controllable import slider_ranges

        surrogate = score_model_for(selection, words, dataset.coefficients, scores, seed, status)
        if status is not None:
            status("finding the part of each range its slider reaches alone")
        low, high, reach = slider_ranges(surrogate.network, scores, bounds, seed=seed)
        ranges = {w: (float(low[i]), float(high[i])) for i, w in enumerate(words)}
        honest["reach"] = {w: float(reach[i]) for i, w in enumerate(words)}
        if status is not None:
            status("training")
        from semantify.data.rescore import MeshScorer

        mesh = MeshScorer.from_facts(model, dataset.space, dataset.scorer(), dataset.manifest)
        rescore = mesh.rescore(words, templates)
        bodies = reach_bodies(model, dataset.space, seed)
        region = reachable_points(scores, surrogate, bodies) if CONSISTENCY_REGION else None
        result, final = train_consistent(scores, dataset.coefficients, words, low, high, bounds, surrogate=surrogate,
                                         rescore=rescore, region=region, seed=seed, **options)
        reach_points = reachable_points(scores, final or surrogate, bodies)
    else:
        reach_points = None
        result = train_mapper(scores, dataset.coefficients, bounds=bounds, seed=seed, **options)
    seconds = time.perf_counter() - t0
    metrics = evaluate(dataset, result, scores, model)
    plots: dict[str, Path] = {}
    report = None
    with tempfile.TemporaryDirectory() as tmp:
        if isinstance(selection, (str, Path)):  # a selection.json written by `semantify select`
            report_path = Path(selection)
            report = read_selection_report(report_path)
            plots = {p.name: p for p in report_path.parent.glob("*.png") if p.name in ("correlation.png", "clusters.png")}
        elif selection is not None:
            files = selection.write(tmp)
            report = selection.report
            plots = {name: p for name, p in files.items() if name.endswith(".png")}
        plots["training.png"] = plot_training(result.history, Path(tmp) / "training.png")
        path = save_bundle(
            out, mapper=result, descriptors=words, scores=scores, model_reference=dataset.manifest["model"],
            space=dataset.space, scorer_reference=dataset.manifest["scorer"], templates=templates,
            selection=report, plots=plots, overwrite=overwrite, ranges=ranges,
            random_pool=random_pool(scores, ranges or score_ranges(scores, words)[0], words, seed),
            units=dataset_units(dataset, words), reachable=reach_points,
            extra={"evaluation": metrics, "dataset": dataset.facts(), "capabilities": dataset.capabilities,
                   "training_seconds": round(seconds, 2), "honest": honest},
        )
    return path, metrics


# --------------------------------------------------------------------------------------------
# Library: the whole fit-model (generate -> select -> train)
# --------------------------------------------------------------------------------------------
class FitProgress:
    """What :func:`fit_model` reports while it works, stage by stage: ``generating`` and
    ``training`` are a :data:`~semantify.progress.Progress`, ``selecting`` and ``preparing`` a
    :data:`~semantify.progress.Status`; every method is optional (no-ops here). The CLI
    subclasses it to show a progress bar per stage."""

    def generating(self, done: int, total: int, /, **info: Any) -> None:
        """Samples of the dataset done so far (also when they were already on disk)."""

    def selecting(self, message: str) -> None:
        """A step of the descriptor selection has started."""

    def selected(self, result: SelectionResult) -> None:
        """The selection is done (before training starts)."""

    def training(self, epoch: int, epochs: int, /, **losses: float) -> None:
        """An epoch of training is done (``train_loss``, ``val_loss``)."""

    def preparing(self, message: str) -> None:
        """A step before training's epochs has started (the score model, the slider ranges)."""


@dataclass
class FitModelResult:
    """What :func:`fit_model` made: the dataset, the selection, the bundle and its validation."""

    dataset: Dataset
    descriptor_set: DescriptorSet
    selection: SelectionResult
    bundle: Path
    metrics: dict[str, Any]
    dataset_seconds: float
    seconds: float


def fit_model(
    out: str | Path,
    settings: GenerationSettings,
    *,
    descriptors: str | None = None,
    num_descriptors: int | None = None,
    include: Sequence[str] = (),
    threshold: float | str = SELECTION_DEFAULTS["threshold"],
    k_range: str | tuple[int, int] = SELECTION_DEFAULTS["k_range"],
    use_wordnet: bool = SELECTION_DEFAULTS["use_wordnet"],
    epochs: int = FIT_EPOCHS,
    batch_size: int = FIT_BATCH_SIZE,
    lr: float = FIT_LR,
    hidden: Sequence[int] = (800, 500),
    paper_defaults: bool = False,
    method: str = "controllable",
    consistency: bool = True,
    overwrite: bool = False,
    progress: FitProgress | None = None,
) -> FitModelResult:
    """Generate ``out/dataset`` (or reuse it), select descriptors, train ``out/bundle``.

    :param settings: the dataset's (:class:`~semantify.data.settings.GenerationSettings`: the
        model, samples, scorer...); its seed is also selection's and training's
    :param descriptors: the candidates (see :func:`resolve_descriptors`); default: the dataset's
    :param paper_defaults: train with the paper's 50 epochs, batch 1500, lr 1e-4 instead
    :param method: ``"controllable"`` selection (the default) or the ``"paper"``'s
    :param consistency: consistency training over honest ranges (the default), or plain regression
    :param overwrite: replace ``out/bundle``; the dataset is always reused when its settings match
    """
    from semantify.data.generate import generate
    from semantify.mapping.mapper import check_training_settings

    progress = progress or FitProgress()
    out = Path(out).expanduser()
    bundle_dir = check_bundle_out(out / "bundle", overwrite, "; the dataset is reused")  # before hours of generation
    if paper_defaults:
        epochs, batch_size, lr = PAPER_EPOCHS, PAPER_BATCH_SIZE, PAPER_LR
    seed = settings.seed
    check_training_settings(epochs, batch_size, lr, seed)  # before hours of generation, as the rest
    check_hidden(hidden)
    check_selection_settings(num_descriptors, k_range, seed, method)
    t0 = time.perf_counter()
    dataset = generate(out / "dataset", settings, progress=progress.generating)
    dataset_seconds = time.perf_counter() - t0
    descriptor_set = resolve_descriptors(dataset, descriptors)
    selection = run_selection(
        dataset, descriptor_set, num_descriptors=num_descriptors, include=include, threshold=threshold,
        k_range=k_range, seed=seed, use_wordnet=use_wordnet, method=method, progress=progress.selecting,
    )
    progress.selected(selection)
    path, metrics = run_training(
        dataset, selection.selected, bundle_dir, templates=descriptor_set.templates, epochs=epochs,
        batch_size=batch_size, lr=lr, hidden=hidden, seed=seed, selection=selection, overwrite=overwrite,
        model_path=settings.model_path, consistency=consistency, progress=progress.training,
        status=progress.preparing,
    )
    return FitModelResult(dataset, descriptor_set, selection, path, metrics, dataset_seconds,
                          time.perf_counter() - t0)


def plot_training(history: Sequence[dict[str, float]], path: Path) -> Path:
    """Train and validation loss per epoch (log scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ep = [h["epoch"] for h in history]
    ax.plot(ep, [h["train_loss"] for h in history], label="train")
    ax.plot(ep, [h["val_loss"] for h in history], label="validation")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE (standardised coefficients)")
    ax.legend()
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return path
