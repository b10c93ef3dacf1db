"""``semantify generate`` (sample, render, embed into a dataset folder) and ``semantify merge``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from semantify.commands._options import (
    DEFAULTS,
    AddressOpt,
    BatchSizeOpt,
    ClipModelOpt,
    ClipWeightsOpt,
    DeviceOpt,
    EngineOpt,
    GenderOpt,
    GpusPerScorerOpt,
    ModelOptionOpt,
    ModelPathOpt,
    PluginOpt,
    QuickGeluOpt,
    RendererOpt,
    SamplesOpt,
    SaveImagesOpt,
    ScorerOpt,
    SeedOpt,
    ShardOpt,
    SizeOpt,
    SpaceOpt,
    ViewsOpt,
    check_generate_inputs,
    generate_kwargs,
    sample_progress,
)

OutOpt = Annotated[Path, typer.Option("--out", "-o", help="Dataset folder to write (or to resume).")]


def generate_command(
    plugin: PluginOpt,
    out: OutOpt,
    space: SpaceOpt = None,
    gender: GenderOpt = None,
    model_option: ModelOptionOpt = None,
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
    shard: ShardOpt = DEFAULTS["shard"],
    batch_size: BatchSizeOpt = DEFAULTS["batch_size"],
    save_images: SaveImagesOpt = DEFAULTS["save_images"],
    engine: EngineOpt = DEFAULTS["engine"],
    address: AddressOpt = DEFAULTS["address"],
    gpus_per_scorer: GpusPerScorerOpt = DEFAULTS["gpus_per_scorer"],
) -> None:
    """Sample a model's coefficients, render them, embed them; write a dataset folder.

    Run it again with the same arguments to resume a run that stopped.
    """
    from semantify.data.dataset import parse_shard
    from semantify.data.generate import generate

    check_generate_inputs(out, plugin, scorer, renderer)
    kwargs = generate_kwargs(
        plugin=plugin, space=space, gender=gender, model_option=model_option, model_path=model_path,
        samples=samples, views=views,
        renderer=renderer, scorer=scorer, clip_model=clip_model, clip_weights=clip_weights,
        quick_gelu=quick_gelu, device=device, size=size, seed=seed, shard=parse_shard(shard),
        batch_size=batch_size, save_images=save_images, engine=engine, address=address,
        gpus_per_scorer=gpus_per_scorer,
    )
    with sample_progress("generating", preparing=f"preparing: building the {plugin} model and the {scorer} scorer"
                         ) as progress:
        ds = generate(out, progress=progress, **kwargs)
    state = "complete" if ds.complete else f"part {shard} done; join the parts with `semantify merge`"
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
