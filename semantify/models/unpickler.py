"""A restricted unpickler for model files: it builds plain data and nothing else.

What it allows and why is in ``docs/security.md``. In short:

- a global the pickle asks for resolves to a stand-in made here, never to the real numpy,
  scipy or chumpy object: ``numpy.dtype`` builds only plain numeric and boolean dtypes (no
  object, void, structured, text or datetime dtypes; no fields, whatever the state says);
  ``_reconstruct`` + its state builds an array only when the declared shape agrees with the
  bytes present; ``numpy.ndarray`` itself cannot be called (it could wrap a raw pointer);
- BUILD (``__setstate__``) is accepted only on the stand-ins the reader itself made, never on
  a function, a class, a module or a builtin container; calls only on allow-listed globals;
- scipy sparse matrices become :class:`SparseMatrix` (indices checked against the shape);
  chumpy ``Ch`` becomes its ``x`` array and ``Select`` becomes
  ``a.ravel()[idxs].reshape(preferred_shape)``; any other chumpy class is a clear
  :class:`~semantify.errors.ModelFileError` naming it;
- every other global raises :class:`~semantify.errors.UnsafeModelFileError` naming it, at the
  moment the pickle asks for it, so nothing from the file is ever called;
- sizes are bounded by the file: containers nest at most :data:`MAX_DEPTH` levels, shared
  references may not expand the file's values more than :data:`EXPANSION` times, a sparse
  matrix's dense form is bounded the same way.

It is the Python implementation of :mod:`pickle` with some opcodes replaced, so its memo is a
dictionary (a huge memo index allocates nothing) and every call and BUILD goes through here.
"""

from __future__ import annotations

import io
import math
import pickle
import re
import struct
import warnings
from collections import OrderedDict
from typing import Any

import numpy as np

from semantify.errors import ModelFileError, UnsafeModelFileError
from semantify.models.arrays import (
    SparseMatrix,
    array_from_bytes,
    dense,
    shape_tuple,
    sparse_matrix,
)

SPARSE_CLASSES = {"csc_matrix", "csr_matrix", "coo_matrix", "csc_array", "csr_array", "coo_array"}
CHUMPY_READABLE = {("chumpy.ch", "Ch"), ("chumpy.reordering", "Select")}
#: how deeply containers (dicts, lists, chumpy objects) may nest in a model file
MAX_DEPTH = 64
#: values (array elements, scalars) the resolved file may hold, per byte of the file; shared
#: references cannot multiply a small file into gigabytes of lists or arrays
EXPANSION = 4
#: ... but a small file may always hold this many (a tiny test model with a dense regressor)
MIN_VALUES = 1 << 22
_DTYPE_CODE = re.compile(r"[?bBhHiIlLqQpPefdg]|[biuf][1-9][0-9]?")


# --------------------------------------------------------------------------------------------
# Stand-ins the unpickler builds (the only objects BUILD may set state on)
# --------------------------------------------------------------------------------------------
class Rebuilt:
    """Base of the objects the reader itself makes while unpickling."""

    def __setstate__(self, state: Any) -> None:  # pragma: no cover - every subclass overrides
        raise TypeError("no state expected")


class _Stub(Rebuilt):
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


class _Dtype(Rebuilt):
    """What ``numpy.dtype(code, align, copy)`` gives: a plain numeric dtype, or "object"."""

    def __init__(self, code: Any, *_ignored: Any):
        if isinstance(code, bytes):
            code = code.decode("latin1")
        if isinstance(code, str) and code in ("O", "O4", "O8"):
            self.dtype: np.dtype | None = None  # objects: only as a list of values in an array state
            return
        if not isinstance(code, str) or not _DTYPE_CODE.fullmatch(code):
            raise UnsafeModelFileError(
                f"refused dtype {code!r}: a model file holds only plain numeric and boolean arrays "
                "(object, void, structured, text and datetime dtypes are not read)"
            )
        self.dtype = np.dtype(code)

    def __setstate__(self, state):
        # (version, byte order, subarray, names, fields, elsize, alignment, flags[, metadata])
        if not isinstance(state, tuple) or not 5 <= len(state) <= 9 or not isinstance(state[1], str):
            raise ModelFileError("a stored dtype has an unreadable state")
        if any(x is not None for x in state[2:5]):
            raise UnsafeModelFileError(
                "refused a dtype with fields or a sub-array: a model file holds only plain numeric arrays"
            )
        order = state[1]
        if order not in "<>|=":
            raise ModelFileError(f"a stored dtype has byte order {order!r}")
        if self.dtype is not None and self.dtype.itemsize > 1 and order in "<>":
            self.dtype = self.dtype.newbyteorder(order)

    @property
    def is_object(self) -> bool:
        return self.dtype is None


class _Array(Rebuilt):
    """What ``numpy.core.multiarray._reconstruct`` gives; BUILD gives it shape, dtype and data."""

    def __init__(self):
        self.value: Any = None  # an ndarray, or (shape, list) for an object array

    def __setstate__(self, state):
        if not isinstance(state, tuple) or len(state) not in (4, 5):
            raise ModelFileError("a stored array has an unreadable state")
        shape, dtype, fortran, raw = state[-4:]
        if not isinstance(dtype, _Dtype):
            raise UnsafeModelFileError("a stored array names a dtype the reader did not build")
        try:
            shape = shape_tuple(shape)
        except ValueError as exc:
            raise ModelFileError(f"a stored array has a bad shape ({exc})") from None
        count = math.prod(shape)
        if dtype.is_object:
            if not isinstance(raw, list) or len(raw) != count:
                raise UnsafeModelFileError(
                    "refused an object array whose state is not a list of its values (it could point at raw memory)"
                )
            self.value = (shape, raw)
            return
        if isinstance(raw, str):
            raw = raw.encode("latin1")
        if not isinstance(raw, (bytes, bytearray)):
            raise ModelFileError(f"a stored array's data is a {type(raw).__name__}, not bytes")
        self.value = array_from_bytes(raw, dtype.dtype, shape, "F" if fortran else "C")


class Allowed:
    """An allow-listed global: the pickle may call it (REDUCE) but never set state on it."""

    __slots__ = ("name", "func")

    def __init__(self, name: str, func: Any):
        self.name, self.func = name, func

    def __call__(self, *args):
        return self.func(*args)


def _refuse_ndarray(*_args):
    raise UnsafeModelFileError(
        "refused numpy.ndarray(shape, dtype, buffer): it can wrap raw memory; model files store arrays "
        "through numpy's _reconstruct"
    )


def _reconstruct(subtype, shape=None, dtype=None):
    if subtype is not _NDARRAY:
        raise UnsafeModelFileError("numpy _reconstruct was asked for a class other than numpy.ndarray")
    return _Array()


def _numpy_scalar(dtype, data=None):
    if not isinstance(dtype, _Dtype):
        raise UnsafeModelFileError("numpy scalar was asked for something other than a plain dtype")
    if dtype.is_object:
        return data
    if isinstance(data, str):
        data = data.encode("latin1")
    if not isinstance(data, (bytes, bytearray)) or len(data) != dtype.dtype.itemsize:
        raise ModelFileError(f"a stored {dtype.dtype} scalar does not hold {dtype.dtype.itemsize} bytes")
    return np.frombuffer(bytes(data), dtype=dtype.dtype, count=1)[0]


def _frombuffer(buf, dtype, shape, order="C"):
    if not isinstance(dtype, _Dtype) or dtype.is_object:
        raise UnsafeModelFileError("numpy _frombuffer was asked for something other than a plain dtype")
    if isinstance(buf, str):
        buf = buf.encode("latin1")
    if not isinstance(buf, (bytes, bytearray)) or order not in ("C", "F"):
        raise ModelFileError("a stored array's buffer is not bytes")
    try:
        shape = shape_tuple(shape)
    except ValueError as exc:
        raise ModelFileError(f"a stored array has a bad shape ({exc})") from None
    return array_from_bytes(buf, dtype.dtype, shape, order)


def _reconstructor(cls, base=None, state=None):
    """``copy_reg._reconstructor``, limited to the stand-in classes (protocol 0/1 objects)."""
    if isinstance(cls, type) and issubclass(cls, _Stub):
        return cls()
    raise UnsafeModelFileError(f"copy_reg._reconstructor was asked to build {getattr(cls, '__name__', cls)!r}")


def _codecs_encode(text, encoding="utf-8", errors="strict"):
    if not isinstance(text, str) or str(encoding).lower().replace("_", "-") not in ("latin1", "latin-1"):
        raise UnsafeModelFileError("_codecs.encode was asked for something other than latin1 text")
    return text.encode("latin1")


def _plain(kind: type) -> Any:
    def build(*args):
        return kind(*args)

    return build


_NDARRAY = Allowed("numpy.ndarray", _refuse_ndarray)
_GLOBALS: dict[tuple[str, str], Any] = {
    ("numpy", "ndarray"): _NDARRAY,
    ("numpy", "dtype"): Allowed("numpy.dtype", _Dtype),
    ("copy_reg", "_reconstructor"): Allowed("copy_reg._reconstructor", _reconstructor),
    ("copyreg", "_reconstructor"): Allowed("copyreg._reconstructor", _reconstructor),
    ("_codecs", "encode"): Allowed("_codecs.encode", _codecs_encode),
    ("collections", "OrderedDict"): Allowed("collections.OrderedDict", _plain(OrderedDict)),
}
for _module in ("numpy.core.multiarray", "numpy._core.multiarray"):
    _GLOBALS[(_module, "_reconstruct")] = Allowed("numpy._reconstruct", _reconstruct)
    _GLOBALS[(_module, "scalar")] = Allowed("numpy.scalar", _numpy_scalar)
for _module in ("numpy.core.numeric", "numpy._core.numeric"):
    _GLOBALS[(_module, "_frombuffer")] = Allowed("numpy._frombuffer", _frombuffer)
for _module in ("__builtin__", "builtins"):
    for _name, _kind in (("set", set), ("frozenset", frozenset), ("complex", complex), ("object", object)):
        _GLOBALS[(_module, _name)] = Allowed(f"builtins.{_name}", _plain(_kind))


# --------------------------------------------------------------------------------------------
# The restricted unpickler
# --------------------------------------------------------------------------------------------
class RestrictedUnpickler(pickle._Unpickler):  # the Python implementation: its opcodes can be limited
    """An unpickler that calls only :class:`Allowed` globals (and :class:`Rebuilt` classes it made),
    sets state (BUILD) only on :class:`Rebuilt` objects, and keeps its memo in a dictionary.

    Subclasses give :meth:`find_class` (what each global the file asks for becomes) and
    :meth:`refuse` (the error, naming the file, for anything else). Model files and CLIP's
    TorchScript archives are read with it.
    """

    dispatch = dict(pickle._Unpickler.dispatch)

    def __init__(self, file, source: str, encoding: str = "ASCII"):
        super().__init__(file, encoding=encoding)
        self.source = source

    def refuse(self, what: str) -> Exception:  # pragma: no cover - every subclass overrides
        return UnsafeModelFileError(f"refused to load {self.source}: its pickle {what}; nothing from it was run")

    def persistent_load(self, pid):
        raise self.refuse("uses persistent ids")

    def _call(self, func: Any, args: Any) -> Any:
        if not isinstance(args, tuple):
            raise self.refuse("makes a call whose arguments are not a tuple")
        if isinstance(func, Allowed) or (isinstance(func, type) and issubclass(func, Rebuilt)):
            return func(*args)
        raise self.refuse(f"calls a {type(func).__name__} it did not get from the allow-list")

    def load_reduce(self):
        args = self.stack.pop()
        self.stack[-1] = self._call(self.stack[-1], args)

    def _instantiate(self, klass, args):  # INST and OBJ
        self.append(self._call(klass, tuple(args)))

    def load_newobj(self):
        self.stack.pop()  # the arguments: a stand-in takes none
        cls = self.stack.pop()
        if not (isinstance(cls, type) and issubclass(cls, Rebuilt)):
            raise self.refuse(f"builds a {getattr(cls, 'name', type(cls).__name__)} with NEWOBJ")
        self.append(cls())

    def load_newobj_ex(self):
        self.stack.pop()  # kwargs
        self.load_newobj()

    def load_build(self):
        state = self.stack.pop()
        inst = self.stack[-1]
        if not isinstance(inst, Rebuilt):
            what = getattr(inst, "name", None) or type(inst).__name__
            raise self.refuse(f"sets state on {what} (BUILD), which the reader did not build")
        inst.__setstate__(state)

    def _no_extensions(self):
        raise self.refuse("uses the copyreg extension registry")

    def load_bytearray8(self):
        """BYTEARRAY8 as the file holds it: Python's reader allocates the declared length first
        (a 15-byte pickle would take a gigabyte); here the bytes are read, then copied."""
        (length,) = struct.unpack("<Q", self.read(8))
        data = self.read(length)  # a file object gives at most what is there: nothing is allocated up front
        if len(data) != length:
            raise EOFError(f"a byte array declares {length:,} bytes but the pickle holds {len(data):,}")
        self.append(bytearray(data))

    def _no_buffers(self):
        raise self.refuse("uses out-of-band buffers")

    dispatch[pickle.REDUCE[0]] = load_reduce
    dispatch[pickle.NEWOBJ[0]] = load_newobj
    dispatch[pickle.NEWOBJ_EX[0]] = load_newobj_ex
    dispatch[pickle.BUILD[0]] = load_build
    for _op in (pickle.EXT1, pickle.EXT2, pickle.EXT4):
        dispatch[_op[0]] = _no_extensions
    dispatch[pickle.BYTEARRAY8[0]] = load_bytearray8
    dispatch[pickle.NEXT_BUFFER[0]] = _no_buffers
    dispatch[pickle.READONLY_BUFFER[0]] = _no_buffers


class _SafeUnpickler(RestrictedUnpickler):
    """Model files: globals resolve to the numpy, scipy and chumpy stand-ins above, nothing else."""

    def __init__(self, file, source: str):
        super().__init__(file, source, encoding="latin1")
        self._stubs: dict[tuple[str, str], type[_Stub]] = {}

    def refuse(self, what: str) -> UnsafeModelFileError:
        return UnsafeModelFileError(
            f"refused to load {self.source}: its pickle {what}, which a model file never needs (only numpy "
            "arrays, scipy sparse matrices and chumpy Ch/Select are allowed); nothing from it was run. "
            "Download the file again from its official page"
        )

    def find_class(self, module: str, name: str):
        key = (module, name)
        if key in _GLOBALS:
            return _GLOBALS[key]
        if module.startswith("scipy.sparse") and name in SPARSE_CLASSES:
            return self._stub("sparse", key)
        if module == "chumpy" or module.startswith("chumpy."):
            if key in CHUMPY_READABLE:
                return self._stub("chumpy", key)
            raise ModelFileError(
                f"{self.source} holds a chumpy {module}.{name} object, which cannot be read without "
                "running chumpy (only Ch and Select are supported); use the official, unmodified file"
            )
        raise self.refuse(f"asks for {module}.{name}")

    def _stub(self, kind: str, key: tuple[str, str]) -> type[_Stub]:
        if key not in self._stubs:
            self._stubs[key] = _stub_class(kind, ".".join(key))
        return self._stubs[key]


class _Resolver:
    """Replaces stand-ins by arrays, once per shared object, counting what a reader would see.

    ``values`` counts array elements and scalars as if shared references were copies (what
    ``np.asarray`` of a list of lists builds); it may not pass ``limit``.
    """

    def __init__(self, source: str, limit: int):
        self.source, self.limit = source, limit
        self.memo: dict[int, tuple[Any, int]] = {}
        self.max_dense = limit

    def __call__(self, obj: Any) -> Any:
        value, weight = self.resolve(obj, 0)
        self._check(weight)
        return value

    def _check(self, weight: int) -> None:
        if weight > self.limit:
            raise ModelFileError(
                f"{self.source} holds shared references that expand to more than {self.limit:,} values, far more "
                "than a model file of its size; the file is damaged or crafted"
            )

    def resolve(self, obj: Any, depth: int) -> tuple[Any, int]:
        key = id(obj)
        if key in self.memo:
            return self.memo[key]
        if depth > MAX_DEPTH:
            raise ModelFileError(f"{self.source} holds values nested more than {MAX_DEPTH} levels deep; it is not a model file")
        if isinstance(obj, dict):
            out: Any = OrderedDict() if isinstance(obj, OrderedDict) else {}
            self.memo[key] = (out, 0)  # a cycle back to it counts nothing more
            weight = 1
            for k, v in obj.items():
                rk, wk = self.resolve(k, depth + 1)
                rv, wv = self.resolve(v, depth + 1)
                try:
                    out[rk] = rv
                except TypeError:
                    raise ModelFileError(f"{self.source} has a dictionary key that is not a name") from None
                weight += wk + wv
                self._check(weight)
        elif isinstance(obj, (list, tuple, set, frozenset)):
            out = [] if isinstance(obj, list) else None
            if out is not None:
                self.memo[key] = (out, 0)
            items, weight = self._items(obj, depth)
            if out is not None:
                out.extend(items)
            else:
                try:
                    out = type(obj)(items)
                except TypeError:
                    raise ModelFileError(f"{self.source} has a set of values that cannot be compared") from None
        elif isinstance(obj, _Array):
            out, weight = self._array(obj, depth)
        elif isinstance(obj, _Stub):
            out, weight = self._stub(obj, depth)
        elif isinstance(obj, _Dtype):
            out, weight = (np.dtype(object) if obj.is_object else obj.dtype), 1
        elif isinstance(obj, (Allowed, type)):
            raise ModelFileError(f"{self.source} holds a bare class or function reference; it is not a model file")
        elif isinstance(obj, np.ndarray):
            out, weight = obj, max(int(obj.size), 1)
        elif isinstance(obj, (str, bytes, bytearray)):
            out, weight = obj, 1 + len(obj) // 8
        else:
            out, weight = obj, 1
        self.memo[key] = (out, weight)
        return out, weight

    def _items(self, values: Any, depth: int) -> tuple[list, int]:
        resolved, weight = [], 1
        for v in values:
            rv, wv = self.resolve(v, depth + 1)
            resolved.append(rv)
            weight += wv
            self._check(weight)
        return resolved, weight

    def _array(self, arr: _Array, depth: int) -> tuple[Any, int]:
        if arr.value is None:
            raise ModelFileError(f"{self.source}: a stored array has no data; the file is damaged")
        if isinstance(arr.value, np.ndarray):
            return arr.value, max(int(arr.value.size), 1)
        shape, items = arr.value
        resolved, weight = self._items(items, depth)
        if not shape:
            return resolved[0], weight
        out = np.empty(len(resolved), dtype=object)
        for i, v in enumerate(resolved):
            out[i] = v
        return out.reshape(shape), weight

    def _stub(self, stub: _Stub, depth: int) -> tuple[Any, int]:
        state = stub.state
        name = stub.qualname
        if not isinstance(state, dict):
            raise ModelFileError(f"{self.source}: a stored {name} object has no readable state; the file is damaged")

        def get(key: str) -> Any:
            return self.resolve(state[key], depth + 1)[0]

        try:
            if stub.kind == "chumpy" and name.endswith(".Ch"):
                out = dense(get("x"), f"{self.source}: a chumpy array")
            elif stub.kind == "chumpy":  # Select
                a = dense(get("a"), f"{self.source}: a chumpy Select").ravel()
                idxs = dense(get("idxs"), f"{self.source}: a chumpy Select's indices").ravel()
                if idxs.dtype.kind not in "iu":
                    raise ValueError("its indices are not integers")
                shape = shape_tuple(get("preferred_shape") if "preferred_shape" in state else idxs.shape)
                out = a[idxs.astype(np.int64)].reshape(shape)
            else:
                out = self._sparse(state, name, get)
        except (KeyError, IndexError, ValueError, TypeError) as exc:
            raise ModelFileError(f"{self.source}: a stored {name} object is damaged ({exc})") from None
        return out, max(int(getattr(out, "size", 1)), 1)

    def _sparse(self, state: dict, name: str, get: Any) -> SparseMatrix:
        fmt = get("format") if "format" in state else name.rsplit(".", 1)[-1][:3]
        shape = get("_shape") if "_shape" in state else get("shape")
        if fmt == "coo":
            rows, cols = get("coords") if "coords" in state else (get("row"), get("col"))
            return sparse_matrix("coo", shape, get("data"), rows, cols, self.max_dense)
        return sparse_matrix(fmt, shape, get("data"), get("indices"), get("indptr"), self.max_dense)


def _is_text_pickle(raw: bytes) -> bool:
    """Protocol 0 is printable text (strings are escaped); binary pickles hold raw bytes."""
    if raw[:1] == b"\x80":
        return False
    head = raw[:65536]
    return not any(b < 32 and b not in (9, 10, 13) for b in head)


def _crlf_damaged(raw: bytes) -> bool:
    """A protocol-0 pickle whose lines end in CRLF was converted as text."""
    return _is_text_pickle(raw) and b"\r\n" in raw


def unpickle_bytes(raw: bytes, source: str) -> Any:
    if _crlf_damaged(raw):
        raise ModelFileError(
            f"{source} has Windows (CRLF) line endings: it was converted as text (e.g. by git autocrlf or an "
            "FTP/text-mode download), which breaks protocol-0 pickles; download it again as a binary file"
        )
    stream = io.BytesIO(raw)
    try:
        with warnings.catch_warnings():  # damaged protocol-0 strings warn about their escapes
            warnings.simplefilter("ignore")
            obj = _SafeUnpickler(stream, source).load()
    except ModelFileError as exc:
        message = str(exc)
        if source in message:
            raise
        if isinstance(exc, UnsafeModelFileError):
            raise UnsafeModelFileError(f"refused to load {source}: {message}; nothing from it was run") from None
        raise ModelFileError(f"{source}: {message}") from None
    except MemoryError:
        raise ModelFileError(f"{source} asks for more memory than a model file needs; it is damaged") from None
    except (Exception, RecursionError) as exc:  # noqa: BLE001 - whatever a damaged stream raises
        detail = f"{type(exc).__name__}: {exc}".splitlines()[0][:200]
        if isinstance(exc, EOFError) or stream.tell() >= len(raw):
            raise ModelFileError(f"{source} is truncated: it ends before the pickle does ({detail}); download it again") from None
        raise ModelFileError(f"{source} is damaged and cannot be read ({detail}); download it again") from None
    limit = max(MIN_VALUES, EXPANSION * len(raw))
    return _Resolver(source, limit)(obj)


