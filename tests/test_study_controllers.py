"""The study with the paper's four controllers: a short study on tiny models, in-process,
on two processes and on a Dask cluster, must give identical runs. This checks the
controllers' `reset()` and warm-start state as much as the runner, and that no number
depends on the executor's environment (BLAS threads, allocator settings)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from gemsmpc.experiments import StudySettings, run_study
from gemsmpc.experiments.closed_loop import TIMING_COLUMNS


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from gemsmpc.cli import main

    root = tmp_path_factory.mktemp("tiny")
    assert (
        main(
            [
                "data",
                "--cycles",
                "3000",
                "--seed",
                "1",
                "--out",
                str(root / "data"),
                "--no-plots",
                "--no-progress",
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "train",
                "--data",
                str(root / "data"),
                "--out",
                str(root / "models"),
                "--epochs-fhat",
                "3",
                "--epochs-wae",
                "2",
                "--eval-samples",
                "100",
                "--no-plots",
                "--no-progress",
            ]
        )
        == 0
    )
    return root / "models"


#: Tiny models hold only mid-range loads in steady state: references 2.8 and 3.2 bar.
SETTINGS = StudySettings(
    controllers=("nmpc", "gaussian", "pc", "gem"),
    runs=2,
    cycles=8,
    schedule=((0, (7.0, 2.8)), (4, (7.0, 3.2))),
    seed=1,
)


def _runs(study: Path) -> dict[str, pd.DataFrame]:
    return {
        str(p.relative_to(study)): pq.read_table(p).to_pandas().drop(columns=list(TIMING_COLUMNS))
        for p in sorted((study / "runs").rglob("*.parquet"))
    }


def _assert_bitwise_equal(a: pd.DataFrame, b: pd.DataFrame, where: str) -> None:
    assert list(a.columns) == list(b.columns) and a.dtypes.equals(b.dtypes), where
    for c in a.columns:
        x, y = a[c].to_numpy(), b[c].to_numpy()
        if x.dtype.kind == "f":  # bitwise: no tolerance, and -0.0 != 0.0, NaN payloads count
            same = x.view(np.int64) == y.view(np.int64)
        else:
            same = x == y
        assert np.all(same), f"{where}: column {c} differs at cycles {np.flatnonzero(~same)}"


@pytest.fixture(scope="module")
def local_studies(tiny_models: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The study in this process with 4 BLAS threads (a caller on a many-core machine) and on
    the local spawn pool of two processes (one BLAS thread each)."""
    from threadpoolctl import threadpool_limits

    root = tmp_path_factory.mktemp("local")
    with threadpool_limits(4):
        a = run_study(SETTINGS, root / "inproc", models_dir=tiny_models, workers=1, progress=False)
    b = run_study(SETTINGS, root / "pool", models_dir=tiny_models, workers=2, progress=False)
    assert len(a.computed) == len(b.computed) == 8
    return {"inproc": root / "inproc", "pool": root / "pool"}


def test_four_controllers_same_runs_on_one_or_two_workers(local_studies: dict[str, Path]):
    one, two = _runs(local_studies["inproc"]), _runs(local_studies["pool"])
    assert one.keys() == two.keys() and len(one) == 8
    for k in one:
        _assert_bitwise_equal(one[k], two[k], f"pool {k}")
        assert (one[k].iterations >= 0).all(), one[k].status.tolist()  # no solve raised


def test_dask_cluster_and_local_executors_give_bitwise_identical_runs(
    tiny_models: Path, local_studies: dict[str, Path], tmp_path: Path
):
    """NMPC and GEM-SMPC on a Dask cluster (2 worker processes, 1 thread each, in the
    nanny's environment: OMP_NUM_THREADS=1, MALLOC_TRIM_THRESHOLD_=65536, ...) give the same
    bits in every column but the timings as in this process and on the local pool."""
    from distributed import LocalCluster

    st = dataclasses.replace(SETTINGS, controllers=("nmpc", "gem"))
    with LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
    ) as cluster:
        run_study(
            st,
            tmp_path / "dask",
            models_dir=tiny_models,
            scheduler=cluster.scheduler_address,
            progress=False,
        )
    dask = _runs(tmp_path / "dask")
    assert len(dask) == 4
    for name, study in local_studies.items():
        local = _runs(study)
        for k in dask:  # a run's numbers do not depend on the other controllers of the study
            _assert_bitwise_equal(local[k], dask[k], f"dask vs {name} {k}")
