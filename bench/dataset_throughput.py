"""Dataset generation throughput, measured in one run on the same renders.

Prints: samples/s of the whole pipeline (sample -> vertices -> render -> encode -> write), the
render-only and encode-only rates on the same samples and batches, the pipeline's overhead over
render + encode (target: under 15%), and the cost of scoring 30 descriptors versus 3 from the
stored embeddings, against the per-descriptor CLIP forward pass the original public code used
(every image encoded again for every descriptor).

Uses real CLIP weights when open_clip has them cached (or ``--clip-weights FILE``), else a tiny
random open_clip config at 224 px (the output says which). Run from the repository root::

    .venv/bin/python bench/dataset_throughput.py --samples 256 --renderer soft
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def pick_clip(args, tmp: Path):
    """(scorer, label): real weights if given or cached, else the tiny config."""
    import semantify
    from semantify.scoring.clip import cached_weights

    if args.clip_weights:
        s = semantify.get_scorer("clip", model=args.clip_model, weights=args.clip_weights, device=args.device)
        return s, f"{args.clip_model} weights {args.clip_weights}"
    if cached_weights(args.clip_model, "openai"):
        s = semantify.get_scorer("clip", model=args.clip_model, weights="openai", device=args.device)
        return s, f"{args.clip_model} openai (cached)"
    if args.random_weights:
        import json

        import open_clip
        import torch
        from safetensors.torch import save_file

        cfg = open_clip.get_model_config(args.clip_model)
        path = tmp / f"{args.clip_model}-random.json"
        path.write_text(json.dumps(cfg))
        torch.manual_seed(0)
        state = {k: v.contiguous() for k, v in open_clip.CLIP(**cfg).state_dict().items()}
        save_file(state, str(tmp / "random.safetensors"))
        s = semantify.get_scorer("clip", model=str(path), weights=str(tmp / "random.safetensors"), device=args.device)
        return s, f"{args.clip_model} architecture with RANDOM weights (real cost, meaningless scores)"
    from tests.fixtures.clip import make_tiny_clip

    tiny = make_tiny_clip(tmp / "tiny-clip", image_size=args.size)
    s = semantify.get_scorer("clip", model=tiny.model, weights=tiny.weights, device=args.device)
    return s, "TINY random open_clip config (no real CLIP weights here): rates are not ViT-B-32's"


CPU: dict[str, float] = {}


def timed(fn, *a, _key=None, **k):
    """Run ``fn``; return its result and wall seconds (CPU seconds of all threads go to ``CPU``)."""
    t, c = time.perf_counter(), time.process_time()
    out = fn(*a, **k)
    if _key:
        CPU[_key] = time.process_time() - c
    return out, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plugin", default="toy")
    ap.add_argument("--samples", type=int, default=256)
    ap.add_argument("--renderer", default="soft")
    ap.add_argument("--views", default="front,side")
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--clip-model", default="ViT-B-32")
    ap.add_argument("--clip-weights", default=None)
    ap.add_argument("--device", default=None)
    ap.add_argument("--random-weights", action="store_true",
                    help="without real weights: time the real --clip-model architecture with random weights")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch CPU threads (1 gives steadier figures on a machine shared with other jobs)")
    ap.add_argument("--legacy-descriptors", type=int, default=3,
                    help="per-descriptor passes actually run for the original method (the rest extrapolated)")
    args = ap.parse_args()

    import torch

    if args.threads:
        torch.set_num_threads(args.threads)

    import semantify
    from semantify.data.generate import camera_margin, generate_dataset
    from semantify.render import model_cameras

    tmp = Path(tempfile.mkdtemp(prefix="semantify-bench-"))
    model = semantify.get_model(args.plugin)
    scorer, clip_label = pick_clip(args, tmp)
    renderer = semantify.get_renderer(args.renderer)
    space = model.default_space
    n, bs = args.samples, args.batch_size
    margin = camera_margin(model, space, n, 0, args.views.split(","))
    cameras = model_cameras(model, args.views, margin=margin)
    coeffs = model.spaces[space].sampler.sample(np.arange(n), 0)
    with torch.no_grad():
        verts = [model.vertices(**{space: coeffs[i : i + bs]}) for i in range(0, n, bs)]

    # warm-up (first GL context, first kernels), not timed
    renderer.render(verts[0][:2], model.faces, cameras, args.size, model.vertex_colors)
    scorer.embed_samples(images=renderer.render(verts[0][:2], model.faces, cameras, args.size))

    def render_all():
        return [renderer.render(v, model.faces, cameras, args.size, model.vertex_colors) for v in verts]

    def encode_all(images):
        return [scorer.embed_samples(images=im) for im in images]

    # render and encode alone before and after the pipeline; the faster of the two counts
    images, t_render = timed(render_all, _key="render")
    _, t_encode = timed(encode_all, images, _key="encode")
    ds, t_pipe = timed(generate_dataset, tmp / "ds", model, renderer=renderer, scorer=scorer, samples=n,
                       views=args.views, size=args.size, batch_size=bs, _key="pipeline")
    cpu_first = dict(CPU)
    _, t_render2 = timed(render_all, _key="render")
    _, t_encode2 = timed(encode_all, images, _key="encode")
    t_render, t_encode = min(t_render, t_render2), min(t_encode, t_encode2)
    CPU["render"], CPU["encode"] = min(CPU["render"], cpu_first["render"]), min(CPU["encode"], cpu_first["encode"])
    renderer.close()

    words = [f"descriptor {i}" for i in range(30)]
    ds.scores(words[:1], scorer=scorer)  # warm the text tower
    _, t3 = timed(ds.scores, words[:3], scorer=scorer)
    _, t30 = timed(ds.scores, words, scorer=scorer)

    # the original public code: for every descriptor, CLIP(image, text) over every render
    flat = np.concatenate(images).reshape(-1, args.size, args.size, 3)

    def legacy_pass(word):
        scorer.encode_images(flat)
        scorer.encode_texts([word])

    k_run = max(1, min(args.legacy_descriptors, 30))
    _, t_leg = timed(lambda: [legacy_pass(w) for w in words[:k_run]])
    per_desc = t_leg / k_run

    dev = scorer.device
    gl = getattr(renderer, "platform", "")
    print(f"model {args.plugin}, {n} samples x {len(cameras)} views at {args.size}px, batch {bs}")
    print(f"renderer {args.renderer}{' (' + gl + ')' if gl else ''}; CLIP {clip_label}; device {dev}; "
          f"torch threads {torch.get_num_threads()}")
    print(f"pipeline      {n / t_pipe:8.1f} samples/s  ({t_pipe:.2f} s)")
    print(f"render only   {n / t_render:8.1f} samples/s  ({t_render:.2f} s)")
    print(f"encode only   {n / t_encode:8.1f} samples/s  ({t_encode:.2f} s)")
    overhead = t_pipe / (t_render + t_encode) - 1
    cpu_overhead = CPU["pipeline"] / (CPU["render"] + CPU["encode"]) - 1
    print(f"overhead      {100 * overhead:8.1f} %  of render + encode, wall clock (target < 15%)")
    print(f"overhead      {100 * cpu_overhead:8.1f} %  in CPU seconds (steadier on a shared machine)")
    print(f"score 3  descriptors from stored embeddings: {1000 * t3:8.1f} ms")
    print(f"score 30 descriptors from stored embeddings: {1000 * t30:8.1f} ms  (x{t30 / t3:.2f} of 3)")
    print(f"original per-descriptor CLIP passes: {per_desc:.2f} s each -> 3: {3 * per_desc:.1f} s, "
          f"30: {30 * per_desc:.1f} s ({k_run} measured, rest extrapolated); "
          f"stored embeddings are x{30 * per_desc / t30:.0f} faster for 30")


if __name__ == "__main__":
    main()
