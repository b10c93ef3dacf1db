"""Option definitions shared by ``semantify generate`` and commands that generate first
(``fit-model``): reuse these ``Annotated`` aliases so the flags, defaults and help stay the same,
then call :func:`semantify.data.generate.generate` with the values (see :func:`generate_kwargs`).

Not a command module (its name starts with ``_``), so the CLI does not register it.
"""

from __future__ import annotations

import time
from contextlib import ExitStack, contextmanager
from typing import Annotated, Any

import typer

from semantify.scoring import DEFAULT_SCORER

PANEL_MODEL = "Model"
PANEL_DATA = "Dataset"
PANEL_SCORER = "Scorer"
PANEL_ENGINE = "Engine"

PluginOpt = Annotated[str, typer.Option("--plugin", "-p", help="Model name (see `semantify plugins`), e.g. toy, anny, smplx.", rich_help_panel=PANEL_MODEL)]
SpaceOpt = Annotated[str | None, typer.Option("--space", help="Coefficient space to sample (default: the model's default, usually shape).", rich_help_panel=PANEL_MODEL)]
GenderOpt = Annotated[str | None, typer.Option("--gender", help="Model variant, for models that have one (female, male, neutral).", rich_help_panel=PANEL_MODEL)]
ModelPathOpt = Annotated[str | None, typer.Option("--model-path", help="Folder or file with the model's official files.", rich_help_panel=PANEL_MODEL)]
ModelOptionOpt = Annotated[list[str] | None, typer.Option("--model-option", help="A constructor option of the model, KEY=VALUE (repeatable), e.g. family=dog or num_betas=20.", rich_help_panel=PANEL_MODEL)]

SamplesOpt = Annotated[int, typer.Option("--samples", "-n", min=1, max=10**9, help="How many coefficient samples to draw.", rich_help_panel=PANEL_DATA)]
ViewsOpt = Annotated[str, typer.Option("--views", help="Comma-separated views: front, side, back, three-quarter, left, top, or AZ:EL degrees.", rich_help_panel=PANEL_DATA)]
RendererOpt = Annotated[str | None, typer.Option("--renderer", help="soft (pure torch, default) or pyrender (offscreen OpenGL).", rich_help_panel=PANEL_DATA)]
SizeOpt = Annotated[int, typer.Option("--size", min=16, max=2048, help="Render size in pixels (square).", rich_help_panel=PANEL_DATA)]
SeedOpt = Annotated[int, typer.Option("--seed", min=0, help="Sample i depends only on (seed, i).", rich_help_panel=PANEL_DATA)]
ShardOpt = Annotated[str | None, typer.Option("--shard", help="Make part I of N (0-based, e.g. 0/4); join the parts with `semantify merge`.", rich_help_panel=PANEL_DATA)]
BatchSizeOpt = Annotated[int, typer.Option("--batch-size", min=1, help="Samples rendered and encoded together.", rich_help_panel=PANEL_DATA)]
SaveImagesOpt = Annotated[bool, typer.Option("--save-images", help="Keep every render as a PNG under OUT/images.", rich_help_panel=PANEL_DATA)]

ScorerOpt = Annotated[str, typer.Option("--scorer", help="clip (CLIP similarity) or measure (mesh measurements in metres, offline).", rich_help_panel=PANEL_SCORER)]
ClipModelOpt = Annotated[str | None, typer.Option("--clip-model", help="open_clip model name (default ViT-B-32) or a model config JSON.", rich_help_panel=PANEL_SCORER)]
ClipWeightsOpt = Annotated[str | None, typer.Option("--clip-weights", help="Pretrained tag (default openai; downloaded once by open_clip), a local weights file or a Hugging Face snapshot folder (check it with `semantify clip check`).", rich_help_panel=PANEL_SCORER)]
QuickGeluOpt = Annotated[bool | None, typer.Option("--quick-gelu/--no-quick-gelu", help="Activation the CLIP weights were trained with (QuickGELU for OpenAI's). Default: read from the weights (tag, open_clip_config.json, cache folder, file name); refused when nothing says.", rich_help_panel=PANEL_SCORER)]
DeviceOpt = Annotated[str | None, typer.Option("--device", help="Torch device for CLIP (default: cuda if available, else cpu).", rich_help_panel=PANEL_SCORER)]

EngineOpt = Annotated[str, typer.Option("--engine", help="local (this process) or ray (a Ray cluster; needs pip install 'semantify\\[ray]'). Same files either way.", rich_help_panel=PANEL_ENGINE)]
AddressOpt = Annotated[str | None, typer.Option("--address", help="Ray cluster to run on (e.g. auto, HOST:6379, ray://HOST:10001); default: a local Ray instance for this run.", rich_help_panel=PANEL_ENGINE)]
GpusPerScorerOpt = Annotated[float, typer.Option("--gpus-per-scorer", min=0.0, help="GPUs each Ray scorer actor asks for (e.g. 1, or 0.5 to share one); 0 scores on the CPU workers.", rich_help_panel=PANEL_ENGINE)]

#: defaults of the options above, for commands that declare them
DEFAULTS: dict[str, Any] = {
    "samples": 3000,
    "views": "front,side",
    "renderer": None,
    "size": 224,
    "seed": 0,
    "shard": None,
    "batch_size": 32,
    "save_images": False,
    "scorer": DEFAULT_SCORER,
    "clip_model": None,
    "clip_weights": None,
    "quick_gelu": None,
    "device": None,
    "engine": "local",
    "address": None,
    "gpus_per_scorer": 0.0,
}


def model_options(plugin: str, items: list[str] | None = None, gender: str | None = None) -> dict[str, Any]:
    """``--model-option KEY=VALUE`` items (and the ``--gender`` shortcut) as the model's
    constructor options, converted to the types its constructor takes; an option it does not
    take is a one-line error listing those it does."""
    from semantify.errors import InputError
    from semantify.plugins import coerce_options

    raw: dict[str, str] = {}
    for item in items or []:
        key, sep, value = str(item).partition("=")
        if not sep or not key.strip():
            raise InputError(f"--model-option {item!r} is not KEY=VALUE; write e.g. --model-option num_betas=20")
        raw[key.strip()] = value.strip()
    if gender is not None:
        if "gender" in raw and raw["gender"] != gender:
            raise InputError(f"--gender {gender} and --model-option gender={raw['gender']} disagree; give one")
        raw["gender"] = gender
    return coerce_options("model", plugin, raw) if raw else {}


def generate_kwargs(
    *, plugin: str, space: str | None = None, gender: str | None = None, model_path: str | None = None,
    model_option: list[str] | None = None, **rest: Any
) -> dict[str, Any]:
    """Keyword arguments for :func:`semantify.data.generate.generate` from the CLI's values
    (model options such as ``gender`` are passed to the model only when given)."""
    options = model_options(plugin, model_option, gender)
    return {"plugin": plugin, "space": space, "model_path": model_path, "model_options": options, **rest}


def check_generate_inputs(out: Any, plugin: str, scorer: str, renderer: str | None = None) -> None:
    """What ``generate`` and ``fit-model`` can check before a model is built or a weight loaded:
    the model, scorer and renderer names (an unknown one lists those there are) and the output
    folder (a file there, or a place this process cannot write, is refused now, not after the
    first shard)."""
    from semantify.io.atomic import check_writable
    from semantify.plugins import registry

    registry("model").entry(plugin)
    registry("scorer").entry(scorer)
    if renderer is not None:
        registry("renderer").entry(renderer)
    check_writable(out, "--out", folder=True)


def table_console():
    """A rich console for tables: the terminal's width, or unlimited when the output is piped or
    redirected (rich would cut cells to 80 columns, and a script reading it would get "semantify-a…")."""
    import sys

    from rich.console import Console

    return Console() if sys.stdout.isatty() else Console(width=100_000)


@contextmanager
def sample_progress(description: str = "generating", preparing: str | None = None):
    """A progress bar with samples per second (plain lines when stderr is not a terminal, see
    :mod:`semantify.commands._progress`); yields a ``progress(done, total)`` callback.
    ``preparing`` is shown at once, until the first samples are counted (building a model or
    loading CLIP weights can take a while before that)."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        ProgressColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )
    from rich.text import Text

    from semantify.commands._progress import progress_bar, status

    class RateColumn(ProgressColumn):
        """Samples per second made by this run (samples already on disk do not count)."""

        def render(self, task):
            elapsed = (task.stop_time or time.monotonic()) - task.fields["t0"]
            made = task.completed - task.fields["first"]
            if made <= 0 or elapsed <= 0:
                return Text("-- samples/s", style="cyan")
            return Text(f"{made / elapsed:.1f} samples/s", style="cyan")

    bar = progress_bar(
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), RateColumn(),
        TimeElapsedColumn(), TimeRemainingColumn(), unit="samples",
    )
    state: dict[str, Any] = {}
    with ExitStack() as waiting:
        if preparing:
            waiting.enter_context(status(preparing, logged=False))

        def progress(done: int, total: int) -> None:
            if "task" not in state:  # start drawing only once work begins (errors come first, alone)
                waiting.close()
                if done >= total:  # everything is on disk already (a reused dataset): nothing to show
                    return
                bar.start()
                state["task"] = bar.add_task(description, total=total, completed=done, first=done, t0=time.monotonic())
            else:
                bar.update(state["task"], completed=done, total=total)

        try:
            yield progress
        finally:
            if "task" in state:
                bar.stop()
