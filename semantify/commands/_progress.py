"""Progress on the command line: rich bars and spinners in a terminal, periodic plain lines
when stderr is a pipe or a file (a log, CI), where rich would show nothing until a bar ends.

Every command shows its progress through :func:`progress_bar` and :func:`status`; both write
to stderr, so stdout keeps only results (tables, JSON, "wrote ..." lines). Not a command
module (its name starts with ``_``), so the CLI does not register it.

Plain lines look like ``generating: 96/3000 (3%) 12.1 samples/s, 8 s elapsed, about 4 min
left``: one every :func:`interval` seconds while a task runs (also while nothing moves, so a
log shows the run is alive) and one when it ends; a spinner's message is a line once it has
lasted an interval. Work quicker than that prints only its last line, so a command that stops
at once on bad input prints its one ``error:`` line alone. ``SEMANTIFY_PROGRESS_SECONDS`` sets
the interval (default 10).
"""

from __future__ import annotations

import os
import sys
import threading
import time
from typing import Any

#: environment variable: seconds between plain progress lines
INTERVAL_ENV = "SEMANTIFY_PROGRESS_SECONDS"
DEFAULT_INTERVAL = 10.0


def interval() -> float:
    """Seconds between plain progress lines (``SEMANTIFY_PROGRESS_SECONDS``, default 10)."""
    try:
        value = float(os.environ.get(INTERVAL_ENV, DEFAULT_INTERVAL))
    except ValueError:
        return DEFAULT_INTERVAL
    return value if value > 0 else DEFAULT_INTERVAL


def interactive() -> bool:
    """Whether progress goes to a terminal (rich draws) or to a pipe/file (plain lines)."""
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):
        return False


def _duration(seconds: float) -> str:
    seconds = max(0.0, seconds)
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


class _Ticker:
    """Calls ``tick`` every :func:`interval` seconds from a daemon thread until stopped."""

    def __init__(self, tick):
        self._tick, self._stop = tick, threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="semantify-progress", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(interval()):
            self._tick()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None


def _write(line: str) -> None:
    try:
        sys.stderr.write(line + "\n")
        sys.stderr.flush()
    except (OSError, ValueError):  # a closed pipe: progress is not worth failing the run for
        pass


class LineProgress:
    """What :func:`progress_bar` gives when stderr is not a terminal: the part of
    :class:`rich.progress.Progress` the commands use (``add_task``, ``update``, ``start``,
    ``stop``, a context manager), printed as plain lines."""

    def __init__(self, unit: str | None = None, disable: bool = False):
        self.unit, self.disable = unit, disable
        self._tasks: dict[int, dict[str, Any]] = {}
        self._lock = threading.Lock()
        self._ticker = _Ticker(self._tick)

    def __enter__(self) -> LineProgress:
        self.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    def start(self) -> None:
        if not self.disable:
            self._ticker.start()

    def stop(self) -> None:
        self._ticker.stop()

    def add_task(self, description: str, total: float | None = None, completed: float = 0,
                 first: float | None = None, t0: float | None = None, **fields: Any) -> int:
        """``first``/``t0``: the count and time the rate is measured from (default: now)."""
        with self._lock:
            task_id = len(self._tasks)
            now = time.monotonic()
            self._tasks[task_id] = {"description": description, "total": total, "completed": completed,
                                    "first": completed if first is None else first, "t0": now if t0 is None else t0,
                                    "fields": fields, "printed": None, "at": now}
        return task_id

    def update(self, task_id: int, *, completed: float | None = None, total: float | None = None,
               advance: float | None = None, description: str | None = None, **fields: Any) -> None:
        with self._lock:
            task = self._tasks[task_id]
            if total is not None:
                task["total"] = total
            if completed is not None:
                task["completed"] = completed
            if advance is not None:
                task["completed"] += advance
            if description is not None:
                task["description"] = description
            task["fields"].update({k: v for k, v in fields.items() if k not in ("first", "t0")})
            finished = task["total"] is not None and task["completed"] >= task["total"]
            if self._state(task) != task["printed"] and (finished or time.monotonic() - task["at"] >= interval()):
                self._print(task)

    def _tick(self) -> None:
        with self._lock:
            for task in self._tasks.values():
                finished = task["total"] is not None and task["completed"] >= task["total"]
                if time.monotonic() - task["at"] >= interval() * 0.99 and not (
                        finished and task["printed"] == self._state(task)):
                    self._print(task)

    @staticmethod
    def _state(task: dict[str, Any]) -> tuple:
        return task["description"], task["completed"], task["total"], tuple(map(str, task["fields"].values()))

    def _print(self, task: dict[str, Any]) -> None:
        task["printed"], task["at"] = self._state(task), time.monotonic()
        if not self.disable:
            _write(self.line(task))

    def line(self, task: dict[str, Any]) -> str:
        done, total = task["completed"], task["total"]
        elapsed = time.monotonic() - task["t0"]
        parts = [f"{task['description']}:"]
        if total:
            parts.append(f"{done:g}/{total:g} ({100.0 * done / total:.0f}%)")
        elif done:
            parts.append(f"{done:g}")
        made = done - task["first"]
        extra = [str(v) for v in task["fields"].values() if str(v)]
        if self.unit and made > 0 and elapsed > 0:
            extra.append(f"{made / elapsed:.1f} {self.unit}/s")
        extra.append(f"{_duration(elapsed)} elapsed")
        if total and 0 < made and done < total and elapsed > 0:
            extra.append(f"about {_duration((total - done) * elapsed / made)} left")
        return " ".join(parts) + " " + ", ".join(extra)


class LineStatus:
    """What :func:`status` gives when stderr is not a terminal: every :func:`interval`
    seconds, the current message with the time it has taken."""

    def __init__(self, message: str):
        self.message, self._t0 = message, time.monotonic()
        self._ticker = _Ticker(lambda: _write(f"{self.message} ({_duration(time.monotonic() - self._t0)} elapsed)"))

    def __enter__(self) -> LineStatus:
        self._ticker.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._ticker.stop()

    def update(self, message: str) -> None:
        if message != self.message:
            self.message, self._t0 = message, time.monotonic()


def progress_bar(*columns: Any, unit: str | None = None, transient: bool = False, disable: bool = False):
    """A :class:`rich.progress.Progress` with these columns on stderr in a terminal, else a
    :class:`LineProgress` (``unit``: what is counted, for its rate, e.g. ``"samples"``)."""
    if not interactive():
        return LineProgress(unit=unit, disable=disable)
    from rich.console import Console
    from rich.progress import Progress

    return Progress(*columns, console=Console(stderr=True), transient=transient, disable=disable)


class _Silent:
    """A status that shows nothing (``status(..., logged=False)`` off a terminal)."""

    def __enter__(self) -> _Silent:
        return self

    def __exit__(self, *exc: Any) -> None:
        pass

    def update(self, message: str) -> None:
        pass


def status(message: str, logged: bool = True):
    """A spinner with ``message`` on stderr in a terminal (``.update(message)`` changes it),
    else a :class:`LineStatus`, or nothing with ``logged=False``: for the wait before a
    command's work starts (building a model), where a check that fails right after it must
    leave its ``error:`` line alone in a log."""
    if not interactive():
        return LineStatus(message) if logged else _Silent()
    from rich.console import Console

    return Console(stderr=True).status(message)
