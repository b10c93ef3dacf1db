"""Engines: what computes a dataset's shards. The driver (:mod:`semantify.data.dataset`) plans the
shards, writes every file and resumes; an engine only turns batches of sample indices into
coefficients, embeddings and (when asked) images.

- ``local`` (:mod:`semantify.data.engines.local`): in this process, with the given model, renderer
  and scorer objects.
- ``ray`` (:mod:`semantify.data.engines.ray_engine`): on a Ray cluster (the optional extra
  ``semantify-3dmm[ray]``); workers rebuild the model, renderer and scorer from their references.

Both run the same code per batch (:class:`semantify.data.engines.work.BatchWork`), so a dataset is
byte for byte the same whichever engine made it.
"""

from __future__ import annotations

from typing import Any

from semantify.data.engines.base import RAY_INSTALL, Engine, Job, Parts, ShardResult
from semantify.data.settings import GenerationSettings
from semantify.errors import InputError

__all__ = ["RAY_INSTALL", "Engine", "Job", "Parts", "ShardResult", "get_engine"]


def get_engine(settings: GenerationSettings | Engine | str | None = "local", **options: Any) -> Engine:
    """The engine of ``settings`` (its ``engine``, ``address`` and ``gpus_per_scorer``), or an
    engine by name with those as keywords: ``local`` or ``ray`` (``address``: a running cluster;
    ``gpus_per_scorer``: GPUs each scorer actor asks for; other ``options`` go to
    :class:`~semantify.data.engines.ray_engine.RayEngine`). ``--engine ray`` without Ray installed
    says how to get it."""
    if isinstance(settings, Engine):
        return settings
    if not isinstance(settings, GenerationSettings):
        known = {k: options.pop(k) for k in ("address", "gpus_per_scorer") if k in options}
        settings = GenerationSettings(model="-", engine=settings or "local", **known)  # only the engine fields count
    if settings.engine == "local":
        if settings.address:
            raise InputError("--address is the Ray cluster to run on: use it with --engine ray")
        if settings.gpus_per_scorer > 0:
            raise InputError("--gpus-per-scorer is for Ray's scorer actors: use it with --engine ray "
                             "(a local run uses --device)")
        from semantify.data.engines.local import LocalEngine

        return LocalEngine()
    from semantify.data.engines.ray_engine import RayEngine

    return RayEngine(address=settings.address, gpus_per_scorer=settings.gpus_per_scorer, **options)
