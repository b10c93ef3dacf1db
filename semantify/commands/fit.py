"""``semantify select``, ``semantify train`` and ``semantify fit-model`` (generate + select + train).

The functions above the Typer commands are the pipeline as a library (no printing): pick the
candidate descriptors for a dataset, select, train and evaluate, write the bundle. The commands
only parse options, show progress and print what happened.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from semantify.commands._options import (
    DEFAULTS,
    BatchSizeOpt,
    ClipModelOpt,
    ClipWeightsOpt,
    DeviceOpt,
    GenderOpt,
    ModelPathOpt,
    PluginOpt,
    QuickGeluOpt,
    RendererOpt,
    SamplesOpt,
    SaveImagesOpt,
    ScorerOpt,
    SeedOpt,
    SizeOpt,
    SpaceOpt,
    ViewsOpt,
    generate_kwargs,
    sample_progress,
)
from semantify.errors import DescriptorSetError, InputError

if TYPE_CHECKING:  # pragma: no cover
    from semantify.dataset import Dataset
    from semantify.interfaces import DescriptorSet
    from semantify.selection import SelectionResult

#: fit-model's training defaults: the paper's 50 epochs at batch 1500 and lr 1e-4 take only ~100
#: optimiser steps on a few thousand samples and underfit; these converge (see docs/selection.md)
FIT_EPOCHS, FIT_BATCH_SIZE, FIT_LR = 150, 256, 1e-3
PAPER_EPOCHS, PAPER_BATCH_SIZE, PAPER_LR = 50, 1500, 1e-4

PANEL_SELECT = "Selection"
PANEL_TRAIN = "Training"


# --------------------------------------------------------------------------------------------
# Library: descriptors for a dataset
# --------------------------------------------------------------------------------------------
def read_selection_report(path: Path) -> list[str] | None:
    """The ``selected`` list of a ``selection.json``, or None if ``path`` is not such a report."""
    if path.suffix.lower() != ".json" or not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None
    if isinstance(data, dict) and data.get("format") == "semantify-selection":
        return [str(w) for w in data.get("selected", [])]
    return None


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
    from semantify.descriptors import parse_descriptor_list
    from semantify.interfaces import DescriptorSet

    if spec is None:
        return default_descriptor_set(dataset)
    selected = read_selection_report(Path(spec).expanduser())
    if selected is not None:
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
    threshold: float | str = "median",
    k_range: str | tuple[int, int] = "2..10",
    seed: int = 0,
    use_wordnet: bool = True,
    progress: Callable[[str], None] | None = None,
) -> SelectionResult:
    """Descriptor selection on a dataset (scores averaged over views, embeddings of every view).

    ``include`` words that are not candidates are added to them (when the scorer can score them).
    A closed-vocabulary scorer (measurements in mixed units) votes on z-scores and ranks by
    relative variance; CLIP votes on raw scores and ranks by variance, as the paper.
    """
    from semantify.selection import select_descriptors

    check_dataset(dataset)
    words = check_vocabulary(dataset, descriptor_set.descriptors)
    include = check_vocabulary(dataset, include)
    words += [w for w in include if w not in words]
    scores = dataset_scores(dataset, words, descriptor_set.templates)
    closed = dataset.vocabulary is not None
    result = select_descriptors(
        scores, words, dataset.embeddings,
        num_descriptors=num_descriptors, include=include, threshold=threshold, k_range=k_range,
        synonyms=descriptor_set.synonyms, antonyms=descriptor_set.antonyms, use_wordnet=use_wordnet,
        standardise_votes=closed, rank_by="relative" if closed else "variance", seed=seed, progress=progress,
    )
    result.report["dataset"] = str(dataset.path)
    result.report["descriptor_set"] = descriptor_set.name
    result.report["templates"] = list(descriptor_set.templates)
    return result


def evaluate(dataset: Dataset, train_result: Any, scores: Any, model: Any = None) -> dict[str, float]:
    """Validation errors: coefficient RMSE and mean per-vertex distance (mm), and the same for
    always predicting the training mean (the "mean shape" baseline)."""
    import numpy as np

    from semantify.mapper import vertex_error_mm

    model = model if model is not None else dataset.model()
    c = dataset.coefficients
    val, tr = train_result.val_indices, train_result.train_indices
    if len(val) == 0:
        return {}
    pred = train_result.mapper.predict(scores[val])
    mean = np.repeat(c[tr].mean(0, keepdims=True), len(val), 0)
    return {
        "val_samples": int(len(val)),
        "coefficient_rmse": float(train_result.val_rmse),
        "coefficient_rmse_mean_baseline": float(train_result.baseline_val_rmse),
        "vertex_error_mm": vertex_error_mm(model, dataset.space, pred, c[val]),
        "vertex_error_mm_mean_baseline": vertex_error_mm(model, dataset.space, mean, c[val]),
    }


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
    progress: Callable[[int, int, dict[str, float]], None] | None = None,
) -> tuple[Path, dict[str, Any]]:
    """Train the mapper on a dataset's scores of ``descriptors`` and write a bundle to ``out``.

    ``selection`` (a result, or the path of a ``selection.json``) is stored in the bundle with
    its plots. Returns the bundle path and the evaluation (see :func:`evaluate`).
    """
    from semantify.errors import BundleError
    from semantify.mapper import save_bundle, train_mapper

    check_dataset(dataset)
    words = check_vocabulary(dataset, list(dict.fromkeys(descriptors)))
    if not words:
        raise InputError("no descriptors to train on; give --descriptors")
    out = Path(out).expanduser()
    if out.exists() and not overwrite:  # fail before training, not after
        raise BundleError(f"{str(out)!r} already exists; choose another --out or pass --overwrite to replace it")
    scores = dataset_scores(dataset, words, templates)
    model = dataset.model(model_path)
    t0 = time.perf_counter()
    result = train_mapper(
        scores, dataset.coefficients, hidden=hidden, epochs=epochs, batch_size=batch_size, lr=lr,
        seed=seed, progress=progress,
    )
    seconds = time.perf_counter() - t0
    metrics = evaluate(dataset, result, scores, model)
    plots: dict[str, Path] = {}
    report = None
    with tempfile.TemporaryDirectory() as tmp:
        if isinstance(selection, (str, Path)):  # a selection.json written by `semantify select`
            report_path = Path(selection)
            report = json.loads(report_path.read_text(encoding="utf-8"))
            plots = {p.name: p for p in report_path.parent.glob("*.png") if p.name in ("correlation.png", "clusters.png")}
        elif selection is not None:
            files = selection.write(tmp)
            report = selection.report
            plots = {name: p for name, p in files.items() if name.endswith(".png")}
        plots["training.png"] = plot_training(result.history, Path(tmp) / "training.png")
        path = save_bundle(
            out, mapper=result, descriptors=words, scores=scores, model_reference=dataset.manifest["model"],
            space=dataset.space, scorer_reference=dataset.manifest["scorer"], templates=templates,
            selection=report, plots=plots, overwrite=overwrite,
            extra={"evaluation": metrics, "dataset": dataset_facts(dataset), "training_seconds": round(seconds, 2)},
        )
    return path, metrics


def dataset_facts(dataset: Dataset) -> dict[str, Any]:
    """What a bundle keeps of its dataset, so apps can render and score as it did without it."""
    m = dataset.manifest
    return {
        "path": str(dataset.path),
        "samples": dataset.num_samples,
        "seed": m.get("seed"),
        "views": m.get("views"),
        "size": m.get("size"),
        "renderer": m.get("renderer"),
        "camera": m.get("camera"),
        "sampler": m.get("sampler"),
    }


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


def parse_hidden(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise InputError(f"--hidden {text!r}: write layer widths separated by commas, e.g. 800,500") from None
    if not sizes or min(sizes) < 1:
        raise InputError(f"--hidden {text!r}: give at least one positive width, e.g. 800,500")
    return sizes


def parse_threshold(text: str) -> float | str:
    if text.strip().lower() == "median":
        return "median"
    try:
        value = float(text)
    except ValueError:
        raise InputError(f"--threshold {text!r}: give 'median' or a number in (0, 1], e.g. 0.6") from None
    if not 0 < value <= 1:
        raise InputError(f"--threshold {text!r}: must be in (0, 1]")
    return value


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------
DatasetArg = Annotated[Path, typer.Argument(help="A dataset folder written by `semantify generate`.")]
DescriptorsOpt = Annotated[
    str | None,
    typer.Option("--descriptors", "-d", help="A preset (see `semantify descriptors`), a text file (one a line), "
                 "a comma-separated list, or a selection.json. Default: the scorer's vocabulary, else the "
                 "model's preset.", rich_help_panel=PANEL_SELECT),
]
NumOpt = Annotated[int | None, typer.Option("--num-descriptors", "-k", min=1, help="How many to keep (cut from the bottom or add back by variance). Default: as many as the algorithm keeps.", rich_help_panel=PANEL_SELECT)]
IncludeOpt = Annotated[list[str] | None, typer.Option("--include", help="A descriptor to force in (repeatable).", rich_help_panel=PANEL_SELECT)]
ThresholdOpt = Annotated[str, typer.Option("--threshold", help="|r| above which a descriptor is dropped as correlated: 'median' (of all pairs, at least 0.3) or a number.", rich_help_panel=PANEL_SELECT)]
KRangeOpt = Annotated[str, typer.Option("--k-range", help="Cluster counts tried, LOW..HIGH (K chosen by silhouette).", rich_help_panel=PANEL_SELECT)]
WordnetOpt = Annotated[bool, typer.Option("--wordnet/--no-wordnet", help="Also drop WordNet synonyms/antonyms (when a WordNet database is found).", rich_help_panel=PANEL_SELECT)]
EpochsOpt = Annotated[int, typer.Option("--epochs", min=1, help="Training epochs.", rich_help_panel=PANEL_TRAIN)]
TrainBatchOpt = Annotated[int, typer.Option("--train-batch-size", min=1, help="Training batch size.", rich_help_panel=PANEL_TRAIN)]
LrOpt = Annotated[float, typer.Option("--lr", min=0.0, help="Adam learning rate.", rich_help_panel=PANEL_TRAIN)]
HiddenOpt = Annotated[str, typer.Option("--hidden", help="Hidden layer widths.", rich_help_panel=PANEL_TRAIN)]
PaperOpt = Annotated[bool, typer.Option("--paper-defaults", help="Train with the paper's 50 epochs, batch 1500, lr 1e-4 (overrides the three).", rich_help_panel=PANEL_TRAIN)]
OverwriteOpt = Annotated[bool, typer.Option("--overwrite", help="Replace an existing bundle.")]


def _selection_spinner():
    from rich.console import Console

    return Console(stderr=True).status("selecting descriptors")


def _print_selection(result: SelectionResult, where: Path | None = None) -> None:
    from rich.console import Console
    from rich.table import Table

    rep = result.report
    console = Console()
    table = Table("descriptor", "cluster", "votes", "variance", "kept", "why", title="descriptor selection")
    for c in rep["candidates"]:
        table.add_row(
            c["descriptor"], "-" if c["cluster"] is None else str(c["cluster"]), f"{c['votes']:.2f}",
            f"{c['variance']:.3g}", "[green]yes[/]" if c["kept"] else "no", c["reason"],
        )
    console.print(table)
    typer.echo(
        f"k={rep['clusters']['k']} clusters, threshold |r| > {rep['threshold']['value']:.2f} "
        f"({rep['threshold']['rule']}); synonyms/antonyms from: {'; '.join(rep['relations']['sources'])}"
    )
    typer.echo(f"selected ({len(result.selected)}): {', '.join(result.selected)}")
    if where is not None:
        typer.echo(f"report: {where}")


def _train_progress(epochs: int):
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    bar = Progress(TextColumn("[bold]training"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[loss]}"),
                   TimeElapsedColumn(), TimeRemainingColumn())
    task = bar.add_task("training", total=epochs, loss="")

    def progress(epoch: int, total: int, record: dict[str, float]) -> None:
        bar.update(task, completed=epoch, loss=f"val loss {record['val_loss']:.4f}")

    return bar, progress


def _print_metrics(path: Path, metrics: dict[str, Any]) -> None:
    if metrics:
        typer.echo(
            f"validation ({metrics['val_samples']} samples): coefficient RMSE {metrics['coefficient_rmse']:.4f} "
            f"(mean shape {metrics['coefficient_rmse_mean_baseline']:.4f}); per-vertex error "
            f"{metrics['vertex_error_mm']:.2f} mm (mean shape {metrics['vertex_error_mm_mean_baseline']:.2f} mm)"
        )
    typer.echo(f"bundle: {path}")


def _train_settings(epochs: int, batch_size: int, lr: float, paper: bool) -> tuple[int, int, float]:
    return (PAPER_EPOCHS, PAPER_BATCH_SIZE, PAPER_LR) if paper else (epochs, batch_size, lr)


def select_command(
    dataset: DatasetArg,
    descriptors: DescriptorsOpt = None,
    num_descriptors: NumOpt = None,
    include: IncludeOpt = None,
    threshold: ThresholdOpt = "median",
    k_range: KRangeOpt = "2..10",
    wordnet: WordnetOpt = True,
    seed: Annotated[int, typer.Option("--seed", help="Seed of K-means.")] = 0,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Folder for selection.json and the plots (default: DATASET/selection).")] = None,
) -> None:
    """Choose a few descriptors that cover the dataset's shapes and are least entangled (the paper's algorithm)."""
    from semantify.dataset import open_dataset

    ds = open_dataset(dataset)
    dset = resolve_descriptors(ds, descriptors)
    with _selection_spinner() as status:
        result = run_selection(ds, dset, num_descriptors=num_descriptors, include=include or (),
                               threshold=parse_threshold(threshold), k_range=k_range, seed=seed,
                               use_wordnet=wordnet, progress=lambda m: status.update(m))
        files = result.write(out or Path(dataset) / "selection")
    _print_selection(result, files["selection.json"])
    typer.echo(f"train on it: semantify train {dataset} --descriptors {files['selection.json']} --out BUNDLE")


def train_command(
    dataset: DatasetArg,
    out: Annotated[Path, typer.Option("--out", "-o", help="Bundle folder to write.")],
    descriptors: Annotated[str, typer.Option("--descriptors", "-d", help="The mapper's inputs: a comma-separated list, a preset, a text file, or a selection.json.")],
    epochs: EpochsOpt = PAPER_EPOCHS,
    batch_size: Annotated[int, typer.Option("--batch-size", "--train-batch-size", min=1, help="Training batch size.", rich_help_panel=PANEL_TRAIN)] = PAPER_BATCH_SIZE,
    lr: LrOpt = PAPER_LR,
    hidden: HiddenOpt = "800,500",
    seed: Annotated[int, typer.Option("--seed", help="Seed of the split and the weights.")] = 0,
    model_path: ModelPathOpt = None,
    overwrite: OverwriteOpt = False,
) -> None:
    """Train the mapper (descriptor scores -> coefficients) and write a bundle. Paper defaults."""
    from semantify.dataset import open_dataset

    ds = open_dataset(dataset)
    dset = resolve_descriptors(ds, descriptors)
    report = Path(descriptors).expanduser()
    selection = report if read_selection_report(report) is not None else None
    templates = dset.templates
    if selection is not None:
        templates = tuple(json.loads(report.read_text(encoding="utf-8")).get("templates", ()))
    bar, progress = _train_progress(epochs)
    with bar:
        path, metrics = run_training(ds, dset.descriptors, out, templates=templates, epochs=epochs,
                                     batch_size=batch_size, lr=lr, hidden=parse_hidden(hidden), seed=seed,
                                     selection=selection, overwrite=overwrite, model_path=model_path,
                                     progress=progress)
    _print_metrics(path, metrics)


def fit_model_command(
    plugin: PluginOpt,
    out: Annotated[Path, typer.Option("--out", "-o", help="Run folder: DIR/dataset (reused when it exists) and DIR/bundle.")],
    space: SpaceOpt = None,
    gender: GenderOpt = None,
    model_path: ModelPathOpt = None,
    samples: SamplesOpt = DEFAULTS["samples"],
    views: ViewsOpt = DEFAULTS["views"],
    renderer: RendererOpt = DEFAULTS["renderer"],
    scorer: ScorerOpt = DEFAULTS["scorer"],
    clip_model: ClipModelOpt = DEFAULTS["clip_model"],
    clip_weights: ClipWeightsOpt = DEFAULTS["clip_weights"],
    quick_gelu: QuickGeluOpt = DEFAULTS["quick_gelu"],
    device: DeviceOpt = DEFAULTS["device"],
    size: SizeOpt = DEFAULTS["size"],
    seed: SeedOpt = DEFAULTS["seed"],
    batch_size: BatchSizeOpt = DEFAULTS["batch_size"],
    save_images: SaveImagesOpt = DEFAULTS["save_images"],
    descriptors: DescriptorsOpt = None,
    num_descriptors: NumOpt = None,
    include: IncludeOpt = None,
    threshold: ThresholdOpt = "median",
    k_range: KRangeOpt = "2..10",
    wordnet: WordnetOpt = True,
    epochs: EpochsOpt = FIT_EPOCHS,
    train_batch_size: TrainBatchOpt = FIT_BATCH_SIZE,
    lr: LrOpt = FIT_LR,
    hidden: HiddenOpt = "800,500",
    paper_defaults: PaperOpt = False,
    overwrite: OverwriteOpt = False,
) -> None:
    """Generate a dataset, select descriptors and train the mapper, in one command.

    Run it again with other descriptor options (and --overwrite) to retrain from the same
    dataset without rendering again. Training defaults here converge (150 epochs, batch 256,
    lr 1e-3); --paper-defaults uses the paper's 50 epochs, batch 1500, lr 1e-4.
    """
    from semantify.dataset import generate
    from semantify.errors import BundleError

    out = Path(out).expanduser()
    bundle_dir = out / "bundle"
    if bundle_dir.exists() and not overwrite:
        raise BundleError(f"{bundle_dir} already exists; pass --overwrite to replace it (the dataset is reused)")
    kwargs = generate_kwargs(
        plugin=plugin, space=space, gender=gender, model_path=model_path, samples=samples, views=views,
        renderer=renderer, scorer=scorer, clip_model=clip_model, clip_weights=clip_weights,
        quick_gelu=quick_gelu, device=device, size=size, seed=seed, shard=None, batch_size=batch_size,
        save_images=save_images,
    )
    t0 = time.perf_counter()
    with sample_progress("generating") as progress:
        ds = generate(out / "dataset", progress=progress, **kwargs)
    t_data = time.perf_counter() - t0
    dset = resolve_descriptors(ds, descriptors)
    with _selection_spinner() as status:
        result = run_selection(ds, dset, num_descriptors=num_descriptors, include=include or (),
                               threshold=parse_threshold(threshold), k_range=k_range, seed=seed,
                               use_wordnet=wordnet, progress=lambda m: status.update(m))
    _print_selection(result)
    ep, bs, rate = _train_settings(epochs, train_batch_size, lr, paper_defaults)
    bar, train_progress = _train_progress(ep)
    with bar:
        path, metrics = run_training(ds, result.selected, bundle_dir, templates=dset.templates, epochs=ep,
                                     batch_size=bs, lr=rate, hidden=parse_hidden(hidden), seed=seed,
                                     selection=result, overwrite=overwrite, model_path=model_path,
                                     progress=train_progress)
    _print_metrics(path, metrics)
    total = time.perf_counter() - t0
    typer.echo(f"done in {total:.0f} s (dataset {t_data:.0f} s); try: semantify sliders {path}")


def register(app: typer.Typer) -> None:
    app.command("select")(select_command)
    app.command("train")(train_command)
    app.command("fit-model")(fit_model_command)

