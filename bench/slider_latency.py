"""Slider update latency: mapper forward + vertices + mesh update queued, before the network.

Builds a ~10K-vertex toy model, trains a paper-sized mapper (K -> 800 -> 500 -> D) for a few
epochs (its quality does not matter here), starts the sliders app on a free port and moves
a slider many times through the same path a browser's slider message takes. Prints the
median and 95th percentile per update, a breakdown, and the ratio against re-adding the
whole mesh on every change (what the app avoids).

    .venv/bin/python bench/slider_latency.py [--rings 102 --segments 100 --moves 500]
"""

from __future__ import annotations

import argparse
import gc
import socket
import tempfile
import time
from pathlib import Path

import numpy as np


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def timed(fn, n: int) -> np.ndarray:
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        out[i] = time.perf_counter() - t0
    return out * 1000.0


def stats(ms: np.ndarray) -> str:
    return f"median {np.median(ms):6.2f} ms   p95 {np.percentile(ms, 95):6.2f} ms   max {ms.max():6.2f} ms"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rings", type=int, default=102)
    parser.add_argument("--segments", type=int, default=100)
    parser.add_argument("--moves", type=int, default=500)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest for (1, K) inputs)")
    args = parser.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    from semantify.apps.sliders import SlidersApp
    from semantify.default_plugins.toy import ToyModel
    from semantify.mapping.bundle import load_bundle, save_bundle
    from semantify.mapping.mapper import train_mapper

    model = ToyModel(rings=args.rings, segments=args.segments)
    coefficients = model.spaces["shape"].sampler.sample(np.arange(1500), 0)
    scores = coefficients * 10 + 20
    descriptors = ["tall", "broad shoulders", "wide hips", "big belly"]
    # bounded like every bundle fit-model writes: the squashing is part of each update
    result = train_mapper(scores, coefficients, epochs=3, batch_size=500, lr=1e-3,
                          bounds=model.spaces["shape"].coefficient_bounds())
    with tempfile.TemporaryDirectory() as tmp:
        path = save_bundle(Path(tmp) / "bench-bundle", mapper=result, descriptors=descriptors, scores=scores,
                           model_reference=model.reference(), space="shape", scorer_reference={"name": "measure"})
        bundle = load_bundle(path)
        app = SlidersApp([bundle], port=free_port(), shared=True).start()  # one page, no browser
        try:
            session = app.sessions[app.names[0]]
            lo, hi = bundle.ranges["tall"]
            values = np.linspace(lo, hi, 37)
            n = args.moves
            print(f"model: {session.vertices.shape[0]} vertices, {len(session.faces)} faces; mapper "
                  f"{len(descriptors)} -> 800 -> 500 -> {bundle.coefficient_dim}; {n} slider moves; "
                  f"torch threads {torch.get_num_threads()}")

            def move(i):
                app.set_value("tall", float(values[i % len(values)]))

            timed(move, 30)  # warm up
            gc.collect()
            total = timed(move, n)
            print(f"slider update (mapper + vertices + mesh update queued): {stats(total)}")

            scores_t = torch.zeros(1, len(descriptors))

            def forward(i):
                with torch.inference_mode():
                    scores_t[0, 0] = float(values[i % len(values)])
                    bundle.network(scores_t)

            coefs = torch.as_tensor(bundle.predict_batch(np.full((len(values), len(descriptors)), 20.0, np.float32)))

            def verts(i):
                with torch.inference_mode():
                    model.vertices(shape=coefs[i % len(values)][None])

            frames = [session.set_value("tall", float(v)).copy() for v in values]
            mesh = app._controls[app.names[0]].mesh

            def assign(i):
                mesh.vertices = frames[i % len(frames)]

            def readd(i):
                app.server.scene.add_mesh_simple(f"/bench/{i % 2}", frames[i % len(frames)], session.faces)

            parts = {"mapper forward": timed(forward, n), "model vertices": timed(verts, n),
                     "mesh vertices update": timed(assign, n)}
            for label, ms in parts.items():
                print(f"  {label:<22} {stats(ms)}")
            re_add = timed(readd, max(50, n // 5))
            ratio = np.median(re_add) / np.median(parts["mesh vertices update"])
            print(f"re-adding the mesh instead: {stats(re_add)}  ({ratio:.1f}x the vertices update)")
            p95 = np.percentile(total, 95)
            print(f"target p95 < 10 ms: {'met' if p95 < 10 else 'NOT met'} ({p95:.2f} ms)")
        finally:
            app.stop()


if __name__ == "__main__":
    main()
