"""The ``measure`` scorer on a batch of bodies: in a dataset's batches on one thread, in worker
processes, mesh by mesh, and (``--before DIR``) with another checkout's code (on one thread, and
on its threads where it measured on threads), all in this one run.

The main job (Anny + ``measure``) spends most of its dataset time measuring: twelve measures,
seven of them girths (a horizontal cut, its loops, the largest loop's convex hull). A dataset
measures its batches (32 bodies) one call each; a large job (``MeasureScorer.parallel``) sends
them to worker processes. This prints each way's wall time and CPU seconds (the workers'
included), its ratio to the before code (or to one thread), and whether every way gives the
same bytes.

    .venv/bin/python bench/measure_scorer.py [--batch 256] [--models anny,toy] [--before DIR]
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

#: a dataset's batch (``--batch-size``'s default)
CALL = 32


def _cpu() -> float:
    """CPU seconds of this process, its ended children and its live worker processes."""
    from semantify.nets import own_cpu

    return own_cpu()


def best(fn, repeat: int) -> tuple[float, float, object]:
    """The fastest of ``repeat`` calls: (wall seconds, CPU seconds of that call, its result)."""
    runs = []
    for _ in range(repeat):
        c, t = _cpu(), time.perf_counter()
        out = fn()
        runs.append((time.perf_counter() - t, _cpu() - c, out))
    return min(runs, key=lambda r: r[0])


def load_before(folder: Path):
    """The other checkout's ``semantify/scoring/measure.py`` as a module of its own (its imports of
    ``semantify.errors`` and ``semantify.interfaces`` resolve to this checkout's)."""
    spec = importlib.util.spec_from_file_location("measure_before", folder / "semantify" / "scoring" / "measure.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def measure_one(name: str, batch: int, before, repeat: int) -> list[str]:
    """One model's lines."""
    import semantify
    from semantify.nets import torch_threads
    from semantify.scoring import measure

    model = semantify.get_model(name)
    names = tuple(measure.MEASURES)
    space = next(iter(model.spaces.values()))
    with torch_threads(1):
        vertices = model.vertices_array(**{space.name: space.sampler.sample(np.arange(batch), 0)})
    faces = np.asarray(model.faces, np.int64)
    topology = measure.unique_edges(faces)

    def calls(module, workers=None, threads=None):
        """``module``'s measuring in calls of CALL; ``threads``: a checkout that measured on threads
        (``THREADS``, before measuring went to this thread alone) set to that many"""
        def run():
            default = getattr(module, "THREADS", None)
            if threads is not None and default is not None:
                module.THREADS = threads
            try:
                extra = {} if workers is None else {"workers": workers}
                return np.concatenate([module.measure_meshes(vertices[i : i + CALL], faces, model.up, model.front, names,
                                                             topology, **extra) for i in range(0, batch, CALL)])
            finally:
                if default is not None:
                    module.THREADS = default
        return run

    rows = [("one thread", calls(measure))]
    if before is not None:
        rows.insert(0, ("before, one thread", calls(before, threads=1)))
        if getattr(before, "THREADS", 1) > 1:
            rows.insert(1, (f"before, {before.THREADS} threads", calls(before)))
    results = {label: best(fn, repeat) for label, fn in rows}
    with measure.MeasureWorkers(measure.PROCESSES) as workers:
        calls(measure, workers)()  # the workers' start and first mesh, as a job's first batch pays them
        results[f"{workers.count} worker processes"] = best(calls(measure, workers), repeat)
    results["mesh by mesh"] = best(lambda: np.concatenate(
        [measure.measure_meshes(v[None], faces, model.up, model.front, names, topology) for v in vertices]), 1)
    base_label = "before, one thread" if before is not None else "one thread"
    base = results[base_label][0]
    reference = results[base_label][2]
    lines = [f"{name}: {batch} bodies of {vertices.shape[1]:,} vertices, {len(names)} measures, in calls of {CALL}"]
    for label, (wall, cpu, out) in results.items():
        lines.append(f"  {label:24s} {wall:7.3f} s ({1000 * wall / batch:5.1f} ms a body)  CPU {cpu:7.2f} s  "
                     f"{base / wall:4.2f}x of {base_label}  same bytes: {np.asarray(out).tobytes() == reference.tobytes()}")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--models", default="anny,toy")
    parser.add_argument("--before", type=Path, default=None, help="another semantify checkout, compared in this run")
    parser.add_argument("--repeat", type=int, default=3, help="runs of each way (the fastest counts)")
    args = parser.parse_args()
    before = load_before(args.before) if args.before is not None else None
    print(f"load average {os.getloadavg()[0]:.1f}, {os.cpu_count()} cores")
    for name in args.models.split(","):
        for line in measure_one(name, args.batch, before, args.repeat):
            print(line, flush=True)
    print(f"load average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
