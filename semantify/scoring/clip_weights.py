"""CLIP weights as users bring them: what a file is, what it was trained as, and how to get one.

Formats, told from the file's first bytes (never its name):

- open_clip state dicts: ``.safetensors``, or ``.bin``/``.pt``/``.pth`` read by open_clip with
  ``torch.load(weights_only=True)``;
- OpenAI's TorchScript archive (``ViT-B-32.pt`` of the original CLIP package), read without
  running it (:mod:`semantify.scoring.torchscript`);
- a Hugging Face snapshot folder given as the path: its checkpoint
  (``open_clip_model.safetensors``, ``open_clip_pytorch_model.bin``, ...) and the
  ``open_clip_config.json`` beside it.

The activation (QuickGELU or GELU) is not stored in a state dict, and the wrong one silently
degrades every embedding, so :func:`activation_evidence` reads it from what travels with the
weights, in this order: the TorchScript archive's own module types; the Hugging Face
``open_clip_config.json`` beside the file (its ``model_cfg``); the Hugging Face cache or repo
folder the file sits in (``models--timm--vit_base_patch32_clip_224.openai``), looked up in
open_clip's pretrained-tag registry; the model config; and only then the file's name. (A
config that lacks ``quick_gelu`` means GELU, but yields to the folder and the model config.)
"""

from __future__ import annotations

import hashlib
import os
import re
import threading
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from semantify.errors import ScorerError
from semantify.scoring.torchscript import read_torchscript

HF_CONFIG = "open_clip_config.json"
#: checkpoint names in a Hugging Face snapshot folder, most preferred first (as open_clip's)
HF_WEIGHT_NAMES = (
    "open_clip_model.safetensors", "open_clip_pytorch_model.safetensors", "open_clip_pytorch_model.bin",
    "open_clip_pytorch_model.pth", "model.safetensors", "pytorch_model.bin", "pytorch_model.pth", "model.pth",
)
WEIGHT_SUFFIXES = (".safetensors", ".bin", ".pt", ".pth")

FORMAT_LABELS = {
    "safetensors": "open_clip state dict (safetensors)",
    "torch": "open_clip state dict (torch.save)",
    "torchscript": "OpenAI TorchScript archive",
}


# --------------------------------------------------------------------------------------------
# Locating and naming the weights
# --------------------------------------------------------------------------------------------
@dataclass
class WeightsFile:
    """A local checkpoint and what lies beside it."""

    path: Path  # the checkpoint file itself
    given: Path  # what was passed: the file, or the snapshot folder holding it
    format: str  # "safetensors", "torch" or "torchscript"
    hf_config: dict[str, Any] | None = None  # the open_clip_config.json beside it
    _sha256: str | None = field(default=None, repr=False)
    _hashing: tuple[threading.Thread, dict[str, Any]] | None = field(default=None, repr=False)

    @property
    def label(self) -> str:
        return FORMAT_LABELS[self.format] + (" in a Hugging Face snapshot folder" if self.given.is_dir() else "")

    def hash_in_background(self) -> None:
        """Start reading the file's sha256 on a thread of its own, so that building a model from
        the file goes on meanwhile (hashing and reading let go of the GIL: ViT-B-32's 600 MB take
        half a second); :attr:`sha256` waits for it."""
        if self._sha256 is not None or self._hashing is not None:
            return
        box: dict[str, Any] = {}

        def work() -> None:
            try:
                box["sha256"] = sha256_of(self.path)
            except BaseException as exc:  # noqa: BLE001 - raised where the hash is read
                box["error"] = exc

        thread = threading.Thread(target=work, name="semantify-sha256", daemon=True)
        thread.start()
        self._hashing = (thread, box)

    @property
    def sha256(self) -> str:
        if self._sha256 is None:
            if self._hashing is not None:
                thread, box = self._hashing
                thread.join()
                self._hashing = None
                if "error" in box:
                    raise box["error"]
                self._sha256 = box["sha256"]
            else:
                self._sha256 = sha256_of(self.path)
        return self._sha256


def sha256_of(path: str | Path) -> str:
    """The hex sha256 of a file, read in blocks."""
    from semantify.io.schema import open_regular

    h = hashlib.sha256()
    with open_regular(path, ScorerError, "CLIP weights file") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def looks_like_path(weights: str, tags: tuple[str, ...] = ()) -> bool:
    """True when ``--clip-weights`` names a file or folder rather than one of the pretrained ``tags``."""
    if os.sep in weights or "/" in weights or weights.endswith(WEIGHT_SUFFIXES):
        return True
    return weights not in tags and os.path.exists(weights)


def locate(weights: str | Path) -> WeightsFile:
    """The checkpoint a path names (a file, or a snapshot folder), its format and HF config."""
    from semantify.io.schema import regular_file

    given = Path(weights).expanduser()
    fix = "; pass an existing file or snapshot folder with --clip-weights"
    path = _checkpoint_in(given) if os.path.isdir(given) else given
    regular_file(path, ScorerError, "CLIP weights file", fix)  # a dangling link, a FIFO or /dev/zero says so
    return WeightsFile(path=path, given=given, format=file_format(path), hf_config=_read_hf_config(path.parent))


def _checkpoint_in(folder: Path) -> Path:
    for name in HF_WEIGHT_NAMES:
        if (folder / name).exists():
            return folder / name
    found = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix in WEIGHT_SUFFIXES)
    if len(found) == 1:
        return found[0]
    names = ", ".join(p.name for p in found) or "none"
    raise ScorerError(
        f"{folder} holds no single CLIP checkpoint (weight files: {names}); pass the file itself "
        f"with --clip-weights, or a snapshot folder with {HF_WEIGHT_NAMES[0]}"
    )


def file_format(path: Path) -> str:
    """``safetensors``, ``torch`` or ``torchscript``, from the file's first bytes."""
    from semantify.io.schema import open_regular

    try:
        with open_regular(path, ScorerError, "CLIP weights file") as f:
            head = f.read(9)
    except OSError as exc:
        raise ScorerError(f"cannot read CLIP weights {path} ({exc.strerror}); check the path and its permissions") from None
    if len(head) == 9 and head[8:9] == b"{":  # safetensors: u64 header length, then JSON
        return "safetensors"
    if head[:4] == b"PK\x03\x04":
        try:
            with zipfile.ZipFile(path) as zf:
                names = zf.namelist()
        except zipfile.BadZipFile:
            raise ScorerError(f"CLIP weights {path} are a damaged zip file; copy them again") from None
        return "torchscript" if any(n.endswith("/constants.pkl") for n in names) else "torch"
    if head[:1] == b"\x80":  # a legacy torch.save pickle: open_clip reads it with weights_only=True
        return "torch"
    raise ScorerError(
        f"{path} is not a CLIP checkpoint (neither safetensors, a torch state dict nor a TorchScript "
        "archive); pass the weights file itself, e.g. open_clip_model.safetensors"
    )


def _read_hf_config(folder: Path) -> dict[str, Any] | None:
    path = folder / HF_CONFIG
    if not path.exists() and not path.is_symlink():
        return None
    from semantify.io.schema import OPEN_CLIP_CONFIG, read_checked

    return read_checked(path, OPEN_CLIP_CONFIG, ScorerError, "copy open_clip_config.json again from the same "
                        "snapshot or delete it", "open_clip config")


def registry_entries(path: Path) -> tuple[str, list[tuple[str, str, dict[str, Any]]]]:
    """open_clip's ``(model, tag, cfg)`` entries for the folder a checkpoint lies in, and that
    folder's name: a Hugging Face cache folder (``models--org--name``) names its repo; a folder
    named like a repo (``vit_base_patch32_clip_224.openai``) is a snapshot copied under its name."""
    import open_clip

    folders = [p.name for p in Path(path).absolute().parents][:4]  # <rev>/snapshots/models--org--name
    cache = {f"{m.group(1)}/{m.group(2)}".lower(): f for f in folders if (m := re.fullmatch(r"models--(.+?)--(.+)", f))}
    named = {f.lower(): f for f in folders}
    label, hits = "", []
    for model, tag in open_clip.list_pretrained():
        cfg = open_clip.get_pretrained_cfg(model, tag)
        repo = os.path.split(str(cfg.get("hf_hub") or ""))[0].lower()  # "org/name/" or "org/name/file"
        if not repo:
            continue
        folder = cache.get(repo) if cache else named.get(repo.split("/")[-1])
        if folder:
            label = folder
            hits.append((model, tag, cfg))
    if cache and not hits:
        label = next(iter(cache.values()))
    return label, hits


# --------------------------------------------------------------------------------------------
# The activation
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Activation:
    """``quick_gelu`` (None: nothing says) and the reason, in words a user can check."""

    quick_gelu: bool | None
    reason: str

    @property
    def name(self) -> str:
        return "QuickGELU" if self.quick_gelu else "GELU"


def activation_evidence(wf: WeightsFile, model_name: str, model_cfg: dict[str, Any] | None) -> Activation:
    """What the weights themselves say about their activation (``quick_gelu=None`` if nothing)."""
    if wf.format == "torchscript":
        kinds = read_torchscript(wf.path, tensors=False).module_types
        if "QuickGELU" in kinds:
            return Activation(True, "the TorchScript archive's own modules are QuickGELU")
        if "GELU" in kinds:
            return Activation(False, "the TorchScript archive's own modules are GELU")
    unset = None  # a config without the key builds GELU in open_clip, but says less than one with it
    if wf.hf_config is not None:
        if "quick_gelu" in wf.hf_config["model_cfg"]:
            qg = bool(wf.hf_config["model_cfg"]["quick_gelu"])
            return Activation(qg, f"the {HF_CONFIG} beside it sets quick_gelu: {str(qg).lower()}")
        unset = Activation(False, f"the {HF_CONFIG} beside it does not set quick_gelu (open_clip builds GELU)")
    label, hits = registry_entries(wf.path)
    settings = {bool(cfg.get("quick_gelu", False)) for _, _, cfg in hits}
    if len(settings) == 1:
        qg = settings.pop()
        model, tag, _ = min(hits, key=lambda h: len(h[0]))
        return Activation(qg, f"its folder {label} holds open_clip's {model}/{tag} weights, trained with {'QuickGELU' if qg else 'GELU'}")
    if label and "openai" in label.lower():
        return Activation(True, f"its folder {label} names OpenAI's weights, trained with QuickGELU")
    if model_cfg and model_cfg.get("quick_gelu"):
        return Activation(True, f"the model config {model_name} sets quick_gelu")
    return unset or _from_file_name(wf.path.name, model_name)


def _from_file_name(name: str, model_name: str) -> Activation:
    import open_clip

    low = name.lower()
    base = model_name.removesuffix("-quickgelu")
    tags = [t for t in open_clip.list_pretrained_tags_by_model(base) if t.lower() in low]
    if tags:
        tag = max(tags, key=len)
        qg = bool(open_clip.get_pretrained_cfg(base, tag).get("quick_gelu", False))
        return Activation(qg, f"its file name names open_clip's {base}/{tag} weights, trained with {'QuickGELU' if qg else 'GELU'}")
    if "openai" in low:
        return Activation(True, "its file name names OpenAI's weights, trained with QuickGELU")
    if "quickgelu" in low:
        return Activation(True, "its file name says quickgelu")
    return Activation(None, "nothing in or beside the file says")


def quick_gelu_tags(model_name: str) -> list[str]:
    """open_clip's pretrained tags of this architecture whose weights need QuickGELU."""
    import open_clip

    base = model_name.removesuffix("-quickgelu")
    return [t for t in open_clip.list_pretrained_tags_by_model(base) if open_clip.get_pretrained_cfg(base, t).get("quick_gelu")]


def choose_activation(
    evidence: Activation, quick_gelu: bool | None, what: str, model_name: str
) -> tuple[Activation, str | None]:
    """The activation to build from the weights' ``evidence`` and the caller's ``quick_gelu``,
    and a warning when a forced choice contradicts the weights. With neither, an architecture
    that has weights of both kinds is refused rather than guessed."""
    if quick_gelu is not None:
        flag = "--quick-gelu" if quick_gelu else "--no-quick-gelu"
        chosen = Activation(bool(quick_gelu), f"set with {flag}")
        warning = None
        if evidence.quick_gelu is not None and evidence.quick_gelu != chosen.quick_gelu:
            warning = (
                f"{what} were trained with {evidence.name} ({evidence.reason}) but {flag} builds {chosen.name}: "
                f"every embedding will be degraded; drop {flag} unless you know better"
            )
        return chosen, warning
    if evidence.quick_gelu is not None:
        return evidence, None
    needing = quick_gelu_tags(model_name)
    if needing:
        raise ScorerError(
            f"cannot tell which activation {what} were trained with: nothing in or beside the file says (no "
            f"{HF_CONFIG}, no Hugging Face cache folder, no tag in its name), and {model_name} weights differ "
            f"({', '.join(needing)} use QuickGELU, the others GELU); pass --quick-gelu for OpenAI's weights or "
            "--no-quick-gelu for the others"
        )
    return Activation(False, f"no pretrained {model_name} weights in open_clip's registry use QuickGELU"), None


def decide_activation(
    wf: WeightsFile, model_name: str, model_cfg: dict[str, Any] | None, quick_gelu: bool | None
) -> tuple[Activation, str | None]:
    """:func:`choose_activation` for a local checkpoint, from :func:`activation_evidence`."""
    return choose_activation(activation_evidence(wf, model_name, model_cfg), quick_gelu, f"CLIP weights {wf.given}", model_name)


# --------------------------------------------------------------------------------------------
# Which architecture a checkpoint is
# --------------------------------------------------------------------------------------------
def weight_shapes(wf: WeightsFile) -> dict[str, tuple[int, ...]]:
    """``{name: shape}`` of a checkpoint's tensors, without loading them where the format allows;
    what safetensors or torch refuse (a damaged header, torch's weights-only refusal of a pickle
    that asks for code) is one :class:`ScorerError` naming the file."""
    import pickle

    from safetensors import SafetensorError

    try:
        return _weight_shapes(wf)
    except ScorerError:
        raise
    except (SafetensorError, pickle.UnpicklingError, RuntimeError, OSError, ValueError, EOFError, KeyError,
            AttributeError, TypeError, IndexError) as exc:
        first = next((line.strip() for line in str(exc).splitlines() if line.strip()), type(exc).__name__)[:200]
        raise ScorerError(f"CLIP weights {wf.path} cannot be read as {FORMAT_LABELS[wf.format]} ({first}); "
                          "copy them again, or pass an open_clip .safetensors file") from None


def _weight_shapes(wf: WeightsFile) -> dict[str, tuple[int, ...]]:
    if wf.format == "torchscript":
        return read_torchscript(wf.path, tensors=False).shapes()
    if wf.format == "safetensors":
        from safetensors import safe_open

        with safe_open(str(wf.path), framework="pt") as f:
            return {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    import torch

    try:
        state = torch.load(wf.path, map_location="cpu", weights_only=True, mmap=True)
    except RuntimeError:  # legacy (non-zip) files cannot be memory-mapped
        state = torch.load(wf.path, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        return {}
    return {k.removeprefix("module."): tuple(v.shape) for k, v in state.items() if hasattr(v, "shape")}


def _layers(shapes: dict[str, tuple[int, ...]], prefix: str) -> int:
    found = {int(m.group(1)) for k in shapes if (m := re.match(re.escape(prefix) + r"(\d+)\.", k))}
    return max(found) + 1 if found else 0


def signature_of_shapes(shapes: dict[str, tuple[int, ...]]) -> dict[str, int] | None:
    """The shape-visible facts of a ViT CLIP checkpoint (None for other architectures)."""
    shapes = {k.removeprefix("text."): v for k, v in shapes.items()}
    conv, pos = shapes.get("visual.conv1.weight"), shapes.get("visual.positional_embedding")
    tok, tpos = shapes.get("token_embedding.weight"), shapes.get("positional_embedding")
    proj, tproj = shapes.get("visual.proj"), shapes.get("text_projection")
    fc = shapes.get("visual.transformer.resblocks.0.mlp.c_fc.weight")
    if not all(s is not None and len(s) >= 2 for s in (conv, pos, tok, tpos, proj, tproj, fc)):
        return None
    grid = round((pos[0] - 1) ** 0.5)
    return {
        "embed_dim": proj[1], "width": conv[0], "layers": _layers(shapes, "visual.transformer.resblocks."),
        "patch_size": conv[2], "image_size": grid * conv[2], "mlp": fc[0], "vocab_size": tok[0],
        "context_length": tpos[0], "text_width": tok[1], "text_layers": _layers(shapes, "transformer.resblocks."),
    }


def signature_of_config(cfg: dict[str, Any]) -> dict[str, int] | None:
    """The same facts from an open_clip model config (None for timm / Hugging Face towers)."""
    v, t = cfg.get("vision_cfg") or {}, cfg.get("text_cfg") or {}
    if v.get("timm_model_name") or t.get("hf_model_name") or not isinstance(v.get("layers"), int):
        return None
    size = v.get("image_size", 224)
    size = size[0] if isinstance(size, (list, tuple)) else size
    width = int(v.get("width", 768))
    return {
        "embed_dim": int(cfg.get("embed_dim", 0)), "width": width, "layers": int(v["layers"]),
        "patch_size": int(v.get("patch_size", 16)), "image_size": int(size), "mlp": int(width * float(v.get("mlp_ratio", 4.0))),
        "vocab_size": int(t.get("vocab_size", 49408)), "context_length": int(t.get("context_length", 77)),
        "text_width": int(t.get("width", 512)), "text_layers": int(t.get("layers", 12)),
    }


def known_models_for(signature: dict[str, int] | None) -> list[str]:
    """open_clip model names whose architecture has exactly these shapes (plain names first)."""
    import open_clip

    if signature is None:
        return []
    names = [n for n in open_clip.list_models() if signature_of_config(open_clip.get_model_config(n) or {}) == signature]
    return sorted(names, key=lambda n: (n.endswith("-quickgelu"), len(n), n))


def describe_architecture(shapes: dict[str, tuple[int, ...]]) -> str:
    """A few words naming a checkpoint's architecture: ``ViT-B-16``, or its dimensions."""
    sig = signature_of_shapes(shapes)
    names = known_models_for(sig)
    if names:
        return names[0]
    if sig is not None:
        return (
            f"a ViT of width {sig['width']}, {sig['layers']} layers, patch {sig['patch_size']} at {sig['image_size']} px, "
            f"text width {sig['text_width']} x {sig['text_layers']} layers, embedding {sig['embed_dim']}"
        )
    if any(k.startswith("visual.layer1.") for k in shapes):
        return "a ResNet CLIP (RN50 family)"
    first = ", ".join(list(shapes)[:3]) or "no tensors"
    return f"not an open_clip CLIP checkpoint (its first entries: {first})"


def mismatch_message(wf: WeightsFile, model_name: str) -> str:
    """One line: the weights are another architecture than ``model_name``, naming both."""
    try:
        theirs = describe_architecture(weight_shapes(wf))
    except ScorerError:
        raise
    except Exception:  # noqa: BLE001 - the description is a help; the mismatch stands
        theirs = "of another architecture"
    if theirs.startswith("not "):
        return f"CLIP weights {wf.given} are {theirs}; pass a CLIP checkpoint such as open_clip_model.safetensors with --clip-weights"
    hint = f"pass --clip-model {theirs}" if " " not in theirs else "pass the --clip-model they were trained as (a name or a config JSON)"
    return f"CLIP weights {wf.given} are {theirs}, not {model_name} (--clip-model); {hint}"


#: facts open_clip adapts on loading (it interpolates position embeddings), so they may differ
_RESIZABLE = ("image_size", "context_length")


def least_parameters(cfg: dict[str, Any]) -> int:
    """A lower bound of the weights an open_clip config builds (its ViT and text transformers and
    the token table; 0 for towers it does not describe, such as timm or ResNet ones)."""
    total = 0
    for tower, ratio in (("vision_cfg", 4.0), ("text_cfg", 4.0)):
        t = cfg.get(tower) or {}
        layers, width = t.get("layers"), t.get("width", 768 if tower == "vision_cfg" else 512)
        if isinstance(layers, int) and isinstance(width, int) and not (t.get("timm_model_name") or t.get("hf_model_name")):
            total += layers * int((4 + 2 * float(t.get("mlp_ratio", ratio))) * width * width)
    text = cfg.get("text_cfg") or {}
    if not text.get("hf_model_name"):
        total += int(text.get("vocab_size", 49408)) * int(text.get("width", 512))
    return total


def check_architecture(wf: WeightsFile, model_name: str, model_cfg: dict[str, Any] | None) -> None:
    """Raise one clear :class:`ScorerError` when the weights' shapes are another architecture, or
    when the config would build a model larger than the weights file can fill (checked before
    open_clip allocates it: a config's widths and layers size the model, not the file)."""
    want = signature_of_config(model_cfg or {})
    have = signature_of_shapes(weight_shapes(wf)) if want is not None else None  # None: open_clip's load judges
    if have is not None and any(have[k] != want[k] for k in want if k not in _RESIZABLE):
        raise ScorerError(mismatch_message(wf, model_name))
    if have is not None and any(want[k] > 2 * have[k] for k in _RESIZABLE):  # open_clip resizes, within reason
        key = next(k for k in _RESIZABLE if want[k] > 2 * have[k])
        raise ScorerError(f"the config of {model_name} (--clip-model) asks for {key} {want[key]}, more than twice the "
                          f"{have[key]} CLIP weights {wf.given} were trained at; pass the config they were trained with")
    least = least_parameters(model_cfg or {})
    size = wf.path.stat().st_size
    if 2 * least > size + (8 << 20):  # every weight takes at least 2 bytes (float16) in the file
        raise ScorerError(
            f"the config of {model_name} (--clip-model) builds at least {least:,} weights, but CLIP weights {wf.given} "
            f"hold {size:,} bytes; pass the --clip-model the weights were trained as"
        )


def guess_model(wf: WeightsFile) -> tuple[str | None, str]:
    """The open_clip model name the weights are for, and how that was found (None: not found)."""
    import open_clip

    if wf.hf_config is not None:
        names = known_models_for(signature_of_config(wf.hf_config["model_cfg"]))
        if names:
            return names[0], f"its {HF_CONFIG}"
    _, hits = registry_entries(wf.path)
    models = sorted({m for m, _, _ in hits}, key=lambda n: (n.endswith("-quickgelu"), len(n)))
    if models and models[0] in open_clip.list_models():
        return models[0], "its folder name, in open_clip's registry"
    names = known_models_for(signature_of_shapes(weight_shapes(wf)))
    if names:
        return names[0], "the shapes of its weights"
    return None, "nothing in or beside the file names a known architecture"


# --------------------------------------------------------------------------------------------
# Getting the file on a connected machine
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Source:
    """Where open_clip gets ``(model, tag)`` and where it caches it."""

    model: str
    tag: str
    repo: str  # Hugging Face repo id, "" when the tag downloads from a URL
    filenames: tuple[str, ...]  # the checkpoint open_clip loads: the first of these the repo has
    cache_folder: str  # where it lands on a connected machine

    def describe(self) -> str:
        names = " or ".join(self.filenames)
        if self.repo:
            return f"{names} from huggingface.co/{self.repo}, which open_clip caches in {home_relative(self.cache_folder)}/snapshots/*/"
        return f"{names}, which open_clip caches in {home_relative(self.cache_folder)}/"


def source_of(model: str, tag: str) -> Source:
    """:class:`Source` of a pretrained tag (a clear error for unknown names and tags)."""
    import open_clip

    cfg = open_clip.get_pretrained_cfg(model, tag)
    if not cfg:
        tags = ", ".join(open_clip.list_pretrained_tags_by_model(model)) or "none"
        raise ScorerError(f"CLIP model {model} has no pretrained weights {tag!r} (its tags: {tags}); pick one of those")
    hub = str(cfg.get("hf_hub") or "")
    if hub:
        repo, filename = os.path.split(hub)  # "org/name/" (the default file) or "org/name/file.bin"
        filenames = [filename] if filename else ["open_clip_pytorch_model.bin"]
        if filenames[0] == "open_clip_pytorch_model.bin" or filenames[0].endswith((".bin", ".pth")):
            safe = "open_clip_model.safetensors" if filenames[0] == "open_clip_pytorch_model.bin" else filenames[0][:-4] + ".safetensors"
            filenames.insert(0, safe)  # open_clip takes the safetensors twin when the repo has one
        return Source(model, tag, repo, tuple(filenames), str(Path(_hf_cache()) / f"models--{repo.replace('/', '--')}"))
    url = str(cfg.get("url") or "")
    return Source(model, tag, "", (os.path.basename(url) or "?",), str(Path("~/.cache/clip").expanduser()))


def home_relative(path: str | Path) -> str:
    """``path`` with the home folder written as ``~`` (the same on another machine)."""
    home, text = str(Path.home()), str(path)
    return "~" + text[len(home):] if home not in ("", "/") and text.startswith(home + os.sep) else text


def _hf_cache() -> str:
    try:
        from huggingface_hub import constants
    except ImportError:  # pragma: no cover
        return str(Path("~/.cache/huggingface/hub").expanduser())
    return str(constants.HF_HUB_CACHE)


def _unreachable(host: str) -> str | None:
    """None when ``host`` answers through huggingface_hub's own HTTP client, else the reason."""
    from huggingface_hub.utils import get_session

    try:
        get_session().head(f"https://{host}/", timeout=10)
    except Exception as exc:  # noqa: BLE001 - any transport error means "cannot get there"
        return f"{type(exc).__name__}: {str(exc).splitlines()[0][:120] if str(exc) else 'no answer'}"
    return None


def fetch(model: str, tag: str) -> tuple[Source, Path, Path | None]:
    """Download ``(model, tag)`` through open_clip into its cache; returns the checkpoint and
    the ``open_clip_config.json`` beside it (None when the repo has none)."""
    import open_clip

    source = source_of(model, tag)
    cfg = open_clip.get_pretrained_cfg(model, tag)
    if source.repo:
        from huggingface_hub import constants

        why = _unreachable(constants.ENDPOINT.split("://", 1)[-1].split("/")[0])
        if why is not None:
            raise ScorerError(
                f"cannot download CLIP {model}/{tag}: this machine cannot reach huggingface.co ({why}); run "
                f"`semantify clip fetch {model} {tag}` on a connected machine and copy the file it prints here"
            )
    try:
        path = Path(open_clip.download_pretrained(cfg))
    except Exception as exc:  # noqa: BLE001 - open_clip wraps every hub error
        first = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__
        raise ScorerError(f"cannot download CLIP {model}/{tag} ({first}); check the connection and try again") from None
    config = None
    if source.repo:
        from huggingface_hub import hf_hub_download

        try:
            config = Path(hf_hub_download(repo_id=source.repo, filename=HF_CONFIG))
        except Exception:  # noqa: BLE001 - the config is a help, not a need
            config = None
    return source, path, config
