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
import pickle
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from semantify.errors import ScorerError

#: entries of OpenAI's TorchScript state dicts that are not weights of open_clip's model
TORCHSCRIPT_EXTRAS = ("input_resolution", "context_length", "vocab_size")

_STORAGE_DTYPES = {
    "FloatStorage": "float32", "HalfStorage": "float16", "BFloat16Storage": "bfloat16",
    "DoubleStorage": "float64", "LongStorage": "int64", "IntStorage": "int32",
    "ShortStorage": "int16", "CharStorage": "int8", "ByteStorage": "uint8", "BoolStorage": "bool",
}
_JIT_LIST_BUILDERS = ("build_intlist", "build_tensorlist", "build_doublelist", "build_boollist")


class _Record:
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
    return _TensorRef(storage, int(offset), tuple(int(s) for s in size), tuple(int(s) for s in stride))


class _ArchiveUnpickler(pickle.Unpickler):
    """Rebuilds only records, tensor references and builtin containers; refuses anything else."""

    def __init__(self, data: bytes, source: Path):
        super().__init__(io.BytesIO(data))
        self.source = source
        self.module_types: set[str] = set()

    def find_class(self, module: str, name: str):
        if module.startswith("__torch__"):
            self.module_types.add(name)
            return type(name, (_Record,), {"type_name": f"{module}.{name}"})
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return _rebuild_tensor
        if (module, name) == ("collections", "OrderedDict"):
            return dict
        if module == "torch" and name in _STORAGE_DTYPES:
            return name
        if module == "torch.jit._pickle" and name in _JIT_LIST_BUILDERS:
            return list
        if (module, name) == ("torch.jit._pickle", "restore_type_tag"):
            return lambda value, _type: value
        raise ScorerError(
            f"TorchScript archive {self.source} asks for {module}.{name}, which a CLIP checkpoint does not need; "
            "nothing from it was run. Pass an open_clip state dict (.safetensors) instead"
        )

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) >= 3 and pid[0] == "storage" and pid[1] in _STORAGE_DTYPES):
            raise ScorerError(f"TorchScript archive {self.source} has an unknown storage record; pass an open_clip state dict instead")
        return _StorageRef(str(pid[2]), _STORAGE_DTYPES[pid[1]])


@dataclass
class TorchScriptWeights:
    """What a TorchScript archive holds: its module type names and ``{name: tensor}``."""

    module_types: set[str]
    state_dict: dict[str, Any]  # torch tensors, or ``_TensorRef`` when read with tensors=False

    def shapes(self) -> dict[str, tuple[int, ...]]:
        return {k: v.size if isinstance(v, _TensorRef) else tuple(v.shape) for k, v in self.state_dict.items()}


def read_torchscript(path: Path, tensors: bool = True) -> TorchScriptWeights:
    """Read a TorchScript archive's module types and weights (``tensors=False``: only their shapes)."""
    try:
        with zipfile.ZipFile(path) as zf:
            roots = [n for n in zf.namelist() if n.count("/") == 1 and n.endswith("/data.pkl")]
            if len(roots) != 1:
                raise ScorerError(f"{path} is not a TorchScript archive (no single data.pkl); pass an open_clip state dict instead")
            prefix = roots[0][: -len("data.pkl")]
            if prefix + "byteorder" in zf.namelist() and zf.read(prefix + "byteorder").strip() not in (b"", b"little"):
                raise ScorerError(f"TorchScript archive {path} is big-endian; convert it to safetensors on the machine that made it")
            unpickler = _ArchiveUnpickler(zf.read(roots[0]), path)
            try:
                root = unpickler.load()
            except ScorerError:
                raise
            except Exception as exc:  # noqa: BLE001 - a damaged pickle raises many kinds
                raise ScorerError(f"TorchScript archive {path} is damaged ({type(exc).__name__}: {exc}); copy it again") from None
            refs = _flatten(root)
            storages: dict[str, Any] = {}  # views of one storage share its bytes
            state = {k: _materialise(zf, prefix, v, path, storages) for k, v in refs.items()} if tensors else refs
    except zipfile.BadZipFile:
        raise ScorerError(f"CLIP weights {path} are a damaged zip file; copy them again") from None
    for key in TORCHSCRIPT_EXTRAS:
        state.pop(key, None)
    state = {k: v for k, v in state.items() if not k.endswith("attn_mask")}  # masks are rebuilt, not weights
    return TorchScriptWeights(unpickler.module_types, state)


def _flatten(record: Any, prefix: str = "") -> dict[str, _TensorRef]:
    out: dict[str, _TensorRef] = {}
    state = record.state if isinstance(record, _Record) else None
    if isinstance(state, dict):
        for key, value in state.items():
            if isinstance(value, _TensorRef):
                out[prefix + str(key)] = value
            elif isinstance(value, _Record):
                out.update(_flatten(value, f"{prefix}{key}."))
    return out


def _materialise(zf: zipfile.ZipFile, prefix: str, ref: _TensorRef, path: Path, storages: dict[str, Any]):
    import torch

    dtype = getattr(torch, ref.storage.dtype)
    base = storages.get(ref.storage.key)
    if base is None:
        try:
            raw = bytearray(zf.read(f"{prefix}data/{ref.storage.key}"))
        except KeyError:
            raise ScorerError(f"TorchScript archive {path} lacks storage {ref.storage.key}; copy it again") from None
        base = storages[ref.storage.key] = torch.frombuffer(raw, dtype=dtype) if raw else torch.empty(0, dtype=dtype)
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
