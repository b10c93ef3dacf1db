"""Scale: Ray's overhead on one machine, and the memory of select + train at 100K and 1M samples.

Part ``ray``: the same generation (2,000 toy samples, soft renderer, two views, a tiny random
open_clip config at the render size; no CLIP weights are needed) run locally (every batch on one
torch thread, as in every engine) and then on a local Ray instance started for the run (its
start, the workers' imports and model builds included), in one process. Prints both wall times,
the ratio (target: Ray within 1.3x of local) and whether the two folders are byte-identical.

Part ``memory``: for 100,000 and 1,000,000 samples, a synthetic dataset written straight as
shards (toy coefficients; two views of 512-d unit embeddings, the size of ViT-B-32's; see
``tests/fixtures/scale.py``), then ``select`` (20 candidate descriptors) and ``train`` (one
epoch: memory does not depend on the epoch count) in a fresh process, as ``fit-model`` runs
them. Prints the peak resident memory (VmHWM) after selection and after training, the
process's memory before it read the dataset, and how the peak grows per sample, next to the
size of the embeddings it never holds whole. Part ``cluster``: local against a cluster of three nodes on this machine
(:class:`ray.cluster_utils.Cluster`: a head and two worker nodes, one CPU each, a temporary
folder each), for two runs: 20,000 toy samples (soft renderer, two views, the tiny CLIP) and
200,000 toy samples scored by ``measure``. Each run is a fresh driver process; it prints both
wall times and their ratio, the driver's peak resident memory (VmHWM), the object store's peak
(the pages its shared-memory file, one per node, was ever given: a high-water mark), the most
batches in flight, and whether the folders are byte-identical.

Run from the repository root::

    .venv/bin/python bench/scale.py                 # every part (about an hour on 2 busy cores)
    .venv/bin/python bench/scale.py --part ray --samples 2000
    .venv/bin/python bench/scale.py --part memory --sizes 100000,1000000
    .venv/bin/python bench/scale.py --part cluster --toy-samples 20000 --measure-samples 200000
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

WORDS = ["tall", "short", "fat", "thin", "muscular", "broad shoulders", "narrow waist", "long legs",
         "short legs", "big belly", "wide hips", "slim", "stocky", "petite", "lanky", "curvy",
         "athletic", "heavy", "small", "large"]


def folder_files(path: Path) -> dict[str, bytes]:
    return {p.relative_to(path).as_posix(): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def part_ray(args, tmp: Path) -> None:
    import os

    import semantify
    from semantify.data.engines import get_engine
    from semantify.data.generate import generate_dataset
    from tests.fixtures.clip import make_tiny_clip

    tiny = make_tiny_clip(tmp / "clip", image_size=args.size)
    model = semantify.get_model("toy")
    settings = {"samples": args.samples, "size": args.size, "views": "front,side", "batch_size": 32}

    def scorer():
        return semantify.get_scorer("clip", model=tiny.model, weights=tiny.weights, device="cpu")

    t0 = time.perf_counter()
    generate_dataset(tmp / "local", model, scorer=scorer(), **settings)
    local = time.perf_counter() - t0
    print(f"  (local run: {local:.1f} s)", flush=True)
    t0 = time.perf_counter()
    generate_dataset(tmp / "ray", model, scorer=scorer(), engine=get_engine("ray"), **settings)
    on_ray = time.perf_counter() - t0
    cpus = os.cpu_count()
    print(f"generation of {args.samples} toy samples ({args.size} px, 2 views, soft renderer, tiny CLIP):")
    print(f"  local engine (every batch on one torch thread) {local:7.1f} s ({args.samples / local:.1f} samples/s)")
    print(f"  ray engine (local Ray, {cpus} CPUs)             {on_ray:7.1f} s ({args.samples / on_ray:.1f} samples/s), "
          "its start and the workers' set-up included")
    print(f"  ratio ray / local: {on_ray / local:.2f}x (target <= 1.30x)")
    print(f"  files byte-identical: {folder_files(tmp / 'local') == folder_files(tmp / 'ray')}")


def child(dataset: str, bundle: str) -> None:
    """In a fresh process: select then train on ``dataset``; print JSON with the peaks."""
    import matplotlib.pyplot  # noqa: F401 - what every run imports, before the baseline
    import open_clip  # noqa: F401
    import sklearn.cluster  # noqa: F401
    import torch  # noqa: F401

    from semantify.data.dataset import open_dataset
    from semantify.interfaces import DescriptorSet
    from semantify.pipeline import run_selection, run_training

    out: dict[str, float] = {"before_mib": rss("VmRSS")}
    ds = open_dataset(dataset)
    t0 = time.perf_counter()
    result = run_selection(ds, DescriptorSet("bench", tuple(WORDS)), use_wordnet=False)
    result.write(Path(bundle).parent / "selection")
    out.update(select_s=time.perf_counter() - t0, select_peak_mib=rss("VmHWM"), selected=result.selected,
               fitted_on=result.report["clusters"]["fitted_on"])
    t0 = time.perf_counter()
    run_training(ds, result.selected, bundle, epochs=1, batch_size=256, lr=1e-3)
    out.update(train_s=time.perf_counter() - t0, peak_mib=rss("VmHWM"),
               embeddings_mib=ds.column("embeddings").nbytes / 2**20)
    print("RESULT " + json.dumps(out))


def rss(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def part_memory(args, tmp: Path) -> None:
    from tests.fixtures.scale import make_wide_clip, write_synthetic_dataset

    clip = make_wide_clip(tmp / "clip", embed_dim=512)
    rows = []
    for n in [int(x) for x in args.sizes.split(",")]:
        folder = tmp / f"ds-{n}"
        t0 = time.perf_counter()
        write_synthetic_dataset(folder, n, clip)
        written = time.perf_counter() - t0
        proc = subprocess.run([sys.executable, __file__, "--child", str(folder), str(tmp / f"run-{n}" / "bundle")],
                              capture_output=True, text=True, cwd=ROOT)
        line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")), None)
        if proc.returncode != 0 or line is None:
            sys.exit(f"select + train on {n} samples failed:\n{proc.stderr[-3000:]}")
        r = json.loads(line[len("RESULT "):])
        r.update(samples=n, write_s=written)
        rows.append(r)
        shutil.rmtree(folder, ignore_errors=True)
        print(f"{n:>9,} samples: wrote shards in {written:.0f} s; embeddings {r['embeddings_mib']:,.0f} MiB on disk; "
              f"before reading {r['before_mib']:,.0f} MiB; peak after select {r['select_peak_mib']:,.0f} MiB "
              f"({r['select_s']:.0f} s, K-means on {r['fitted_on']:,}); peak after train {r['peak_mib']:,.0f} MiB "
              f"({r['train_s']:.0f} s, 1 epoch)", flush=True)
    if len(rows) >= 2:
        a, b = rows[0], rows[-1]
        per_sample = (b["peak_mib"] - a["peak_mib"]) * 2**20 / (b["samples"] - a["samples"])
        emb_per_sample = b["embeddings_mib"] * 2**20 / b["samples"]
        print(f"growth: peak {a['peak_mib']:,.0f} -> {b['peak_mib']:,.0f} MiB for {b['samples'] / a['samples']:.0f}x "
              f"the samples: {per_sample:,.0f} bytes per extra sample (the embeddings are {emb_per_sample:,.0f} "
              f"bytes a sample); ratio of peaks {b['peak_mib'] / a['peak_mib']:.2f}x; "
              f"1M within 24 GiB: {b['peak_mib'] < 24 * 1024 if b['samples'] >= 1_000_000 else 'not measured'}")


def generate_child(spec: str) -> None:
    """In a fresh process: one generate run as ``spec`` (JSON) says; print JSON with its wall
    time, the process's memory before the run and its peak, and a Ray run's report."""
    import dataclasses

    import torch  # noqa: F401 - imported before the baseline, as every run imports it

    import semantify
    import semantify.data.engines.work  # noqa: F401
    import semantify.scoring.measure  # noqa: F401
    from semantify.data.engines import get_engine
    from semantify.data.generate import generate_dataset

    spec = json.loads(spec)
    model = semantify.get_model("toy")
    scorer = semantify.get_scorer("clip", model=spec["clip"][0], weights=spec["clip"][1], device="cpu") \
        if spec["clip"] else "measure"
    engine = get_engine("ray", address=spec["address"]) if spec["address"] else get_engine("local")
    before = rss("VmRSS")
    t0 = time.perf_counter()
    generate_dataset(spec["out"], model, scorer=scorer, engine=engine, **spec["settings"])
    out = {"seconds": time.perf_counter() - t0, "before_mib": before, "peak_mib": rss("VmHWM")}
    if spec["address"]:
        out["report"] = dataclasses.asdict(engine.report)
    print("RESULT " + json.dumps(out))


def plasma_mib(node) -> float:
    """MiB its object store's shared-memory file was ever given (tmpfs allocates a page when it
    is first written and keeps it): the object store's high-water mark on that node."""
    import glob
    import os

    total = 0
    for proc in node.all_processes.get("raylet", []):
        for fd in glob.glob(f"/proc/{proc.process.pid}/fd/*"):
            try:
                if "plasma" in os.readlink(fd):
                    total += os.stat(fd).st_blocks * 512
            except OSError:
                continue
    return total / 2**20


def part_cluster(args, tmp: Path) -> None:
    import os

    from ray.cluster_utils import Cluster

    from tests.fixtures.clip import make_tiny_clip

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    tiny = make_tiny_clip(tmp / "clip", image_size=args.toy_size)
    runs = [("toy", args.toy_samples, [tiny.model, tiny.weights],
             {"samples": args.toy_samples, "size": args.toy_size, "views": "front,side", "batch_size": 32}),
            ("measure", args.measure_samples, None,
             {"samples": args.measure_samples, "size": 32, "renderer": None, "batch_size": 256})]
    for name, samples, clip, settings in runs:
        if not samples:
            continue

        def run(engine: str, address: str | None = None, name=name, clip=clip, settings=settings) -> dict:
            spec = {"out": str(tmp / f"{name}-{engine}"), "clip": clip, "address": address, "settings": settings}
            proc = subprocess.run([sys.executable, __file__, "--generate", json.dumps(spec)], capture_output=True,
                                  text=True, cwd=ROOT)
            line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")), None)
            if proc.returncode != 0 or line is None:
                sys.exit(f"{name} on {engine} failed:\n{proc.stderr[-3000:]}")
            return json.loads(line[len("RESULT "):])

        local = run("local")
        print(f"  ({name}: local run {local['seconds']:.1f} s)", flush=True)
        root = Path(tempfile.mkdtemp(prefix="sem-bench-", dir="/tmp"))  # short: Ray's socket paths
        cluster = Cluster(enable_token_auth=False)
        try:
            nodes = [cluster.add_node(num_cpus=1, temp_dir=str(root / n), object_store_memory=256 << 20,
                                      **({"include_dashboard": False} if n == "head" else {}))
                     for n in ("head", "a", "b")]
            cluster.wait_for_nodes()
            on_ray = run("cluster", cluster.address)
            store = [plasma_mib(n) for n in nodes]
        finally:
            cluster.shutdown()
            shutil.rmtree(root, ignore_errors=True)
        same = folder_files(tmp / f"{name}-local") == folder_files(tmp / f"{name}-cluster")
        report = on_ray["report"]
        what = "toy samples (soft renderer, 2 views, tiny CLIP)" if clip else "toy samples scored by measure"
        print(f"{samples:,} {what}:")
        print(f"  local engine                {local['seconds']:7.1f} s ({samples / local['seconds']:.1f} samples/s); "
              f"driver peak {local['peak_mib']:,.0f} MiB (before the run {local['before_mib']:,.0f})")
        print(f"  3-node cluster (1 CPU each) {on_ray['seconds']:7.1f} s ({samples / on_ray['seconds']:.1f} samples/s), "
              f"its start excluded, the workers' set-up included; driver peak {on_ray['peak_mib']:,.0f} MiB "
              f"(before the run {on_ray['before_mib']:,.0f})")
        print(f"  ratio cluster / local: {on_ray['seconds'] / local['seconds']:.2f}x; object store peak "
              f"{sum(store):,.1f} MiB over the 3 nodes ({', '.join(f'{m:.1f}' for m in store)}); at most "
              f"{report['peak_in_flight']} batches in flight; batches per node {sorted(report['by_node'].values())}")
        print(f"  files byte-identical: {same}", flush=True)
        shutil.rmtree(tmp / f"{name}-local", ignore_errors=True)
        shutil.rmtree(tmp / f"{name}-cluster", ignore_errors=True)


def main() -> None:
    if len(sys.argv) == 4 and sys.argv[1] == "--child":
        child(sys.argv[2], sys.argv[3])
        return
    if len(sys.argv) == 3 and sys.argv[1] == "--generate":
        generate_child(sys.argv[2])
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", choices=("ray", "memory", "cluster", "all"), default="all")
    ap.add_argument("--samples", type=int, default=2000, help="toy samples generated by each engine")
    ap.add_argument("--size", type=int, default=128, help="render size (px) of the Ray part")
    ap.add_argument("--sizes", default="100000,1000000", help="dataset sizes of the memory part")
    ap.add_argument("--toy-samples", type=int, default=20000, help="toy samples with CLIP of the cluster part")
    ap.add_argument("--toy-size", type=int, default=64, help="render size (px) of the cluster part's toy run")
    ap.add_argument("--measure-samples", type=int, default=200000, help="measure-scored samples of the cluster part")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="semantify-scale-") as t:
        tmp = Path(t)
        if args.part in ("ray", "all"):
            part_ray(args, tmp)
        if args.part in ("memory", "all"):
            part_memory(args, tmp)
        if args.part in ("cluster", "all"):
            part_cluster(args, tmp)


if __name__ == "__main__":
    main()
