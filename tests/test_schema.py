"""Every JSON file semantify reads is checked in one layer: damage is one line naming file and key.

Covers the dataset manifest and shards, the bundle's mapper.json and weights, selection.json,
descriptor files, and command-line values that used to end in tracebacks.
"""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from semantify.errors import BundleError, DatasetError, DescriptorSetError, InputError, SemantifyError
from semantify.io.schema import MAX_JSON_DEPTH, Int, Invalid, List, Obj, Str, parse_json
from tests.fixtures.cli import one_line_error, run_cli


@pytest.fixture(scope="module")
def toy_dataset(tmp_path_factory):
    """Twelve measure-scored toy samples in shards of five (three shard files)."""
    from semantify.data.generate import generate_dataset
    from semantify.default_plugins.toy import ToyModel

    out = tmp_path_factory.mktemp("schema") / "ds"
    generate_dataset(out, ToyModel(rings=12, segments=10), samples=12, scorer="measure", renderer=None, size=32,
                     shard_size=5)
    return out


@pytest.fixture
def tiny_bundle(tiny_toy_bundle):
    return tiny_toy_bundle


def copy_of(folder: Path, tmp_path: Path) -> Path:
    target = tmp_path / folder.name
    shutil.copytree(folder, target)
    return target


def edit_json(path: Path, change) -> None:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


# --------------------------------------------------------------------------------------------
# The layer itself
# --------------------------------------------------------------------------------------------
def test_schema_types_name_the_key_and_what_was_expected():
    schema = Obj({"shard_size": Int(1, 10), "views": List(Obj({"name": Str(nonempty=True)}))})
    with pytest.raises(Invalid) as info:
        schema.check({"shard_size": 0, "views": []}, "")
    assert info.value.at == "shard_size" and "from 1 to 10, not 0" in info.value.message
    with pytest.raises(Invalid) as info:
        schema.check({"shard_size": 2, "views": [{"name": 3}]}, "")
    assert info.value.at == "views[0].name"
    with pytest.raises(Invalid, match="whole number"):
        Int().check(True, "x")  # JSON true is not the number 1


def test_deep_nesting_and_nan_are_refused_before_parsing():
    with pytest.raises(DatasetError, match="levels deep"):
        parse_json("[" * 100_000 + "]" * 100_000, "m.json", DatasetError, "fix it")
    assert parse_json("[" * MAX_JSON_DEPTH + "]" * MAX_JSON_DEPTH, "m.json", DatasetError, "x") is not None
    with pytest.raises(DatasetError, match="NaN is not a JSON number"):
        parse_json('{"a": NaN}', "m.json", DatasetError, "fix it")
    assert parse_json('{"a": "[[[[ not nesting"}', "m.json", DatasetError, "x") == {"a": "[[[[ not nesting"}
    # an escaped quote does not end a string, an escaped backslash does not escape the quote after it
    assert parse_json(f'["a\\" {"[" * 100}", "b\\\\"]', "m.json", DatasetError, "x") == ['a" ' + "[" * 100, "b\\"]
    with pytest.raises(DatasetError, match="levels deep"):
        parse_json(f'["b\\\\", {"[" * 100}1{"]" * 100}]', "m.json", DatasetError, "fix it")
    # brackets after a string that never ends are inside it: not valid JSON, not too deep
    with pytest.raises(DatasetError, match="is not valid JSON"):
        parse_json('{"a": "never ends ' + "[" * 100, "m.json", DatasetError, "fix it")


# --------------------------------------------------------------------------------------------
# Dataset manifest and shards
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("key", ["model", "scorer", "space", "sampler", "samples"])
def test_manifest_missing_a_key_names_file_and_key(toy_dataset, tmp_path, key):
    from semantify.data.dataset import open_dataset

    ds = copy_of(toy_dataset, tmp_path)
    edit_json(ds / "manifest.json", lambda m: m.pop(key))
    with pytest.raises(DatasetError) as info:
        open_dataset(ds)
    assert f"manifest.json: {key} is missing" in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("key,value,expected", [
    ("shard_size", 0, "shard_size must be a whole number from 1"),
    ("samples", 10**12, "samples must be a whole number from 1 to 1000000000"),
    ("size", 100000, "size must be a whole number from 16 to 2048"),
    ("seed", -1, "seed must be a whole number from 0"),
    ("views", [{"name": "front", "azimuth": "left", "elevation": 0}], "views[0].azimuth must be a finite number"),
    ("model", {"name": 7}, "model.name must be non-empty text"),
    ("format_version", "1", "format_version must be a whole number such as 1, not '1'"),
])
def test_manifest_with_a_wrong_value_is_one_line(toy_dataset, tmp_path, key, value, expected):
    from semantify.data.dataset import open_dataset

    ds = copy_of(toy_dataset, tmp_path)
    edit_json(ds / "manifest.json", lambda m: m.__setitem__(key, value))
    with pytest.raises(DatasetError, match=expected.replace("(", r"\(").replace("[", r"\[")) as info:
        open_dataset(ds)
    assert "newer" not in str(info.value)


@pytest.mark.parametrize("damage", [b"\xff\xfe{", b"[" * 5000 + b"]" * 5000, b'{"format": "semantify-dataset", '])
def test_damaged_manifest_bytes_are_one_line(toy_dataset, tmp_path, damage):
    from semantify.data.dataset import open_dataset

    ds = copy_of(toy_dataset, tmp_path)
    (ds / "manifest.json").write_bytes(damage)
    with pytest.raises(DatasetError) as info:
        open_dataset(ds)
    assert "manifest.json" in str(info.value) and "\n" not in str(info.value)


def test_merge_with_shard_size_zero_is_one_line_on_the_command_line(toy_dataset, tmp_path):
    ds = copy_of(toy_dataset, tmp_path)
    edit_json(ds / "manifest.json", lambda m: m.__setitem__("shard_size", 0))
    one_line_error(run_cli("merge", str(ds), "--out", str(tmp_path / "merged")), "shard_size")
    assert not (tmp_path / "merged").exists()


def test_a_shard_from_a_model_of_another_dimension_is_refused(toy_dataset, tmp_path):
    from semantify.data.dataset import merge_datasets, open_dataset

    ds = copy_of(toy_dataset, tmp_path)
    shard = ds / "shard-00001.npz"
    with np.load(shard) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["coefficients"] = np.zeros((len(arrays["indices"]), 7), np.float32)  # 7 coefficients, not 4
    np.savez(shard, **arrays)
    with pytest.raises(DatasetError, match="shard-00001.npz does not belong to this dataset: it holds 7 coefficients"):
        open_dataset(ds).coefficients  # noqa: B018 - reading the shards is the test
    with pytest.raises(DatasetError, match="7 coefficients"):
        merge_datasets([ds], tmp_path / "merged")
    assert not (tmp_path / "merged").exists()  # checked before anything was written


def test_shard_with_indices_of_another_shard_is_refused(toy_dataset, tmp_path):
    from semantify.data.dataset import open_dataset

    ds = copy_of(toy_dataset, tmp_path)
    shutil.copyfile(ds / "shard-00000.npz", ds / "shard-00001.npz")
    with pytest.raises(DatasetError, match="does not hold samples 5..9"):
        open_dataset(ds).coefficients  # noqa: B018 - reading the shards is the test


def test_a_manifest_of_a_huge_run_plans_shards_lazily(toy_dataset, tmp_path):
    """1e9 samples in shards of one: len, completeness and the first range cost nothing."""
    from semantify.data.dataset import open_dataset, shard_plan

    plan = shard_plan(10**9, 1, (3, 7))
    assert len(plan) == len(range(3, 10**9, 7)) and plan[0] == range(3, 4) and plan.samples == len(plan)
    ds = copy_of(toy_dataset, tmp_path)
    edit_json(ds / "manifest.json", lambda m: (m.__setitem__("samples", 10**9), m.__setitem__("shard_size", 1)))
    assert open_dataset(ds).complete is False


# --------------------------------------------------------------------------------------------
# Bundle
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("key,value,expected", [
    ("ranges", {"tall": "wide", "wide hips": [0, 1]}, "ranges.tall must be a list of 2"),
    ("ranges", {"tall": [5, 1], "wide hips": [0, 1]}, "ranges.tall runs from 5 down to 1"),
    ("defaults", {"tall": None, "wide hips": 1}, "defaults.tall must be a finite number"),
    ("defaults", {"wide hips": 1}, "defaults has no entry for descriptor 'tall'"),
    ("model", "toy", "model must be an object"),
    ("templates", "a photo of {}", "templates must be a list"),
    ("hidden", [-5], "hidden[0] must be a whole number from 1"),
    ("hidden", [10**9], "hidden[0] must be a whole number from 1 to 16384"),
    ("hidden", [16384, 16384], "describes a network of"),
    ("weights_file", "../../etc/passwd", "weights_file must be a file name inside the bundle"),
    ("descriptors", ["tall", "tall\u200b"], "invisible character U+200B"),
    ("format_version", "1", "format_version must be a whole number such as"),
    ("bounds", {"low": [0, 0], "high": [1, 1]}, "bounds must give a low <= high for each of the 4 coefficients"),
    ("random_pool", [[1.0]], "random_pool[0] has 1 scores for 2 descriptors"),
    ("units", {"tall": 3}, "units.tall must be text"),
])
def test_mapper_json_with_wrong_types_is_one_line(tiny_bundle, tmp_path, key, value, expected):
    from semantify.mapping.bundle import load_bundle

    b = copy_of(tiny_bundle, tmp_path)
    edit_json(b / "mapper.json", lambda m: m.__setitem__(key, value))
    with pytest.raises(BundleError) as info:
        load_bundle(b)
    assert expected in str(info.value) and "\n" not in str(info.value)


def test_mapper_json_with_invalid_utf8_or_deep_nesting_is_one_line(tiny_bundle, tmp_path):
    b = copy_of(tiny_bundle, tmp_path)
    for damage in (b'{"format": "semantify-bundle\xff"}', b"[" * 20000 + b"]" * 20000):
        (b / "mapper.json").write_bytes(damage)
        one_line_error(run_cli("export", str(b), "--out", str(tmp_path / "x.obj")), "mapper.json")


def test_a_bundle_with_non_finite_weights_does_not_load(tiny_bundle, tmp_path):
    from safetensors.torch import load_file, save_file

    from semantify.mapping.bundle import load_bundle

    b = copy_of(tiny_bundle, tmp_path)
    state = load_file(str(b / "mapper.safetensors"))
    state["net.0.weight"][0, 0] = float("nan")
    save_file(state, str(b / "mapper.safetensors"))
    with pytest.raises(BundleError, match="NaN or infinite values .* diverged"):
        load_bundle(b)


def test_selection_report_with_wrong_types_is_one_line(toy_dataset, tmp_path):
    from semantify.errors import SelectionError
    from semantify.pipeline import read_selection_report

    report = tmp_path / "selection.json"
    report.write_text(json.dumps({"format": "semantify-selection", "format_version": 1, "selected": "tall"}))
    with pytest.raises(SelectionError, match="selection.json: selected must be a list"):
        read_selection_report(report)
    report.write_bytes(b'{"format": "semantify-selection", "selected": ["t\xc3"]}')
    with pytest.raises(SelectionError, match="not UTF-8"):
        read_selection_report(report)


# --------------------------------------------------------------------------------------------
# Descriptor lists
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("word", ["tall\u200b", "ta\x00ll", "wide\u2028hips", "\u200b"])
def test_invisible_characters_are_not_descriptor_words(tmp_path, word):
    from semantify.interfaces import DescriptorSet
    from semantify.selection.descriptors import parse_descriptor_list, read_descriptor_file

    text = tmp_path / "words.txt"
    text.write_text(f"fat\n{word}\n", encoding="utf-8")
    with pytest.raises(DescriptorSetError, match=r"U\+") as info:
        read_descriptor_file(text)
    assert "words.txt:2" in str(info.value)
    js = tmp_path / "words.json"
    js.write_text(json.dumps(["fat", word]))
    with pytest.raises(DescriptorSetError, match=r"U\+"):
        read_descriptor_file(js)
    with pytest.raises(DescriptorSetError, match=r"U\+"):
        parse_descriptor_list(f"fat,{word}")
    with pytest.raises(DescriptorSetError, match=r"U\+"):
        DescriptorSet("x", ("fat", word))


def test_a_descriptor_file_may_use_wide_spaces_and_a_bom(tmp_path):
    from semantify.selection.descriptors import read_descriptor_file

    path = tmp_path / "words.txt"
    path.write_text("\ufefffat\nlong\u00a0legs\n", encoding="utf-8")
    assert read_descriptor_file(path).descriptors == ("fat", "long legs")


def test_one_descriptor_on_the_command_line_is_that_descriptor():
    from semantify.errors import UnknownNameError
    from semantify.selection.descriptors import parse_descriptor_list

    assert parse_descriptor_list("tall").descriptors == ("tall",)
    assert parse_descriptor_list("long legs").descriptors == ("long legs",)
    with pytest.raises(UnknownNameError, match="did you mean 'smplx-male'"):
        parse_descriptor_list("smplx-mal")  # a typo of a preset stays an error


@pytest.mark.parametrize("content", [
    b'{"descriptors": "fat"}', b'{"descriptors": ["fat"], "synonyms": [["fat"]]}',
    b'{"descriptors": ["fat"], "variant": {"gender": [1]}}', b"\xff\xfe", b"[" * 9000,
])
def test_damaged_descriptor_json_is_one_line(tmp_path, content):
    from semantify.selection.descriptors import read_descriptor_file

    path = tmp_path / "words.json"
    path.write_bytes(content)
    with pytest.raises(DescriptorSetError) as info:
        read_descriptor_file(path)
    assert "words.json" in str(info.value) and "\n" not in str(info.value)


# --------------------------------------------------------------------------------------------
# Command-line values
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("args,part", [
    (["--seed", "-1"], "--seed"),
    (["--size", "100000"], "--size"),
    (["--samples", "1000000000000"], "--samples"),
    (["--gender", "male"], "model 'toy' has no option 'gender'"),
])
def test_bad_generate_values_are_one_line_errors(tmp_path, args, part):
    one_line_error(run_cli("generate", "-p", "toy", "--scorer", "measure", "--out", str(tmp_path / "d"), *args), part)
    assert not (tmp_path / "d").exists()


def test_the_library_refuses_the_same_values(toy_model, tmp_path):
    from semantify.data.generate import generate_dataset

    for kwargs, part in (({"seed": -1}, "--seed"), ({"size": 100000}, "--size"), ({"samples": 10**12}, "--samples")):
        with pytest.raises(InputError, match=part):
            generate_dataset(tmp_path / "d", toy_model, scorer="measure", renderer=None, **{"samples": 4, **kwargs})
    with pytest.raises(InputError, match="seed must be a whole number of at least 0"):
        toy_model.spaces["shape"].sampler.sample([0], -1)


def test_an_option_a_model_does_not_take_lists_those_it_takes():
    import semantify

    with pytest.raises(InputError, match="model 'toy' has no option 'gender' .*its options: rings, segments"):
        semantify.get_model("toy", gender="male")


def test_export_force_onto_a_folder_is_refused_and_keeps_the_folder(tiny_bundle, tmp_path):
    folder = tmp_path / "out.obj"
    folder.mkdir()
    (folder / "mine.txt").write_text("keep me")
    one_line_error(run_cli("export", str(tiny_bundle), "--out", str(folder), "--force"), "is a folder")
    assert (folder / "mine.txt").read_text() == "keep me"


# --------------------------------------------------------------------------------------------
# Fuzzing: mutated JSON files
# --------------------------------------------------------------------------------------------
ODD_VALUES = [None, -1, 0, 10**12, 1.5, -1e308, "text", "", "\u200b", [], {}, True, [[[[1]]]], {"a": None}]


def json_paths(value, prefix=()):
    yield prefix
    if isinstance(value, dict):
        for k, v in value.items():
            yield from json_paths(v, (*prefix, k))
    elif isinstance(value, list):
        for i, v in enumerate(value[:3]):
            yield from json_paths(v, (*prefix, i))


def mutate_json(data, rng):
    """A copy with one value replaced by an odd one, or one key deleted, at a random place."""
    data = copy.deepcopy(data)
    paths = [p for p in json_paths(data) if p]
    path = paths[int(rng.integers(len(paths)))]
    parent = data
    for step in path[:-1]:
        parent = parent[step]
    if isinstance(parent, dict) and rng.random() < 0.25:
        del parent[path[-1]]
    else:
        parent[path[-1]] = copy.deepcopy(ODD_VALUES[int(rng.integers(len(ODD_VALUES)))])
    return data


def mutate_bytes(raw: bytes, rng) -> bytes:
    b = bytearray(raw)
    i = int(rng.integers(len(b)))
    choice = rng.integers(3)
    if choice == 0:
        return bytes(b[:i])
    if choice == 1:
        b[i] = int(rng.integers(128, 256))
        return bytes(b)
    return bytes(b[:i]) + b"[" * 3000 + bytes(b[i:])


def fuzz(path: Path, read, rng, count: int = 60, error: type[Exception] = SemantifyError, damage=None) -> dict[str, int]:
    """Write ``count`` damaged versions of ``path`` (``damage(raw, n, rng)``; by default JSON
    values swapped for odd ones, or damaged bytes); ``read()`` must succeed or raise ``error``
    in one line, never anything else. Restores the file; returns the outcomes."""
    original = path.read_bytes()
    if damage is None:
        data = json.loads(original)

        def damage(raw, n, rng):
            return json.dumps(mutate_json(data, rng)).encode() if n % 4 else mutate_bytes(raw, rng)

    outcome = {"read": 0, "refused": 0}
    for n in range(count):
        path.write_bytes(damage(original, n, rng))
        try:
            read()
            outcome["read"] += 1
        except error as exc:
            assert "\n" not in str(exc)
            outcome["refused"] += 1
    path.write_bytes(original)
    return outcome


def test_mutated_manifests_give_a_dataset_error_or_a_usable_dataset(toy_dataset, tmp_path):
    from semantify.data.dataset import open_dataset

    ds = copy_of(toy_dataset, tmp_path)

    def read():
        d = open_dataset(ds)
        d.coefficients, d.complete, d.views, d.embedding_views  # noqa: B018 - what the commands touch

    assert fuzz(ds / "manifest.json", read, np.random.default_rng(1))["refused"] > 10


def test_mutated_mapper_json_gives_a_bundle_error_or_a_working_bundle(tiny_bundle, tmp_path):
    from semantify.mapping.bundle import load_bundle

    b = copy_of(tiny_bundle, tmp_path)

    def read():
        bundle = load_bundle(b)
        assert np.isfinite(bundle.predict({})).all()
        bundle.dataset_facts()
        bundle.selection  # noqa: B018

    assert fuzz(b / "mapper.json", read, np.random.default_rng(2))["refused"] > 10


def test_mutated_selection_and_descriptor_files_give_one_line_errors(tmp_path):
    from semantify.pipeline import read_selection_report
    from semantify.selection.descriptors import read_descriptor_file

    report = tmp_path / "selection.json"
    report.write_text(json.dumps({"format": "semantify-selection", "format_version": 1, "selected": ["tall", "fat"],
                                  "templates": ["a photo of a {} person"]}))
    assert fuzz(report, lambda: read_selection_report(report), np.random.default_rng(3))["refused"] > 10
    words = tmp_path / "words.json"
    words.write_text(json.dumps({"name": "w", "descriptors": ["fat", "thin", "tall"], "antonyms": [["fat", "thin"]],
                                 "templates": ["a {} body"], "variant": {"gender": "male"}}))
    assert fuzz(words, lambda: read_descriptor_file(words), np.random.default_rng(4))["refused"] > 10


def test_mutated_photos_give_an_input_error_or_an_image(tmp_path):
    """Photos (image-to-shape, the sliders' upload) are files from users too."""
    import io

    from PIL import Image

    from semantify.apps.image_to_shape import load_image

    rng = np.random.default_rng(5)
    originals = []
    for fmt in ("PNG", "JPEG"):
        buf = io.BytesIO()
        Image.fromarray(rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)).save(buf, format=fmt)
        originals.append(buf.getvalue())
    for raw in originals:
        for _ in range(80):
            try:
                assert load_image(mutate_bytes(raw, rng), name="photo").ndim == 3
            except InputError as exc:
                assert "\n" not in str(exc)


def test_a_small_png_declaring_a_huge_image_is_refused_before_decoding():
    import io
    import struct
    import zlib

    from semantify.apps.image_to_shape import load_image

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 60000, 60000, 8, 2, 0, 0, 0)) \
        + chunk(b"IDAT", zlib.compress(b"\x00" * 1000)) + chunk(b"IEND", b"")
    with pytest.raises(InputError, match="pixels"):
        load_image(io.BytesIO(png).getvalue(), name="bomb.png")


def cut_or_flip(raw: bytes, n: int, rng, header: int = 200) -> bytes:
    """A cut, or a few flipped bytes in the header (first ``header`` bytes) or anywhere."""
    b = bytearray(raw)
    if n % 3 == 0:
        return bytes(b[: int(rng.integers(len(b)))])
    for _ in range(int(rng.integers(1, 6))):
        b[int(rng.integers(0, header if n % 2 else len(b)))] = int(rng.integers(256))
    return bytes(b)


def test_mutated_shards_give_a_dataset_error_or_the_samples(toy_dataset, tmp_path):
    from semantify.data.dataset import open_dataset

    ds = copy_of(toy_dataset, tmp_path)

    def read():
        d = open_dataset(ds)
        assert d.coefficients.shape[1] == 4 and len(d.indices) == len(d.embeddings)

    assert fuzz(ds / "shard-00001.npz", read, np.random.default_rng(6), error=DatasetError, damage=cut_or_flip)["refused"] > 10


def test_mutated_bundle_weights_give_a_bundle_error_or_a_working_bundle(tiny_bundle, tmp_path):
    from semantify.mapping.bundle import load_bundle

    b = copy_of(tiny_bundle, tmp_path)

    def read():
        assert np.isfinite(load_bundle(b).predict({})).all()

    assert fuzz(b / "mapper.safetensors", read, np.random.default_rng(7), error=BundleError,
                damage=cut_or_flip)["refused"] > 10


def test_mutated_descriptor_text_files_give_one_line_errors(tmp_path):
    from semantify.selection.descriptors import read_descriptor_file

    path = tmp_path / "words.txt"
    raw = b"fat\nthin  # opposite\n\ntall\nlong legs\n"
    rng = np.random.default_rng(8)
    for _ in range(80):
        path.write_bytes(mutate_bytes(raw, rng) if rng.random() < 0.5 else bytes(
            rng.integers(0, 256, size=int(rng.integers(1, 40)), dtype=np.uint8)))
        try:
            assert read_descriptor_file(path).descriptors
        except DescriptorSetError as exc:
            assert "\n" not in str(exc)


@pytest.mark.parametrize("options,expected", [({"rings": "abc"}, "rings='abc', which must be a whole number"),
                                              ({"rings": 10**9}, "rings must be from 4 to 512")])
def test_stored_model_options_of_the_wrong_type_or_size_are_one_line(tiny_bundle, tmp_path, options, expected):
    b = copy_of(tiny_bundle, tmp_path)
    edit_json(b / "mapper.json", lambda m: m["model"].__setitem__("options", options))
    one_line_error(run_cli("export", str(b), "--out", str(tmp_path / "x.obj")), expected)
