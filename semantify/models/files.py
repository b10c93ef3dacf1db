"""Safe reading of official 3DMM files: ``.pkl`` without chumpy and without pickle code, ``.npz``, ``.npy``.

SMPL, FLAME and SMAL are distributed as Python 2 pickles whose arrays are often chumpy
objects and whose ``J_regressor`` is a scipy sparse matrix. :func:`load_model_file` reads
them with the restricted unpickler of :mod:`semantify.models.unpickler`, which builds plain numeric
arrays, :class:`SparseMatrix` values, dicts, lists and scalars, and nothing else; a pickle that
asks for anything more is refused before any of it runs (``docs/security.md``).

``.npz`` members and ``.npy`` files are read by their headers: the declared shape must match
the bytes present; members that are not plain numeric arrays (SMPL-X's ``joint2num`` objects,
text) are left out and never unpickled; object payloads in ``.npy`` files go through the
restricted unpickler. The format is told from the file's first bytes, not from its name.
Plugins take entries as checked numbers with :meth:`ModelData.array` or :func:`dense`.
"""

from __future__ import annotations

import hashlib
import io
import math
import os
import struct
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from semantify.errors import ModelFileError
from semantify.models.arrays import NUMERIC_KINDS, SparseMatrix, array_from_bytes, dense, sparse_matrix
from semantify.models.unpickler import unpickle_bytes

__all__ = [
    "ModelData",
    "SparseMatrix",
    "sparse_matrix",
    "load_model_file",
    "load_pickle",
    "load_npz",
    "load_npy",
    "read_npz_arrays",
    "file_hash",
    "dense",
]

NPY_MAGIC = b"\x93NUMPY"
ZIP_MAGIC = b"PK\x03\x04"
#: a deflated .npz member expands at most this much (deflate's own limit is about 1032)
MAX_DEFLATE_RATIO = 1100


class ModelData(dict):
    """The named entries of a model file (a ``dict``), with the file's name for messages."""

    def __init__(self, items: Any = (), source: str = "model file"):
        super().__init__(items)
        self.source = source

    def array(self, key: str) -> np.ndarray:
        """Entry ``key`` as a numeric array (see :func:`dense`); a missing key names the file."""
        if key not in self:
            raise ModelFileError(f"{self.source} lacks {key!r}; is it the right model file?")
        return dense(self[key], f"{self.source}: {key}")


# --------------------------------------------------------------------------------------------
# .npy / .npz by their headers
# --------------------------------------------------------------------------------------------
def npy_header(stream: Any, source: str) -> tuple[tuple[int, ...], bool, np.dtype]:
    try:
        version = np.lib.format.read_magic(stream)
        if version == (1, 0):
            return np.lib.format.read_array_header_1_0(stream)
        return np.lib.format.read_array_header_2_0(stream)
    except Exception as exc:  # noqa: BLE001 - numpy parses the header as a Python literal: many errors
        detail = (str(exc).splitlines() or [type(exc).__name__])[0][:200]
        raise ModelFileError(f"{source} is not a valid .npy array ({detail}); download it again") from None


def _read_exact(stream: Any, size: int, source: str) -> bytes:
    data = stream.read(size)
    if len(data) != size:
        raise ModelFileError(f"{source} is truncated: {len(data):,} bytes of {size:,}; download it again")
    return data


def load_npy(path: str | Path) -> Any:
    """An ``.npy`` array; an object payload (e.g. a saved dict) goes through the restricted unpickler."""
    path = Path(path)
    raw = _read(path)
    stream = io.BytesIO(raw)
    shape, fortran, dtype = npy_header(stream, path.name)
    if dtype.hasobject:
        value = unpickle_bytes(raw[stream.tell():], path.name)
        if isinstance(value, np.ndarray) and value.ndim == 0:
            return value.item()
        return value
    if dtype.kind not in NUMERIC_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise ModelFileError(f"{path.name} holds {dtype} values; a model file holds plain numeric arrays")
    need = math.prod(shape) * dtype.itemsize
    body = raw[stream.tell():]
    if len(body) < need:
        raise ModelFileError(f"{path.name} is truncated: {len(body):,} bytes of {need:,}; download it again")
    return array_from_bytes(body[:need], dtype, shape, "F" if fortran else "C")


def read_npz_arrays(path: str | Path, source: str | None = None, error: type[Exception] = ModelFileError) -> dict[str, np.ndarray]:
    """The plain numeric arrays of an ``.npz`` file, each checked against the bytes it holds.

    Members that are not numeric ``.npy`` arrays (objects, text, anything else) are left out and
    never unpickled. Damage raises ``error`` (a :class:`~semantify.errors.SemantifyError`) in one line.
    """
    path = Path(path)
    source = source or path.name
    out: dict[str, np.ndarray] = {}
    from semantify.io.schema import open_regular

    try:
        with open_regular(path, error, "model file") as fh, zipfile.ZipFile(fh) as archive:
            real = os.fstat(fh.fileno()).st_size
            for info in archive.infolist():
                if info.is_dir() or not info.filename.endswith(".npy"):
                    continue
                if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
                    raise error(f"{source}: member {info.filename} uses a compression numpy does not write")
                with archive.open(info) as member:
                    head = member.read(8)
                    if head[:6] != NPY_MAGIC:
                        continue  # a member that is not .npy is not an array
                    length = member.read(2 if head[6:7] == b"\x01" else 4)
                    header = member.read(min(int.from_bytes(length, "little"), 1 << 20))
                    shape, fortran, dtype = npy_header(io.BytesIO(head + length + header), f"{source}: {info.filename}")
                    if dtype.hasobject or dtype.kind not in NUMERIC_KINDS or dtype.fields is not None:
                        continue  # e.g. joint2num / part2num: not needed and never unpickled
                    need = math.prod(shape) * dtype.itemsize
                    limit = member_limit(info, real)
                    if need > limit:
                        raise error(
                            f"{source}: {info.filename} declares shape {shape} ({need:,} bytes) but the archive "
                            f"holds at most {limit:,}; the file is damaged"
                        )
                    body = _read_exact(member, need, f"{source}: {info.filename}")
                    out[info.filename[:-4]] = array_from_bytes(body, dtype, shape, "F" if fortran else "C")
    except FileNotFoundError:
        raise error(f"{path} does not exist") from None
    except IsADirectoryError:
        raise error(f"{path} is a folder, not a file") from None
    except ModelFileError as exc:
        if error is ModelFileError:
            raise
        raise error(str(exc)) from None
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, OSError, ValueError, NotImplementedError,
            RuntimeError, struct.error, MemoryError) as exc:
        detail = str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
        raise error(f"{source} is truncated or damaged and cannot be read as .npz ({detail})") from None
    return out


def load_npz(path: str | Path) -> dict[str, np.ndarray]:
    """Arrays of an ``.npz`` file (see :func:`read_npz_arrays`); non-numeric members are skipped."""
    return read_npz_arrays(path)


# --------------------------------------------------------------------------------------------
# Public readers
# --------------------------------------------------------------------------------------------
def load_pickle(path: str | Path) -> Any:
    """Read a (Python 2 or 3) pickle with the restricted unpickler; chumpy/scipy objects become arrays."""
    path = Path(path)
    return unpickle_bytes(_read(path), path.name)


def load_model_file(path: str | Path) -> ModelData:
    """The named entries of an official model file (``.pkl``, ``.npz`` or ``.npy`` holding a dict).

    Chumpy arrays and sparse matrices are converted (see the module docstring); the keys are
    ``str``. Raises :class:`ModelFileError` for a damaged file and
    :class:`UnsafeModelFileError` for a pickle that asks for anything else. Use
    :meth:`ModelData.array` to get an entry as checked numbers.
    """
    path = Path(path)
    head = _read(path, 8)
    if head.startswith(ZIP_MAGIC):
        data: Any = load_npz(path)
    elif head.startswith(NPY_MAGIC):
        data = load_npy(path)
    else:
        data = load_pickle(path)
    if not isinstance(data, dict):
        raise ModelFileError(
            f"{path.name} holds a {type(data).__name__}, not a dictionary of model arrays; is it a model file?"
        )
    items = {(k.decode("latin1") if isinstance(k, bytes) else str(k)): v for k, v in data.items()}
    return ModelData(items, source=path.name)


def member_limit(info: zipfile.ZipInfo, archive_size: int, ratio: int = MAX_DEFLATE_RATIO) -> int:
    """The most bytes a zip member can expand to, from the archive's real size (not the sizes its
    directory declares): its compressed bytes must lie in the file, a stored member holds exactly
    them, a deflated one at most ``ratio`` times them. Readers refuse a member declaring more."""
    if info.compress_size > archive_size or info.header_offset > archive_size:
        return 0
    if info.compress_type == zipfile.ZIP_STORED:
        return min(info.file_size, info.compress_size)
    return min(info.file_size, ratio * max(info.compress_size, 1))


def file_hash(*paths: str | Path, length: int = 16) -> str:
    """``"sha256:<hex>"`` of the files' bytes (in order), shortened to ``length`` hex digits."""
    from semantify.io.schema import open_regular

    h = hashlib.sha256()
    for p in paths:
        with open_regular(p, ModelFileError, "model file") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return "sha256:" + h.hexdigest()[:length]


def _read(path: Path, size: int = -1) -> bytes:
    from semantify.io.schema import read_bytes

    return read_bytes(path, ModelFileError, "model file", size)
