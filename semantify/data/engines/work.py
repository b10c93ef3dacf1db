"""The work of one batch, the same in every engine: sample, then score as
:mod:`semantify.data.rescore` does (vertices -> render -> embed).

:class:`BatchWork` holds a model, a renderer and a scorer (given as objects by the local engine,
rebuilt from a :class:`~semantify.data.engines.Job`'s manifest in a Ray worker) and the fixed
cameras. A batch can also be done in two halves on two workers: :meth:`BatchWork.render` on a
CPU worker, then :meth:`BatchWork.score` on a scorer worker (which may hold a GPU).

Every batch is computed on :data:`BATCH_THREADS` torch thread, whatever the process: BLAS
libraries give other float bits for other thread counts (MKL's AVX2 kernels, which it runs on
AMD processors and Intel ones without AVX-512, split a matrix product differently), so a local
run on all of a machine's threads and Ray workers on one thread each wrote different shards.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from semantify.data.engines.base import Job

#: torch's intra-op threads for every batch in every engine (a Ray worker has one CPU)
BATCH_THREADS = 1


def batch_threads():
    """A ``with`` block computed as a batch is, on :data:`BATCH_THREADS` torch thread."""
    from semantify.nets import torch_threads

    return torch_threads(BATCH_THREADS)


class BatchWork:
    """Computes batches of one run: samples coefficients, then scores them with a
    :class:`~semantify.data.rescore.MeshScorer` (the one path from coefficients to embeddings).
    ``renderer``/``scorer`` may be None for a half that does not need them (a render-only or
    score-only worker)."""

    def __init__(self, job: Job, model: Any, renderer: Any, scorer: Any):
        from semantify.data.rescore import MeshScorer

        self.job, self.model, self.renderer, self.scorer = job, model, renderer, scorer
        m = job.manifest
        self.mesh = MeshScorer(model, job.space, scorer, views=m["views"], size=m["size"], renderer=renderer,
                               margin=m["camera"]["margin"], needs_images=job.needs_images)
        self.sampler = model.spaces[job.space].sampler

    @classmethod
    def from_job(cls, job: Job, render: bool = True, score: bool = True) -> BatchWork:
        """Rebuild what the job names (model, and the renderer and/or scorer a half needs)."""
        from semantify.plugins import rebuild

        model = rebuild("model", job.model, model_path=job.settings.model_path)
        renderer = rebuild("renderer", job.renderer) if render and job.renderer is not None else None
        scorer = rebuild("scorer", job.scorer, model=model) if score else None
        return cls(job, model, renderer, scorer)

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()

    def render(self, indices: np.ndarray) -> dict[str, Any]:
        """Coefficients, vertices and (when the scorer or the driver needs them) images: of every
        row for a scorer that reads images, else of the rows the driver keeps
        (``image_indices``)."""
        indices = np.asarray(indices, np.int64)
        coeffs = self.sampler.sample(indices, self.job.seed).astype(np.float32)
        wants = self.job.wants_images(indices)
        needs_images = self.job.needs_images
        shown = indices
        with batch_threads():
            verts = self.mesh.vertices(coeffs)
            if needs_images:
                images = self.mesh.render(verts)
            elif wants:  # a mesh scorer's batch: only the rows the driver keeps (the contact sheet's)
                keep = self.job.image_mask(indices)
                shown, images = indices[keep], self.mesh.render(verts[keep])
            else:
                images = None
        return {"indices": indices, "coefficients": coeffs, "vertices": None if needs_images else verts,
                "images": images, "image_indices": shown, "return_images": wants}

    def score(self, rendered: dict[str, Any]) -> dict[str, Any]:
        """The embeddings of a rendered batch; what the driver keeps of it."""
        with batch_threads():
            emb = self.mesh.embed(vertices=rendered["vertices"], images=rendered["images"])
        return {
            "indices": rendered["indices"],
            "coefficients": rendered["coefficients"],
            "embeddings": emb,
            "images": rendered["images"] if rendered["return_images"] else None,
            "image_indices": rendered["image_indices"],
        }

    def batch(self, indices: np.ndarray) -> dict[str, Any]:
        return self.score(self.render(indices))


def assemble(shard: range, batches: list[dict[str, Any]]):
    """A :class:`~semantify.data.engines.ShardResult` from a shard's batch results (in order)."""
    from semantify.data.engines.base import ShardResult

    images: dict[int, np.ndarray] = {}
    for b in batches:
        if b["images"] is not None:
            for j, index in enumerate(b["image_indices"]):
                images[int(index)] = b["images"][j]
    return ShardResult(
        shard,
        np.concatenate([b["coefficients"] for b in batches]),
        np.concatenate([b["embeddings"] for b in batches]),
        images,
    )
