"""Safe reading of official 3DMM files: ``.pkl`` without chumpy and without pickle code, ``.npz``, ``.npy``.

SMPL, FLAME and SMAL are distributed as Python 2 pickles whose arrays are often chumpy
objects and whose ``J_regressor`` is a scipy sparse matrix. :func:`load_model_file` reads
them with a restricted unpickler:

- only the globals needed to rebuild numpy arrays are resolved (``_reconstruct``,
  ``ndarray``, ``dtype``, ``scalar``, ``set``...); each is harmless whatever its arguments;
- scipy sparse matrices are rebuilt from their stored state into :class:`SparseMatrix`
  (scipy's pickled class paths are never imported);
- chumpy ``Ch`` becomes its ``x`` array and ``Select`` becomes
  ``a.ravel()[idxs].reshape(preferred_shape)``; any other chumpy class is a clear
  :class:`~semantify.errors.ModelFileError` naming it;
- every other global raises :class:`~semantify.errors.UnsafeModelFileError` naming it,
  at the moment the pickle asks for it, so nothing from the file is ever called.

``.npz`` files load with ``allow_pickle=False`` (object entries such as SMPL-X's
``joint2num`` are skipped); object payloads in ``.npy`` files go through the same unpickler.
The format is told from the file's first bytes, not from its name.
"""

from __future__ import annotations

import hashlib
import io
import pickle
import zipfile
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from semantify.errors import ModelFileError, UnsafeModelFileError

__all__ = [
    "SparseMatrix",
    "load_model_file",
    "load_pickle",
    "load_npz",
    "load_npy",
    "file_hash",
    "dense",
]

NPY_MAGIC = b"\x93NUMPY"
ZIP_MAGIC = b"PK\x03\x04"
SPARSE_CLASSES = {"csc_matrix", "csr_matrix", "coo_matrix", "csc_array", "csr_array", "coo_array"}
CHUMPY_READABLE = {("chumpy.ch", "Ch"), ("chumpy.reordering", "Select")}


# --------------------------------------------------------------------------------------------
# Values the unpickler builds instead of foreign objects
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SparseMatrix:
    """A sparse matrix read from a pickle (``csc``, ``csr`` or ``coo``), without scipy.

    ``indices``/``indptr`` are the compressed layout (``csc``/``csr``); for ``coo`` they hold
    the row and column indices.
    """

    format: str
    shape: tuple[int, int]
    data: np.ndarray
    indices: np.ndarray
    indptr: np.ndarray

    def toarray(self) -> np.ndarray:
        out = np.zeros(self.shape, dtype=np.result_type(self.data.dtype, np.float64))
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


def dense(value: Any) -> np.ndarray:
    """``value`` as a numpy array (a :class:`SparseMatrix` is expanded)."""
    if isinstance(value, SparseMatrix):
        return value.toarray()
    return np.asarray(value)


class _Stub:
    """A stand-in for a chumpy or scipy object: it only keeps the state the pickle gives it."""

    kind = "object"
    qualname = "?"

    def __init__(self, *args):  # called by NEWOBJ / _reconstructor with no side effects
        self.state: Any = None

    def __setstate__(self, state):
        if isinstance(state, tuple) and len(state) == 2 and (state[0] is None or isinstance(state[0], dict)):
            merged = dict(state[0] or {})
            merged.update(state[1] or {})
            state = merged
        self.state = state


def _stub_class(kind: str, qualname: str) -> type[_Stub]:
    return type(f"_{kind}_{qualname.replace('.', '_')}", (_Stub,), {"kind": kind, "qualname": qualname})


# --------------------------------------------------------------------------------------------
# The restricted unpickler
# --------------------------------------------------------------------------------------------
def _reconstruct(subtype, shape, dtype):
    if subtype is not np.ndarray:
        raise UnsafeModelFileError("numpy _reconstruct was asked for a class other than numpy.ndarray")
    return np.ndarray.__new__(np.ndarray, shape, dtype)


def _codecs_encode(text, encoding="utf-8", errors="strict"):
    if not isinstance(text, str) or str(encoding).lower().replace("_", "-") not in ("latin1", "latin-1"):
        raise UnsafeModelFileError("_codecs.encode was asked for something other than latin1 text")
    return text.encode("latin1")


def _numpy_globals() -> dict[tuple[str, str], Any]:
    names: dict[tuple[str, str], Any] = {
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
    }
    for module in ("numpy.core.multiarray", "numpy._core.multiarray"):
        names[(module, "_reconstruct")] = _reconstruct
        names[(module, "scalar")] = _numpy_scalar
    for module in ("numpy.core.numeric", "numpy._core.numeric"):
        names[(module, "_frombuffer")] = _frombuffer
    return names


def _numpy_scalar(dtype, data=None):
    if not isinstance(dtype, np.dtype):
        raise UnsafeModelFileError("numpy scalar was asked for something other than a dtype")
    if dtype.hasobject:
        return data
    if isinstance(data, str):
        data = data.encode("latin1")
    return np.frombuffer(data, dtype=dtype, count=1)[0]


def _frombuffer(buf, dtype, shape, order):
    if isinstance(buf, str):
        buf = buf.encode("latin1")
    return np.frombuffer(bytes(buf), dtype=dtype).reshape(shape, order=order).copy()


def _reconstructor(cls, base, state):
    """``copy_reg._reconstructor``, limited to the stand-in classes (protocol 0/1 objects)."""
    if isinstance(cls, type) and issubclass(cls, _Stub):
        return cls()
    raise UnsafeModelFileError(f"copy_reg._reconstructor was asked to build {getattr(cls, '__name__', cls)!r}")


_BUILTINS = {"object": object, "set": set, "frozenset": frozenset, "complex": complex}


class _SafeUnpickler(pickle.Unpickler):
    """Resolves only allow-listed globals; everything else raises before anything is called."""

    def __init__(self, file, source: str):
        super().__init__(file, encoding="latin1")
        self.source = source
        self._allowed = _numpy_globals()
        self._stubs: dict[tuple[str, str], type[_Stub]] = {}

    def find_class(self, module: str, name: str):
        key = (module, name)
        if key in self._allowed:
            return self._allowed[key]
        if module in ("__builtin__", "builtins") and name in _BUILTINS:
            return _BUILTINS[name]
        if module in ("copy_reg", "copyreg") and name == "_reconstructor":
            return _reconstructor
        if module == "_codecs" and name == "encode":
            return _codecs_encode
        if module in ("collections",) and name == "OrderedDict":
            return OrderedDict
        if module.startswith("scipy.sparse") and name in SPARSE_CLASSES:
            return self._stub("sparse", key)
        if module == "chumpy" or module.startswith("chumpy."):
            if key in CHUMPY_READABLE:
                return self._stub("chumpy", key)
            raise ModelFileError(
                f"{self.source} holds a chumpy {module}.{name} object, which cannot be read without "
                "running chumpy (only Ch and Select are supported); use the official, unmodified file"
            )
        raise UnsafeModelFileError(
            f"refused to load {self.source}: its pickle asks for {module}.{name}, which a model file "
            "never needs (only numpy arrays, scipy sparse matrices and chumpy Ch/Select are allowed); "
            "nothing from it was run. Download the file again from its official page"
        )

    def _stub(self, kind: str, key: tuple[str, str]) -> type[_Stub]:
        if key not in self._stubs:
            self._stubs[key] = _stub_class(kind, ".".join(key))
        return self._stubs[key]

    def persistent_load(self, pid):
        raise UnsafeModelFileError(f"refused to load {self.source}: its pickle uses persistent ids")


def _resolve(obj: Any, source: str, memo: dict[int, Any]) -> Any:
    """Replace stand-ins by arrays, recursively (shared objects are converted once)."""
    key = id(obj)
    if key in memo:
        return memo[key]
    if isinstance(obj, _Stub):
        out = _resolve_stub(obj, source, memo)
    elif isinstance(obj, dict):
        out = type(obj)() if isinstance(obj, OrderedDict) else {}
        memo[key] = out
        for k, v in obj.items():
            out[k] = _resolve(v, source, memo)
        return out
    elif isinstance(obj, list):
        out = []
        memo[key] = out
        out.extend(_resolve(v, source, memo) for v in obj)
        return out
    elif isinstance(obj, tuple):
        out = tuple(_resolve(v, source, memo) for v in obj)
    elif isinstance(obj, np.ndarray) and obj.dtype.hasobject:
        flat = [_resolve(v, source, memo) for v in obj.ravel()]
        if obj.ndim == 0:
            out = flat[0]
        else:
            out = np.empty(obj.shape, dtype=object)
            for i, v in enumerate(flat):
                out.flat[i] = v
    else:
        out = obj
    memo[key] = out
    return out


def _state_dict(stub: _Stub, source: str) -> dict:
    if not isinstance(stub.state, dict):
        raise ModelFileError(f"{source}: a stored {stub.qualname} object has no readable state; the file is damaged")
    return stub.state


def _resolve_stub(stub: _Stub, source: str, memo: dict[int, Any]) -> Any:
    state = _state_dict(stub, source)
    name = stub.qualname
    try:
        if stub.kind == "chumpy" and name.endswith(".Ch"):
            return np.asarray(_resolve(state["x"], source, memo))
        if stub.kind == "chumpy":  # Select
            a = np.asarray(_resolve(state["a"], source, memo))
            idxs = np.asarray(_resolve(state["idxs"], source, memo)).astype(np.int64)
            shape = _resolve(state.get("preferred_shape", idxs.shape), source, memo)
            return a.ravel()[idxs.ravel()].reshape(tuple(int(s) for s in np.atleast_1d(shape)))
        return _sparse_from_state(state, name)
    except (KeyError, IndexError, ValueError, TypeError) as exc:
        raise ModelFileError(f"{source}: a stored {name} object is incomplete ({exc}); the file is damaged") from None


def _sparse_from_state(state: dict, name: str) -> SparseMatrix:
    fmt = state.get("format") or name.rsplit(".", 1)[-1][:3]
    shape = state.get("_shape", state.get("shape"))
    data = np.asarray(state["data"])
    if fmt == "coo":
        if "coords" in state:
            rows, cols = state["coords"]
        else:
            rows, cols = state["row"], state["col"]
        return SparseMatrix("coo", tuple(int(s) for s in shape), data, np.asarray(rows, np.int64), np.asarray(cols, np.int64))
    if fmt not in ("csc", "csr"):
        raise ValueError(f"unsupported sparse format {fmt!r}")
    return SparseMatrix(
        fmt, tuple(int(s) for s in shape), data, np.asarray(state["indices"], np.int64), np.asarray(state["indptr"], np.int64)
    )


def _crlf_damaged(raw: bytes) -> bool:
    """A protocol-0 pickle whose every line ends in CRLF was converted as text."""
    if raw[:1] == b"\x80":
        return False
    n = raw.count(b"\n")
    return n > 0 and raw.count(b"\r\n") == n


def _unpickle_bytes(raw: bytes, source: str) -> Any:
    if _crlf_damaged(raw):
        raise ModelFileError(
            f"{source} has Windows (CRLF) line endings: it was converted as text (e.g. by git autocrlf or an "
            "FTP/text-mode download), which breaks protocol-0 pickles; download it again as a binary file"
        )
    try:
        obj = _SafeUnpickler(io.BytesIO(raw), source).load()
    except (ModelFileError, UnsafeModelFileError):
        raise
    except Exception as exc:  # noqa: BLE001 - whatever a damaged stream raises
        hint = ""
        if b"\r\n" in raw:
            hint = " (it contains CRLF line endings: it may have been converted as text)"
        what = "truncated" if isinstance(exc, EOFError) or "truncated" in str(exc) else "damaged"
        raise ModelFileError(
            f"{source} is {what} and cannot be read ({type(exc).__name__}: {exc}){hint}; download it again"
        ) from None
    try:
        return _resolve(obj, source, {})
    except RecursionError:
        raise ModelFileError(f"{source} holds objects nested too deeply (or in a cycle) to be model arrays") from None


# --------------------------------------------------------------------------------------------
# Public readers
# --------------------------------------------------------------------------------------------
def load_pickle(path: str | Path) -> Any:
    """Read a (Python 2 or 3) pickle with the restricted unpickler; chumpy/scipy objects become arrays."""
    path = Path(path)
    return _unpickle_bytes(_read(path), path.name)


def load_npz(path: str | Path) -> dict[str, np.ndarray]:
    """Arrays of an ``.npz`` file, read with ``allow_pickle=False``; object entries are skipped."""
    path = Path(path)
    out: dict[str, np.ndarray] = {}
    try:
        with np.load(path, allow_pickle=False) as archive:
            for key in archive.files:
                try:
                    value = archive[key]
                    if isinstance(value, np.ndarray):  # a member that is not .npy comes back as bytes
                        out[key] = value
                except ValueError as exc:
                    if "allow_pickle" in str(exc) or "Object arrays" in str(exc):
                        continue  # e.g. joint2num / part2num: not needed and never unpickled
                    raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
        if isinstance(exc, FileNotFoundError):
            raise ModelFileError(f"{path} does not exist") from None
        raise ModelFileError(f"{path.name} is truncated or damaged and cannot be read as .npz ({exc}); download it again") from None
    return out


def load_npy(path: str | Path) -> Any:
    """An ``.npy`` array; an object payload (e.g. a saved dict) goes through the restricted unpickler."""
    path = Path(path)
    raw = _read(path)
    stream = io.BytesIO(raw)
    try:
        version = np.lib.format.read_magic(stream)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(stream)
        else:
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(stream)
    except ValueError as exc:
        raise ModelFileError(f"{path.name} is not a valid .npy file ({exc}); download it again") from None
    if dtype.hasobject:
        value = _unpickle_bytes(raw[stream.tell():], path.name)
        if isinstance(value, np.ndarray) and value.ndim == 0:
            return value.item()
        return value
    count = int(np.prod(shape)) if shape else 1
    body = raw[stream.tell():]
    if len(body) < count * dtype.itemsize:
        raise ModelFileError(f"{path.name} is truncated: {len(body)} bytes of {count * dtype.itemsize}; download it again")
    array = np.frombuffer(body, dtype=dtype, count=count)
    order = "F" if fortran else "C"
    return array.reshape(shape, order=order).copy()


def load_model_file(path: str | Path) -> dict[str, Any]:
    """The named arrays of an official model file (``.pkl``, ``.npz`` or ``.npy`` holding a dict).

    Chumpy arrays and sparse matrices are converted (see the module docstring); the keys are
    ``str``. Raises :class:`ModelFileError` for a damaged file and
    :class:`UnsafeModelFileError` for a pickle that asks for anything else.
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
    return {(k.decode("latin1") if isinstance(k, bytes) else str(k)): v for k, v in data.items()}


def file_hash(*paths: str | Path, length: int = 16) -> str:
    """``"sha256:<hex>"`` of the files' bytes (in order), shortened to ``length`` hex digits."""
    h = hashlib.sha256()
    for p in paths:
        with open(p, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return "sha256:" + h.hexdigest()[:length]


def _read(path: Path, size: int = -1) -> bytes:
    try:
        with open(path, "rb") as fh:
            return fh.read(size)
    except FileNotFoundError:
        raise ModelFileError(f"{path} does not exist") from None
    except IsADirectoryError:
        raise ModelFileError(f"{path} is a folder, not a model file") from None
    except OSError as exc:
        raise ModelFileError(f"cannot read {path}: {exc.strerror or exc}") from None
