"""``semantify discover``: find descriptor words for a dataset in a large vocabulary."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from semantify.commands.fit import KRangeOpt, NumOpt, WordnetOpt
from semantify.limits import MAX_CANDIDATES, MAX_SEED
from semantify.pipeline import SELECTION_DEFAULTS
from semantify.selection.discover import DEFAULT_CANDIDATES, DEFAULT_MIN_SPREAD, WORDNET_ADJECTIVES


def discover_command(
    dataset: Annotated[Path, typer.Argument(help="A dataset folder scored by CLIP (`semantify generate --scorer clip`).",
                                            show_default=False)],
    vocabulary: Annotated[str, typer.Option("--vocabulary", "-v", help=f"Candidate words: {WORDNET_ADJECTIVES}, a "
                                            "descriptor preset, or a file (one word a line, or a descriptor-set JSON).")]
    = WORDNET_ADJECTIVES,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Folder for descriptors.json, discovery.json, "
                                             "selection.json and plots. Default: DATASET/discovery.")] = None,
    candidates: Annotated[int, typer.Option("--candidates", min=2, max=MAX_CANDIDATES, help="Words with the largest spread that go to selection.")]
    = DEFAULT_CANDIDATES,
    min_spread: Annotated[float, typer.Option("--min-spread", min=0.0, max=0.99, help="Drop words whose spread over the "
                                              "samples is below this fraction of the largest (near-constant).")]
    = DEFAULT_MIN_SPREAD,
    num_descriptors: NumOpt = None,
    k_range: KRangeOpt = SELECTION_DEFAULTS["k_range"],
    wordnet: WordnetOpt = SELECTION_DEFAULTS["use_wordnet"],
    seed: Annotated[int, typer.Option("--seed", min=0, max=MAX_SEED, help="Seed of K-means.")] = 0,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing --out folder.")] = False,
) -> None:
    """Score thousands of candidate words on the stored sample embeddings and select descriptors among them."""
    from rich.console import Console
    from rich.table import Table

    from semantify.commands._options import progress_bars
    from semantify.data.dataset import open_dataset
    from semantify.errors import InputError
    from semantify.io.atomic import check_writable
    from semantify.selection.discover import check_open_vocabulary, discover, load_vocabulary, write_discovery

    ds = open_dataset(dataset)
    check_open_vocabulary(ds)  # before the vocabulary and the scorer are loaded
    target = out if out is not None else Path(dataset) / "discovery"
    if target.exists() and not force:
        raise InputError(f"{str(target)!r} already exists; choose another --out or pass --force to replace it")
    check_writable(target, "--out", folder=True)
    words, described = load_vocabulary(vocabulary)
    with progress_bars("scoring words", transient=True) as progress:
        result = discover(ds, words, vocabulary_name=described, candidates=candidates, min_spread=min_spread,
                          num_descriptors=num_descriptors, k_range=k_range, seed=seed, use_wordnet=wordnet,
                          progress=progress, step=progress.status)
    files = write_discovery(result, target, overwrite=force)
    report = result.report
    table = Table("rank", "word", "spread", "status", "why", title=f"top of {report['words']} words from {described}")
    for row in report["ranking"][: min(25, len(report["ranking"]))]:
        table.add_row(str(row["rank"]), row["word"], f"{row['spread']:.3g}", row["status"], row["reason"])
    Console().print(table)
    typer.echo(f"{report['near_constant']} of {report['words']} words near-constant (spread below "
               f"{report['spread_limit']:.3g}); {len(report['to_selection'])} went to selection")
    typer.echo(f"selected ({len(result.selected)}): {', '.join(result.selected)}")
    typer.echo(f"wrote {files['descriptors.json']} and {files['discovery.json']}")
    typer.echo(f"train on them: semantify train {dataset} --descriptors {files['descriptors.json']} --out BUNDLE")


def register(app: typer.Typer) -> None:
    app.command("discover")(discover_command)
