"""The study with the paper's four controllers: a short study on tiny models, in-process,
on two processes and on a Dask cluster, must give identical runs. This checks the
controllers' `reset()` and warm-start state as much as the runner, and that no number
depends on the executor's environment (BLAS threads, allocator settings)."""

from __future__ import annotations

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


def test_four_controllers_same_runs_on_one_or_two_workers(tiny_models: Path, tmp_path: Path):
    # tiny models hold only mid-range loads in steady state: references 2.8 and 3.2 bar
    st = StudySettings(
        controllers=("nmpc", "gaussian", "pc", "gem"),
        runs=2,
        cycles=8,
        segment=4,
        imep_refs=(2.8, 3.2),
        seed=1,
    )
    a = run_study(st, tmp_path / "one", models_dir=tiny_models, workers=1, progress=False)
    b = run_study(st, tmp_path / "two", models_dir=tiny_models, workers=2, progress=False)
    assert len(a.computed) == len(b.computed) == 8
    for f in sorted((tmp_path / "one" / "runs").rglob("*.parquet")):
        g = tmp_path / "two" / f.relative_to(tmp_path / "one")
        da = pq.read_table(f).to_pandas().drop(columns=list(TIMING_COLUMNS))
        db = pq.read_table(g).to_pandas().drop(columns=list(TIMING_COLUMNS))
        pd.testing.assert_frame_equal(da, db, check_exact=True)
        assert (da.iterations >= 0).all(), da.status.tolist()  # no solve raised


def _runs(study: Path) -> dict[str, pd.DataFrame]:
    return {
        str(p.relative_to(study)): pq.read_table(p).to_pandas().drop(columns=list(TIMING_COLUMNS))
        for p in sorted((study / "runs").rglob("*.parquet"))
    }


def _assert_bitwise_equal(a: pd.DataFrame, b: pd.DataFrame, where: str) -> None:
    assert list(a.columns) == list(b.columns), where
    for c in a.columns:
        x, y = a[c].to_numpy(), b[c].to_numpy()
        if x.dtype.kind == "f":  # bitwise: no tolerance, and -0.0 != 0.0, NaN payloads count
            assert x.dtype == y.dtype, (where, c)
            same = x.view(np.int64) == y.view(np.int64)
        else:
            same = x == y
        assert np.all(same), f"{where}: column {c} differs at cycles {np.flatnonzero(~same)}"


def test_dask_cluster_and_local_executors_give_bitwise_identical_runs(
    tiny_models: Path, tmp_path: Path
):
    """NMPC and GEM-SMPC on a Dask cluster (2 worker processes, 1 thread each, the nanny's
    environment: OMP_NUM_THREADS=1, MALLOC_TRIM_THRESHOLD_=65536), on the local spawn pool and
    in this process with 4 BLAS threads: the same bits in every column but the timings."""
    from distributed import LocalCluster
    from threadpoolctl import threadpool_limits

    st = StudySettings(
        controllers=("nmpc", "gem"),
        runs=2,
        cycles=8,
        segment=4,
        imep_refs=(2.8, 3.2),
        seed=2,
    )
    with threadpool_limits(4):  # a caller with many BLAS threads (a many-core machine)
        run_study(st, tmp_path / "inproc", models_dir=tiny_models, workers=1, progress=False)
    run_study(st, tmp_path / "pool", models_dir=tiny_models, workers=2, progress=False)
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
    ref = _runs(tmp_path / "inproc")
    assert len(ref) == 4
    for other in ("pool", "dask"):
        runs = _runs(tmp_path / other)
        assert runs.keys() == ref.keys()
        for k in ref:
            _assert_bitwise_equal(ref[k], runs[k], f"{other} {k}")
    assert all((d.iterations >= 0).all() for d in ref.values())  # every solve ran
