"""The paper's descriptor lists (and a toy list), kept as JSON files beside this module."""

from __future__ import annotations

import json
from functools import partial
from importlib import resources

from semantify.hookspecs import hookimpl
from semantify.interfaces import DescriptorSet

PACKAGE = "semantify.default_plugins.presets"


def load_preset(filename: str) -> DescriptorSet:
    """Read one preset file from the package data."""
    text = resources.files(PACKAGE).joinpath(filename).read_text(encoding="utf-8")
    return DescriptorSet.from_json(json.loads(text))


def preset_files() -> list[str]:
    return sorted(p.name for p in resources.files(PACKAGE).iterdir() if p.name.endswith(".json"))


@hookimpl
def register_descriptor_sets(register):
    for filename in preset_files():
        data = json.loads(resources.files(PACKAGE).joinpath(filename).read_text(encoding="utf-8"))
        register(data["name"], partial(load_preset, filename), summary=data.get("description", ""))
