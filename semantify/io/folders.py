"""Output folders: what ``--overwrite`` may replace, replacing without a gap, one run per folder.

- :func:`check_replaceable`: ``--overwrite`` replaces only a folder semantify wrote: its marker
  file (a bundle's ``mapper.json``, an evaluation's ``evaluation.json``), every file semantify
  always writes there, and nothing else (:func:`foreign_entry`; a hidden file is a user's). A
  dataset, a user's folder, a file, a link, or a bundle with a user's file added is refused in
  one line; nothing is deleted.
- :func:`recover`: :func:`semantify.io.atomic.replace_dir` swaps a new folder in atomically where
  the file system can; elsewhere it sets the old one aside first, and a run killed right then
  leaves it there. Every reader and writer of the path calls :func:`recover`, which puts it
  back, so the path is never found empty; only writers delete leftovers, and only semantify's.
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
from semantify.io.atomic import TEMP_MARK, aside_paths, is_temp

#: marker file, its ``format``, the other files it always writes, and the other names it may write
KINDS: dict[str, tuple[str, str, tuple[str, ...], tuple[str, ...]]] = {
    "bundle": ("mapper.json", "semantify-bundle", ("mapper.safetensors",),
               ("selection.json", "training.png", "correlation.png", "clusters.png", "evaluation")),
    "evaluation": ("evaluation.json", "semantify-evaluation", (), ("coverage.png", "fidelity.png")),
    "page": ("semantify-page.json", "semantify-web-page", ("index.html", "page.js", "data.js"),
             ("model.js", "runtime.js", "THIRD-PARTY-NOTICES.txt")),
}
#: an entry of a semantify folder that is itself a semantify folder of this kind
SUBFOLDERS = {"evaluation": "evaluation"}
LOCK_SUFFIX = ".semantify-lock"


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


def _transient(name: str, known: set[str]) -> bool:
    """A name only semantify makes beside one of its own entries while it writes: a temporary
    name (``.NAME.tmp-PID-XXXX``) or a lock (``.NAME.semantify-lock``) of a known ``NAME``."""
    if not name.startswith("."):
        return False
    if name.endswith(LOCK_SUFFIX):
        return name[1:-len(LOCK_SUFFIX)] in known
    base, mark, _rest = name[1:].partition(TEMP_MARK)
    return bool(mark) and base in known


def foreign_entry(path: Path, kind: str, complete: bool = True) -> str | None:
    """Why ``path`` is not wholly a ``kind`` folder semantify wrote, or None when it is.

    A marker file alone proves nothing (it may be copied into a user's folder): the folder must
    hold the marker and every file semantify always writes there, each a regular file (no link),
    and nothing else: no other name, no hidden file (a user's), a subfolder only where semantify
    writes one, itself checked the same way. ``complete=False`` checks a folder a killed run was
    filling (a temporary one): only semantify's names, but not all of them, and no marker needed.
    """
    marker, _fmt, required, optional = KINDS[kind]
    if path.is_symlink() or not path.is_dir():
        return f"{str(path)!r} is not a folder"
    if complete and folder_kind(path) != kind:
        return f"{str(path)!r} is not {_a(kind)} (it has no {marker} written by semantify)"
    known = {marker, *required, *optional}
    names = {p.name for p in path.iterdir()}
    for name in sorted(names):
        entry = path / name
        if name in SUBFOLDERS and name in known:
            if not entry.is_symlink() and entry.is_dir() and foreign_entry(entry, SUBFOLDERS[name]) is None:
                continue
            return f"{str(entry)!r} is not {_a(SUBFOLDERS[name])} folder semantify wrote"
        if name in known or _transient(name, known):
            if entry.is_symlink() or not entry.is_file():
                return f"{str(entry)!r} is not a regular file semantify wrote"
            continue
        return f"{str(path)!r} holds {name!r}, which semantify did not write there"
    missing = [name for name in required if name not in names] if complete else []
    if missing:
        return f"{str(path)!r} has no {missing[0]}, which semantify always writes there"
    return None


def check_replaceable(path: Path, kind: str, option: str = "--overwrite") -> None:
    """Raise :class:`InputError` unless ``path`` is absent, an empty folder (no entry at all,
    hidden ones included), or a ``kind`` folder semantify wrote (:func:`foreign_entry`)."""
    path = Path(path)
    recover(path, kind)
    if not path.exists() and not path.is_symlink():
        return
    keep = f"choose another --out, or move {str(path)!r} away yourself"
    only = f"{option} replaces only {_a(kind)} semantify wrote"
    if path.is_symlink() or not path.is_dir():
        raise InputError(f"{str(path)!r} is a file or a link, not {_a(kind)} folder; {only}; {keep}")
    if not any(True for _ in path.iterdir()):
        return
    found = folder_kind(path)
    if found not in (kind, None):
        raise InputError(f"{str(path)!r} is {_a(found)}; {only}; {keep}")
    problem = foreign_entry(path, kind)
    if problem is not None:
        raise InputError(f"{problem}; {option} would delete it; {only}; {keep}")


# --------------------------------------------------------------------------------------------
# Undoing a replacement that was killed half-way
# --------------------------------------------------------------------------------------------
def recover(final: Path, kind: str, delete: bool = True) -> None:
    """Undo a replacement that was killed half-way: an old ``kind`` folder set aside
    (``.NAME.old-PID``, wholly semantify's) comes back when the path is missing. Writers
    (``delete``) also remove such leftovers of finished replacements; readers never delete.
    Anything else with a like name (a user's folder) is left alone."""
    final = Path(final)
    asides = [a for a in aside_paths(final) if foreign_entry(a, kind) is None]
    if not asides or _held_elsewhere(final):  # a replacement running now is not half-done
        return
    if not final.exists() and not final.is_symlink():
        os.replace(asides[-1], final)
        asides = asides[:-1]
    if delete:
        for aside in asides:
            shutil.rmtree(aside, ignore_errors=True)


# --------------------------------------------------------------------------------------------
# One run per folder
# --------------------------------------------------------------------------------------------
def remove_stale_writes(final: Path, kind: str) -> None:
    """Remove the temporary folders a killed run left beside ``final`` while it wrote a ``kind``
    folder, each holding only names semantify writes there. Call it holding :func:`folder_lock`."""
    for stale in final.parent.glob(f".{final.name}{TEMP_MARK}*"):
        if is_temp(stale.name) and foreign_entry(stale, kind, complete=False) is None:
            shutil.rmtree(stale, ignore_errors=True)


class FolderBusyError(InputError):
    """Another process is writing the same output folder."""


def lock_path(folder: Path) -> Path:
    """The lock file of an output folder: beside it, so it outlives the folder's replacement."""
    folder = Path(folder).expanduser().absolute()
    return folder.with_name(f".{folder.name}{LOCK_SUFFIX}")


def _holder(path: Path) -> str:
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
        try:
            info = json.loads(os.read(fd, 4096).decode("utf-8"))
        finally:
            os.close(fd)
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
    try:  # never through a link, never blocking on a FIFO
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        return False
    except OSError:
        return True
    finally:
        os.close(fd)


def _open_lock(path: Path) -> int:
    """The lock file, made exclusively when absent (``O_EXCL``), never through a link (``O_NOFOLLOW``),
    and only a regular file: a link, a FIFO or a device placed at the lock path is refused
    (opened without blocking), so a run can neither write through it nor hang on it."""
    import stat

    flags = os.O_RDWR | os.O_NOFOLLOW | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0)
    fix = "it is not semantify's lock; remove it (or choose another --out)"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(path, flags | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            fd = os.open(path, flags)  # a lock a finished or killed run left: flock decides
    except OSError as exc:
        if path.is_symlink():
            raise InputError(f"the lock path {path} is a symbolic link; {fix}") from None
        raise InputError(f"cannot create the lock file {path} ({exc.strerror or exc}); "
                         f"check that {path.parent} is writable, or choose another --out") from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise InputError(f"the lock path {path} is not a regular file; {fix}")
    return fd


@contextlib.contextmanager
def folder_lock(folder: str | Path) -> Iterator[Path]:
    """Hold the lock of ``folder`` for a ``with`` block; :class:`FolderBusyError` if it is held."""
    import fcntl

    path = lock_path(Path(folder))
    if path in _HELD:  # already held by this process (a library call inside a command): nothing to do
        yield path
        return
    while True:
        fd = _open_lock(path)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise FolderBusyError(
                f"{str(Path(folder))!r} is being written by {_holder(path)}; wait for it to finish "
                "(or stop it), or choose another --out"
            ) from None
        try:  # the file may have been removed and made again by another run meanwhile
            same = os.fstat(fd).st_ino == os.lstat(path).st_ino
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
            if os.lstat(path).st_ino == os.fstat(fd).st_ino:  # ours still: never another run's, never a link
                os.unlink(path)
        os.close(fd)

