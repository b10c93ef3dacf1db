"""Paper training defaults against fit-model's, on the toy model with the measure scorer.

Prints validation per-vertex error (mm) for each setting and its ratio to the mean-shape
baseline, all measured in this one run:  .venv/bin/python bench/mapper_training.py
"""

from __future__ import annotations

import tempfile
import time

from semantify.data.generate import generate
from semantify.mapping.mapper import train_mapper
from semantify.pipeline import FIT_BATCH_SIZE, FIT_EPOCHS, FIT_LR, evaluate

SETTINGS = {"paper (50, 1500, 1e-4)": (50, 1500, 1e-4), f"fit-model ({FIT_EPOCHS}, {FIT_BATCH_SIZE}, {FIT_LR:g})": (FIT_EPOCHS, FIT_BATCH_SIZE, FIT_LR)}
DESCRIPTORS = {"one per toy basis": ["height", "chest girth", "calf girth", "hip girth"], "all 12 measures": None}


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        ds = generate(f"{tmp}/toy", model="toy", scorer="measure", samples=2000, seed=0)
        model = ds.model()
        for label, words in DESCRIPTORS.items():
            words = words or list(ds.vocabulary)
            scores = ds.scores(words)
            for name, (epochs, batch, lr) in SETTINGS.items():
                t0 = time.perf_counter()
                result = train_mapper(scores, ds.coefficients, epochs=epochs, batch_size=batch, lr=lr, seed=0)
                seconds = time.perf_counter() - t0
                m = evaluate(ds, result, scores, model)
                print(f"{label:18s} {name:28s} {m['vertex_error_mm']:7.2f} mm  "
                      f"(mean shape {m['vertex_error_mm_mean_baseline']:.2f} mm, ratio "
                      f"{m['vertex_error_mm'] / m['vertex_error_mm_mean_baseline']:.3f})  "
                      f"coef RMSE {m['coefficient_rmse']:.4f}  {seconds:.1f} s")


if __name__ == "__main__":
    main()
