"""Linear blend skinning against an independent numpy computation of the same formulas."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from semantify.errors import ModelFileError
from semantify.models.lbs import a_pose, lbs, parents_from_kintree, rodrigues
from tests.fixtures.modelfiles import SMPL_PARENTS, make_arrays, reference_vertices


def _tensors(a, k):
    V = a.v_template.shape[0]
    return dict(
        v_template=torch.tensor(a.v_template, dtype=torch.float64),
        dirs_flat=torch.tensor(a.shapedirs[:, :, :k].reshape(V * 3, k).T.copy()),
        J_regressor=torch.tensor(a.J_regressor),
        parents=np.asarray(a.parents),
        weights=torch.tensor(a.weights),
        posedirs_flat=torch.tensor(a.posedirs.reshape(V * 3, -1).T.copy()),
    )


def test_rodrigues_matches_scipy_rotations_including_zero():
    rng = np.random.default_rng(0)
    vecs = np.concatenate([rng.normal(0, 1.5, (50, 3)), np.zeros((1, 3)), [[1e-9, 0, 0]]])
    got = rodrigues(torch.tensor(vecs)).numpy()
    np.testing.assert_allclose(got, Rotation.from_rotvec(vecs).as_matrix(), atol=1e-10)


def test_rotation_gradient_at_the_zero_pose_is_the_cross_product_matrix():
    v = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    jac = torch.autograd.functional.jacobian(rodrigues, v)  # (3, 3, 3): dR/dv_k at v = 0
    expected = np.zeros((3, 3, 3))
    expected[2, 1, 0], expected[1, 2, 0] = 1, -1  # d/dvx: [[0,0,0],[0,0,-1],[0,1,0]]
    expected[0, 2, 1], expected[2, 0, 1] = 1, -1
    expected[1, 0, 2], expected[0, 1, 2] = 1, -1
    np.testing.assert_allclose(jac.numpy(), expected, atol=1e-12)


def test_shape_blend_shapes_match_numpy():
    a = make_arrays(SMPL_PARENTS, 30, 10, seed=5)
    betas = np.random.default_rng(1).normal(size=(4, 10))
    out = lbs(torch.tensor(betas), **_tensors(a, 10)).numpy()
    for i in range(4):
        np.testing.assert_allclose(out[i], reference_vertices(a, betas[i]), atol=1e-10)


def test_posed_batch_matches_numpy_per_sample():
    a = make_arrays(SMPL_PARENTS, 30, 10, seed=6)
    rng = np.random.default_rng(2)
    betas = rng.normal(size=(3, 10))
    pose = rng.normal(0, 0.5, (3, 24, 3))
    out = lbs(torch.tensor(betas), pose=torch.tensor(pose), **_tensors(a, 10)).numpy()
    for i in range(3):
        np.testing.assert_allclose(out[i], reference_vertices(a, betas[i], pose[i]), atol=1e-10)


def test_zero_pose_is_the_template_pose():
    a = make_arrays(SMPL_PARENTS, 20, 5, seed=7)
    betas = torch.tensor(np.random.default_rng(3).normal(size=(2, 5)))
    t = _tensors(a, 5)
    unposed = lbs(betas, **t)
    zero = lbs(betas, pose=torch.zeros(2, 24, 3, dtype=torch.float64), **t)
    torch.testing.assert_close(zero, unposed, atol=1e-12, rtol=0)


def test_vertices_are_differentiable_in_the_coefficients():
    a = make_arrays(SMPL_PARENTS, 20, 5, seed=8)
    betas = torch.zeros(1, 5, dtype=torch.float64, requires_grad=True)
    lbs(betas, pose=torch.full((1, 24, 3), 0.1, dtype=torch.float64), **_tensors(a, 5)).sum().backward()
    assert betas.grad is not None and torch.all(torch.isfinite(betas.grad)) and betas.grad.abs().sum() > 0


def test_kintree_root_parent_2_32_minus_1_becomes_minus_one():
    table = np.array([[2**32 - 1, 0, 1, 1], [0, 1, 2, 3]], dtype=np.uint32)
    assert parents_from_kintree(table).tolist() == [-1, 0, 1, 1]


def test_kintree_with_a_child_before_its_parent_is_refused():
    table = np.array([[2**32 - 1, 2, 0], [0, 1, 2]])
    with pytest.raises(ModelFileError, match="before its parent"):
        parents_from_kintree(table, "x.pkl")


def test_a_pose_lowers_both_arms_in_opposite_directions():
    pose = a_pose(24)
    assert pose[16, 2] < 0 < pose[17, 2] and np.count_nonzero(pose) == 2
