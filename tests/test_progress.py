"""Progress a user sees: at once in a terminal, as periodic plain lines in a log file, and no
warning about a GPU driver on a machine that has none."""

from __future__ import annotations

import os
import re
import select
import subprocess
import sys
import time

import pytest

ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


def cli_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "SEMANTIFY_STRICT_PLUGINS"}
    env.update(extra)
    return env


def no_cuda_driver() -> bool:
    from semantify_anny.model import _cuda_driver_loads

    return not _cuda_driver_loads()


def test_a_logged_anny_run_writes_periodic_plain_progress_lines_and_no_gpu_warning(tmp_path):
    pytest.importorskip("anny")
    out, err = tmp_path / "stdout.txt", tmp_path / "stderr.txt"
    args = [sys.executable, "-m", "semantify", "generate", "-p", "anny", "--scorer", "measure", "--samples", "48",
            "--batch-size", "4", "--size", "32", "--out", str(tmp_path / "ds")]
    with open(out, "w") as o, open(err, "w") as e:
        proc = subprocess.Popen(args, stdout=o, stderr=e, env=cli_env(SEMANTIFY_PROGRESS_SECONDS="1"))
        seen_while_running: list[str] = []
        deadline = time.monotonic() + 600
        while proc.poll() is None and time.monotonic() < deadline:
            seen_while_running = err.read_text().splitlines()
            time.sleep(0.2)
        proc.wait(timeout=60)
    assert proc.returncode == 0, err.read_text()
    lines = err.read_text().splitlines()
    counts = [int(m.group(1)) for m in map(re.compile(r"^generating: (\d+)/48 \(").match, lines) if m]
    assert any(line.startswith("generating: ") for line in seen_while_running), \
        "progress reaches the log while the run goes on, not when it ends"
    assert len(set(counts)) >= 2 and counts == sorted(counts) and counts[-1] == 48, lines
    assert "samples/s" in lines[-1] and "elapsed" in lines[-1]
    assert not any("\r" in line or ANSI.search(line) for line in lines), "plain lines: no bar redrawing"
    assert out.read_text().startswith("48 samples in"), "stdout keeps the results only"
    if no_cuda_driver():
        assert "CUDA" not in err.read_text() + out.read_text()


def test_in_a_terminal_something_shows_within_two_seconds(tmp_path):
    pytest.importorskip("anny")
    import pty

    # the interpreter's own start and the command line's imports, measured on this machine
    t = time.monotonic()
    subprocess.run([sys.executable, "-m", "semantify", "--version"], capture_output=True, env=cli_env(), check=True)
    startup = time.monotonic() - t

    master, slave = pty.openpty()
    args = [sys.executable, "-m", "semantify", "generate", "-p", "anny", "--scorer", "measure", "--samples", "16",
            "--batch-size", "8", "--size", "32", "--out", str(tmp_path / "ds")]
    t0 = time.monotonic()
    proc = subprocess.Popen(args, stdin=slave, stdout=slave, stderr=slave, env=cli_env(TERM="xterm", COLUMNS="120"),
                            close_fds=True)
    os.close(slave)
    first = generating = None
    text = b""
    try:
        while time.monotonic() - t0 < 600:
            ready, _, _ = select.select([master], [], [], 0.1)
            if ready:
                try:
                    chunk = os.read(master, 65536)
                except OSError:  # the command ended and closed the terminal
                    break
                if not chunk:
                    break
                now = time.monotonic() - t0
                text += chunk
                if first is None and ANSI.sub("", chunk.decode(errors="replace")).strip():
                    first = now
                if generating is None and b"generating" in text:
                    generating = now
            elif proc.poll() is not None:
                break
    finally:
        proc.wait(timeout=60)
        os.close(master)
    assert proc.returncode == 0, text.decode(errors="replace")
    assert first is not None and generating is not None
    assert first <= startup + 2.0, f"nothing shown for {first:.1f} s (start-up alone {startup:.1f} s)"
    assert "preparing" in ANSI.sub("", text.decode(errors="replace")), "what the wait is for, before the bar"
    assert first < generating, "the spinner shows before the model is built and the bar starts"
