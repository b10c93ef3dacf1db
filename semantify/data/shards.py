"""Reading a dataset's shard files without loading them whole.

Shard files are uncompressed ``.npz`` archives (a zip of ``.npy`` members, stored as they are),
so every array lies in its file as raw bytes after a small header. :class:`ShardColumn` is one
array of every shard, seen as one ``(N, ...)`` array in sample order, that is never held in
memory at once: :meth:`ShardColumn.chunks` memory-maps one shard at a time, :meth:`ShardColumn.take`
gathers rows by index, and ``np.asarray(column)`` fills one preallocated array (one copy, no
concatenated temporaries). A member that is compressed (a shard written by other tools) is read
by the checked ``.npz`` reader instead; the result is the same.

A million CLIP samples with two views are 4 GiB of embeddings; the downstream stages
(``select``, ``train``) read them through these columns, shard by shard.
"""

from __future__ import annotations

import math
import os
import struct
import zipfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from semantify.errors import DatasetError

_FIX = "delete it and run the same `semantify generate` command again to redo it"
_LOCAL_HEADER = struct.Struct("<4sHHHHHIIIHH")  # zip local file header (30 bytes)


@dataclass(frozen=True)
class Member:
    """Where one array of a shard file lies: ``offset`` of its raw data (None: compressed)."""

    path: Path
    key: str
    dtype: np.dtype
    shape: tuple[int, ...]
    fortran: bool
    offset: int | None

    def read(self, mmap: bool = True) -> np.ndarray:
        """The array, memory-mapped read-only when stored uncompressed (else read whole)."""
        if self.offset is None or not mmap:
            return _read_whole(self.path)[self.key]
        if math.prod(self.shape) == 0:
            return np.zeros(self.shape, self.dtype)
        return np.memmap(self.path, self.dtype, mode="r", offset=self.offset, shape=self.shape,
                         order="F" if self.fortran else "C")


def _read_whole(path: Path) -> dict[str, np.ndarray]:
    """Every numeric array of a shard, through the checked ``.npz`` reader of model files."""
    from semantify.models.files import read_npz_arrays

    try:
        return read_npz_arrays(path, str(path), DatasetError)
    except DatasetError as exc:
        raise DatasetError(f"shard {path} is damaged ({str(exc).removeprefix(str(path)).strip(' :')}); {_FIX}") from None


def shard_members(path: str | Path) -> dict[str, Member]:
    """The numeric arrays of one shard file by name (``coefficients``, ``embeddings``,
    ``indices``), from the zip directory and the ``.npy`` headers only: no array data is read.

    The same rules as every ``.npz`` Semantify reads: a member's declared shape must fit the
    bytes it holds, members that are not plain numeric arrays are left out (never unpickled),
    and a compressed member is read whole by the checked reader instead of mapped.
    """
    from semantify.errors import ModelFileError
    from semantify.io.schema import open_regular
    from semantify.models.arrays import NUMERIC_KINDS
    from semantify.models.files import NPY_MAGIC, npy_header

    path = Path(path)
    members: dict[str, Member] = {}
    try:
        with open_regular(path, DatasetError, "shard file", f"; {_FIX}") as raw, zipfile.ZipFile(raw) as zf:
            real = os.fstat(raw.fileno()).st_size
            for info in zf.infolist():
                if info.is_dir() or not info.filename.endswith(".npy"):
                    continue
                key = info.filename[: -len(".npy")]
                if info.compress_type != zipfile.ZIP_STORED:
                    arrays = _read_whole(path)  # compressed (not written by semantify): read it whole
                    return {k: Member(path, k, a.dtype, a.shape, False, None) for k, a in arrays.items()}
                with zf.open(info) as f:
                    if f.read(6) != NPY_MAGIC:
                        continue  # not an array
                    f.seek(0)
                    shape, fortran, dtype = npy_header(f, f"shard {path}: {info.filename}")
                    header_len = f.tell()
                if dtype.hasobject or dtype.kind not in NUMERIC_KINDS or dtype.fields is not None:
                    continue
                need = math.prod(shape) * dtype.itemsize
                if info.file_size != header_len + need:
                    raise ValueError(f"{info.filename} declares shape {shape} ({need:,} bytes) but holds "
                                     f"{info.file_size - header_len:,}")
                raw.seek(info.header_offset)
                fields = _LOCAL_HEADER.unpack(raw.read(_LOCAL_HEADER.size))
                if fields[0] != b"PK\x03\x04":
                    raise zipfile.BadZipFile("bad local file header")
                offset = info.header_offset + _LOCAL_HEADER.size + fields[9] + fields[10] + header_len
                if offset + need > real:  # the directory's sizes are the file's word; its real size is not
                    raise ValueError(f"{info.filename} reaches past the end of the file ({real:,} bytes)")
                members[key] = Member(path, key, dtype, tuple(int(n) for n in shape), bool(fortran), offset)
    except DatasetError:
        raise
    except (ModelFileError, OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError, struct.error) as exc:
        detail = (str(exc).splitlines() or [type(exc).__name__])[0][:200]
        raise DatasetError(f"shard {path} is damaged ({detail}); {_FIX}") from None
    return members


class ShardColumn:
    """One array (``"coefficients"``, ``"embeddings"`` or ``"indices"``) of a list of shard
    files, as one ``(N, ...)`` array in the files' order that is read shard by shard.

    ``len()``, ``shape`` and ``dtype`` need no data; ``chunks()`` yields one shard's rows at a
    time (memory-mapped); ``take(rows)`` gathers rows; ``np.asarray(column)`` loads it all.
    """

    def __init__(self, members: Sequence[Member], key: str, empty_shape: tuple[int, ...] = (0,),
                 dtype: np.dtype | type = np.float32):
        self.key = key
        self.members = list(members)
        self.dtype = np.dtype(self.members[0].dtype if self.members else dtype)
        tail = self.members[0].shape[1:] if self.members else tuple(empty_shape[1:])
        for m in self.members:
            if m.shape[1:] != tail:
                raise DatasetError(
                    f"shard {m.path} has {key} of shape {m.shape}, the others {('N', *tail)}; "
                    "it is not part of this dataset: delete it and run `semantify generate` again"
                )
        self.starts = np.cumsum([0] + [m.shape[0] for m in self.members])
        self.shape = (int(self.starts[-1]), *tail)

    def __len__(self) -> int:
        return self.shape[0]

    def __repr__(self) -> str:
        return f"ShardColumn({self.key!r}, shape={self.shape}, shards={len(self.members)})"

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape)) * self.dtype.itemsize

    def chunks(self) -> Iterator[np.ndarray]:
        """Each shard's rows in turn, memory-mapped (read-only; copy what you keep)."""
        for m in self.members:
            yield m.read()

    def __array__(self, dtype=None, copy=None):
        out = np.empty(self.shape, self.dtype)
        for start, m in zip(self.starts, self.members, strict=False):
            out[start : start + m.shape[0]] = m.read()
        return out if dtype is None else out.astype(dtype, copy=False)

    def take(self, rows: Sequence[int] | np.ndarray, axis: int = 0) -> np.ndarray:
        """The given rows (any order, repeats allowed), reading only the shards they fall in
        (``axis`` is 0 only, as ``ndarray.take(rows, axis=0)``)."""
        if axis != 0:
            raise ValueError("a shard column is taken along its rows (axis 0)")
        rows = np.asarray(rows, np.int64)
        if rows.size and (rows.min() < 0 or rows.max() >= len(self)):
            raise IndexError(f"rows out of range for {self!r}")
        out = np.empty((len(rows), *self.shape[1:]), self.dtype)
        shard_of = np.searchsorted(self.starts, rows, side="right") - 1
        for k in np.unique(shard_of):
            sel = np.nonzero(shard_of == k)[0]
            out[sel] = self.members[k].read()[rows[sel] - self.starts[k]]
        return out
