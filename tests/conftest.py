"""Test-wide fixtures."""

from __future__ import annotations

import os

import pytest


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
