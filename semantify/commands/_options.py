"""Options shared by ``semantify generate`` and the commands that generate first (``fit-model``).

The generation options are declared once, as the fields of
:class:`semantify.data.settings.GenerationSettings` (each field's ``Flag``: names, help, panel,
limits); :func:`generation_options` turns them into a command's typer options and gives the
command one ``settings`` object built from the values.

Not a command module (its name starts with ``_``), so the CLI does not register it.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import time
import typing
from collections.abc import Callable
from contextlib import ExitStack, contextmanager
from typing import Annotated, Any

import typer

from semantify.data.settings import PANEL_MODEL, GenerationSettings


def _annotated(name: str) -> Any:
    """``Annotated[type, typer.Option(...)]`` of one generation setting, from its field's flag."""
    f = GenerationSettings.field_named(name)
    flag = f.metadata["flag"]
    limits = {k: v for k, v in (("min", flag.min), ("max", flag.max)) if v is not None}
    option = typer.Option(*flag.names, help=flag.help, rich_help_panel=flag.panel, **limits)
    return Annotated[flag.type if flag.type is not None else typing.get_type_hints(GenerationSettings)[name], option]


GenderOpt = Annotated[str | None, typer.Option("--gender", help="Model variant, for models that have one (female, male, neutral).", rich_help_panel=PANEL_MODEL)]
ModelOptionOpt = Annotated[list[str] | None, typer.Option("--model-option", help="A constructor option of the model, KEY=VALUE (repeatable), e.g. family=dog or num_betas=20.", rich_help_panel=PANEL_MODEL)]
#: ``--model-path``, also for the commands that rebuild a dataset's or a bundle's model
ModelPathOpt = _annotated("model_path")
#: the CLIP options, also for ``semantify clip check``
ClipModelOpt, QuickGeluOpt, DeviceOpt = _annotated("clip_model"), _annotated("quick_gelu"), _annotated("device")
#: the command line's two ways to give the model's options, beside the settings' own options
_MODEL_OPTIONS = [inspect.Parameter("gender", inspect.Parameter.KEYWORD_ONLY, annotation=GenderOpt, default=None),
                  inspect.Parameter("model_option", inspect.Parameter.KEYWORD_ONLY, annotation=ModelOptionOpt, default=None)]


def settings_from_options(values: dict[str, Any]) -> GenerationSettings:
    """The settings from the generation options' values (taken out of ``values``)."""
    given = {}
    for f, flag in GenerationSettings.flags():
        if f.name in values:
            value = values.pop(f.name)
            given[f.name] = flag.parse(value) if flag.parse is not None and value is not None else value
    options = model_options(given["model"], values.pop("model_option", None), values.pop("gender", None))
    return GenerationSettings(**given, model_options=options)


def generation_options(*, leave_out: tuple[str, ...] = ()) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """A decorator: the command takes every generation setting (but ``leave_out``) as an option,
    named, explained and limited as the settings' fields say (``--plugin`` first, then the
    command's own parameters), and is called with them built once, as ``settings``."""

    def wrap(command: Callable[..., Any]) -> Callable[..., Any]:
        own = [p.replace(kind=inspect.Parameter.KEYWORD_ONLY)
               for p in inspect.signature(command, eval_str=True).parameters.values() if p.name != "settings"]
        options = []
        for f, _ in GenerationSettings.flags():
            if f.name not in leave_out:
                default = inspect.Parameter.empty if f.default is dataclasses.MISSING else f.default
                options.append(inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, annotation=_annotated(f.name),
                                                 default=default))
                options += _MODEL_OPTIONS if f.name == "space" else []
        params = options[:1] + own[:1] + options[1:] + own[1:]

        @functools.wraps(command)
        def run(**values: Any) -> Any:
            return command(settings=settings_from_options(values), **values)

        run.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
        run.__annotations__ = {p.name: p.annotation for p in params}
        del run.__wrapped__  # typer reads the signature above, not the command's
        return run

    return wrap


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
def progress_bars(description: str, *, unit: str | None = None, transient: bool = False, disable: bool = False,
                  preparing: str | None = None):
    """The one way the CLI draws a :data:`semantify.progress.Progress`: yields a callable
    ``progress(done, total, **info)`` that draws a bar per ``info["stage"]`` (else one called
    ``description``), with ``unit``s per second made by this run and an epoch's ``val_loss`` or
    a run's ``note`` (a Ray run's batches computed again after a lost worker);
    its ``status(message)`` names the step under way. Drawn on stderr: rich bars in a terminal,
    periodic plain lines when stderr is a pipe or a file (see :mod:`semantify.commands._progress`).
    ``preparing`` is shown at once (a spinner in a terminal), until work begins (building a model
    or loading CLIP weights can take a while). No bar is drawn until work begins (errors come
    first, alone), nor when everything was done already (a reused dataset)."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        ProgressColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )
    from rich.text import Text

    from semantify.commands._progress import progress_bar
    from semantify.commands._progress import status as spinner

    class RateColumn(ProgressColumn):
        """Units per second made by this run (those already on disk do not count)."""

        def render(self, task):
            elapsed = (task.stop_time or time.monotonic()) - task.fields["t0"]
            made = task.completed - task.fields["first"]
            if made <= 0 or elapsed <= 0:
                return Text(f"-- {unit}/s", style="cyan")
            return Text(f"{made / elapsed:.1f} {unit}/s", style="cyan")

    columns = [TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
               *([RateColumn()] if unit else []), TextColumn("{task.fields[note]}"), TimeElapsedColumn(),
               TimeRemainingColumn()]
    bar = progress_bar(*columns, unit=unit, transient=transient, disable=disable)
    tasks: dict[str, Any] = {}
    shown: list[str] = []
    waiting = ExitStack()
    if preparing and not disable:
        waiting.enter_context(spinner(preparing, logged=False))

    def task(stage: str, total: int | None, done: int = 0) -> Any:
        if stage not in tasks:
            if not shown:
                waiting.close()
                bar.start()
                shown.append(stage)
            tasks[stage] = bar.add_task(stage, total=total, completed=done, first=done, t0=time.monotonic(), note="")
        return tasks[stage]

    def progress(done: int, total: int, /, **info: Any) -> None:
        stage = str(info.get("stage", description))
        if stage not in tasks and not shown and total and done >= total:
            waiting.close()
            return  # everything is on disk already: nothing to show
        note = f"val loss {info['val_loss']:.4f}" if "val_loss" in info else str(info.get("note") or "")
        bar.update(task(stage, total, done), completed=done, total=total, note=note,
                   **({"description": stage} if "stage" not in info else {}))

    def status(message: str) -> None:
        bar.update(task(description, None), description=message)

    progress.status = status  # type: ignore[attr-defined]
    try:
        yield progress
    finally:
        waiting.close()
        if shown:
            bar.stop()
