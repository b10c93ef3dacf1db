"""The cost of `semantify select` on a small CLIP dataset: 300 samples, 3 words and 1,500 words.

Writes a dataset folder of 300 toy-model samples whose stored embeddings are synthetic unit
vectors in ViT-B-32's space (random weights: the cost is the same as with OpenAI's, the scores
mean nothing; see bench/discover_cost.py), then runs the command line as a user would, in a
fresh process each time: first with words never embedded before, then the same words again
(their text embeddings kept, so no CLIP model is built), and with ``--before DIR`` another
checkout of semantify in between, on the same dataset and the same load. It prints the wall
time and the CPU time (user + system: a busy machine inflates it less) of each, the fastest of
``--repeat`` runs, and whether every run wrote the same ``selection.json``. Run from the
repository root::

    .venv/bin/python bench/select_cost.py
    .venv/bin/python bench/select_cost.py --words 3,1500,10000 --samples 300
    git archive OLD | tar -x -C /tmp/old && .venv/bin/python bench/select_cost.py --repeat 3 --before /tmp/old

What it measured on the 2-core development machine, busy with other work (load average 17):
3 words 200 s before the controllable selection ran its score model and reach search on one
torch thread, with the search cut to the columns it tries (54 s after, of which the command's
imports, WordNet and the CLIP model take most). On the idle machine (load 0.3, one run each):
3 words 20.1 s, 1,500 words 28.4 s.

Then (issue 21) WordNet's index became lazy (3.3 s to open, now 0.16 s), text embeddings are
kept, and small products, the cluster plot's SVD and a few words' text pass run on one thread
(all of them when the cores are taken). Measured with ``--repeat 3 --before`` (the commit
before), on the 2-core machine busy with other work (load average 6 to 10 during the runs), wall
and CPU seconds, the same ``selection.json`` (and plots) every time:

| words | before | first time | again (kept embeddings) |
|---|---|---|---|
| 3 | 28.5 s (16.8 s CPU) | 17.7 s (11.6 s CPU) | 11.4 s (7.5 s CPU) |
| 1,500 | 70.6 s (38.9 s CPU) | 27.0 s (24.7 s CPU) | 16.5 s (15.4 s CPU) |

An earlier run at load 4.6 gave 3 words 17.8 s before, 12.1 s first, 9.3 s again. What is left
of the 3 words' 7.5 s: the imports (torch 2 s, torch._dynamo 1.5 s, which Adam imports on first
use, scikit-learn 1.5 s), K-means, the score model and the reach search (about 1 s each), the
plots.

Then (issue 21, the last part) the program skips the interpreter's teardown once a command is
done (1.1-1.3 s after torch, open_clip and scikit-learn), CLIP is built without drawing the random
weights its load overwrites (0.5 s of ViT-B-32's build) and the weights' sha256 is read on a
thread beside the build (0.5 s). Measured with ``--words 3,1500 --repeat 2 --before`` (the commit
before) on the idle machine (load average 0.6), the same ``selection.json`` every time:

| words | before | first time | again (kept embeddings) |
|---|---|---|---|
| 3 | 10.6 s (10.9 s CPU) | 7.8 s (8.6 s CPU) | 6.3 s (6.5 s CPU) |
| 1,500 | 25.2 s (28.5 s CPU) | 18.8 s (22.4 s CPU) | 15.5 s (15.8 s CPU) |

What the first 3-word run's 7.8 s holds: the imports (torch 1.5 s, open_clip 1.8 s of which
torchvision and torch._dynamo 1.3 s, scikit-learn 1.1 s, matplotlib 0.6 s), building ViT-B-32 and
loading its weights 0.7 s, K-means 0.4 s, the score model and the reach search 1.3 s, the plots.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.discover_cost import random_vit_b32, synthetic_dataset, vocabulary  # noqa: E402


def run_select(dataset: Path, listing: Path, out: Path, cache: Path, code: Path | None = None) -> tuple[float, float, str]:
    """One `semantify select` of the words in ``listing`` in a fresh process (text embeddings
    kept in ``cache``; ``code``: the semantify checkout to run, default this one): its wall time,
    its CPU time (user + system, which a busy machine inflates less) and its "selected" line."""
    env = {**os.environ, "SEMANTIFY_TEXT_CACHE": str(cache)}
    if code is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(code), *[p for p in env.get("PYTHONPATH", "").split(os.pathsep)
                                                          if p and Path(p).resolve() != ROOT]])
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "semantify", "select", str(dataset), "--descriptors", str(listing),
                           "--out", str(out)], capture_output=True, text=True, env=env, timeout=3600,
                          cwd=code or ROOT)
    seconds = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode != 0:
        raise SystemExit(f"select failed ({done.returncode}): {done.stderr.strip()[-500:]}")
    selected = next((line for line in done.stdout.splitlines() if line.startswith("selected")), "?")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return seconds, cpu, selected


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--words", default="3,1500", help="comma-separated vocabulary sizes")
    parser.add_argument("--samples", type=int, default=300)
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--before", type=Path, default=None,
                        help="another semantify checkout (e.g. `git archive` of an older commit) run between "
                             "these runs on the same dataset, for a comparison on the same load")
    args = parser.parse_args()
    sizes = [int(w) for w in args.words.split(",")]
    words, source = vocabulary(max(sizes))
    kinds = (["before"] if args.before else []) + ["first", "again"]
    with tempfile.TemporaryDirectory() as tmp:
        scorer = random_vit_b32(Path(tmp), "cpu")
        dataset = Path(tmp) / "dataset"
        synthetic_dataset(dataset, scorer, args.samples, 2)
        del scorer
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        print(f"dataset: {args.samples} samples x 2 views, ViT-B-32 (random weights); words: {source}; "
              f"{os.cpu_count()} cores, load average {load:.1f}")
        for n in sizes:
            listing = Path(tmp) / f"words-{n}.txt"
            listing.write_text("\n".join(words[:n]) + "\n", encoding="utf-8")
            runs: dict[str, list] = {kind: [] for kind in kinds}
            for r in range(args.repeat):  # interleaved, so that each kind meets the same load
                for kind in kinds:  # the older code, then words never embedded before, then the same again
                    # the older code keeps its own embeddings: the first run of this code embeds anew
                    cache = Path(tmp) / (f"text-embeddings-{n}-{r}" + ("-before" if kind == "before" else ""))
                    out = Path(tmp) / f"sel-{n}-{kind}-{r}"
                    runs[kind].append((*run_select(dataset, listing, out, cache, args.before if kind == "before" else None),
                                       out))
            for kind in kinds:
                wall, cpu = min(x[0] for x in runs[kind]), min(x[1] for x in runs[kind])
                print(f"semantify select, {n:>6} words, {kind:>6}: {wall:7.1f} s wall, {cpu:6.1f} s CPU   "
                      f"({runs[kind][0][2]})")
            reports = {(out / "selection.json").read_bytes() for kind in kinds for *_, out in runs[kind]}
            print(f"    selection.json the same every time: {'yes' if len(reports) == 1 else 'NO'}")
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        print(f"load average at the end: {load:.1f}")


if __name__ == "__main__":
    main()
