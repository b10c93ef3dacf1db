"""``semantify export``: the mesh the sliders show, as a file other tools load unchanged."""

from __future__ import annotations

import json

import numpy as np
import pytest

from semantify.apps.export import export_mesh, parse_assignments, read_mesh_vertices
from semantify.errors import InputError
from semantify.mapping.bundle import load_bundle
from tests.fixtures.cli import one_line_error, run_cli


@pytest.fixture(scope="module")
def bundle(toy_app_bundle):
    return load_bundle(toy_app_bundle.path)


@pytest.mark.parametrize("suffix", ["obj", "ply", "glb"])
def test_exported_file_loads_back_with_the_vertices_the_library_computes(bundle, tmp_path, suffix):
    values = {"tall": 31.0, "wide hips": 12.5}
    result = export_mesh(bundle, tmp_path / f"body.{suffix}", values=values)
    loaded = read_mesh_vertices(result.mesh_path)
    expected = bundle.vertices(values)
    assert loaded.shape == expected.shape  # no vertex merged, split or dropped
    np.testing.assert_allclose(loaded, expected, atol=1e-6)
    faces = __import__("trimesh").load(str(result.mesh_path), process=False, force="mesh").faces
    assert np.array_equal(faces, bundle.model.faces)


def test_parameters_json_beside_the_mesh_rebuilds_it(bundle, tmp_path):
    result = export_mesh(bundle, tmp_path / "body.glb", values={"big belly": 33.0})
    doc = json.loads((tmp_path / "body.json").read_text())
    assert doc["descriptors"]["big belly"] == 33.0
    assert doc["descriptors"]["tall"] == pytest.approx(bundle.defaults["tall"])  # unset: the default
    coefficients = np.array(doc["coefficients"]["shape"], np.float32)
    rebuilt = bundle.model.vertices(shape=coefficients)[0].numpy()
    np.testing.assert_allclose(rebuilt, result.vertices, atol=1e-6)
    assert doc["model"]["name"] == "toy" and doc["space"] == "shape"


def test_raw_override_sets_one_coefficient_after_the_mapper(bundle, tmp_path):
    plain = export_mesh(bundle, tmp_path / "a.ply", values={"tall": 25.0})
    raw = export_mesh(bundle, tmp_path / "b.ply", values={"tall": 25.0}, raw={"shape2": 1.5})
    assert raw.coefficients[2] == 1.5
    np.testing.assert_array_equal(np.delete(raw.coefficients, 2), np.delete(plain.coefficients, 2))
    by_label = export_mesh(bundle, tmp_path / "c.ply", values={"tall": 25.0}, raw={"hip girth": 1.5})
    np.testing.assert_array_equal(by_label.vertices, raw.vertices)
    assert not np.allclose(raw.vertices, plain.vertices)


def test_unknown_descriptor_error_lists_the_bundles_descriptors(bundle, tmp_path):
    with pytest.raises(InputError) as info:
        export_mesh(bundle, tmp_path / "x.glb", values={"fat": 30})
    message = str(info.value)
    assert "'fat'" in message and all(repr(d) in message for d in bundle.descriptors)
    assert not list(tmp_path.iterdir())  # nothing written


def test_cli_set_with_unknown_descriptor_is_one_clear_line(toy_app_bundle, tmp_path):
    out = tmp_path / "m.glb"
    result = run_cli("export", toy_app_bundle.path, "--set", "fat=30", "--set", "long legs=25", "--out", out)
    one_line_error(result, "no descriptor 'fat'", "'broad shoulders'")
    assert not out.exists()


def test_cli_export_writes_mesh_and_parameters(toy_app_bundle, tmp_path):
    out = tmp_path / "m.obj"
    result = run_cli("export", str(toy_app_bundle.path), "--set", "broad shoulders=35", "--raw", "shape0=1.2",
                     "--out", str(out))
    assert result.returncode == 0, result.stderr
    doc = json.loads(out.with_suffix(".json").read_text())
    assert doc["coefficients"]["shape"][0] == pytest.approx(1.2)
    bundle = load_bundle(toy_app_bundle.path)
    expected = export_mesh(bundle, tmp_path / "lib.obj", values={"broad shoulders": 35}, raw={"shape0": 1.2})
    np.testing.assert_allclose(read_mesh_vertices(out), expected.vertices, atol=1e-6)


def test_existing_file_is_kept_unless_forced(bundle, tmp_path):
    target = tmp_path / "body.ply"
    target.write_text("mine")
    with pytest.raises(InputError, match="already exists.*--force"):
        export_mesh(bundle, target)
    assert target.read_text() == "mine"
    export_mesh(bundle, target, overwrite=True)
    assert read_mesh_vertices(target).shape[0] == bundle.model.num_vertices
    assert sorted(p.name for p in tmp_path.iterdir()) == ["body.json", "body.ply"]  # no temporary files left


def test_bad_assignments_and_formats_are_clear_errors(bundle, tmp_path):
    assert parse_assignments(["long legs=25", "a=b=3"]) == {"long legs": 25.0, "a=b": 3.0}
    with pytest.raises(InputError, match="NAME=VALUE"):
        parse_assignments(["fat"])
    with pytest.raises(InputError, match="not a number"):
        parse_assignments(["fat=lots"])
    with pytest.raises(InputError, match=r"\.obj, \.ply or \.glb"):
        export_mesh(bundle, tmp_path / "body.stl")
    with pytest.raises(InputError, match="no coefficient 'shape9'|out of range"):
        export_mesh(bundle, tmp_path / "body.ply", raw={"shape9": 1.0})
