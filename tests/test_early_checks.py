"""What can be checked before the heavy work is checked first: names, ports, output folders.

Each test gives a second mistake the command would only meet later (a model that fails to
build, a bundle that does not exist): the error a user gets must be the first one, alone on one
line, so they learn it at once instead of after building a model or computing a mesh.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from semantify.errors import InputError

#: a place even root cannot create files in (a virtual file system)
UNWRITABLE = Path("/proc/semantify-cannot-write-here")
#: Anny with an option its constructor refuses: an error only building the model would give
BROKEN_ANNY = ["-p", "anny", "--model-option", "batch_size=0"]


def run_cli(*args, timeout=300):
    env = {k: v for k, v in os.environ.items() if k != "SEMANTIFY_STRICT_PLUGINS"}
    return subprocess.run([sys.executable, "-m", "semantify", *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=timeout)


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
