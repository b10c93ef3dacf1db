"""Dataset generation: sample a model's coefficients, render the meshes, embed them with a scorer.

:func:`generate_dataset` writes the folder :mod:`semantify.data.dataset` reads (see its docstring for
the layout): a manifest with every setting, one shard file per ``shard_size`` consecutive
samples, and the contact sheet. :func:`generate` does the same from names, as the CLI takes them.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from contextlib import closing
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from semantify.data.dataset import (
    CONTACT_SHEET,
    FORMAT,
    FORMAT_VERSION,
    IMAGES,
    MANIFEST,
    Dataset,
    open_dataset,
    prepare_folder,
    shard_name,
    shard_plan,
    write_json_atomic,
    write_npz_atomic,
)
from semantify.data.settings import GenerationSettings, check_shard
from semantify.errors import InputError
from semantify.interfaces import MorphableModel, Renderer, Scorer
from semantify.io.folders import folder_lock
from semantify.progress import Progress, Tally
from semantify.render import DEFAULT_RENDERER
from semantify.render.camera import DEFAULT_MARGIN, View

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
    settings: GenerationSettings,
    model: MorphableModel,
    renderer: Renderer | None,
    scorer: Scorer,
    *,
    embedding_dim: int | None = None,
    margin: float = DEFAULT_MARGIN,
) -> dict[str, Any]:
    """The manifest of a run: the settings as they were resolved (the model's reference with its
    options, the space, sampler, views, camera, scorer with its options...), every one that
    changes what the shards hold; :meth:`GenerationSettings.from_manifest` reads them back."""
    import semantify.capabilities as capabilities
    from semantify.version import __version__

    space = settings.space or model.default_space
    sampler = model.spaces[space].sampler
    views = settings.view_list()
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
        "size": settings.size,
        "scorer": scorer.reference(),
        "vocabulary": list(scorer.vocabulary) if scorer.vocabulary is not None else None,
        "units": dict(scorer.units) or None,
        "seed": settings.seed,
        "samples": settings.samples,
        "shard_size": settings.shard_size,
        "shard": list(settings.shard) if settings.shard is not None else None,
        "embedding_dim": embedding_dim,
        "semantify_version": __version__,
    }


def generate_dataset(
    out: str | Path,
    model: MorphableModel,
    settings: GenerationSettings | None = None,
    *,
    scorer: Scorer | str | None = None,
    renderer: Renderer | str | None = None,
    engine: Engine | str | None = None,
    progress: Progress | None = None,
    **changes: Any,
) -> Dataset:
    """Sample ``settings.samples`` coefficient vectors of ``model``, render them, embed them;
    write ``out``.

    :param settings: how (:class:`~semantify.data.settings.GenerationSettings`); default: the
        defaults for ``model``; ``changes`` are settings fields to change (``samples=200``)
    :param scorer: a Scorer to use as it is (``scorer.bind(model)`` is called first), or a
        registered name; default: the settings' (built with their scorer options)
    :param renderer: a Renderer or a registered name; default: the settings'. Without one a
        scorer that reads meshes draws its contact sheet with ``soft``
    :param engine: what computes the shards (:func:`semantify.data.engines.get_engine`); default:
        the settings' (``"local"``: this process; ``"ray"``: a Ray cluster); this process writes
        every file either way, and the files are the same
    :param progress: ``progress(done, total)`` in samples, after each batch
    :returns: the dataset (the samples of this run's shards)
    """
    from semantify.data.engines import get_engine
    from semantify.plugins import build

    names = {k: v for k, v in (("scorer", scorer), ("renderer", renderer), ("engine", engine)) if isinstance(v, str)}
    settings = GenerationSettings.of_parts(model, scorer, renderer, **names, **changes) if settings is None \
        else settings.replace(**names, **changes)
    space = settings.space or model.default_space
    if space not in model.spaces:
        raise InputError(f"model {model.name!r} has no space {space!r}; its spaces: {', '.join(model.spaces)}")
    view_list = settings.view_list()
    engine = engine if engine is not None and not isinstance(engine, str) else get_engine(settings)
    scorer = scorer if scorer is not None and not isinstance(scorer, str) else build_scorer(settings)
    scorer.bind(model)

    own_renderer = renderer is None or isinstance(renderer, str)
    if own_renderer:  # the settings' (the default for a scorer that reads images)
        name = settings.picture_renderer(scorer.needs_images)
        renderer = build("renderer", name) if name is not None else None
    picture_renderer = renderer
    own_picture = False
    if picture_renderer is None:  # image-free scorer: still draw what was scored
        picture_renderer, own_picture = build("renderer", DEFAULT_RENDERER), True

    out = Path(out).expanduser()
    margin = camera_margin(model, space, settings.samples, settings.seed, view_list)
    manifest = build_manifest(settings, model, renderer if scorer.needs_images else None, scorer, margin=margin)
    try:
        with folder_lock(out):  # one run per folder: a second one is told which process writes it
            created = not out.exists()
            try:
                manifest = prepare_folder(out, manifest)
                _run(out, model, settings, view_list, picture_renderer, scorer, manifest, progress=progress,
                     engine=engine)
            except BaseException:
                if created:
                    _remove_if_unstarted(out)
                raise
    finally:
        if own_renderer and renderer is not None:
            renderer.close()
        if own_picture:
            picture_renderer.close()
    return open_dataset(out, settings.model_path)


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


def _run(out, model, settings, views, picture_renderer, scorer, manifest, *, progress, engine) -> None:
    """Make the shard files of this run that are not there yet (a resumed run skips the others).

    ``engine`` computes the shards' batches (:mod:`semantify.data.engines`); this process writes
    every file, so a run on a cluster leaves the same folder as a local one."""
    from semantify.data.engines.base import Job
    from semantify.data.engines.work import batch_threads
    from semantify.render import model_cameras

    space, seed, shard_size = manifest["space"], manifest["seed"], manifest["shard_size"]
    plan = shard_plan(manifest["samples"], shard_size, check_shard(manifest["shard"]))
    present = plan.present(out)
    todo = (r for r in plan if r.start // shard_size not in present)  # lazy: --samples may be huge
    tally = Tally(progress, plan.samples, sum(len(plan.range_of(k)) for k in present))
    tally.set(tally.done)

    sheet = _ContactSheet(out / CONTACT_SHEET, plan[0] if plan else range(0))
    if sheet.needed and sheet.shard.start // shard_size in present:  # resumed after its shard was done: draw again
        cameras = model_cameras(model, views, margin=manifest["camera"]["margin"])
        with batch_threads():  # as the engines draw it
            verts = model.vertices_array(**{space: model.spaces[space].sampler.sample(np.asarray(sheet.indices), seed)})
            sheet.write(picture_renderer.render(verts, model.faces, cameras, manifest["size"], model.vertex_colors))
    images_dir = out / IMAGES if settings.save_images else None
    if images_dir is not None:
        images_dir.mkdir(exist_ok=True)
    job = Job(manifest=dict(manifest), settings=settings, renderer=picture_renderer.reference(),
              image_rows=None if settings.save_images else frozenset(sheet.indices if sheet.needed else ()))

    with closing(engine.run(job, todo, tally, parts=(model, picture_renderer, scorer))) as results:
        for result in results:
            _write(out, result, manifest, views, sheet, images_dir, shard_size)


def _write(out: Path, result, manifest: dict[str, Any], views, sheet: _ContactSheet, images_dir: Path | None,
           shard_size: int) -> None:
    """Write one computed shard (its saved images, the contact sheet, the manifest's embedding size)."""
    from semantify.render import save_png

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
def build_scorer(settings: GenerationSettings) -> Scorer:
    """The settings' scorer by name; the ``clip_*`` and ``device`` settings (given ones only) go
    to a scorer that takes them (what its plugin registered, see
    :func:`semantify.plugins.accepted_options`)."""
    from semantify.plugins import accepted_options, build

    takes = accepted_options("scorer", settings.scorer) or []
    return build("scorer", settings.scorer, **settings.scorer_options(takes))


def build_model(settings: GenerationSettings) -> MorphableModel:
    """The settings' model, with the options that were given (not None) and its ``model_path``."""
    from semantify.plugins import build

    options = {k: v for k, v in settings.model_options.items() if v is not None}
    if settings.model_path is not None:
        options["model_path"] = settings.model_path
    return build("model", settings.model, **options)


def generate(out: str | Path, settings: GenerationSettings | None = None, *, progress: Progress | None = None,
             **changes: Any) -> Dataset:
    """:func:`generate_dataset` from the settings' names, as ``semantify generate`` takes them:
    ``generate(out, settings)``, or ``generate(out, model="toy", scorer="measure", samples=200)``
    (``changes``: settings fields). ``engine="ray"`` computes the shards on a Ray cluster
    (``address``, or a local instance started and stopped for the run), each scorer actor asking
    for ``gpus_per_scorer`` GPUs.
    """
    from semantify.data.engines import get_engine

    settings = GenerationSettings.of(settings, **changes)
    engine = get_engine(settings)  # a wrong engine option fails before the model is built
    model = build_model(settings)
    return generate_dataset(out, model, settings, scorer=build_scorer(settings), engine=engine, progress=progress)
