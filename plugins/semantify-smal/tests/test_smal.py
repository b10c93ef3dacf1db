"""SMAL from synthetic official-format files: vertices, family Gaussians, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from semantify_smal.model import SMAL, view_axes

import semantify
from semantify.errors import InputError, ModelFilesNotFoundError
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
