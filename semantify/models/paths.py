"""Where official model files are looked for, and the one-line message when they are missing.

Order: the ``model_path`` given (``--model-path``; a folder, or the file itself), then the
folder in ``SEMANTIFY_MODEL_DIR``, then the per-user data folder
(``platformdirs.user_data_dir("semantify") / "models"``, e.g. ``~/.local/share/semantify/models``).
In each folder a file may sit at the top, or in the layout of the ``smplx`` package
(``smplx/SMPLX_NEUTRAL.npz``, ``models/smplx/...``, ``smpl/...``, ``flame/...``). Names are
matched without regard to case (``basicModel_...`` and ``basicmodel_...`` both work).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

ENV_VAR = "SEMANTIFY_MODEL_DIR"


def user_model_dir() -> Path:
    """The per-user folder for model files."""
    import platformdirs

    return Path(platformdirs.user_data_dir("semantify")) / "models"


def search_dirs(model_path: str | os.PathLike | None = None) -> list[tuple[Path, str]]:
    """``(folder, where it came from)`` in lookup order; a ``model_path`` file counts as its folder."""
    dirs: list[tuple[Path, str]] = []
    if model_path:
        p = Path(model_path).expanduser()
        dirs.append((p.parent if p.is_file() else p, "--model-path"))
    env = os.environ.get(ENV_VAR, "").strip()
    if env:
        dirs.append((Path(env).expanduser(), ENV_VAR))
    dirs.append((user_model_dir(), "user data folder"))
    return dirs


def _match(folder: Path, relative: str) -> Path | None:
    """``folder / relative`` matched case-insensitively, part by part."""
    current = folder
    for part in Path(relative).parts:
        exact = current / part
        if exact.exists():
            current = exact
            continue
        try:
            names = {p.name.lower(): p for p in current.iterdir()}
        except OSError:
            return None
        hit = names.get(part.lower())
        if hit is None:
            return None
        current = hit
    return current if current.is_file() else None


@dataclass(frozen=True)
class FileStatus:
    """Whether one required model file was found, and where it was looked for."""

    label: str
    path: Path | None
    names: tuple[str, ...]
    searched: tuple[tuple[Path, str], ...]
    homepage: str

    @property
    def found(self) -> bool:
        return self.path is not None

    def message(self) -> str:
        """One line: what was looked for, where, and where to get it."""
        names = ", ".join(self.names[:4]) + (f" (or {len(self.names) - 4} other names)" if len(self.names) > 4 else "")
        where = "; ".join(f"{p} ({src})" for p, src in self.searched)
        return (
            f"no {self.label} file found: looked for {names} in {where}; register and download it from "
            f"https://{self.homepage} and put it in one of these folders, or pass --model-path"
        )


def locate(
    label: str,
    names: Sequence[str],
    model_path: str | os.PathLike | None = None,
    homepage: str = "",
    layouts: Sequence[str] = ("", "models"),
    accept_given_file: bool = True,
) -> FileStatus:
    """Find the first of ``names`` (file names or relative paths) in the search folders.

    Each folder is tried with every prefix in ``layouts`` (``""`` = the folder itself). A
    ``model_path`` that is a file whose name is one of ``names`` (any case) is used as it is;
    any other file given directly is used too (so a renamed copy still loads) unless
    ``accept_given_file`` is false (for a second file, e.g. SMAL's data file, looked up beside it).
    """
    searched = tuple(search_dirs(model_path))
    if model_path:
        p = Path(model_path).expanduser()
        wanted = {Path(n).name.lower() for n in names}
        if p.is_file() and (accept_given_file or p.name.lower() in wanted):
            return FileStatus(label, p, tuple(names), searched, homepage)
    for folder, _src in searched:
        for prefix in layouts:
            for name in names:
                hit = _match(folder / prefix if prefix else folder, name)
                if hit is not None:
                    return FileStatus(label, hit, tuple(names), searched, homepage)
    return FileStatus(label, None, tuple(names), searched, homepage)
