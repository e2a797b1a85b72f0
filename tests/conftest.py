"""Test-wide fixtures."""

from __future__ import annotations

import os

import pytest

# pytest-xdist runs one test process per core (`-n auto`), as a study's pool runs one run per
# core: the sample NLPs' evaluations then stay on one thread each (`gemsmpc.nlp.threads`;
# two processes with two threads each on two cores only wait for each other). The tests of
# the threads ask for them explicitly.
if os.environ.get("PYTEST_XDIST_WORKER") and "GEMSMPC_THREADS" not in os.environ:
    os.environ["GEMSMPC_THREADS"] = "1"


@pytest.fixture(autouse=True)
def _environment_restored():
    """Every test leaves `os.environ` as it found it.

    A Dask nanny started by a test writes OMP_NUM_THREADS, OPENBLAS_NUM_THREADS,
    MKL_NUM_THREADS, MALLOC_TRIM_THRESHOLD_ and PYTHONHASHSEED into this process's
    environment before it spawns its worker (distributed/nanny.py) and never takes them back.
    Processes spawned by later tests in the same pytest worker would inherit them, so a test's
    numbers would depend on which tests ran before it in its worker.
    """
    saved = dict(os.environ)
    yield
    if dict(os.environ) != saved:
        os.environ.clear()
        os.environ.update(saved)
