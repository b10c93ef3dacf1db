"""Root conftest: loads every fixture module in tests/fixtures/ (one module per concern), and
says how pytest-xdist shares the tests out among its workers.

It also runs torch, OpenMP and BLAS on one thread (before anything imports them; this process,
the ``semantify`` processes tests start and Ray's workers alike), unless ``OMP_NUM_THREADS`` is
set: the tests' batches are tiny, and on a busy machine two threads spend their time waiting for
each other (on 2 cores at load 12, the toy selection test took 21 s with one thread and more than
300 s with two). Under xdist that is one thread per worker.

The README's ``python -m pytest`` runs in worker processes (pyproject's ``addopts``: ``-n auto
--dist loadgroup``, at most :data:`MAX_WORKERS` workers; ``-n 0`` runs in this process alone).
Work goes out in groups, one group to one worker (``pytest_collection_modifyitems`` below):

- a test file's tests are a group, so its module fixtures are built once;
- every test that uses the local Ray instance (``ray_cluster``) is one group, "ray", so that the
  instance is started once; tests/test_ray_cluster.py's multi-node cluster is another,
  "ray-nodes". The two may run at the same time (each Ray has its own ports and folders, and
  neither is one that an address-less ``ray.init()`` joins), as may the Ray tests that start
  their own instance or cluster (their files' groups);
- every test that drives headless Chromium (``chromium``) is one group: one browser at a time,
  each with the CPU that software WebGL needs;
- :data:`FIRST` groups are sent out first, the longest ones, so that no worker is left with a
  long group at the end while the others wait.

Artefacts that several files read (the Anny bundle, the tiny CLIP, the CLIP toy bundle) are
built once for all workers (``tests/fixtures/_once.py``). Descriptor embeddings are not kept
between runs (``SEMANTIFY_TEXT_CACHE=off``).
"""

import os
from pathlib import Path

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")
# descriptor embeddings are not kept between runs (a test's scores never come from an earlier
# test's, nor is the user's cache written); the tests of the cache give it a folder of their own
os.environ.setdefault("SEMANTIFY_TEXT_CACHE", "off")

pytest_plugins = sorted(
    f"tests.fixtures.{p.stem}"
    for p in (Path(__file__).parent / "tests" / "fixtures").glob("*.py")
    if not p.stem.startswith("_")
)

#: ``-n auto`` starts one worker per core, and no more than this (each holds torch, Anny, a CLIP)
MAX_WORKERS = 4

#: groups that fixtures name: tests that use the fixture run one after another, in one worker
FIXTURE_GROUPS = {"ray_cluster": "ray", "chromium": "browser"}

#: the groups that take longest (about 10 s or more on 2 busy cores), longest first: a worker
#: that starts one of them early leaves the short ones to fill the other workers' time. The two
#: Ray groups start side by side (about 80 and 60 s on 2 busy cores), the browser's (about 100 s)
#: goes to the worker that is done first: beside the browser's software WebGL, which takes more
#: than a core while a page loads, the Ray tests' actor starts took ~30 s longer in all
FIRST = (
    "ray",
    "ray-nodes",
    "browser",
    "tests/test_fit.py",
    "tests/test_ray.py",
    "plugins/semantify-anny/tests/test_anny_commands.py",
    "tests/test_fidelity.py",
    "tests/test_progress.py",
    "tests/test_ray_cluster.py",
    "tests/test_dataset.py",
    "tests/test_sliders_sessions.py",
    "tests/test_sliders_security.py",
    "tests/test_web_page.py",
    "tests/test_discover.py",
    "tests/test_reachable.py",
)


@pytest.hookimpl(optionalhook=True)  # an xdist hook: no error where xdist is not loaded
def pytest_xdist_auto_num_workers(config):
    """``-n auto``: one worker per core this process may use, at most :data:`MAX_WORKERS`."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, min(MAX_WORKERS, cores))


def xdist_group_of(item) -> str:
    """The xdist group of a test: a fixture's (:data:`FIXTURE_GROUPS`), else its file's."""
    for fixture, group in FIXTURE_GROUPS.items():
        if fixture in item.fixturenames:
            return group
    return item.nodeid.split("::", 1)[0]


def pytest_collection_modifyitems(config, items):
    """Mark each test with its group (one already marked keeps its own); in an xdist worker, put
    the :data:`FIRST` groups first, each in its collection order (every worker collects the
    same). A run in one process keeps pytest's order."""
    if not config.pluginmanager.hasplugin("xdist"):  # -p no:xdist: no groups to mark
        return
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(xdist_group_of(item)))
    if "PYTEST_XDIST_WORKER" not in os.environ:
        return
    rank = {group: i for i, group in enumerate(FIRST)}

    def order(item):
        mark = item.get_closest_marker("xdist_group")
        return rank.get(mark.args[0] if mark.args else mark.kwargs.get("name"), len(FIRST))

    items[:] = sorted(items, key=order)  # stable: the order within a rank is pytest's
