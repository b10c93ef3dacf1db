"""Dataset generation: sample a model's coefficients, render the meshes, embed them with a scorer.

:func:`generate_dataset` writes the folder :mod:`semantify.data.dataset` reads (see its docstring for
the layout): a manifest with every setting, one shard file per ``shard_size`` consecutive
samples, and the contact sheet. :func:`generate` does the same from names, as the CLI takes them.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from semantify.data.dataset import (
    CONTACT_SHEET,
    DEFAULT_BATCH_SIZE,
    DEFAULT_SHARD_SIZE,
    FORMAT,
    FORMAT_VERSION,
    IMAGES,
    MANIFEST,
    Dataset,
    Progress,
    check_shard,
    open_dataset,
    parse_shard,
    prepare_folder,
    shard_name,
    shard_plan,
    write_json_atomic,
    write_npz_atomic,
)
from semantify.errors import InputError
from semantify.interfaces import MorphableModel, Renderer, Scorer
from semantify.io.folders import folder_lock
from semantify.render import DEFAULT_RENDERER
from semantify.render.camera import DEFAULT_MARGIN, View
from semantify.scoring import DEFAULT_SCORER

if TYPE_CHECKING:  # pragma: no cover
    from semantify.data.engines.base import Engine

#: samples drawn on the contact sheet (the first of the run)
CONTACT_SAMPLES = 16
#: samples whose meshes the fixed cameras are framed to contain (with the neutral mesh)
FRAMING_PROBE = 64


# --------------------------------------------------------------------------------------------
# Generation
# --------------------------------------------------------------------------------------------
def build_manifest(
    model: MorphableModel,
    space: str,
    views: Sequence[View],
    renderer: Renderer | None,
    scorer: Scorer,
    *,
    samples: int,
    size: int,
    seed: int,
    shard_size: int,
    shard: tuple[int, int] | None,
    embedding_dim: int | None = None,
    margin: float = DEFAULT_MARGIN,
) -> dict[str, Any]:
    """The manifest of a run: every setting that changes what the shards hold."""
    import semantify.capabilities as capabilities
    from semantify.version import __version__

    sampler = model.spaces[space].sampler
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model": model.reference(),
        "space": space,
        "coefficient_names": model.spaces[space].coefficient_names(),
        "sampler": sampler.describe(),
        "renderer": None if renderer is None else renderer.reference(),
        "capabilities": {
            "scorer": capabilities.of_object("scorer", scorer),
            "renderer": None if renderer is None else capabilities.of_object("renderer", renderer),
        },
        "views": [{"name": v.name, "azimuth": v.azimuth, "elevation": v.elevation} for v in views],
        "embedding_views": [v.name for v in views] if scorer.needs_images else ["mesh"],
        "camera": {"framing": "centred on the neutral mesh; distance = its bounding sphere x margin, "
                   "fitted so the neutral and the first samples fill 90% of every view",
                   "margin": float(margin), "yfov_degrees": 30.0},
        "size": int(size),
        "scorer": scorer.reference(),
        "vocabulary": list(scorer.vocabulary) if scorer.vocabulary is not None else None,
        "units": dict(scorer.units) or None,
        "seed": int(seed),
        "samples": int(samples),
        "shard_size": int(shard_size),
        "shard": list(shard) if shard is not None else None,
        "embedding_dim": embedding_dim,
        "semantify_version": __version__,
    }


def generate_dataset(
    out: str | Path,
    model: MorphableModel,
    *,
    space: str | None = None,
    samples: int = 3000,
    views: Sequence[str | View] | str = ("front", "side"),
    renderer: str | Renderer | None = DEFAULT_RENDERER,
    scorer: Scorer | str,
    size: int = 224,
    seed: int = 0,
    shard: tuple[int, int] | None = None,
    batch_size: int = DEFAULT_BATCH_SIZE,
    save_images: bool = False,
    progress: Progress | None = None,
    shard_size: int = DEFAULT_SHARD_SIZE,
    engine: Engine | str | None = None,
    model_path: str | None = None,
) -> Dataset:
    """Sample ``samples`` coefficient vectors of ``space``, render them, embed them; write ``out``.

    :param renderer: a registered name (``"soft"``, ``"pyrender"``), a Renderer, or ``None`` when
        the scorer needs no images (the contact sheet is then drawn with ``soft``)
    :param scorer: a Scorer (or a registered name); ``scorer.bind(model)`` is called first
    :param shard: ``(i, n)``: make only shard files ``k`` with ``k % n == i`` (merge them later)
    :param progress: ``progress(done, total)`` in samples, after each batch
    :param engine: what computes the shards: ``"local"`` (default, this process) or an engine
        from :func:`semantify.data.engines.get_engine` (``"ray"``: a Ray cluster); this process writes
        every file either way, and the files are the same
    :param model_path: where the workers of a distributed engine find the model's files
        (default: their own ``SEMANTIFY_MODEL_DIR`` or user data folder)
    :returns: the dataset (the samples of this run's shards)
    """
    from semantify.io.schema import MAX_IMAGE_SIZE, MAX_SAMPLES
    from semantify.plugins import build
    from semantify.render import parse_views

    samples, size, batch_size, shard_size = int(samples), int(size), int(batch_size), int(shard_size)
    if not 1 <= samples <= MAX_SAMPLES:
        raise InputError(f"--samples must be from 1 to {MAX_SAMPLES:,}, not {samples:,}")
    if not 16 <= size <= MAX_IMAGE_SIZE:
        raise InputError(f"--size must be from 16 to {MAX_IMAGE_SIZE} pixels, not {size:,}")
    if batch_size < 1 or shard_size < 1:
        raise InputError("--batch-size must be at least 1")
    if int(seed) < 0:
        raise InputError(f"--seed must be a whole number of at least 0, not {seed}")
    shard = check_shard(shard)
    space = space or model.default_space
    if space not in model.spaces:
        raise InputError(f"model {model.name!r} has no space {space!r}; its spaces: {', '.join(model.spaces)}")
    if isinstance(scorer, str):
        scorer = build("scorer", scorer)
    view_list = parse_views(views)
    scorer.bind(model)

    own_renderer = isinstance(renderer, str)
    if isinstance(renderer, str):
        renderer = build("renderer", renderer)
    if renderer is None and scorer.needs_images:
        raise InputError(f"scorer {scorer.name!r} scores images: give a renderer (e.g. 'soft' or 'pyrender')")
    picture_renderer = renderer
    own_picture = False
    if picture_renderer is None:  # image-free scorer: still draw what was scored
        picture_renderer, own_picture = build("renderer", DEFAULT_RENDERER), True

    out = Path(out).expanduser()
    margin = camera_margin(model, space, samples, seed, view_list)
    manifest = build_manifest(
        model, space, view_list, renderer if scorer.needs_images else None, scorer,
        samples=samples, size=size, seed=seed, shard_size=shard_size, shard=shard, margin=margin,
    )
    try:
        with folder_lock(out):  # one run per folder: a second one is told which process writes it
            created = not out.exists()
            try:
                manifest = prepare_folder(out, manifest)
                _run(out, model, space, view_list, renderer, picture_renderer, scorer, manifest,
                     batch_size=batch_size, save_images=save_images, progress=progress, engine=engine,
                     model_path=model_path)
            except BaseException:
                if created:
                    _remove_if_unstarted(out)
                raise
    finally:
        if own_renderer and renderer is not None:
            renderer.close()
        if own_picture:
            picture_renderer.close()
    return open_dataset(out)


def _remove_if_unstarted(out: Path) -> None:
    """A folder this run created and that has no shard yet (the engine could not start, the
    run was stopped before its first shard): removed, so nothing half-made is left and the next
    run may use other settings. A folder with shards stays, to be resumed."""
    import shutil

    if out.is_dir() and not any(out.glob("shard-*.npz")):
        shutil.rmtree(out, ignore_errors=True)


def camera_margin(
    model: MorphableModel, space: str, samples: int, seed: int, views: Sequence[View] = (), probe: int = FRAMING_PROBE
) -> float:
    """The framing margin of a run: fixed cameras centred on the neutral mesh, at the distance
    where the neutral mesh and the run's first ``probe`` samples fill the views."""
    from semantify.render import framing_margin, parse_views

    coeffs = model.spaces[space].sampler.sample(np.arange(min(probe, samples)), seed)
    verts = model.vertices_array(**{space: coeffs})
    view_list = parse_views(views) if views else parse_views("front,side")
    return framing_margin(model.neutral_vertices(), verts, view_list, up=model.up, front=model.front)


class _ContactSheet:
    """``contact_sheet.png``: the first samples of the run as rendered, so a user sees what was
    scored. Drawn from the first shard's images when the run makes that shard, or drawn again
    when a resumed run finds that shard done but no sheet."""

    def __init__(self, path: Path, first: range):
        self.path, self.shard = path, first
        self.indices = [int(i) for i in first[:CONTACT_SAMPLES]]
        self.needed = bool(self.indices) and not path.exists()

    def write(self, images: np.ndarray) -> None:
        from semantify.render import contact_sheet, save_png

        save_png(self.path, contact_sheet(images, [f"#{i}" for i in self.indices]))
        self.needed = False


def _run(out, model, space, views, renderer, picture_renderer, scorer, manifest, *, batch_size,
         save_images, progress, engine=None, model_path=None) -> None:
    """Make the shard files of this run that are not there yet (a resumed run skips the others).

    ``engine`` computes the shards' batches (:mod:`semantify.data.engines`); this process writes
    every file, so a run on a cluster leaves the same folder as a local one."""
    from semantify.data.engines import get_engine
    from semantify.data.engines.base import Job
    from semantify.render import model_cameras, save_png

    engine = get_engine(engine)
    plan = shard_plan(manifest["samples"], manifest["shard_size"], check_shard(manifest["shard"]))
    total = plan.samples
    shard_size = manifest["shard_size"]
    present = plan.present(out)
    todo = (r for r in plan if r.start // shard_size not in present)  # lazy: --samples may be huge
    done = sum(len(plan.range_of(k)) for k in present)
    if progress is not None:
        progress(done, total)
    seed = manifest["seed"]

    sheet = _ContactSheet(out / CONTACT_SHEET, plan[0] if plan else range(0))
    if sheet.needed and sheet.shard.start // shard_size in present:  # resumed after its shard was done: draw again
        cameras = model_cameras(model, views, margin=manifest["camera"]["margin"])
        verts = model.vertices_array(**{space: model.spaces[space].sampler.sample(np.asarray(sheet.indices), seed)})
        sheet.write(picture_renderer.render(verts, model.faces, cameras, manifest["size"], model.vertex_colors))
    images_dir = out / IMAGES if save_images else None
    if images_dir is not None:
        images_dir.mkdir(exist_ok=True)
    job = Job(
        model=model.reference(), space=space, seed=seed, views=manifest["views"],
        margin=manifest["camera"]["margin"], size=manifest["size"], renderer=picture_renderer.reference(),
        scorer=scorer.reference(), batch_size=batch_size, needs_images=scorer.needs_images, model_path=model_path,
        image_rows=None if save_images else frozenset(sheet.indices if sheet.needed else ()),
    )

    def on_samples(n: int) -> None:
        nonlocal done
        done += n
        if progress is not None:
            progress(done, total)

    for result in engine.run(job, todo, on_samples, parts=(model, picture_renderer, scorer)):
        r = result.shard
        if images_dir is not None:
            for index, images in result.images.items():
                for k, view in enumerate(views):
                    save_png(images_dir / f"{index:06d}-{_safe(view.name)}.png", images[k])
        if manifest.get("embedding_dim") is None:
            manifest["embedding_dim"] = int(result.embeddings.shape[-1])
            write_json_atomic(out / MANIFEST, manifest)
        if sheet.needed and r == sheet.shard:
            sheet.write(np.stack([result.images[i] for i in sheet.indices]))
        write_npz_atomic(
            out / shard_name(r.start // shard_size),
            {"coefficients": result.coefficients, "embeddings": result.embeddings,
             "indices": np.arange(r.start, r.stop, dtype=np.int64)},
        )


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name)


# --------------------------------------------------------------------------------------------
# By names (what the CLI and ``fit-model`` call)
# --------------------------------------------------------------------------------------------
def build_scorer(
    name: str,
    *,
    clip_model: str | None = None,
    clip_weights: str | None = None,
    device: str | None = None,
    quick_gelu: bool | None = None,
) -> Scorer:
    """A registered scorer by name; the ``clip_*`` options (given ones only) go to a scorer that
    takes them (what its plugin registered, see :func:`semantify.plugins.accepted_options`)."""
    from semantify.plugins import accepted_options, build

    takes = accepted_options("scorer", name) or []
    given = (("model", clip_model), ("weights", clip_weights), ("device", device), ("quick_gelu", quick_gelu))
    options = {key: value for key, value in given if value is not None and key in takes}
    return build("scorer", name, **options)


def build_model(plugin: str, *, model_path: str | None = None, **model_options: Any) -> MorphableModel:
    """``build("model", plugin, ...)`` with only the options that were given (not None)."""
    from semantify.plugins import build

    options = {k: v for k, v in model_options.items() if v is not None}
    if model_path is not None:
        options["model_path"] = model_path
    return build("model", plugin, **options)


def generate(
    out: str | Path,
    *,
    plugin: str,
    space: str | None = None,
    model_path: str | None = None,
    model_options: dict[str, Any] | None = None,
    samples: int = 3000,
    views: str | Sequence[str] = "front,side",
    renderer: str | None = None,
    scorer: str = DEFAULT_SCORER,
    clip_model: str | None = None,
    clip_weights: str | None = None,
    device: str | None = None,
    quick_gelu: bool | None = None,
    size: int = 224,
    seed: int = 0,
    shard: tuple[int, int] | str | None = None,
    batch_size: int = DEFAULT_BATCH_SIZE,
    save_images: bool = False,
    progress: Progress | None = None,
    engine: str | Engine | None = "local",
    address: str | None = None,
    gpus_per_scorer: float = 0.0,
) -> Dataset:
    """:func:`generate_dataset` from names, as ``semantify generate`` takes them.

    ``engine="ray"`` computes the shards on a Ray cluster (``address``, or a local instance
    started and stopped for the run), each scorer actor asking for ``gpus_per_scorer`` GPUs.

    ``renderer=None`` means the default renderer for image scorers; for an image-free scorer
    (``needs_images`` false) it means none (the contact sheet is drawn with the default), a
    given name draws the pictures.
    """
    from semantify.data.engines import get_engine

    engine_obj = get_engine(engine, address=address, gpus_per_scorer=gpus_per_scorer)
    model = build_model(plugin, model_path=model_path, **(model_options or {}))
    scorer_obj = build_scorer(scorer, clip_model=clip_model, clip_weights=clip_weights, device=device, quick_gelu=quick_gelu)
    if renderer is None and scorer_obj.needs_images:
        renderer = DEFAULT_RENDERER
    shard_value = parse_shard(shard) if isinstance(shard, str) else shard
    dataset = generate_dataset(
        out, model, space=space, samples=samples, views=views, renderer=renderer, scorer=scorer_obj,
        size=size, seed=seed, shard=shard_value, batch_size=batch_size, save_images=save_images,
        progress=progress, engine=engine_obj, model_path=model_path,
    )
    dataset.model_path = model_path
    return dataset
