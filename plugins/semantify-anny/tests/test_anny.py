"""Anny through semantify: vertex count, units and axes, phenotype space, batches, descriptors
(``anny_model``: the session's one Anny model, tests/fixtures/anny.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import semantify
from semantify.errors import InputError

pytest.importorskip("anny")


def test_anny_has_its_mesh_in_metres_standing_along_z(anny_model):
    v = anny_model.neutral_vertices()
    assert v.shape == (13718, 3) and anny_model.faces.max() < 13718
    extent = v.max(0) - v.min(0)
    assert int(np.argmax(extent)) == 2 and 1.4 < extent[2] < 2.0  # a person's height, in metres
    assert anny_model.up == (0.0, 0.0, 1.0)
    z = v[:, 2]
    feet = v[z < z.min() + 0.05]
    toes_forward = feet[:, 1].min() - np.median(v[:, 1])  # toes stick out along front (-y)
    assert toes_forward < -0.05 and anny_model.front == (0.0, -1.0, 0.0)


def test_phenotype_space_is_uniform_in_0_1_with_neutral_half(anny_model):
    space = anny_model.spaces["phenotype"]
    assert space.labels == ("gender", "age", "muscle", "weight", "height", "proportions")
    assert space.neutral_array().tolist() == [0.5] * 6
    assert space.sampler.describe()["kind"] == "uniform"
    assert anny_model.default_space == "phenotype" and anny_model.options == {}


def test_taller_phenotype_gives_a_taller_body(anny_model):
    x = np.full((2, 6), 0.5, np.float32)
    x[0, 4], x[1, 4] = 0.1, 0.9
    v = anny_model.vertices(phenotype=x).numpy()
    heights = v[:, :, 2].max(1) - v[:, :, 2].min(1)
    assert heights[1] > heights[0] + 0.05


def test_a_batch_equals_its_samples_one_by_one(anny_model):
    x = torch.rand(5, 6, generator=torch.Generator().manual_seed(0))
    batch = anny_model.vertices(phenotype=x)
    single = torch.cat([anny_model.vertices(phenotype=x[i]) for i in range(5)])
    torch.testing.assert_close(batch, single, atol=1e-5, rtol=0)


def test_vertices_array_gives_the_same_bodies_as_numpy(anny_model):
    x = np.full((2, 6), 0.5, np.float32)
    x[0, 4], x[1, 4] = 0.1, 0.9
    arrays = anny_model.vertices_array(phenotype=x)
    assert arrays.dtype == np.float32 and arrays.shape == (2, anny_model.num_vertices, 3)
    np.testing.assert_allclose(arrays, anny_model.vertices(phenotype=x).detach().numpy(), atol=1e-6)


def test_anny_refuses_a_pose(anny_model):
    with pytest.raises(InputError, match="pose"):
        anny_model.vertices(pose=np.zeros(3))


def test_anny_descriptor_set_is_the_neutral_body_list():
    ds = semantify.get_descriptor_set("anny")
    assert ds.models == ("anny",) and "fat" in ds.descriptors and "tall" in ds.descriptors
    assert ds.descriptors == semantify.get_descriptor_set("smplx-neutral").descriptors
