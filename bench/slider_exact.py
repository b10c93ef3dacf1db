"""The sliders page on a real bundle: what a move costs with the reach marks, how soon the exact
body follows, and what the body shown measures (the mapper's, then the exact one).

Starts the sliders app on a free port (no browser) and moves the first slider as a browser's
messages do: single moves (each followed by a rest, so the exact body is solved), a drag (a
move every ``--drag-ms``: the time a message's callback takes) and moves that land while the
exact body of the move before is being solved (until the new move's body is shown). Prints per-move times with exact bodies off and on, the time from a
move to its exact body, and for each height asked what the mapper's body and the exact body
measure.

    .venv/bin/python bench/slider_exact.py BUNDLE [--values 0.75,0.9,1.2,1.507,1.85,2.05]
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def stats(ms: list[float]) -> str:
    a = np.asarray(ms)
    return f"median {np.median(a):6.1f} ms   p95 {np.percentile(a, 95):6.1f} ms   max {a.max():6.1f} ms"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bundle")
    parser.add_argument("--descriptor", default=None, help="the slider to move (default: the first)")
    parser.add_argument("--values", default="0.75,0.9,1.2,1.507,1.85,2.05")
    parser.add_argument("--drag", type=int, default=60, help="moves in the drag")
    parser.add_argument("--drag-ms", type=float, default=30.0, help="time between the drag's moves")
    args = parser.parse_args()

    import socket

    import torch

    import semantify
    from semantify.apps.sliders import SETTLE_S, SlidersApp
    from semantify.mapping.bundle import load_bundle

    torch.set_num_threads(1)  # as serve() does
    bundle = load_bundle(args.bundle)
    name = args.descriptor or bundle.descriptors[0]
    scorer = semantify.get_scorer(bundle.scorer_reference["name"], **bundle.scorer_reference.get("options", {}))
    scorer.bind(bundle.model)

    def measure(vertices: np.ndarray) -> float:
        return float(scorer.scores(scorer.embed_samples(vertices=vertices[None]), [name])[0, 0])

    def miss(shown: float, value: float) -> str:
        return f"{100 * abs(shown - value):.2f} cm" if bundle.units.get(name) == "m" else f"{abs(shown - value):.4g}"

    lo, hi = bundle.ranges[name]
    asked = [min(max(float(v), lo), hi) for v in args.values.split(",")]
    drag = np.linspace(lo + 0.2 * (hi - lo), hi - 0.2 * (hi - lo), args.drag)
    for exact in (False, True):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        app = SlidersApp([bundle], port=port, exact=exact, shared=True).start()  # one page, no browser
        try:
            app.wait_until_settled()
            c = app._controls[app.names[0]]
            handle = c.sliders[name]
            moves, follow, rows = [], [], []
            for value in asked:
                t0 = time.perf_counter()
                app.set_value(name, value)  # as a browser's message, and returns once its body is shown
                moves.append((time.perf_counter() - t0) * 1000)
                app.wait_until_settled()
                follow.append((time.perf_counter() - t0) * 1000)
                rows.append((value, measure(app.mesh_vertices())))
            dragged = []
            for value in drag:
                t0 = time.perf_counter()
                handle.value = float(value)
                dragged.append((time.perf_counter() - t0) * 1000)
                time.sleep(args.drag_ms / 1000)
            app.wait_until_settled()
            end = measure(app.mesh_vertices())
            interrupted = []  # a move that lands while the exact body of the one before is solved
            for a, b in zip(asked, asked[1:], strict=False):
                handle.value = a
                time.sleep(SETTLE_S + 0.03)
                t0 = time.perf_counter()
                app.set_value(name, b)  # returns once the move's (mapper's) body is shown
                interrupted.append((time.perf_counter() - t0) * 1000)
                app.wait_until_settled()
        finally:
            app.stop()
        label = "exact bodies" if exact else "mapper only "
        print(f"{label}: a move (mapper, reach marks, mesh queued)  {stats(moves)}")
        print(f"{label}: a move during a drag (one every {args.drag_ms:.0f} ms)  {stats(dragged)}")
        if exact:
            print(f"{label}: from a move to its exact body (rest {1000 * SETTLE_S:.0f} ms + solve)  {stats(follow)}")
            print(f"{label}: a move while the one before is solved, until its body is shown  {stats(interrupted)}")
        for value, shown in rows:
            print(f"  {name} asked {value:.3f}: the body shown measures {shown:.4f} (miss {miss(shown, value)})")
        print(f"  after the drag to {drag[-1]:.3f}: {end:.4f} (miss {miss(end, drag[-1])})")


if __name__ == "__main__":
    main()
