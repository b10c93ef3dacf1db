"""Atomic writes: a file appears whole under its name or not at all.

Everything Semantify writes goes to a temporary name in the destination folder first and is
then renamed over the final name (``os.replace``), so a crash or a kill leaves no half-written
file under a name a user or a resumed run would trust.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from semantify.errors import InputError


def write_bytes(path: str | Path, data: bytes, overwrite: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically; an existing file is an :class:`InputError` unless ``overwrite``."""
    path = Path(path).expanduser()
    if path.exists() and not overwrite:
        raise InputError(f"{str(path)!r} already exists; choose another name or pass --force to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_json(path: str | Path, document: Mapping[str, Any], overwrite: bool = True) -> Path:
    """Write a JSON document (indented, UTF-8) atomically."""
    text = json.dumps(document, indent=2, ensure_ascii=False) + "\n"
    return write_bytes(path, text.encode("utf-8"), overwrite)
