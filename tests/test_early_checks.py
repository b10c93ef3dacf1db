"""What can be checked before the heavy work is checked first: names, ports, output folders.

Each test gives a second mistake the command would only meet later (a model that fails to
build, a bundle that does not exist): the error a user gets must be the first one, alone on one
line, so they learn it at once instead of after building a model or computing a mesh.

The commands run in this process (``run_cli``, isolated as a new process would be): the order
of the errors is what is tested, not a process of its own.
"""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from semantify.errors import InputError
from tests.fixtures.cli import run_cli

#: a place even root cannot create files in (a virtual file system)
UNWRITABLE = Path("/proc/semantify-cannot-write-here")
#: Anny with an option its constructor refuses: an error only building the model would give
BROKEN_ANNY = ["-p", "anny", "--model-option", "batch_size=0"]


def one_error_line(result) -> str:
    assert result.returncode == 2, (result.stdout, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert "Traceback" not in result.stderr
    return lines[0]


@pytest.mark.parametrize("command", ["generate", "fit-model"])
def test_a_scorer_typo_is_reported_before_the_model_is_built(command, tmp_path):
    line = one_error_line(run_cli(command, *BROKEN_ANNY, "--scorer", "meassure", "--out", tmp_path / "run"))
    assert "unknown scorer 'meassure'" in line and "did you mean 'measure'" in line
    assert not (tmp_path / "run").exists()


def test_a_file_or_an_unwritable_place_as_out_is_refused_before_the_model_is_built(tmp_path):
    mine = tmp_path / "notes.txt"
    mine.write_text("mine")
    line = one_error_line(run_cli("generate", *BROKEN_ANNY, "--scorer", "measure", "--out", mine))
    assert "is a file; give a folder" in line and mine.read_text() == "mine"
    line = one_error_line(run_cli("fit-model", *BROKEN_ANNY, "--scorer", "measure", "--out", UNWRITABLE / "run"))
    assert line.startswith(f"error: cannot write --out '{UNWRITABLE / 'run'}'")


def test_a_port_in_use_is_reported_before_any_bundle_is_loaded(tmp_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        line = one_error_line(run_cli("sliders", tmp_path / "no-such-bundle", "--port", port))
    assert f"port {port} on 127.0.0.1 is already in use" in line


def test_a_save_dir_that_is_a_file_is_refused_before_any_bundle_is_loaded(tmp_path):
    mine = tmp_path / "exports"
    mine.write_text("mine")
    with socket.socket() as free:
        free.bind(("127.0.0.1", 0))
        port = free.getsockname()[1]
    line = one_error_line(run_cli("sliders", tmp_path / "no-such-bundle", "--save-dir", mine, "--port", port))
    assert "--save-dir" in line and "is a file" in line and mine.read_text() == "mine"


@pytest.mark.parametrize("args", [
    ["export", "--set", "height=1.8", "--out", UNWRITABLE / "tall.glb"],
    ["export", "--shape-keys", "--out", UNWRITABLE / "keys.glb"],
    ["evaluate", "--out", UNWRITABLE / "evaluation"],
    ["image-to-shape", "photo.jpg", "--out", UNWRITABLE / "fits"],
])
def test_an_unwritable_out_is_one_line_before_the_bundle_is_loaded(args, tmp_path):
    command, rest = args[0], args[1:]
    line = one_error_line(run_cli(command, tmp_path / "no-such-bundle", *rest))
    assert line.startswith("error: cannot write --out ") and str(UNWRITABLE) in line


def test_export_to_an_unwritable_place_is_one_error_from_the_library_too(anny_measure_bundle, tmp_path):
    from semantify.apps.export import export_mesh
    from semantify.io.atomic import write_bytes
    from semantify.mapping.bundle import load_bundle

    bundle = load_bundle(anny_measure_bundle.path)
    with pytest.raises(InputError, match="cannot write"):
        export_mesh(bundle, UNWRITABLE / "tall.glb")
    with pytest.raises(InputError, match="cannot write") as info:  # what was checked is also caught when written
        write_bytes(UNWRITABLE / "x.bin", b"data")
    assert "\n" not in str(info.value)
    result = run_cli("export", anny_measure_bundle.path, "--out", UNWRITABLE / "tall.glb")
    assert "cannot write --out" in one_error_line(result)


# ---- sizes and seeds: every numeric option's limits, before anything is read ---------------------
NOWHERE = "no-such-folder"  # a dataset or bundle that does not exist: its error would come first if the check did not
#: (command, arguments after the dataset or bundle, the words the one error line must hold)
OUT_OF_LIMITS = [
    ("select", ["--seed", "-1"], "--seed must be a whole number from 0 to 4,294,967,295, not -1"),
    ("select", ["--seed", str(2**32)], "--seed must be a whole number from 0 to 4,294,967,295"),
    ("select", ["--seed", "ten"], "--seed must be a whole number"),
    ("select", ["--num-descriptors", "1000000"], "--num-descriptors must be a whole number from 1 to 10,000"),
    ("select", ["--k-range", "2..1000000"], "--k-range 2..10"),
    ("select", ["--k-range", "2..99999999999999999999999"], "clusters need 2 <= low <= high <= 1,000"),
    ("select", ["--threshold", "1e400"], "--threshold"),
    ("train", ["--epochs", "1000000000"], "--epochs must be a whole number from 1 to 100,000"),
    ("train", ["--batch-size", "0"], "--batch-size must be a whole number from 1"),
    ("train", ["--hidden", "100000,100000"], "--hidden width must be a whole number from 1 to 16,384, not 100,000"),
    ("train", ["--hidden", ",".join(["64"] * 40)], "--hidden gives 40 hidden layers; give 1 to 16"),
    ("train", ["--hidden", "9" * 5000], "--hidden is 5,000 characters long"),
    ("train", ["--lr", "nan"], "--lr"),
    ("train", ["--seed", "-3"], "--seed must be a whole number from 0"),
    ("discover", ["--seed", "-1"], "--seed must be a whole number from 0"),
    ("discover", ["--candidates", "10000000"], "--candidates must be a whole number from 2 to 10,000"),
    ("export", ["--shape-keys", "--samples", "10000000"], "--samples must be a whole number from 1 to 65,536"),
    ("export", ["--shape-keys", "--seed", "-1"], "--seed must be a whole number from 0"),
    ("evaluate", ["--targets", "-1"], "--targets must be a whole number from 0 to 1,024"),
    ("evaluate", ["--targets", "100000000"], "--targets must be a whole number from 0 to 1,024"),
    ("evaluate", ["--steps", "0"], "--steps must be a whole number from 1 to 100,000"),
    ("evaluate", ["--fidelity-steps", "100000000"], "--fidelity-steps must be a whole number from 2 to 1,001"),
    ("evaluate", ["--fidelity-shapes", "100000000"], "--fidelity-shapes must be a whole number from 0 to 1,000"),
    ("evaluate", ["--fidelity-starts", "100000000"], "--fidelity-starts must be a whole number from 0 to 10,000"),
    ("evaluate", ["--theta", "nan"], "--theta must be a number from 0 to 1"),
    ("evaluate", ["--seed", "-1"], "--seed must be a whole number from 0"),
]


@pytest.mark.parametrize("command,args,words", OUT_OF_LIMITS, ids=lambda v: v if isinstance(v, str) else None)
def test_a_size_or_seed_out_of_limits_is_one_line_before_the_dataset_or_bundle_is_read(command, args, words, tmp_path):
    out = tmp_path / "out"
    where = {"train": ["--out", out, "--descriptors", "tall"], "export": ["--out", tmp_path / "keys.glb"],
             "evaluate": ["--out", out], "select": ["--out", out], "discover": ["--out", out]}[command]
    line = one_error_line(run_cli(command, tmp_path / NOWHERE, *where, *args))
    assert words in line, line
    assert NOWHERE not in line and not out.exists() and not (tmp_path / "keys.glb").exists()


@pytest.mark.parametrize("command", ["generate", "fit-model"])
@pytest.mark.parametrize("args,words", [
    (["--seed", "-1"], "--seed must be a whole number from 0 to 4,294,967,295, not -1"),
    (["--batch-size", "1000000"], "--batch-size must be a whole number from 1 to 4,096"),
    (["--views", ",".join(["front"] * 100)], "--views gives 100 views; at most 64"),
    (["--gpus-per-scorer", "1e12"], "--gpus-per-scorer must be a number from 0 to 1024"),
    (["--size", "100000"], "--size must be a whole number from 16 to 2,048"),
])
def test_a_generation_size_out_of_limits_is_one_line_before_the_model_is_built(command, args, words, tmp_path):
    if command == "fit-model" and args[0] == "--batch-size":
        args = ["--train-batch-size", "100000000"]
        words = "--train-batch-size must be a whole number from 1 to 10,000,000"
    line = one_error_line(run_cli(command, *BROKEN_ANNY, "--scorer", "measure", "--out", tmp_path / "run", *args))
    assert words in line, line
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("args,words", [
    (["--epochs", "0"], "--epochs must be a whole number from 1"),
    (["--hidden", "0"], "--hidden '0': give at least one positive width"),
    (["--k-range", "1..2"], "k range 1..2 is invalid"),
    (["--num-descriptors", "0"], "--num-descriptors must be a whole number from 1"),
])
def test_fit_models_training_and_selection_options_are_checked_before_hours_of_generation(args, words, tmp_path):
    line = one_error_line(run_cli("fit-model", *BROKEN_ANNY, "--scorer", "measure", "--out", tmp_path / "run", *args))
    assert words in line and "batch_size" not in line, line
    assert not (tmp_path / "run").exists()


def test_a_model_option_that_would_build_a_huge_mesh_is_refused_by_the_model(tmp_path):
    for model, option, words in (("toy", "rings=1000000000", "rings must be from 4 to 512"),
                                 ("blob", "subdivisions=30", "subdivisions must be from 0 to 7")):
        line = one_error_line(run_cli("generate", "-p", model, "--model-option", option, "--scorer", "measure",
                                       "--samples", "4", "--out", tmp_path / model))
        assert words in line, line
        assert not (tmp_path / model).exists()


LONG_NAME = "n" * 300  # longer than a file name may be (255 bytes): a look-up raises OSError, not False


@pytest.mark.parametrize("args", [
    ["select", LONG_NAME], ["train", LONG_NAME, "--out", "b", "--descriptors", "tall"], ["discover", LONG_NAME],
    ["export", LONG_NAME, "--out", "x.glb"], ["export", "b", "--out", f"{LONG_NAME}.glb"], ["evaluate", LONG_NAME],
    ["generate", "-p", "toy", "--scorer", "measure", "--out", LONG_NAME], ["merge", LONG_NAME, "--out", "m"],
    ["clip", "check", f"/tmp/{LONG_NAME}/w.safetensors"], ["models", "--model-path", f"/tmp/{LONG_NAME}"],
    ["sliders", "b", "--save-dir", LONG_NAME, "--port", "1"], ["descriptors", f"{LONG_NAME}/words.txt"],
])
def test_a_path_too_long_for_the_file_system_is_one_line(args, tmp_path):
    line = one_error_line(run_cli(*args, cwd=tmp_path))
    assert "bytes (at most 255)" in line or "too long for the file system" in line, line
    assert len(line) < 400 and not list(tmp_path.iterdir())
