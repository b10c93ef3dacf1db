"""Built-in scorers: ``clip`` (open_clip image/text embeddings) and ``measure`` (mesh measurements).

Factories are lazy: open_clip and its weights load only when a scorer is built.
"""

from __future__ import annotations

from semantify.hookspecs import hookimpl


def clip(**options):
    """CLIP similarity (logit scale x cosine) between renders and descriptor texts, via open_clip."""
    from semantify.scoring.clip import ClipScorer

    return ClipScorer(**options)


def measure(**options):
    """Geometric measures of the mesh in metres (height, girths, volume...); no weights needed."""
    from semantify.scoring.measure import MeasureScorer

    return MeasureScorer(**options)


@hookimpl
def register_scorers(register):
    register("clip", clip, summary="open_clip: logit scale x cosine of render and text embeddings",
             needs_images=True, options=("model", "weights", "device", "quick_gelu", "batch_size", "precision"))
    register("measure", measure, summary="mesh measurements in metres (height, girths, volume...); offline",
             needs_images=False, options=())
