"""What the sliders page's lighting costs a browser that renders WebGL in software: the CPU seconds
headless Chromium (SwiftShader, as on a machine without a GPU) spends on ``semantify sliders``'
page with ``--lighting full`` (viser's environment map and shadows) and ``--lighting plain``.

For each lighting, in turn (``--rounds`` times, interleaved): a sliders server on an Anny bundle
(``--anny-bundle``, default ``runs/anny/bundle`` when the README's main job has run, else a
small one trained here), a fresh tab on its page, and Chromium's CPU over the first
``--seconds`` (the page loads, the body is drawn) and over the next ``--seconds`` with nothing
moving (viser redraws once a second). Prints each figure per round, the medians, and plain's
share of full's.

    .venv/bin/python bench/page_lighting.py [--seconds 20] [--rounds 2] [--anny-bundle DIR]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.slider_latency import free_port  # noqa: E402 - after the checkout is on the path
from bench.suite_cpu import _cmdline, kind_of  # noqa: E402
from bench.web_page import anny_bundle, browser  # noqa: E402
from semantify.nets import process_times  # noqa: E402


def chromium_cpu(before: set[str]) -> dict[str, float]:
    """CPU seconds of each Chromium process that was not running at the start (pid -> seconds)."""
    out = {}
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or pid in before or kind_of(_cmdline(pid)) != "chromium":
            continue
        times = process_times(pid)
        if times is not None:
            out[pid] = times[0]
    return out


def used(start: dict[str, float], end: dict[str, float]) -> float:
    """CPU seconds spent between two :func:`chromium_cpu` readings (a process new since: all its own)."""
    return sum(cpu - start.get(pid, 0.0) for pid, cpu in end.items())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="length of each of the two phases")
    ap.add_argument("--rounds", type=int, default=2, help="times each lighting is measured")
    ap.add_argument("--anny-bundle", default=None, help="an Anny bundle folder (default: the README's main job's)")
    args = ap.parse_args()
    if args.seconds <= 0 or args.rounds < 1:
        sys.exit("error: --seconds must be above 0 and --rounds at least 1")

    from semantify.apps.sliders import LIGHTINGS, SlidersApp

    before = {p for p in os.listdir("/proc") if p.isdigit()}
    figures: dict[str, list[tuple[float, float]]] = {lighting: [] for lighting in LIGHTINGS}
    with tempfile.TemporaryDirectory(prefix="semantify-bench-") as work:
        bundle = anny_bundle(args.anny_bundle, Path(work))
        driver = browser()
        try:
            for round_ in range(args.rounds):
                for lighting in LIGHTINGS:
                    app = SlidersApp([bundle], port=free_port(), lighting=lighting, save_dir=Path(work) / "exports")
                    app.start()
                    try:
                        start = chromium_cpu(before)
                        driver.get(app.url)
                        time.sleep(args.seconds)
                        loaded = chromium_cpu(before)
                        time.sleep(args.seconds)
                        idle = chromium_cpu(before)
                        figures[lighting].append((used(start, loaded), used(loaded, idle)))
                        print(f"round {round_ + 1}, {lighting:5s}: load {figures[lighting][-1][0]:5.1f} CPU s, "
                              f"idle {figures[lighting][-1][1]:5.1f} CPU s", flush=True)
                    finally:
                        driver.get("about:blank")
                        app.stop()
        finally:
            driver.quit()
    median = {k: np.median(np.asarray(v), axis=0) for k, v in figures.items()}
    print(f"\nChromium's CPU seconds (median of {args.rounds}), {args.seconds:g} s each:")
    print(f"{'lighting':9s} {'load':>7s} {'idle':>7s}")
    for lighting, (load, idle) in median.items():
        print(f"{lighting:9s} {load:7.1f} {idle:7.1f}")
    (full_load, full_idle), (plain_load, plain_idle) = median["full"], median["plain"]
    print(f"plain / full: load {plain_load / full_load:.2f}, idle {plain_idle / full_idle:.2f}")


if __name__ == "__main__":
    main()
