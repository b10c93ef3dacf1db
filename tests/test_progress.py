"""Progress: every stage reports through one type, ``progress(done, total, **info)``, and the
user sees it at once in a terminal, as periodic plain lines in a log file, with no warning about a
GPU driver on a machine that has none."""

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
    # a line every 0.1 s: 48 Anny bodies measured four at a time take about a second here, and
    # a quicker machine still prints several lines before the run ends (the log is read as often)
    with open(out, "w") as o, open(err, "w") as e:
        proc = subprocess.Popen(args, stdout=o, stderr=e, env=cli_env(SEMANTIFY_PROGRESS_SECONDS="0.1"))
        seen_while_running: list[str] = []
        deadline = time.monotonic() + 600
        while proc.poll() is None and time.monotonic() < deadline:
            seen_while_running = err.read_text().splitlines()
            time.sleep(0.02)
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


def test_evaluation_reports_each_stage_to_one_progress_to_its_end(toy_app_bundle):
    from semantify.evaluation.evaluate import evaluate_bundle
    from semantify.mapping.bundle import load_bundle

    seen = []
    evaluate_bundle(load_bundle(toy_app_bundle.path), targets=2, steps=3, recover=False, fidelity=False,
                    progress=lambda done, total, **info: seen.append((info["stage"], done, total)))
    stages = list(dict.fromkeys(stage for stage, _, _ in seen))
    assert stages == ["expressiveness: descriptors", "expressiveness: raw"]
    for stage in stages:
        counts = [(done, total) for s, done, total in seen if s == stage]
        assert counts[-1][0] == counts[-1][1] > 0 and [d for d, _ in counts] == sorted(d for d, _ in counts)


def test_training_reports_each_epoch_with_its_losses():
    import numpy as np

    from semantify.mapping.mapper import train_mapper

    rng = np.random.default_rng(0)
    coefficients = rng.standard_normal((200, 3)).astype(np.float32)
    seen = []
    train_mapper(coefficients * 2.0, coefficients, hidden=(8,), epochs=3, batch_size=50, lr=1e-3, seed=0,
                 progress=lambda done, total, **losses: seen.append((done, total, sorted(losses))))
    assert [(d, t) for d, t, _ in seen] == [(1, 3), (2, 3), (3, 3)]
    assert all({"train_loss", "val_loss"} <= set(keys) for _, _, keys in seen)


def test_fit_model_reports_the_samples_and_every_epoch_to_its_stages(tmp_path):
    from semantify.data.settings import GenerationSettings
    from semantify.pipeline import FitProgress, fit_model

    class Seen(FitProgress):
        def __init__(self):
            self.samples, self.epochs = [], []

        def generating(self, done, total, /, **info):
            self.samples.append((done, total))

        def training(self, epoch, epochs, /, **losses):
            self.epochs.append((epoch, epochs, sorted(losses)))

    seen = Seen()
    settings = GenerationSettings(model="toy", scorer="measure", samples=60, size=32, views="front")
    fit_model(tmp_path / "run", settings, method="paper", consistency=False, epochs=3, use_wordnet=False,
              k_range="2..3", hidden=(8,), progress=seen)
    assert seen.samples[0] == (0, 60) and seen.samples[-1] == (60, 60)
    assert [(e, n) for e, n, _ in seen.epochs] == [(1, 3), (2, 3), (3, 3)]
    assert all(keys == ["train_loss", "val_loss"] for _, _, keys in seen.epochs)
