"""Memory per browser tab of ``semantify sliders`` (one page per tab, the default).

Starts the real command (``python -m semantify sliders BUNDLE``) in a process of its own, opens
one tab (websocket clients that speak viser's protocol, ``tests/fixtures/viser_tabs.py``), then
``--tabs`` more, each moving its first slider once, and reads the server's resident memory
(``VmRSS`` of ``/proc/PID/status``) after each step; prints the growth per added tab. Then every
tab closes, and the server's memory is read again (freed sessions go back to Python's
allocator, which keeps most of it rather than returning it to the system), and once more with
as many new tabs.

    .venv/bin/python bench/slider_sessions.py --toy             # the tests' toy bundle (1,842 vertices)
    .venv/bin/python bench/slider_sessions.py --anny            # the tests' Anny bundle (13,718 vertices)
    .venv/bin/python bench/slider_sessions.py runs/anny/bundle  # any bundle
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # the tests' tab client and fixtures' bundle recipes


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def settled(tab, seconds: float = 1.0) -> None:
    """Until nothing has reached the tab for ``seconds`` (its page built, its exact body shown)."""
    while time.monotonic() - tab.last_message < seconds:
        time.sleep(0.05)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bundle", nargs="?", type=Path)
    parser.add_argument("--toy", action="store_true", help="the tests' toy bundle")
    parser.add_argument("--anny", action="store_true", help="the tests' Anny bundle")
    parser.add_argument("--tabs", type=int, default=30)
    args = parser.parse_args()
    from tests.fixtures.viser_tabs import Tabs

    work = Path(tempfile.mkdtemp(prefix="slider-sessions-"))
    if args.toy:
        from tests.fixtures.apps import make_toy_bundle

        bundle = make_toy_bundle(work / "toy-bundle", {"tall": 0, "broad shoulders": 1, "wide hips": 2,
                                                       "big belly": 3}).path
    elif args.anny:
        from tests.fixtures.anny import make_anny_bundle

        bundle = make_anny_bundle(work)
    else:
        bundle = args.bundle
    port = free_port()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    server = subprocess.Popen([sys.executable, "-m", "semantify", "sliders", str(bundle), "--port", str(port),
                               "--max-clients", str(args.tabs + 1), "--save-dir", str(work / "saves")],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    tabs = Tabs()
    try:
        server.stdout.readline()  # "sliders for ... at http://...": serving
        url = f"http://127.0.0.1:{port}"
        first, = tabs.open(url, 1)
        first.wait(lambda: any(e["type"] == "GuiSliderMessage" for e in first.gui.values()), "its sliders")
        settled(first)
        label = next(e["label"] for e in first.gui.values() if e["type"] == "GuiSliderMessage")
        one = rss_mb(server.pid)
        print(f"bundle {bundle}: the server with one tab: {one:.1f} MB")
        rest = tabs.open(url, args.tabs)
        for tab in rest:
            tab.wait(lambda t=tab: t.has_slider(label), "its sliders")
        for tab in rest:
            settled(tab, 0.2)
        opened = rss_mb(server.pid)
        slider = first.slider(label)
        for i, tab in enumerate(rest):  # each tab asks for its own body
            tab.set_slider(label, slider["min"] + (i + 1) / (args.tabs + 2) * (slider["max"] - slider["min"]))
        for tab in rest:
            settled(tab, 0.3)
        moved = rss_mb(server.pid)
        print(f"{args.tabs} more tabs: {opened:.1f} MB, {(opened - one) / args.tabs * 1024:.0f} kB per tab; "
              f"after each moved its slider: {moved:.1f} MB, {(moved - one) / args.tabs * 1024:.0f} kB per tab")
        for tab in rest:
            tab.close()
        time.sleep(2.0)
        closed = rss_mb(server.pid)
        again = tabs.open(url, args.tabs)
        for tab in again:
            tab.wait(lambda t=tab: t.has_slider(label), "its sliders")
        for tab in again:
            settled(tab, 0.2)
        print(f"after those tabs closed: {closed:.1f} MB; with {args.tabs} new tabs: {rss_mb(server.pid):.1f} MB")
    finally:
        tabs.close()
        server.terminate()
        server.wait(30)


if __name__ == "__main__":
    main()
