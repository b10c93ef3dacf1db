"""Documentation is part of the plugin contract: every hook must have its own heading."""

from __future__ import annotations

import inspect
import re
from pathlib import Path

from semantify import hookspecs

DOCS = Path(__file__).resolve().parent.parent / "docs" / "plugins.md"


def hook_names() -> list[str]:
    return [
        name
        for name, fn in inspect.getmembers(hookspecs, inspect.isfunction)
        if hasattr(fn, "semantify_spec")
    ]


def test_every_hook_has_a_heading_in_the_plugin_docs():
    text = DOCS.read_text(encoding="utf-8")
    headings = set(re.findall(r"^###\s+(\w+)\s*$", text, flags=re.M))
    hooks = hook_names()
    assert len(hooks) >= 5
    missing = [h for h in hooks if h not in headings]
    assert not missing, f"docs/plugins.md lacks a heading for hook(s): {', '.join(missing)}"


def test_every_documented_hook_exists():
    text = DOCS.read_text(encoding="utf-8")
    section = text.split("## Hooks", 1)[1].split("## Writing a plugin", 1)[0]
    documented = re.findall(r"^###\s+(\w+)\s*$", section, flags=re.M)
    assert set(documented) == set(hook_names())
