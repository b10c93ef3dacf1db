"""Output folders: what ``--overwrite`` may replace, replacing without a gap, one run per folder.

- :func:`check_replaceable`: ``--overwrite`` replaces only a folder semantify wrote, recognised
  by its marker file (a bundle's ``mapper.json``, an evaluation's ``evaluation.json``) and
  holding nothing but what semantify writes there. A dataset, a user's folder, a file, or a
  bundle with a user's file added is refused in one line; nothing is deleted.
- :func:`recover`: :func:`semantify.io.atomic.replace_dir` swaps a new folder in atomically where
  the file system can; elsewhere it sets the old one aside first, and a run killed right then
  leaves it there. Every reader and writer of the path calls :func:`recover`, which puts it
  back, so the path is never found empty.
- :func:`folder_lock`: one run per output folder. A second run is told which process holds it;
  a lock left by a process that died is taken over (the kernel drops a dead process's lock).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from semantify.errors import InputError
from semantify.io.atomic import aside_paths

#: marker file, its ``format``, and the other names semantify writes in such a folder
KINDS: dict[str, tuple[str, str, tuple[str, ...]]] = {
    "bundle": ("mapper.json", "semantify-bundle",
               ("mapper.safetensors", "selection.json", "training.png", "correlation.png", "clusters.png", "evaluation")),
    "evaluation": ("evaluation.json", "semantify-evaluation", ("coverage.png",)),
}


def folder_kind(path: Path) -> str | None:
    """``"bundle"``, ``"evaluation"``, ``"dataset"`` or ``"selection"`` when ``path`` holds that
    semantify folder's marker file (with the right ``format``), else None."""
    markers = {**{k: v[:2] for k, v in KINDS.items()}, "dataset": ("manifest.json", "semantify-dataset"),
               "selection": ("selection.json", "semantify-selection")}
    for kind, (name, fmt) in markers.items():
        marker = path / name
        if marker.is_file() and not marker.is_symlink():
            try:
                with open(marker, "rb") as fh:
                    head = fh.read(1 << 16).decode("utf-8", "replace")
            except OSError:
                continue
            if f'"format": "{fmt}"' in head or f'"format":"{fmt}"' in head:
                return kind
    return None


def _a(word: str) -> str:
    return f"{'an' if word[0] in 'aeiou' else 'a'} {word}"


def check_replaceable(path: Path, kind: str, option: str = "--overwrite") -> None:
    """Raise :class:`InputError` unless ``path`` is absent, an empty folder, or a ``kind`` folder
    semantify wrote (its marker, and no entry semantify does not write there)."""
    path = Path(path)
    recover(path)
    if not path.exists() and not path.is_symlink():
        return
    marker, _fmt, others = KINDS[kind]
    keep = f"choose another --out, or move {str(path)!r} away yourself"
    only = f"{option} replaces only {_a(kind)} semantify wrote"
    if path.is_symlink() or not path.is_dir():
        raise InputError(f"{str(path)!r} is a file, not {_a(kind)} folder; {only}; {keep}")
    entries = sorted(p.name for p in path.iterdir() if not p.name.startswith("."))
    if not entries:
        return
    found = folder_kind(path)
    if found != kind:
        what = _a(found) if found else f"not {_a(kind)} (it has no {marker} written by semantify)"
        raise InputError(f"{str(path)!r} is {what}; {only}; {keep}")
    foreign = [name for name in entries if name != marker and name not in others]
    if foreign:
        raise InputError(
            f"{str(path)!r} holds {foreign[0]!r}, which semantify did not write there; {option} would delete it; {keep}"
        )


# --------------------------------------------------------------------------------------------
# Undoing a replacement that was killed half-way
# --------------------------------------------------------------------------------------------
def recover(final: Path) -> None:
    """Undo a replacement that was killed half-way: an old folder set aside comes back when the
    path is missing; leftovers of finished replacements are deleted."""
    final = Path(final)
    asides = aside_paths(final)
    if not asides or _held_elsewhere(final):  # a replacement running now is not half-done
        return
    if not final.exists():
        os.replace(asides[-1], final)
        asides = asides[:-1]
    for aside in asides:
        shutil.rmtree(aside, ignore_errors=True)


# --------------------------------------------------------------------------------------------
# One run per folder
# --------------------------------------------------------------------------------------------
class FolderBusyError(InputError):
    """Another process is writing the same output folder."""


def lock_path(folder: Path) -> Path:
    """The lock file of an output folder: beside it, so it outlives the folder's replacement."""
    folder = Path(folder).expanduser().absolute()
    return folder.with_name(f".{folder.name}.semantify-lock")


def _holder(path: Path) -> str:
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
        since = time.strftime("%H:%M:%S", time.localtime(float(info.get("since", 0))))
        return f"process {int(info['pid'])} on {info.get('host', '?')} (since {since}: {info.get('command', '?')})"
    except (OSError, ValueError, KeyError, TypeError):
        return "another process"


_HELD: set[Path] = set()  # lock files this process holds


def _held_elsewhere(folder: Path) -> bool:
    import fcntl

    path = lock_path(folder)
    if path in _HELD:
        return False
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        return False
    except OSError:
        return True
    finally:
        os.close(fd)


@contextlib.contextmanager
def folder_lock(folder: str | Path) -> Iterator[Path]:
    """Hold the lock of ``folder`` for a ``with`` block; :class:`FolderBusyError` if it is held."""
    import fcntl

    path = lock_path(Path(folder))
    if path in _HELD:  # already held by this process (a library call inside a command): nothing to do
        yield path
        return
    while True:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as exc:
            raise InputError(f"cannot create the lock file {path} ({exc.strerror or exc}); "
                             f"check that {path.parent} is writable, or choose another --out") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise FolderBusyError(
                f"{str(Path(folder))!r} is being written by {_holder(path)}; wait for it to finish "
                "(or stop it), or choose another --out"
            ) from None
        try:  # the file may have been removed and made again by another run meanwhile
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        info = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.time(),
                "command": " ".join(Path(sys.argv[0]).name if i == 0 else a for i, a in enumerate(sys.argv))[:200]}
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps(info).encode("utf-8"))
        _HELD.add(path)
        yield path
    finally:
        _HELD.discard(path)
        with contextlib.suppress(OSError):
            os.unlink(path)
        os.close(fd)

