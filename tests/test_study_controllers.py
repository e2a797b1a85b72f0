"""The study with the paper's four controllers: a short study on tiny models, in-process
and on two processes, must give identical runs. This checks the controllers' `reset()` and
warm-start state as much as the runner."""

from __future__ import annotations

from pathlib import Path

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
