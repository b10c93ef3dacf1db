"""Where the test suite's CPU goes: the README's test command, run once, with every process it
starts sampled from /proc and its CPU seconds added up by kind (Linux only).

The kinds: the pytest process and its xdist workers (the tests' own work), headless Chromium (the
browser tests' pages, WebGL in software), Ray's workers (the actors: each imports torch and
builds the model), Ray's own processes (GCS, raylets, agents), ``semantify`` processes the tests
start, and the rest. Processes that were running before the run are left out. A process that
ends between two samples loses what it used since the last one (at most ``--every`` seconds of
each); the machine's busy time over the run (``/proc/stat``) is printed beside the sum to show it.

    .venv/bin/python bench/suite_cpu.py [--every 0.5] [PYTEST ARGS...]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from semantify.nets import process_times  # noqa: E402 - after the checkout is on the path


def kind_of(cmdline: str) -> str:
    """The kind of a process, from its command line."""
    if "chrom" in cmdline:
        return "chromium"
    if cmdline.startswith("ray::") or "default_worker.py" in cmdline:
        return "ray workers"
    if any(s in cmdline for s in ("gcs_server", "raylet", "/ray/", "bin/ray ")):
        return "ray processes"
    if "-m semantify" in cmdline or "bin/semantify" in cmdline:
        return "semantify processes"
    if "pytest" in cmdline or "execnet" in cmdline or "exec(eval(sys.stdin.readline()))" in cmdline:
        return "pytest and its workers"
    return "other"


def _cmdline(pid: str) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""


def machine_busy() -> float:
    """CPU seconds the whole machine spent busy since boot (not idle, not waiting for I/O)."""
    with open("/proc/stat") as f:
        values = [int(v) for v in f.readline().split()[1:]]
    return (sum(values) - values[3] - values[4]) / os.sysconf("SC_CLK_TCK")


class Sampler:
    """Adds up the CPU seconds of every process that started after it did, by :func:`kind_of`."""

    def __init__(self, every: float):
        self.every = every
        self.before = {p for p in os.listdir("/proc") if p.isdigit()}
        self.seen: dict[str, list] = {}  # pid -> [kind, CPU seconds counted, start time]
        self.total: Counter[str] = Counter()
        self.count: Counter[str] = Counter()
        self.done = threading.Event()

    def sample(self) -> None:
        for pid in os.listdir("/proc"):
            if not pid.isdigit() or pid in self.before:  # this process is in it too
                continue
            now = process_times(pid)
            if now is None:
                continue
            cpu, started = now
            entry = self.seen.get(pid)
            if entry is None or entry[2] != started:  # new, or a pid used again
                command = _cmdline(pid)
                if not command:  # not yet exec'd or already a zombie: next time
                    continue
                entry = self.seen[pid] = [kind_of(command), 0.0, started]
                self.count[entry[0]] += 1
            self.total[entry[0]] += cpu - entry[1]
            entry[1] = cpu

    def run(self) -> None:
        while not self.done.wait(self.every):
            self.sample()
        self.sample()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--every", type=float, default=0.5, help="seconds between samples")
    known, pytest_args = ap.parse_known_args()
    if not known.every > 0:
        sys.exit(f"error: --every {known.every:g}: give the seconds between samples, more than 0 (e.g. 0.5)")
    if not os.path.isdir("/proc/self"):
        sys.exit("error: this bench reads /proc: run it on Linux")
    sampler = Sampler(known.every)
    thread = threading.Thread(target=sampler.run, daemon=True)
    busy0, t0 = machine_busy(), time.perf_counter()
    thread.start()
    result = subprocess.run([sys.executable, "-m", "pytest", "-q", *pytest_args], cwd=ROOT)
    sampler.done.set()
    thread.join()
    wall, busy = time.perf_counter() - t0, machine_busy() - busy0
    counted = sum(sampler.total.values())
    print(f"\nsuite: exit {result.returncode}, {wall:.1f} s wall on {os.cpu_count()} cores "
          f"({wall * (os.cpu_count() or 1):.0f} CPU seconds available)")
    print(f"machine busy {busy:.1f} CPU s; counted in the suite's processes {counted:.1f} CPU s")
    print(f"{'kind':<24} {'processes':>9} {'CPU s':>8} {'share':>6}")
    for kind, seconds in sampler.total.most_common():
        print(f"{kind:<24} {sampler.count[kind]:>9} {seconds:>8.1f} {seconds / max(counted, 1e-9):>6.0%}")
    sys.exit(result.returncode)


if __name__ == "__main__":
    main()
