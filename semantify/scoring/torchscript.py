"""OpenAI's CLIP TorchScript archives (``ViT-B-32.pt`` of the original CLIP package), read
without running them.

``torch.jit.load`` compiles and runs the archive's code; a state dict loaded with
``weights_only=True`` refuses the archive. :func:`read_torchscript` does neither: a restricted
unpickler walks the archive's ``data.pkl``, turning each TorchScript object (a module) into a
plain record of its class name and attributes and each tensor into a view of the archive's raw
storage bytes. Any other global is refused at the moment the pickle asks for it, so nothing
from the file is ever called. The module class names are kept: they say which activation the
archive was traced with (``QuickGELU`` or ``GELU``).
"""

from __future__ import annotations

import io
import os
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from semantify.errors import ScorerError
from semantify.models.unpickler import Allowed, Rebuilt, RestrictedUnpickler

#: entries of OpenAI's TorchScript state dicts that are not weights of open_clip's model
TORCHSCRIPT_EXTRAS = ("input_resolution", "context_length", "vocab_size")

_STORAGE_DTYPES = {
    "FloatStorage": "float32", "HalfStorage": "float16", "BFloat16Storage": "bfloat16",
    "DoubleStorage": "float64", "LongStorage": "int64", "IntStorage": "int32",
    "ShortStorage": "int16", "CharStorage": "int8", "ByteStorage": "uint8", "BoolStorage": "bool",
}
_JIT_LIST_BUILDERS = ("build_intlist", "build_tensorlist", "build_doublelist", "build_boollist")


class _Record(Rebuilt):
    """A TorchScript object (a module) as plain data: its class name and its attributes."""

    type_name = ""
    state: Any = None

    def __setstate__(self, state: Any) -> None:
        self.state = state


@dataclass(frozen=True)
class _StorageRef:
    key: str
    dtype: str


@dataclass(frozen=True)
class _TensorRef:
    storage: _StorageRef
    offset: int
    size: tuple[int, ...]
    stride: tuple[int, ...]


def _rebuild_tensor(storage, offset, size, stride, *_ignored):
    if not isinstance(storage, _StorageRef):
        raise ValueError("a tensor without a storage record")
    return _TensorRef(storage, int(offset), tuple(int(s) for s in size), tuple(int(s) for s in stride))


class _ArchiveUnpickler(RestrictedUnpickler):
    """Rebuilds only records, tensor references and builtin containers; refuses anything else.

    It is :class:`semantify.models.unpickler.RestrictedUnpickler`: calls only on the builders below,
    BUILD only on records it made, a memo that cannot be made to allocate."""

    _BUILDERS = {
        ("torch._utils", "_rebuild_tensor_v2"): Allowed("torch._utils._rebuild_tensor_v2", _rebuild_tensor),
        ("collections", "OrderedDict"): Allowed("collections.OrderedDict", lambda *items: dict(*items)),
        ("torch.jit._pickle", "restore_type_tag"): Allowed("torch.jit._pickle.restore_type_tag", lambda value, _type: value),
        **{("torch.jit._pickle", n): Allowed(f"torch.jit._pickle.{n}", lambda items: list(items)) for n in _JIT_LIST_BUILDERS},
    }

    def __init__(self, data: bytes, source: Path):
        super().__init__(io.BytesIO(data), str(source))
        self.path = source
        self.module_types: set[str] = set()
        self._records: dict[str, type[_Record]] = {}

    def refuse(self, what: str) -> ScorerError:
        return ScorerError(
            f"TorchScript archive {self.path}: its pickle {what}, which a CLIP checkpoint does not need; "
            "nothing from it was run. Pass an open_clip state dict (.safetensors) instead"
        )

    def find_class(self, module: str, name: str):
        if module.startswith("__torch__"):
            self.module_types.add(name)
            key = f"{module}.{name}"
            if key not in self._records:
                self._records[key] = type(name, (_Record,), {"type_name": key})
            return self._records[key]
        if (module, name) in self._BUILDERS:
            return self._BUILDERS[(module, name)]
        if module == "torch" and name in _STORAGE_DTYPES:
            return name
        raise self.refuse(f"asks for {module}.{name}")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) >= 3 and pid[0] == "storage" and pid[1] in _STORAGE_DTYPES):
            raise ScorerError(f"TorchScript archive {self.path} has an unknown storage record; pass an open_clip state dict instead")
        return _StorageRef(str(pid[2]), _STORAGE_DTYPES[pid[1]])


@dataclass
class TorchScriptWeights:
    """What a TorchScript archive holds: its module type names and ``{name: tensor}``."""

    module_types: set[str]
    state_dict: dict[str, Any]  # torch tensors, or ``_TensorRef`` when read with tensors=False

    def shapes(self) -> dict[str, tuple[int, ...]]:
        return {k: v.size if isinstance(v, _TensorRef) else tuple(v.shape) for k, v in self.state_dict.items()}


#: the archive's pickle is at most this large (OpenAI's ViT-L/14 has about 100 kB)
MAX_PICKLE_BYTES = 64 << 20
#: a deflated storage expands at most this many times (weights barely compress; torch stores them)
MAX_STORAGE_RATIO = 64


def _member(zf: zipfile.ZipFile, name: str, path: Path, what: str, limit: int, ratio: int) -> bytes:
    """A member's bytes, its size checked before anything is read or allocated: at most
    ``limit`` bytes and what its compressed bytes in the real file can hold (``member_limit``)."""
    from semantify.models.files import member_limit

    info = zf.getinfo(name)
    real = os.fstat(zf.fp.fileno()).st_size
    most = min(limit, member_limit(info, real, ratio))
    if info.file_size > most:
        raise ScorerError(f"TorchScript archive {path}: {what} declares {info.file_size:,} bytes, more than its "
                          f"{info.compress_size:,} stored bytes can hold (at most {most:,}); copy it again")
    with zf.open(info) as member:
        data = member.read(most + 1)
    if len(data) > most:
        raise ScorerError(f"TorchScript archive {path}: {what} expands beyond what it declares; copy it again")
    return data


def read_torchscript(path: Path, tensors: bool = True) -> TorchScriptWeights:
    """Read a TorchScript archive's module types and weights (``tensors=False``: only their shapes)."""
    from semantify.io.schema import open_regular

    try:
        with open_regular(path, ScorerError, "CLIP weights file") as fh, zipfile.ZipFile(fh) as zf:
            roots = [n for n in zf.namelist() if n.count("/") == 1 and n.endswith("/data.pkl")]
            if len(roots) != 1:
                raise ScorerError(f"{path} is not a TorchScript archive (no single data.pkl); pass an open_clip state dict instead")
            prefix = roots[0][: -len("data.pkl")]
            if prefix + "byteorder" in zf.namelist() and \
                    _member(zf, prefix + "byteorder", path, "byteorder", 64, 64).strip() not in (b"", b"little"):
                raise ScorerError(f"TorchScript archive {path} is big-endian; convert it to safetensors on the machine that made it")
            unpickler = _ArchiveUnpickler(_member(zf, roots[0], path, "data.pkl", MAX_PICKLE_BYTES, MAX_STORAGE_RATIO), path)
            try:
                root = unpickler.load()
                refs = _flatten(root)
            except ScorerError:
                raise
            except Exception as exc:  # noqa: BLE001 - a damaged pickle raises many kinds
                raise ScorerError(f"TorchScript archive {path} is damaged ({type(exc).__name__}: {exc}); copy it again") from None
            storages: dict[str, Any] = {}  # views of one storage share its bytes
            state = {k: _materialise(zf, prefix, v, path, storages) for k, v in refs.items()} if tensors else refs
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, NotImplementedError, RuntimeError, zlib.error) as exc:
        raise ScorerError(f"CLIP weights {path} are a damaged zip file ({type(exc).__name__}); copy them again") from None
    except OSError as exc:
        raise ScorerError(f"cannot read CLIP weights {path} ({exc.strerror or exc}); copy them again") from None
    for key in TORCHSCRIPT_EXTRAS:
        state.pop(key, None)
    state = {k: v for k, v in state.items() if not k.endswith("attn_mask")}  # masks are rebuilt, not weights
    return TorchScriptWeights(unpickler.module_types, state)


def _flatten(record: Any, prefix: str = "", depth: int = 0) -> dict[str, _TensorRef]:
    out: dict[str, _TensorRef] = {}
    state = record.state if isinstance(record, _Record) else None
    if depth > 64:
        raise ValueError("modules nested more than 64 deep")
    if isinstance(state, dict):
        for key, value in state.items():
            if isinstance(value, _TensorRef):
                out[prefix + str(key)] = value
            elif isinstance(value, _Record):
                out.update(_flatten(value, f"{prefix}{key}.", depth + 1))
    return out


def _materialise(zf: zipfile.ZipFile, prefix: str, ref: _TensorRef, path: Path, storages: dict[str, Any]):
    import torch

    dtype = getattr(torch, ref.storage.dtype)
    base = storages.get(ref.storage.key)
    if base is None:
        name = f"{prefix}data/{ref.storage.key}"
        try:
            raw = bytearray(_member(zf, name, path, f"storage {ref.storage.key}", 1 << 40, MAX_STORAGE_RATIO))
        except KeyError:
            raise ScorerError(f"TorchScript archive {path} lacks storage {ref.storage.key}; copy it again") from None
        if len(raw) % dtype.itemsize:
            raise ScorerError(f"TorchScript archive {path}: storage {ref.storage.key} is cut short; copy it again")
        base = storages[ref.storage.key] = torch.frombuffer(raw, dtype=dtype) if raw else torch.empty(0, dtype=dtype)
    count = 1
    for n in ref.size:
        count *= n
    reach = ref.offset + sum((n - 1) * st for n, st in zip(ref.size, ref.stride, strict=False) if n > 0)
    if min(ref.size, default=1) < 0 or min(ref.stride, default=0) < 0 or len(ref.size) != len(ref.stride) \
            or count > base.numel() or (count and not 0 <= ref.offset <= reach < base.numel()):
        # a view bigger than its storage (stride 0 repeats it) would make a small file allocate gigabytes
        raise ScorerError(f"TorchScript archive {path} has a tensor outside its storage; copy it again")
    try:
        return torch.as_strided(base, ref.size, ref.stride, ref.offset).clone()
    except RuntimeError:
        raise ScorerError(f"TorchScript archive {path} has a tensor outside its storage; copy it again") from None


def load_torchscript_into(model, path: Path) -> None:
    """Load an OpenAI TorchScript archive's weights into an open_clip model, as open_clip
    loads a state dict (text-tower renaming, position-embedding resizing, strict)."""
    import torch
    from open_clip.model import convert_to_custom_text_state_dict, resize_pos_embed, resize_text_pos_embed

    state = {k: v.float() if v.is_floating_point() else v for k, v in read_torchscript(path).state_dict.items()}
    if "positional_embedding" in state and not hasattr(model, "positional_embedding"):
        state = convert_to_custom_text_state_dict(state)
    for key in ("logit_scale", "logit_bias"):
        param = getattr(model, key, None)
        if isinstance(param, torch.Tensor) and key in state and param.ndim != state[key].ndim:
            state[key] = state[key].reshape(param.shape)
    resize_pos_embed(state, model)
    resize_text_pos_embed(state, model)
    model.load_state_dict(state, strict=True)
