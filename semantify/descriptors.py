"""Descriptor lists: preset names from the registry, or a user's file.

A text file has one descriptor a line; ``#`` starts a comment; blank lines are skipped. A
``.json`` file holds a :class:`~semantify.interfaces.DescriptorSet`, as its ``to_json()`` writes
it (see "Descriptor files" in ``docs/selection.md``).
Wherever a preset name is accepted, a path to such a file works too.
"""

from __future__ import annotations

import json
from pathlib import Path

from semantify.errors import DescriptorSetError, UnknownNameError
from semantify.interfaces import DescriptorSet


def read_descriptor_file(path: str | Path) -> DescriptorSet:
    """Read a text or JSON descriptor file; problems raise :class:`DescriptorSetError` naming the line."""
    path = Path(path).expanduser()
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DescriptorSetError(f"descriptor file {str(path)!r} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DescriptorSetError(f"cannot read descriptor file {str(path)!r}: {exc}") from None
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise DescriptorSetError(f"descriptor file {str(path)!r} is not valid JSON: {exc}") from None
        if isinstance(data, list):
            data = {"descriptors": data}
        if not isinstance(data, dict):
            raise DescriptorSetError(f"descriptor file {str(path)!r} must hold an object or a list")
        return DescriptorSet.from_json(data, name=data.get("name") or path.stem)
    words: list[str] = []
    lines: dict[str, int] = {}
    for number, raw in enumerate(text.splitlines(), start=1):
        word = " ".join(raw.split("#", 1)[0].split())
        if not word:
            continue
        key = word.lower()
        if key in lines:
            raise DescriptorSetError(
                f"{path}:{number}: {word!r} already appears on line {lines[key]}; keep one"
            )
        lines[key] = number
        words.append(word)
    if not words:
        raise DescriptorSetError(f"descriptor file {str(path)!r} has no descriptors; write one a line")
    return DescriptorSet(name=path.stem, descriptors=tuple(words))


def looks_like_path(value: str) -> bool:
    return any(sep in value for sep in ("/", "\\")) or value.lower().endswith((".txt", ".json")) or Path(value).expanduser().is_file()


def get_descriptor_set(name_or_path: str) -> DescriptorSet:
    """A registered preset by name, or a descriptor file by path."""
    from semantify.plugins import registry

    reg = registry("descriptor_set")
    if name_or_path in reg:
        result = reg.create(name_or_path)
        if not isinstance(result, DescriptorSet):
            raise DescriptorSetError(f"descriptor set {name_or_path!r} did not load as a DescriptorSet")
        return result
    if looks_like_path(name_or_path):
        return read_descriptor_file(name_or_path)
    raise UnknownNameError(reg.unknown_message(name_or_path) + "; or give a path to a text file, one descriptor a line")


def parse_descriptor_list(value: str) -> DescriptorSet:
    """A preset, a file, or a comma-separated list typed on the command line."""
    if "," in value and not looks_like_path(value):
        words = tuple(" ".join(w.split()) for w in value.split(","))
        return DescriptorSet(name="command line", descriptors=words)
    return get_descriptor_set(value)
