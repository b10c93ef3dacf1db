"""What third-party readers and the file system refuse is one line naming the file; types are
checked by the schema (text "false" is not a boolean), a newer format is refused as such, and a
finite number out of range is not called infinite."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from semantify.errors import BundleError, InputError, ScorerError, SemantifyError


def one_line(exc: BaseException, *parts: str) -> str:
    message = str(exc)
    assert "\n" not in message and all(p in message for p in parts), message
    return message


def edited_bundle(toy_app_bundle, tmp_path: Path, **changes) -> Path:
    folder = tmp_path / "bundle"
    shutil.copytree(toy_app_bundle.path, folder)
    meta = json.loads((folder / "mapper.json").read_text())
    meta.update(changes)
    (folder / "mapper.json").write_text(json.dumps(meta))
    return folder


def test_a_bundle_of_a_newer_format_is_refused_as_made_by_a_newer_semantify(toy_app_bundle, tmp_path):
    from semantify.mapping.bundle import load_bundle

    folder = edited_bundle(toy_app_bundle, tmp_path, format_version=99)
    with pytest.raises(BundleError) as info:
        load_bundle(folder)
    one_line(info.value, "made by a newer semantify (format 99", "upgrade")


@pytest.mark.parametrize("value", ["false", 0, None])
def test_stored_capabilities_must_be_true_or_false(toy_app_bundle, tmp_path, value):
    from semantify.mapping.bundle import load_bundle

    folder = edited_bundle(toy_app_bundle, tmp_path, capabilities={"scorer": {"needs_images": value}})
    with pytest.raises(BundleError) as info:
        load_bundle(folder)
    one_line(info.value, "capabilities.scorer.needs_images", "true or false")


def test_a_finite_number_out_of_range_is_not_called_infinite():
    from semantify.io.schema import Num, Obj, validate

    with pytest.raises(SemantifyError) as info:
        validate({"x": 1e308}, Obj({"x": Num(0, 100)}), "f.json", SemantifyError, "fix it")
    message = one_line(info.value, "f.json: x", "at most 100", "1e+308")
    assert "finite" not in message
    with pytest.raises(SemantifyError, match="finite"):
        validate(float("inf"), Num(0, 100), "f.json", SemantifyError, "fix it")


def test_writing_under_a_file_or_into_proc_is_one_line(tmp_path):
    from semantify.io.atomic import atomic_dir, write_json

    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(InputError) as info:
        write_json(tmp_path / "notes.txt" / "out" / "report.json", {"a": 1})
    one_line(info.value, "notes.txt is a file, not a folder", "--out")
    with pytest.raises(InputError) as info:
        with atomic_dir(tmp_path / "notes.txt" / "bundle"):
            pass
    one_line(info.value, "is a file, not a folder")
    with pytest.raises(InputError) as info:
        write_json(Path("/proc/semantify-test/report.json"), {"a": 1})
    one_line(info.value, "cannot write /proc/semantify-test/report.json")
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_torchs_weights_only_refusal_and_a_damaged_safetensors_header_are_one_line(tmp_path):
    import fractions

    import torch

    from semantify.scoring.clip_weights import locate, weight_shapes

    hostile = tmp_path / "hostile.pt"  # its pickle asks for fractions.Fraction: torch's weights-only load refuses
    torch.save({"visual.proj": torch.zeros(2, 2), "x": fractions.Fraction(1, 3)}, hostile)
    with pytest.raises(ScorerError) as info:
        weight_shapes(locate(hostile))
    one_line(info.value, "hostile.pt", "cannot be read")
    damaged = tmp_path / "damaged.safetensors"
    damaged.write_bytes((40).to_bytes(8, "little") + b'{"a": {"dtype": "F32", "shape": [4], "data_offsets": [0, 99]}}')
    with pytest.raises(ScorerError) as info:
        weight_shapes(locate(damaged))
    one_line(info.value, "damaged.safetensors")


@pytest.mark.parametrize("address", ["x" * 5000 + ":6379", "head:99999", "head:0", "two words:6379", "nocolon",
                                     "ray://:10001", "héad\u200b:6379", "a:b:c"])
def test_a_malformed_ray_address_is_one_line_before_ray_sees_it(address):
    from semantify.data.engines.ray_engine import check_address
    from semantify.errors import EngineError

    with pytest.raises(EngineError) as info:
        check_address(address)
    message = one_line(info.value, "is not a Ray address", "--address")
    assert len(message) < 400


@pytest.mark.parametrize("address, host, port", [("10.0.0.5:6379", "10.0.0.5", 6379),
                                                 ("ray://head-node.lab:10001", "head-node.lab", 10001),
                                                 ("[::1]:6379", "::1", 6379)])
def test_ray_addresses_users_write_are_accepted(address, host, port):
    from semantify.data.engines.ray_engine import check_address

    assert check_address(address) == (host, port)


# ---- sizes and seeds given to the library: one InputError line before anything is allocated -----
def small_problem(rows: int = 40):
    rng = np.random.default_rng(0)
    return rng.normal(size=(rows, 3)).astype(np.float32), rng.normal(size=(rows, 4)).astype(np.float32)


@pytest.mark.parametrize("options,words", [
    ({"hidden": (16_384, 16_384, 16_384)}, "makes 537,"),
    ({"hidden": (64,) * 20}, "--hidden gives 20 hidden layers"),
    ({"hidden": (0,)}, "--hidden width must be a whole number from 1"),
    ({"hidden": "800"}, "--hidden width"),
    ({"seed": -1}, "--seed must be a whole number from 0"),
    ({"epochs": 10**9}, "--epochs must be a whole number from 1 to 100,000"),
    ({"batch_size": 2.5}, "--batch-size must be a whole number"),
])
def test_training_sizes_and_seeds_are_refused_before_a_weight_is_allocated(options, words):
    from semantify.mapping.mapper import train_mapper

    scores, coefficients = small_problem()
    with pytest.raises(InputError) as info:  # (16384, 16384, 16384) would be 2 GB of weights, with Adam's 8
        train_mapper(scores, coefficients, **{"epochs": 1, **options})
    one_line(info.value, words)


@pytest.mark.parametrize("options,words", [
    ({"box_batch": 10**9}, "consistency box_batch must be a whole number from 1 to 65,536"),
    ({"round_settings": 10**9}, "consistency round_settings"),
    ({"rounds": 10**6}, "consistency rounds must be a whole number from 0 to 100"),
    ({"weight": float("inf")}, "consistency weight must be a number from 0"),
    ({"hidden": (16_384,) * 4}, "weights; at most 50,000,000"),
])
def test_consistency_settings_are_refused_before_the_score_model_is_learnt(options, words):
    from semantify.mapping.consistency import train_consistent

    scores, coefficients = small_problem()
    bounds = (np.full(4, -3.0), np.full(4, 3.0))
    with pytest.raises(InputError) as info:
        train_consistent(scores, coefficients, ["a", "b", "c"], scores.min(0), scores.max(0), bounds,
                         score_fn=lambda c: c[:, :3], epochs=1, **options)
    one_line(info.value, words)


@pytest.mark.parametrize("k_range", [(2, 10**9), (2, float("inf")), ("2", "x"), (2,), "2.." + "9" * 500, None])
def test_a_k_range_of_any_shape_is_one_line(k_range):
    from semantify.selection.clusters import parse_k_range

    with pytest.raises(SemantifyError) as info:
        parse_k_range(k_range)
    assert len(one_line(info.value, "k range")) < 300


def test_selection_counts_and_seeds_are_checked_before_any_score(toy_app_bundle, monkeypatch):
    from semantify.limits import check_candidates
    from semantify.pipeline import check_selection_settings
    from semantify.selection.select import select_descriptors

    for args, words in (((None, (2, 5), -1, "paper"), "--seed"), ((0, (2, 5), 0, "paper"), "--num-descriptors"),
                        ((None, "2..5000", 0, "paper"), "k range 2..5000"), ((None, (2, 5), 0, "best"), "'best'")):
        with pytest.raises(SemantifyError) as info:
            check_selection_settings(*args)
        one_line(info.value, words)
    with pytest.raises(InputError) as info:  # 20,000 words' correlations: 3.2 GB
        check_candidates(20_000, 300)
    one_line(info.value, "20,000 descriptors are too many", "semantify discover")
    with pytest.raises(InputError) as info:  # 5,000 words of a million samples: 20 GB of scores
        check_candidates(5_000, 1_000_000)
    one_line(info.value, "would take 20 GB", "give at most 2,147 descriptors")
    scores, _ = small_problem(60)
    with pytest.raises(InputError) as info:
        select_descriptors(scores, ["a", "b", "c"], scores[:, None], seed=-2)
    one_line(info.value, "--seed must be a whole number from 0")


@pytest.mark.parametrize("options,words", [
    ({"targets": 10**6}, "--targets must be a whole number from 0 to 1,024"),
    ({"steps": 0}, "--steps must be a whole number from 1"),
    ({"seed": -1}, "--seed must be a whole number from 0"),
    ({"theta": float("nan")}, "--theta must be a number from 0 to 1"),
    ({"fidelity_steps": 10**7}, "--fidelity-steps"),
    ({"fidelity_starts": -1}, "--fidelity-starts"),
])
def test_evaluation_counts_are_refused_before_a_mesh_is_made(toy_app_bundle, options, words):
    from semantify.evaluation.evaluate import evaluate_bundle
    from semantify.mapping.bundle import load_bundle

    with pytest.raises(InputError) as info:
        evaluate_bundle(load_bundle(toy_app_bundle.path), **options)
    one_line(info.value, words)


def test_shape_keys_whose_meshes_would_not_fit_are_refused_before_they_are_made(toy_app_bundle, tmp_path, monkeypatch):
    import semantify.apps.shapekeys as shapekeys
    from semantify.mapping.bundle import load_bundle

    bundle = load_bundle(toy_app_bundle.path)
    for options, words in (({"samples": 10**8}, "--samples must be a whole number from 1 to 65,536"),
                           ({"seed": -1}, "--seed must be a whole number from 0")):
        with pytest.raises(InputError) as info:
            shapekeys.write_shape_keys(bundle, tmp_path / "keys.glb", **options)
        one_line(info.value, words)
    monkeypatch.setattr(shapekeys, "MAX_MESH_BYTES", 1 << 20)  # a model with 100 times the toy's vertices
    with pytest.raises(InputError) as info:
        shapekeys.write_shape_keys(bundle, tmp_path / "keys.glb", samples=512)
    one_line(info.value, "--samples 512 meshes of 1,842 vertices would take 11 MB", "use at most 47")
    assert not (tmp_path / "keys.glb").exists()


@pytest.mark.parametrize("changes,words", [
    ({"seed": -1}, "--seed must be a whole number from 0"),
    ({"seed": 2**40}, "--seed must be a whole number from 0 to 4,294,967,295"),
    ({"batch_size": 10**6}, "--batch-size must be a whole number from 1 to 4,096"),
    ({"views": "front," * 100}, "--views gives 100 views"),
    ({"views": tuple({"name": f"v{i}", "azimuth": i, "elevation": 0} for i in range(65))}, "--views gives 65 views"),
    ({"gpus_per_scorer": float("nan")}, "--gpus-per-scorer nan"),
    ({"gpus_per_scorer": "many"}, "--gpus-per-scorer must be a number"),
    ({"shard": (0, 10**30)}, "at most 1,000,000,000 samples, so at most as many parts"),
])
def test_generation_settings_out_of_limits_are_one_line(changes, words):
    from semantify.data.settings import GenerationSettings

    with pytest.raises(InputError) as info:
        GenerationSettings(model="toy", **changes)
    one_line(info.value, words)


def test_a_descriptor_list_longer_than_a_file_name_is_read_as_a_list():
    from semantify.selection.descriptors import parse_descriptor_list

    words = [f"word{i}" for i in range(60)]  # 340 characters: no file may be named so, nor is it looked up as one
    assert parse_descriptor_list(",".join(words)).descriptors == tuple(words)
