"""select / train / fit-model on the toy model with the offline `measure` scorer."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from semantify.data.dataset import Dataset, open_dataset
from semantify.data.generate import generate
from semantify.errors import DatasetError, InputError, SelectionError
from semantify.mapping.bundle import load_bundle
from semantify.pipeline import (
    check_vocabulary,
    default_descriptor_set,
    resolve_descriptors,
    run_selection,
    run_training,
)
from tests.fixtures.cli import one_line_error, run_cli


@pytest.fixture(scope="module")
def toy_measure(tmp_path_factory):
    """2,000 toy-model samples scored with mesh measurements (no rendering needed; the contact
    sheet is drawn small)."""
    return generate(tmp_path_factory.mktemp("data") / "toy", model="toy", scorer="measure", samples=2000, seed=0,
                    size=32)


@pytest.fixture(scope="module")
def toy_selection(toy_measure):
    """The default selection on them (no WordNet), which the tests below read."""
    return run_selection(toy_measure, default_descriptor_set(toy_measure), use_wordnet=False, k_range="2..5")


def fake_dataset(model, options=None, space="shape", vocabulary=None):
    manifest = {"model": {"name": model, "options": options or {}}, "space": space, "vocabulary": vocabulary,
                "scorer": {"name": "clip", "options": {}}}
    return Dataset("/nowhere", manifest, [])


@pytest.mark.parametrize(
    ("model", "options", "space", "expected"),
    [("smal", {}, "shape", "smal"), ("smplx", {"gender": "male"}, "shape", "smplx-male"),
     ("smpl", {"gender": "female"}, "shape", "smpl-female"), ("flame", {}, "expression", "flame-expression"),
     ("flame", {}, "shape", "flame-shape"), ("toy", {}, "shape", "toy")],
)
def test_default_descriptors_follow_the_model_space_and_variant(model, options, space, expected):
    assert default_descriptor_set(fake_dataset(model, options, space)).name == expected


def test_default_descriptors_of_a_closed_vocabulary_scorer_are_its_vocabulary(toy_measure):
    ds = default_descriptor_set(toy_measure)
    assert ds.descriptors == toy_measure.vocabulary and "height" in ds.descriptors


def test_a_descriptor_missing_from_the_vocabulary_is_a_clear_error(toy_measure):
    with pytest.raises(InputError, match="'fat' cannot be scored.*knows only height"):
        check_vocabulary(toy_measure, ["height", "fat"])
    assert check_vocabulary(toy_measure, ["Waist_Girth"]) == ["waist girth"]


def test_selection_on_toy_measures_drops_the_flat_head_and_keeps_height(toy_selection):
    result = toy_selection
    reasons = {c["descriptor"]: c["reason"] for c in result.report["candidates"]}
    assert reasons["head girth"].startswith("flat")  # the shape space does not move the head
    assert "height" in result.selected
    assert 2 <= len(result.selected) <= 6


def test_mapper_on_2000_toy_samples_beats_the_mean_shape_by_far(toy_measure, tmp_path):
    words = ["height", "chest girth", "calf girth", "hip girth"]  # one per toy shape basis
    path, metrics = run_training(toy_measure, words, tmp_path / "bundle", seed=0)  # the paper's defaults
    assert metrics["val_samples"] == 400
    assert metrics["vertex_error_mm"] < 0.15 * metrics["vertex_error_mm_mean_baseline"]
    assert metrics["coefficient_rmse"] < 0.25 * metrics["coefficient_rmse_mean_baseline"]
    bundle = load_bundle(path)
    assert bundle.descriptors == words and bundle.meta["evaluation"] == pytest.approx(metrics)
    assert (path / "training.png").is_file()
    held_out = toy_measure.scores(words)[:3]
    assert np.abs(bundle.predict_batch(held_out) - toy_measure.coefficients[:3]).max() < 0.5


def test_training_refuses_to_replace_a_bundle_before_training(toy_measure, tmp_path):
    from semantify.errors import BundleError

    (tmp_path / "bundle").mkdir()
    with pytest.raises(BundleError, match="already exists.*--overwrite"):
        run_training(toy_measure, ["height"], tmp_path / "bundle", epochs=1)


def test_nan_scores_in_a_dataset_are_a_clear_error(toy_measure, tmp_path):
    import shutil

    copy = tmp_path / "nan"
    shutil.copytree(toy_measure.path, copy)
    shard = copy / "shard-00000.npz"
    with np.load(shard) as data:
        arrays = {k: data[k].copy() for k in data.files}
    arrays["embeddings"][5, 0, 0] = np.nan
    np.savez(shard, **arrays)
    with pytest.raises(InputError, match="scores of 'height' contain 1 NaN"):
        run_selection(open_dataset(copy), default_descriptor_set(toy_measure))


def test_fewer_samples_than_clusters_is_a_clear_error(tmp_path):
    ds = generate(tmp_path / "tiny", model="toy", scorer="measure", samples=2, seed=0)
    with pytest.raises(SelectionError, match="2 samples are too few for 2 clusters"):
        run_selection(ds, default_descriptor_set(ds), use_wordnet=False)


def test_selection_report_can_be_the_descriptor_list_for_training(toy_measure, toy_selection, tmp_path):
    result = toy_selection
    files = result.write(tmp_path / "sel")
    dset = resolve_descriptors(toy_measure, str(files["selection.json"]))
    assert list(dset.descriptors) == result.selected


# ---- the command line ----------------------------------------------------------------------
def test_cli_select_writes_the_report_and_plots(toy_measure, tmp_path):
    out = tmp_path / "sel"
    r = run_cli("select", toy_measure.path, "--num-descriptors", "3", "--include", "width", "--k-range", "2..4",
                "--selection", "paper", "--out", out)  # the controllable pick: the tests above, and Anny's `select`
    assert r.returncode == 0, r.stderr
    report = json.loads((out / "selection.json").read_text())
    assert len(report["selected"]) == 3 and "width" in report["selected"]
    assert (out / "correlation.png").stat().st_size > 5000 and (out / "clusters.png").stat().st_size > 5000
    assert "selected (3)" in r.stdout


def test_cli_fit_model_then_rerun_with_other_descriptors_reuses_the_dataset(tmp_path):
    out = tmp_path / "run"
    common = ("fit-model", "--plugin", "toy", "--scorer", "measure", "--samples", "150", "--size", "32",
              "--epochs", "10", "--k-range", "2..4", "--no-wordnet", "--out", out)
    r = run_cli(*common)
    assert r.returncode == 0, r.stderr
    assert "per-vertex error" in r.stdout and "mm" in r.stdout
    bundle = load_bundle(out / "bundle")
    assert (out / "bundle" / "selection.json").is_file() and (out / "bundle" / "correlation.png").is_file()
    shards = {p.name: p.stat().st_mtime_ns for p in (out / "dataset").glob("shard-*.npz")}

    again = run_cli(*common, "--descriptors", "height,waist girth", "--num-descriptors", "2", "--overwrite",
                    "--selection", "paper", "--no-consistency")  # what is tested is the reuse: the quicker selection and training
    assert again.returncode == 0, again.stderr
    assert {p.name: p.stat().st_mtime_ns for p in (out / "dataset").glob("shard-*.npz")} == shards
    rebuilt = load_bundle(out / "bundle")
    assert sorted(rebuilt.descriptors) == ["height", "waist girth"] and rebuilt.descriptors != bundle.descriptors


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("train", "{tmp}", "--descriptors", "height", "--out", "{tmp}/b"), "is not a dataset"),
        (("train", "{data}", "--descriptors", "height,fat", "--out", "{tmp}/b"), "'fat' cannot be scored"),
        (("select", "{data}", "--k-range", "1..3"), "k range 1..3 is invalid"),
        (("select", "{data}", "--threshold", "high"), "--threshold 'high'"),
    ],
)
def test_cli_bad_inputs_give_one_line_errors(toy_measure, tmp_path, args, message):
    args = [a.format(tmp=tmp_path, data=toy_measure.path) for a in args]
    one_line_error(run_cli(*args), message)
    assert not Path(tmp_path / "b").exists()


def test_not_a_dataset_folder_is_a_dataset_error(tmp_path):
    with pytest.raises(DatasetError, match="not a dataset"):
        open_dataset(tmp_path)


def test_fit_model_with_a_clip_scorer_uses_the_model_preset_and_its_templates(tiny_clip, tmp_path):
    out = tmp_path / "clip"
    r = run_cli("fit-model", "--plugin", "toy", "--scorer", "clip", "--clip-model", tiny_clip.model,
                "--clip-weights", tiny_clip.weights, "--samples", "60", "--views", "front", "--size",
                tiny_clip.image_size, "--k-range", "2..3", "--num-descriptors", "3", "--include", "long nose",
                "--epochs", "3", "--no-wordnet", "--out", out)
    assert r.returncode == 0, r.stderr
    bundle = load_bundle(out / "bundle")
    report = json.loads((out / "bundle" / "selection.json").read_text())
    assert report["descriptor_set"] == "toy" and report["rank_by"] == "score variance"
    assert [c["descriptor"] for c in report["candidates"]][:2] == ["tall", "short"]
    assert len(bundle.descriptors) == 3 and "long nose" in bundle.descriptors
    assert bundle.templates == ("a render of a {} figure",)
    assert bundle.scorer_reference["name"] == "clip"
    assert not ({"tall", "short"} <= set(bundle.descriptors))  # declared antonyms never both
