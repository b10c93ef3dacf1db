"""Descriptor lists: preset names from the registry, or a user's file.

A text file has one descriptor a line; ``#`` starts a comment; blank lines are skipped. A
``.json`` file holds a :class:`~semantify.interfaces.DescriptorSet`, as its ``to_json()`` writes
it (see "Descriptor files" in ``docs/selection.md``).
Wherever a preset name is accepted, a path to such a file works too.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from semantify.errors import DescriptorSetError, UnknownNameError
from semantify.interfaces import DescriptorSet


def read_descriptor_file(path: str | Path) -> DescriptorSet:
    """Read a text or JSON descriptor file; problems raise :class:`DescriptorSetError` naming the line."""
    from semantify.io.schema import (
        DESCRIPTOR_SET,
        MAX_JSON_BYTES,
        invisible_character,
        read_bytes,
        read_json,
        validate,
    )

    path = Path(path).expanduser()
    fix = "fix the file (one descriptor a line, or a JSON list)"
    if path.suffix.lower() == ".json":
        data = read_json(path, DescriptorSetError, fix, "descriptor file")
        if isinstance(data, list):
            data = {"descriptors": data}
        if not isinstance(data, dict):
            raise DescriptorSetError(f"descriptor file {str(path)!r} must hold an object or a list")
        data = validate(data, DESCRIPTOR_SET, str(path), DescriptorSetError, fix)
        return DescriptorSet.from_json(data, name=data.get("name") or path.stem)
    raw = read_bytes(path, DescriptorSetError, "descriptor file", MAX_JSON_BYTES + 1)  # a regular file only
    if len(raw) > MAX_JSON_BYTES:
        raise DescriptorSetError(f"descriptor file {str(path)!r} is larger than {MAX_JSON_BYTES >> 20} MB; "
                                 "give a list of words, one a line")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise DescriptorSetError(f"descriptor file {str(path)!r} is not UTF-8 text (invalid byte at offset {exc.start})") from None
    words: list[str] = []
    lines: dict[str, int] = {}
    for number, raw in enumerate(text.removeprefix("\ufeff").split("\n"), start=1):
        line = raw.removesuffix("\r").split("#", 1)[0]
        bad = invisible_character(line.replace("\t", " "))
        if bad is not None:
            raise DescriptorSetError(f"{path}:{number}: {line.strip()!r} holds {bad}; write printable text only")
        word = " ".join(line.split())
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
    # os.path.isfile, not Path.is_file: a comma list longer than a file name may be is not an OSError
    return any(sep in value for sep in ("/", "\\")) or value.lower().endswith((".txt", ".json")) or os.path.isfile(os.path.expanduser(value))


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
    """A preset, a file, a comma-separated list, or one descriptor typed on the command line.

    A single word that is neither a preset nor a file is that one descriptor (``tall``), unless
    it is close to a preset's name (a typo of ``smplx-male`` is an error that suggests it).
    """
    import difflib

    from semantify.plugins import registry

    def clean(word: str) -> str:  # runs of spaces become one; invisible characters stay (and are refused)
        return re.sub(r"[ \t]+", " ", word).strip(" \t")

    if "," in value and not looks_like_path(value):
        return DescriptorSet(name="command line", descriptors=tuple(clean(w) for w in value.split(",")))
    presets = registry("descriptor_set")
    if value in presets or looks_like_path(value) or difflib.get_close_matches(value, presets.names(), n=1, cutoff=0.8):
        return get_descriptor_set(value)
    return DescriptorSet(name="command line", descriptors=(clean(value),))
