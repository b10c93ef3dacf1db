"""Zero-shot fitting as library code: score images with a bundle's scorer, run the mapper.

Used by the apps (image-to-shape, the sliders' photo button) and by the evaluation's
render-and-recover:

- :func:`fit_images`: photos (any size) are padded to a square with their own border colour
  (so nothing is cropped away), resized, and embedded by the bundle's scorer exactly as the
  dataset's renders were; their scores for the bundle's descriptors (with the bundle's prompt
  templates) go through the mapper. Scores outside a slider's range are clamped to it by
  default (``clamp=False`` feeds them as they are); both are kept.
- :func:`fit_renders`: meshes rendered as the bundle's dataset was (its views, size, renderer
  and camera framing, when the bundle records them; :mod:`semantify.data.rescore`), then fitted
  back the same way.

Only bundles whose scorer reads images can do this: a bundle trained on mesh measurements has
scores a photo does not have, which raises :class:`InputError`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from semantify.data.rescore import facts_margin, facts_renderer, facts_views, render_meshes, scorer_size
from semantify.errors import InputError
from semantify.render import parse_views

if TYPE_CHECKING:
    from semantify.mapping.bundle import Bundle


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
# Scoring and fitting
# --------------------------------------------------------------------------------------------
def require_image_bundle(bundle: Bundle, scorer: Any = None) -> None:
    """InputError unless the bundle's scores come from images (a mesh-measuring scorer's do not)."""
    ref = bundle.scorer_reference or {}
    if not bundle.needs_images or (scorer is not None and not getattr(scorer, "needs_images", True)):
        raise InputError(
            f"bundle {str(bundle.path)!r} was trained on {ref.get('name', 'mesh')!r} scores, which are measured on "
            "the mesh and cannot be read from a photo; image-to-shape needs a bundle trained on CLIP scores "
            "(semantify generate --scorer clip)"
        )


def image_scorer(bundle: Bundle, scorer: Any = None) -> Any:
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


def score_images(bundle: Bundle, scorer: Any, images: np.ndarray) -> np.ndarray:
    """``(B, K)`` scores of ``(B, H, W, 3)`` or ``(B, n_views, H, W, 3)`` uint8 images for the
    bundle's descriptors, computed as the dataset's were (averaged over views)."""
    images = np.asarray(images, np.uint8)
    if images.ndim == 4:
        images = images[:, None]
    embeddings = scorer.embed_samples(images=images)
    return np.asarray(scorer.scores(embeddings, bundle.descriptors, list(bundle.templates) or None), np.float32)


def clamp_to_ranges(bundle: Bundle, scores: np.ndarray) -> np.ndarray:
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


def fit_scores(bundle: Bundle, scores: np.ndarray, clamp: bool = True, pose: Any = None) -> list[ShapeFit]:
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
    bundle: Bundle,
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
    bundle: Bundle,
    vertices: np.ndarray,
    renderer: Any = None,
    scorer: Any = None,
    views: Sequence[Any] | None = None,
    size: int | None = None,
) -> tuple[list[ShapeFit], list[str]]:
    """Render ``(B, V, 3)`` meshes as the bundle's dataset was rendered (its views, size and
    renderer when the bundle records them) and fit them back (render-and-recover)."""
    scorer = image_scorer(bundle, scorer)
    facts = bundle.dataset_facts()  # read once: it may open the dataset's manifest
    views = parse_views(views) if views is not None else facts_views(facts)
    size = size or int(facts.get("size") or scorer_size(scorer))
    renderer = renderer if renderer is not None else facts_renderer(facts)
    images = render_meshes(bundle.model, vertices, views, size, renderer, margin=facts_margin(facts))
    return fit_scores(bundle, score_images(bundle, scorer, images), clamp=True), [v.name for v in views]


