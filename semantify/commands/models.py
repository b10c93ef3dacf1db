"""``semantify models``: for each registered model, whether its files were found and where.

A model class reports on its files through two class methods of
:class:`~semantify.interfaces.MorphableModel` (no file is read): ``variants()`` (the option
sets worth reporting, e.g. one per gender) and ``file_status(model_path=None, **options)`` (a
list of objects with ``label``, ``path`` (or None), ``found`` and ``message()``; empty, the
default, when it needs no files). A factory that is a plain function says nothing: "not reported".
"""

from __future__ import annotations

import json
from typing import Annotated, Any

import typer


def model_rows(model_path: str | None = None) -> list[dict[str, Any]]:
    """One row per model and variant: name, variant, status (found/missing/no files), files, message."""
    from semantify.errors import SemantifyError
    from semantify.plugins import registry

    rows = []
    for entry in registry("model"):
        factory = entry.factory
        status_of = getattr(factory, "file_status", None)
        if status_of is None:  # not a MorphableModel class: it does not say
            rows.append({"model": entry.name, "variant": {}, "status": "not reported", "files": [], "missing": []})
            continue
        for options in factory.variants() if hasattr(factory, "variants") else [{}]:
            try:
                statuses = status_of(model_path, **options)
            except SemantifyError as exc:
                rows.append({"model": entry.name, "variant": dict(options), "status": "error", "files": [],
                             "missing": [str(exc)]})
                continue
            missing = [s.message() for s in statuses if not s.found]
            rows.append({
                "model": entry.name,
                "variant": dict(options),
                "status": "no files needed" if not statuses else "found" if not missing else "missing",
                "files": [{"label": s.label, "path": str(s.path) if s.path else None,
                           "looked_for": list(getattr(s, "names", ())), "homepage": s.homepage} for s in statuses],
                "missing": missing,
            })
    return rows


def models_command(
    model_path: Annotated[
        str | None,
        typer.Option("--model-path", help="A folder (or file) to look in first, before $SEMANTIFY_MODEL_DIR and the user data folder."),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON for scripts.")] = False,
) -> None:
    """Show, for each registered model, whether its files were found and where (or what is missing)."""
    from semantify.models.paths import search_dirs

    rows = model_rows(model_path)
    if as_json:
        folders = [{"path": str(p), "source": s} for p, s in search_dirs(model_path)]
        typer.echo(json.dumps({"search_folders": folders, "models": rows}, indent=2))
        return
    from rich.table import Table

    from semantify.commands._options import table_console

    table = Table("model", "variant", "status", "where / what is missing")
    for r in rows:
        variant = ", ".join(f"{k}={v}" for k, v in r["variant"].items())
        if r["status"] == "found":
            status, where = "[green]found[/]", "\n".join(f["path"] for f in r["files"])
        elif r["status"] == "missing":
            status = "[red]missing[/]"
            where = "\n".join(
                f"{', '.join(f['looked_for'][:3])}{' …' if len(f['looked_for']) > 3 else ''} — get it from https://{f['homepage']}"
                for f in r["files"] if f["path"] is None
            )
        elif r["status"] == "error":
            status, where = "[red]error[/]", "\n".join(r["missing"])
        else:
            status, where = r["status"], ""
        table.add_row(r["model"], variant, status, where)
    console = table_console()
    console.print(table)
    console.print("looked in: " + "; ".join(f"{p} ({s})" for p, s in search_dirs(model_path)))


def register(app: typer.Typer) -> None:
    app.command("models")(models_command)
