"""Hostile model files: crafted pickles that aim at memory, sizes that lie, and mutated files.

Every case must end in a one-line ``ModelFileError`` (``UnsafeModelFileError`` for a pickle
that asks for something a model file never needs), never in another exception, a crash or a
huge allocation.
"""

from __future__ import annotations

import subprocess
import sys
import zipfile

import numpy as np
import pytest

import semantify
from semantify.errors import ModelFileError, SemantifyError, UnsafeModelFileError
from semantify.models.arrays import dense
from semantify.models.files import load_model_file
from tests.fixtures.modelfiles import (
    Obj,
    Py2Pickle,
    Raw,
    lbs_dict,
    make_arrays,
    write_flame,
    write_pickle,
    write_smpl,
    write_smplx,
)


def body(obj, protocol: int = 2) -> bytes:
    """The opcodes of one value (no PROTO header, no STOP)."""
    w = Py2Pickle(protocol)
    w.save(obj)
    return bytes(w.out)


def model_with(tmp_path, key: str, raw: bytes, protocol: int = 2):
    """A valid small model file whose entry ``key`` is the given opcodes."""
    model = lbs_dict(make_arrays([-1, 0, 1, 1, 1], 12, 4))
    model[key] = Raw(raw)
    return write_pickle(tmp_path / "generic_model.pkl", model, protocol)


def array_opcodes(dtype_opcodes: bytes, shape: tuple, data: bytes) -> bytes:
    """``_reconstruct(ndarray, (0,), 'b')`` + BUILD ``(1, shape, <dtype>, False, data)``."""
    head = b"cnumpy.core.multiarray\n_reconstruct\n" + body((Obj("numpy", "ndarray", None), (0,), b"b")) + b"R"
    state = b"(" + body(1) + body(shape) + dtype_opcodes + body(False) + body(data) + b"tb"
    return head + state


def dtype_opcodes(code: str, state: tuple = (3, "<", None, None, None, -1, -1, 0)) -> bytes:
    return b"cnumpy\ndtype\n" + body((code, 0, 1)) + b"R" + body(state) + b"b"


def refused(path, cls=ModelFileError) -> str:
    with pytest.raises(cls) as info:
        data = load_model_file(path)
        for key in data:
            data.array(key) if key in ("v_template", "shapedirs") else None
    message = str(info.value)
    assert "\n" not in message and path.name in message
    return message


# --------------------------------------------------------------------------------------------
# Crafted numpy objects
# --------------------------------------------------------------------------------------------
def test_ndarray_over_a_raw_pointer_is_refused_without_crashing(tmp_path):
    """numpy.ndarray((1,), dtype('O'), b'A'*8) made an object array over a pointer: a segfault."""
    raw = b"cnumpy\nndarray\n(" + body((1,)) + dtype_opcodes("O8", (3, "|", None, None, None, -1, -1, 63)) \
        + body(b"A" * 8) + b"tR"
    path = model_with(tmp_path, "v_template", raw)
    code = (
        "import sys\nfrom semantify.models.files import load_model_file\nfrom semantify.errors import UnsafeModelFileError\n"
        f"try:\n    load_model_file({str(path)!r})\nexcept UnsafeModelFileError as e:\n    print('refused:', e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, f"the reader crashed (status {out.returncode}): {out.stderr[-300:]}"
    assert "refused:" in out.stdout and "numpy.ndarray" in out.stdout


@pytest.mark.parametrize("code", ["V16", "O8", "U4", "S8", "M8", "V8"])
def test_dtypes_other_than_plain_numbers_are_refused(tmp_path, code):
    raw = array_opcodes(dtype_opcodes(code, (3, "|", None, None, None, 16, 1, 0)), (1,), b"A" * 16)
    message = refused(model_with(tmp_path, "v_template", raw), UnsafeModelFileError)
    assert "dtype" in message or "object array" in message


def test_a_dtype_given_fields_through_its_state_is_refused(tmp_path):
    """A void dtype whose __setstate__ adds an object field (or a field past its item size)."""
    object_field = {"a": (Raw(dtype_opcodes("O8", (3, "|", None, None, None, -1, -1, 63))), 0)}
    for code, fields in (("V16", object_field), ("f8", {"a": (Raw(dtype_opcodes("f8")), 4000)})):
        raw = array_opcodes(dtype_opcodes(code, (3, "|", None, ("a",), fields, 16, 1, 0)), (1,), b"A" * 16)
        refused(model_with(tmp_path, "v_template", raw), UnsafeModelFileError)


@pytest.mark.parametrize("shape,size", [((1000, 1000), 64), ((2,), 24), ((2**40,), 8), ((3, -1), 8)])
def test_an_array_whose_shape_disagrees_with_its_bytes_is_refused(tmp_path, shape, size):
    raw = array_opcodes(dtype_opcodes("f8"), shape, b"\x00" * size)
    message = refused(model_with(tmp_path, "v_template", raw))
    assert "shape" in message


def test_build_on_a_function_or_class_is_refused_and_changes_nothing(tmp_path):
    import semantify.models.unpickler as mf

    before = mf._reconstruct.__defaults__
    for target in (b"cnumpy.core.multiarray\n_reconstruct\n", b"c__builtin__\nset\n", b"ccollections\nOrderedDict\n"):
        raw = target + body((None, {"__defaults__": (1, 2)})) + b"b"
        assert "BUILD" in refused(model_with(tmp_path, "bs_style", raw), UnsafeModelFileError)
    assert mf._reconstruct.__defaults__ == before
    assert load_model_file(write_smpl(tmp_path / "ok")[0])["v_template"].shape == (40, 3)


# --------------------------------------------------------------------------------------------
# Sizes
# --------------------------------------------------------------------------------------------
def shared_reference_bomb(levels: int = 6, width: int = 100) -> bytes:
    """Lists of ``width`` references to the list below: 1.3 KB that np.asarray expands to width**levels."""
    out = b"]q\x00(" + b"K\x00" * width + b"e"
    for level in range(1, levels):  # POP the level below (it stays in the memo), build the next
        out += b"0]q" + bytes([level]) + b"(" + (b"h" + bytes([level - 1])) * width + b"e"
    return out


def test_shared_references_cannot_expand_a_small_file_into_gigabytes(tmp_path):
    path = model_with(tmp_path, "v_template", shared_reference_bomb())
    assert len(shared_reference_bomb()) < 1500  # bytes
    assert "expand" in refused(path)


def test_containers_nested_too_deeply_are_refused(tmp_path):
    path = model_with(tmp_path, "extra", b"]" * 5000 + b"a" * 4999)
    assert "nested" in refused(path)


def test_npz_member_declaring_a_huge_shape_is_refused_without_allocating(tmp_path):
    path = tmp_path / "SMPLX_NEUTRAL.npz"
    header = _header(b"{'descr': '<f8', 'fortran_order': False, 'shape': (1099511627776,), }")
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("v_template.npy", np.lib.format.magic(1, 0) + header + b"\0" * 32)
    with pytest.raises(ModelFileError, match="declares shape"):
        load_model_file(path)


def _header(text: bytes) -> bytes:
    text = text + b" " * (63 - (len(text) + 10) % 64) + b"\n"
    return len(text).to_bytes(2, "little") + text


def test_npy_declaring_more_than_it_holds_is_truncated(tmp_path):
    path = tmp_path / "big.npy"
    path.write_bytes(np.lib.format.magic(1, 0) + _header(b"{'descr': '<f8', 'fortran_order': False, 'shape': (4000000000, 3), }") + b"\0" * 64)
    with pytest.raises(ModelFileError, match="truncated"):
        load_model_file(path)


def test_sparse_matrix_with_indices_outside_its_shape_is_a_model_file_error(tmp_path):
    a = make_arrays([-1, 0, 1, 1, 1], 12, 4)
    model = lbs_dict(a)
    state = {"_shape": (5, 12), "format": "csc", "data": np.ones(2), "indices": np.array([0, 99], np.int32),
             "indptr": np.array([0, 2] + [2] * 11, np.int32)}
    model["J_regressor"] = Obj("scipy.sparse.csc", "csc_matrix", state)
    path = write_pickle(tmp_path / "generic_model.pkl", model, 2)
    with pytest.raises(ModelFileError, match="outside") as info:
        load_model_file(path)
    assert "J_regressor" not in str(info.value) or "\n" not in str(info.value)


def test_sparse_matrix_whose_dense_form_is_huge_is_refused(tmp_path):
    model = lbs_dict(make_arrays([-1, 0, 1, 1, 1], 12, 4))
    state = {"_shape": (2**20, 2**20), "format": "csr", "data": np.ones(1), "indices": np.array([0], np.int32),
             "indptr": np.concatenate([[0], np.ones(2**20, np.int32)])}
    model["J_regressor"] = Obj("scipy.sparse.csr", "csr_matrix", state)
    data = load_model_file(write_pickle(tmp_path / "generic_model.pkl", model, 2))
    with pytest.raises(ModelFileError, match="entries"):
        data.array("J_regressor")


# --------------------------------------------------------------------------------------------
# Wrong values where numbers belong, through the real plugins
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("key", ["shapedirs", "v_template", "weights", "f"])
def test_text_where_numbers_belong_is_one_line_naming_the_entry(tmp_path, no_user_models, key):
    from tests.fixtures.modelfiles import FLAME_PARENTS

    a = make_arrays(FLAME_PARENTS, 30, 400, seed=2, height=0.25)
    model = lbs_dict(a, chumpy=False)
    value = np.asarray(getattr(a, {"f": "faces"}.get(key, key)))
    model[key] = np.vectorize(lambda x: f"{x}")(value).tolist()  # the same shape, as text
    write_pickle(tmp_path / "generic_model.pkl", model, 2)
    with pytest.raises(ModelFileError) as info:
        semantify.get_model("flame", model_path=str(tmp_path))
    assert f"generic_model.pkl: {key}" in str(info.value) and "numbers" in str(info.value)


def test_nan_in_a_model_array_is_refused(tmp_path, no_user_models):
    path, a = write_flame(tmp_path)
    model = lbs_dict(a)
    model["weights"] = np.full_like(a.weights, np.nan)
    write_pickle(path, model, 2)
    with pytest.raises(ModelFileError, match="weights holds NaN"):
        semantify.get_model("flame", model_path=str(tmp_path))


def test_a_truncated_binary_pickle_is_reported_as_truncated_not_as_crlf(tmp_path):
    a = make_arrays([-1, 0, 1, 1, 1], 12, 4)
    model = lbs_dict(a)
    model["blob"] = np.frombuffer(b"\r\n" * 64, np.uint8)  # binary data holds CR LF bytes anyway
    path = write_pickle(tmp_path / "generic_model.pkl", model, 2)
    raw = path.read_bytes()
    path.write_bytes(raw[: raw.index(b"\r\n" * 8) + 40])
    with pytest.raises(ModelFileError) as info:
        load_model_file(path)
    assert "truncated" in str(info.value) and "CRLF" not in str(info.value)


def test_dense_names_what_it_was_given():
    with pytest.raises(ModelFileError, match="x.pkl: f holds"):
        dense("text", "x.pkl: f")
    with pytest.raises(ModelFileError, match="not an array of numbers"):
        dense([[1.0, 2.0], [3.0]], "x.pkl: f")


# --------------------------------------------------------------------------------------------
# Fuzzing: mutated official-format files
# --------------------------------------------------------------------------------------------
def mutate(raw: bytes, rng: np.random.Generator) -> bytes:
    """One random damage: flipped bytes, a cut, a lost or repeated chunk, inserted junk, a huge length."""
    b = bytearray(raw)
    n = len(b)
    op = rng.integers(0, 6)
    if op == 0:
        for i in rng.integers(0, n, size=rng.integers(1, 9)):
            b[i] = int(rng.integers(0, 256))
    elif op == 1:
        b = b[: int(rng.integers(0, n))]
    elif op == 2:
        i = int(rng.integers(0, n))
        del b[i : i + int(rng.integers(1, 200))]
    elif op == 3:
        i = int(rng.integers(0, n))
        b[i:i] = b[i : i + int(rng.integers(1, 200))]
    elif op == 4:
        i = int(rng.integers(0, n))
        b[i:i] = rng.integers(0, 256, size=int(rng.integers(1, 16)), dtype=np.uint8).tobytes()
    else:
        i = int(rng.integers(0, max(n - 4, 1)))
        b[i : i + 4] = rng.choice([b"\xff\xff\xff\x7f", b"\xff\xff\xff\xff", b"\x00\x00\x00\x40"])
    return bytes(b)


def _base_files(folder):
    files = {
        "pickle protocol 0": write_flame(folder / "p0", protocol=0, num_vertices=12)[0],
        "pickle protocol 2": write_smpl(folder / "p2", num_vertices=12)[0],
        "npz": write_smplx(folder / "npz", num_components=20, num_vertices=12)[0],
    }
    npy = folder / "npy" / "landmarks.npy"
    npy.parent.mkdir()
    np.save(npy, np.array({"lmk_faces_idx": np.arange(3), "name": "x"}, dtype=object), allow_pickle=True)
    files["npy"] = npy
    return files


@pytest.mark.parametrize("kind", ["pickle protocol 0", "pickle protocol 2", "npz", "npy"])
def test_mutated_model_files_give_a_model_file_error_or_load(tmp_path, kind):
    source = _base_files(tmp_path)[kind]
    raw = source.read_bytes()
    rng = np.random.default_rng(sum(kind.encode()))
    target = tmp_path / "mutated" / source.name
    target.parent.mkdir()
    outcomes = {"loaded": 0, "refused": 0}
    for _ in range(150):
        target.write_bytes(mutate(raw, rng))
        try:
            data = load_model_file(target)
            for key in data:
                data.array(key) if not isinstance(data[key], (str, bytes, dict)) else None
            outcomes["loaded"] += 1
        except ModelFileError as exc:
            assert "\n" not in str(exc)
            outcomes["refused"] += 1
    assert outcomes["refused"] > 0


@pytest.mark.parametrize("plugin,writer", [("flame", write_flame), ("smpl", write_smpl)])
def test_mutated_files_given_to_the_model_plugins_give_a_semantify_error(tmp_path, no_user_models, plugin, writer):
    path, _ = writer(tmp_path / "m")
    raw = path.read_bytes()
    rng = np.random.default_rng(5)
    for _ in range(40):
        path.write_bytes(mutate(raw, rng))
        try:
            semantify.get_model(plugin, model_path=str(path.parent))
        except SemantifyError as exc:
            assert "\n" not in str(exc)
