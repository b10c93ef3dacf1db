"""Atomic writes: a file or folder appears whole under its name or not at all.

Everything Semantify writes goes to a temporary name in the destination folder first and is
then renamed over the final name (``os.replace``), so a crash or a kill leaves no half-written
file under a name a user or a resumed run would trust. Every temporary name has one pattern,
``.<name>.tmp-<pid>-<random>`` (:func:`temp_path`), which is what :func:`remove_stale_temps`
recognises and removes when a run resumes in a folder a killed run left.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import os
import re
import secrets
import shutil
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from semantify.errors import InputError

#: what every temporary name contains (after a leading dot and the final name)
TEMP_MARK = ".tmp-"
#: what a folder set aside during a replacement contains (never a temporary name: see replace_dir)
ASIDE = ".old-"


def current_umask() -> int:
    """The process's umask, read without changing it where the system tells it (Linux)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def as_umask_allows(path: Path, folder: bool = False) -> None:
    """Give a file (0666) or folder (0777) made by ``mkstemp``/``mkdtemp`` (0600/0700) the mode a
    plain ``open``/``mkdir`` would give it under the user's umask."""
    os.chmod(path, (0o777 if folder else 0o666) & ~current_umask())


def temp_path(path: str | Path) -> Path:
    """A temporary name beside ``path``, unique to this process and call."""
    path = Path(path)
    return path.with_name(f".{path.name}{TEMP_MARK}{os.getpid()}-{secrets.token_hex(4)}")


_TEMP_NAME = re.compile(r"\..+" + re.escape(TEMP_MARK) + r"[0-9]+(-[0-9A-Za-z_]+)?")


def is_temp(name: str) -> bool:
    """Whether a file name is one of :func:`temp_path`'s (or :func:`temp_dir`'s): exactly their
    pattern, so a user's ``.notes.tmp-old`` is never taken for one."""
    return _TEMP_NAME.fullmatch(name) is not None


def check_new(path: Path, overwrite: bool) -> None:
    if path.is_dir():  # writing a file never replaces a folder
        raise InputError(f"{str(path)!r} is a folder; give a file name, e.g. {str(path / ('out' + path.suffix))!r}")
    if path.exists() and not overwrite:
        raise InputError(f"{str(path)!r} already exists; choose another name or pass --force to replace it")


def check_writable(path: str | Path, option: str = "", folder: bool = False) -> None:
    """An :class:`InputError` now, before any work, when ``path`` (a file, or with ``folder`` a
    folder) could not be written later: a folder where a file goes or the reverse, a file where a
    parent folder must be, or a nearest existing folder this process cannot create files in
    (tried with a nameless temporary file, so root on a read-only or virtual file system is
    refused too). ``option`` names the flag in the message (``--out``)."""
    from semantify.io.schema import path_too_long, shown_path

    p = Path(path).expanduser()
    flag = f"{option} " if option else ""
    too_long = path_too_long(p)
    if too_long:
        raise InputError(f"cannot write {flag}{shown_path(p)}: it {too_long}; give a shorter path")
    if folder and p.exists() and not p.is_dir():
        raise InputError(f"{flag}{str(p)!r} is a file; give a folder")
    if not folder and p.is_dir():
        raise InputError(f"{flag}{str(p)!r} is a folder; give a file name, e.g. {str(p / ('out' + p.suffix))!r}")
    base = p if folder and p.is_dir() else p.parent
    while not base.exists() and base != base.parent:
        base = base.parent
    if not base.is_dir():
        raise InputError(f"cannot write {flag}{str(p)!r}: {str(base)!r} is a file, not a folder")
    try:
        with tempfile.TemporaryFile(dir=base):
            pass
    except OSError as exc:  # the probe's own name says nothing to a user: name the folder
        reason = (exc.strerror or type(exc).__name__).lower()
        raise InputError(f"cannot write {flag}{str(p)!r}: {str(base)!r} refuses new files ({reason})") from None


def write_error(exc: OSError, path: Path) -> InputError:
    """An OSError while writing ``path`` as one line naming it and the fix (a full disk, a parent
    that is a file, a read-only or special file system such as /proc)."""
    path = Path(path)
    fix = "choose another --out"
    if exc.errno == errno.ENOSPC or exc.errno == getattr(errno, "EDQUOT", -1):
        return InputError(f"cannot write {path}: the disk is full; free some space or {fix}")
    if exc.errno in (errno.ENOTDIR, errno.EEXIST):
        parent = next((p for p in (path, *path.parents) if p.exists() and not p.is_dir()), path.parent)
        return InputError(f"cannot write {path}: {parent} is a file, not a folder; {fix}")
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return InputError(f"cannot write {path}: {exc.strerror} (no permission, or a read-only file system); {fix}")
    return InputError(f"cannot write {path}: {exc.strerror or type(exc).__name__}; {fix}")


def make_parent(path: Path) -> None:
    """``path``'s folder, made when missing; a failure is one line (:func:`write_error`)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise write_error(exc, path) from None


@contextmanager
def atomic_path(path: str | Path, overwrite: bool = True) -> Iterator[Path]:
    """Yield a temporary path to write to; on success it replaces ``path``, on error it is removed.
    A file system that refuses the write (permission, read-only, full) is one :class:`InputError`
    line naming the path.

    For writers that want a file name (``np.savez``, ``PIL.Image.save`` with ``format=``,
    ``matplotlib``'s ``savefig`` with ``format=``): the temporary name has no useful suffix.
    """
    path = Path(path).expanduser()
    check_new(path, overwrite)
    make_parent(path)
    tmp = temp_path(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as exc:  # a full disk, a file system that refuses: one line, nothing half-written
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        raise write_error(exc, path) from None
    except BaseException:
        with contextlib.suppress(OSError):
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
    """Write a JSON document (indented, one final newline) atomically; NaN or infinity, which
    JSON lacks, is an :class:`InputError` and nothing is written."""
    try:
        text = json.dumps(document, indent=2, ensure_ascii=ensure_ascii, allow_nan=False) + "\n"
    except ValueError:
        raise InputError(f"{str(path)!r} would hold NaN or infinite numbers, which are not JSON; nothing was written") from None
    return write_text(path, text, overwrite)


def copy_file(src: str | Path, dst: str | Path) -> Path:
    """Copy ``src`` to ``dst`` atomically (replacing ``dst``)."""
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)
    return Path(dst)


def temp_dir(final: str | Path) -> Path:
    """A new empty folder beside ``final`` with a temporary name, to fill and then :func:`replace_dir`."""
    final = Path(final)
    make_parent(final)
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}{TEMP_MARK}{os.getpid()}-", dir=final.parent))
    except OSError as exc:
        raise write_error(exc, final) from None
    as_umask_allows(tmp, folder=True)  # mkdtemp makes 0700; the folder is as any other the user makes
    return tmp


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.EXDEV):
        return False
    raise OSError(err, os.strerror(err), str(b))


def aside_paths(final: Path) -> list[Path]:
    """Folders :func:`replace_dir` set aside for ``final`` (``.NAME.old-PID``, PID digits only)."""
    if not final.parent.is_dir():
        return []
    prefix = f".{final.name}{ASIDE}"
    return sorted(p for p in final.parent.glob(f"{prefix}*") if p.name[len(prefix):].isdigit())


def replace_dir(tmp: Path, final: Path) -> None:
    """Move the finished folder ``tmp`` to ``final``; an old ``final`` is replaced without a moment
    when the path is missing: in one atomic exchange where the file system has it (Linux
    ``renameat2(RENAME_EXCHANGE)``); elsewhere the old folder is renamed aside (``.NAME.old-PID``,
    not a temporary name, so no clean-up deletes it), the new one renamed in, and the old one
    deleted. A run killed between those two renames leaves the old folder aside, and
    :func:`semantify.io.folders.recover` puts it back (or, in a later writer, deletes it once it
    is sure the folder is wholly semantify's)."""
    tmp, final = Path(tmp), Path(final)
    if not final.exists():
        os.replace(tmp, final)
    elif _exchange(tmp, final):  # final now holds the new folder, tmp the old one
        shutil.rmtree(tmp, ignore_errors=True)
    else:
        aside = final.with_name(f".{final.name}{ASIDE}{os.getpid()}")
        os.replace(final, aside)
        os.replace(tmp, final)
        shutil.rmtree(aside, ignore_errors=True)  # only its own: others' go through folders.recover


@contextmanager
def atomic_dir(final: str | Path) -> Iterator[Path]:
    """Yield a temporary folder to fill; on success it replaces ``final``, on error it is removed."""
    final = Path(final)
    tmp = temp_dir(final)
    try:
        yield tmp
        replace_dir(tmp, final)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise write_error(exc, final) from None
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
