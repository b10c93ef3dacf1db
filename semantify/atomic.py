"""Atomic writes: a file or folder appears whole under its name or not at all.

Everything Semantify writes goes to a temporary name in the destination folder first and is
then renamed over the final name (``os.replace``), so a crash or a kill leaves no half-written
file under a name a user or a resumed run would trust. Every temporary name has one pattern,
``.<name>.tmp-<pid>-<random>`` (:func:`temp_path`), which is what :func:`remove_stale_temps`
recognises and removes when a run resumes in a folder a killed run left.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from semantify.errors import InputError

#: what every temporary name contains (after a leading dot and the final name)
TEMP_MARK = ".tmp-"


def temp_path(path: str | Path) -> Path:
    """A temporary name beside ``path``, unique to this process and call."""
    path = Path(path)
    return path.with_name(f".{path.name}{TEMP_MARK}{os.getpid()}-{secrets.token_hex(4)}")


def is_temp(name: str) -> bool:
    """Whether a file name is one of :func:`temp_path`'s (or :func:`temp_dir`'s)."""
    return name.startswith(".") and TEMP_MARK in name


def check_new(path: Path, overwrite: bool) -> None:
    if path.exists() and not overwrite:
        raise InputError(f"{str(path)!r} already exists; choose another name or pass --force to replace it")


@contextmanager
def atomic_path(path: str | Path, overwrite: bool = True) -> Iterator[Path]:
    """Yield a temporary path to write to; on success it replaces ``path``, on error it is removed.

    For writers that want a file name (``np.savez``, ``PIL.Image.save`` with ``format=``,
    ``matplotlib``'s ``savefig`` with ``format=``): the temporary name has no useful suffix.
    """
    path = Path(path).expanduser()
    check_new(path, overwrite)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes(path: str | Path, data: bytes, overwrite: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically; an existing file is an :class:`InputError` unless ``overwrite``."""
    path = Path(path).expanduser()
    with atomic_path(path, overwrite) as tmp:
        tmp.write_bytes(data)
    return path


def write_text(path: str | Path, text: str, overwrite: bool = True) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    return write_bytes(path, text.encode("utf-8"), overwrite)


def write_json(path: str | Path, document: Any, overwrite: bool = True, ensure_ascii: bool = False) -> Path:
    """Write a JSON document (indented, one final newline) atomically."""
    return write_text(path, json.dumps(document, indent=2, ensure_ascii=ensure_ascii) + "\n", overwrite)


def copy_file(src: str | Path, dst: str | Path) -> Path:
    """Copy ``src`` to ``dst`` atomically (replacing ``dst``)."""
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)
    return Path(dst)


def temp_dir(final: str | Path) -> Path:
    """A new empty folder beside ``final`` with a temporary name, to fill and then :func:`replace_dir`."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{final.name}{TEMP_MARK}{os.getpid()}-", dir=final.parent))


def replace_dir(tmp: Path, final: Path) -> None:
    """Move the finished folder ``tmp`` to ``final``, replacing an old one only at the last step."""
    old = None
    if final.exists():
        old = temp_path(final)
        os.replace(final, old)
    os.replace(tmp, final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


@contextmanager
def atomic_dir(final: str | Path) -> Iterator[Path]:
    """Yield a temporary folder to fill; on success it replaces ``final``, on error it is removed."""
    final = Path(final)
    tmp = temp_dir(final)
    try:
        yield tmp
        replace_dir(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def remove_stale_temps(folder: str | Path) -> list[Path]:
    """Remove what writes that never finished left in ``folder`` (files and folders with a
    temporary name); returns what was removed. Call it only on a folder one run owns."""
    removed = []
    folder = Path(folder)
    if not folder.is_dir():
        return removed
    for p in folder.iterdir():
        if is_temp(p.name):
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            removed.append(p)
    return removed
