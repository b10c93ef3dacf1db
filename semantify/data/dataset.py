"""Datasets: sample a model's coefficients, render the meshes, embed them with a scorer.

A dataset is a folder::

    manifest.json        what made it (model, space, sampler, renderer, views, scorer, seed, ...)
    shard-00000.npz      coefficients (n, D) float32, embeddings (n, n_views, E) float32, indices (n,) int64
    shard-00001.npz      ... one file per ``shard_size`` consecutive sample indices
    contact_sheet.png    the first samples as rendered, so a user sees what was scored
    images/              (with ``save_images``) ``000012-front.png``, ...

Sample ``i`` depends only on ``(seed, i)`` (the space's sampler), so shard ``k`` holds the same
samples wherever and whenever it is made: runs can be split with ``shard=(i, n)`` (shard files
``k`` with ``k % n == i``) and joined with :func:`merge_datasets`. Shard files are written under
a temporary name and renamed, so a killed run leaves only whole shards; running it again with the
same arguments skips them. A folder made with other settings is refused.

Scoring a vocabulary afterwards needs no rendering and no image encoding:
``open_dataset(path).scores(["tall", "fat"])`` is one text pass and a matrix product.

This module reads and merges dataset folders; :mod:`semantify.data.generate` makes them, from
:class:`~semantify.data.settings.GenerationSettings` (the manifest records
them as they were resolved; :attr:`Dataset.settings` reads them back).
"""

from __future__ import annotations

import io
import json
import re
import zipfile
from collections.abc import Callable, Iterable, Sequence
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from semantify.data.settings import RECORDED_BEFORE_PRECISION
from semantify.errors import DatasetError, InputError
from semantify.interfaces import MorphableModel, Scorer, scaled_similarity
from semantify.io.atomic import atomic_path, remove_stale_temps, write_json
from semantify.io.atomic import copy_file as _copy_atomic
from semantify.io.folders import folder_lock
from semantify.render.camera import DEFAULT_MARGIN, View

if TYPE_CHECKING:  # pragma: no cover
    from semantify.data.settings import GenerationSettings
    from semantify.data.shards import ShardColumn

FORMAT = "semantify-dataset"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
CONTACT_SHEET = "contact_sheet.png"
IMAGES = "images"
SHARD_RE = re.compile(r"^shard-(\d{5})\.npz$")
#: multiply-adds of scoring below which one BLAS thread is used (the same numbers, and faster)
SMALL_PRODUCT = 1 << 30
#: manifest keys that may differ between runs that can be mixed (they are filled in later)
_UNCHECKED = ("embedding_dim", "units")
#: manifest keys that follow from others (reported only when nothing they follow from differs)
_DERIVED = ("coefficient_names", "embedding_views", "vocabulary", "camera", "capabilities")
#: manifest keys newer than format 1: a manifest written before them resumes and merges as before
_ADDED_LATER = ("capabilities",)
#: values recorded later than format 1, by their path in the manifest: where a manifest lacks one
#: that the other has, it reads as the value every run before it used (CLIP's precision: float32)
_IMPLIED = {("scorer", "options", "precision"): RECORDED_BEFORE_PRECISION}

#: the manifest keys that say how the samples were rendered (what re-scoring needs: views, image
#: size, renderer, camera framing; see :mod:`semantify.data.rescore`)
RENDER_FACTS = ("views", "size", "renderer", "camera")
#: the manifest keys a bundle keeps of its dataset (with its path and samples), so the apps can
#: render and score as the dataset did without it (:meth:`Dataset.facts`)
BUNDLE_FACTS = ("seed", *RENDER_FACTS, "sampler")


# --------------------------------------------------------------------------------------------
# Small I/O helpers
# --------------------------------------------------------------------------------------------
def shard_name(k: int) -> str:
    return f"shard-{k:05d}.npz"


def write_json_atomic(path: Path, data: Any) -> None:
    """The manifest's JSON (ASCII, indented), written atomically."""
    write_json(path, data, ensure_ascii=True)


def write_npz_atomic(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """A deterministic ``.npz`` (fixed timestamps, stored), written to a temp name and renamed,
    so the same arrays always give the same bytes (resumed and merged runs match exactly)."""
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
        for key, value in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(value), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue())


def _remove_stale_temps(folder: Path) -> None:
    """What a killed run left half-written (shards, manifest, contact sheet, images)."""
    remove_stale_temps(folder)
    remove_stale_temps(folder / IMAGES)


class ShardPlan:
    """The shard files a run is responsible for (all, or ``k % n == i``), computed lazily.

    A huge ``samples`` costs nothing until shards are made: ``len``, indexing, iteration and
    :attr:`samples` are arithmetic, and :meth:`present` lists only the files in a folder.
    """

    def __init__(self, samples: int, shard_size: int, shard: tuple[int, int] | None = None):
        self.total, self.size = int(samples), int(shard_size)
        self.count = -(-self.total // self.size)
        self.numbers = range(self.count) if shard is None else range(shard[0], self.count, shard[1])

    def __len__(self) -> int:
        return len(self.numbers)

    def range_of(self, k: int) -> range:
        return range(k * self.size, min((k + 1) * self.size, self.total))

    def __getitem__(self, j: int) -> range:
        return self.range_of(self.numbers[j])

    def __iter__(self):
        return (self.range_of(k) for k in self.numbers)

    @property
    def samples(self) -> int:
        """Samples in the planned shards."""
        full = len(self.numbers) * self.size
        return full - (self.count * self.size - self.total if self.count - 1 in self.numbers else 0)

    def present(self, folder: Path) -> set[int]:
        """Numbers of the planned shards whose files are already in ``folder``."""
        found = {int(m.group(1)) for p in folder.iterdir() if (m := SHARD_RE.match(p.name))} if folder.is_dir() else set()
        return {k for k in found if k in self.numbers}


def shard_plan(samples: int, shard_size: int, shard: tuple[int, int] | None = None) -> ShardPlan:
    """The sample ranges of the shard files a run is responsible for (see :class:`ShardPlan`)."""
    return ShardPlan(samples, shard_size, shard)


# --------------------------------------------------------------------------------------------
# Dataset
# --------------------------------------------------------------------------------------------
class Dataset:
    """A dataset folder: its manifest and the arrays of its shards (loaded on first use).

    ``coefficients`` (N, D), ``embeddings`` (N, n_views, E) and ``indices`` (N,) are sorted by
    sample index. ``num_samples`` counts the samples present; ``complete`` says whether every
    shard the manifest calls for is there.
    """

    def __init__(self, path: str | Path, manifest: dict[str, Any], shard_files: Sequence[Path],
                 model_path: str | Path | None = None):
        self.path = Path(path)
        self.manifest = manifest
        self.shard_files = sorted(shard_files)
        #: where the model's files are (licensed models), for rebuilding it and binding the scorer
        self.model_path = model_path
        self._scorer: Scorer | None = None

    def __repr__(self) -> str:
        return f"Dataset({str(self.path)!r}, samples={self.num_samples}, space={self.space!r})"

    # -- arrays ------------------------------------------------------------------------------
    @cached_property
    def _columns(self) -> dict[str, ShardColumn]:
        from semantify.data.shards import ShardColumn, shard_members

        members = []
        for f in self.shard_files:  # every shard checked against the manifest, from its headers
            m = shard_members(f)
            missing = [k for k in ("coefficients", "embeddings", "indices") if k not in m]
            if missing:
                raise DatasetError(f"shard {f} is damaged (it lacks {missing[0]}); {_FIX}")
            _check_shard_arrays(f, self.manifest, m["coefficients"].shape, m["embeddings"].shape,
                                m["indices"].dtype, lambda m=m: m["indices"].read())
            members.append(m)
        dim = int(self.manifest.get("sampler", {}).get("dim", 0))
        emb = (0, len(self.embedding_views), int(self.manifest.get("embedding_dim") or 0))
        return {
            "coefficients": ShardColumn([m["coefficients"] for m in members], "coefficients", (0, dim)),
            "embeddings": ShardColumn([m["embeddings"] for m in members], "embeddings", emb),
            "indices": ShardColumn([m["indices"] for m in members], "indices", (0,), np.int64),
        }

    def column(self, name: str) -> ShardColumn:
        """``"coefficients"``, ``"embeddings"`` or ``"indices"`` of every shard in sample order,
        without loading it: read one shard at a time (memory-mapped), for datasets too large to
        hold (see :mod:`semantify.data.shards`)."""
        return self._columns[name]

    def _loaded(self, name: str, dtype: type) -> np.ndarray:
        """One column loaded whole (once); the others stay on disk."""
        cache = self.__dict__.setdefault("_loaded_columns", {})
        if name not in cache:
            cache[name] = np.asarray(self.column(name), dtype)
        return cache[name]

    @property
    def coefficients(self) -> np.ndarray:
        """``(N, D)`` float32, loaded whole (:meth:`column` reads shard by shard)."""
        return self._loaded("coefficients", np.float32)

    @property
    def embeddings(self) -> np.ndarray:
        """``(N, n_views, E)`` float32, loaded whole (:meth:`column` reads shard by shard)."""
        return self._loaded("embeddings", np.float32)

    @property
    def indices(self) -> np.ndarray:
        return self._loaded("indices", np.int64)

    @property
    def num_samples(self) -> int:
        return len(self.column("indices"))

    @property
    def space(self) -> str:
        return str(self.manifest["space"])

    @property
    def views(self) -> list[View]:
        return [View(v["name"], v["azimuth"], v["elevation"]) for v in self.manifest.get("views", [])]

    @property
    def embedding_views(self) -> list[str]:
        """Names of the embeddings' second axis: the views, or ``["mesh"]`` for an image-free scorer."""
        return list(self.manifest.get("embedding_views") or [v["name"] for v in self.manifest.get("views", [])])

    @property
    def vocabulary(self) -> tuple[str, ...] | None:
        vocab = self.manifest.get("vocabulary")
        return tuple(vocab) if vocab is not None else None

    @property
    def capabilities(self) -> dict[str, Any]:
        """What the scorer and renderer that made it can do (``{"scorer": {"needs_images": ...},
        "renderer": {...} or None}``), as recorded, or inferred for a manifest written before."""
        from semantify.capabilities import of_manifest

        return of_manifest(self.manifest)

    @property
    def settings(self) -> GenerationSettings:
        """The settings that made it, read back from its manifest (with this dataset's
        ``model_path``): ``generate(other_folder, dataset.settings)`` makes the same files."""
        from semantify.data.settings import GenerationSettings

        model_path = None if self.model_path is None else str(self.model_path)
        try:
            return GenerationSettings.from_manifest(self.manifest, model_path=model_path,
                                                    save_images=(self.path / IMAGES).is_dir())
        except InputError as exc:
            raise DatasetError(f"{self.path / MANIFEST} holds settings that cannot be used ({exc}); {_FIX}") from None

    def facts(self) -> dict[str, Any]:
        """What a bundle keeps of this dataset: its path, the samples present and
        :data:`BUNDLE_FACTS` of the manifest."""
        return {"path": str(self.path), "samples": self.num_samples, **{k: self.manifest.get(k) for k in BUNDLE_FACTS}}

    @property
    def complete(self) -> bool:
        plan = shard_plan(self.manifest["samples"], self.manifest["shard_size"])
        return len({k for f in self.shard_files if (m := SHARD_RE.match(f.name)) and (k := int(m.group(1))) < plan.count}) == plan.count

    @property
    def contact_sheet(self) -> Path | None:
        p = self.path / CONTACT_SHEET
        return p if p.exists() else None

    # -- rebuilding what made it ---------------------------------------------------------------
    def model(self, model_path: str | Path | None = None) -> MorphableModel:
        """The model, rebuilt from the manifest's reference (with ``model_path``, else the dataset's)."""
        from semantify.plugins import rebuild

        return rebuild("model", self.manifest["model"], model_path=model_path or self.model_path)

    def cameras(self, model: MorphableModel | None = None) -> list:
        """The fixed cameras the samples were rendered with (from the model's neutral mesh)."""
        from semantify.render import model_cameras

        margin = float((self.manifest.get("camera") or {}).get("margin", DEFAULT_MARGIN))
        return model_cameras(model or self.model(), self.views, margin=margin)

    def scorer(self, **overrides: Any) -> Scorer:
        """The scorer, rebuilt from the manifest (``overrides`` such as ``device="cuda"``) and
        bound to the dataset's model when it needs it."""
        from semantify.plugins import rebuild

        return rebuild("scorer", self.manifest["scorer"], model=self.model, **overrides)

    def scores(
        self,
        descriptors: Sequence[str],
        templates: Sequence[str] | None = None,
        scorer: Scorer | None = None,
    ) -> np.ndarray:
        """``(N, K)`` float32 scores of every sample for ``descriptors``, averaged over views.

        Only the descriptor texts are encoded (once); the stored sample embeddings are reused,
        read one shard at a time, so they are never all in memory. The same words scored again
        with the dataset's own scorer reuse the embeddings kept the first time
        (:mod:`semantify.scoring.text_cache`): no scorer is built.
        """
        from semantify.scoring import text_cache

        words, templates = list(descriptors), list(templates) if templates else None
        column = self.column("embeddings")
        key = text_cache.cache_key(self.manifest.get("scorer"), words, templates) if scorer is None else None
        kept = text_cache.load(key) if len(column) and self._scorer is None else None
        if kept is None:
            if scorer is None:
                if self._scorer is None:
                    self._scorer = self.scorer()
                scorer = self._scorer
            if len(column) == 0:  # the scorer still checks the words
                return np.asarray(scorer.scores(np.zeros(column.shape, np.float32), words, templates), np.float32)
        out = np.empty((len(column), len(words)), np.float32)
        if kept is not None:
            emb, scale = kept
            score = lambda chunk: scaled_similarity(scale, chunk, emb).mean(axis=1)  # noqa: E731
        elif type(scorer).scores is Scorer.scores:  # similarity to the descriptors' embeddings
            emb = scorer.embed_descriptors(words, templates)
            if key is not None and type(scorer).similarity is Scorer.similarity:
                text_cache.store(key, emb, scorer.scale, scorer.reference())  # kept for next time
            score = lambda chunk: scorer.similarity(chunk, emb).mean(axis=1)  # noqa: E731
        else:  # a scorer with its own scores(): every shard in turn
            score = lambda chunk: scorer.scores(chunk, words, templates)  # noqa: E731
        from threadpoolctl import threadpool_limits

        from semantify.nets import cores_taken

        # a small product (300 samples x 1,500 words: 0.5 G multiply-adds) is fastest on one BLAS
        # thread, and so is any when other work has the cores: two on a busy 2-core machine wait
        # for each other 20 times longer (3.6 s, not 0.16); the same scores either way
        small = int(np.prod(column.shape)) * len(words) < SMALL_PRODUCT
        with threadpool_limits(1 if small or cores_taken() else None):
            for start, chunk in zip(column.starts, column.chunks(), strict=False):
                out[start : start + len(chunk)] = score(np.asarray(chunk, np.float32))
        return out


_FIX = "delete it and run the same `semantify generate` command again to redo it"


def _read_shard(path: Path, manifest: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A shard's arrays, checked against the manifest (dimensions, sample indices); NaN scores are
    reported later, naming the descriptor they spoil."""
    from semantify.models.files import read_npz_arrays

    try:
        arrays = read_npz_arrays(path, str(path), DatasetError)
    except DatasetError as exc:
        raise DatasetError(f"shard {path} is damaged ({str(exc).removeprefix(str(path)).strip(' :')}); {_FIX}") from None
    missing = [k for k in ("coefficients", "embeddings", "indices") if k not in arrays]
    if missing:
        raise DatasetError(f"shard {path} is damaged (it lacks {missing[0]}); {_FIX}")
    c, e, i = arrays["coefficients"], arrays["embeddings"], arrays["indices"]
    _check_shard_arrays(path, manifest, c.shape, e.shape, i.dtype, lambda: i)
    return c.astype(np.float32, copy=False), e.astype(np.float32, copy=False), i.astype(np.int64, copy=False)


def _check_shard_arrays(path: Path, manifest: dict[str, Any], c: tuple, e: tuple, index_dtype: np.dtype,
                        indices: Callable[[], np.ndarray]) -> None:
    """A :class:`DatasetError` unless a shard's shapes and sample indices are the manifest's."""
    dim = manifest["sampler"]["dim"]
    views = len(manifest.get("embedding_views") or manifest.get("views") or ()) or None
    k = int(SHARD_RE.match(path.name).group(1)) if SHARD_RE.match(path.name) else None
    size = manifest["shard_size"]
    expected = None if k is None else range(k * size, min((k + 1) * size, manifest["samples"]))
    problem, idx = None, indices()
    if len(c) != 2 or len(e) != 3 or idx.ndim != 1 or not c[0] == e[0] == len(idx):
        problem = "its arrays do not agree in shape"
    elif c[1] != dim:
        problem = f"it holds {c[1]} coefficients per sample, the dataset's {manifest['space']!r} space has {dim}"
    elif views is not None and e[1] != views:
        problem = f"it holds {e[1]} embeddings per sample, the dataset has {views} views"
    elif manifest.get("embedding_dim") not in (None, e[2]):
        problem = f"its embeddings have {e[2]} values, the dataset's have {manifest['embedding_dim']}"
    elif index_dtype.kind not in "iu" or (expected is not None and not np.array_equal(idx, np.arange(expected.start, expected.stop))):
        problem = f"it does not hold samples {expected.start}..{expected.stop - 1}" if expected else "its indices are not integers"
    if problem:
        raise DatasetError(f"shard {path} does not belong to this dataset: {problem}; {_FIX}")


def _read_manifest(folder: Path) -> dict[str, Any]:
    path = folder / MANIFEST
    if not folder.is_dir():
        raise DatasetError(f"no dataset folder {folder}; make one with `semantify generate --out {folder}`")
    if not path.is_file():
        raise DatasetError(
            f"{folder} is not a dataset (no {MANIFEST}); make one with `semantify generate --out {folder}`"
        )
    from semantify.io.schema import dataset_manifest, read_checked

    schema = dataset_manifest(FORMAT_VERSION, str(path), DatasetError, "upgrade semantify")
    return read_checked(path, schema, DatasetError, "generate the dataset again into a new folder", "dataset manifest")


def _shard_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if SHARD_RE.match(p.name))


def open_dataset(path: str | Path, model_path: str | Path | None = None) -> Dataset:
    """Open a dataset folder written by :func:`generate_dataset` or :func:`merge_datasets`
    (``model_path``: where its model's files are, for a licensed model)."""
    folder = Path(path).expanduser()
    manifest = _read_manifest(folder)
    return Dataset(folder, manifest, _shard_files(folder), model_path)


# --------------------------------------------------------------------------------------------
# Folders: same settings, or a new folder
# --------------------------------------------------------------------------------------------
def _settings_differ(old: dict[str, Any], new: dict[str, Any], ignore: Iterable[str] = ()) -> str | None:
    """The first setting that differs, as ``"key: old there, new now"`` (a nested one by its
    path, ``scorer.options.precision``), or ``None``. A value recorded later than a manifest was
    written (:data:`_IMPLIED`) reads, where it is absent, as what every run before it used."""
    skip = set(_UNCHECKED) | set(ignore)
    old, new = _implied(old, new), _implied(new, old)
    keys = list(new) + [k for k in old if k not in new]
    keys = [k for k in keys if k not in _DERIVED] + [k for k in keys if k in _DERIVED]  # causes first
    for key in keys:
        if key in skip or (key in _ADDED_LATER and (key not in old or key not in new)):
            continue
        if old.get(key) != new.get(key):
            where, a, b = _first_difference(key, old.get(key), new.get(key))
            a, b = json.dumps(a), json.dumps(b)
            if len(a) > 80 or len(b) > 80:
                return f"{where} differs"
            return f"{where}: {a} there, {b} now"
    return None


def _implied(manifest: dict[str, Any], other: dict[str, Any]) -> dict[str, Any]:
    """A copy of ``manifest`` with the :data:`_IMPLIED` values it lacks where ``other`` has them."""
    out = json.loads(json.dumps(manifest))
    for path, value in _IMPLIED.items():
        mine, theirs = _at(out, path[:-1]), _at(other, path[:-1])
        if isinstance(mine, dict) and isinstance(theirs, dict) and path[-1] in theirs:
            mine.setdefault(path[-1], value)
    return out


def _at(data: Any, path: Sequence[str]) -> Any:
    for key in path:
        data = data.get(key) if isinstance(data, dict) else None
    return data


def _first_difference(where: str, a: Any, b: Any) -> tuple[str, Any, Any]:
    """The path of the first key at which two JSON values differ, and the values there."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in list(b) + [k for k in a if k not in b]:
            if a.get(k) != b.get(k):
                return _first_difference(f"{where}.{k}", a.get(k), b.get(k))
    return where, a, b


def prepare_folder(out: Path, manifest: dict[str, Any]) -> dict[str, Any]:
    """Create ``out`` or check that it holds a dataset made with the same settings."""
    if out.exists() and not out.is_dir():
        raise DatasetError(f"{out} is a file; give --out a folder")
    if out.is_dir() and (out / MANIFEST).exists():
        old = _read_manifest(out)
        diff = _settings_differ(old, manifest)
        if diff is not None:
            raise DatasetError(
                f"{out} holds a dataset made with other settings ({diff}); use a new --out folder, "
                "or the same arguments to resume it"
            )
        if old.get("embedding_dim") is not None:
            manifest["embedding_dim"] = old["embedding_dim"]
        _remove_stale_temps(out)
        return manifest
    if out.is_dir() and any(p for p in out.iterdir() if not p.name.startswith(".")):
        raise DatasetError(f"{out} is not empty and is not a dataset; use a new or empty --out folder")
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / MANIFEST, manifest)
    return manifest


# --------------------------------------------------------------------------------------------
# Merging
# --------------------------------------------------------------------------------------------
def merge_datasets(sources: Sequence[str | Path], out: str | Path) -> Dataset:
    """Join shard folders made separately (``shard=(i, n)`` runs, possibly on other machines).

    Every source must have been made with the same settings (apart from ``shard``); a shard file
    present in several sources must hold the same samples. ``out`` gets a manifest equal to that
    of one full run (``shard`` null), so ``generate_dataset`` with the full settings can complete
    a merge that lacks some shards.
    """
    if not sources:
        raise InputError("give at least one dataset folder to merge")
    folders = [Path(s).expanduser() for s in sources]
    manifests = [_read_manifest(f) for f in folders]
    base = dict(manifests[0])
    for f, m in zip(folders[1:], manifests[1:], strict=True):
        diff = _settings_differ(base, m, ignore=("shard",))
        if diff is not None:
            raise DatasetError(f"{f} was made with other settings than {folders[0]} ({diff}); merge only parts of one run")
    base["shard"] = None
    base["embedding_dim"] = next((m["embedding_dim"] for m in manifests if m.get("embedding_dim") is not None), None)
    chosen: dict[str, Path] = {}
    for folder in folders:  # every shard is checked before anything is written
        for shard in _shard_files(folder):
            if shard.name in chosen:
                if not _same_samples(chosen[shard.name], shard, base):
                    raise DatasetError(
                        f"{shard.name} differs between {chosen[shard.name].parent} and {folder}; "
                        "they are not parts of one run"
                    )
                continue
            _read_shard(shard, base)
            chosen[shard.name] = shard
    out = Path(out).expanduser()
    with folder_lock(out):
        _merge_into(out, base, chosen, folders, manifests)
    return open_dataset(out)


def _merge_into(out: Path, base: dict[str, Any], chosen: dict[str, Path], folders: list[Path],
                manifests: list[dict[str, Any]]) -> None:
    base = prepare_folder(out, base)
    if base.get("embedding_dim") is not None:
        write_json_atomic(out / MANIFEST, base)
    for name, src in sorted(chosen.items()):
        dst = out / name
        if dst.exists():
            if dst.resolve() == src.resolve():
                continue
            if not _same_samples(dst, src, base):
                raise DatasetError(f"{dst} differs from {src}; merge into a new --out folder")
            continue
        _copy_atomic(src, dst)
    # the contact sheet of the part that holds the first samples; saved images of every part
    for folder, m in zip(folders, manifests, strict=True):
        holds_first = m.get("shard") is None or m["shard"][0] == 0
        sheet = folder / CONTACT_SHEET
        if holds_first and sheet.exists() and not (out / CONTACT_SHEET).exists():
            _copy_atomic(sheet, out / CONTACT_SHEET)
        images = folder / IMAGES
        if images.is_dir() and images.resolve() != (out / IMAGES).resolve():
            (out / IMAGES).mkdir(exist_ok=True)
            for png in images.glob("*.png"):
                if not (out / IMAGES / png.name).exists():
                    _copy_atomic(png, out / IMAGES / png.name)


def _same_samples(a: Path, b: Path, manifest: dict[str, Any]) -> bool:
    ca, ea, ia = _read_shard(a, manifest)
    cb, eb, ib = _read_shard(b, manifest)
    return np.array_equal(ia, ib) and np.array_equal(ca, cb) and np.allclose(ea, eb, atol=1e-5)
