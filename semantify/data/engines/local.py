"""The local engine: every batch in this process, with the driver's own objects.

The batches go through two overlapped stages (:func:`semantify.data.rescore.overlapped`): this
thread samples, makes the vertices and (for a scorer that reads images) renders batch ``i + 1``
(the renderer's GL context stays in the thread that made it) while a second thread embeds batch
``i``; at most one made batch waits between them. Both stages run on one torch thread
(:data:`~semantify.data.engines.work.BATCH_THREADS`), as every batch of every engine does, so
the shards and the manifest are byte for byte those of ``LocalEngine(overlap=False)``, which does
one batch after the other.

The run is the scorer's :meth:`~semantify.interfaces.Scorer.parallel` job of the samples left
to do: the ``measure`` scorer measures them in worker processes (numpy's measuring does not
scale over threads of one process), while this thread makes the next batch's vertices.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from contextlib import closing, nullcontext

import numpy as np

from semantify.data.engines.base import Engine, Job, Parts, ShardResult
from semantify.progress import Tally


class LocalEngine(Engine):
    """:param overlap: make (and render) the next batch while this one is embedded (the same files)"""

    name = "local"

    def __init__(self, overlap: bool = True):
        self.overlap = bool(overlap)

    def run(self, job: Job, shards: Iterable[range], tally: Tally, parts: Parts = None) -> Iterator[ShardResult]:
        from semantify.data.engines.work import BatchWork

        if parts is None:
            work = BatchWork.from_job(job)
            owned = True
        else:
            work, owned = BatchWork(job, *parts), False
        try:
            with work.scorer.parallel(tally.total - tally.done) if work.scorer is not None else nullcontext():
                if self.overlap:
                    yield from _overlapped(work, job, shards, tally)
                else:
                    yield from _one_after_another(work, job, shards, tally)
        finally:
            if owned:
                work.close()

    def describe(self) -> str:
        return self.name if self.overlap else f"{self.name} (no overlap)"


def _one_after_another(work, job: Job, shards: Iterable[range], tally: Tally) -> Iterator[ShardResult]:
    from semantify.data.engines.work import assemble

    for shard in shards:
        batches = []
        for indices in job.batches(shard):
            batches.append(work.batch(indices))
            tally.add(len(indices))
        yield assemble(shard, batches)


def _overlapped(work, job: Job, shards: Iterable[range], tally: Tally) -> Iterator[ShardResult]:
    from semantify.data.engines.work import BATCH_THREADS, assemble
    from semantify.data.rescore import overlapped

    def planned() -> Iterator[tuple[range, np.ndarray, bool]]:  # lazily: shards are planned as they go
        for shard in shards:
            batches = job.batches(shard)
            for k, indices in enumerate(batches):
                yield shard, indices, k == len(batches) - 1

    stages = overlapped(planned(), lambda b: work.render(b[1]), work.score, threads=BATCH_THREADS)
    with closing(stages):
        results = []
        for (shard, indices, last), result in stages:
            results.append(result)
            tally.add(len(indices))
            if last:
                yield assemble(shard, results)
                results = []
