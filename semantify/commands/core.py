"""``semantify plugins`` and ``semantify descriptors``: what is installed and what it offers."""

from __future__ import annotations

import json
from typing import Annotated

import typer

KIND_LABELS = {"model": "model", "renderer": "renderer", "scorer": "scorer", "descriptor_set": "descriptors"}


def plugin_rows() -> list[dict]:
    """One row per registered name, plus one per plugin that failed to load."""
    from semantify.plugins import get_plugins

    plugins = get_plugins()
    registries = plugins.registries()
    rows = []
    for kind, reg in registries.items():
        for entry in reg:
            info = plugins.info.get(entry.plugin)
            rows.append(
                {
                    "kind": KIND_LABELS[kind],
                    "name": entry.name,
                    "plugin": entry.plugin,
                    "distribution": info.distribution if info else "?",
                    "version": info.version if info else "?",
                    "status": "ok" if info is None or info.error is None else "error",
                    "error": None if info is None else info.error,
                    "summary": entry.summary,
                }
            )
    for info in plugins.info.values():
        if info.error is not None:
            rows.append(
                {
                    "kind": "plugin",
                    "name": info.name,
                    "plugin": info.name,
                    "distribution": info.distribution,
                    "version": info.version,
                    "status": "error",
                    "error": info.error,
                    "summary": "",
                }
            )
    return rows


def plugins_command(
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON for scripts.")] = False,
) -> None:
    """List installed plugins and what each registers (models, renderers, scorers, descriptor sets)."""
    rows = plugin_rows()
    if as_json:
        typer.echo(json.dumps({"plugins": rows}, indent=2))
        return
    from rich.table import Table

    from semantify.commands._options import table_console

    table = Table("kind", "name", "plugin", "distribution", "version", "status")
    for r in rows:
        status = "[green]ok[/]" if r["status"] == "ok" else f"[red]{r['error']}[/]"
        plugin = r["plugin"].removeprefix("semantify.default_plugins.")
        table.add_row(r["kind"], r["name"], plugin, r["distribution"], r["version"], status)
    table_console().print(table)


def descriptors_command(
    name: Annotated[
        str | None, typer.Argument(help="A preset name or a text file (one descriptor a line); omit to list presets.")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON for scripts.")] = False,
) -> None:
    """List the preset descriptor sets, or show one set (or check a descriptor file)."""
    import semantify

    if name is None:
        from semantify.plugins import registry

        entries = list(registry("descriptor_set"))
        if as_json:
            typer.echo(json.dumps([{"name": e.name, "plugin": e.plugin, "summary": e.summary} for e in entries], indent=2))
            return
        from rich.table import Table

        from semantify.commands._options import table_console

        table = Table("name", "descriptors", "models", "description")
        for e in entries:
            ds = semantify.get_descriptor_set(e.name)
            table.add_row(e.name, str(len(ds)), ", ".join(ds.models), ds.description)
        table_console().print(table)
        return
    vocabulary = _scorer_vocabulary(name)
    if vocabulary is not None:
        _print_vocabulary(name, *vocabulary, as_json=as_json)
        return
    ds = semantify.get_descriptor_set(name)
    if as_json:
        typer.echo(json.dumps(ds.to_json(), indent=2))
        return
    typer.echo(f"{ds.name}: {len(ds)} descriptors" + (f" for {', '.join(ds.models)}" if ds.models else ""))
    if ds.description:
        typer.echo(ds.description)
    chosen = set(ds.chosen)
    for word in ds.descriptors:
        typer.echo(f"  {word}" + ("  *" if word in chosen else ""))
    if chosen:
        typer.echo("* chosen by the paper's algorithm")
    if ds.templates:
        typer.echo("templates: " + " | ".join(ds.templates))
    for kind, pairs in (("antonyms", ds.antonyms), ("synonyms", ds.synonyms)):
        if pairs:
            typer.echo(f"{kind}: " + "; ".join(f"{a} / {b}" for a, b in pairs))


def _scorer_vocabulary(name: str):
    """``(words, units, definitions)`` of a registered scorer with a closed vocabulary (the
    ``measure`` scorer's measurements) when ``name`` is no descriptor preset; else None."""
    from semantify.plugins import accepted_options, build, registry

    if name in registry("descriptor_set") or name not in registry("scorer") or accepted_options("scorer", name):
        return None  # a scorer with options (CLIP's weights) is not built just to list words
    scorer = build("scorer", name)
    words = getattr(scorer, "vocabulary", None)
    if words is None:
        return None
    definitions = getattr(scorer, "definitions", None) or {}
    return tuple(words), dict(getattr(scorer, "units", None) or {}), dict(definitions)


def _print_vocabulary(name: str, words, units, definitions, as_json: bool = False) -> None:
    if as_json:
        typer.echo(json.dumps({"scorer": name, "descriptors": [
            {"name": w, "unit": units.get(w), "definition": definitions.get(w)} for w in words]}, indent=2))
        return
    typer.echo(f"{name}: {len(words)} descriptors (the {name} scorer's own; train on any of them with "
               f"--scorer {name} --descriptors \"a,b\")")
    width = max(len(w) for w in words)
    unit_width = max((len(u) for u in units.values()), default=0) + 2
    for w in words:
        unit = f"[{units[w]}]" if w in units else ""
        text = definitions.get(w, "")
        typer.echo(f"  {w.ljust(width)}  {unit.ljust(unit_width)}  {text}".rstrip())


def register(app: typer.Typer) -> None:
    app.command("plugins")(plugins_command)
    app.command("descriptors")(descriptors_command)
