"""Zero-shot fitting as library code: score images with a bundle's scorer, run the mapper.

Used by the apps (image-to-shape, the sliders' photo button) and by the evaluation's
render-and-recover:

- :func:`fit_images`: photos (any size) are padded to a square with their own border colour
  (so nothing is cropped away), resized, and embedded by the bundle's scorer exactly as the
  dataset's renders were; their scores for the bundle's descriptors (with the bundle's prompt
  templates) go through the mapper. Scores outside a slider's range are clamped to it by
  default (``clamp=False`` feeds them as they are); both are kept.
- :func:`fit_renders`: meshes rendered as the bundle's dataset was (its views, size, renderer
  and camera framing, when the bundle records them), then fitted back the same way.

Only bundles whose scorer reads images can do this: a bundle trained on mesh measurements has
scores a photo does not have, which raises :class:`InputError`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from semantify.errors import InputError
from semantify.interfaces import DEFAULT_MARGIN
from semantify.render import DEFAULT_RENDERER


# --------------------------------------------------------------------------------------------
# Images
# --------------------------------------------------------------------------------------------
def square_image(image: np.ndarray, size: int = 224) -> np.ndarray:
    """Pad to a square with the median border colour, then resize to ``size`` x ``size``."""
    from PIL import Image

    img = np.asarray(image, np.uint8)
    h, w = img.shape[:2]
    border = np.concatenate([img[0], img[-1], img[:, 0], img[:, -1]])
    fill = np.median(border, axis=0).astype(np.uint8)
    side = max(h, w)
    canvas = np.empty((side, side, 3), np.uint8)
    canvas[:] = fill
    top, left = (side - h) // 2, (side - w) // 2
    canvas[top : top + h, left : left + w] = img
    return np.asarray(Image.fromarray(canvas).resize((size, size), Image.Resampling.BICUBIC), np.uint8)


# --------------------------------------------------------------------------------------------
# Rendering (the bundle's model, cameras framed once from its neutral mesh)
# --------------------------------------------------------------------------------------------
def _view_list(views: Sequence[Any]) -> list:
    from semantify.interfaces import View

    out = []
    for v in views:
        if isinstance(v, View):
            out.append(v)
        elif isinstance(v, dict):
            out.append(View(str(v.get("name", "view")), float(v.get("azimuth", 0.0)), float(v.get("elevation", 0.0))))
        else:
            out.append(View.parse(str(v)))
    return out


def dataset_facts(bundle: Any) -> dict[str, Any]:
    """What the bundle records of its dataset (``views``, ``size``, ``renderer``, ``camera``), if anything:
    ``mapper.json`` under ``"dataset"`` (or at its top level), else the manifest of the dataset
    at ``mapper.json``'s ``dataset.path`` when it is still there."""
    from semantify.errors import BundleError, SemantifyError
    from semantify.schema import DATASET_FACTS, read_json, validate

    meta = getattr(bundle, "meta", {}) or {}
    facts: dict[str, Any] = {}
    dataset = meta.get("dataset") if isinstance(meta.get("dataset"), dict) else {}
    manifest_path = Path(str(dataset.get("path", ""))) / "manifest.json" if dataset.get("path") else None
    sources: list[Any] = [meta, dataset]
    if manifest_path is not None and manifest_path.is_file():  # the dataset is still where it was made
        try:
            manifest = read_json(manifest_path, BundleError, "")
            sources.insert(1, validate(_facts_of(manifest), DATASET_FACTS, str(manifest_path), BundleError, ""))
        except SemantifyError:
            pass  # a damaged manifest: the bundle's own record is used
    for source in sources:
        if isinstance(source, dict):
            facts.update(_facts_of(source))
    where = f"{getattr(bundle, 'path', 'the bundle')}/mapper.json"
    return validate(facts, DATASET_FACTS, where, BundleError, "retrain the bundle")


def _facts_of(source: Any) -> dict[str, Any]:
    return {k: source[k] for k in ("views", "size", "renderer", "camera") if source.get(k)} if isinstance(source, dict) else {}


def facts_views(facts: dict[str, Any]) -> list:
    """The views the dataset was rendered from, when recorded; else front."""
    return _view_list(facts.get("views") or ["front"])


def facts_margin(facts: dict[str, Any]) -> float:
    """The camera framing margin the dataset used (see ``semantify.render.framing_margin``)."""
    camera = facts.get("camera")
    return float(camera.get("margin", DEFAULT_MARGIN)) if isinstance(camera, dict) else DEFAULT_MARGIN


def facts_renderer(facts: dict[str, Any]) -> Any:
    """The renderer the dataset used (name and options), when recorded; else the default one."""
    from semantify.plugins import rebuild

    ref = facts.get("renderer")
    return rebuild("renderer", ref if isinstance(ref, dict) and ref.get("name") else {"name": DEFAULT_RENDERER})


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
    from semantify.render import model_cameras

    cameras = model_cameras(model, _view_list(views), margin=DEFAULT_MARGIN if margin is None else margin)
    r = get_renderer(renderer)
    if colors is None:
        colors = model.vertex_colors
    return r.render(np.asarray(vertices, np.float32), model.faces, cameras, size=size, colors=colors)


# --------------------------------------------------------------------------------------------
# Scoring and fitting
# --------------------------------------------------------------------------------------------
def reads_images(bundle: Any) -> bool:
    """Whether the bundle's scores come from images (its scorer's ``needs_images``, as the bundle
    records it), so photos and renders can be scored."""
    if hasattr(bundle, "reads_images"):
        return bool(bundle.reads_images)
    from semantify.capabilities import of_bundle_meta

    return bool(of_bundle_meta(getattr(bundle, "meta", {}) or {})["scorer"]["needs_images"])


def require_image_bundle(bundle: Any, scorer: Any = None) -> None:
    """InputError unless the bundle's scores come from images (a mesh-measuring scorer's do not)."""
    ref = bundle.scorer_reference or {}
    if not reads_images(bundle) or (scorer is not None and not getattr(scorer, "needs_images", True)):
        raise InputError(
            f"bundle {str(bundle.path)!r} was trained on {ref.get('name', 'mesh')!r} scores, which are measured on "
            "the mesh and cannot be read from a photo; image-to-shape needs a bundle trained on CLIP scores "
            "(semantify generate --scorer clip)"
        )


def image_scorer(bundle: Any, scorer: Any = None) -> Any:
    """The bundle's scorer, checked to read images (a ``measure`` bundle raises InputError)."""
    ref = bundle.scorer_reference or {}
    require_image_bundle(bundle, scorer)
    if scorer is None:
        scorer = bundle.scorer()
        if not getattr(scorer, "needs_images", True):
            raise InputError(
                f"bundle {str(bundle.path)!r} was trained on {ref.get('name')!r} scores, which do not come from "
                "images; image-to-shape needs a bundle trained on CLIP scores (semantify generate --scorer clip)"
            )
    return scorer


def score_images(bundle: Any, scorer: Any, images: np.ndarray) -> np.ndarray:
    """``(B, K)`` scores of ``(B, H, W, 3)`` or ``(B, n_views, H, W, 3)`` uint8 images for the
    bundle's descriptors, computed as the dataset's were (averaged over views)."""
    images = np.asarray(images, np.uint8)
    if images.ndim == 4:
        images = images[:, None]
    embeddings = scorer.embed_samples(images=images)
    return np.asarray(scorer.scores(embeddings, bundle.descriptors, list(bundle.templates) or None), np.float32)


def clamp_to_ranges(bundle: Any, scores: np.ndarray) -> np.ndarray:
    lo = np.array([bundle.ranges[d][0] for d in bundle.descriptors], np.float64)
    hi = np.array([bundle.ranges[d][1] for d in bundle.descriptors], np.float64)
    return np.clip(np.asarray(scores, np.float64), lo, hi)


@dataclass
class ShapeFit:
    """One zero-shot fit: the photo's scores, the values fed to the mapper, and its result."""

    scores: dict[str, float]
    values: dict[str, float]
    coefficients: np.ndarray
    vertices: np.ndarray

    def to_json(self) -> dict[str, Any]:
        return {
            "scores": self.scores,
            "values": self.values,
            "coefficients": [float(c) for c in self.coefficients],
        }


def fit_scores(bundle: Any, scores: np.ndarray, clamp: bool = True, pose: Any = None) -> list[ShapeFit]:
    """Mapper + model for ``(B, K)`` scores."""
    scores = np.asarray(scores, np.float64)
    used = clamp_to_ranges(bundle, scores) if clamp else scores
    coefficients = np.asarray(bundle.predict_batch(used.astype(np.float32)), np.float32)
    vertices = bundle.model.vertices_array(pose=pose, **{bundle.space: coefficients})
    return [
        ShapeFit(
            scores={d: float(scores[i, k]) for k, d in enumerate(bundle.descriptors)},
            values={d: float(used[i, k]) for k, d in enumerate(bundle.descriptors)},
            coefficients=coefficients[i],
            vertices=vertices[i],
        )
        for i in range(len(scores))
    ]


def fit_images(
    bundle: Any,
    images: Sequence[np.ndarray],
    scorer: Any = None,
    size: int | None = None,
    clamp: bool = True,
    pose: Any = None,
) -> list[ShapeFit]:
    """Zero-shot fits of ``(H, W, 3)`` uint8 photos (any size; padded to square and resized to
    ``size``, by default the scorer's input size)."""
    scorer = image_scorer(bundle, scorer)
    size = size or scorer_size(scorer)
    batch = np.stack([square_image(img, size) for img in images])
    return fit_scores(bundle, score_images(bundle, scorer, batch), clamp=clamp, pose=pose)


def fit_renders(
    bundle: Any,
    vertices: np.ndarray,
    renderer: Any = None,
    scorer: Any = None,
    views: Sequence[Any] | None = None,
    size: int | None = None,
) -> tuple[list[ShapeFit], list[str]]:
    """Render ``(B, V, 3)`` meshes as the bundle's dataset was rendered (its views, size and
    renderer when the bundle records them) and fit them back (render-and-recover)."""
    scorer = image_scorer(bundle, scorer)
    facts = dataset_facts(bundle)  # read once: it may open the dataset's manifest
    views = _view_list(views) if views is not None else facts_views(facts)
    size = size or int(facts.get("size") or scorer_size(scorer))
    renderer = renderer if renderer is not None else facts_renderer(facts)
    images = render_meshes(bundle.model, vertices, views, size, renderer, margin=facts_margin(facts))
    return fit_scores(bundle, score_images(bundle, scorer, images), clamp=True), [v.name for v in views]


