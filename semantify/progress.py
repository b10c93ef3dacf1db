"""How long work says how far it has got: one type (:data:`Progress`) and one helper
(:class:`Tally`), used by every stage; the command line draws them as bars.

``progress(done, total, **info)`` is called as work advances: ``done`` of ``total`` units
(samples, epochs, meshes, words, photos). ``info`` says more where there is more to say: an
epoch's losses (``val_loss=...``), the ``stage`` of a task of several (``stage="fidelity"``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

#: ``progress(done, total, **info)``
Progress = Callable[..., None]


class Tally:
    """Counts the units of one task and tells ``progress`` (when there is one) after each step.

    ``Tally(progress, total, done)``; :meth:`add` after a step of ``n`` units, :meth:`set` when
    the count is known; ``info`` given here goes with every report (``stage="fidelity"``).
    """

    def __init__(self, progress: Progress | None, total: int, done: int = 0, **info: Any):
        self.progress, self.total, self.done, self.info = progress, int(total), int(done), info

    def set(self, done: int, /, **info: Any) -> None:
        self.done = int(done)
        if self.progress is not None:
            self.progress(self.done, self.total, **self.info, **info)

    def add(self, n: int = 1, /, **info: Any) -> None:
        self.set(self.done + int(n), **info)

    def part(self, offset: int) -> Progress:
        """A progress for a part of the task that counts its own units from 0: reported as
        ``offset`` + its count, out of the whole task's total (one bar over several phases)."""

        def report(done: int, _total: int, /, **info: Any) -> None:
            self.set(offset + done, **info)

        return report


def in_stage(progress: Progress | None, stage: str) -> Progress | None:
    """``progress`` for one stage of a task of several: reports carry ``stage=stage``."""
    if progress is None:
        return None
    return lambda done, total, **info: progress(done, total, stage=stage, **info)


#: ``status(message)``: a step of a task whose length is not known has started (a spinner's text)
Status = Callable[[str], None]
