"""``semantify generate`` (sample, render, embed into a dataset folder) and ``semantify merge``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from semantify.commands._options import check_generate_inputs, generation_options, progress_bars
from semantify.data.settings import GenerationSettings

OutOpt = Annotated[Path, typer.Option("--out", "-o", help="Dataset folder to write (or to resume).")]


@generation_options()
def generate_command(out: OutOpt, settings: GenerationSettings) -> None:
    """Sample a model's coefficients, render them, embed them; write a dataset folder.

    Run it again with the same arguments to resume a run that stopped.
    """
    from semantify.data.generate import generate

    check_generate_inputs(out, settings.model, settings.scorer, settings.renderer)
    preparing = f"preparing: building the {settings.model} model and the {settings.scorer} scorer"
    with progress_bars("generating", unit="samples", preparing=preparing) as progress:
        ds = generate(out, settings, progress=progress)
    shard = settings.shard
    state = "complete" if ds.complete else f"part {shard[0]}/{shard[1]} done; join the parts with `semantify merge`"
    typer.echo(f"{ds.num_samples} samples in {ds.path} ({state})")
    if ds.contact_sheet is not None:
        typer.echo(f"contact sheet: {ds.contact_sheet}")


def merge_command(
    sources: Annotated[list[Path], typer.Argument(help="Dataset folders made with --shard I/N (same settings).")],
    out: OutOpt,
) -> None:
    """Join dataset parts made separately (e.g. on several machines) into one folder."""
    from semantify.data.dataset import merge_datasets

    ds = merge_datasets(sources, out)
    if ds.complete:
        typer.echo(f"{ds.num_samples} samples in {ds.path} (complete)")
    else:
        expected = ds.manifest["samples"]
        typer.echo(
            f"{ds.num_samples} of {expected} samples in {ds.path}; merge the missing parts, or run "
            "`semantify generate` with the same settings and this --out (no --shard) to fill them in"
        )


def register(app: typer.Typer) -> None:
    app.command("generate")(generate_command)
    app.command("merge")(merge_command)
