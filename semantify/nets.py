"""Small torch building blocks of the learnt parts: the selection's score model
(:mod:`semantify.selection.surrogate`) and the mapper (:mod:`semantify.mapping.mapper`) are built
and run with these, so the two networks are made the same way."""

from __future__ import annotations

import contextlib
from collections import deque
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    import torch

#: rows per forward pass when many samples are predicted at once (the validation split of a
#: million samples in one pass would hold ~1 GiB of activations)
FORWARD_ROWS = 65536


def forward_rows(fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """``fn(x)`` computed ``FORWARD_ROWS`` rows at a time (call it under ``torch.no_grad()``)."""
    import torch

    if len(x) <= FORWARD_ROWS:
        return fn(x)
    return torch.cat([fn(x[i : i + FORWARD_ROWS]) for i in range(0, len(x), FORWARD_ROWS)])


@contextlib.contextmanager
def torch_threads(count: int = 1):
    """torch's intra-op threads set to ``count`` for a ``with`` block (then put back). Small
    networks on small batches (the score model, the reach search) run several times faster on
    one thread, and many times faster on a busy machine, than on all cores."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(int(count))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity where the system has one)."""
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


#: the span the 1-minute load average mostly reflects (seconds)
LOAD_WINDOW = 60.0
#: fewer free cores than this (the cores less the load of other work) count as taken
FREE_CORES = 1.0
_own_samples: deque[tuple[float, float]] = deque()


#: worker processes this process started for its own work (their CPU is its own load)
_helpers: set[int] = set()


def add_helper_process(pid: int) -> None:
    """Count a worker process this process started (e.g. the ``measure`` scorer's) as part of its
    own load (:func:`own_load`), so its work does not make :func:`cores_taken` think the machine
    busy with other work."""
    _helpers.add(int(pid))


def remove_helper_process(pid: int) -> None:
    """The worker has stopped (once waited for, its CPU is in the process's children's times)."""
    _helpers.discard(int(pid))


def own_cpu() -> float:
    """CPU seconds of this process, of its children that ended and were waited for, and of its
    live helper processes (:func:`add_helper_process`)."""
    import os
    import time

    t = os.times()
    cpu = time.process_time() + t.children_user + t.children_system
    for pid in tuple(_helpers):
        times = process_times(pid)
        if times is not None:  # None: ended, or no /proc here
            cpu += times[0]
    return cpu


def process_times(pid: int | str = "self") -> tuple[float, int] | None:
    """``(CPU seconds, start time in clock ticks since boot)`` of a process from
    ``/proc/PID/stat``, or None when it has ended or the system has no /proc."""
    import os

    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            fields = f.read().rsplit(b")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK"), int(fields[19])
    except (OSError, ValueError, IndexError):
        return None


def own_load() -> float:
    """This process's own part of the load average: the cores it kept busy (CPU seconds of all
    its threads, and of the worker processes it started, per second) over about the last minute,
    measured from its earlier calls (the first call: since the process started, where the system
    says when that was)."""
    import time

    now, cpu = time.monotonic(), own_cpu()
    samples = _own_samples
    while samples and now - samples[0][0] > LOAD_WINDOW:
        samples.popleft()
    if samples and now - samples[0][0] >= 1.0:
        since, cpu_then = samples[0]
    else:
        since, cpu_then = now - _process_age(), 0.0
    samples.append((now, cpu))
    if now - since < 1.0:
        return 0.0
    rate = (cpu - cpu_then) / (now - since)
    # the load average is a decaying mean: a process that started less than a minute ago weighs
    # in by the part of the minute it has run
    return max(0.0, rate * min(1.0, (now - since) / LOAD_WINDOW))


def _process_age() -> float:
    """Seconds since this process started (0 where the system does not say)."""
    import os

    times = process_times()
    if times is None:
        return 0.0
    try:
        with open("/proc/uptime", "rb") as f:
            uptime = float(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return 0.0
    return max(0.0, uptime - times[1] / os.sysconf("SC_CLK_TCK"))


def cores_taken() -> bool:
    """Whether the machine's cores are taken by other work: fewer than :data:`FREE_CORES` of
    the cores this process may run on are left by the 1-minute load average less this
    process's own part of it (:func:`own_load`: a long job's own threads must not make it
    think the machine busy). torch's threads then wait for each other (on the 2-core
    development machine at load 7, CLIP's text tower took 15.5 s for 1,500 words on two threads
    and 8.4 s on one, the same embeddings bit for bit), so work that would use them all runs on
    one instead."""
    import os

    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):  # no load average here (Windows): keep every thread
        return False
    cores = usable_cores()
    return cores > 1 and cores - max(0.0, load - own_load()) < FREE_CORES


def mlp(inputs: int, hidden: Sequence[int], outputs: int, activation: Any):
    """``nn.Sequential`` of ``Linear`` layers through the ``hidden`` widths, ``activation()``
    after each but the last (state-dict keys ``0.weight``, ``0.bias``, ``2.weight``...)."""
    from torch import nn

    layers: list[nn.Module] = []
    width = int(inputs)
    for h in hidden:
        layers += [nn.Linear(width, int(h)), activation()]
        width = int(h)
    layers.append(nn.Linear(width, int(outputs)))
    return nn.Sequential(*layers)
