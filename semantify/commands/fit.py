"""``semantify select``, ``semantify train`` and ``semantify fit-model`` (generate + select + train).

The pipeline itself is a library (:mod:`semantify.pipeline`); the commands only parse options,
show progress and print what happened.
"""

from __future__ import annotations

from contextlib import ExitStack
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from semantify.commands._options import ModelPathOpt, check_generate_inputs, generation_options, progress_bars
from semantify.data.settings import GenerationSettings
from semantify.errors import InputError
from semantify.io.atomic import check_writable
from semantify.limits import MAX_CANDIDATES, MAX_EPOCHS, MAX_SEED, MAX_TRAIN_BATCH, check_hidden
from semantify.mapping.mapper import check_training_settings
from semantify.pipeline import (
    FIT_BATCH_SIZE,
    FIT_EPOCHS,
    FIT_LR,
    PAPER_BATCH_SIZE,
    PAPER_EPOCHS,
    PAPER_LR,
    SELECTION_DEFAULTS,
    SELECTION_METHODS,
    FitProgress,
    check_bundle_out,
    check_vocabulary,
    fit_model,
    read_selection_report,
    resolve_descriptors,
    run_selection,
    run_training,
)

if TYPE_CHECKING:  # pragma: no cover
    from semantify.selection.select import SelectionResult

PANEL_SELECT = "Selection"
PANEL_TRAIN = "Training"


def parse_hidden(text: str) -> tuple[int, ...]:
    """``"800,500"`` -> ``(800, 500)``: 1 to 16 layers, each 1 to 16,384 wide (checked before
    the dataset is read; the whole network's size when its inputs and outputs are known)."""
    if len(text) > 1000:
        raise InputError(f"--hidden is {len(text):,} characters long; write layer widths such as 800,500")
    try:
        sizes = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise InputError(f"--hidden {text!r}: write layer widths separated by commas, e.g. 800,500") from None
    if not sizes or min(sizes) < 1:
        raise InputError(f"--hidden {text!r}: give at least one positive width, e.g. 800,500")
    return check_hidden(sizes)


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
NumOpt = Annotated[int | None, typer.Option("--num-descriptors", "-k", min=1, max=MAX_CANDIDATES, help="How many to keep (cut from the bottom or add back by variance). Default: as many as the algorithm keeps.", rich_help_panel=PANEL_SELECT)]
IncludeOpt = Annotated[list[str] | None, typer.Option("--include", help="A descriptor to force in (repeatable).", rich_help_panel=PANEL_SELECT)]
ThresholdOpt = Annotated[str, typer.Option("--threshold", help="|r| above which a descriptor is dropped as correlated: 'median' (of all pairs, at least 0.3) or a number.", rich_help_panel=PANEL_SELECT)]
KRangeOpt = Annotated[str, typer.Option("--k-range", help="Cluster counts tried, LOW..HIGH (K chosen by silhouette).", rich_help_panel=PANEL_SELECT)]
WordnetOpt = Annotated[bool, typer.Option("--wordnet/--no-wordnet", help="Also drop WordNet synonyms/antonyms (when a WordNet database is found).", rich_help_panel=PANEL_SELECT)]
EpochsOpt = Annotated[int, typer.Option("--epochs", min=1, max=MAX_EPOCHS, help="Training epochs.", rich_help_panel=PANEL_TRAIN)]
TrainBatchOpt = Annotated[int, typer.Option("--train-batch-size", min=1, max=MAX_TRAIN_BATCH, help="Training batch size.", rich_help_panel=PANEL_TRAIN)]
LrOpt = Annotated[float, typer.Option("--lr", min=0.0, help="Adam learning rate.", rich_help_panel=PANEL_TRAIN)]
HiddenOpt = Annotated[str, typer.Option("--hidden", help="Hidden layer widths.", rich_help_panel=PANEL_TRAIN)]
PaperOpt = Annotated[bool, typer.Option("--paper-defaults", help="Train with the paper's 50 epochs, batch 1500, lr 1e-4 (overrides the three).", rich_help_panel=PANEL_TRAIN)]
OverwriteOpt = Annotated[bool, typer.Option("--overwrite", help="Replace an existing bundle.")]
MethodOpt = Annotated[str, typer.Option("--selection", help="controllable: the descriptors the model can move "
                      "independently (each slider reaches at least half its range with the others held); "
                      "paper: the paper's least-correlated pick.", rich_help_panel=PANEL_SELECT)]
ConsistencyOpt = Annotated[bool, typer.Option("--consistency/--no-consistency", help="Train so that the mapper's meshes, "
                           "scored again, give back the slider values, over ranges each slider reaches alone "
                           "(--no-consistency: the paper's plain regression on the data's ranges).",
                           rich_help_panel=PANEL_TRAIN)]


def check_method(method: str) -> str:
    if method not in SELECTION_METHODS:
        raise InputError(f"--selection {method!r}: use one of {', '.join(SELECTION_METHODS)}")
    return method


def _selection_spinner():
    from semantify.commands._progress import status

    return status("selecting descriptors")


def _print_selection(result: SelectionResult, where: Path | None = None) -> None:
    from rich.table import Table

    from semantify.commands._options import table_console

    rep = result.report
    console = table_console()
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
    if rep.get("method") == "controllable":
        typer.echo(f"the paper's pick would be: {', '.join(rep['paper_selected'])} (--selection paper)")
    typer.echo(f"selected ({len(result.selected)}): {', '.join(result.selected)}")
    if where is not None:
        typer.echo(f"report: {where}")


def _print_metrics(path: Path, metrics: dict[str, Any]) -> None:
    from semantify.mapping.bundle import load_bundle

    bundle = load_bundle(path)
    reach = (bundle.meta.get("honest") or {}).get("reach") or {}
    for d in bundle.descriptors:
        lo, hi = bundle.ranges[d]
        unit = f" {bundle.units[d]}" if d in bundle.units else ""
        note = f" ({reach[d]:.0%} of the data's range: the part it reaches with the others held)" if d in reach else ""
        typer.echo(f"slider {d}: {lo:.4g} .. {hi:.4g}{unit}{note}")
    if metrics:
        typer.echo(
            f"validation ({metrics['val_samples']} samples): coefficient RMSE {metrics['coefficient_rmse']:.4f} "
            f"(mean shape {metrics['coefficient_rmse_mean_baseline']:.4f}); per-vertex error "
            f"{metrics['vertex_error_mm']:.2f} mm (mean shape {metrics['vertex_error_mm_mean_baseline']:.2f} mm)"
        )
    typer.echo(f"bundle: {path}")


def select_command(
    dataset: DatasetArg,
    descriptors: DescriptorsOpt = None,
    num_descriptors: NumOpt = None,
    include: IncludeOpt = None,
    threshold: ThresholdOpt = SELECTION_DEFAULTS["threshold"],
    k_range: KRangeOpt = SELECTION_DEFAULTS["k_range"],
    wordnet: WordnetOpt = SELECTION_DEFAULTS["use_wordnet"],
    seed: Annotated[int, typer.Option("--seed", min=0, max=MAX_SEED, help="Seed of K-means.")] = 0,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Folder for selection.json and the plots (default: DATASET/selection).")] = None,
    model_path: ModelPathOpt = None,
    method: MethodOpt = "controllable",
) -> None:
    """Choose a few descriptors that cover the dataset's shapes and that the model can move independently
    (--selection paper: the paper's least-entangled pick)."""
    from semantify.data.dataset import open_dataset
    from semantify.selection.clusters import parse_k_range

    check_method(method)
    limit, clusters = parse_threshold(threshold), parse_k_range(k_range)  # before the dataset is read
    ds = open_dataset(dataset, model_path=model_path)
    dset = resolve_descriptors(ds, descriptors)
    check_writable(out or Path(dataset) / "selection", "--out", folder=True)
    with _selection_spinner() as status:
        result = run_selection(ds, dset, num_descriptors=num_descriptors, include=include or (),
                               threshold=limit, k_range=clusters, seed=seed,
                               use_wordnet=wordnet, method=method, progress=lambda m: status.update(m))
        files = result.write(out or Path(dataset) / "selection")
    _print_selection(result, files["selection.json"])
    typer.echo(f"train on it: semantify train {dataset} --descriptors {files['selection.json']} --out BUNDLE")


def train_command(
    dataset: DatasetArg,
    out: Annotated[Path, typer.Option("--out", "-o", help="Bundle folder to write.")],
    descriptors: Annotated[str, typer.Option("--descriptors", "-d", help="The mapper's inputs: a comma-separated list, a preset, a text file, or a selection.json.")],
    epochs: EpochsOpt = PAPER_EPOCHS,
    batch_size: Annotated[int, typer.Option("--batch-size", "--train-batch-size", min=1, max=MAX_TRAIN_BATCH, help="Training batch size.", rich_help_panel=PANEL_TRAIN)] = PAPER_BATCH_SIZE,
    lr: LrOpt = PAPER_LR,
    hidden: HiddenOpt = "800,500",
    seed: Annotated[int, typer.Option("--seed", min=0, max=MAX_SEED, help="Seed of the split and the weights.")] = 0,
    model_path: ModelPathOpt = None,
    overwrite: OverwriteOpt = False,
    consistency: ConsistencyOpt = True,
) -> None:
    """Train the mapper (descriptor scores -> coefficients) on the descriptors given, and write a bundle.
    The paper's epochs, batch size and learning rate by default."""
    from semantify.data.dataset import open_dataset

    check_training_settings(epochs, batch_size, lr)  # before the dataset is read
    widths = parse_hidden(hidden)
    ds = open_dataset(dataset, model_path=model_path)
    dset = resolve_descriptors(ds, descriptors)
    report_path = Path(descriptors).expanduser()
    report = read_selection_report(report_path)
    selection = report_path if report is not None else None
    templates = dset.templates if report is None else tuple(report.get("templates", ()))
    check_vocabulary(ds, dset.descriptors)  # a word the scorer cannot score fails before the bar starts
    check_bundle_out(out, overwrite)  # a refused --out fails before the bar starts
    check_writable(out, "--out", folder=True)
    with progress_bars("training") as progress:
        path, metrics = run_training(ds, dset.descriptors, out, templates=templates, epochs=epochs,
                                     batch_size=batch_size, lr=lr, hidden=widths, seed=seed,
                                     selection=selection, overwrite=overwrite, model_path=model_path,
                                     consistency=consistency, progress=progress, status=progress.status)
    _print_metrics(path, metrics)


class _FitBars(FitProgress):
    """One progress display per stage of fit-model; a new stage closes the previous one."""

    def __init__(self):
        self._stack = ExitStack()
        self._stage: str | None = None
        self._update: Any = None

    def _enter(self, stage: str, display) -> Any:
        if self._stage != stage:
            self.close()
            self._update = self._stack.enter_context(display)
            self._stage = stage
        return self._update

    def generating(self, done: int, total: int, /, **info: Any) -> None:
        self._enter("generating", progress_bars("generating", unit="samples"))(done, total, **info)

    def selecting(self, message: str) -> None:
        self._enter("selecting", _selection_spinner()).update(message)

    def selected(self, result: SelectionResult) -> None:
        self.close()
        _print_selection(result)

    def starting(self, message: str) -> None:
        """Shown at once in a terminal, until the first stage reports (not logged: a check that
        fails after the model is built leaves its error line alone)."""
        self._enter("starting", _spinner(message, logged=False))

    def preparing(self, message: str) -> None:
        if self._stage == "training":  # the epochs have started: nothing else to show
            return
        self._enter("preparing", _spinner(message)).update(message)

    def training(self, epoch: int, epochs: int, /, **losses: float) -> None:
        self._enter("training", progress_bars("training"))(epoch, epochs, **losses)

    def close(self) -> None:
        self._stack.close()
        self._stack, self._stage = ExitStack(), None


def _spinner(message: str, logged: bool = True):
    from semantify.commands._progress import status

    return status(message, logged=logged)


@generation_options(leave_out=("shard",))
def fit_model_command(
    out: Annotated[Path, typer.Option("--out", "-o", help="Run folder: DIR/dataset (reused when it exists) and DIR/bundle.")],
    settings: GenerationSettings,
    descriptors: DescriptorsOpt = None,
    num_descriptors: NumOpt = None,
    include: IncludeOpt = None,
    threshold: ThresholdOpt = SELECTION_DEFAULTS["threshold"],
    k_range: KRangeOpt = SELECTION_DEFAULTS["k_range"],
    wordnet: WordnetOpt = SELECTION_DEFAULTS["use_wordnet"],
    epochs: EpochsOpt = FIT_EPOCHS,
    train_batch_size: TrainBatchOpt = FIT_BATCH_SIZE,
    lr: LrOpt = FIT_LR,
    hidden: HiddenOpt = "800,500",
    paper_defaults: PaperOpt = False,
    method: MethodOpt = "controllable",
    consistency: ConsistencyOpt = True,
    overwrite: OverwriteOpt = False,
) -> None:
    """Generate a dataset, select descriptors and train the mapper, in one command.

    Run it again with other descriptor options (and --overwrite) to retrain from the same
    dataset without rendering again. Training defaults here converge (75 epochs, batch 256,
    lr 1e-3, with rounds of scoring the mapper's meshes); --paper-defaults uses the paper's 50
    epochs, batch 1500, lr 1e-4.
    """
    from semantify.selection.clusters import parse_k_range

    check_method(method)
    limit, clusters, widths = parse_threshold(threshold), parse_k_range(k_range), parse_hidden(hidden)
    check_training_settings(epochs, train_batch_size, lr)
    check_generate_inputs(out, settings.model, settings.scorer, settings.renderer)
    bars = _FitBars()
    bars.starting(f"preparing: building the {settings.model} model and the {settings.scorer} scorer")  # at once, not after them
    try:
        result = fit_model(
            out, settings, descriptors=descriptors, num_descriptors=num_descriptors, include=include or (),
            threshold=limit, k_range=clusters, use_wordnet=wordnet, epochs=epochs,
            batch_size=train_batch_size, lr=lr, hidden=widths, paper_defaults=paper_defaults,
            method=method, consistency=consistency, overwrite=overwrite, progress=bars,
        )
    finally:
        bars.close()
    _print_metrics(result.bundle, result.metrics)
    typer.echo(f"done in {result.seconds:.0f} s (dataset {result.dataset_seconds:.0f} s); "
               f"try: semantify sliders {result.bundle}")


def register(app: typer.Typer) -> None:
    app.command("select")(select_command)
    app.command("train")(train_command)
    app.command("fit-model")(fit_model_command)

