"""The engine interface: a :class:`Job` (JSON-able references of one run), the
:class:`ShardResult` an engine yields and the :class:`Engine` base class. Engines import this
module; the package (:mod:`semantify.data.engines`) picks one by name."""


from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

ENGINES = ("local", "ray")
#: ``on_samples(n)``: called after each batch of ``n`` samples
OnSamples = Callable[[int], None]
#: the driver's ``(model, renderer, scorer)`` objects, or None
Parts = tuple[Any, Any, Any] | None
RAY_INSTALL = "pip install 'semantify[ray]'"


@dataclass(frozen=True)
class Job:
    """Everything a worker needs to compute batches of one run, as JSON-able references.

    :param model: the model's reference (``{"name", "options", ...}``); ``model_path`` is where
        workers look for its files (None: their own ``SEMANTIFY_MODEL_DIR`` / user data folder)
    :param renderer: the reference of the renderer that draws the pictures (the scorer's images,
        saved images, the contact sheet), or None when nothing is drawn
    :param needs_images: whether the scorer embeds images (else the meshes' vertices)
    :param image_rows: sample indices whose images come back to the driver (``None``: all)
    """

    model: dict[str, Any]
    space: str
    seed: int
    views: list[dict[str, Any]]
    margin: float
    size: int
    renderer: dict[str, Any] | None
    scorer: dict[str, Any]
    batch_size: int
    needs_images: bool = True
    model_path: str | None = None
    image_rows: frozenset[int] | None = field(default_factory=frozenset)

    def batches(self, shard: range) -> list[np.ndarray]:
        """The batches of one shard: ``batch_size`` consecutive indices from the shard's start."""
        idx = np.arange(shard.start, shard.stop, dtype=np.int64)
        return [idx[b : b + self.batch_size] for b in range(0, len(idx), self.batch_size)]

    def wants_images(self, indices: np.ndarray) -> bool:
        return self.image_rows is None or any(int(i) in self.image_rows for i in indices)


@dataclass
class ShardResult:
    """One computed shard: its arrays, and images ``(n, views, H, W, 3)`` of the batches that
    were asked for them (``{sample index: (views, H, W, 3)}``)."""

    shard: range
    coefficients: np.ndarray
    embeddings: np.ndarray
    images: dict[int, np.ndarray]


class Engine(ABC):
    """Computes shards. ``run`` yields each shard when all its batches are done (in any order)
    and calls ``on_samples(n)`` after each batch of ``n`` samples (for one progress bar)."""

    name: str = "engine"

    @abstractmethod
    def run(self, job: Job, shards: Iterable[range], on_samples: OnSamples, parts: Parts = None) -> Iterator[ShardResult]:
        """:param parts: the driver's ``(model, renderer, scorer)`` objects, which an in-process
        engine uses as they are; a distributed one rebuilds them from ``job``'s references."""

    def describe(self) -> str:
        return self.name
