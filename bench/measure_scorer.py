"""The ``measure`` scorer on a batch of bodies: all meshes at once against one mesh at a time.

The main job (Anny + ``measure``) spends most of its dataset time measuring: twelve measures,
seven of them girths (a horizontal cut, its loops, the largest loop's convex hull). The scorer
cuts every mesh of a chunk of 32 in one pass (consistency training measures 256 at once); this prints the time of a batch of Anny bodies (and
toy bodies) measured together and mesh by mesh in this one run, the ratio, and whether the two
give the same bytes.

    .venv/bin/python bench/measure_scorer.py [--batch 256] [--models anny,toy]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.timing import best_of  # noqa: E402


def measure_one(name: str, batch: int) -> str:
    """One model's line: a batch measured together and mesh by mesh."""
    import semantify
    from semantify.scoring.measure import MEASURES, measure_meshes, unique_edges

    model = semantify.get_model(name)
    names = tuple(MEASURES)
    space = next(iter(model.spaces.values()))
    vertices = model.vertices_array(**{space.name: space.sampler.sample(np.arange(batch), 0)})
    faces = np.asarray(model.faces, np.int64)
    topology = unique_edges(faces)

    def together():
        return measure_meshes(vertices, faces, model.up, model.front, names, topology=topology)

    def one_by_one():
        return np.concatenate([measure_meshes(v[None], faces, model.up, model.front, names, topology=topology)
                               for v in vertices])

    same = np.array_equal(together(), one_by_one())
    t_batch, t_single = best_of(together), best_of(one_by_one)
    return (f"{name}: {batch} bodies of {vertices.shape[1]:,} vertices, {len(names)} measures: "
            f"batch {t_batch:.3f} s ({1000 * t_batch / batch:.1f} ms a body), mesh by mesh {t_single:.3f} s "
            f"({1000 * t_single / batch:.1f} ms a body): {t_single / t_batch:.1f}x; same bytes: {same}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--models", default="anny,toy")
    args = parser.parse_args()
    for name in args.models.split(","):
        print(measure_one(name, args.batch))


if __name__ == "__main__":
    main()
