"""What a new user's first session hit: hints for wrong names, values outside a slider's range,
file modes, relative paths, progress bars and tables that tell the truth."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np
import pytest

import semantify
from semantify.errors import InputError, UnknownNameError
from tests.fixtures.cli import one_line_error, run_cli


@pytest.fixture
def small_bundle(tiny_toy_bundle):
    return tiny_toy_bundle


# --------------------------------------------------------------------------------------------
# Names
# --------------------------------------------------------------------------------------------
class BrokenPlugin:
    """A third-party plugin whose registration fails (as a bad import inside it would)."""

    @semantify.hookimpl
    def register_models(self, register):
        raise ImportError("No module named 'trimesh_extras'")


def test_an_unknown_model_names_the_plugin_that_failed_to_load(fresh_plugins):
    fresh_plugins.register(BrokenPlugin(), "semantify-bodies")
    with pytest.raises(UnknownNameError) as info:
        semantify.get_model("bodies")
    message = str(info.value)
    assert "unknown model 'bodies'" in message
    assert "plugin 'semantify-bodies' failed to load" in message and "trimesh_extras" in message
    assert "semantify plugins" in message and "\n" not in message


def test_a_plugins_name_given_for_its_model_is_answered_with_the_models_name():
    result = run_cli("generate", "--plugin", "example", "--scorer", "measure", "--out", "never-made")
    one_line_error(result, "it is a plugin; its models: blob", "did you mean 'blob'")


# --------------------------------------------------------------------------------------------
# Export
# --------------------------------------------------------------------------------------------
def test_export_refuses_a_value_far_outside_the_slider_range_unless_asked(small_bundle, tmp_path):
    result = run_cli("export", small_bundle, "--out", tmp_path / "tall.obj", "--set", "tall=28000")
    one_line_error(result, "outside the slider's range", "--extrapolate")
    assert not (tmp_path / "tall.obj").exists()
    from semantify.apps.export import export_mesh

    bundle = semantify.load_bundle(small_bundle)
    lo, hi = bundle.ranges["tall"]
    with pytest.raises(InputError, match="outside the slider's range"):
        export_mesh(bundle, tmp_path / "a.obj", values={"tall": hi + (hi - lo)})
    done = export_mesh(bundle, tmp_path / "a.obj", values={"tall": hi + (hi - lo)}, extrapolate=True)
    assert done.mesh_path.exists()


def test_the_docs_trimesh_call_reads_an_exported_glb(small_bundle, tmp_path):
    import trimesh

    from semantify.apps.export import export_mesh

    bundle = semantify.load_bundle(small_bundle)
    path = export_mesh(bundle, tmp_path / "body.glb", values={}).mesh_path
    docs = (Path(__file__).resolve().parents[1] / "docs" / "apps.md").read_text(encoding="utf-8")
    assert 'trimesh.load(path, process=False, force="scene").to_mesh()' in docs and "read_mesh_vertices" in docs
    from semantify.apps.export import read_mesh_vertices

    expected = bundle.vertices({})
    np.testing.assert_allclose(read_mesh_vertices(path), expected, atol=1e-5)  # the file's own coordinates
    # as a viewer places it: the toy is +Y-up already, so only lifted until its feet touch y = 0
    standing = np.asarray(trimesh.load(path, process=False, force="scene").to_mesh().vertices)
    np.testing.assert_allclose(standing, expected - [0.0, expected[:, 1].min(), 0.0], atol=1e-5)


def test_exported_files_and_bundles_have_the_mode_the_umask_gives(small_bundle, tmp_path):
    from semantify.apps.export import export_mesh
    from tests.fixtures.apps import make_toy_bundle

    old = os.umask(0o022)
    try:
        result = export_mesh(semantify.load_bundle(small_bundle), tmp_path / "body.ply", values={})
        bundle = make_toy_bundle(tmp_path / "b", {"tall": 0}, samples=32, epochs=1).path
    finally:
        os.umask(old)
    for path in (result.mesh_path, result.parameters_path):
        assert stat.S_IMODE(path.stat().st_mode) == 0o644, oct(path.stat().st_mode)
    assert stat.S_IMODE(bundle.stat().st_mode) == 0o755


# --------------------------------------------------------------------------------------------
# Paths, bars, tables
# --------------------------------------------------------------------------------------------
def test_a_relative_clip_model_path_is_stored_absolute(tiny_clip, tmp_path, monkeypatch):
    import shutil

    shutil.copy(tiny_clip.model, tmp_path / "tiny.json")
    shutil.copy(tiny_clip.weights, tmp_path / "tiny.safetensors")
    monkeypatch.chdir(tmp_path)
    scorer = semantify.get_scorer("clip", model="tiny.json", weights="tiny.safetensors", device="cpu")
    options = scorer.reference()["options"]
    assert options["model"] == str(tmp_path / "tiny.json") and options["weights"] == str(tmp_path / "tiny.safetensors")
    monkeypatch.chdir(tmp_path.parent)  # the manifest is read from another folder: the files are still found
    again = semantify.get_scorer("clip", **{**options, "device": "cpu"})
    assert again.reference()["weights_id"] == scorer.reference()["weights_id"]


def test_reusing_a_finished_dataset_shows_no_progress_bar(tmp_path):
    args = ("generate", "-p", "toy", "--scorer", "measure", "--samples", "6", "--size", "32", "--out", str(tmp_path / "d"))
    first = run_cli(*args)
    assert first.returncode == 0, first.stderr
    again = run_cli(*args)
    assert again.returncode == 0 and "6 samples in" in again.stdout
    assert "generating" not in again.stdout + again.stderr


def test_semantify_plugins_keeps_whole_names_when_piped():
    result = run_cli("plugins")
    assert result.returncode == 0
    assert "semantify-example" in result.stdout and "…" not in result.stdout


@pytest.mark.parametrize("plugin", ["anny", "toy"])
def test_a_gender_for_a_model_without_genders_is_one_line_naming_its_options(plugin, tmp_path):
    result = run_cli("generate", "-p", plugin, "--gender", "male", "--scorer", "measure", "--samples", "4",
                     "--out", str(tmp_path / "d"))
    one_line_error(result, f"model '{plugin}' has no option 'gender'", "its options:")
    assert not (tmp_path / "d").exists()
