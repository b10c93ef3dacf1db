"""Dataset generation throughput: the pipeline against its own stages, measured in one run.

For each renderer (``soft``, ``pyrender``) and CLIP (a tiny random open_clip config, and the
ViT-B-32 architecture with random weights: the real cost, meaningless scores) it prints, on the
same batches:

- render only: the first stage as the pipeline runs it (sample, vertices, render);
- encode only: the second stage on those renders (CLIP's image tower);
- pipeline: ``generate`` end to end (every file written) with the stages overlapped (the local
  engine: this thread renders batch i+1 while a second thread encodes batch i);
- no overlap: the same, one batch after the other (``LocalEngine(overlap=False)``);
- pipeline / slower stage: the target is at least 0.9 (issue 20);
- pipe CPU: the pipeline's CPU seconds over those of the two stages alone (what it does beyond
  them: sampling the framing, the files, the queue; steadier than wall time on a shared machine);
- 2 cores: how much of a second core the machine gave just before the row (the speed of each of
  two single-thread processes at once against one alone: 1.00 on two free cores, 0.50 when other
  jobs leave one), which bounds what overlapping two stages can gain.

With ``--repeat N`` each figure is the best of N runs, interleaved (on a machine shared with other
jobs a single run moves by 15%).

Every stage runs on one torch thread, as generation does. It also prints how much each stage
holds Python's GIL (how late a thread that sleeps 2 ms wakes beside it, against an idle
process): the reason two threads of one process are enough to overlap them. ``--descriptors``
adds the cost of scoring 30 descriptors against 3 from stored embeddings, and against the
original per-descriptor CLIP passes. The load average is printed with every row (the figures
are only comparable on a machine whose load did not change). Run from the repository root::

    .venv/bin/python bench/dataset_throughput.py                 # toy model, 192 samples, ~5 min on 2 cores
    .venv/bin/python bench/dataset_throughput.py --plugin anny --renderers pyrender --clips ViT-B-32
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def build_clip(name: str, args, tmp: Path):
    """(scorer, label): the tiny config, or an open_clip architecture with random weights
    (``--clip-weights``: real ones)."""
    import semantify

    if name == "tiny":
        from tests.fixtures.clip import make_tiny_clip

        tiny = make_tiny_clip(tmp / "tiny-clip", image_size=args.size)
        s = semantify.get_scorer("clip", model=tiny.model, weights=tiny.weights, device=args.device,
                                 precision=args.precision)
        return s, f"tiny config ({args.size} px, random)"
    if args.clip_weights:
        s = semantify.get_scorer("clip", model=name, weights=args.clip_weights, device=args.device,
                                 precision=args.precision)
        return s, f"{name} ({Path(args.clip_weights).name})"
    import open_clip
    import torch
    from safetensors.torch import save_file

    cfg = open_clip.get_model_config(name)
    config = tmp / f"{name}-random.json"
    config.write_text(json.dumps(cfg))
    torch.manual_seed(0)
    weights = tmp / f"{name}-random.safetensors"
    save_file({k: v.contiguous() for k, v in open_clip.CLIP(**cfg).state_dict().items()}, str(weights))
    s = semantify.get_scorer("clip", model=str(config), weights=str(weights), quick_gelu=False, device=args.device,
                             precision=args.precision)
    return s, f"{name} (random weights)"


def load() -> str:
    return " ".join(f"{x:.1f}" for x in os.getloadavg())


#: CPU seconds (every thread of this process) of the last :func:`timed` call
CPU = [0.0]


def timed(fn, *args, **kwargs):
    """``fn``'s result and wall seconds (its CPU seconds in :data:`CPU`)."""
    t, c = time.perf_counter(), time.process_time()
    out = fn(*args, **kwargs)
    CPU[0] = time.process_time() - c
    return out, time.perf_counter() - t


def _spin(count: int = 20_000_000) -> float:
    t = time.perf_counter()
    total = 0
    for i in range(count):
        total += i
    return time.perf_counter() - t


def _spin_into(queue) -> None:
    queue.put(_spin())


def two_cores() -> float:
    """How much of two cores this machine gives now: the speed of each of two single-thread
    processes running at once, against one alone (1.0 on two free cores, 0.5 when other jobs
    leave one). Overlapping two stages cannot gain more than this allows."""
    import multiprocessing as mp

    alone = _spin()
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    procs = [ctx.Process(target=_spin_into, args=(queue,)) for _ in range(2)]
    for proc in procs:
        proc.start()
    both = max(queue.get(), queue.get())
    for proc in procs:
        proc.join()
    return alone / both


def gil_probe(fn, *args) -> float:
    """Mean ms by which a thread sleeping 2 ms at a time wakes late while ``fn`` runs (the GIL
    held by ``fn``'s thread delays it; an idle process gives the baseline)."""
    stop, late = threading.Event(), []

    def probe():
        while not stop.is_set():
            t = time.perf_counter()
            time.sleep(0.002)
            late.append(time.perf_counter() - t - 0.002)

    thread = threading.Thread(target=probe)
    thread.start()
    try:
        fn(*args)
    finally:
        stop.set()
        thread.join()
    return 1000 * float(np.mean(late)) if late else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plugin", default="toy", help="model (toy, anny...)")
    ap.add_argument("--samples", type=int, default=192)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--renderers", default="soft,pyrender")
    ap.add_argument("--clips", default="tiny,ViT-B-32", help="tiny and/or open_clip architecture names")
    ap.add_argument("--views", default="front,side")
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--clip-weights", default=None, help="real weights for the architecture rows (default: random)")
    ap.add_argument("--device", default=None)
    ap.add_argument("--precision", default="float32", help="auto, float32, bfloat16 or float16")
    ap.add_argument("--repeat", type=int, default=1, help="every figure the best of this many runs (interleaved)")
    ap.add_argument("--descriptors", action="store_true", help="also time descriptor scoring (stored embeddings)")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="semantify-bench-"))  # the datasets and a 0.6 GB ViT-B-32: removed at the end
    try:
        run_all(args, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def run_all(args, tmp: Path) -> None:
    import semantify
    from semantify.errors import RendererError

    model = semantify.get_model(args.plugin)
    n, bs = args.samples, args.batch_size
    run = {"samples": n, "batch_size": bs, "views": args.views, "size": args.size, "shard_size": n}
    clips = [build_clip(name.strip(), args, tmp) for name in args.clips.split(",") if name.strip()]
    idle = gil_probe(time.sleep, 2)
    print(f"model {args.plugin}, {n} samples x {len(args.views.split(','))} views at {args.size} px, batch {bs}; "
          f"every stage on one torch thread; device {clips[0][0].device}, precision {clips[0][0].precision}")
    print(f"load average at the start: {load()}; two single-thread processes at once each run at {two_cores():.2f} "
          f"of one alone (1.00: two free cores); a sleeping thread wakes {idle:.2f} ms late in an idle process")
    print(f"{'renderer':<22} {'CLIP':<28} {'render only':>12} {'encode only':>12} {'pipeline':>10} "
          f"{'no overlap':>11} {'pipe/slower':>12} {'no overlap/slower':>18} {'pipe CPU':>10} {'2 cores':>8}  load")
    notes, last = [], None
    for rname in [r.strip() for r in args.renderers.split(",") if r.strip()]:
        try:
            renderer = semantify.get_renderer(rname)
        except RendererError as exc:
            print(f"{rname}: skipped ({exc})")
            continue
        stage: dict = {}  # the renders and their time: the same for every CLIP
        with renderer:
            warm_up(model, renderer, clips, args)
            for scorer, label in clips:
                last = row(model, renderer, rname, scorer, label, tmp / f"{rname}-{label.split()[0]}", run, stage, notes,
                           args.repeat)
    for line in notes:
        print("GIL: " + line)
    print(f"load average at the end: {load()}; two single-thread processes at once each run at {two_cores():.2f} "
          "of one alone")
    if args.descriptors and last is not None:
        descriptor_costs(*last, args)


def warm_up(model, renderer, clips, args) -> None:
    """The first GL context, the first kernels of each CLIP: not timed."""
    from semantify.render import model_cameras

    space = model.default_space
    verts = model.vertices_array(**{space: model.spaces[space].sampler.sample(np.arange(2), 0)})
    images = renderer.render(verts, model.faces, model_cameras(model, args.views), args.size, model.vertex_colors)
    for scorer, _ in clips:
        scorer.embed_samples(images=images)


def row(model, renderer, rname, scorer, label, out, run, stage, notes, repeat):
    """One row: the pipeline overlapped, the stages alone on its batches, the pipeline without overlap."""
    from semantify.data.engines.base import Job
    from semantify.data.engines.local import LocalEngine
    from semantify.data.engines.work import BatchWork, batch_threads
    from semantify.data.generate import generate_dataset
    from semantify.data.settings import GenerationSettings

    n = run["samples"]
    capacity = two_cores()
    t_pipe, t_encode, t_seq, cpu = [], [], [], {"pipe": [], "encode": []}
    for k in range(repeat):  # interleaved: a change of the machine's load touches every figure alike
        ds, t = timed(generate_dataset, out / f"on{k}", model, renderer=renderer, scorer=scorer,
                      engine=LocalEngine(overlap=True), **run)
        t_pipe.append(t)
        cpu["pipe"].append(CPU[0])
        job = Job(manifest=ds.manifest, settings=GenerationSettings.of_parts(model, scorer, renderer, **run),
                  renderer=renderer.reference(), image_rows=frozenset())
        work = BatchWork(job, model, renderer, scorer)
        batches = job.batches(range(n))

        def render(some, work=work):
            return [work.render(b) for b in some]

        def encode(some, work=work):
            return [work.score(r) for r in some]

        with batch_threads():
            if len(stage.get("seconds", ())) <= k:  # the same renders for every CLIP
                stage["rendered"], t = timed(render, batches)
                stage.setdefault("seconds", []).append(t)
                stage.setdefault("cpu", []).append(CPU[0])
            t_encode.append(timed(encode, stage["rendered"])[1])
            cpu["encode"].append(CPU[0])
        t_seq.append(timed(generate_dataset, out / f"off{k}", model, renderer=renderer, scorer=scorer,
                           engine=LocalEngine(overlap=False), **run)[1])
    with batch_threads():
        if "gil" not in stage:
            device = getattr(renderer, "device", "")
            stage["gil"] = gil_probe(render, batches[:2])
            notes.append(f"{rname}{' (' + renderer.platform + ', ' + device + ')' if device else ''}: a sleeping "
                         f"thread wakes {stage['gil']:.2f} ms late beside rendering")
        notes.append(f"{label}: a sleeping thread wakes {gil_probe(encode, stage['rendered'][:2]):.2f} ms late "
                     "beside encoding")
    out = out / "on0"
    t_pipe, t_encode, t_seq, t_render = min(t_pipe), min(t_encode), min(t_seq), min(stage["seconds"])
    same = all((out / f.name).read_bytes() == f.read_bytes() for f in (out.parent / "off0").iterdir() if f.is_file())
    slower = max(t_render, t_encode)
    extra = min(cpu["pipe"]) / (min(stage["cpu"]) + min(cpu["encode"])) - 1
    print(f"{rname:<22} {label:<28} {n / t_render:>10.1f}/s {n / t_encode:>10.1f}/s {n / t_pipe:>8.1f}/s "
          f"{n / t_seq:>9.1f}/s {slower / t_pipe:>12.2f} {slower / t_seq:>18.2f} {100 * extra:>+9.1f}% "
          f"{capacity:>8.2f}  {load()}"
          + ("" if same else "  FILES DIFFER"), flush=True)
    return ds, scorer, stage["rendered"]


def descriptor_costs(ds, scorer, rendered, args) -> None:
    """Scoring 3 and 30 descriptors from stored embeddings against the original public code's
    per-descriptor CLIP pass (every image encoded again for every descriptor)."""
    words = [f"descriptor {i}" for i in range(30)]
    ds.scores(words[:1], scorer=scorer)  # the text tower warm
    _, t3 = timed(ds.scores, words[:3], scorer=scorer)
    _, t30 = timed(ds.scores, words, scorer=scorer)
    flat = np.concatenate([r["images"] for r in rendered]).reshape(-1, args.size, args.size, 3)
    _, t_pass = timed(lambda: (scorer.encode_images(flat), scorer.encode_texts(words[:1])))
    print(f"score 3 descriptors from stored embeddings: {1000 * t3:.1f} ms; 30: {1000 * t30:.1f} ms (x{t30 / t3:.2f})")
    print(f"the original per-descriptor CLIP pass: {t_pass:.2f} s each (30: {30 * t_pass:.0f} s); "
          f"stored embeddings are x{30 * t_pass / t30:.0f} faster for 30")


if __name__ == "__main__":
    main()
