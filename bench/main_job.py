"""Where the README's main job spends its time: `semantify fit-model` on Anny's adults, stage by stage.

Runs the README's first command (``fit-model --plugin anny --model-option population=adults
--scorer measure --include height``) into a temporary folder, per checkout:

- as a user runs it, in a fresh process (``python -m semantify``): its wall time, start-up and
  exit included (``--repeat N`` times, interleaved with the other checkout's; the fastest counts:
  on a shared 2-core machine the same run varies by a third);
- in this process with the pipeline's stages timed: generation (sampling, Anny's vertices,
  measuring), the selection, the score model's fits, the slider ranges, the mapper's training
  (its first half, the rescoring rounds on real meshes, the rest), the evaluation and the bundle.
  Stage times are inclusive (a stage's time holds the stages it calls) and summed over calls.

With ``--before DIR`` (another checkout of semantify, e.g. ``git archive OLD | tar -x -C DIR``)
the same runs are made with that code first, on the same machine and load, and the bundles'
``mapper.safetensors`` and the datasets' files are compared byte for byte. Run from the
repository root on an idle machine (two jobs on 2 cores slow each other several-fold)::

    .venv/bin/python bench/main_job.py
    .venv/bin/python bench/main_job.py --before /tmp/old --repeat 2
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import importlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COMMAND = ["fit-model", "--plugin", "anny", "--model-option", "population=adults", "--scorer", "measure",
           "--include", "height"]
#: (module, attribute, label): what is timed in-process, outermost first
STAGES = [
    ("semantify.data.generate", "generate", "dataset (sample, vertices, measure)"),
    ("semantify.pipeline", "run_selection", "selection"),
    ("semantify.selection.surrogate", "fit_surrogate", "  score model fits (all of them)"),
    ("semantify.selection.controllable", "slider_ranges", "slider ranges"),
    ("semantify.mapping.consistency", "train_consistent", "mapper training (with rounds)"),
    ("semantify.mapping.mapper", "fit_network", "  mapper epochs"),
    ("semantify.data.rescore", "MeshScorer.rescore", "  rescoring rounds' meshes"),
    ("semantify.pipeline", "reach_bodies", "reachable points: bodies drawn"),
    ("semantify.pipeline", "reachable_points", "reachable points: scored"),
    ("semantify.pipeline", "evaluate", "evaluation"),
    ("semantify.mapping.bundle", "save_bundle", "bundle written"),
]


def _timed(totals: dict, label: str, fn, returns_work: bool = False):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            out = fn(*args, **kwargs)
        finally:
            totals[label][0] += time.perf_counter() - t0
            totals[label][1] += 1
        if returns_work:  # rescore() returns the function that does the work: timed under its own label
            return _timed(totals, label + " ", out)
        return out

    return wrapper


def staged_run(out: Path) -> dict:
    """The main job in this process with its stages timed: ``{label: [seconds, calls]}``."""
    totals: dict = defaultdict(lambda: [0.0, 0])
    for module, attr, label in STAGES:
        owner = importlib.import_module(module)
        *path, name = attr.split(".")
        for part in path:
            owner = getattr(owner, part)
        setattr(owner, name, _timed(totals, label, getattr(owner, name), returns_work=attr == "MeshScorer.rescore"))
    from semantify.cli import main

    sys.argv = ["semantify", *COMMAND, "--out", str(out)]
    t0 = time.perf_counter()
    try:
        main()
    except SystemExit as exc:
        if exc.code:
            raise
    totals["whole job, in process"] = [time.perf_counter() - t0, 1]
    calls = totals.pop("  rescoring rounds' meshes ", None)  # the returned functions' time is the rescoring
    if calls is not None:
        totals["  rescoring rounds' meshes"] = [calls[0], calls[1]]
    return dict(totals)


def settle(below: float = 0.6, most: float = 240.0) -> float:
    """Wait (at most ``most`` seconds) for the 1-minute load average to fall below ``below``; the
    load it starts at. A run right after another starts with the load of the last (the job
    measures on one thread when the cores look taken), so each run waits for the cores first."""
    t0 = time.perf_counter()
    while os.getloadavg()[0] >= below and time.perf_counter() - t0 < most:
        time.sleep(5)
    return os.getloadavg()[0]


def _env(code: Path) -> dict:
    paths = [str(code), *[str(p) for p in sorted(code.glob("plugins/*")) if p.is_dir()]]
    return {**os.environ, "PYTHONPATH": os.pathsep.join(paths)}


def fresh_run(code: Path, out: Path) -> float:
    """The main job as a user runs it, in a new process of ``code``'s semantify: its wall time."""
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "semantify", *COMMAND, "--out", str(out)], cwd=code, env=_env(code),
                          capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"fit-model failed ({done.returncode}): {done.stderr.strip()[-800:]}")
    return seconds


def digests(out: Path) -> dict[str, str]:
    """sha256 of the dataset's files and the bundle's mapper weights."""
    files = sorted((out / "dataset").rglob("*")) + [out / "bundle" / "mapper.safetensors"]
    return {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files if p.is_file()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--before", type=Path, default=None, help="another semantify checkout, run first")
    parser.add_argument("--repeat", type=int, default=1, help="fresh runs per checkout, interleaved (the fastest counts)")
    parser.add_argument("--no-stages", action="store_true", help="only the fresh runs")
    parser.add_argument("--keep", type=Path, default=None,
                        help="copy each checkout's first fresh run (dataset and bundle) to KEEP/before, KEEP/now, "
                             "e.g. for `semantify evaluate KEEP/now/bundle`")
    parser.add_argument("--staged-only", action="store_true", help=argparse.SUPPRESS)  # the child run of a checkout
    parser.add_argument("--out", type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.staged_only:  # in a child process whose import path is the checkout measured
        print(json.dumps(staged_run(args.out)))
        return
    if args.keep is not None and args.keep.exists() and any(args.keep.iterdir()):
        raise SystemExit(f"--keep {args.keep}: the folder is not empty; choose another or remove it")
    load = os.getloadavg()[0]
    print(f"`semantify {' '.join(COMMAND)}`: {os.cpu_count()} cores, load average {load:.1f}")
    codes = ([("before", args.before.resolve())] if args.before else []) + [("now", ROOT)]
    walls: dict[str, list[float]] = {name: [] for name, _ in codes}
    files: dict[str, dict[str, str]] = {}
    stages: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeat):  # interleaved, so that each checkout meets the same machine
            for name, code in codes:
                start_load = settle()
                walls[name].append(fresh_run(code, Path(tmp) / f"{name}-fresh-{r}"))
                print(f"{name}, run {r + 1}: {walls[name][-1]:.1f} s (started at load average {start_load:.1f})")
                files.setdefault(name, digests(Path(tmp) / f"{name}-fresh-{r}"))
                if args.keep is not None and r == 0:
                    shutil.copytree(Path(tmp) / f"{name}-fresh-{r}", args.keep / name, symlinks=True)
                if digests(Path(tmp) / f"{name}-fresh-{r}") != files[name]:
                    print(f"    NOTE: {name}'s runs did not write the same files")
        if not args.no_stages:
            for name, code in codes:
                start_load = settle()
                child = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--staged-only", "--out",
                                        str(Path(tmp) / f"{name}-staged")], cwd=code, env=_env(code),
                                       capture_output=True, text=True)
                if child.returncode != 0:
                    raise SystemExit(f"the staged run failed: {child.stderr.strip()[-800:]}")
                stages[name] = json.loads(child.stdout.strip().splitlines()[-1])
                same = digests(Path(tmp) / f"{name}-staged") == files[name]
                print(f"{name}, staged run (started at load average {start_load:.1f}): "
                      f"the same files as its fresh runs: {'yes' if same else 'NO'}")
    print(f"\n{'stage':44s}" + "".join(f"{n:>16s}" for n, _ in codes))
    print(f"{'whole job, fresh process (fastest)':44s}" + "".join(f"{min(walls[n]):14.1f} s" for n, _ in codes))
    if stages:
        for label in [label for *_, label in STAGES] + ["whole job, in process"]:
            row = [stages[n].get(label) for n, _ in codes]
            print(f"{label:44s}" + "".join(f"{r[0]:14.1f} s" if r else f"{'-':>16s}" for r in row)
                  + (f"   ({row[-1][1]} calls)" if row[-1] and row[-1][1] > 1 else ""))
    if args.before:
        before, now = files["before"], files["now"]
        same_data = {k: v for k, v in before.items() if k.startswith("dataset")} == \
                    {k: v for k, v in now.items() if k.startswith("dataset")}
        same_mapper = before.get("bundle/mapper.safetensors") == now.get("bundle/mapper.safetensors")
        print(f"\nbefore and now: dataset files {'identical' if same_data else 'DIFFERENT'}, "
              f"mapper.safetensors {'identical' if same_mapper else 'different'}; "
              f"whole job {min(walls['before']) / min(walls['now']):.2f}x faster (fastest runs)")
    print(f"load average at the end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
