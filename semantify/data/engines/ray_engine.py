"""The Ray engine: a dataset's batches computed by Ray actors, its files written by the driver.

Workers are Ray actors that rebuild the model, renderer and scorer from the job's references
once, then compute batch after batch:

- with ``gpus_per_scorer == 0`` (the default) each worker takes one CPU and does whole batches
  (render and embed), one worker per CPU of the cluster;
- with ``gpus_per_scorer > 0`` (or ``scorer_actors``) the work is split: render workers on CPUs
  return images, and scorer actors, each asking Ray for ``gpus_per_scorer`` GPUs, embed them,
  so GPU nodes encode while CPU nodes render. Images go from one to the other through Ray's
  object store, not through the driver.

Only the job (its manifest and settings: plain values) and numpy arrays travel (Ray serialises
them); nothing is written on the workers and no shared file system is needed: the driver writes
every shard atomically, so the folder resumes exactly as a local run's. A worker process that dies (killed, node lost)
is restarted by Ray and its batches retried (``max_retries`` times); an error in our code on a
worker (a missing model file, an unknown plugin, an import error) is not retried: the run stops
with one line naming it.
"""

from __future__ import annotations

import logging
import os
import re
import time
from collections import deque
from collections.abc import Iterable, Iterator
from typing import Any

from semantify.data.engines.base import RAY_INSTALL, Engine, Job, Parts, ShardResult
from semantify.errors import EngineError, SemantifyError
from semantify.progress import Tally

#: batches waiting on each render worker (one running, one queued: no idle gap between them)
IN_FLIGHT = 2
#: the object store of a local instance started for a run (it holds only batches in flight)
LOCAL_OBJECT_STORE = 1 << 30
#: how long workers may take to start (an autoscaling cluster adds nodes in minutes)
START_TIMEOUT = 900.0
_WORKER_HINT = "every Ray node needs semantify with the same plugins, model files and CLIP weights (see docs/scale.md)"


def import_ray():
    """``ray``, or an :class:`EngineError` that says how to install it."""
    try:
        import ray
    except ImportError as exc:
        raise EngineError(
            f"--engine ray needs Ray, which is not installed here ({exc}); install it with "
            f"{RAY_INSTALL} (or pip install ray), or use --engine local"
        ) from None
    return ray


def describe_error(exc: BaseException) -> str:
    """One line: a SemantifyError's own message, else ``Type: message``."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    if isinstance(exc, SemantifyError):
        return text
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


class _Worker:
    """A Ray actor (wrapped with ``ray.remote`` at run time): one half or both of the batch work.

    A failure to build the parts is kept and reported by :meth:`ready`, so the driver can stop
    with the worker's own message instead of Ray's restart loop.
    """

    def __init__(self, job: Job, render: bool = True, score: bool = True):
        import socket

        self.where = f"{socket.gethostname()}, pid {os.getpid()}"
        self.work = None
        self.error: str | None = None
        try:
            import torch

            torch.set_num_threads(max(1, _assigned_cpus()))
            from semantify.data.engines.work import BatchWork

            self.work = BatchWork.from_job(job, render=render, score=score)
        except Exception as exc:  # noqa: BLE001 - reported to the driver, which stops the run
            self.error = describe_error(exc)

    def ready(self) -> tuple[str, str | None]:
        return self.where, self.error

    def pid(self) -> int:
        return os.getpid()

    def _check(self) -> None:
        if self.error is not None:
            raise EngineError(self.error)

    def batch(self, indices):
        self._check()
        return self.work.batch(indices)

    def render(self, indices):
        self._check()
        return self.work.render(indices)

    def score(self, rendered):
        self._check()
        return self.work.score(rendered)


def _assigned_cpus() -> int:
    try:
        import ray

        return int(ray.get_runtime_context().get_assigned_resources().get("CPU", 1))
    except Exception:  # noqa: BLE001 - outside Ray (never in practice): one thread
        return 1


#: seconds to wait for a cluster's port to answer before saying it cannot be reached
CONNECT_TIMEOUT = 10.0


_HOST = re.compile(r"[A-Za-z0-9]([A-Za-z0-9.-]*[A-Za-z0-9])?|\[[0-9A-Fa-f:.]+\]|[0-9A-Fa-f:.]+")


def check_address(address: str) -> tuple[str, int]:
    """``(host, port)`` of ``HOST:PORT`` or ``ray://HOST:PORT``; anything else (too long, no
    port, a port out of range, characters no host name has) is an :class:`EngineError` in one
    line, before Ray sees it."""
    shown = address if len(address) <= 80 else address[:77] + "..."
    fix = "give auto, HOST:PORT (e.g. 10.0.0.5:6379) or ray://HOST:10001 to --address, or leave it out"
    rest = address.removeprefix("ray://")
    host, sep, port = rest.rpartition(":")
    if len(address) > 300 or not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535 \
            or len(host) > 255 or _HOST.fullmatch(host) is None:
        raise EngineError(f"--address {shown!r} is not a Ray address; {fix}")
    return host.strip("[]"), int(port)


def _check_reachable(address: str, timeout: float = CONNECT_TIMEOUT) -> None:
    """An :class:`EngineError` at once when ``HOST:PORT`` (or ``ray://HOST:PORT``) does not
    accept a connection: Ray itself retries an unreachable address for minutes, printing
    warnings. ``auto`` and other forms are left to Ray."""
    import socket

    if address == "auto":
        return
    host, port = check_address(address)
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            return
    except OSError as exc:
        reason = f"no answer within {timeout:g} s" if isinstance(exc, TimeoutError) else (
            (exc.strerror or type(exc).__name__).lower())
    raise EngineError(
        f"cannot reach the Ray cluster at {address} ({reason}); start one with "
        "`ray start --head` and pass the address it prints to --address, or leave --address out "
        "for a local instance"
    )


class RayEngine(Engine):
    """Batches on a Ray cluster.

    :param address: a running cluster (``ray://host:10001``, ``host:6379`` or ``auto``); None:
        the cluster this process is already connected to, else ``$RAY_ADDRESS``, else a local
        instance started and stopped for the run
    :param gpus_per_scorer: GPUs each scorer actor asks for (fractions share a GPU); 0 scores
        in the CPU workers
    :param workers: render (or whole-batch) workers; default one per CPU of the cluster, less
        one per scorer actor
    :param scorer_actors: scorer actors; default one per ``gpus_per_scorer`` GPUs (0 GPUs: none,
        the workers score); give a number to split rendering and scoring on CPUs too
    :param num_cpus: CPUs of a local instance started for the run (default: all)
    :param max_retries: restarts of a dead worker and retries of its batches
    """

    name = "ray"

    def __init__(
        self,
        address: str | None = None,
        gpus_per_scorer: float = 0.0,
        workers: int | None = None,
        scorer_actors: int | None = None,
        num_cpus: int | None = None,
        max_retries: int = 3,
        start_timeout: float = START_TIMEOUT,
    ):
        import_ray()
        self.address = address or None
        self.gpus_per_scorer = float(gpus_per_scorer)
        self.workers = workers
        self.scorer_actors = scorer_actors
        self.num_cpus = num_cpus
        self.max_retries = int(max_retries)
        self.start_timeout = float(start_timeout)

    def describe(self) -> str:
        return f"ray ({self.address or 'local instance'})"

    # -- the cluster -----------------------------------------------------------------------
    def _connect(self, ray) -> bool:
        """Connect (or start a local instance); True when this run started it (and stops it)."""
        if ray.is_initialized():
            return False
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # offline machines: no prompt, no upload
        quiet = {"log_to_driver": False, "logging_level": logging.ERROR, "include_dashboard": False}
        address = self.address or os.environ.get("RAY_ADDRESS") or None
        if address:
            _check_reachable(address)
        try:
            if address:
                ray.init(address=address, log_to_driver=False, logging_level=logging.ERROR)
            else:
                ray.init(num_cpus=self.num_cpus, object_store_memory=LOCAL_OBJECT_STORE, **quiet)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            where = f"the Ray cluster at {address}" if address else "a local Ray instance"
            raise EngineError(
                f"cannot reach {where} ({describe_error(exc)}); start one with `ray start --head` "
                "and pass its address to --address, or leave --address out for a local instance"
            ) from None
        return True

    def run(self, job: Job, shards: Iterable[range], tally: Tally, parts: Parts = None) -> Iterator[ShardResult]:
        ray = import_ray()
        started = self._connect(ray)
        pool = None
        try:
            pool = _Pool(ray, self, job)
            yield from pool.run(shards, tally)
        finally:
            if pool is not None:
                pool.stop()
            if started:
                ray.shutdown()


class _Pool:
    """The actors of one run and the batches in flight on them."""

    def __init__(self, ray, engine: RayEngine, job: Job):
        self.ray, self.job = ray, job
        self.renderers: list[Any] = []
        self.scorers: list[Any] = []
        self.inflight: dict[Any, tuple[int, int, int]] = {}
        res = ray.cluster_resources()
        cpus, gpus = int(res.get("CPU", 0)), float(res.get("GPU", 0))
        g = engine.gpus_per_scorer
        if g > 0 and gpus < g:
            raise EngineError(
                f"--gpus-per-scorer {g:g}: the Ray cluster has {gpus:g} GPUs; add a GPU node, or "
                "use --gpus-per-scorer 0 to score on CPUs"
            )
        n_scorers = engine.scorer_actors if engine.scorer_actors is not None else (max(1, int(gpus // g)) if g > 0 else 0)
        n_workers = engine.workers or max(1, cpus - n_scorers)
        actor = ray.remote(_Worker)
        retry = {"max_restarts": engine.max_retries, "max_task_retries": engine.max_retries}
        split = n_scorers > 0
        self.renderers = [actor.options(num_cpus=1, **retry).remote(job, True, not split) for _ in range(n_workers)]
        self.scorers = [actor.options(num_cpus=1, num_gpus=g, **retry).remote(job, False, True) for _ in range(n_scorers)]
        try:
            self._wait_ready(engine.start_timeout, cpus, gpus)
        except BaseException:
            self.stop()
            raise

    def _wait_ready(self, timeout: float, cpus: int, gpus: float) -> None:
        ray = self.ray
        refs = [a.ready.remote() for a in self.renderers + self.scorers]
        deadline = time.monotonic() + timeout
        while refs:
            done, refs = ray.wait(refs, num_returns=1, timeout=max(0.0, deadline - time.monotonic()))
            if not done:
                raise EngineError(
                    f"{len(refs)} Ray workers did not start within {timeout:.0f} s (the cluster has "
                    f"{cpus} CPUs, {gpus:g} GPUs for {len(self.renderers)} workers and {len(self.scorers)} "
                    "scorers); free or add resources, or lower --gpus-per-scorer"
                )
            where, error = self._get(done[0])
            if error is not None:
                raise EngineError(f"a Ray worker ({where}) cannot start: {error}; {_WORKER_HINT}")

    def _get(self, ref):
        """``ray.get`` with the worker's failure as one line."""
        ray = self.ray
        try:
            return ray.get(ref)
        except ray.exceptions.RayTaskError as exc:
            cause = getattr(exc, "cause", None)
            where = f"{getattr(exc, 'ip', '?')}, pid {getattr(exc, 'pid', '?')}"
            if isinstance(cause, BaseException):
                hint = "" if isinstance(cause, SemantifyError) else f"; {_WORKER_HINT}"
                raise EngineError(f"a Ray worker ({where}) failed: {describe_error(cause)}{hint}") from None
            raise EngineError(f"a Ray worker ({where}) failed: {_last_error_line(str(exc))}; {_WORKER_HINT}") from None
        except ray.exceptions.RayError as exc:
            raise EngineError(
                f"a Ray worker was lost and could not be restarted: {_last_error_line(str(exc))}; "
                "run the same command again to resume"
            ) from None

    def run(self, shards: Iterable[range], tally: Tally) -> Iterator[ShardResult]:
        """Batches go to the least busy worker, in shard order, taken from ``shards`` lazily
        (a run of 10^9 samples plans nothing ahead); a shard is yielded once all its batches
        are back."""
        from semantify.data.engines.work import assemble

        job = self.job
        upcoming = enumerate(shards)
        queue: deque[tuple[int, int, Any]] = deque()
        results: dict[int, list[Any]] = {}
        ranges: dict[int, range] = {}
        load = [0] * len(self.renderers)
        inflight = self.inflight
        turn = 0

        def submit() -> None:
            nonlocal turn
            while min(load) < IN_FLIGHT:
                if not queue:
                    nxt = next(upcoming, None)
                    if nxt is None:
                        return
                    s, shard = nxt
                    batches = job.batches(shard)
                    ranges[s], results[s] = shard, [None] * len(batches)
                    queue.extend((s, b, idx) for b, idx in enumerate(batches))
                w = load.index(min(load))
                s, b, idx = queue.popleft()
                if self.scorers:
                    rendered = self.renderers[w].render.remote(idx)
                    ref = self.scorers[turn % len(self.scorers)].score.remote(rendered)
                    turn += 1
                else:
                    ref = self.renderers[w].batch.remote(idx)
                inflight[ref] = (s, b, w)
                load[w] += 1

        submit()
        while inflight:
            done: list[Any] = []
            while not done:  # short waits, so that Ctrl-C reaches the driver at once
                done, _ = self.ray.wait(list(inflight), num_returns=1, timeout=1.0)
            s, b, w = inflight.pop(done[0])
            load[w] -= 1
            result = self._get(done[0])
            results[s][b] = result
            submit()
            tally.add(len(result["indices"]))
            if all(part is not None for part in results[s]):
                yield assemble(ranges.pop(s), results.pop(s))

    def stop(self) -> None:
        """Cancel what is in flight (an interrupted run: not retried) and end the actors."""
        for ref in self.inflight:
            try:
                self.ray.cancel(ref)
            except Exception:  # noqa: BLE001 - done already
                pass
        for a in self.renderers + self.scorers:
            try:
                self.ray.kill(a, no_restart=True)
            except Exception:  # noqa: BLE001 - already gone
                pass


def _last_error_line(text: str) -> str:
    """The most telling line of a Ray error text: the last ``SomethingError: ...`` line."""
    lines = [ln.strip() for ln in text.strip().splitlines() if ln.strip()]
    for ln in reversed(lines):
        head = ln.split(":", 1)[0]
        if head.endswith(("Error", "Exception")) and " " not in head:
            return ln
    return lines[0] if lines else "unknown error"
