"""The settings of a dataset's generation: one object, declared once.

:class:`GenerationSettings` holds every option of ``semantify generate`` (the model and its
options, the space, samples, seed, views, size, renderer, scorer, batch and shard sizes, the
engine). The command line builds its options from these fields (each field's :class:`Flag`:
the option's names, help and limits), so ``generate`` and ``fit-model`` take the same options;
:func:`semantify.data.generate.generate`, :func:`~semantify.data.generate.generate_dataset`,
:func:`semantify.pipeline.fit_model` and the engines take the object; a dataset's manifest
holds them as they were resolved (:func:`semantify.data.generate.build_manifest`) and
:attr:`semantify.data.dataset.Dataset.settings` reads them back
(:meth:`GenerationSettings.from_manifest`), so ``generate(new_folder, dataset.settings)`` makes
the same files again.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from semantify.errors import InputError
from semantify.limits import (
    MAX_GPUS,
    MAX_IMAGE_SIZE,
    MAX_RENDER_BATCH,
    MAX_SAMPLES,
    MAX_SEED,
    check_count,
    check_seed,
)
from semantify.render.camera import check_view_count
from semantify.scoring import DEFAULT_SCORER, PRECISION_CHOICES

DEFAULT_SHARD_SIZE = 250
DEFAULT_BATCH_SIZE = 32
#: the engines by name (:func:`semantify.data.engines.get_engine`)
ENGINES = ("local", "ray")
#: the help panels the command line groups the options in
PANEL_MODEL, PANEL_DATA, PANEL_SCORER, PANEL_ENGINE = "Model", "Dataset", "Scorer", "Engine"
#: the settings that go to a scorer that takes them, under the option names it registers
SCORER_OPTIONS = {"clip_model": "model", "clip_weights": "weights", "device": "device", "quick_gelu": "quick_gelu",
                  "precision": "precision"}
#: the precision of a dataset whose manifest records none (every one made before it was recorded)
RECORDED_BEFORE_PRECISION = "float32"


@dataclass(frozen=True)
class Flag:
    """How the command line takes a setting: the option's names (a ``--yes/--no`` pair for a
    switch that may be left unset), help, help panel and limits; ``parse`` turns the text given
    into the value (``--shard 0/4`` -> ``(0, 4)``)."""

    names: tuple[str, ...]
    help: str
    panel: str
    min: float | None = None
    max: float | None = None
    #: the type the command line takes, when it is not the field's (text to ``parse``)
    type: Any = None
    parse: Callable[[str], Any] | None = None


def _flag(*names: str, help: str, panel: str, **limits: Any) -> dict[str, Any]:
    return {"flag": Flag(names, help, panel, **limits)}


def parse_shard(text: str | None) -> tuple[int, int] | None:
    """``"2/8"`` -> ``(2, 8)`` (0-based part ``i`` of ``n``); ``None`` stays ``None``."""
    if text is None or str(text).strip() == "":
        return None
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(text))
    if not m:
        raise InputError(f"--shard {text!r}: write I/N, e.g. 0/4 for the first of four parts")
    return check_shard((int(m.group(1)), int(m.group(2))))


def check_shard(shard: Any) -> tuple[int, int] | None:
    if shard is None:
        return None
    try:
        i, n = (int(x) for x in shard)
    except (TypeError, ValueError):
        raise InputError(f"shard {shard!r}: give (I, N), part I of N (from 0)") from None
    if n < 1 or not 0 <= i < n:
        raise InputError(f"shard {i}/{n}: need 0 <= I < N (parts are numbered from 0)")
    if n > MAX_SAMPLES:
        raise InputError(f"--shard {i}/{n}: a dataset has at most {MAX_SAMPLES:,} samples, so at most as many parts")
    return i, n


@dataclass(frozen=True)
class GenerationSettings:
    """Everything that says how a dataset is made. Values are checked when the object is made
    (one :class:`~semantify.errors.InputError` line naming the option).

    ``renderer=None`` means the default renderer for a scorer that reads images; for one that
    reads meshes it means none (its contact sheet is drawn with the default). ``model_path`` is
    where the model's files are on this machine: the manifest does not record it.
    """

    model: str = field(metadata=_flag("--plugin", "-p", help="Model name (see `semantify plugins`), e.g. toy, anny, smplx.", panel=PANEL_MODEL))
    space: str | None = field(default=None, metadata=_flag("--space", help="Coefficient space to sample (default: the model's default, usually shape).", panel=PANEL_MODEL))
    #: the model's constructor options (the command line: ``--model-option KEY=VALUE``, ``--gender``)
    model_options: Mapping[str, Any] = field(default_factory=dict)
    model_path: str | None = field(default=None, metadata=_flag("--model-path", help="Folder or file with the model's official files.", panel=PANEL_MODEL))
    samples: int = field(default=3000, metadata=_flag("--samples", "-n", help="How many coefficient samples to draw.", panel=PANEL_DATA, min=1, max=MAX_SAMPLES))
    views: str | tuple[Any, ...] = field(default="front,side", metadata=_flag("--views", help="Comma-separated views: front, side, back, three-quarter, left, top, or AZ:EL degrees.", panel=PANEL_DATA, type=str))
    renderer: str | None = field(default=None, metadata=_flag("--renderer", help="soft (pure torch, default) or pyrender (offscreen OpenGL).", panel=PANEL_DATA))
    scorer: str = field(default=DEFAULT_SCORER, metadata=_flag("--scorer", help="clip (CLIP similarity) or measure (mesh measurements in metres, offline).", panel=PANEL_SCORER))
    clip_model: str | None = field(default=None, metadata=_flag("--clip-model", help="open_clip model name (default ViT-B-32) or a model config JSON.", panel=PANEL_SCORER))
    clip_weights: str | None = field(default=None, metadata=_flag("--clip-weights", help="Pretrained tag (default openai; downloaded once by open_clip), a local weights file or a Hugging Face snapshot folder (check it with `semantify clip check`).", panel=PANEL_SCORER))
    quick_gelu: bool | None = field(default=None, metadata=_flag("--quick-gelu/--no-quick-gelu", help="Activation the CLIP weights were trained with (QuickGELU for OpenAI's). Default: read from the weights (tag, open_clip_config.json, cache folder, file name); refused when nothing says.", panel=PANEL_SCORER))
    device: str | None = field(default=None, metadata=_flag("--device", help="Torch device for CLIP (default: cuda if available, else cpu).", panel=PANEL_SCORER))
    precision: str = field(default="auto", metadata=_flag("--precision", help="What CLIP computes in: auto (bfloat16 on a CUDA device that has it, else float16 on CUDA; float32 on a CPU), float32, bfloat16 or float16. Recorded in the manifest: it changes the embeddings.", panel=PANEL_SCORER))
    size: int = field(default=224, metadata=_flag("--size", help="Render size in pixels (square).", panel=PANEL_DATA, min=16, max=MAX_IMAGE_SIZE))
    seed: int = field(default=0, metadata=_flag("--seed", help="Sample i depends only on (seed, i).", panel=PANEL_DATA, min=0, max=MAX_SEED))
    shard: tuple[int, int] | None = field(default=None, metadata=_flag("--shard", help="Make part I of N (0-based, e.g. 0/4); join the parts with `semantify merge`.", panel=PANEL_DATA, type=str | None, parse=parse_shard))
    batch_size: int = field(default=DEFAULT_BATCH_SIZE, metadata=_flag("--batch-size", help="Samples rendered and encoded together.", panel=PANEL_DATA, min=1, max=MAX_RENDER_BATCH))
    save_images: bool = field(default=False, metadata=_flag("--save-images", help="Keep every render as a PNG under OUT/images.", panel=PANEL_DATA))
    #: samples per shard file (not an option of the command line)
    shard_size: int = DEFAULT_SHARD_SIZE
    engine: str = field(default="local", metadata=_flag("--engine", help="local (this process) or ray (a Ray cluster; needs pip install 'semantify-3dmm\\[ray]'). Same files either way.", panel=PANEL_ENGINE))
    address: str | None = field(default=None, metadata=_flag("--address", help="Ray cluster to run on (e.g. auto, HOST:6379, ray://HOST:10001); default: a local Ray instance for this run.", panel=PANEL_ENGINE))
    gpus_per_scorer: float = field(default=0.0, metadata=_flag("--gpus-per-scorer", help="GPUs each Ray scorer actor asks for (e.g. 1, or 0.5 to share one); 0 scores on the CPU workers.", panel=PANEL_ENGINE, min=0.0, max=float(MAX_GPUS)))

    def __post_init__(self) -> None:
        fix = object.__setattr__
        fix(self, "model_options", dict(self.model_options or {}))
        fix(self, "views", self.views if isinstance(self.views, str) else tuple(
            v if isinstance(v, (str, dict)) else {"name": v.name, "azimuth": v.azimuth, "elevation": v.elevation}
            for v in self.views))
        fix(self, "shard", check_shard(self.shard))
        for name in ("samples", "size", "seed", "batch_size", "shard_size"):
            fix(self, name, _whole(getattr(self, name), name))
        try:
            fix(self, "gpus_per_scorer", float(self.gpus_per_scorer))
        except (TypeError, ValueError):
            raise InputError(f"--gpus-per-scorer must be a number, not {self.gpus_per_scorer!r}") from None
        if not isinstance(self.model, str) or not self.model:
            raise InputError(f"--plugin {self.model!r}: give a model name (see `semantify plugins`)")
        check_count(self.samples, "--samples", 1, MAX_SAMPLES)
        check_count(self.size, "--size", 16, MAX_IMAGE_SIZE, "it is the render size in pixels")
        check_count(self.batch_size, "--batch-size", 1, MAX_RENDER_BATCH)
        check_count(self.shard_size, "shard_size", 1, 1_000_000)
        check_seed(self.seed)
        check_view_count(len([v for v in self.views.split(",") if v.strip()] if isinstance(self.views, str) else self.views))
        engine = str(self.engine or "local").strip().lower()
        if engine not in ENGINES:
            raise InputError(f"--engine {self.engine!r}: choose one of {', '.join(ENGINES)}")
        fix(self, "engine", engine)
        precision = str(self.precision or "auto").strip().lower()
        if precision not in PRECISION_CHOICES:
            raise InputError(f"--precision {self.precision!r}: choose one of {', '.join(PRECISION_CHOICES)}")
        fix(self, "precision", precision)
        if not 0 <= self.gpus_per_scorer <= MAX_GPUS:  # NaN too
            raise InputError(f"--gpus-per-scorer {self.gpus_per_scorer:g}: give 0 to {MAX_GPUS} GPUs (fractions share a GPU)")

    # -- making and changing ---------------------------------------------------------------
    @classmethod
    def of(cls, settings: GenerationSettings | None = None, **changes: Any) -> GenerationSettings:
        """``settings`` with ``changes`` (field names; an unknown one is an InputError), or new
        settings from ``changes`` alone."""
        unknown = [k for k in changes if k not in cls.names()]
        if unknown:
            raise InputError(f"{unknown[0]!r} is not a generation setting; the settings: {', '.join(cls.names())}")
        if settings is None:
            return cls(**changes)
        return dataclasses.replace(settings, **changes) if changes else settings

    def replace(self, **changes: Any) -> GenerationSettings:
        return GenerationSettings.of(self, **changes)

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def field_named(cls, name: str) -> dataclasses.Field:
        return next(f for f in dataclasses.fields(cls) if f.name == name)

    @classmethod
    def flags(cls) -> list[tuple[dataclasses.Field, Flag]]:
        """The fields the command line takes as options, in order, with their :class:`Flag`."""
        return [(f, f.metadata["flag"]) for f in dataclasses.fields(cls) if "flag" in f.metadata]

    # -- read back from a manifest -------------------------------------------------------
    @classmethod
    def from_manifest(cls, manifest: Mapping[str, Any], **changes: Any) -> GenerationSettings:
        """The settings a dataset's manifest records, as they were resolved (the model's
        options, the space, the views, the scorer's options); what changes nothing in the files
        (batch size, engine, device, where the model's files are) is not recorded: the defaults,
        or ``changes``."""
        model, scorer = manifest["model"], manifest["scorer"]
        options = {"precision": RECORDED_BEFORE_PRECISION, **(scorer.get("options") or {})}
        views = [{k: v[k] for k in ("name", "azimuth", "elevation")} for v in manifest.get("views") or ()]
        recorded = {
            "model": model["name"], "model_options": dict(model.get("options") or {}), "space": manifest["space"],
            "views": tuple(views) or cls.field_named("views").default, "renderer": (manifest.get("renderer") or {}).get("name"),
            "scorer": scorer["name"], **{name: options[key] for name, key in SCORER_OPTIONS.items() if key in options},
            **{k: manifest[k] for k in ("size", "seed", "samples", "shard_size", "shard") if k in manifest},
        }
        return cls.of(None, **{**recorded, **changes})

    # -- what the settings name ------------------------------------------------------------
    def view_list(self) -> list:
        from semantify.render import parse_views

        return parse_views(self.views)

    def scorer_options(self, takes: Sequence[str]) -> dict[str, Any]:
        """The scorer options given (not None) that a scorer taking ``takes`` accepts."""
        given = {option: getattr(self, name) for name, option in SCORER_OPTIONS.items()}
        return {k: v for k, v in given.items() if v is not None and k in takes}

    def picture_renderer(self, needs_images: bool) -> str | None:
        """The renderer a scorer is fed with: the given one, else the default for an image scorer."""
        from semantify.render import DEFAULT_RENDERER

        return self.renderer if self.renderer is not None or not needs_images else DEFAULT_RENDERER

    @classmethod
    def of_parts(cls, model: Any, scorer: Any, renderer: Any = None, /, **changes: Any) -> GenerationSettings:
        """Settings naming given objects (their references: the model's options, the scorer's
        options under the settings' names)."""
        ref = model.reference()
        named: dict[str, Any] = {"model": ref["name"], "model_options": dict(ref.get("options") or {})}
        if scorer is not None and not isinstance(scorer, str):
            options = dict(scorer.reference().get("options") or {})
            named["scorer"] = scorer.name
            named.update({name: options[opt] for name, opt in SCORER_OPTIONS.items() if opt in options})
        if renderer is not None and not isinstance(renderer, str):
            named["renderer"] = renderer.name
        return cls.of(None, **{**named, **changes})


def _whole(value: Any, name: str) -> int:
    if isinstance(value, int) and not isinstance(value, bool):
        return value
    if isinstance(value, float) and value.is_integer():
        return int(value)
    if isinstance(value, str) and value.strip().lstrip("+-").isdigit():
        return int(value)
    raise InputError(f"--{name.replace('_', '-')} must be a whole number, not {value!r}")
