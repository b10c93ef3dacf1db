"""Consistency training before and after issue 18, on every model we can run here: the slider
box (settings drawn uniformly over it, weight 20, 2 rounds scored for real) against the
reachable region (settings drawn over the bodies the model makes, weight 3000, 4 rounds; the
default), each judged as `semantify evaluate` judges a bundle: the sweeps through the defaults
and the responses from 50 reachable starting bodies.

Models: the toy (3,000 samples), the synthetic SMPL-X and SMAL files the tests write (the
official formats, random blend shapes; 2,000 samples each) with the `measure` scorer and the
descriptors the controllable selection keeps, and optionally a dataset folder of your own (for
example the README main job's, `--dataset runs/anny/dataset --descriptors "height,build index"`).
Run from the repository root::

    .venv/bin/python bench/reach_training.py
    .venv/bin/python bench/reach_training.py --dataset runs/anny/dataset --descriptors "height,build index"

It prints one row per model and design; the figures are in docs/selection.md.
"""

from __future__ import annotations

import argparse
import functools
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

#: the design before issue 18, as train_consistent's options and the pipeline's region switch
BEFORE = {"weight": 20.0, "rounds": 2, "region": False}


def train_and_judge(dataset, words: list[str], out: Path, before: bool, seed: int, starts: int,
                    model_path: str | None = None) -> dict:
    """Train a bundle from ``dataset`` on ``words`` with one design; its fidelity report."""
    import semantify.mapping.consistency as consistency
    import semantify.pipeline as pipeline
    from semantify.evaluation.fidelity import bundle_fidelity
    from semantify.mapping.bundle import load_bundle

    original, region = consistency.train_consistent, pipeline.CONSISTENCY_REGION
    try:
        if before:
            consistency.train_consistent = functools.partial(original, weight=BEFORE["weight"], rounds=BEFORE["rounds"])
            pipeline.CONSISTENCY_REGION = BEFORE["region"]
        t0 = time.perf_counter()
        path, _ = pipeline.run_training(dataset, words, out, seed=seed, overwrite=True, model_path=model_path)
        seconds = time.perf_counter() - t0
    finally:
        consistency.train_consistent, pipeline.CONSISTENCY_REGION = original, region
    report = bundle_fidelity(load_bundle(path, model_path), starts=starts, seed=seed)
    report["training_seconds"] = seconds
    return report


def row(name: str, design: str, words: list[str], report: dict) -> str:
    s, st = report["summary"], report["starts"]
    sl = st["sliders"]
    own = "/".join(f"{sl[w]['own_median']:.2f}" for w in words)
    p5 = "/".join(f"{sl[w]['own_p5']:.2f}" for w in words)
    cross = "/".join(f"{sl[w]['cross_p95']:.2f}" for w in words)
    met = all(st["targets_met"].values())
    return (f"| {name} | {design} | {', '.join(words)} | {s['own_slope_min']:.2f}-{s['own_slope_max']:.2f} | "
            f"{s['max_abs_cross']:.2f} | {own} | {p5} | {cross} | {100 * st['consistency_error_mean']:.1f}% / "
            f"{100 * st['consistency_error_p95']:.1f}% | {'yes' if met else 'no'} | {report['training_seconds']:.0f} s |")


def synthetic(tmp: Path, plugin: str, samples: int, seed: int):
    """A measure-scored dataset of the synthetic official-format files of ``plugin``, and
    the folder of those files."""
    from semantify.data.generate import generate
    from tests.fixtures.modelfiles import write_smal, write_smplx

    files = tmp / f"{plugin}-files"
    (write_smplx if plugin == "smplx" else write_smal)(files)
    data = generate(tmp / plugin, model=plugin, scorer="measure", samples=samples, seed=seed, model_path=str(files))
    return data, str(files)


def selected(dataset, seed: int) -> list[str]:
    """What the controllable selection keeps on ``dataset`` (its whole vocabulary as candidates)."""
    from semantify.pipeline import default_descriptor_set, run_selection

    return list(run_selection(dataset, default_descriptor_set(dataset), use_wordnet=False, seed=seed).selected)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", help="also a dataset folder of your own")
    parser.add_argument("--descriptors", help="its descriptors, comma-separated (default: the selection's)")
    parser.add_argument("--models", default="toy,smplx,smal", help="of toy, smplx, smal (empty: none)")
    parser.add_argument("--starts", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    from semantify.data.dataset import open_dataset
    from semantify.data.generate import generate

    print("| model | design | sliders | sweep own slopes | sweep max abs cross | own median (from starts) | own p5 | "
          "cross p95 | consistency mean / p95 | all start targets | training |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sets = []
        for name in [m for m in args.models.split(",") if m]:
            if name == "toy":
                data, files = generate(tmp / "toy", model="toy", scorer="measure", samples=3000, seed=args.seed), None
            else:
                data, files = synthetic(tmp, name, 2000, args.seed)
            sets.append((name, data, selected(data, args.seed), files))
        if args.dataset:
            data = open_dataset(args.dataset)
            words = args.descriptors.split(",") if args.descriptors else selected(data, args.seed)
            sets.append((data.manifest["model"]["name"], data, words, None))
        for name, data, words, files in sets:
            for before in (True, False):
                report = train_and_judge(data, words, tmp / f"{name}-{before}", before, args.seed, args.starts, files)
                print(row(name, "box (before)" if before else "reachable region (after)", words, report), flush=True)


if __name__ == "__main__":
    main()
