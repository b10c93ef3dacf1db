"""What third-party readers and the file system refuse is one line naming the file; types are
checked by the schema (text "false" is not a boolean), a newer format is refused as such, and a
finite number out of range is not called infinite."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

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
