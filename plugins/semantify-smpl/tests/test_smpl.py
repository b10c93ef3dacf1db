"""SMPL and SMPL-X from synthetic official-format files: vertices, errors, options."""

from __future__ import annotations

import json

import numpy as np
import pytest
from semantify_smpl.models import SMPL, SMPLX

import semantify
from semantify.errors import InputError, ModelFileError, ModelFilesNotFoundError
from tests.fixtures.modelfiles import reference_vertices, write_flame, write_smpl, write_smplx

pytestmark = pytest.mark.usefixtures("no_user_models")


@pytest.mark.parametrize("protocol", [0, 2])
def test_smpl_shape_and_posed_vertices_match_numpy(tmp_path, protocol):
    _, a = write_smpl(tmp_path, protocol=protocol)
    model = SMPL(model_path=tmp_path)
    rng = np.random.default_rng(0)
    betas = rng.normal(size=(2, 10)).astype(np.float32)
    pose = rng.normal(0, 0.4, (2, 24, 3)).astype(np.float32)
    shaped = model.vertices(shape=betas).numpy()
    posed = model.vertices(shape=betas, pose=pose).numpy()
    for i in range(2):
        np.testing.assert_allclose(shaped[i], reference_vertices(a, betas[i]), atol=1e-5)
        np.testing.assert_allclose(posed[i], reference_vertices(a, betas[i], pose[i]), atol=1e-5)


def test_smplx_shape_expression_and_pose_match_numpy(tmp_path):
    _, a = write_smplx(tmp_path / "models" / "smplx")
    model = semantify.get_model("smplx", model_path=tmp_path)
    rng = np.random.default_rng(1)
    betas, expr = rng.normal(size=10).astype(np.float32), rng.normal(size=10).astype(np.float32)
    pose = rng.normal(0, 0.3, (55, 3)).astype(np.float32)
    coeffs = np.zeros(400)
    coeffs[:10], coeffs[300:310] = betas, expr  # 300 shape then 100 expression components
    got = model.vertices(shape=betas, expression=expr, pose=pose)[0].numpy()
    np.testing.assert_allclose(got, reference_vertices(a, coeffs, pose), atol=1e-5)
    only_expr = model.vertices(expression=expr)[0].numpy()
    c2 = np.zeros(400)
    c2[300:310] = expr
    np.testing.assert_allclose(only_expr, reference_vertices(a, c2), atol=1e-5)


def test_old_smplx_file_with_10_plus_10_components_splits_at_10(tmp_path):
    _, a = write_smplx(tmp_path, num_components=20)
    model = SMPLX(model_path=tmp_path, num_expression=10)
    expr = np.linspace(-1, 1, 10).astype(np.float32)
    c = np.zeros(20)
    c[10:] = expr
    np.testing.assert_allclose(model.vertices(expression=expr)[0].numpy(), reference_vertices(a, c), atol=1e-5)


def test_genders_pick_their_own_files(tmp_path):
    _, male = write_smpl(tmp_path, name="basicmodel_m_lbs_10_207_0_v1.0.0.pkl", seed=11)
    _, female = write_smpl(tmp_path / "smpl", name="SMPL_FEMALE.pkl", seed=12)
    for gender, a in (("male", male), ("female", female)):
        v = SMPL(gender=gender, model_path=tmp_path).neutral_vertices()
        np.testing.assert_allclose(v, a.v_template, atol=1e-6)
    with pytest.raises(InputError, match="gender"):
        SMPL(gender="other", model_path=tmp_path)


def test_a_pose_moves_the_arms_only_and_t_pose_is_the_template(tmp_path):
    write_smpl(tmp_path)
    model = SMPL(model_path=tmp_path)
    t = model.vertices(pose="t-pose")[0].numpy()
    np.testing.assert_allclose(t, model.neutral_vertices(), atol=1e-7)
    assert not np.allclose(model.vertices(pose="a-pose")[0].numpy(), t)
    with pytest.raises(InputError, match="no pose"):
        model.vertices(pose="cartwheel")


def test_too_few_components_for_num_betas_is_one_line(tmp_path):
    write_smpl(tmp_path, num_components=3)
    with pytest.raises(ModelFileError, match=r"has 3 shape components but num_betas=10") as info:
        SMPL(model_path=tmp_path)
    assert "\n" not in str(info.value)
    assert SMPL(model_path=tmp_path, num_betas=3).spaces["shape"].dim == 3


def test_expression_count_beyond_the_file_is_refused(tmp_path):
    write_smplx(tmp_path)
    with pytest.raises(ModelFileError, match="num_expression=101"):
        SMPLX(model_path=tmp_path, num_expression=101)


def test_a_flame_file_given_to_smpl_names_flame(tmp_path):
    path, _ = write_flame(tmp_path)
    with pytest.raises(ModelFileError, match="looks like a FLAME file"):
        SMPL(model_path=path)


def test_wrong_key_set_names_the_missing_keys(tmp_path):
    from tests.fixtures.modelfiles import lbs_dict, make_arrays, write_pickle

    d = lbs_dict(make_arrays(list(range(-1, 23)), 30, 10))
    del d["posedirs"], d["weights"]
    write_pickle(tmp_path / "SMPL_NEUTRAL.pkl", d)
    with pytest.raises(ModelFileError, match="lacks weights, posedirs"):
        SMPL(model_path=tmp_path)


def test_wrong_array_shape_is_named(tmp_path):
    from tests.fixtures.modelfiles import lbs_dict, make_arrays, write_pickle

    a = make_arrays(list(range(-1, 23)), 30, 10)
    d = lbs_dict(a, chumpy=False)
    d["weights"] = a.weights[:, :20]
    write_pickle(tmp_path / "SMPL_NEUTRAL.pkl", d)
    with pytest.raises(ModelFileError, match=r"weights has shape \(30, 20\), expected \(30, 24\)"):
        SMPL(model_path=tmp_path)


def test_missing_files_give_one_line_with_the_registration_page(tmp_path):
    with pytest.raises(ModelFilesNotFoundError) as info:
        SMPLX(model_path=tmp_path, gender="female")
    msg = str(info.value)
    assert "SMPLX_FEMALE.npz" in msg and "smpl-x.is.tue.mpg.de" in msg and str(tmp_path) in msg and "\n" not in msg


def test_options_rebuild_the_model_and_hold_no_path(tmp_path, monkeypatch):
    write_smplx(tmp_path)
    model = SMPLX(model_path=tmp_path, num_betas=8, num_expression=5)
    assert json.loads(json.dumps(model.options)) == {"gender": "neutral", "num_betas": 8, "num_expression": 5}
    monkeypatch.setenv("SEMANTIFY_MODEL_DIR", str(tmp_path))
    again = semantify.get_model(model.name, **model.options)
    assert again.file_hash == model.file_hash and again.spaces["expression"].dim == 5
    assert model.spaces["shape"].sampler.describe()["k"] == 2.0
    assert model.spaces["expression"].sampler.describe()["k"] == 4.0
    assert model.homepage == "smpl-x.is.tue.mpg.de" and model.up == (0.0, 1.0, 0.0)
