"""Engines: what computes a dataset's shards. The driver (:mod:`semantify.data.dataset`) plans the
shards, writes every file and resumes; an engine only turns batches of sample indices into
coefficients, embeddings and (when asked) images.

- ``local`` (:mod:`semantify.data.engines.local`): in this process, with the given model, renderer
  and scorer objects.
- ``ray`` (:mod:`semantify.data.engines.ray_engine`): on a Ray cluster (the optional extra
  ``semantify[ray]``); workers rebuild the model, renderer and scorer from their references.

Both run the same code per batch (:class:`semantify.data.engines.work.BatchWork`), so a dataset is
byte for byte the same whichever engine made it.
"""

from __future__ import annotations

from typing import Any

from semantify.data.engines.base import ENGINES, RAY_INSTALL, Engine, Job, OnSamples, Parts, ShardResult
from semantify.errors import InputError

__all__ = ["ENGINES", "RAY_INSTALL", "Engine", "Job", "OnSamples", "Parts", "ShardResult", "get_engine"]


def get_engine(name: str | Engine | None = "local", *, address: str | None = None,
               gpus_per_scorer: float = 0.0, **options: Any) -> Engine:
    """An engine by name: ``local`` or ``ray`` (``address``: a running cluster; ``gpus_per_scorer``:
    GPUs each scorer actor asks for). ``--engine ray`` without Ray installed says how to get it."""
    if isinstance(name, Engine):
        return name
    name = (name or "local").strip().lower()
    if name not in ENGINES:
        raise InputError(f"--engine {name!r}: choose one of {', '.join(ENGINES)}")
    if float(gpus_per_scorer) < 0:
        raise InputError(f"--gpus-per-scorer {gpus_per_scorer}: give 0 or more GPUs (fractions share a GPU)")
    if name == "local":
        if address:
            raise InputError("--address is the Ray cluster to run on: use it with --engine ray")
        if float(gpus_per_scorer) > 0:
            raise InputError("--gpus-per-scorer is for Ray's scorer actors: use it with --engine ray "
                             "(a local run uses --device)")
        from semantify.data.engines.local import LocalEngine

        return LocalEngine()
    from semantify.data.engines.ray_engine import RayEngine

    return RayEngine(address=address, gpus_per_scorer=float(gpus_per_scorer), **options)
