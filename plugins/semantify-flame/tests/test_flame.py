"""FLAME from synthetic official-format files: vertices, errors, options."""

from __future__ import annotations

import json

import numpy as np
import pytest
from semantify_flame.model import FLAME

import semantify
from semantify.errors import ModelFileError, ModelFilesNotFoundError
from tests.fixtures.modelfiles import reference_vertices, write_flame, write_smpl

pytestmark = pytest.mark.usefixtures("no_user_models")


@pytest.mark.parametrize("protocol", [0, 2])
def test_flame_shape_expression_and_pose_match_numpy(tmp_path, protocol):
    _, a = write_flame(tmp_path, protocol=protocol)
    model = semantify.get_model("flame", model_path=tmp_path)
    rng = np.random.default_rng(3)
    betas, expr = rng.normal(size=10).astype(np.float32), rng.normal(size=10).astype(np.float32)
    pose = rng.normal(0, 0.3, (5, 3)).astype(np.float32)
    c = np.zeros(400)
    c[:10], c[300:310] = betas, expr
    np.testing.assert_allclose(model.vertices(shape=betas, expression=expr)[0].numpy(), reference_vertices(a, c), atol=1e-5)
    np.testing.assert_allclose(model.vertices(shape=betas, expression=expr, pose=pose)[0].numpy(),
                               reference_vertices(a, c, pose), atol=1e-5)


def test_flame_2023_and_flame_folder_layout_are_found(tmp_path):
    _, a = write_flame(tmp_path / "flame", name="flame2023.pkl", seed=21)
    np.testing.assert_allclose(FLAME(model_path=tmp_path).neutral_vertices(), a.v_template, atol=1e-6)


def test_open_jaw_pose_moves_the_mesh(tmp_path):
    write_flame(tmp_path)
    model = FLAME(model_path=tmp_path)
    assert not np.allclose(model.vertices(pose="open-jaw")[0].numpy(), model.neutral_vertices())


def test_a_smpl_file_given_to_flame_names_smpl(tmp_path):
    path, _ = write_smpl(tmp_path, name="generic_model.pkl")
    with pytest.raises(ModelFileError, match="24 joints, a FLAME model has 5: it looks like a SMPL file") as info:
        FLAME(model_path=tmp_path)
    assert "\n" not in str(info.value)


def test_shapedirs_without_expression_components_is_refused(tmp_path):
    write_flame(tmp_path, num_shape=3, num_expression=0)
    with pytest.raises(ModelFileError, match="expected \\(vertices, 3, 400\\)"):
        FLAME(model_path=tmp_path)


def test_truncated_flame_file_is_one_line(tmp_path):
    path, _ = write_flame(tmp_path)
    path.write_bytes(path.read_bytes()[:-200])
    with pytest.raises(ModelFileError, match="truncated|damaged"):
        FLAME(model_path=tmp_path)


def test_missing_flame_file_points_to_the_registration_page(tmp_path):
    with pytest.raises(ModelFilesNotFoundError, match="flame.is.tue.mpg.de"):
        FLAME(model_path=tmp_path, gender="female")


def test_options_are_json_and_samplers_follow_the_paper(tmp_path):
    write_flame(tmp_path)
    model = FLAME(model_path=tmp_path, gender="neutral", num_expression=6)
    assert json.loads(json.dumps(model.options)) == {"gender": "generic", "num_betas": 10, "num_expression": 6}
    assert model.spaces["expression"].sampler.describe() == {"kind": "clipped_normal", "dim": 6, "k": 4.0, "method": "clip"}
    assert model.file_hash.startswith("sha256:")
