"""Coefficients -> vertices -> renders -> embeddings -> scores, exactly as a dataset was made.

The one way from coefficients to what a scorer sees, used by every stage that scores meshes:

- the engines (:mod:`semantify.data.engines.work`): each batch of a dataset;
- consistency training (:mod:`semantify.mapping.consistency`): the mapper's meshes, scored again;
- slider fidelity (:mod:`semantify.evaluation.fidelity`): the sliders' meshes, scored again.

A scorer that reads meshes (its ``needs_images`` capability is false) gets the vertices; one
that reads images gets renders made as the dataset's: the same views, image size, renderer and
camera framing (the cameras are framed once on the model's neutral mesh). A dataset's manifest
records these as its *facts* (``views``, ``size``, ``renderer``, ``camera``); a bundle keeps a
copy of them (:meth:`semantify.mapping.bundle.Bundle.dataset_facts`).

Many batches go through the path in two overlapped stages (:func:`overlapped`): this thread
makes the vertices and renders of batch ``i + 1`` while a second thread embeds batch ``i``. Both
stages release the GIL while they compute (torch's kernels, the GL driver), so two threads
of one process are enough; every torch op of both runs on one torch thread, so the embeddings
have the bits of a run that does one batch after the other.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from typing import Any, TypeVar

import numpy as np

from semantify.progress import Progress
from semantify.render import DEFAULT_RENDERER
from semantify.render.camera import DEFAULT_MARGIN

#: ``(B, D)`` coefficients -> ``(B, K)`` scores
Rescore = Callable[[np.ndarray], np.ndarray]
#: rendered batches waiting for the embedding stage besides the one it embeds: the renders run at
#: most this many batches (plus the one being drawn) ahead of the embeddings
OVERLAP_DEPTH = 1
#: torch's intra-op threads of both overlapped stages (see :mod:`semantify.data.engines.work`)
OVERLAP_THREADS = 1

Item, Made, Done = TypeVar("Item"), TypeVar("Made"), TypeVar("Done")


# --------------------------------------------------------------------------------------------
# A dataset's facts (views, size, renderer, camera framing)
# --------------------------------------------------------------------------------------------
def facts_of(source: Any) -> dict[str, Any]:
    """The recorded facts (:data:`~semantify.data.dataset.RENDER_FACTS`) of a manifest or a
    bundle's record of it (the keys that are set)."""
    from semantify.data.dataset import RENDER_FACTS

    return {k: source[k] for k in RENDER_FACTS if source.get(k)} if isinstance(source, Mapping) else {}


def facts_views(facts: Mapping[str, Any]) -> list:
    """The views the dataset was rendered from, when recorded; else front."""
    from semantify.render import parse_views

    return parse_views(facts.get("views") or ["front"])


def facts_margin(facts: Mapping[str, Any]) -> float:
    """The camera framing margin the dataset used (see ``semantify.render.framing_margin``)."""
    camera = facts.get("camera")
    return float(camera.get("margin", DEFAULT_MARGIN)) if isinstance(camera, Mapping) else DEFAULT_MARGIN


def facts_renderer(facts: Mapping[str, Any]) -> Any:
    """The renderer the dataset used (name and options), when recorded; else the default one."""
    from semantify.plugins import rebuild

    ref = facts.get("renderer")
    return rebuild("renderer", ref if isinstance(ref, Mapping) and ref.get("name") else {"name": DEFAULT_RENDERER})


def scorer_size(scorer: Any, default: int = 224) -> int:
    """The scorer's input size (CLIP's image size), so images take its exact path."""
    size = getattr(scorer, "image_size", None)
    if isinstance(size, (tuple, list)) and size:
        return int(size[0])
    return int(size) if isinstance(size, int) else default


def get_renderer(renderer: Any = DEFAULT_RENDERER):
    """A renderer given by name (built) or as an object (as it is)."""
    from semantify.plugins import build

    return build("renderer", renderer) if isinstance(renderer, str) else renderer


def render_meshes(
    model: Any,
    vertices: np.ndarray,
    views: Sequence[Any] = ("front",),
    size: int = 224,
    renderer: Any = DEFAULT_RENDERER,
    colors: np.ndarray | None = None,
    margin: float | None = None,
) -> np.ndarray:
    """``(B, n_views, size, size, 3)`` uint8 renders of ``(B, V, 3)`` vertices of ``model``,
    from cameras framed on its neutral mesh with ``margin`` (a dataset's, to render as it did)."""
    from semantify.render import model_cameras, parse_views

    cameras = model_cameras(model, parse_views(views), margin=DEFAULT_MARGIN if margin is None else margin)
    r = get_renderer(renderer)
    if colors is None:
        colors = model.vertex_colors
    return r.render(np.asarray(vertices, np.float32), model.faces, cameras, size=size, colors=colors)


# --------------------------------------------------------------------------------------------
# Coefficients -> embeddings -> scores
# --------------------------------------------------------------------------------------------
class MeshScorer:
    """Scores coefficients of one space of ``model`` as a dataset was scored.

    :param scorer: the dataset's scorer (None for a worker that only renders)
    :param renderer: the renderer object (None for a worker that only embeds, or a mesh scorer)
    :param needs_images: whether the scorer embeds images; by default its own capability
    """

    def __init__(
        self,
        model: Any,
        space: str,
        scorer: Any,
        *,
        views: Sequence[Any] = ("front",),
        size: int = 224,
        renderer: Any = None,
        margin: float = DEFAULT_MARGIN,
        needs_images: bool | None = None,
    ):
        from semantify.render import model_cameras, parse_views

        self.model, self.space, self.scorer, self.renderer, self.size = model, space, scorer, renderer, int(size)
        self.needs_images = bool(getattr(scorer, "needs_images", True) if needs_images is None else needs_images)
        self.views = parse_views(views)
        self.cameras = model_cameras(model, self.views, margin=margin)
        self.faces = np.asarray(model.faces)

    @classmethod
    def from_facts(cls, model: Any, space: str, scorer: Any, facts: Mapping[str, Any] | None = None,
                   renderer: Any = None) -> MeshScorer:
        """Render as the facts say (a manifest, or a bundle's record of it); ``renderer``
        overrides the recorded one. A mesh scorer builds no renderer."""
        facts = dict(facts or {})
        needs_images = bool(getattr(scorer, "needs_images", True))
        if needs_images and renderer is None:
            renderer = facts_renderer(facts)
        return cls(model, space, scorer, views=facts_views(facts), size=int(facts.get("size") or scorer_size(scorer)),
                   renderer=renderer, margin=facts_margin(facts), needs_images=needs_images)

    def vertices(self, coefficients: np.ndarray) -> np.ndarray:
        """``(B, V, 3)`` float32 vertices of ``(B, D)`` coefficients."""
        return self.model.vertices_array(**{self.space: np.asarray(coefficients, np.float32)})

    def render(self, vertices: np.ndarray) -> np.ndarray:
        """``(B, n_views, size, size, 3)`` uint8 renders, as the dataset's."""
        return self.renderer.render(vertices, self.model.faces, self.cameras, self.size, self.model.vertex_colors)

    def embed(self, vertices: np.ndarray | None = None, images: np.ndarray | None = None) -> np.ndarray:
        """The scorer's embeddings: of the images when it reads images, else of the meshes."""
        if self.needs_images:
            if images is None:
                images = self.render(vertices)
            emb = self.scorer.embed_samples(images=images)
        else:
            emb = self.scorer.embed_samples(vertices=vertices, faces=self.model.faces)
        return np.asarray(emb, np.float32)

    def scores(self, coefficients: np.ndarray, descriptors: Sequence[str], templates: Sequence[str] = ()) -> np.ndarray:
        """``(B, K)`` scores of ``descriptors`` (with the prompt ``templates``, for a text scorer)."""
        vertices = self.vertices(coefficients)
        if not self.needs_images:  # a mesh scorer scores only what is asked (a few measures of many)
            return np.asarray(self.scorer.mesh_scores(vertices, self.model.faces, list(descriptors)), np.float64)
        return self.scores_of(self.embed(vertices=vertices), descriptors, templates)

    def scores_of(self, embeddings: np.ndarray, descriptors: Sequence[str], templates: Sequence[str] = ()) -> np.ndarray:
        """``(B, K)`` scores of ``descriptors`` from the samples' ``embeddings``."""
        return np.asarray(self.scorer.scores(embeddings, list(descriptors), list(templates) or None), np.float64)

    def rescore(self, descriptors: Sequence[str], templates: Sequence[str] = ()) -> MeshRescore:
        """``scores`` as a function of the coefficients alone."""
        return MeshRescore(self, tuple(descriptors), tuple(templates))


class MeshRescore:
    """:meth:`MeshScorer.scores` of fixed descriptors, called with coefficients alone (a
    :data:`Rescore`); :func:`rescore_in_chunks` overlaps its rendering and embedding."""

    def __init__(self, mesh: MeshScorer, descriptors: tuple[str, ...], templates: tuple[str, ...]):
        self.mesh, self.descriptors, self.templates = mesh, descriptors, templates

    def __call__(self, coefficients: np.ndarray) -> np.ndarray:
        return self.mesh.scores(coefficients, self.descriptors, self.templates)

    def parallel(self, samples: int):
        """The scorer's :meth:`~semantify.interfaces.Scorer.parallel` context for a job of about
        ``samples`` calls' coefficients (consistency training's rounds)."""
        return self.mesh.scorer.parallel(samples)

    def render(self, coefficients: np.ndarray) -> np.ndarray:
        return self.mesh.render(self.mesh.vertices(coefficients))

    def score_images(self, images: np.ndarray) -> np.ndarray:
        return self.mesh.scores_of(self.mesh.embed(images=images), self.descriptors, self.templates)


def rescore_in_chunks(rescore: Rescore, coefficients: np.ndarray, progress: Progress | None = None,
                      chunk: int = 64) -> np.ndarray:
    """``rescore`` over many coefficients, ``chunk`` at a time (bounded memory), with progress.
    A :class:`MeshRescore` of a scorer that reads images renders the next chunk while this one
    is embedded (:func:`overlapped`)."""
    chunks = [coefficients[start:start + chunk] for start in range(0, len(coefficients), chunk)]
    if isinstance(rescore, MeshRescore) and rescore.mesh.needs_images:
        done = (scores for _, scores in overlapped(chunks, rescore.render, rescore.score_images))
    else:
        done = (rescore(c) for c in chunks)
    out, count = [], 0
    for scores in done:
        out.append(np.asarray(scores, np.float64))
        count += len(out[-1])
        if progress is not None:
            progress(count, len(coefficients))
    return np.concatenate(out) if out else np.zeros((0, 0))


# --------------------------------------------------------------------------------------------
# Two stages overlapped: render here, embed in a second thread
# --------------------------------------------------------------------------------------------
_STOP = object()


def overlapped(items: Iterable[Item], first: Callable[[Item], Made], second: Callable[[Made], Done], *,
               depth: int = OVERLAP_DEPTH, threads: int = OVERLAP_THREADS) -> Iterator[tuple[Item, Done]]:
    """``(item, second(first(item)))`` for every item, in order, with ``first`` of the next items
    computed in this thread while ``second`` works on an earlier one in a worker thread. At most
    ``depth`` results of ``first`` wait for ``second`` (a bounded queue), so memory does not grow
    with the items.

    Every torch op of both stages runs on ``threads`` torch threads: the count is set once, here,
    before the worker starts, and put back after it has stopped (torch's setting is the
    process's, so the stages could not each set their own), and a ``with torch_threads(...)``
    block inside either stage finds it already set.

    A stage's error is raised here, after the results of the items before it (as one stage after
    the other would have delivered them). Closing the iterator early (``break``, an error in the
    code using the results) stops the worker after the item it is on; use it in a ``with
    contextlib.closing(...)`` block so that happens at once.
    """
    from semantify.nets import torch_threads

    todo: queue.Queue = queue.Queue(maxsize=max(1, int(depth)))
    done: queue.Queue = queue.Queue()
    failed = threading.Event()

    def work() -> None:
        while (job := todo.get()) is not _STOP:
            if failed.is_set():  # after an error: the queue is emptied, nothing more computed
                continue
            item, made = job
            try:
                done.put((item, second(made), None))
            except BaseException as exc:  # noqa: BLE001 - raised again in the caller's thread
                failed.set()
                done.put((item, None, exc))

    def result(entry: tuple[Item, Any, BaseException | None]) -> tuple[Item, Done]:
        item, value, exc = entry
        if exc is not None:
            raise exc
        return item, value

    with torch_threads(threads):
        worker = threading.Thread(target=work, name="semantify-embed", daemon=True)
        worker.start()
        waiting, error = 0, None
        try:
            for item in items:
                while waiting and not done.empty():
                    waiting -= 1
                    yield result(done.get())
                try:
                    made = first(item)
                except Exception as exc:  # noqa: BLE001 - the earlier items' results first
                    error = exc
                    break
                todo.put((item, made))  # waits while `depth` renders wait for the worker
                waiting += 1
            while waiting:
                waiting -= 1
                yield result(done.get())
            if error is not None:
                raise error
        finally:
            failed.set()
            while True:  # what is still queued is dropped; then the worker stops
                try:
                    todo.get_nowait()
                except queue.Empty:
                    break
            todo.put(_STOP)
            worker.join()
