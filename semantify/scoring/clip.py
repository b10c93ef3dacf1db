"""``clip``: CLIP scores through open_clip: ``logit_scale x cosine(image, text)``.

- ``model``: an open_clip model name (default ``ViT-B-32``) or a path to an open_clip model
  config JSON (``{"embed_dim": ..., "vision_cfg": {...}, "text_cfg": {...}}``).
- ``weights``: a pretrained tag such as ``openai`` (open_clip downloads it once on a connected
  machine and then reads its cache), or a local checkpoint: an open_clip state dict
  (``.safetensors``, ``.bin``, ``.pt``), OpenAI's TorchScript archive, or a Hugging Face
  snapshot folder (see :mod:`semantify.scoring.clip_weights`).
- ``quick_gelu``: the activation the weights were trained with. ``None`` (default) reads it
  from what travels with the weights (the tag's registry entry; for files the archive, the
  ``open_clip_config.json`` beside it, its cache folder, its name) and refuses to guess when
  the architecture has weights of both kinds. A choice that contradicts the weights warns.
  The choice and its reason are :attr:`ClipScorer.activation`, stored in dataset manifests.
- Weights of another architecture than ``model`` are one error naming both.
- Images are preprocessed as open_clip's inference transform does; when renders already have
  the model's input size (the usual case) that is a per-channel normalisation, done batched.
- Descriptors: the bare word by default (as the paper), or templates such as
  ``"a photo of a {} person"``, whose normalised text embeddings are averaged (an ensemble).
- ``precision``: what the towers compute in: ``float32`` (the default of the object), or
  ``bfloat16``/``float16`` under torch's autocast (the weights stay float32); ``auto`` picks
  with :func:`choose_precision` (bfloat16 on a CUDA device that has it, else float16 on CUDA,
  float32 on a CPU). The choice changes the embeddings' bits, so it is one of the scorer's
  options: a dataset's manifest records it and its scorer is rebuilt with it.
- On a CUDA device the images travel as uint8 through a pinned host buffer and are normalised
  on the device, and the images per forward pass are chosen from the device's free memory
  (:func:`encode_batch_size`).

Offline and not cached, one :class:`~semantify.errors.ScorerError` names the file to copy,
where open_clip caches it on a connected machine, and how to pass it.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import socket
import warnings
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from semantify.errors import ScorerError
from semantify.interfaces import Scorer
from semantify.nets import cores_taken, torch_threads
from semantify.scoring import clip_weights
from semantify.scoring.clip_weights import Activation, WeightsFile
from semantify.scoring.torchscript import load_torchscript_into

DEFAULT_MODEL = "ViT-B-32"
#: texts encoded on one torch thread (a few words: thread start-up and waiting cost more than the work)
SMALL_TEXT_BATCH = 32
DEFAULT_WEIGHTS = "openai"
#: what the towers can compute in (``auto`` chooses one of them for the device)
PRECISIONS = ("float32", "bfloat16", "float16")
AUTO = "auto"
#: the share of a CUDA device's free memory the image batches may take (the rest: other work,
#: the allocator's rounding, an estimate that is short)
MEMORY_SHARE = 0.5
#: the most images in one forward pass on a GPU (more gains nothing measurable and holds memory)
MAX_ENCODE_BATCH = 1024


# --------------------------------------------------------------------------------------------
# The device: precision and batch size (pure functions of what the device says, tested on CPU)
# --------------------------------------------------------------------------------------------
def choose_precision(requested: str | None, device: str, bfloat16: bool = False) -> str:
    """The precision the towers compute in on ``device`` (``"cpu"``, ``"cuda"``, ``"cuda:1"``).

    ``requested`` ``auto`` (or None): bfloat16 on a CUDA device that supports it (``bfloat16``:
    what ``torch.cuda.is_bf16_supported()`` says of it), float16 on another CUDA device, float32
    anywhere else, so a CPU computes what it always did. A named precision is used as it is, on
    any device (torch's CPU autocast does both half types; bfloat16 is fast on CPUs with AMX).
    """
    choice = AUTO if requested is None else str(requested).strip().lower()
    if choice == AUTO:
        if str(device).split(":")[0] == "cuda":
            return "bfloat16" if bfloat16 else "float16"
        return "float32"
    if choice not in PRECISIONS:
        raise ScorerError(f"CLIP precision {requested!r}: choose auto or one of {', '.join(PRECISIONS)}")
    return choice


def device_has_bfloat16(device: str) -> bool:
    """Whether ``device`` is a CUDA device that computes in bfloat16 (compute capability 8 or more)."""
    import torch

    if str(device).split(":")[0] != "cuda" or not torch.cuda.is_available():
        return False
    with torch.cuda.device(torch.device(device)):
        return bool(torch.cuda.is_bf16_supported())


def image_bytes(vision_cfg: dict[str, Any], precision: str) -> int:
    """An upper estimate of the device memory one image takes in a forward pass of the image
    tower described by open_clip's ``vision_cfg`` (no gradients: one block's activations live
    at a time). A vision transformer of ``T`` tokens, width ``W`` and ``H`` heads holds about
    ``14 T W`` values (its input, the normalised input, q, k and v, the attention output, the MLP's
    4W hidden values before and after the activation) and ``2 H T^2`` attention weights, in the
    precision's bytes, plus the float32 input image; other towers (ResNets) are counted as 64
    float32 copies of the input. Doubled for what the estimate leaves out."""
    size = vision_cfg.get("image_size", 224)
    side = int(size[0] if isinstance(size, (list, tuple)) else size)
    picture = 3 * side * side * 4
    layers, width = vision_cfg.get("layers"), vision_cfg.get("width")
    patch = vision_cfg.get("patch_size")
    if not isinstance(layers, int) or not isinstance(width, int) or not isinstance(patch, int):
        return 2 * 64 * picture
    tokens = (side // patch) ** 2 + 1
    heads = max(1, width // int(vision_cfg.get("head_width", 64)))
    values = 14 * tokens * width + 2 * heads * tokens * tokens
    return 2 * (values * (4 if precision == "float32" else 2) + picture)


def encode_batch_size(free_bytes: int, per_image: int, share: float = MEMORY_SHARE, most: int = MAX_ENCODE_BATCH) -> int:
    """Images per forward pass on a GPU: the largest power of two whose images take at most
    ``share`` of the ``free_bytes`` (``torch.cuda.mem_get_info``), from 1 to ``most``."""
    fits = int(max(0, free_bytes) * share) // max(1, int(per_image))
    batch = 1
    while batch * 2 <= min(fits, most):
        batch *= 2
    return batch


def _online(host: str = "huggingface.co", port: int = 443, timeout: float = 3.0) -> bool:
    try:
        socket.create_connection((host, port), timeout=timeout).close()
        return True
    except OSError:
        return False


def cached_weights(model_name: str, tag: str) -> str | None:
    """The local file open_clip would load for ``(model_name, tag)`` if it is cached, else None."""
    import open_clip

    cfg = open_clip.get_pretrained_cfg(model_name, tag)
    if not cfg:
        return None
    if "file" in cfg:
        return cfg["file"] if os.path.isfile(cfg["file"]) else None
    source = clip_weights.source_of(model_name, tag)
    if source.repo:
        from huggingface_hub import try_to_load_from_cache

        for name in source.filenames:
            hit = try_to_load_from_cache(repo_id=source.repo, filename=name)
            if isinstance(hit, str) and os.path.isfile(hit):
                return hit
        return None
    local = Path(source.cache_folder) / source.filenames[0]
    return str(local) if local.is_file() else None


def offline_advice(model_name: str, tag: str) -> str:
    """Which file to copy for ``(model, tag)``, where a connected machine caches it, how to pass it."""
    source = clip_weights.source_of(model_name, tag)
    names = " (or ".join(source.filenames) + ")" * (len(source.filenames) - 1)
    where = clip_weights.home_relative(source.cache_folder) + ("/snapshots/*/" if source.repo else "/")
    return (
        f"copy {names} from a connected machine, where `semantify clip fetch {model_name} {tag}` downloads it "
        f"into {where}" + (f" beside its {clip_weights.HF_CONFIG}" if source.repo else "")
        + " (cp -rL that folder: the cache holds links), and pass it with --clip-weights FOLDER or FILE"
        + ("" if model_name == DEFAULT_MODEL else f" --clip-model {model_name}")
    )


def _preprocess_overrides(cfg: dict[str, Any]) -> dict[str, Any]:
    """``create_model_and_transforms`` image options from a registry entry or a ``preprocess_cfg``."""
    keys = {"mean": "image_mean", "std": "image_std", "interpolation": "image_interpolation", "resize_mode": "image_resize_mode"}
    return {arg: cfg[key] for key, arg in keys.items() if cfg.get(key) is not None}


#: torch's random fills (``Tensor`` methods and ``torch.nn.init`` functions): what building a
#: model draws its initial weights with
RANDOM_FILLS = ("uniform_", "normal_", "trunc_normal_", "kaiming_uniform_", "kaiming_normal_", "xavier_uniform_",
                "xavier_normal_", "orthogonal_", "sparse_", "random_", "bernoulli_", "exponential_", "log_normal_",
                "cauchy_", "geometric_")


class _SkippedRandomInit:
    """A ``with`` block in which torch's random fills leave their tensor as it is (allocated, not
    drawn), remembering each tensor so skipped; :meth:`all_loaded` then says whether a model's
    state dict (which a strict load overwrites entirely) holds every one of them. Only used
    around building a model whose every weight is loaded next."""

    def __init__(self):
        import torch

        self.skipped: list[Any] = []
        fills = {getattr(torch.Tensor, n, None) for n in RANDOM_FILLS} | {getattr(torch.nn.init, n, None) for n in RANDOM_FILLS}
        fills.discard(None)
        outer = self

        class Mode(torch.overrides.TorchFunctionMode):
            def __torch_function__(self, func, types, args=(), kwargs=None):
                kwargs = kwargs or {}
                if func in fills:
                    tensor = args[0] if args else kwargs.get("tensor")
                    if tensor is not None:
                        outer.skipped.append(tensor)
                        return tensor
                return func(*args, **kwargs)

        self._mode = Mode()

    def __enter__(self) -> _SkippedRandomInit:
        self._mode.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self._mode.__exit__(*exc)

    def all_loaded(self, model) -> bool:
        """True when every skipped tensor (or the tensor it is a view of) is in ``model``'s state
        dict, so that the strict load that followed wrote it."""
        loaded = {t.untyped_storage().data_ptr() for t in model.state_dict(keep_vars=True).values()}
        ok = all(t.untyped_storage().data_ptr() in loaded for t in self.skipped)
        self.skipped.clear()
        return ok


@contextmanager
def _quiet_open_clip():
    """open_clip logs "initialized randomly" when a model is built before its weights load."""
    logger = logging.getLogger("open_clip")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def _token_lengths(tokens):
    """Tokens per row up to and including the last non-padding one (padding is 0)."""
    import torch

    positions = torch.arange(tokens.shape[1], device=tokens.device).expand_as(tokens)
    return torch.where(tokens != 0, positions + 1, 0).max(dim=1).values


def _supports_short_text(model) -> bool:
    """A standard open_clip text tower: causal attention mask, pooled at the end-of-text token."""
    import open_clip
    import torch

    mask = getattr(model, "attn_mask", None)
    if not isinstance(model, open_clip.CLIP) or mask is None or getattr(model, "text_pool_type", None) not in ("argmax", "eos"):
        return False
    causal = torch.triu(torch.ones_like(mask, dtype=torch.bool), diagonal=1)
    return bool(torch.equal(torch.isinf(mask) & (mask < 0), causal))


def _short_text(model, tokens, length: int):
    """open_clip's ``CLIP.encode_text`` on the first ``length`` token positions only."""
    from open_clip.transformer import text_global_pool
    from torch import nn

    tokens = tokens[:, :length]
    cast = model.transformer.get_cast_dtype()
    x = model.token_embedding(tokens).to(cast) + model.positional_embedding[:length].to(cast)
    x = model.ln_final(model.transformer(x, attn_mask=model.attn_mask[:length, :length]))
    x = text_global_pool(x, tokens, model.text_pool_type, eos_token_id=getattr(model, "text_eos_id", None))
    projection = model.text_projection
    if projection is not None:
        x = projection(x) if isinstance(projection, nn.Linear) else x @ projection
    return x


def _absolute_if_file(arg: str) -> str:
    """A relative path to a file (a model config, a weights file) as an absolute one; names and tags as given."""
    path = Path(arg).expanduser()
    if (arg.endswith(".json") or os.path.isfile(path)) and not path.is_absolute():
        return str(path.absolute())
    return arg


def _tokenizer(name: str):
    """open_clip's tokenizer for a model, built once a process for each model config: it reads
    and splits its whole vocabulary (about 0.1 s on an idle core), and a process may build many
    scorers of one model (one per bundle in the sliders, one per run). It holds no state a text
    changes but its cache of word pieces, so the scorers share it."""
    import json

    import open_clip

    config = json.dumps(open_clip.get_model_config(name) or {}, sort_keys=True, default=str)
    return _tokenizer_of(name, config)


@functools.lru_cache(maxsize=8)
def _tokenizer_of(name: str, config: str):  # ``config``: the key (a config JSON re-registered under the name)
    import open_clip

    return open_clip.get_tokenizer(name)


class ClipScorer(Scorer):
    """open_clip image and text towers; score = logit scale x cosine similarity."""

    name = "clip"
    needs_images = True
    vocabulary = None

    def __init__(
        self,
        model: str = DEFAULT_MODEL,
        weights: str = DEFAULT_WEIGHTS,
        device: str | None = None,
        quick_gelu: bool | None = None,
        batch_size: int = 64,
        precision: str = "float32",
    ):
        import torch

        self.model_arg = _absolute_if_file(str(model))  # a dataset made here must work from another folder
        self.weights_arg = _absolute_if_file(str(weights))
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        #: what the towers compute in (``auto`` resolved for the device): one of :data:`PRECISIONS`
        self.precision = choose_precision(precision, self.device, device_has_bfloat16(self.device))
        self.batch_size = int(batch_size)
        self._cuda = torch.device(self.device).type == "cuda"
        self._host: Any = None  # the pinned uint8 buffer images go to a CUDA device through
        self._gpu_batch: int | None = None
        #: messages about a doubtful pairing (also issued with :func:`warnings.warn`)
        self.warnings: list[str] = []
        #: the local checkpoint (None while open_clip downloads a tag)
        self.weights_file: WeightsFile | None = None
        self._weights_id: str | None = None
        self._load(quick_gelu)

    @property
    def weights_id(self) -> str | None:
        """What names the weights' contents: ``sha256:<16 hex>`` of a local file (waiting for
        its hash, read beside the build), or ``<model>:<tag>`` of open_clip's registry."""
        if self._weights_id is None and self.weights_file is not None:
            self._weights_id = "sha256:" + self.weights_file.sha256[:16]
        return self._weights_id

    # -- loading -----------------------------------------------------------------------------
    def _model_name(self) -> str:
        import open_clip

        arg = self.model_arg
        if arg.endswith(".json") or os.path.isfile(arg):
            path = Path(arg).expanduser()
            if not path.is_file():
                raise ScorerError(f"CLIP model config {path} does not exist; pass an open_clip model name or a config JSON")
            from semantify.io.schema import CLIP_MODEL_CONFIG, read_json, validate

            fix = "pass a valid open_clip model config JSON"
            cfg = read_json(path, ScorerError, fix, "CLIP model config")
            if isinstance(cfg, dict) and "model_cfg" in cfg:
                raise ScorerError(
                    f"{path} is a Hugging Face open_clip_config.json; pass the folder holding it with --clip-weights "
                    "(its activation is read from it) and the model name, or its model_cfg as its own JSON file, with --clip-model"
                )
            if not isinstance(cfg, dict) or not all(k in cfg for k in ("embed_dim", "vision_cfg", "text_cfg")):
                raise ScorerError(f"{path} is not an open_clip model config (needs embed_dim, vision_cfg, text_cfg)")
            validate(cfg, CLIP_MODEL_CONFIG, str(path), ScorerError, fix)
            open_clip.add_model_config(path)
            return path.stem
        name = arg.replace("/", "-")
        if name not in open_clip.list_models():
            raise ScorerError(
                f"unknown CLIP model {arg!r}; use an open_clip name such as ViT-B-32 "
                "(see open_clip.list_models()) or a path to a model config JSON"
            )
        return name

    def _warn(self, message: str | None) -> None:
        if message:
            self.warnings.append(message)
            warnings.warn(message, UserWarning, stacklevel=4)

    def _resolve_tag(self, name: str, tag: str, quick_gelu: bool | None) -> tuple[str, dict[str, Any], Activation]:
        """Checkpoint (a cached file, or the tag for open_clip to download), preprocessing, activation."""
        import open_clip

        tag_cfg = open_clip.get_pretrained_cfg(name, tag)
        if not tag_cfg:
            tags = ", ".join(open_clip.list_pretrained_tags_by_model(name)) or "none"
            raise ScorerError(
                f"CLIP model {name} has no pretrained weights {tag!r} (its tags: {tags}); "
                "pass a tag or a local weights file with --clip-weights FILE"
            )
        qg = bool(tag_cfg.get("quick_gelu", False))
        evidence = Activation(qg, f"open_clip's registry entry for {name}/{tag}")
        activation, warning = clip_weights.choose_activation(evidence, quick_gelu, f"CLIP weights {name}/{tag}", name)
        self._warn(warning)
        self._weights_id = f"{name}:{tag}"
        checkpoint = cached_weights(name, tag)
        if checkpoint is None:
            if not _online():
                raise ScorerError(f"CLIP weights {name}/{tag} are not cached and this machine is offline; {offline_advice(name, tag)}")
            checkpoint = tag  # open_clip downloads it into its cache
        return checkpoint, _preprocess_overrides(tag_cfg), activation

    def _resolve_file(self, name: str, quick_gelu: bool | None) -> tuple[str | None, dict[str, Any], Activation]:
        """Checkpoint path (None for TorchScript, loaded separately), preprocessing, activation."""
        import open_clip

        wf = clip_weights.locate(self.weights_arg)
        self.weights_file = wf
        model_cfg = open_clip.get_model_config(name)
        clip_weights.check_architecture(wf, name, model_cfg)
        activation, warning = clip_weights.decide_activation(wf, name, model_cfg, quick_gelu)
        self._warn(warning)
        wf.hash_in_background()  # read when the reference is (weights_id), after the model is built
        if wf.hf_config is not None:  # as open_clip's local-dir loading merges it
            preprocess = _preprocess_overrides(wf.hf_config.get("preprocess_cfg") or {})
        else:  # as the tag its cache folder holds
            _, hits = clip_weights.registry_entries(wf.path)
            preprocess = _preprocess_overrides(hits[0][2]) if hits else {}
        return (None if wf.format == "torchscript" else str(wf.path)), preprocess, activation

    def _load(self, quick_gelu: bool | None) -> None:
        import open_clip
        import torch

        name = self._model_name()
        weights = self.weights_arg
        if clip_weights.looks_like_path(weights, tuple(open_clip.list_pretrained_tags_by_model(name))):
            checkpoint, preprocess_overrides, activation = self._resolve_file(name, quick_gelu)
        else:
            checkpoint, preprocess_overrides, activation = self._resolve_tag(name, weights, quick_gelu)
        self.activation = activation
        self.quick_gelu = bool(activation.quick_gelu)
        # force_quick_gelu turns it on; a model config that has it on is turned off explicitly
        model_cfg = open_clip.get_model_config(name) or {}
        activation_kwargs: dict[str, Any] = (
            {"force_quick_gelu": True} if self.quick_gelu else ({"quick_gelu": False} if model_cfg.get("quick_gelu") else {})
        )
        def build(skip_random_init: bool):
            with _quiet_open_clip(), (_SkippedRandomInit() if skip_random_init else contextlib.nullcontext()) as skipped:
                model, _, preprocess = open_clip.create_model_and_transforms(
                    name, pretrained=checkpoint, device="cpu", **activation_kwargs, **preprocess_overrides
                )
            if checkpoint is None and self.weights_file is not None:
                load_torchscript_into(model, self.weights_file.path)
            return model, preprocess, skipped

        try:
            # every weight is then loaded (strictly), so drawing random ones first is wasted time
            # (half the build of ViT-B-32); a tensor the load did not fill means building again
            model, preprocess, skipped = build(True)
            if not skipped.all_loaded(model):
                model, preprocess, _ = build(False)
        except ScorerError:
            raise
        except Exception as exc:  # noqa: BLE001 - open_clip raises RuntimeError/KeyError/OSError...
            raise self._load_error(name, exc) from None
        model = model.to(self.device).eval()
        self._model = model
        self._cut_padding: bool | None = None  # decided on the first text batch
        self._preprocess = preprocess
        self._tokenizer = _tokenizer(name)
        self.model_name = name
        size = model.visual.image_size
        self.image_size = tuple(size) if isinstance(size, (tuple, list)) else (int(size), int(size))
        mean, std = self._normalisation(preprocess)
        self._mean = torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1)
        self._std = torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1)
        with torch.no_grad():
            self.scale = float(model.logit_scale.exp().item())
        self.embedding_dim = int(model.text_projection.shape[1]) if getattr(model, "text_projection", None) is not None else None

    def _load_error(self, name: str, exc: Exception) -> ScorerError:
        """One line for a failed load: another architecture names both, anything else its first line."""
        text = str(exc)
        if self.weights_file is not None and any(s in text for s in ("size mismatch", "Missing key", "Unexpected key", "changed")):
            return ScorerError(clip_weights.mismatch_message(self.weights_file, name))
        first = text.strip().splitlines()[0] if text.strip() else type(exc).__name__
        return ScorerError(
            f"cannot load CLIP {name} with weights {self.weights_arg!r}: {first[:300]}; check that --clip-weights "
            "matches --clip-model (or pass a matching local file with --clip-weights FILE)"
        )

    @staticmethod
    def _normalisation(preprocess) -> tuple[list[float], list[float]]:
        from torchvision.transforms import Normalize

        for t in getattr(preprocess, "transforms", []):
            if isinstance(t, Normalize):
                return list(map(float, t.mean)), list(map(float, t.std))
        raise ScorerError("open_clip's preprocessing has no Normalize step; this CLIP model is not supported")

    # -- embedding ---------------------------------------------------------------------------
    def preprocess(self, images: np.ndarray):
        """``(N, H, W, 3)`` uint8 -> ``(N, 3, h, w)`` float tensor exactly as open_clip prepares it."""
        import torch

        images = np.asarray(images)
        if images.shape[1:3] == self.image_size:  # open_clip's resize and crop are identities here
            return self._normalise(torch.from_numpy(np.ascontiguousarray(images)))
        from PIL import Image

        return torch.stack([self._preprocess(Image.fromarray(img)) for img in images])

    def autocast(self):
        """A ``with`` block computing in :attr:`precision` (torch's autocast; nothing for float32).
        Autocast is per thread, so it is entered where the towers run."""
        import torch

        if self.precision == "float32":
            return contextlib.nullcontext()
        return torch.autocast(torch.device(self.device).type, dtype=getattr(torch, self.precision))

    def images_per_pass(self) -> int:
        """Images per forward pass: :attr:`batch_size` on a CPU; on a CUDA device what its free
        memory holds (:func:`encode_batch_size`, measured once, after the model is on it)."""
        if not self._cuda:
            return self.batch_size
        if self._gpu_batch is None:
            import open_clip
            import torch

            free, _ = torch.cuda.mem_get_info(torch.device(self.device))
            vision = (open_clip.get_model_config(self.model_name) or {}).get("vision_cfg") or {}
            self._gpu_batch = encode_batch_size(free, image_bytes(vision, self.precision))
        return self._gpu_batch

    def to_device(self, images: np.ndarray, pinned: bool | None = None):
        """``(N, H, W, 3)`` uint8 images at the model's input size -> the normalised ``(N, 3, H, W)``
        float32 tensor on the device, computed there: the uint8 pixels (a quarter of the float
        bytes) are copied into a reused pinned host buffer (``pinned``: by default on CUDA) and
        sent without blocking. The buffer is written again only after the pass that read it has
        returned its embeddings to the host, which waits for the copy."""
        import torch

        pinned = self._cuda if pinned is None else pinned
        pixels = torch.from_numpy(np.ascontiguousarray(images))
        if pinned:
            if self._host is None or self._host.numel() < pixels.numel():
                self._host = torch.empty(pixels.numel(), dtype=torch.uint8, pin_memory=True)
            staged = self._host[: pixels.numel()].view(pixels.shape)
            staged.copy_(pixels)
            pixels = staged
        return self._normalise(pixels.to(self.device, non_blocking=pinned))

    def _normalise(self, pixels):
        """``(N, H, W, 3)`` uint8 pixels -> ``(N, 3, H, W)`` float32, normalised where they are."""
        x = pixels.permute(0, 3, 1, 2).float().div_(255.0)
        return (x - self._mean.to(x.device)) / self._std.to(x.device)

    def encode_images(self, images: np.ndarray) -> np.ndarray:
        """``(N, E)`` unit-length float32 embeddings of ``(N, H, W, 3)`` uint8 images, in batches."""
        import torch

        out = []
        step = self.images_per_pass()
        with torch.no_grad(), self.autocast():
            for start in range(0, len(images), step):
                chunk = np.asarray(images[start : start + step])
                if self._cuda and chunk.shape[1:3] == self.image_size:
                    x = self.to_device(chunk)
                else:  # as the CPU always did (and open_clip's resize for other sizes)
                    x = self.preprocess(chunk).to(self.device)
                e = self._model.encode_image(x)
                out.append(torch.nn.functional.normalize(e.float(), dim=-1).cpu().numpy())
        return np.concatenate(out) if out else np.zeros((0, self.embedding_dim or 0), np.float32)

    def encode_texts(self, texts: Sequence[str]) -> np.ndarray:
        """``(T, E)`` unit-length float32 text embeddings, in batches of similar token length."""
        import torch

        texts = list(texts)
        if not texts:
            return np.zeros((0, self.embedding_dim or 0), np.float32)
        tokens = self._tokenizer(texts)
        lengths = _token_lengths(tokens)
        order = np.argsort(lengths.numpy(), kind="stable")  # short words together: short batches
        out = np.zeros((len(texts), 0), np.float32)
        # a few words are fastest on one thread (on the busy 2-core machine 3 words took 0.65 s on one
        # and 6 s on two: the threads wait for each other), and so are many when the cores are taken
        # by other work; the same embeddings, bit for bit, on 1, 2 or 4 threads
        few = len(texts) <= SMALL_TEXT_BATCH
        threads = torch_threads(1) if few or cores_taken() else contextlib.nullcontext()
        with torch.no_grad(), threads, self.autocast():
            for start in range(0, len(texts), 256):
                rows = torch.from_numpy(order[start : start + 256])
                e = self._encode_tokens(tokens[rows], int(lengths[rows].max()))
                e = torch.nn.functional.normalize(e.float(), dim=-1).cpu().numpy()
                if out.shape[1] == 0:
                    out = np.zeros((len(texts), e.shape[1]), np.float32)
                out[order[start : start + 256]] = e
        return out

    def _encode_tokens(self, tokens, length: int):
        """The text tower on ``(B, context)`` tokens. A causal CLIP text tower pooled at the end
        of the text never looks past it, so the padding after ``length`` tokens is cut off:
        a word of a few tokens then costs a few positions instead of the whole context (77),
        about 8x faster for single words. Checked against the full tower once per scorer."""
        import torch

        model = self._model
        tokens = tokens.to(self.device)
        if self._cut_padding is None:
            self._cut_padding = _supports_short_text(model)
            if self._cut_padding:  # compare with open_clip's own path on these tokens once, in float32
                with torch.autocast(torch.device(self.device).type, enabled=False):
                    full = model.encode_text(tokens[:4])
                    short = _short_text(model, tokens[:4], int(_token_lengths(tokens[:4]).max()))
                self._cut_padding = bool(torch.allclose(full, short, atol=1e-4 * float(full.abs().max()) + 1e-6))
        if self._cut_padding and length < tokens.shape[1]:
            return _short_text(model, tokens, length)
        return model.encode_text(tokens)

    def embed_samples(self, images=None, vertices=None, faces=None) -> np.ndarray:
        """``(B, n_views, E)`` unit-length image embeddings of ``(B, n_views, H, W, 3)`` renders."""
        if images is None:
            raise ScorerError("the clip scorer scores images: render the samples first")
        images = np.asarray(images)
        if images.ndim != 5 or images.shape[-1] != 3:
            raise ScorerError(f"images must be (B, n_views, H, W, 3) uint8, got {images.shape}")
        b, v = images.shape[:2]
        flat = self.encode_images(images.reshape(b * v, *images.shape[2:]))
        return flat.reshape(b, v, -1).astype(np.float32)

    def embed_descriptors(self, descriptors, templates=None) -> np.ndarray:
        """``(K, E)``: the bare words, or the renormalised mean over ``templates`` per word."""
        words = [str(d) for d in descriptors]
        if not words:
            raise ScorerError("no descriptors to score; give at least one")
        if not templates:
            return self.encode_texts(words).astype(np.float32)
        for t in templates:
            if t.count("{}") != 1:
                raise ScorerError(f"template {t!r} must contain {{}} exactly once")
        texts = [t.format(w) for w in words for t in templates]
        e = self.encode_texts(texts).reshape(len(words), len(templates), -1).mean(1)
        return (e / np.linalg.norm(e, axis=-1, keepdims=True)).astype(np.float32)

    @property
    def options(self) -> dict[str, Any]:
        return {"model": self.model_arg, "weights": self.weights_arg, "quick_gelu": self.quick_gelu,
                "precision": self.precision}

    def reference(self) -> dict[str, Any]:
        """``{name, options, weights_id, activation: {quick_gelu, reason}}`` (the manifest's ``scorer``;
        ``options`` holds the precision the towers computed in)."""
        activation = {"quick_gelu": self.quick_gelu, "reason": self.activation.reason}
        return {"name": self.name, "options": self.options, "weights_id": self.weights_id, "activation": activation}


# --------------------------------------------------------------------------------------------
# Checking weights by hand (``semantify clip check``)
# --------------------------------------------------------------------------------------------
def probe_image(size: tuple[int, int]) -> np.ndarray:
    """A fixed ``(H, W, 3)`` uint8 test picture: colour ramps and a checkerboard, the same everywhere."""
    h, w = size
    y, x = np.mgrid[0:h, 0:w]
    checker = ((x // max(1, w // 8) + y // max(1, h // 8)) % 2) * 255
    return np.stack([x * 255 // max(1, w - 1), y * 255 // max(1, h - 1), checker], axis=-1).astype(np.uint8)


@dataclass
class WeightsCheck:
    """What ``semantify clip check`` reports about a checkpoint."""

    model: str
    model_reason: str
    weights: str
    format: str  # a few words, e.g. "OpenAI TorchScript archive"
    sha256: str | None  # None for a tag that is not cached
    activation: Activation
    logit_scale: float
    image_embedding: np.ndarray  # (E,) of :func:`probe_image`
    word: str
    word_embedding: np.ndarray  # (E,)
    score: float  # logit scale x cosine
    warnings: list[str]


def check_weights(
    weights: str, model: str | None = None, quick_gelu: bool | None = None, device: str | None = None, word: str = "person"
) -> WeightsCheck:
    """Load ``weights`` as :class:`ClipScorer` would and report what was decided and why.

    Without ``model`` the architecture is read from the weights (their ``open_clip_config.json``,
    their cache folder, the shapes of their tensors), else the default.
    """
    import open_clip

    reason = "given with --clip-model"
    if model is None:
        model, reason = DEFAULT_MODEL, "the default"
        if clip_weights.looks_like_path(weights, tuple(tag for _, tag in open_clip.list_pretrained())):
            guessed, why = clip_weights.guess_model(clip_weights.locate(weights))
            model, reason = (guessed, f"from {why}") if guessed else (DEFAULT_MODEL, f"the default ({why})")
    scorer = ClipScorer(model=model, weights=weights, device=device, quick_gelu=quick_gelu)
    image = scorer.encode_images(probe_image(scorer.image_size)[None])[0]
    text = scorer.encode_texts([word])[0]
    wf = scorer.weights_file
    cached = None if wf else cached_weights(scorer.model_name, weights)
    return WeightsCheck(
        model=scorer.model_name, model_reason=reason, weights=str(wf.given if wf else cached or weights),
        format=wf.label if wf else f"open_clip's cached weights for the tag {weights!r}",
        sha256=wf.sha256 if wf else (clip_weights.sha256_of(cached) if cached else None),
        activation=scorer.activation, logit_scale=scorer.scale, image_embedding=image, word=word,
        word_embedding=text, score=float(scorer.scale * image @ text), warnings=list(scorer.warnings),
    )
