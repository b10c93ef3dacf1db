"""Peak memory and time of descriptor selection with many candidate words, measured in one run.

Each size runs in its own process (peak RSS is per process). Scores are synthetic but shaped
like CLIP's: ``N`` samples with unit embeddings in a ``dim``-dimensional space, ``K`` word
vectors, score = 100 x cosine, so words correlate as their vectors do. Prints, per ``K``: the
peak resident memory of the process, the memory of the inputs alone, the seconds taken, how
many words were kept, and the ratio of peak memory to the K x K correlation matrix (float64).
The report (``selection.json``) and its plots are written too, as ``semantify select`` does.

    .venv/bin/python bench/selection_memory.py --sizes 1000,10000 --samples 3000
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = """
import json, resource, sys, time
import numpy as np
sys.path.insert(0, sys.argv[4])
from semantify.selection.select import select_descriptors
k, n, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
rng = np.random.default_rng(0)
dim = 64
emb = rng.normal(size=(n, 2, dim)).astype(np.float32)
emb /= np.linalg.norm(emb, axis=-1, keepdims=True)
words = rng.normal(size=(k, dim)).astype(np.float32)
words /= np.linalg.norm(words, axis=-1, keepdims=True)
scores = (100.0 * emb.mean(1) @ words.T).astype(np.float32)
names = [f"word{i}" for i in range(k)]
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t0 = time.perf_counter()
result = select_descriptors(scores, names, emb, use_wordnet=False, k_range=(2, 6))
files = result.write(out)
seconds = time.perf_counter() - t0
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"k": k, "peak_mb": peak / 1024, "inputs_mb": base / 1024, "seconds": seconds,
                  "kept": len(result.selected), "report_mb": __import__("os").path.getsize(files["selection.json"]) / 2**20}))
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1000,10000", help="comma-separated candidate counts")
    parser.add_argument("--samples", type=int, default=3000)
    parser.add_argument("--root", default=str(ROOT), help="the source tree to measure (e.g. an older checkout)")
    args = parser.parse_args()
    print(f"descriptor selection, {args.samples} samples, 2 views (peak RSS per process)")
    print(f"{'words':>7} {'peak MB':>9} {'inputs MB':>10} {'seconds':>8} {'kept':>5} {'report MB':>10} {'peak / KxK':>11}")
    for k in (int(x) for x in args.sizes.split(",")):
        with tempfile.TemporaryDirectory() as tmp:
            out = subprocess.run([sys.executable, "-c", CHILD, str(k), str(args.samples), tmp, args.root],
                                 capture_output=True, text=True)
        if out.returncode != 0:
            print(f"{k:>7} failed: {out.stderr.strip().splitlines()[-1] if out.stderr.strip() else out.returncode}")
            continue
        r = json.loads(out.stdout.strip().splitlines()[-1])
        kxk = k * k * 8 / 2**20
        print(f"{k:>7} {r['peak_mb']:>9.0f} {r['inputs_mb']:>10.0f} {r['seconds']:>8.1f} {r['kept']:>5} "
              f"{r['report_mb']:>10.1f} {r['peak_mb'] / kxk:>11.2f}")


if __name__ == "__main__":
    main()
