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
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from semantify.progress import Progress
from semantify.render import DEFAULT_RENDERER
from semantify.render.camera import DEFAULT_MARGIN

#: ``(B, D)`` coefficients -> ``(B, K)`` scores
Rescore = Callable[[np.ndarray], np.ndarray]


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
        emb = self.embed(vertices=vertices)
        return np.asarray(self.scorer.scores(emb, list(descriptors), list(templates) or None), np.float64)

    def rescore(self, descriptors: Sequence[str], templates: Sequence[str] = ()) -> Rescore:
        """``scores`` as a function of the coefficients alone."""
        words, prompts = list(descriptors), list(templates)
        return lambda coefficients: self.scores(coefficients, words, prompts)


def rescore_in_chunks(rescore: Rescore, coefficients: np.ndarray, progress: Progress | None = None,
                      chunk: int = 64) -> np.ndarray:
    """``rescore`` over many coefficients, ``chunk`` at a time (bounded memory), with progress."""
    out = []
    for start in range(0, len(coefficients), chunk):
        out.append(np.asarray(rescore(coefficients[start:start + chunk]), np.float64))
        if progress is not None:
            progress(min(start + chunk, len(coefficients)), len(coefficients))
    return np.concatenate(out) if out else np.zeros((0, 0))
