"""The built-in toy model: deterministic, batched, with orthonormal local bases."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import semantify
from semantify.default_plugins.toy import ToyModel
from semantify.errors import InputError


def test_vertices_are_a_deterministic_function_of_the_coefficients(toy_model):
    rng = np.random.default_rng(0)
    betas = rng.standard_normal((5, 4)).astype(np.float32)
    expr = rng.standard_normal((5, 2)).astype(np.float32)
    a = toy_model.vertices(shape=betas, expression=expr)
    b = ToyModel().vertices(shape=betas, expression=expr)  # a second instance: same result
    assert a.shape == (5, toy_model.num_vertices, 3)
    assert torch.equal(a, b)
    # linear in the coefficients, row by row
    single = toy_model.vertices(shape=betas[2], expression=expr[2])
    assert torch.allclose(a[2], single[0], atol=1e-6)
    assert not torch.allclose(a[0], a[1])


def test_spaces_not_given_stay_neutral(toy_model):
    neutral = toy_model.vertices()
    only_shape = toy_model.vertices(shape=np.zeros(4), expression=None)
    assert torch.equal(neutral, only_shape)
    assert neutral.shape[0] == 1


def test_height_coefficient_makes_the_figure_taller(toy_model):
    h0 = float(toy_model.vertices()[0, :, 1].max())
    h2 = float(toy_model.vertices(shape=np.array([2.0, 0, 0, 0]))[0, :, 1].max())
    assert 1.69 < h0 < 1.71 and h2 > h0 + 0.1


def test_bases_are_orthogonal_and_unit_coefficient_moves_a_vertex_by_its_scale(toy_model):
    dirs = np.concatenate([toy_model.shapedirs, toy_model.exprdirs], axis=2)  # (V, 3, 6)
    flat = dirs.reshape(-1, dirs.shape[2])
    gram = flat.T @ flat
    off_diagonal = gram - np.diag(np.diag(gram))
    assert np.abs(off_diagonal[:4, :4]).max() < 1e-6  # within a space: orthogonal
    assert np.allclose(np.linalg.norm(toy_model.shapedirs, axis=1).max(0), 0.06, atol=1e-6)


def test_shoulder_and_hip_bases_move_disjoint_vertices(toy_model):
    moved = np.linalg.norm(toy_model.shapedirs, axis=1) > 1e-6  # (V, 4)
    assert not np.any(moved[:, 1] & moved[:, 2])


def test_bad_coefficients_give_clear_errors(toy_model):
    with pytest.raises(InputError, match="takes 4 coefficients per sample, got shape"):
        toy_model.vertices(shape=np.zeros(3))
    with pytest.raises(InputError, match="has no space 'betas'; its spaces: shape, expression"):
        toy_model.vertices(betas=np.zeros(4))
    with pytest.raises(InputError, match="has no pose 'a-pose'"):
        toy_model.vertices(pose="a-pose")


def test_mesh_is_closed_and_consistently_oriented(toy_model):
    trimesh = pytest.importorskip("trimesh")
    mesh = trimesh.Trimesh(toy_model.neutral_vertices(), toy_model.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0  # outward normals


def test_public_api_builds_the_toy_by_name(fresh_plugins):
    assert "toy" in semantify.list_models()
    model = semantify.get_model("toy", rings=24, segments=16)
    assert model.options == {"rings": 24, "segments": 16}
    assert model.reference()["file_hash"].startswith("sha256:")


def test_vertices_array_is_the_batched_numpy_mesh(toy_model):
    coefficients = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.5, 0.0]], np.float32)
    arrays = toy_model.vertices_array(shape=coefficients)
    assert isinstance(arrays, np.ndarray) and arrays.dtype == np.float32 and arrays.shape == (2, toy_model.num_vertices, 3)
    np.testing.assert_array_equal(arrays, toy_model.vertices(shape=coefficients).numpy())
    # the height coefficient makes the first figure taller than the neutral one
    assert np.ptp(arrays[0, :, 1]) > np.ptp(toy_model.neutral_vertices()[:, 1]) + 0.01


def test_each_toy_model_has_arrays_of_its_own():
    first, second = ToyModel(), ToyModel()
    first.v_template[:, 1] *= 2.0  # a caller may change a model's arrays in place
    first.shapedirs[:] = 0.0
    assert np.ptp(second.v_template[:, 1]) == pytest.approx(np.ptp(first.v_template[:, 1]) / 2)
    assert np.abs(second.shapedirs).max() > 0 and np.abs(ToyModel().shapedirs).max() > 0
