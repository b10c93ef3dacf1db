"""The values model files are read into: checked numeric arrays and :class:`SparseMatrix`.

Shared by the restricted unpickler (:mod:`semantify.models.unpickler`) and the ``.npz``/``.npy``
readers (:mod:`semantify.models.files`): an array holds exactly the bytes its shape declares, a
sparse matrix's indices lie inside its shape, and :func:`dense` turns an entry into numbers or
says, in one line, which entry of which file is not numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from semantify.errors import ModelFileError

#: dtype kinds an array read from a model file may have: bool, signed, unsigned, float
NUMERIC_KINDS = "biuf"


@dataclass(frozen=True)
class SparseMatrix:
    """A sparse matrix read from a pickle (``csc``, ``csr`` or ``coo``), without scipy.

    ``indices``/``indptr`` are the compressed layout (``csc``/``csr``); for ``coo`` they hold
    the row and column indices. Built by :func:`sparse_matrix`, which checks every index.
    """

    format: str
    shape: tuple[int, int]
    data: np.ndarray
    indices: np.ndarray
    indptr: np.ndarray
    #: most entries :meth:`toarray` may allocate (set from the file's size when read)
    max_dense: int = 1 << 28

    def toarray(self) -> np.ndarray:
        rows, cols = self.shape
        if rows * cols > self.max_dense:
            raise ModelFileError(
                f"a sparse matrix declares shape {self.shape} ({rows * cols:,} entries), far more than its file "
                "could hold as a model; the file is damaged"
            )
        out = np.zeros(self.shape, dtype=np.float64)
        if self.format == "coo":
            np.add.at(out, (self.indices, self.indptr), self.data)
            return out
        counts = np.diff(self.indptr)
        major = np.repeat(np.arange(len(counts)), counts)
        if self.format == "csc":  # indptr runs over columns, indices are rows
            np.add.at(out, (self.indices, major), self.data)
        else:
            np.add.at(out, (major, self.indices), self.data)
        return out


def sparse_matrix(fmt: str, shape: Any, data: Any, indices: Any, indptr: Any, max_dense: int = 1 << 28) -> SparseMatrix:
    """A :class:`SparseMatrix` whose shape, index ranges and lengths agree; ValueError otherwise."""
    if fmt not in ("csc", "csr", "coo"):
        raise ValueError(f"unsupported sparse format {fmt!r}")
    shape = shape_tuple(shape)
    if len(shape) != 2:
        raise ValueError(f"a sparse matrix must be 2-D, its shape is {shape}")
    data = _numeric_1d(data, "data")
    indices = _numeric_1d(indices, "indices", integer=True)
    indptr = _numeric_1d(indptr, "indptr" if fmt != "coo" else "col", integer=True)
    rows, cols = shape
    if fmt == "coo":
        if not len(data) == len(indices) == len(indptr):
            raise ValueError(f"row, col and data have lengths {len(indices)}, {len(indptr)}, {len(data)}")
        _in_range(indices, rows, "row index")
        _in_range(indptr, cols, "column index")
    else:
        major, minor = (cols, rows) if fmt == "csc" else (rows, cols)
        if len(indptr) != major + 1:
            raise ValueError(f"indptr has {len(indptr)} entries for {major} {'columns' if fmt == 'csc' else 'rows'}")
        if len(indptr) and (indptr[0] != 0 or indptr[-1] != len(data) or np.any(np.diff(indptr) < 0)):
            raise ValueError("indptr does not run from 0 to the number of stored values in order")
        if len(indices) != len(data):
            raise ValueError(f"indices has {len(indices)} entries for {len(data)} values")
        _in_range(indices, minor, "index")
    return SparseMatrix(fmt, (rows, cols), data, indices, indptr, max_dense)


def _in_range(index: np.ndarray, size: int, what: str) -> None:
    if len(index) and (int(index.min()) < 0 or int(index.max()) >= size):
        raise ValueError(f"a {what} is outside 0..{size - 1} (found {int(index.min())}..{int(index.max())})")


def _numeric_1d(value: Any, what: str, integer: bool = False) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype.kind not in NUMERIC_KINDS or (integer and arr.dtype.kind not in "iu"):
        raise ValueError(f"{what} holds {arr.dtype} values, not {'integers' if integer else 'numbers'}")
    return arr.reshape(-1).astype(np.int64 if integer else np.float64, copy=False)


def shape_tuple(shape: Any) -> tuple[int, ...]:
    if isinstance(shape, (int, np.integer)) and not isinstance(shape, bool):
        shape = (shape,)
    if not isinstance(shape, (tuple, list)) or len(shape) > 32:
        raise ValueError(f"{shape!r} is not an array shape")
    out = []
    for s in shape:
        if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or int(s) < 0:
            raise ValueError(f"{shape!r} is not an array shape")
        out.append(int(s))
    return tuple(out)


def dense(value: Any, what: str = "an entry of the model file") -> np.ndarray:
    """``value`` as a numeric numpy array (a :class:`SparseMatrix` is expanded).

    Text, objects, ragged lists or NaN/inf values where numbers belong raise a one-line
    :class:`ModelFileError` naming ``what`` (e.g. ``"generic_model.pkl: shapedirs"``).
    """
    if isinstance(value, SparseMatrix):
        arr = value.toarray()
    else:
        if isinstance(value, np.ndarray) and value.dtype.hasobject:
            value = value.tolist()
        try:
            arr = np.asarray(value)
        except (ValueError, TypeError) as exc:
            raise ModelFileError(f"{what} is not an array of numbers ({exc}); the file is damaged") from None
    if arr.dtype.kind not in NUMERIC_KINDS:
        got = type(value).__name__ if arr.dtype.hasobject or arr.ndim == 0 else f"{arr.dtype} values"
        raise ModelFileError(f"{what} holds {got} where numbers belong; the file is damaged or not a model file")
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise ModelFileError(f"{what} holds NaN or infinite values; the file is damaged, download it again")
    return arr


def array_from_bytes(raw: bytes | bytearray, dtype: np.dtype, shape: tuple[int, ...], order: str) -> np.ndarray:
    need = math.prod(shape) * dtype.itemsize
    if len(raw) != need:
        raise ModelFileError(
            f"an array declares shape {shape} of {dtype} ({need:,} bytes) but holds {len(raw):,} bytes; "
            "the file is damaged"
        )
    return np.frombuffer(raw, dtype=dtype, count=math.prod(shape)).reshape(shape, order=order).copy()
