"""``clip``: CLIP scores through open_clip: ``logit_scale x cosine(image, text)``.

- ``model``: an open_clip model name (default ``ViT-B-32``) or a path to an open_clip model
  config JSON (``{"embed_dim": ..., "vision_cfg": {...}, "text_cfg": {...}}``).
- ``weights``: a pretrained tag such as ``openai`` (open_clip downloads it once on a connected
  machine and then reads its cache) or a local checkpoint file (``.safetensors``, or a
  ``.bin``/``.pt`` state dict read with ``weights_only=True``).
- ``quick_gelu``: the activation the weights were trained with. ``None`` (default) decides:
  the pretrained tag's setting (True for OpenAI's weights), and for a file True when its name
  contains ``openai``. The wrong choice silently degrades every embedding, so set it for files.
- Images are preprocessed as open_clip's inference transform does; when renders already have
  the model's input size (the usual case) that is a per-channel normalisation, done batched.
- Descriptors: the bare word by default (as the paper), or templates such as
  ``"a photo of a {} person"``, whose normalised text embeddings are averaged (an ensemble).

Offline and not cached, one :class:`~semantify.errors.ScorerError` says how to pass a file.
"""

from __future__ import annotations

import hashlib
import os
import socket
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from semantify.errors import ScorerError
from semantify.interfaces import Scorer

DEFAULT_MODEL = "ViT-B-32"
DEFAULT_WEIGHTS = "openai"
_HF_WEIGHT_NAMES = ("open_clip_model.safetensors", "open_clip_pytorch_model.bin")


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
    hub = cfg.get("hf_hub", "")
    if hub:
        try:
            from huggingface_hub import try_to_load_from_cache
        except ImportError:  # pragma: no cover
            try_to_load_from_cache = None
        if try_to_load_from_cache is not None:
            repo, filename = os.path.split(hub)  # "org/name/" (default file) or "org/name/file.bin"
            names = [filename] if filename else []
            for name in names + list(_HF_WEIGHT_NAMES):
                hit = try_to_load_from_cache(repo_id=repo, filename=name)
                if isinstance(hit, str) and os.path.isfile(hit):
                    return hit
    url = cfg.get("url", "")
    if url:
        local = Path("~/.cache/clip").expanduser() / os.path.basename(url)
        if local.is_file():
            return str(local)
    return None


def file_id(path: str | Path) -> str:
    """``sha256:`` + the first 16 hex digits of a file's hash (identifies weights in manifests)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return "sha256:" + h.hexdigest()[:16]


def _absolute_if_file(arg: str) -> str:
    """A relative path to a file (a model config, a weights file) as an absolute one; names and tags as given."""
    path = Path(arg).expanduser()
    if (arg.endswith(".json") or path.is_file()) and not path.is_absolute():
        return str(path.absolute())
    return arg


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
    ):
        import torch

        self.model_arg = _absolute_if_file(str(model))  # a dataset made here must work from another folder
        self.weights_arg = _absolute_if_file(str(weights))
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        self.batch_size = int(batch_size)
        self._load(quick_gelu)

    # -- loading -----------------------------------------------------------------------------
    def _model_name(self) -> str:
        import open_clip

        arg = self.model_arg
        if arg.endswith(".json") or os.path.isfile(arg):
            path = Path(arg).expanduser()
            if not path.is_file():
                raise ScorerError(f"CLIP model config {path} does not exist; pass an open_clip model name or a config JSON")
            from semantify.schema import read_json

            cfg = read_json(path, ScorerError, "pass a valid open_clip model config JSON", "CLIP model config")
            if isinstance(cfg, dict) and "model_cfg" in cfg:
                raise ScorerError(
                    f"{path} is a Hugging Face open_clip_config.json; pass the model config inside it "
                    "(its model_cfg) as its own JSON file"
                )
            if not isinstance(cfg, dict) or not all(k in cfg for k in ("embed_dim", "vision_cfg", "text_cfg")):
                raise ScorerError(f"{path} is not an open_clip model config (needs embed_dim, vision_cfg, text_cfg)")
            open_clip.add_model_config(path)
            return path.stem
        name = arg.replace("/", "-")
        if name not in open_clip.list_models():
            raise ScorerError(
                f"unknown CLIP model {arg!r}; use an open_clip name such as ViT-B-32 "
                "(see open_clip.list_models()) or a path to a model config JSON"
            )
        return name

    def _load(self, quick_gelu: bool | None) -> None:
        import open_clip
        import torch

        name = self._model_name()
        weights = self.weights_arg
        preprocess_overrides: dict[str, Any] = {}
        path = Path(weights).expanduser()
        if path.is_file():
            checkpoint = str(path)
            self.weights_id = file_id(path)
            auto_quick = "openai" in path.name.lower()
        elif os.sep in weights or weights.endswith((".safetensors", ".bin", ".pt", ".pth")):
            raise ScorerError(f"CLIP weights file {weights} does not exist; pass an existing file with --clip-weights")
        else:
            tag_cfg = open_clip.get_pretrained_cfg(name, weights)
            if not tag_cfg:
                tags = ", ".join(open_clip.list_pretrained_tags_by_model(name)) or "none"
                raise ScorerError(
                    f"CLIP model {name} has no pretrained weights {weights!r} (its tags: {tags}); "
                    "pass a tag or a local weights file with --clip-weights FILE"
                )
            auto_quick = bool(tag_cfg.get("quick_gelu", False))
            self.weights_id = f"{name}:{weights}"
            checkpoint = cached_weights(name, weights)
            if checkpoint is not None:
                preprocess_overrides = {
                    "image_mean": tag_cfg.get("mean"),
                    "image_std": tag_cfg.get("std"),
                    "image_interpolation": tag_cfg.get("interpolation"),
                    "image_resize_mode": tag_cfg.get("resize_mode"),
                }
            elif not _online():
                raise ScorerError(
                    f"CLIP weights {name}/{weights} are not cached and this machine is offline; run once on a "
                    "connected machine (open_clip caches them), or download an open_clip checkpoint and pass "
                    "it with --clip-weights FILE (and --clip-model NAME)"
                )
            else:
                checkpoint = weights  # open_clip downloads it into its cache
        self.quick_gelu = auto_quick if quick_gelu is None else bool(quick_gelu)
        try:
            model, _, preprocess = open_clip.create_model_and_transforms(
                name,
                pretrained=checkpoint,
                device=self.device,
                force_quick_gelu=self.quick_gelu,
                **{k: v for k, v in preprocess_overrides.items() if v is not None},
            )
        except ScorerError:
            raise
        except Exception as exc:  # noqa: BLE001 - open_clip raises RuntimeError/KeyError/OSError...
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ScorerError(
                f"cannot load CLIP {name} with weights {weights!r}: {first[:300]}; check that --clip-weights "
                "matches --clip-model (or pass a matching local file with --clip-weights FILE)"
            ) from None
        model.eval()
        self._model = model
        self._preprocess = preprocess
        self._tokenizer = open_clip.get_tokenizer(name)
        self.model_name = name
        size = model.visual.image_size
        self.image_size = tuple(size) if isinstance(size, (tuple, list)) else (int(size), int(size))
        mean, std = self._normalisation(preprocess)
        self._mean = torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1)
        self._std = torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1)
        with torch.no_grad():
            self.scale = float(model.logit_scale.exp().item())
        self.embedding_dim = int(model.text_projection.shape[1]) if getattr(model, "text_projection", None) is not None else None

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
            x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float().div_(255.0)
            return (x - self._mean) / self._std
        from PIL import Image

        return torch.stack([self._preprocess(Image.fromarray(img)) for img in images])

    def encode_images(self, images: np.ndarray) -> np.ndarray:
        """``(N, E)`` unit-length float32 embeddings of ``(N, H, W, 3)`` uint8 images, in batches."""
        import torch

        out = []
        with torch.no_grad():
            for start in range(0, len(images), self.batch_size):
                x = self.preprocess(images[start : start + self.batch_size]).to(self.device)
                e = self._model.encode_image(x)
                out.append(torch.nn.functional.normalize(e.float(), dim=-1).cpu().numpy())
        return np.concatenate(out) if out else np.zeros((0, self.embedding_dim or 0), np.float32)

    def encode_texts(self, texts: Sequence[str]) -> np.ndarray:
        """``(T, E)`` unit-length float32 text embeddings."""
        import torch

        out = []
        with torch.no_grad():
            for start in range(0, len(texts), 256):
                tokens = self._tokenizer(list(texts[start : start + 256])).to(self.device)
                e = self._model.encode_text(tokens)
                out.append(torch.nn.functional.normalize(e.float(), dim=-1).cpu().numpy())
        return np.concatenate(out)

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
        return {"model": self.model_arg, "weights": self.weights_arg, "quick_gelu": self.quick_gelu}

    def reference(self) -> dict[str, Any]:
        return {"name": self.name, "options": self.options, "weights_id": self.weights_id}
