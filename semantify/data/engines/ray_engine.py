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
every shard atomically, so the folder resumes exactly as a local run's. A worker that is lost
(its process killed, its node gone) takes no more batches: the ones it held are computed again by
the others (each up to ``max_retries`` times) and a new worker is asked for where there is room;
a node that joins during the run gets workers. The run's progress notes how many batches were
computed again (``note=``), and :attr:`RayEngine.report` has the counts. An error in our code on
a worker (a missing model file, an unknown plugin, an import error) is not retried: the run stops
with one line naming it.
"""

from __future__ import annotations

import logging
import os
import re
import time
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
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
    with the worker's own message instead of Ray's restart loop. A scorer actor that Ray gave GPUs
    to but that sees no CUDA device (a node that declares GPUs it does not have) scores on its CPU
    and says so in :meth:`ready`'s note.
    """

    def __init__(self, job: Job, render: bool = True, score: bool = True):
        import socket

        self.where = f"{socket.gethostname()}, pid {os.getpid()}"
        self.node, self.note = "", None
        self.work = None
        self.error: str | None = None
        try:
            import ray
            import torch

            self.node = ray.get_runtime_context().get_node_id()
            torch.set_num_threads(max(1, _assigned_cpus()))  # the model's build (batches: one thread)
            gpus = ray.get_runtime_context().get_assigned_resources().get("GPU", 0)
            if score and gpus and not torch.cuda.is_available():
                self.note = (f"a scorer actor ({self.where}) was given {gpus:g} GPU of its node but sees no CUDA "
                             "device: it scores on the CPU")
            from semantify.data.engines.work import BatchWork

            self.work = BatchWork.from_job(job, render=render, score=score)
        except Exception as exc:  # noqa: BLE001 - reported to the driver, which stops the run
            self.error = describe_error(exc)

    def ready(self) -> tuple[str, str | None, str, str | None]:
        """Where it runs (host, pid), its start error, its Ray node id and a note for the run."""
        return self.where, self.error, self.node, self.note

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


class _Scorer(_Worker):
    """A scorer actor: a worker under a class name of its own, so Ray's state (its actor table,
    ``ray list actors``) tells the scorers from the render workers."""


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
    :param max_retries: how many times one batch is computed again after its worker was lost
    :param start_timeout: seconds the first workers may take to start

    After a run, :attr:`report` (a :class:`RunReport`) says what it did: batches per node, those
    computed again after a worker or node was lost, workers started during the run.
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
        self.report = RunReport()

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
        self.report = RunReport()
        try:
            pool = _Pool(ray, self, job, self.report)
            if self.report.notes:
                tally.add(0, note="; ".join(self.report.notes))
            yield from pool.run(shards, tally)
        finally:
            if pool is not None:
                pool.stop()
            if started:
                ray.shutdown()


@dataclass
class RunReport:
    """What a Ray run did, for its log: batches computed, batches computed again because their
    worker was lost (a killed process, a node that left), workers lost and started during the
    run (replacements and the workers of nodes that joined), batches per Ray node id, and the
    notes the run reported (the same lines go to its progress as ``note=``)."""

    batches: int = 0
    redone: int = 0
    lost: int = 0
    started_late: int = 0
    by_node: dict[str, int] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    #: the most batches that were in flight (submitted, not yet back) at once
    peak_in_flight: int = 0


@dataclass
class _Actor:
    handle: Any
    kind: str  # "render" (whole batches when nothing is split) or "score"
    pinned: str | None  # the node it was asked on (None: where Ray puts it)
    node: str = ""  # the node it runs on, once ready
    ready: bool = False
    dead: bool = False
    load: int = 0


#: the errors that mean a worker (its process, or its node) is gone: its batches are computed again
def _lost_errors(ray) -> tuple[type, ...]:
    e = ray.exceptions
    return tuple(getattr(e, n) for n in ("RayActorError", "ObjectLostError", "NodeDiedError", "WorkerCrashedError",
                                         "OutOfMemoryError") if hasattr(e, n))


class _Pool:
    """The actors of one run and the batches in flight on them.

    Without a fixed ``workers`` count the pool keeps one render (or whole-batch) worker per CPU
    of each live node, pinned to it; when split (scorer actors), only nodes that declare no GPU
    get render workers where there are any, and scorer actors go where Ray finds their GPUs. A
    worker that is lost (its process killed, its node gone) takes no more batches: the batches it
    held are computed again by the others, first in line, and a new worker is asked for where
    its node still has the CPU. A node that joins gets workers for its CPUs. At most
    :data:`IN_FLIGHT` batches wait on each render worker, so the driver and the object store
    hold a bounded number of batches.
    """

    def __init__(self, ray, engine: RayEngine, job: Job, report: RunReport):
        self.ray, self.engine, self.job, self.report = ray, engine, job, report
        self.actors: list[_Actor] = []
        self.starting: dict[Any, _Actor] = {}
        self.inflight: dict[Any, tuple[int, int, Any, _Actor, _Actor | None]] = {}
        self.tries: dict[tuple[int, int], int] = {}
        self.lost = _lost_errors(ray)
        self._remote = {"render": ray.remote(_Worker), "score": ray.remote(_Scorer)}
        res = ray.cluster_resources()
        cpus, gpus = int(res.get("CPU", 0)), float(res.get("GPU", 0))
        g = engine.gpus_per_scorer
        if g > 0 and gpus < g:
            raise EngineError(
                f"--gpus-per-scorer {g:g}: the Ray cluster has {gpus:g} GPUs; add a GPU node, or "
                "use --gpus-per-scorer 0 to score on CPUs"
            )
        self.n_scorers = engine.scorer_actors if engine.scorer_actors is not None else (max(1, int(gpus // g)) if g > 0 else 0)
        self.split = self.n_scorers > 0
        self.fixed = engine.workers  # a fixed number of render workers, placed by Ray
        self.gone: set[str] = set()  # nodes where a pinned worker could not be placed (a node that left)
        self.checked = 0.0
        try:
            self._grow(initial=True)
            self._wait_ready(engine.start_timeout, cpus, gpus)
        except BaseException:
            self.stop()
            raise

    # -- the actors ------------------------------------------------------------------------
    def _live(self, kind: str) -> list[_Actor]:
        return [a for a in self.actors if a.kind == kind and not a.dead]

    def _start(self, kind: str, node: str | None) -> None:
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        options: dict[str, Any] = {"num_cpus": 1, "max_restarts": 0, "max_task_retries": 0}
        if kind == "score":
            options["num_gpus"] = self.engine.gpus_per_scorer
        if node is not None:
            options["scheduling_strategy"] = NodeAffinitySchedulingStrategy(node, soft=False)
        render, score = (False, True) if kind == "score" else (True, not self.split)
        actor = _Actor(self._remote[kind].options(**options).remote(self.job, render, score), kind, node)
        self.actors.append(actor)
        self.starting[actor.handle.ready.remote()] = actor

    def _grow(self, initial: bool = False) -> None:
        """Ask for the workers the cluster has room for and the pool lacks (all of them at the
        start; after that, replacements and the workers of nodes that joined)."""
        before = len(self.actors)
        for _ in range(self.n_scorers - len(self._live("score"))):
            self._start("score", None)
        nodes = [n for n in self.ray.nodes() if n.get("Alive") and n["NodeID"] not in self.gone]
        cpu_only = [n for n in nodes if not n["Resources"].get("GPU")]
        fixed = self.fixed
        if fixed is None and self.split and not cpu_only:  # GPU nodes only: the CPUs the scorers leave
            fixed = max(1, sum(int(n["Resources"].get("CPU", 0)) for n in nodes) - self.n_scorers)
        if fixed is not None:
            for _ in range(fixed - len(self._live("render"))):
                self._start("render", None)
        else:
            for n in cpu_only if self.split else nodes:
                node = n["NodeID"]
                have = sum(1 for a in self._live("render") if a.pinned == node)
                for _ in range(int(n["Resources"].get("CPU", 0)) - have):
                    self._start("render", node)
            if initial and not self._live("render"):  # no CPU anywhere: one worker, where Ray finds room
                self._start("render", None)
        if not initial and len(self.actors) > before:
            self.report.started_late += len(self.actors) - before

    def _wait_ready(self, timeout: float, cpus: int, gpus: float) -> None:
        deadline = time.monotonic() + timeout
        while self.starting:
            done, _ = self.ray.wait(list(self.starting), num_returns=1, timeout=max(0.0, deadline - time.monotonic()))
            if not done:
                raise EngineError(
                    f"{len(self.starting)} Ray workers did not start within {timeout:.0f} s (the cluster has "
                    f"{cpus} CPUs, {gpus:g} GPUs for {len(self._live('render'))} workers and "
                    f"{len(self._live('score'))} scorers); free or add resources, or lower --gpus-per-scorer"
                )
            self._started(done[0])

    def _started(self, ref) -> None:
        """A worker's ``ready`` came back: it takes batches from now on (or its error stops the run)."""
        actor = self.starting.pop(ref)
        try:
            where, error, node, note = self.ray.get(ref)
        except self.ray.exceptions.RayError as exc:
            if not self._is_lost(exc):
                self._get(ref)  # one line: the run stops
            actor.dead = True  # killed before it started, or its node left: another may be asked for
            if actor.pinned is not None:
                self.gone.add(actor.pinned)
            return
        if error is not None:
            raise EngineError(f"a Ray worker ({where}) cannot start: {error}; {_WORKER_HINT}")
        actor.node, actor.ready = node, True
        if note and note not in self.report.notes:
            self.report.notes.append(note)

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
                f"a Ray worker was lost and could not be replaced: {_last_error_line(str(exc))}; "
                "run the same command again to resume"
            ) from None

    def _is_lost(self, exc: BaseException) -> bool:
        """Whether ``exc`` says a worker is gone (also as the cause of a task whose input was lost)."""
        return isinstance(exc, self.lost) or isinstance(getattr(exc, "cause", None), self.lost)

    def _lose(self, exc: BaseException, *actors: _Actor | None) -> None:
        """The worker the error names (else the first given) is gone: no more batches for it."""
        named = getattr(exc, "actor_id", None)
        gone = [a for a in actors if a is not None and named and a.handle._actor_id.hex() == named] or \
            [a for a in actors[:1] if a is not None]
        for actor in gone:
            if not actor.dead:
                actor.dead = True
                self.report.lost += 1
                try:
                    self.ray.kill(actor.handle, no_restart=True)
                except Exception:  # noqa: BLE001 - gone already
                    pass

    # -- the batches -----------------------------------------------------------------------
    def run(self, shards: Iterable[range], tally: Tally) -> Iterator[ShardResult]:
        """Batches go to the least busy worker, in shard order, taken from ``shards`` lazily
        (a run of 10^9 samples plans nothing ahead); a shard is yielded once all its batches
        are back. Batches of a lost worker go first, to the others."""
        from semantify.data.engines.work import assemble

        job, report = self.job, self.report
        upcoming = enumerate(shards)
        queue: deque[tuple[int, int, Any]] = deque()
        results: dict[int, list[Any]] = {}
        ranges: dict[int, range] = {}
        inflight = self.inflight
        turn = 0
        more = True

        def submit() -> None:
            nonlocal turn, more
            while True:
                workers = [a for a in self._live("render") if a.ready and a.load < IN_FLIGHT]
                scorers = [a for a in self._live("score") if a.ready]
                if not workers or (self.split and not scorers):
                    return
                if not queue:
                    nxt = next(upcoming, None) if more else None
                    if nxt is None:
                        more = False
                        return
                    s, shard = nxt
                    batches = job.batches(shard)
                    ranges[s], results[s] = shard, [None] * len(batches)
                    queue.extend((s, b, idx) for b, idx in enumerate(batches))
                w = min(workers, key=lambda a: a.load)
                s, b, idx = queue.popleft()
                scorer = None
                if self.split:
                    scorer = scorers[turn % len(scorers)]
                    turn += 1
                    ref = scorer.handle.score.remote(w.handle.render.remote(idx))
                else:
                    ref = w.handle.batch.remote(idx)
                inflight[ref] = (s, b, idx, w, scorer)
                w.load += 1
                report.peak_in_flight = max(report.peak_in_flight, len(inflight))

        def note() -> dict[str, str]:
            parts = []
            if report.redone:
                parts.append(f"{report.redone} batch{'es' if report.redone != 1 else ''} redone "
                             f"({report.lost} Ray worker{'s' if report.lost != 1 else ''} lost)")
            parts += report.notes
            return {"note": "; ".join(parts)} if parts else {}

        submit()
        while inflight or queue or more:
            if time.monotonic() - self.checked >= 1.0:  # replacements, and nodes that joined
                self.checked = time.monotonic()
                self._grow()
            waiting = list(inflight) + list(self.starting)
            if not waiting:
                raise EngineError("every Ray worker of this run was lost and none can be started; the cluster has "
                                  f"{int(self.ray.cluster_resources().get('CPU', 0))} CPUs; run the same command "
                                  "again to resume")
            # short waits, so that Ctrl-C reaches the driver at once and joining nodes are seen
            done, _ = self.ray.wait(waiting, num_returns=1, timeout=1.0)
            if not done:
                continue
            ref = done[0]
            if ref in self.starting:
                self._started(ref)
                submit()
                continue
            s, b, idx, w, scorer = inflight.pop(ref)
            w.load -= 1
            try:
                result = self.ray.get(ref)
            except self.ray.exceptions.RayError as exc:
                if not self._is_lost(exc):
                    self._get(ref)  # our code failed on the worker: one line, the run stops
                self._lose(getattr(exc, "cause", None) or exc, w, scorer)
                tries = self.tries[(s, b)] = self.tries.get((s, b), 0) + 1
                if tries > self.engine.max_retries:
                    raise EngineError(f"a batch (samples {int(idx[0])}-{int(idx[-1])}) lost its Ray worker "
                                      f"{tries} times: {_last_error_line(str(exc))}; run the same command again "
                                      "to resume") from None
                report.redone += 1
                queue.appendleft((s, b, idx))
                self.checked = 0.0  # ask for a replacement at once
                submit()
                tally.add(0, **note())
                continue
            results[s][b] = result
            report.batches += 1
            report.by_node[w.node] = report.by_node.get(w.node, 0) + 1
            submit()
            tally.add(len(result["indices"]), **note())
            if all(part is not None for part in results[s]):
                yield assemble(ranges.pop(s), results.pop(s))

    def stop(self) -> None:
        """Cancel what is in flight (an interrupted run: not retried) and end the actors."""
        for ref in self.inflight:
            try:
                self.ray.cancel(ref)
            except Exception:  # noqa: BLE001 - done already
                pass
        for a in self.actors:
            try:
                self.ray.kill(a.handle, no_restart=True)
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
