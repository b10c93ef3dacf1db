"""The command line as users run it: its output and exit status, with plugins that fail to load.

``--version`` and ``--help`` run in a process of their own (``python -m semantify``, and what
``--help`` imports); the rest in this process (:func:`tests.fixtures.cli.run_cli`).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tests.fixtures.cli import one_line_error, run_cli
from tests.test_plugins import write_distribution


@pytest.fixture
def broken_site(tmp_path):
    """An installed distribution whose plugin module fails to import, first on the import path."""
    site = tmp_path / "site"
    site.mkdir()
    write_distribution(site, "semantify-broken", {"broken": "broken_plugin"},
                       {"broken_plugin": "raise ImportError('needs a library that is not installed')\n"})
    return [site]


def test_version_prints_the_package_version():
    import semantify

    result = subprocess.run([sys.executable, "-m", "semantify", "--version"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == f"semantify {semantify.__version__}"


def test_the_program_exits_with_its_status_after_its_exit_work_and_its_threads(tmp_path):
    """The program skips the interpreter's teardown, but not what an exit must do: ``atexit``
    work (temporary folders, Ray's shutdown) runs, output is flushed, the status is kept, and a
    thread still writing is waited for."""
    code = textwrap.dedent(f"""
        import atexit, sys, threading, time
        from pathlib import Path
        from semantify.cli import _exit
        out = Path({str(tmp_path)!r})
        atexit.register(lambda: (out / "atexit").write_text("ran"))
        if sys.argv[1] == "thread":
            threading.Thread(target=lambda: (time.sleep(0.5), (out / "thread").write_text("done"))).start()
        sys.stdout.write("unflushed line")  # no newline: still buffered
        _exit(int(sys.argv[2]))
    """)
    for mode, status in (("plain", 3), ("thread", 0)):
        result = subprocess.run([sys.executable, "-c", code, mode, str(status)], capture_output=True, text=True)
        assert result.returncode == status, result.stderr
        assert result.stdout == "unflushed line"
        assert (tmp_path / "atexit").read_text() == "ran"
        (tmp_path / "atexit").unlink()
    assert (tmp_path / "thread").read_text() == "done"
    profiled = subprocess.run([sys.executable, "-m", "cProfile", "-o", str(tmp_path / "prof"), "-m", "semantify",
                               "--version"], capture_output=True, text=True)
    assert profiled.returncode == 0 and (tmp_path / "prof").stat().st_size > 0, "a profiler writes its file on the way out"


def test_ctrl_c_says_interrupted_stops_the_measuring_workers_and_keeps_the_finished_shards(tmp_path):
    """Ctrl-C (SIGINT to the terminal's process group) in a long `generate` whose batches are
    measured in worker processes: one line "interrupted", status 130, no traceback from the
    program or its workers, the workers gone, and the shards written before it whole."""
    import signal
    import time

    import numpy as np

    out = tmp_path / "ds"
    code = textwrap.dedent(f"""
        import sys
        import semantify.nets as nets
        nets.cores_taken = lambda: False  # the suite's own load must not keep the workers from starting
        sys.argv = ["semantify", "generate", "--plugin", "toy", "--scorer", "measure", "--samples", "500000",
                    "--out", {str(out)!r}]
        from semantify.cli import run
        run()
    """)
    # a terminal's program starts with Ctrl-C at its default; pytest-xdist's workers ignore SIGINT,
    # and a child would inherit that (Python then installs no KeyboardInterrupt handler)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 600
    while not (out / "shard-00000.npz").exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    workers = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    os.killpg(proc.pid, signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        proc.kill()  # and its workers end when their input does
        proc.communicate()
        pytest.fail("the run did not stop on Ctrl-C")
    assert proc.returncode == 130 and err.splitlines()[-1] == "interrupted", err
    assert "Traceback" not in err
    assert len(workers) == 2, "the run measured in two worker processes"
    assert not [w for w in workers if Path(f"/proc/{w}").exists()], "the workers ended with the run"
    shards = sorted(out.glob("shard-*.npz"))
    assert shards and all(len(np.load(s)["coefficients"]) == 250 for s in shards)


def test_help_path_does_not_import_torch():
    code = textwrap.dedent("""
        import sys
        sys.argv = ["semantify", "--help"]
        from semantify.cli import main
        try:
            main()
        except SystemExit:
            pass
        heavy = [m for m in ("torch", "open_clip", "pyrender", "viser", "sklearn", "matplotlib", "ray") if m in sys.modules]
        print("HEAVY=" + ",".join(heavy))
    """)
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert "HEAVY=\n" in result.stdout, result.stdout + result.stderr
    assert "plugins" in result.stdout and "descriptors" in result.stdout


def test_plugins_json_lists_builtins_and_a_broken_plugin_with_its_error(broken_site):
    result = run_cli("plugins", "--json", path=broken_site)
    assert result.returncode == 0, result.stderr
    rows = json.loads(result.stdout)["plugins"]
    toy = [r for r in rows if r["kind"] == "model" and r["name"] == "toy"]
    assert toy and toy[0]["distribution"] == "semantify-3dmm" and toy[0]["status"] == "ok"
    broken = [r for r in rows if r["name"] == "broken"]
    assert broken and broken[0]["status"] == "error"
    assert "needs a library that is not installed" in broken[0]["error"]
    assert broken[0]["distribution"] == "semantify-broken"


def test_other_commands_still_work_beside_a_broken_plugin(broken_site):
    result = run_cli("descriptors", "smal", path=broken_site)
    assert result.returncode == 0, result.stderr
    assert "lion" in result.stdout


def test_strict_plugins_turns_a_broken_plugin_into_a_clear_failure(broken_site):
    result = run_cli("plugins", path=broken_site, env={"SEMANTIFY_STRICT_PLUGINS": "1"})
    assert one_line_error(result).startswith("error: plugin 'broken' failed")


def test_bad_descriptor_file_is_one_line_and_exit_2(tmp_path):
    bad = tmp_path / "words.txt"
    bad.write_text("fat\nfat\n")
    one_line_error(run_cli("descriptors", bad), "already appears on line 1")


def test_descriptors_shows_a_preset_and_marks_the_papers_choice():
    result = run_cli("descriptors", "flame-shape")
    assert result.returncode == 0
    assert "long neck  *" in result.stdout and "fat / thin" in result.stdout


def test_descriptors_of_the_measure_scorer_lists_its_measurements_with_units():
    from semantify.scoring.measure import MEASURES, UNITS, VOCABULARY

    result = run_cli("descriptors", "measure")
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[0].startswith(f"measure: {len(VOCABULARY)} descriptors")
    for name, unit in UNITS.items():  # the measurements and the scale-free ratios
        assert any(line.split("[")[0].strip() == name and f"[{unit}]" in line for line in lines[1:]), name
    as_json = run_cli("descriptors", "measure", "--json")
    assert as_json.returncode == 0, as_json.stderr
    listed = json.loads(as_json.stdout)
    assert [d["name"] for d in listed["descriptors"]] == list(VOCABULARY) and set(MEASURES) < set(VOCABULARY)
    assert all(d["unit"] == UNITS[d["name"]] for d in listed["descriptors"])


def test_plugins_json_lists_the_installed_tutorial_plugin():
    pytest.importorskip("semantify_example", reason="the tutorial plugin is installed by scripts/setup")
    result = run_cli("plugins", "--json")
    assert result.returncode == 0, result.stderr
    rows = json.loads(result.stdout)["plugins"]
    blob = [r for r in rows if r["kind"] == "model" and r["name"] == "blob"]
    assert blob and blob[0]["plugin"] == "example" and blob[0]["distribution"] == "semantify-example"


def test_a_run_in_this_process_prints_what_the_installed_command_prints(tmp_path):
    """The in-process runner the other tests use is faithful: the console script, in a process of
    its own, gives the same exit status and output, for a success, a usage error and a bad file."""
    bad = tmp_path / "words.txt"
    bad.write_text("fat\nfat\n")
    command = Path(sys.executable).with_name("semantify")
    env = {k: v for k, v in os.environ.items() if k != "SEMANTIFY_STRICT_PLUGINS"}
    for args in (["descriptors", "toy"], ["generate", "--samples", "many"], ["descriptors", str(bad)]):
        process = subprocess.run([str(command), *args], capture_output=True, text=True, env=env)
        here = run_cli(*args)
        assert (here.returncode, here.stdout, here.stderr) == (process.returncode, process.stdout, process.stderr)
