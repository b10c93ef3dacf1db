"""The local engine: every batch in this process, with the driver's own objects."""

from __future__ import annotations

from collections.abc import Iterable, Iterator

from semantify.data.engines.base import Engine, Job, Parts, ShardResult
from semantify.progress import Tally


class LocalEngine(Engine):
    name = "local"

    def run(self, job: Job, shards: Iterable[range], tally: Tally, parts: Parts = None) -> Iterator[ShardResult]:
        from semantify.data.engines.work import BatchWork, assemble

        if parts is None:
            work = BatchWork.from_job(job)
            owned = True
        else:
            work, owned = BatchWork(job, *parts), False
        try:
            for shard in shards:
                batches = []
                for indices in job.batches(shard):
                    batches.append(work.batch(indices))
                    tally.add(len(indices))
                yield assemble(shard, batches)
        finally:
            if owned:
                work.close()
