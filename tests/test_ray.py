"""Generation on Ray: the same files as a local run, retries, resuming, worker errors, the CLI.

The tests that run on Ray in this process share one local Ray instance (``ray_cluster``: 2 CPUs,
no GPU; conftest.py's ``FIXTURE_GROUPS`` puts them in one pytest-xdist worker, the "ray" group);
runs are small, and those whose point is not several workers start one (each worker imports
torch, CLIP, the model). The others (a ``semantify`` process with a Ray instance of its own, no
Ray at all, an unreachable address) are this file's group and may run beside the "ray" group and
tests/test_ray_cluster.py's cluster: every Ray instance has its own ports and session folder, and
none of them is one that ``ray.init()`` without an address would join (that cluster does not
write its address where Ray looks for one).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest

from semantify.errors import EngineError
from tests.fixtures.cli import one_line_error, run_cli

SIZE = 64
SMALL = {"samples": 20, "shard_size": 6, "batch_size": 4, "size": SIZE}


def folder_files(path):
    return {p.relative_to(path).as_posix(): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def clip(tiny_clip):
    import semantify

    return semantify.get_scorer("clip", model=tiny_clip.model, weights=tiny_clip.weights)


@pytest.fixture(scope="module")
def local_run(toy_model, clip, tmp_path_factory):
    """The local run every Ray run of these settings must equal, byte for byte."""
    from semantify.data.generate import generate_dataset

    out = tmp_path_factory.mktemp("local") / "ds"
    generate_dataset(out, toy_model, scorer=clip, save_images=True, **SMALL)
    return out


#: the retry and resume tests' runs: the toy measured, its contact sheet rendered (the batches
#: carry vertices, and the renders of the rows the sheet shows). Losing a worker and resuming are the
#: engine's, whatever the scorer; the CLIP scorer on Ray is the first test's, in both of its
#: layouts. A measuring actor starts in about half the CPU of a CLIP one (no open_clip, torchvision
#: or CLIP model to load), and these tests start five of them
MEASURED = {**SMALL, "scorer": "measure", "save_images": True}


@pytest.fixture(scope="module")
def measured_run(toy_model, tmp_path_factory):
    """The local run every Ray run of :data:`MEASURED` must equal, byte for byte."""
    from semantify.data.generate import generate_dataset

    out = tmp_path_factory.mktemp("measured") / "ds"
    generate_dataset(out, toy_model, **MEASURED)
    return out


def ray_engine(**options):
    from semantify.data.engines import get_engine

    return get_engine("ray", **options)


def worker_pids() -> list[int]:
    """This session's Ray worker processes (descendants of this process named ray::_Worker)."""
    parents: dict[int, int] = {}
    names: dict[int, str] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                stat = f.read()
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                names[int(entry)] = f.read().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        parents[int(entry)] = int(stat.rsplit(")", 1)[1].split()[1])

    def mine(pid: int) -> bool:
        while pid > 1:
            pid = parents.get(pid, 0)
            if pid == os.getpid():
                return True
        return False

    return [p for p, name in names.items() if name.startswith("ray::_Worker") and mine(p)]


def wait_until(condition, seconds: float = 30.0) -> bool:
    import time

    deadline = time.monotonic() + seconds
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.2)
    return True


def test_a_ray_run_writes_the_files_of_a_local_run(ray_cluster, toy_model, clip, local_run, tmp_path):
    from semantify.data.generate import generate_dataset

    seen = []
    generate_dataset(tmp_path / "ray", toy_model, scorer=clip, save_images=True, engine=ray_engine(),
                     progress=lambda d, t: seen.append((d, t)), **SMALL)
    assert folder_files(tmp_path / "ray") == folder_files(local_run)
    assert seen[0] == (0, 20) and seen[-1] == (20, 20), "one progress bar over all workers"
    assert [d for d, _ in seen] == sorted(d for d, _ in seen)
    # rendering and scoring in separate actors (how GPU scorers run) gives the same bytes too
    generate_dataset(tmp_path / "split", toy_model, scorer=clip, save_images=True,
                     engine=ray_engine(workers=1, scorer_actors=1), **SMALL)
    assert folder_files(tmp_path / "split") == folder_files(local_run)
    with pytest.raises(EngineError, match=r"--gpus-per-scorer 1: the Ray cluster has 0 GPUs"):
        generate_dataset(tmp_path / "gpu", toy_model, scorer=clip, engine=ray_engine(gpus_per_scorer=1), **SMALL)


def test_a_killed_worker_is_retried_to_the_same_files(ray_cluster, toy_model, measured_run, tmp_path):
    from semantify.data.generate import generate_dataset

    killed, notes = [], []

    def kill_a_worker(done, total, **info):
        notes.append(info.get("note", ""))
        if 0 < done < total and not killed:
            pids = worker_pids()
            assert pids, "the run's Ray workers are found"
            os.kill(pids[0], signal.SIGKILL)
            killed.append(pids[0])

    engine = ray_engine()
    generate_dataset(tmp_path / "ray", toy_model, engine=engine, progress=kill_a_worker, **MEASURED)
    assert killed and wait_until(lambda: killed[0] not in worker_pids())
    assert folder_files(tmp_path / "ray") == folder_files(measured_run)
    # only the killed worker's batches (at most 2 were waiting on it) were computed again, and the run said so
    report = engine.report
    assert report.lost == 1 and 1 <= report.redone <= 2 and report.batches == 7  # 4 shards of 2, 2, 2 and 1 batches
    assert f"{report.redone} batch" in notes[-1] and "redone (1 Ray worker lost)" in notes[-1]


def test_an_interrupted_driver_resumes_to_the_same_files(ray_cluster, toy_model, measured_run, tmp_path):
    from semantify.data.dataset import open_dataset
    from semantify.data.generate import generate_dataset

    out = tmp_path / "ray"

    def interrupt(done, total):
        if 0 < done < total and any(out.glob("shard-*.npz")):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        generate_dataset(out, toy_model, engine=ray_engine(workers=1), progress=interrupt, **MEASURED)
    written = open_dataset(out)
    assert 0 < written.num_samples < 20 and not list(out.glob(".*tmp*"))
    assert wait_until(lambda: not worker_pids()), "the interrupted run's workers are stopped"
    seen = []
    generate_dataset(out, toy_model, engine=ray_engine(workers=1), progress=lambda d, t: seen.append(d), **MEASURED)
    assert seen[0] == written.num_samples, "the resumed run starts after the finished shards"
    assert folder_files(out) == folder_files(measured_run)


def test_a_worker_that_cannot_load_the_model_stops_the_run_with_its_error(ray_cluster, tmp_path, request):
    import semantify
    from semantify.data.generate import generate_dataset
    from tests.fixtures.modelfiles import write_flame

    # the model file is where the driver looks, not where the workers look
    write_flame(tmp_path / "models")
    flame = semantify.get_model("flame", model_path=str(tmp_path / "models"))
    (tmp_path / "elsewhere").mkdir()
    with pytest.raises(EngineError) as err:
        generate_dataset(tmp_path / "ds", flame, scorer="measure", renderer=None, samples=8, size=32,
                         model_path=str(tmp_path / "elsewhere"), engine=ray_engine(workers=1))
    message = str(err.value)
    assert "Ray worker" in message and "cannot start" in message and "generic_model.pkl" in message
    assert len(message.splitlines()) == 1
    assert not list((tmp_path / "ds").glob("shard-*"))

    # a model only this process knows (its plugin is not installed on the workers)
    class Local(type(semantify.get_model("toy"))):
        name = "local-only"

    class Plugin:
        @semantify.hookimpl
        def register_models(self, register):
            register("local-only", Local)

    request.getfixturevalue("fresh_plugins").register(Plugin(), "local-only")
    with pytest.raises(EngineError, match=r"cannot start: unknown model 'local-only'.*every Ray node needs"):
        generate_dataset(tmp_path / "ds2", semantify.get_model("local-only"), scorer="measure", renderer=None,
                         samples=4, size=32, engine=ray_engine(workers=1))


def run_process(*args, env: dict[str, str] | None = None):
    """``python -m semantify ARGS`` in a process of its own: one that has not connected to Ray
    (this one has, through ``ray_cluster``, and a run here would use that connection); ``env``
    is added to this process's environment."""
    env = {**{k: v for k, v in os.environ.items() if k not in ("SEMANTIFY_STRICT_PLUGINS", "RAY_ADDRESS")},
           **(env or {})}
    return subprocess.run([sys.executable, "-m", "semantify", *map(str, args)], capture_output=True, text=True,
                          env=env)


def test_anny_on_ray_writes_the_files_of_a_local_run(ray_cluster, anny_model, tmp_path):
    from semantify.data.generate import generate_dataset

    anny = anny_model
    settings = {"scorer": "measure", "renderer": None, "samples": 30, "size": 32, "batch_size": 8}
    generate_dataset(tmp_path / "local", anny, **settings)
    generate_dataset(tmp_path / "ray", anny, engine=ray_engine(workers=1), **settings)
    assert folder_files(tmp_path / "ray") == folder_files(tmp_path / "local")


#: MKL's AVX2 kernels, the ones it runs on AMD processors and on Intel ones without AVX-512
AVX2_MKL = {"MKL_ENABLE_INSTRUCTIONS": "AVX2", "MKL_DYNAMIC": "FALSE"}


@pytest.mark.slow
def test_a_local_run_on_two_threads_writes_the_files_of_ray_workers_on_one(tmp_path):
    """Issue 23's failure: on a processor where MKL runs its AVX2 kernels, a matrix product of
    Anny's (64 bodies x 136 blend shapes x 41,154 coordinates) has other float bits on two
    threads than on one; the local run used every core, each Ray worker one, and the shards
    differed. ``AVX2_MKL`` makes MKL take those kernels on any x86 processor, as there."""
    from concurrent.futures import ThreadPoolExecutor

    common = ["generate", "--plugin", "anny", "--scorer", "measure", "--samples", 64, "--batch-size", 64,
              "--size", 32]
    # the two processes at once (the Ray one mostly waits for its instance and workers to start);
    # each one's float bits depend on its own thread count, not on what else the machine runs.
    # The Ray one's own instance declares one CPU (RAY_OVERRIDE_RESOURCES, what Ray's autoscaler
    # sets on the nodes it starts): the one batch of 64 goes to one worker either way, and a
    # second worker would load Anny for nothing
    with ThreadPoolExecutor(2) as pool:
        local = pool.submit(run_process, *common, "--out", tmp_path / "local",
                            env={**AVX2_MKL, "OMP_NUM_THREADS": "2"})
        on_ray = pool.submit(run_process, *common, "--engine", "ray", "--out", tmp_path / "ray",
                             env={**AVX2_MKL, "RAY_OVERRIDE_RESOURCES": '{"CPU": 1}'})  # its own Ray
        local, on_ray = local.result(), on_ray.result()
    assert local.returncode == 0, local.stderr
    assert on_ray.returncode == 0, on_ray.stderr
    assert folder_files(tmp_path / "ray") == folder_files(tmp_path / "local")


@pytest.mark.slow
def test_cli_fit_model_on_ray_writes_the_dataset_of_a_local_generate(ray_cluster, tmp_path):
    common = ["--scorer", "measure", "--samples", "30", "--size", "32", "--batch-size", "8"]
    # the engine is what is tested here: the quickest selection and training. In this process,
    # which is connected to that cluster already (a cluster reached by address from a process of
    # its own: the driver tests in tests/test_ray_cluster.py and the unreachable address below)
    fit = run_cli("fit-model", "--plugin", "toy", *common, "--epochs", "3", "--engine", "ray", "--address", ray_cluster,
                  "--selection", "paper", "--no-consistency", "--no-wordnet", "--k-range", "2..3", "--out", tmp_path / "fit")
    assert fit.returncode == 0, fit.stderr
    assert "30/30" in fit.stderr and "samples/s" in fit.stderr  # one bar over the workers (progress: stderr)
    assert (tmp_path / "fit" / "bundle" / "mapper.json").exists()
    toy = run_cli("generate", "--plugin", "toy", *common, "--out", tmp_path / "toy")
    assert toy.returncode == 0, toy.stderr
    assert folder_files(tmp_path / "fit" / "dataset") == folder_files(tmp_path / "toy")

    bad = run_cli("generate", "--plugin", "toy", *common, "--engine", "local", "--address", ray_cluster,
                  "--out", tmp_path / "bad")
    assert one_line_error(bad) == "error: --address is the Ray cluster to run on: use it with --engine ray"


def test_without_ray_every_other_command_works_and_ray_says_how_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now fails, as where it is not installed
    common = ["generate", "--plugin", "toy", "--scorer", "measure", "--samples", "20", "--size", "32"]
    r = run_cli(*common, "--engine", "ray", "--out", tmp_path / "ray")
    assert one_line_error(r, "pip install 'semantify-3dmm[ray]'").startswith(
        "error: --engine ray needs Ray, which is not installed here")
    assert not (tmp_path / "ray").exists()
    ok = run_cli(*common, "--out", tmp_path / "local")
    assert ok.returncode == 0, ok.stderr
    sel = run_cli("select", tmp_path / "local", "--k-range", "2..3", "--no-wordnet", "--selection", "paper")
    assert sel.returncode == 0, sel.stderr
    assert "--engine" in run_cli("generate", "--help").stdout


def test_an_unreachable_cluster_is_one_line_at_once_and_leaves_no_folder(tmp_path):
    import socket

    with socket.socket() as sock:  # a port nothing listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    r = run_process("generate", "--plugin", "toy", "--scorer", "measure", "--samples", "10", "--size", "32",
                    "--engine", "ray", "--address", f"127.0.0.1:{port}", "--out", tmp_path / "ds")
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert lines[-1] == (f"error: cannot reach the Ray cluster at 127.0.0.1:{port} (connection refused); start one "
                         "with `ray start --head` and pass the address it prints to --address, or leave --address "
                         "out for a local instance")
    assert not (tmp_path / "ds").exists(), "a run that computed nothing leaves no dataset folder"
