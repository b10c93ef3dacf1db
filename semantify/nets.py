"""Small torch building blocks of the learnt parts: the selection's score model
(:mod:`semantify.selection.surrogate`) and the mapper (:mod:`semantify.mapping.mapper`) are built
and run with these, so the two networks are made the same way."""

from __future__ import annotations

import contextlib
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


def cores_taken() -> bool:
    """Whether the machine's cores are taken by other work: the 1-minute load average is at
    least the cores this process may run on. torch's threads then wait for each other (on the
    2-core development machine at load 7, CLIP's text tower took 15.5 s for 1,500 words on two
    threads and 8.4 s on one, the same embeddings bit for bit), so work that would use them all
    runs on one instead."""
    import os

    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):  # no load average here (Windows): keep every thread
        return False
    cores = usable_cores()
    return cores > 1 and load >= cores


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
