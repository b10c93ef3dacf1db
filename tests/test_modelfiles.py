"""Reading official model files safely: formats, damage, crafted pickles, lookup, `semantify models`."""

from __future__ import annotations

import importlib.util
import json
import os
import pickle
import subprocess
import sys
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from semantify.errors import ModelFileError, ModelFilesNotFoundError, UnsafeModelFileError
from semantify.models.arrays import SparseMatrix, dense
from semantify.models.files import file_hash, load_model_file, load_npy
from semantify.models.paths import locate, search_dirs
from tests.fixtures.cli import run_cli
from tests.fixtures.modelfiles import (
    Obj,
    Reduce,
    csc,
    lbs_dict,
    make_arrays,
    py2_pickle,
    write_pickle,
    write_smal,
    write_smpl,
    write_smplx,
)

SEMANTIFY = Path(sys.executable).with_name("semantify")


def find_model_file(*args: Any, **kwargs: Any) -> Path:
    """The path of the first file :func:`locate` finds (same arguments), or its not-found error,
    as a plugin does."""
    status = locate(*args, **kwargs)
    if status.path is None:
        raise ModelFilesNotFoundError(status.message())
    return status.path


# --------------------------------------------------------------------------------------------
# Formats
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("protocol", [0, 2])
def test_python2_pickle_gives_chumpy_and_sparse_entries_as_arrays(tmp_path, protocol):
    path, a = write_smpl(tmp_path, protocol=protocol)
    data = load_model_file(path)
    np.testing.assert_array_equal(data["shapedirs"], a.shapedirs)  # chumpy Ch -> its x
    np.testing.assert_array_equal(data["v_template"], a.v_template)
    np.testing.assert_array_equal(data["weights"], a.weights)  # chumpy Select -> a.ravel()[idxs]
    assert isinstance(data["J_regressor"], SparseMatrix)
    np.testing.assert_array_equal(dense(data["J_regressor"]), a.J_regressor)
    assert data["kintree_table"][0, 0] == 2**32 - 1
    assert data["bs_style"] == "lbs" and all(isinstance(k, str) for k in data)


def test_sparse_matrix_formats_expand_to_the_same_dense_matrix():
    m = np.array([[0, 2.0, 0], [1.0, 0, 3.0]])
    rows, cols = np.nonzero(m)
    coo = SparseMatrix("coo", m.shape, m[rows, cols], rows, cols)
    state = csc(m).state
    as_csc = SparseMatrix("csc", m.shape, state["data"], state["indices"], state["indptr"])
    csr_indptr = np.array([0, 1, 3])
    as_csr = SparseMatrix("csr", m.shape, np.array([2.0, 1.0, 3.0]), np.array([1, 0, 2]), csr_indptr)
    for s in (coo, as_csc, as_csr):
        np.testing.assert_array_equal(s.toarray(), m)


def test_npz_loads_without_pickle_and_skips_object_entries(tmp_path):
    path, a = write_smplx(tmp_path)
    data = load_model_file(path)
    assert "joint2num" not in data  # an object array: skipped, never unpickled
    np.testing.assert_array_equal(data["posedirs"], a.posedirs)


def test_npy_object_payload_is_read_by_the_restricted_unpickler(tmp_path):
    path = tmp_path / "landmarks.npy"
    np.save(path, np.array({"lmk_faces_idx": np.arange(3), "name": "x"}, dtype=object), allow_pickle=True)
    value = load_npy(path)
    assert value["name"] == "x" and value["lmk_faces_idx"].tolist() == [0, 1, 2]
    plain = tmp_path / "plain.npy"
    np.save(plain, np.eye(3))
    np.testing.assert_array_equal(load_npy(plain), np.eye(3))


def test_format_is_told_from_content_not_name(tmp_path):
    path, a = write_smplx(tmp_path, name="SMPLX_NEUTRAL.pkl")  # an npz with a .pkl name
    np.testing.assert_array_equal(load_model_file(path)["v_template"], a.v_template)


# --------------------------------------------------------------------------------------------
# Crafted pickles: refused, and nothing runs
# --------------------------------------------------------------------------------------------
def _payloads(marker: Path) -> dict[str, Reduce]:
    return {
        "os.system": Reduce("os", "system", (f"touch {marker}",)),
        "posix.system": Reduce("posix", "system", (f"touch {marker}",)),
        "builtins.eval": Reduce("__builtin__", "eval", (f"open({str(marker)!r}, 'w')",)),
        "subprocess.Popen": Reduce("subprocess", "Popen", (["touch", str(marker)],)),
    }


@pytest.mark.parametrize("protocol", [0, 2])
@pytest.mark.parametrize("name", ["os.system", "posix.system", "builtins.eval", "subprocess.Popen"])
def test_crafted_pickle_inside_a_valid_model_is_refused_and_runs_nothing(tmp_path, marker_file, protocol, name):
    a = make_arrays([-1, 0, 1, 1, 1], 12, 4)
    model = lbs_dict(a)
    model["extra"] = {"nested": [1, _payloads(marker_file)[name]]}
    path = write_pickle(tmp_path / "generic_model.pkl", model, protocol)
    with pytest.raises(UnsafeModelFileError) as info:
        load_model_file(path)
    message = str(info.value)
    module, _, func = name.partition(".")
    assert func in message and "\n" not in message
    assert not marker_file.exists()


def test_the_crafted_payload_would_run_with_plain_pickle(tmp_path):
    """Control: the same bytes do run code under pickle.loads, so the refusal above is what stops them."""
    control = tmp_path / "control-marker"
    data = py2_pickle({"v": [Reduce("__builtin__", "eval", (f"open({str(control)!r}, 'w').close()",))]}, 2)
    pickle.loads(data, encoding="latin1")
    assert control.exists()


def test_crafted_npy_object_payload_is_refused(tmp_path, marker_file):
    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker_file}",))

    path = tmp_path / "landmarks.npy"
    np.save(path, np.array({"x": Evil()}, dtype=object), allow_pickle=True)
    with pytest.raises(UnsafeModelFileError, match="system"):
        load_npy(path)
    assert not marker_file.exists()


def test_unknown_chumpy_class_is_named(tmp_path):
    model = lbs_dict(make_arrays([-1, 0], 6, 2))
    model["shapedirs"] = Obj("chumpy.ch_ops", "add", {"a": 1, "b": 2})
    path = write_pickle(tmp_path / "m.pkl", model, 2)
    with pytest.raises(ModelFileError, match=r"chumpy\.ch_ops\.add"):
        load_model_file(path)


# --------------------------------------------------------------------------------------------
# Damaged files
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("protocol", [0, 2])
def test_truncated_pickle_is_a_one_line_error(tmp_path, protocol):
    path, _ = write_smpl(tmp_path, protocol=protocol)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ModelFileError, match="truncated|damaged") as info:
        load_model_file(path)
    assert "\n" not in str(info.value) and path.name in str(info.value)


def test_truncated_npz_is_a_one_line_error(tmp_path):
    path, _ = write_smplx(tmp_path)
    path.write_bytes(path.read_bytes()[:500])
    with pytest.raises(ModelFileError, match="truncated or damaged"):
        load_model_file(path)


def test_crlf_converted_protocol0_pickle_says_so(tmp_path):
    path, _ = write_smpl(tmp_path, protocol=0)
    path.write_bytes(path.read_bytes().replace(b"\n", b"\r\n"))
    with pytest.raises(ModelFileError, match="CRLF"):
        load_model_file(path)


def test_a_pickle_that_is_not_a_dictionary_is_refused(tmp_path):
    path = write_pickle(tmp_path / "list.pkl", [1, 2, 3], 2)
    with pytest.raises(ModelFileError, match="not a dictionary"):
        load_model_file(path)


def test_missing_file_is_a_model_file_error(tmp_path):
    with pytest.raises(ModelFileError, match="does not exist"):
        load_model_file(tmp_path / "nope.pkl")


def test_file_hash_follows_the_bytes(tmp_path):
    p1, _ = write_smpl(tmp_path / "a")
    p2, _ = write_smpl(tmp_path / "b")
    p3, _ = write_smpl(tmp_path / "c", seed=9)
    assert file_hash(p1) == file_hash(p2) != file_hash(p3)
    assert file_hash(p1).startswith("sha256:") and len(file_hash(p1)) == len("sha256:") + 16


def test_zip_members_that_are_not_arrays_are_left_out(tmp_path):
    path = tmp_path / "SMPLX_NEUTRAL.npz"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("v_template.npy", b"not an array")
        with z.open("f.npy", "w") as fh:
            np.save(fh, np.arange(3))
    assert list(load_model_file(path)) == ["f"]


# --------------------------------------------------------------------------------------------
# Where files are looked for
# --------------------------------------------------------------------------------------------
@pytest.fixture
def isolated_dirs(tmp_path, monkeypatch):
    user = tmp_path / "xdg"
    monkeypatch.setenv("XDG_DATA_HOME", str(user))
    monkeypatch.delenv("SEMANTIFY_MODEL_DIR", raising=False)
    return user / "semantify" / "models"


def test_lookup_order_is_model_path_then_env_then_user_folder(tmp_path, isolated_dirs, monkeypatch):
    names = ["SMPLX_NEUTRAL.npz"]
    for folder in ("given", "env"):
        write_smplx(tmp_path / folder)
    write_smplx(isolated_dirs)
    monkeypatch.setenv("SEMANTIFY_MODEL_DIR", str(tmp_path / "env"))
    assert find_model_file("SMPL-X", names, tmp_path / "given").parent == tmp_path / "given"
    assert find_model_file("SMPL-X", names).parent == tmp_path / "env"
    monkeypatch.delenv("SEMANTIFY_MODEL_DIR")
    assert find_model_file("SMPL-X", names).parent == isolated_dirs
    assert [s for _, s in search_dirs(tmp_path)] == ["--model-path", "user data folder"]


def test_smplx_package_layout_and_any_case_are_found(tmp_path, isolated_dirs):
    write_smpl(tmp_path / "models" / "smpl", name="basicmodel_neutral_lbs_10_207_0_v1.0.0.pkl")
    hit = find_model_file("SMPL", ["basicModel_neutral_lbs_10_207_0_v1.0.0.pkl"], tmp_path,
                          layouts=("", "smpl", "models/smpl"))
    assert hit.name == "basicmodel_neutral_lbs_10_207_0_v1.0.0.pkl"


def test_missing_file_message_names_files_folders_and_registration_page(tmp_path, isolated_dirs):
    with pytest.raises(ModelFilesNotFoundError) as info:
        find_model_file("SMPL-X neutral", ["SMPLX_NEUTRAL.npz", "SMPLX_NEUTRAL.pkl"], tmp_path, "smpl-x.is.tue.mpg.de")
    message = str(info.value)
    assert "\n" not in message
    for part in ("SMPLX_NEUTRAL.npz", str(tmp_path), str(isolated_dirs), "https://smpl-x.is.tue.mpg.de", "--model-path"):
        assert part in message


def test_a_given_file_is_used_but_not_for_a_second_file(tmp_path, isolated_dirs):
    path, _ = write_smal(tmp_path, data_file=True)
    assert locate("SMAL", ["smal_CVPR2017.pkl"], path).path == path
    data = locate("SMAL data", ["smal_CVPR2017_data.pkl"], path, accept_given_file=False)
    assert data.path == tmp_path / "smal_CVPR2017_data.pkl"


# --------------------------------------------------------------------------------------------
# The command line (needs the plugin distributions installed, as the README's set-up does)
# --------------------------------------------------------------------------------------------
needs_plugins = pytest.mark.skipif(
    any(importlib.util.find_spec(m) is None for m in ("semantify_smpl", "semantify_flame", "semantify_smal", "semantify_anny")),
    reason="plugins not installed (pip install -e plugins/semantify-*)",
)


@needs_plugins
def test_semantify_plugins_lists_the_model_plugins():
    """The installed console script (a process of its own) finds every model plugin by entry point."""
    env = {k: v for k, v in os.environ.items() if k != "SEMANTIFY_MODEL_DIR"}
    out = subprocess.run([str(SEMANTIFY), "plugins", "--json"], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    models = {r["name"] for r in json.loads(out.stdout)["plugins"] if r["kind"] == "model" and r["status"] == "ok"}
    assert {"flame", "smpl", "smplx", "smal", "anny"} <= models


@needs_plugins
def test_semantify_models_shows_found_files_and_what_is_missing(tmp_path):
    write_smplx(tmp_path / "models" / "smplx")
    write_smal(tmp_path / "smal")
    out = run_cli("models", "--json", "--model-path", tmp_path,
                  env={"XDG_DATA_HOME": str(tmp_path / "xdg"), "SEMANTIFY_MODEL_DIR": None})
    assert out.returncode == 0, out.stderr
    rows = {(r["model"], r["variant"].get("gender")): r for r in json.loads(out.stdout)["models"]}
    assert rows[("smplx", "neutral")]["status"] == "found"
    assert rows[("smplx", "neutral")]["files"][0]["path"] == str(tmp_path / "models" / "smplx" / "SMPLX_NEUTRAL.npz")
    assert rows[("smal", None)]["status"] == "found"
    assert rows[("smpl", "male")]["status"] == "missing"
    assert "smpl.is.tue.mpg.de" in rows[("smpl", "male")]["missing"][0]
    assert rows[("anny", None)]["status"] == "found"
    assert rows[("toy", None)]["status"] == "no files needed"


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_a_file_repickled_by_python3_also_loads(tmp_path, monkeypatch, protocol):
    """Some users re-save the files with Python 3 (and chumpy); those pickles read the same."""
    import types

    chumpy_ch = types.ModuleType("chumpy.ch")

    class Ch:  # stands in for chumpy.ch.Ch while pickling only
        pass

    Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
    chumpy_ch.Ch = Ch
    monkeypatch.setitem(sys.modules, "chumpy", types.ModuleType("chumpy"))
    monkeypatch.setitem(sys.modules, "chumpy.ch", chumpy_ch)
    shapedirs = np.random.default_rng(0).normal(size=(5, 3, 2))
    obj = Ch()
    obj.__dict__.update({"x": shapedirs, "_dirty_vars": {"x"}, "_itr": None})
    path = tmp_path / "SMPL_NEUTRAL.pkl"
    path.write_bytes(pickle.dumps({"shapedirs": obj, "f": np.arange(6, dtype=np.uint32).reshape(2, 3)}, protocol=protocol))
    monkeypatch.delitem(sys.modules, "chumpy.ch")
    data = load_model_file(path)
    np.testing.assert_array_equal(data["shapedirs"], shapedirs)
    assert data["f"].dtype == np.uint32
