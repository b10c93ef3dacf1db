"""The ``soft`` renderer on a dataset's batch: this checkout against another's (``--before DIR``),
interleaved in one run, with whether both draw the same bytes.

A dataset with CLIP renders every batch (16 bodies x 2 views at 224 px, supersampled 2x: 448 px
rasterised) on one torch thread, as generation does, beside the encoder on the other core; the
renderer's time is what the encoder has to share the machine with. This prints each model's
seconds a batch (the fastest of ``--repeat``), CPU seconds, the ratio to the other checkout and
whether the images are byte-identical.

    .venv/bin/python bench/soft_renderer.py [--models toy,anny] [--batch 16] [--before DIR]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def load_before(folder: Path):
    """The other checkout's ``semantify/render/soft.py`` as a module of its own (its imports of
    ``semantify.render`` and the rest resolve to this checkout's)."""
    spec = importlib.util.spec_from_file_location("soft_before", folder / "semantify" / "render" / "soft.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="toy,anny")
    ap.add_argument("--batch", type=int, default=16, help="bodies a batch (generate's --batch-size)")
    ap.add_argument("--views", default="front,side")
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--repeat", type=int, default=4, help="each figure the fastest of this many (interleaved)")
    ap.add_argument("--before", type=Path, default=None, help="another checkout to compare with")
    args = ap.parse_args()

    import torch

    import semantify
    from semantify.render import model_cameras
    from semantify.render.soft import SoftRenderer

    torch.set_num_threads(1)  # as every batch of every engine
    renderers = {"now": SoftRenderer()}
    if args.before is not None:
        renderers = {"before": load_before(args.before).SoftRenderer(), **renderers}
    print(f"soft renderer, {args.batch} bodies x {len(args.views.split(','))} views at {args.size} px "
          f"(antialias 2), one torch thread; load average {os.getloadavg()[0]:.1f}")
    for name in [m.strip() for m in args.models.split(",") if m.strip()]:
        model = semantify.get_model(name)
        space = model.default_space
        verts = model.vertices_array(**{space: model.spaces[space].sampler.sample(np.arange(args.batch), 0)})
        cams = model_cameras(model, args.views)
        runs: dict[str, list[tuple[float, float]]] = {k: [] for k in renderers}
        images = {k: r.render(verts, model.faces, cams, args.size, model.vertex_colors) for k, r in renderers.items()}
        for _ in range(args.repeat):  # interleaved: a change of the machine's speed touches both alike
            for key, renderer in renderers.items():
                c, t = time.process_time(), time.perf_counter()
                renderer.render(verts, model.faces, cams, args.size, model.vertex_colors)
                runs[key].append((time.perf_counter() - t, time.process_time() - c))
        base = next(iter(renderers))  # the ratios' reference: "before" where given
        print(f"{name}: {model.num_vertices:,} vertices, {len(model.faces):,} faces")
        for key, times in runs.items():
            wall, cpu = min(times)
            same = f"  same bytes as before: {np.array_equal(images[key], images[base])}" if key != base else ""
            print(f"  {key:<8} {wall:7.3f} s a batch ({1000 * wall / (args.batch * len(cams)):5.1f} ms an image)  "
                  f"CPU {cpu:6.3f} s  {min(runs[base])[0] / wall:5.2f}x of {base}{same}")
    print(f"load average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
