"""Documentation is part of the plugin contract: every hook has its own heading in
``docs/plugins.md``, written as its full signature (``### register_models(register)``), and the
signature of the callback it passes (``register(name, factory, summary="", **extra)``) appears
there too, so the docs cannot fall behind the hook specifications."""

from __future__ import annotations

import inspect
import re
from pathlib import Path

from semantify import hookspecs

DOCS = Path(__file__).resolve().parent.parent / "docs" / "plugins.md"
HEADING = re.compile(r"^###\s+(\w+)(\(.*\))?\s*$", flags=re.M)


def hooks() -> dict[str, object]:
    return {
        name: fn
        for name, fn in inspect.getmembers(hookspecs, inspect.isfunction)
        if hasattr(fn, "semantify_spec")
    }


def signature(fn) -> str:
    return f"{fn.__name__}{inspect.signature(fn)}"


def callback_signatures(fn) -> list[str]:
    """What the hook's docstring says of its callback arguments: ``:param x: callback ``sig`` ``."""
    return re.findall(r":param \w+: callback ``([^`]+)``", inspect.getdoc(fn) or "")


def test_every_hook_has_a_heading_in_the_plugin_docs():
    text = DOCS.read_text(encoding="utf-8")
    headings = {name for name, _ in HEADING.findall(text)}
    names = list(hooks())
    assert len(names) >= 5
    missing = [h for h in names if h not in headings]
    assert not missing, f"docs/plugins.md lacks a heading for hook(s): {', '.join(missing)}"


def test_every_hook_heading_is_its_full_signature():
    text = DOCS.read_text(encoding="utf-8")
    written = {name: f"{name}{args}" for name, args in HEADING.findall(text)}
    wrong = [f"{written.get(n)!r} should be {signature(fn)!r}" for n, fn in hooks().items() if written.get(n) != signature(fn)]
    assert not wrong, "docs/plugins.md: " + "; ".join(wrong)


def test_every_callback_signature_is_in_the_plugin_docs():
    text = DOCS.read_text(encoding="utf-8")
    callbacks = {sig for fn in hooks().values() for sig in callback_signatures(fn)}
    assert 'register(name, factory, summary="", **extra)' in callbacks
    missing = sorted(sig for sig in callbacks if sig not in text)
    assert not missing, f"docs/plugins.md lacks the callback signature(s): {', '.join(missing)}"


def test_every_documented_hook_exists():
    text = DOCS.read_text(encoding="utf-8")
    section = text.split("## Hooks", 1)[1].split("## Writing a plugin", 1)[0]
    documented = [name for name, _ in HEADING.findall(section)]
    assert set(documented) == set(hooks())
