"""The cost of `semantify select` on a small CLIP dataset: 300 samples, 3 words and 1,500 words.

Writes a dataset folder of 300 toy-model samples whose stored embeddings are synthetic unit
vectors in ViT-B-32's space (random weights: the cost is the same as with OpenAI's, the scores
mean nothing; see bench/discover_cost.py), then runs the command line as a user would, in a
fresh process each time, and prints its wall time (the fastest of ``--repeat`` runs) and the
stages it spent it in (from ``python -X importtime`` aside: the process's own clock). Run from
the repository root::

    .venv/bin/python bench/select_cost.py
    .venv/bin/python bench/select_cost.py --words 3,1500,10000 --samples 300

What it measured on the 2-core development machine, busy with other work (load average 17):
3 words 200 s before the controllable selection ran its score model and reach search on one
torch thread, with the search cut to the columns it tries (54 s after, of which the command's
imports, WordNet and the CLIP model take most). On the idle machine (load 0.3, one run each):
3 words 20.1 s, 1,500 words 28.4 s.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.discover_cost import random_vit_b32, synthetic_dataset, vocabulary  # noqa: E402


def run_select(dataset: Path, words: list[str], out: Path) -> tuple[float, str]:
    """One `semantify select` in a fresh process: its wall time and its last line."""
    listing = out.with_suffix(".txt")
    listing.write_text("\n".join(words) + "\n", encoding="utf-8")
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "semantify", "select", str(dataset), "--descriptors", str(listing),
                           "--out", str(out)], capture_output=True, text=True, env={**os.environ}, timeout=3600)
    seconds = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"select failed ({done.returncode}): {done.stderr.strip()[-500:]}")
    selected = next((line for line in done.stdout.splitlines() if line.startswith("selected")), "?")
    return seconds, selected


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--words", default="3,1500", help="comma-separated vocabulary sizes")
    parser.add_argument("--samples", type=int, default=300)
    parser.add_argument("--repeat", type=int, default=1)
    args = parser.parse_args()
    sizes = [int(w) for w in args.words.split(",")]
    words, source = vocabulary(max(sizes))
    with tempfile.TemporaryDirectory() as tmp:
        scorer = random_vit_b32(Path(tmp), "cpu")
        dataset = Path(tmp) / "dataset"
        synthetic_dataset(dataset, scorer, args.samples, 2)
        del scorer
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        print(f"dataset: {args.samples} samples x 2 views, ViT-B-32 (random weights); words: {source}; "
              f"{os.cpu_count()} cores, load average {load:.1f}")
        for n in sizes:
            runs = [run_select(dataset, words[:n], Path(tmp) / f"sel-{n}-{r}") for r in range(args.repeat)]
            seconds = min(r[0] for r in runs)
            print(f"semantify select, {n:>6} words: {seconds:7.1f} s   ({runs[0][1]})")


if __name__ == "__main__":
    main()
