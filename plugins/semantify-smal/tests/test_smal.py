"""SMAL from synthetic official-format files: vertices, family Gaussians, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from semantify_smal.model import SMAL, view_axes

import semantify
from semantify.errors import InputError, ModelFilesNotFoundError
from tests.fixtures.cli import one_line_error, run_cli
from tests.fixtures.modelfiles import reference_vertices, write_smal

pytestmark = pytest.mark.usefixtures("no_user_models")


@pytest.mark.parametrize("protocol", [0, 2])
def test_smal_shape_and_posed_vertices_match_numpy(tmp_path, protocol):
    _, a = write_smal(tmp_path, protocol=protocol)
    model = semantify.get_model("smal", model_path=tmp_path)
    rng = np.random.default_rng(4)
    betas = rng.normal(size=10).astype(np.float32)
    pose = rng.normal(0, 0.3, (33, 3)).astype(np.float32)
    np.testing.assert_allclose(model.vertices(shape=betas)[0].numpy(), reference_vertices(a, betas), atol=1e-5)
    np.testing.assert_allclose(model.vertices(shape=betas, pose=pose)[0].numpy(),
                               reference_vertices(a, betas, pose), atol=1e-5)


def test_starting_at_a_family_uses_its_mean(tmp_path):
    _, a = write_smal(tmp_path)
    model = SMAL(model_path=tmp_path, family="dogs")
    dog = a.extra["cluster_means"][1, :10]
    np.testing.assert_allclose(model.spaces["shape"].neutral_array(), dog, rtol=1e-6)
    np.testing.assert_allclose(model.neutral_vertices(), reference_vertices(a, dog), atol=1e-5)
    assert model.options == {"num_betas": 10, "sampler": "normal", "family": "dog"}


def test_family_sampler_draws_around_the_family_means(tmp_path):
    _, a = write_smal(tmp_path)
    model = SMAL(model_path=tmp_path, sampler="families", family="horse")
    draws = model.spaces["shape"].sampler.sample(range(4000), seed=0)
    mean, cov = a.extra["cluster_means"][2, :10], a.extra["cluster_cov"][2, :10, :10]
    np.testing.assert_allclose(draws.mean(0), mean, atol=4 * np.sqrt(np.diag(cov).max() / 4000) + 1e-3)
    all_families = SMAL(model_path=tmp_path, sampler="families").spaces["shape"].sampler.describe()
    assert all_families["families"] == ["cat", "dog", "horse", "cow", "hippo"]
    assert json.dumps(model.options)


def test_family_data_file_missing_is_named(tmp_path):
    write_smal(tmp_path, data_file=False)
    SMAL(model_path=tmp_path)  # not needed for the plain sampler
    with pytest.raises(ModelFilesNotFoundError, match="smal_CVPR2017_data.pkl"):
        SMAL(model_path=tmp_path, sampler="families")


def test_unknown_family_lists_the_families(tmp_path):
    write_smal(tmp_path)
    with pytest.raises(InputError, match="cat, dog, horse, cow, hippo"):
        SMAL(model_path=tmp_path, family="unicorn")


def test_view_axes_find_up_and_front_of_a_quadruped():
    rng = np.random.default_rng(0)
    body = np.c_[rng.uniform(-1, 1, 2000), rng.uniform(0.5, 0.8, 2000), rng.uniform(-0.2, 0.2, 2000)]
    head = np.c_[rng.uniform(1.0, 1.3, 800), rng.uniform(0.6, 0.9, 800), rng.uniform(-0.1, 0.1, 800)]
    legs = np.c_[rng.choice([-0.8, 0.8], 300), rng.uniform(0, 0.5, 300), rng.uniform(-0.2, 0.2, 300)]
    up, front = view_axes(np.concatenate([body, head, legs]))
    assert up == (0.0, 1.0, 0.0) and front == (1.0, 0.0, 0.0)


def test_an_option_smal_does_not_take_is_named(tmp_path):
    write_smal(tmp_path)
    with pytest.raises(InputError, match="has no option 'gender'; its options: num_betas"):
        SMAL(model_path=tmp_path, gender="male")


def test_fit_model_reaches_smal_constructor_options_from_the_cli(tmp_path):
    write_smal(tmp_path / "files")
    out = tmp_path / "run"
    r = run_cli("fit-model", "--plugin", "smal", "--model-path", tmp_path / "files", "--model-option", "family=dog",
                 "--model-option", "num_betas=20", "--scorer", "measure", "--samples", "120", "--views", "front",
                 "--descriptors", "height,volume,chest girth", "--epochs", "3", "--out", out,
                 # what is tested is the options' way to the model: the quickest dataset, selection and training
                 "--size", "32", "--no-wordnet", "--selection", "paper", "--no-consistency")
    assert r.returncode == 0, r.stderr
    manifest = json.loads((out / "dataset" / "manifest.json").read_text())
    assert manifest["model"]["options"] == {"num_betas": 20, "sampler": "normal", "family": "dog"}
    assert len(manifest["coefficient_names"]) == 20
    meta = json.loads((out / "bundle" / "mapper.json").read_text())
    assert meta["coefficient_dim"] == 20 and meta["model"]["options"]["family"] == "dog"


@pytest.mark.parametrize(("option", "message"), [
    ("gender=male", "--model-option gender: model 'smal' has no option 'gender'; its options: num_betas, sampler, family"),
    ("num_betas=lots", "--model-option num_betas=lots: give a whole number"),
    ("family", "--model-option 'family' is not KEY=VALUE"),
])
def test_a_model_option_smal_does_not_take_is_one_line_listing_those_it_does(tmp_path, option, message):
    r = run_cli("generate", "--plugin", "smal", "--model-option", option, "--scorer", "measure", "--out", tmp_path / "d")
    assert one_line_error(r).startswith(f"error: {message}")
    assert not (tmp_path / "d").exists()


def test_model_options_are_converted_to_the_constructor_types():
    from semantify.commands._options import model_options

    assert model_options("smal", ["num_betas=20", "family=none"]) == {"num_betas": 20, "family": None}
    assert model_options("flame", ["num_betas=20", "num_expression=5"], gender="female") == {
        "num_betas": 20, "num_expression": 5, "gender": "female"}
    assert model_options("smplx", ["num_expression=7"]) == {"num_expression": 7}
