"""Descriptor embeddings computed before, kept so the same words are not embedded twice.

Scoring a dataset's samples for a list of words is one text pass of its scorer and a matrix
product with the stored sample embeddings; building the scorer (a CLIP model: its library, its
weights) costs far more than both. So the embeddings of a word list are kept on disk, and
scoring the same list again with the same scorer builds no scorer at all.

- Key: the scorer as the dataset's manifest records it (its name, its options and the
  ``weights_id`` that names its weights' contents, e.g. their sha256), the templates, the words
  in order, and semantify's version: the sha256 of that, as canonical JSON. A scorer without
  a ``weights_id`` (whose results no content hash names) is never cached.
- What is kept: only embeddings of a scorer that scores by :meth:`Scorer.similarity`'s default
  (``scale x sample @ descriptors.T``), stored when the scorer built for the dataset has the
  manifest's name, options and weights id (so the weights it loaded are the ones the manifest
  names).
- Files: ``<key>.safetensors`` (``embeddings``, ``(K, E)`` float32; no pickle) and
  ``<key>.json`` (the key itself, the scale, the shape and the sha256 of the safetensors file;
  written last, so an entry counts only once both are whole).
- Where: ``$SEMANTIFY_TEXT_CACHE`` (a folder; ``off`` turns the cache off), else
  ``platformdirs.user_cache_dir("semantify")/text-embeddings``. At most :data:`MAX_ENTRIES`
  entries are kept (the oldest go first).

The files are read as untrusted: regular files only, the JSON through the schema, the tensor's
shape and size checked against the key, finite values, the hash matched. Anything wrong, or a
folder that cannot be written, is a cache miss: the words are embedded as if nothing was kept.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from semantify.errors import SemantifyError

FORMAT = "semantify-text-embeddings"
FORMAT_VERSION = 1
#: entries kept in the cache folder; storing one more removes the oldest
MAX_ENTRIES = 256
#: the largest entry kept (a vocabulary of 100,000 words x 512 values is 205 MB)
MAX_ENTRY_BYTES = 256 << 20
ENV = "SEMANTIFY_TEXT_CACHE"
#: what of a scorer's reference names what its embeddings are (the rest, such as why an
#: activation was chosen, is said about it)
IDENTITY = ("name", "options", "weights_id")


def cache_dir() -> Path | None:
    """The cache folder, or ``None`` when ``$SEMANTIFY_TEXT_CACHE`` turns the cache off."""
    env = os.environ.get(ENV, "").strip()
    if env.lower() in ("off", "none", "0"):
        return None
    if env:
        return Path(env).expanduser()
    from platformdirs import user_cache_dir

    return Path(user_cache_dir("semantify")) / "text-embeddings"


def cache_key(reference: Mapping[str, Any], words: Sequence[str], templates: Sequence[str] | None) -> dict | None:
    """What names an entry: the scorer reference, templates, words and semantify's version;
    ``None`` when the reference names no weights' contents (nothing safe to key on)."""
    if not isinstance(reference, Mapping) or not isinstance(reference.get("weights_id"), str):
        return None
    from semantify.version import __version__

    return {"format": FORMAT, "format_version": FORMAT_VERSION, "semantify": __version__,
            "scorer": _identity(reference), "templates": list(templates or ()), "descriptors": [str(w) for w in words]}


def _identity(reference: Mapping[str, Any]) -> dict[str, Any]:
    """The parts of a reference in :data:`IDENTITY`, as JSON reads them back (lists, not tuples)."""
    return json.loads(json.dumps({k: reference[k] for k in IDENTITY if k in reference}))


def _digest(key: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True, ensure_ascii=True).encode("ascii")).hexdigest()


def load(key: Mapping[str, Any] | None) -> tuple[np.ndarray, float] | None:
    """``(embeddings (K, E) float32, scale)`` kept under ``key``, or ``None`` (a miss)."""
    folder = cache_dir()
    if key is None or folder is None:
        return None
    name = _digest(key)
    try:
        return _read(folder / f"{name}.json", folder / f"{name}.safetensors", key)
    except (SemantifyError, OSError, ValueError):
        return None


def _read(meta_path: Path, tensor_path: Path, key: Mapping[str, Any]) -> tuple[np.ndarray, float] | None:
    from safetensors import SafetensorError
    from safetensors.numpy import load as load_tensors

    from semantify.io.schema import Int, List, Num, Obj, Str, read_bytes, read_checked

    if not meta_path.exists():
        return None
    schema = Obj({"key": Obj({}), "scale": Num(-1e6, 1e6), "shape": List(Int(1, 10**8), min_len=2, max_len=2),
                  "sha256": Str(nonempty=True, max_len=64)})
    meta = read_checked(meta_path, schema, SemantifyError, "it is computed again", "text-embedding cache entry")
    if meta["key"] != key:  # another key with the same hash, or a changed file
        return None
    rows, width = meta["shape"]
    if rows != len(key["descriptors"]) or rows * width * 4 > MAX_ENTRY_BYTES:
        return None
    raw = read_bytes(tensor_path, SemantifyError, "text-embedding cache entry", rows * width * 4 + (1 << 16) + 1)
    if hashlib.sha256(raw).hexdigest() != meta["sha256"]:
        return None
    try:
        tensors = load_tensors(raw)
    except SafetensorError:
        return None
    emb = tensors.get("embeddings")
    if set(tensors) != {"embeddings"} or emb is None or emb.dtype != np.float32 or emb.shape != (rows, width):
        return None
    if not np.isfinite(emb).all():
        return None
    return np.ascontiguousarray(emb), float(meta["scale"])


def store(key: Mapping[str, Any] | None, embeddings: np.ndarray, scale: float, reference: Mapping[str, Any]) -> bool:
    """Keep ``embeddings`` and ``scale`` of the scorer whose reference is ``reference`` under
    ``key``; ``False`` (and nothing kept) when that is not the scorer the key names, the cache
    is off, the entry too large or not finite, or the folder cannot be written."""
    from safetensors.numpy import save as save_tensors

    from semantify.io.atomic import write_bytes, write_json

    folder = cache_dir()
    try:
        built = _identity(reference)
    except (TypeError, ValueError):  # a reference JSON cannot hold names nothing in a manifest
        return False
    if key is None or folder is None or built != key["scorer"]:
        return False
    emb = np.ascontiguousarray(np.asarray(embeddings, np.float32))
    if emb.ndim != 2 or emb.nbytes > MAX_ENTRY_BYTES or len(emb) != len(key["descriptors"]):
        return False
    if not (np.isfinite(emb).all() and np.isfinite(scale)):
        return False
    name = _digest(key)
    raw = save_tensors({"embeddings": emb})
    meta = {"key": dict(key), "scale": float(scale), "shape": list(emb.shape), "sha256": hashlib.sha256(raw).hexdigest()}
    try:
        folder.mkdir(parents=True, exist_ok=True)
        write_bytes(folder / f"{name}.safetensors", raw)
        write_json(folder / f"{name}.json", meta, ensure_ascii=True)
        _prune(folder)
    except (SemantifyError, OSError):
        return False
    return True


def _prune(folder: Path, keep: int = MAX_ENTRIES) -> None:
    """Remove the oldest entries beyond ``keep`` (both files of each)."""
    entries = sorted(folder.glob("*.json"), key=lambda p: p.stat().st_mtime, reverse=True)
    for old in entries[keep:]:
        for path in (old, old.with_suffix(".safetensors")):
            path.unlink(missing_ok=True)
