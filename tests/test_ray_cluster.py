"""Generation on a Ray cluster of several nodes on this machine (issue 22): the bytes of a local
run across nodes, a node lost mid-run, a node that joins mid-run, a driver that dies while the
cluster stays, scorer actors placed on the nodes that declare GPUs.

The cluster (``nodes``) is :class:`ray.cluster_utils.Cluster`: a head and two worker nodes, one
CPU each, each with a resource of its own and a temporary folder of its own (no file is shared
between nodes but what Ray itself sends: the dataset folder is the driver's only). Tests that
remove or add nodes put the cluster back as they found it.

The tests on that cluster are one pytest-xdist group ("ray-nodes"), which may run beside
tests/test_ray.py's: the cluster does not write its address to ``/tmp/ray/ray_current_cluster``
(:class:`Nodes`), so a ``ray.init()`` elsewhere on the machine without an address starts its own
instance instead of joining this one. The ``ray start`` recipe starts its own nodes and is this
file's group.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from tests.fixtures.cli import run_cli
from tests.test_ray import folder_files, run_process, wait_until

pytestmark = pytest.mark.xdist_group("ray-nodes")

#: toy bodies, measured: many small batches, so that a run has batches in flight on every node
RUN = {"scorer": "measure", "renderer": None, "samples": 96, "shard_size": 12, "batch_size": 2, "size": 32}
BATCHES = 48


class Nodes:
    """The test cluster: its address, its nodes (``head``, ``a``, ``b`` and those added), and
    node ids by name."""

    def __init__(self):
        from unittest import mock

        import ray._private.utils
        from ray.cluster_utils import Cluster

        self.root = Path(tempfile.mkdtemp(prefix="sem-ray-", dir="/tmp"))  # short: Ray's socket paths
        self.cluster = Cluster(enable_token_auth=False)
        self.nodes: dict[str, object] = {}
        # Cluster writes the head's address to /tmp/ray/ray_current_cluster "for convenience in unit
        # testing", where every ray.init() without an address on this machine would find it and
        # join this cluster (tests/test_ray.py's `semantify` process with a Ray of its own, running
        # in another worker): the tests here connect by address, and nothing else should
        with mock.patch.object(ray._private.utils, "write_ray_address", lambda *args, **kwargs: None):
            self.add("head")
        for name in ("a", "b"):
            self.add(name)

    def add(self, name: str, **options):
        """A node of one CPU with the resource ``node-NAME`` and its own temporary folder."""
        options = {"num_cpus": 1, "resources": {f"node-{name}": 1.0}, "object_store_memory": 80 << 20,
                   "temp_dir": str(self.root / name), **options}
        if name == "head":
            options.update(include_dashboard=False)
        self.nodes[name] = self.cluster.add_node(**options)
        self.cluster.wait_for_nodes()
        return self.nodes[name]

    def remove(self, name: str) -> None:
        self.cluster.remove_node(self.nodes.pop(name))

    def node_id(self, name: str) -> str:
        return self.nodes[name].node_id

    @property
    def address(self) -> str:
        return self.cluster.address

    def shutdown(self) -> None:
        self.cluster.shutdown()
        shutil.rmtree(self.root, ignore_errors=True)


@pytest.fixture(scope="module")
def nodes():
    ray = pytest.importorskip("ray", reason="Ray is not installed (./scripts/setup installs semantify-3dmm[ray])")
    import logging

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if ray.is_initialized():  # another module's instance: this module connects to its own cluster
        ray.shutdown()
    cluster = Nodes()
    ray.init(address=cluster.address, log_to_driver=False, logging_level=logging.ERROR)
    try:
        yield cluster
    finally:
        ray.shutdown()
        cluster.shutdown()


@pytest.fixture(scope="module")
def local_run(toy_model, tmp_path_factory):
    from semantify.data.generate import generate_dataset

    out = tmp_path_factory.mktemp("local") / "ds"
    generate_dataset(out, toy_model, **RUN)
    return out


def ray_engine(**options):
    from semantify.data.engines import get_engine

    return get_engine("ray", **options)


def alive_actors(kind: str = "_Worker", alive: bool = True) -> list[dict]:
    """The run's actors of a class (``_Worker``: render workers; ``_Scorer``) alive now (``alive``
    False: also those asked for and still starting), from Ray's own actor table in its GCS
    (``ray.util.state`` asks the dashboard's server, which needs ``ray[default]``; the table is
    what it reads)."""
    import ray

    return [a for a in ray._private.state.actors().values()
            if a["ActorClassName"] == kind and (a["State"] == "ALIVE" if alive else a["State"] != "DEAD")]


def alive_workers() -> list[str]:
    """The node ids of the render (or whole-batch) workers alive now."""
    return [a["Address"]["NodeID"] for a in alive_actors()]


def test_a_run_across_three_nodes_writes_the_files_of_a_local_run(nodes, toy_model, local_run, tmp_path):
    from semantify.data.engines.ray_engine import IN_FLIGHT
    from semantify.data.generate import generate_dataset

    engine = ray_engine()
    placed = []
    generate_dataset(tmp_path / "ray", toy_model, engine=engine,
                     progress=lambda d, t, **i: placed.append(set(alive_workers())) if d and not placed else None,
                     **RUN)
    assert folder_files(tmp_path / "ray") == folder_files(local_run)
    report = engine.report
    every = {nodes.node_id(n) for n in ("head", "a", "b")}
    assert placed[0] == every, "one worker on each node"
    assert set(report.by_node) == every and all(n > 0 for n in report.by_node.values()), report.by_node
    assert report.batches == BATCHES and report.redone == 0
    assert report.peak_in_flight <= IN_FLIGHT * 3, "a bounded number of batches in flight"


def test_a_node_removed_mid_run_costs_only_its_batches(nodes, toy_model, local_run, tmp_path):
    from semantify.data.generate import generate_dataset

    engine = ray_engine()
    notes, removed = [], []

    def remove_node_b(done, total, **info):
        notes.append(info.get("note", ""))
        if done and not removed and nodes.node_id("b") in engine.report.by_node:
            removed.append(nodes.node_id("b"))
            nodes.remove("b")  # its raylet, object store and workers are killed

    try:
        generate_dataset(tmp_path / "ray", toy_model, engine=engine, progress=remove_node_b, **RUN)
    finally:
        if "b" not in nodes.nodes:
            nodes.add("b")
    assert removed, "node b was removed during the run"
    assert folder_files(tmp_path / "ray") == folder_files(local_run)
    report = engine.report
    assert report.lost == 1, "node b's worker, and no other"
    assert 1 <= report.redone <= 2, "only the batches that were on node b (2 at most) were computed again"
    assert report.batches == BATCHES
    assert f"{report.redone} batch" in notes[-1] and "redone (1 Ray worker lost)" in notes[-1]


def test_a_node_that_joins_mid_run_gets_work(nodes, toy_model, local_run, tmp_path):
    from semantify.data.generate import generate_dataset

    engine = ray_engine()
    joined: list[str] = []
    known: set[str] = set()

    def add_node_d(done, total, **info):
        # the run (this callback is its driver's loop) waits for the new node's worker: a little
        # per batch until the run has asked for it (the pool looks for new nodes once a second),
        # then as long as the worker takes to start (imports, the model: slow on a busy machine);
        # from then on the run goes at its own pace and gives the new worker batches
        if done and not joined:
            joined.append(nodes.add("d").node_id)
            known.update(a["ActorID"] for a in alive_actors(alive=False))  # head's, a's and b's (and any still dying)
        elif joined and joined[0] not in engine.report.by_node and joined[0] not in alive_workers():
            if any(a["ActorID"] not in known for a in alive_actors(alive=False)):  # d's, asked for
                assert wait_until(lambda: joined[0] in alive_workers(), 300), "the new node's worker started"
            else:
                time.sleep(0.2)

    try:
        generate_dataset(tmp_path / "ray", toy_model, engine=engine, progress=add_node_d, **RUN)
    finally:
        if "d" in nodes.nodes:
            nodes.remove("d")
    assert folder_files(tmp_path / "ray") == folder_files(local_run)
    assert engine.report.by_node.get(joined[0], 0) > 0, "the node that joined computed batches"
    assert engine.report.started_late >= 1 and engine.report.redone == 0


@pytest.mark.slow
def test_the_driver_dies_the_cluster_stays_and_a_rerun_resumes(nodes, toy_model, tmp_path):
    """The command line on the cluster by address, killed (SIGKILL) after its first shard:
    the nodes stay, the dead driver's workers are stopped, and the same command finishes the
    folder from the shards it wrote, with the bytes of a local run."""
    import ray

    from semantify.data.generate import generate_dataset

    # 4 shards of 250 (the command's shard size) of many small batches: after the first shard
    # the driver has 3 shards to go when it is killed
    args = ["generate", "--plugin", "toy", "--scorer", "measure", "--samples", 1000, "--batch-size", 4,
            "--size", 32, "--engine", "ray", "--address", nodes.address, "--out", tmp_path / "ray"]
    out = tmp_path / "ray"
    env = {k: v for k, v in os.environ.items() if k not in ("SEMANTIFY_STRICT_PLUGINS", "RAY_ADDRESS")}
    driver = subprocess.Popen([sys.executable, "-m", "semantify", *map(str, args)], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        assert wait_until(lambda: any(out.glob("shard-*.npz")) or driver.poll() is not None, 300)
        driver.send_signal(signal.SIGKILL)
        driver.wait()
    finally:
        if driver.poll() is None:
            driver.kill()
    written = {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in out.glob("shard-*.npz")}
    assert 0 < len(written) < 4, "killed after its first shard, before its last"
    assert all(n["Alive"] for n in ray.nodes() if n["NodeID"] in {nodes.node_id(x) for x in nodes.nodes}), \
        "every node of the cluster is still up"
    assert wait_until(lambda: not alive_workers(), 60), "the dead driver's workers are stopped"

    rerun = run_cli(*args)  # here: this process is connected to the cluster already, as the dead driver was
    assert rerun.returncode == 0, rerun.stderr
    for name, stat in written.items():
        p = out / name
        assert (p.stat().st_ino, p.stat().st_mtime_ns) == stat, f"{name} was kept, not computed again"
    generate_dataset(tmp_path / "local", toy_model, scorer="measure", renderer=None, samples=1000, batch_size=4,
                     size=32)
    assert folder_files(out) == folder_files(tmp_path / "local")


def test_scorer_actors_go_to_the_nodes_that_declare_gpus(nodes, toy_model, tiny_clip, tmp_path):
    """A node that declares a GPU (Ray takes the count; there is no device) gets the scorer
    actor of ``--gpus-per-scorer 1``; the CPU-only nodes get the render actors. Its actor sees no
    CUDA device, says so in the run's progress note, and scores on the CPU: the files are a local
    run's."""
    import semantify
    from semantify.data.generate import generate_dataset

    clip = semantify.get_scorer("clip", model=tiny_clip.model, weights=tiny_clip.weights, device="cpu")
    settings = {"samples": 24, "shard_size": 12, "batch_size": 4, "size": 64}
    generate_dataset(tmp_path / "local", toy_model, scorer=clip, **settings)
    gpu = nodes.add("gpu", num_gpus=1).node_id
    engine = ray_engine(gpus_per_scorer=1)
    seen, notes = {}, []

    def look(done, total, **info):
        notes.append(info.get("note", ""))
        if done and not seen:
            seen.update(scorers=[a["Address"]["NodeID"] for a in alive_actors("_Scorer")], renderers=alive_workers())

    try:
        generate_dataset(tmp_path / "ray", toy_model, scorer=clip, engine=engine, progress=look, **settings)
    finally:
        nodes.remove("gpu")
    assert seen["scorers"] == [gpu], "the scorer actor is on the node that declares a GPU"
    assert sorted(seen["renderers"]) == sorted(nodes.node_id(n) for n in ("head", "a", "b")), \
        "one render actor on each CPU-only node, none on the GPU node"
    import torch

    if torch.cuda.is_available():  # a machine with a real GPU: the actor encodes on it
        assert "sees no CUDA device" not in notes[-1]
        return
    assert "was given 1 GPU of its node but sees no CUDA device: it scores on the CPU" in notes[-1]
    assert folder_files(tmp_path / "ray") == folder_files(tmp_path / "local")


def ray_start(log: Path, *args) -> subprocess.Popen:
    """``ray start ARGS --block``: the node runs until this process is sent SIGTERM, which stops
    every process of that node (and only of that node: ``ray stop`` would stop every Ray of the
    machine); waits for ``Ray runtime started``."""
    proc = subprocess.Popen([str(Path(sys.executable).with_name("ray")), "start", *map(str, args), "--block"],
                            stdout=log.open("w"), stderr=subprocess.STDOUT,
                            env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"})
    if not wait_until(lambda: "Ray runtime started" in log.read_text() or proc.poll() is not None, 120):
        proc.terminate()
    assert "Ray runtime started" in log.read_text(), log.read_text()[-2000:]
    return proc


@pytest.mark.slow
@pytest.mark.xdist_group("tests/test_ray_cluster.py")  # its own nodes: no need to wait for the cluster's group
def test_the_ray_start_recipe_of_the_docs_writes_the_files_of_a_local_run(tmp_path):
    """docs/scale.md's recipe for a real cluster, on this machine: ``ray start --head`` and ``ray
    start --address`` (each node with its own --temp-dir: nothing shared), then ``semantify
    generate --engine ray --address HEAD:PORT`` from a process that is no node."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    root = Path(tempfile.mkdtemp(prefix="sem-rs-", dir="/tmp"))
    common = ["generate", "--plugin", "toy", "--scorer", "measure", "--samples", 60, "--batch-size", 4, "--size", 32]
    started = []
    try:
        started.append(ray_start(tmp_path / "head.log", "--head", f"--port={port}", "--node-ip-address=127.0.0.1",
                                 "--num-cpus=1", "--include-dashboard=false", f"--temp-dir={root / 'head'}"))
        started.append(ray_start(tmp_path / "node.log", f"--address=127.0.0.1:{port}", "--node-ip-address=127.0.0.1",
                                 "--num-cpus=1", f"--temp-dir={root / 'node'}"))
        on_ray = run_process(*common, "--engine", "ray", "--address", f"127.0.0.1:{port}", "--out", tmp_path / "ray")
        assert on_ray.returncode == 0, on_ray.stderr
    finally:
        for proc in started:
            proc.terminate()
        for proc in started:
            proc.wait(60)
        shutil.rmtree(root, ignore_errors=True)
    local = run_cli(*common, "--out", tmp_path / "local")
    assert local.returncode == 0, local.stderr
    assert folder_files(tmp_path / "ray") == folder_files(tmp_path / "local")
