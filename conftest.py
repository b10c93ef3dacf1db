"""Root conftest: loads every fixture module in tests/fixtures/ (one module per concern).

It also runs torch, OpenMP and BLAS on one thread (before anything imports them; this process,
the ``semantify`` processes tests start and Ray's workers alike), unless ``OMP_NUM_THREADS`` is
set: the tests' batches are tiny, and on a busy machine two threads spend their time waiting for
each other (on 2 cores at load 12, the toy selection test took 21 s with one thread and more than
300 s with two). Descriptor embeddings are not kept between runs (``SEMANTIFY_TEXT_CACHE=off``).
"""

import os
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
# descriptor embeddings are not kept between runs (a test's scores never come from an earlier
# test's, nor is the user's cache written); the tests of the cache give it a folder of their own
os.environ.setdefault("SEMANTIFY_TEXT_CACHE", "off")

pytest_plugins = sorted(
    f"tests.fixtures.{p.stem}"
    for p in (Path(__file__).parent / "tests" / "fixtures").glob("*.py")
    if not p.stem.startswith("_")
)
