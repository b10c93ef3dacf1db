"""Vertices of a synthetic SMPL-X-sized model (10,475 vertices, 400 components, 55 joints).

Writes a synthetic ``SMPLX_NEUTRAL.npz`` of the official size to a temporary folder, loads it
through the ``smplx`` plugin, and times ``model.vertices`` for a batch of 256 coefficient
vectors, shape only and posed, against a plain numpy loop over the samples (the reference
computation the tests use). Figures are wall-clock seconds measured in this one run.

    .venv/bin/python bench/model_vertices.py [--batch 256] [--threads N]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.timing import best_of  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--naive-samples", type=int, default=8, help="samples timed in the numpy loop")
    args = parser.parse_args()

    import torch

    import semantify
    from tests.fixtures.modelfiles import reference_vertices, write_smplx

    if args.threads:
        torch.set_num_threads(args.threads)
    B = args.batch
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        path, arrays = write_smplx(Path(tmp), num_vertices=10475, num_components=400)
        write_s = time.perf_counter() - t
        size_mb = path.stat().st_size / 1e6
        t = time.perf_counter()
        model = semantify.get_model("smplx", model_path=tmp)
        load_default = time.perf_counter() - t
        t = time.perf_counter()
        full = semantify.get_model("smplx", model_path=tmp, num_betas=300, num_expression=100)
        load_full = time.perf_counter() - t

        rng = np.random.default_rng(0)
        betas = rng.normal(size=(B, 300)).astype(np.float32)
        expr = rng.normal(size=(B, 100)).astype(np.float32)
        pose = rng.normal(0, 0.3, (B, 55, 3)).astype(np.float32)

        with torch.no_grad():
            shape10 = best_of(lambda: model.vertices(shape=betas[:, :10], expression=expr[:, :10]))
            shape400 = best_of(lambda: full.vertices(shape=betas, expression=expr))
            posed10 = best_of(lambda: model.vertices(shape=betas[:, :10], expression=expr[:, :10], pose=pose), 2)

        n = args.naive_samples
        coeffs = np.zeros((n, 400))
        coeffs[:, :300], coeffs[:, 300:] = betas[:n], expr[:n]
        vt, sd = arrays.v_template, arrays.shapedirs.reshape(-1, 400)
        naive_shape = best_of(lambda: [vt + (sd @ c).reshape(-1, 3) for c in coeffs], 1) / n * B
        naive_posed = best_of(lambda: [reference_vertices(arrays, c, p) for c, p in zip(coeffs, pose[:n], strict=True)], 1) / n * B

    print(f"synthetic SMPL-X: 10,475 vertices, 400 components, 55 joints; file {size_mb:.0f} MB "
          f"(written in {write_s:.2f} s); torch threads {torch.get_num_threads()}")
    print(f"load (10+10 components):    {load_default:7.3f} s")
    print(f"load (300+100 components):  {load_full:7.3f} s")
    print(f"batch of {B}:")
    print(f"  shape+expression, 10+10:    {shape10:7.3f} s  ({B / shape10:8.0f} meshes/s)")
    print(f"  shape+expression, 300+100:  {shape400:7.3f} s  ({B / shape400:8.0f} meshes/s)")
    print(f"  posed, 10+10:               {posed10:7.3f} s  ({B / posed10:8.0f} meshes/s)")
    print(f"  numpy loop, shape 400:      {naive_shape:7.3f} s  (from {n} samples)")
    print(f"  numpy loop, posed:          {naive_posed:7.3f} s  (from {n} samples)")
    print(f"ratios: batched/numpy shape {naive_shape / shape400:5.1f}x faster; posed {naive_posed / posed10:5.1f}x faster; "
          f"posing costs {posed10 / shape10:5.1f}x the shape-only batch")


if __name__ == "__main__":
    main()
