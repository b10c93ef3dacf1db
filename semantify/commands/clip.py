"""``semantify clip check`` (what a weights file is and how it loads) and ``semantify clip fetch``
(download open_clip's weights on a connected machine and say which file to copy)."""

from __future__ import annotations

import re
from typing import Annotated

import typer

from semantify.commands._options import ClipModelOpt, DeviceOpt, QuickGeluOpt
from semantify.errors import SemantifyError

clip_app = typer.Typer(
    help="CLIP weights for offline machines: check a file you copied, or fetch one on a connected machine.",
    no_args_is_help=True,
)


def _values(vector, n: int = 4) -> str:
    head = ", ".join(f"{float(v):+.4f}" for v in vector[:n])
    return f"[{head}, ...] ({len(vector)} values)"


def as_weights_argument(message: str) -> str:
    """A scorer message that says ``--clip-weights`` (the flag of ``generate``), said for
    ``clip check``, which takes the weights as its WEIGHTS argument."""
    message = re.sub(r"\bwith --clip-weights(?: FOLDER or FILE| FILE)?", "as WEIGHTS", message)
    return message.replace("--clip-weights", "WEIGHTS")


@clip_app.command("check")
def check_command(
    weights: Annotated[str, typer.Argument(help="A weights file (.safetensors, .bin, .pt, OpenAI's TorchScript .pt), a Hugging Face snapshot folder, or a pretrained tag.")],
    clip_model: ClipModelOpt = None,
    quick_gelu: QuickGeluOpt = None,
    device: DeviceOpt = None,
    word: Annotated[str, typer.Option("--word", help="The word whose text embedding is shown.")] = "person",
) -> None:
    """Load CLIP weights as `generate` would and say what they are and how they load.

    Prints the model, the activation and why, the weights' sha256, the logit scale and the
    embeddings of a fixed test image and a word. The same file gives the same numbers on every
    machine, so compare them after copying.
    """
    import warnings

    from semantify.scoring.clip import check_weights

    with warnings.catch_warnings():  # shown once below, as "warning:" lines
        warnings.simplefilter("ignore", UserWarning)
        try:
            report = check_weights(weights, model=clip_model, quick_gelu=quick_gelu, device=device, word=word)
        except SemantifyError as exc:  # the scorer's messages name generate's flag; here it is WEIGHTS
            raise type(exc)(as_weights_argument(str(exc))) from None
    for message in report.warnings:
        typer.echo(f"warning: {message}", err=True)
    typer.echo(f"weights:     {report.weights} ({report.format})")
    if report.sha256:
        typer.echo(f"sha256:      {report.sha256}")
    typer.echo(f"model:       {report.model} ({report.model_reason})")
    typer.echo(f"activation:  {report.activation.name} ({report.activation.reason})")
    typer.echo(f"logit scale: {report.logit_scale:.4f}")
    typer.echo(f"test image:  {_values(report.image_embedding)}")
    typer.echo(f"word:        {report.word!r} {_values(report.word_embedding)}")
    typer.echo(f"score:       {report.score:.4f} (logit scale x cosine of the two)")


@clip_app.command("fetch")
def fetch_command(
    model: Annotated[str, typer.Argument(help="open_clip model name.")] = "ViT-B-32",
    tag: Annotated[str, typer.Argument(help="Pretrained tag (see open_clip.list_pretrained_tags_by_model).")] = "openai",
) -> None:
    """On a connected machine: download open_clip's weights and print the file to copy.

    The weights go into open_clip's cache (Hugging Face's); stdout holds only the file's path,
    e.g. for scp "$(semantify clip fetch)", and stderr says what to copy with it.
    """
    from semantify.scoring.clip import DEFAULT_MODEL
    from semantify.scoring.clip_weights import fetch, home_relative

    source, path, config = fetch(model, tag)
    size = path.stat().st_size / 1e6
    typer.echo(str(path))
    folder = path.parent
    with_config = f" with its {config.name}" if config is not None and config.parent == folder else ""
    typer.echo(
        f"{source.model}/{source.tag}: {path.name} ({size:.0f} MB){with_config} in {home_relative(folder)}; "
        f"copy that folder (cp -rL {folder} DEST: the cache holds links) and pass --clip-weights DEST"
        + ("" if source.model == DEFAULT_MODEL else f" --clip-model {source.model}"),
        err=True,
    )


def register(app: typer.Typer) -> None:
    app.add_typer(clip_app, name="clip")
