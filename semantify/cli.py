"""The ``semantify`` command line: a thin layer that parses, calls the library, and prints.

Commands live one module per concern in :mod:`semantify.commands`; each module has
``register(app)``. Plugins add theirs through the ``register_commands`` hook. Any
:class:`~semantify.errors.SemantifyError` becomes one line on stderr and exit status 2.
"""

from __future__ import annotations

import errno
import importlib
import pkgutil
import sys
from typing import Annotated

import typer

from semantify import __version__
from semantify.errors import SemantifyError

app = typer.Typer(
    name="semantify",
    help="Meaningful, disentangled sliders for 3D morphable models, chosen with CLIP.",
    no_args_is_help=True,
    rich_markup_mode="rich",
    pretty_exceptions_enable=False,
    add_completion=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"semantify {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Show the version and exit.")
    ] = False,
) -> None:
    """Meaningful, disentangled sliders for 3D morphable models, chosen with CLIP."""


def _add_commands() -> None:
    import semantify.commands as package

    for info in sorted(pkgutil.iter_modules(package.__path__), key=lambda i: i.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{package.__name__}.{info.name}")
        module.register(app)
    from semantify.plugins import get_plugins

    get_plugins().register_commands(app)


def fail(message: str, code: int = 2) -> None:
    """Print one error line and exit non-zero (for use inside commands)."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def usage_error_line(exc: Exception) -> str:
    """A usage error (a bad option value, a missing argument) as one line pointing at the help;
    a value outside an option's limits says them all (``--seed must be a whole number from 0
    to 4,294,967,295, not -1``), as the library's checks do."""
    message = _out_of_limits(exc) or " ".join(exc.format_message().split()).rstrip(".")
    ctx = getattr(exc, "ctx", None)
    where = f"; see `{ctx.command_path} --help`" if ctx is not None else ""
    return f"error: {message}{where}"


def _out_of_limits(exc: Exception) -> str | None:
    """The message of a bad value for an option with limits (``min``/``max``), else None."""
    import typing

    from semantify.limits import limits_text

    param = getattr(exc, "param", None)
    lo, hi = getattr(param, "min", None), getattr(param, "max", None)
    if param is None or (lo is None and hi is None) or not getattr(param, "opts", None):
        return None
    annotation = getattr(getattr(param, "type_descriptor", None), "annotation", None)
    whole = annotation is int or int in typing.get_args(annotation)
    try:  # the value as given, from the validation error typer raised it from
        given = str(exc.__cause__.errors()[0]["input"])  # type: ignore[union-attr]
    except Exception:  # noqa: BLE001 - another typer: its own message then
        return None
    shown = given if given.strip().lstrip("+-").replace(".", "", 1).isdigit() else repr(given[:40])
    name = next((o for o in param.opts if o.startswith("--")), param.opts[0])
    return f"{name} must be {limits_text(lo, hi, whole)}, not {shown}"


#: the exit status after Ctrl-C (128 + SIGINT, as a shell reports it)
INTERRUPTED = 130


def main() -> None:
    try:
        _add_commands()
        code = app(standalone_mode=False)
        if code == INTERRUPTED:  # typer gives Ctrl-C inside a command as this status, silently
            raise KeyboardInterrupt
    except SemantifyError as exc:
        typer.echo(f"error: {exc}", err=True)
        sys.exit(2)
    except OSError as exc:
        if exc.errno != errno.ENAMETOOLONG:
            raise
        # a path given on the command line that the file system refuses for its length, met by a
        # look-up (Path.exists) before any file was opened or written: said in one line
        from semantify.io.schema import NAME_MAX, PATH_MAX, shown_path

        typer.echo(f"error: the path {shown_path(exc.filename or '')} is too long for the file system (names of at "
                   f"most {NAME_MAX} bytes, paths of at most {PATH_MAX - 1:,}); give a shorter one", err=True)
        sys.exit(2)
    except typer.TyperException as exc:  # a bad option value, a missing argument, an unknown command
        if type(exc).__name__ == "NoArgsIsHelpError":  # `semantify` alone: the help, as always
            exc.show()
        else:
            typer.echo(usage_error_line(exc), err=True)
        sys.exit(2)
    except (KeyboardInterrupt, typer.Abort):
        typer.echo("interrupted", err=True)
        sys.exit(INTERRUPTED)
    sys.exit(code if isinstance(code, int) else 0)


def run() -> None:
    """The program (``semantify``, ``python -m semantify``): :func:`main`, then the exit.

    Once a command is done, its files closed and its ``atexit`` work run, the interpreter's own
    teardown is skipped: freeing the modules torch, open_clip and scikit-learn load takes over a
    second on a small machine and does nothing a user needs. Where another ordinary (non-daemon)
    thread is still running, a profiler or debugger is attached (``python -m cProfile``), or
    the exit status is not a number, the exit is the ordinary one.
    """
    try:
        main()
        code: object = 0
    except SystemExit as exc:
        code = 0 if exc.code is None else exc.code
    _exit(code)


def _exit(code: object) -> None:
    import threading

    others = [t for t in threading.enumerate() if t is not threading.main_thread() and t.is_alive() and not t.daemon]
    watched = sys.getprofile() is not None or sys.gettrace() is not None  # a profiler or debugger writes on the way out
    if isinstance(code, bool) or not isinstance(code, int) or others or watched:
        sys.exit(code)
    import atexit
    import os

    atexit._run_exitfuncs()  # what an ordinary exit runs first (Ray's shutdown, temporary folders, logging)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: nothing more can reach it
            pass
    os._exit(code)


if __name__ == "__main__":  # pragma: no cover
    run()
