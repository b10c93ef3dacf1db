"""Progress: every stage reports through one type, ``progress(done, total, **info)``."""

from __future__ import annotations


def test_evaluation_reports_each_stage_to_one_progress_to_its_end(toy_app_bundle):
    from semantify.evaluation.evaluate import evaluate_bundle
    from semantify.mapping.bundle import load_bundle

    seen = []
    evaluate_bundle(load_bundle(toy_app_bundle.path), targets=2, steps=3, recover=False, fidelity=False,
                    progress=lambda done, total, **info: seen.append((info["stage"], done, total)))
    stages = list(dict.fromkeys(stage for stage, _, _ in seen))
    assert stages == ["expressiveness: descriptors", "expressiveness: raw"]
    for stage in stages:
        counts = [(done, total) for s, done, total in seen if s == stage]
        assert counts[-1][0] == counts[-1][1] > 0 and [d for d, _ in counts] == sorted(d for d, _ in counts)


def test_training_reports_each_epoch_with_its_losses():
    import numpy as np

    from semantify.mapping.mapper import train_mapper

    rng = np.random.default_rng(0)
    coefficients = rng.standard_normal((200, 3)).astype(np.float32)
    seen = []
    train_mapper(coefficients * 2.0, coefficients, hidden=(8,), epochs=3, batch_size=50, lr=1e-3, seed=0,
                 progress=lambda done, total, **losses: seen.append((done, total, sorted(losses))))
    assert [(d, t) for d, t, _ in seen] == [(1, 3), (2, 3), (3, 3)]
    assert all({"train_loss", "val_loss"} <= set(keys) for _, _, keys in seen)


def test_fit_model_reports_the_samples_and_every_epoch_to_its_stages(tmp_path):
    from semantify.data.settings import GenerationSettings
    from semantify.pipeline import FitProgress, fit_model

    class Seen(FitProgress):
        def __init__(self):
            self.samples, self.epochs = [], []

        def generating(self, done, total, /, **info):
            self.samples.append((done, total))

        def training(self, epoch, epochs, /, **losses):
            self.epochs.append((epoch, epochs, sorted(losses)))

    seen = Seen()
    settings = GenerationSettings(model="toy", scorer="measure", samples=60, size=32, views="front")
    fit_model(tmp_path / "run", settings, method="paper", consistency=False, epochs=3, use_wordnet=False,
              k_range="2..3", hidden=(8,), progress=seen)
    assert seen.samples[0] == (0, 60) and seen.samples[-1] == (60, 60)
    assert [(e, n) for e, n, _ in seen.epochs] == [(1, 3), (2, 3), (3, 3)]
    assert all(keys == ["train_loss", "val_loss"] for _, _, keys in seen.epochs)
