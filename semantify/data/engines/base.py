"""The engine interface: a :class:`Job` (one run, as its workers need it), the
:class:`ShardResult` an engine yields and the :class:`Engine` base class. Engines import this
module; the package (:mod:`semantify.data.engines`) picks one by name."""


from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from semantify.data.settings import GenerationSettings
from semantify.progress import Tally
from semantify.version import DISTRIBUTION

#: the driver's ``(model, renderer, scorer)`` objects, or None
Parts = tuple[Any, Any, Any] | None
RAY_INSTALL = f"pip install '{DISTRIBUTION}[ray]'"


@dataclass(frozen=True)
class Job:
    """One run as a worker needs it: the dataset's manifest (what the batches hold: the model's
    and scorer's references, space, seed, views, size, camera), the settings (how they are
    computed: the batch size, where the model's files are), and what comes back.

    :param renderer: the reference of the renderer that draws the pictures (the scorer's images,
        saved images, the contact sheet), or None when nothing is drawn
    :param image_rows: sample indices whose images come back to the driver (``None``: all)
    """

    manifest: dict[str, Any]
    settings: GenerationSettings
    renderer: dict[str, Any] | None
    image_rows: frozenset[int] | None = field(default_factory=frozenset)

    @property
    def model(self) -> dict[str, Any]:
        return self.manifest["model"]

    @property
    def scorer(self) -> dict[str, Any]:
        return self.manifest["scorer"]

    @property
    def space(self) -> str:
        return self.manifest["space"]

    @property
    def seed(self) -> int:
        return int(self.manifest["seed"])

    @property
    def needs_images(self) -> bool:
        """Whether the scorer embeds images (else the meshes' vertices)."""
        return bool(self.manifest["capabilities"]["scorer"]["needs_images"])

    def batches(self, shard: range) -> list[np.ndarray]:
        """The batches of one shard: ``batch_size`` consecutive indices from the shard's start."""
        idx = np.arange(shard.start, shard.stop, dtype=np.int64)
        size = self.settings.batch_size
        return [idx[b : b + size] for b in range(0, len(idx), size)]

    def wants_images(self, indices: np.ndarray) -> bool:
        return self.image_rows is None or any(int(i) in self.image_rows for i in indices)

    def image_mask(self, indices: np.ndarray) -> np.ndarray:
        """Which of ``indices`` have images the driver keeps (``image_rows``; all when None)."""
        if self.image_rows is None:
            return np.ones(len(indices), bool)
        return np.isin(np.asarray(indices, np.int64), np.fromiter(self.image_rows, np.int64, len(self.image_rows)))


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
    and adds each batch's samples to ``tally`` (the run's progress)."""

    name: str = "engine"

    @abstractmethod
    def run(self, job: Job, shards: Iterable[range], tally: Tally, parts: Parts = None) -> Iterator[ShardResult]:
        """:param parts: the driver's ``(model, renderer, scorer)`` objects, which an in-process
        engine uses as they are; a distributed one rebuilds them from ``job``'s references."""

    def describe(self) -> str:
        return self.name
