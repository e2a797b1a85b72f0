"""The study machinery: common random numbers, resumption after SIGKILL, executor equivalence,
manifest checks. Runs on the labelled baselines (oracle, openloop), which are fast."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import polars as pl
import pyarrow.parquet as pq
import pytest
from gemsmpc.experiments import StudyMismatchError, StudySettings, load_study, run_noise, run_study
from gemsmpc.experiments.closed_loop import TIMING_COLUMNS
from gemsmpc.experiments.storage import run_path
from gemsmpc.experiments.summary import summarize
from gemsmpc.plant.engine_plant import VirtualEnginePlant
from gemsmpc.plant.interface import initial_state
from gemsmpc.system import load_system

BASELINES = ("oracle", "openloop")


def _settings(runs: int = 4, cycles: int = 24, **kw) -> StudySettings:  # type: ignore[no-untyped-def]
    return StudySettings(
        controllers=kw.pop("controllers", BASELINES),
        runs=runs,
        cycles=cycles,
        segment=6,
        seed=kw.pop("seed", 3),
        **kw,
    )


def _files(study: Path) -> dict[str, tuple[int, int]]:
    """run file -> (inode, mtime_ns)."""
    return {
        str(p.relative_to(study)): (p.stat().st_ino, p.stat().st_mtime_ns)
        for p in sorted((study / "runs").rglob("*.parquet"))
    }


def _contents(study: Path) -> dict[str, pd.DataFrame]:
    out = {}
    for p in sorted((study / "runs").rglob("*.parquet")):
        out[str(p.relative_to(study))] = (
            pq.read_table(p).to_pandas().drop(columns=list(TIMING_COLUMNS))
        )
    return out


def _assert_same_runs(a: Path, b: Path) -> None:
    ca, cb = _contents(a), _contents(b)
    assert ca.keys() == cb.keys() and ca
    for k in ca:
        pd.testing.assert_frame_equal(ca[k], cb[k], check_exact=True)


def test_run_noise_depends_on_seed_and_run_only() -> None:
    a = run_noise(7, 3, 120)
    assert a.shape == (120, 2)
    np.testing.assert_array_equal(a, run_noise(7, 3, 120))
    np.testing.assert_array_equal(a[:50], run_noise(7, 3, 50))  # prefix: no dependence on K
    assert not np.allclose(a, run_noise(7, 4, 120))
    assert not np.allclose(a, run_noise(8, 3, 120))


def test_start_state_is_the_steady_state_of_the_first_reference() -> None:
    system = load_system("virtual-engine")
    plant = system.make_plant()
    x0, u = initial_state(system, plant, "trim", 7.0, 2.8)
    np.testing.assert_allclose(x0[:2], [7.0, 2.8], atol=1e-4)
    np.testing.assert_allclose(plant.mean(x0, u), x0, atol=1e-6)
    x_safe, u_safe = initial_state(system, plant, "safe", 7.0, 2.8)
    np.testing.assert_array_equal(u_safe, system.safe_input)
    np.testing.assert_allclose(plant.mean(x_safe, u_safe), x_safe, atol=1e-6)


def test_paired_runs_share_the_noise_and_start(tmp_path: Path) -> None:
    st = _settings(runs=2, cycles=12)
    run_study(st, tmp_path, workers=1, progress=False)
    df = load_study(tmp_path)
    for r in range(2):
        a = df[(df.controller == "oracle") & (df.run == r)]
        b = df[(df.controller == "openloop") & (df.run == r)]
        np.testing.assert_array_equal(a[["w1", "w2"]].to_numpy(), b[["w1", "w2"]].to_numpy())
        np.testing.assert_array_equal(a[["w1", "w2"]].to_numpy(), run_noise(3, r, 12))
        assert a.iloc[0][["ca50_meas", "imep_meas"]].tolist() == pytest.approx([7.0, 2.8], abs=1e-4)
    # receding horizon: measured state of cycle k+1 is the outcome of cycle k
    a = df[(df.controller == "oracle") & (df.run == 0)]
    np.testing.assert_array_equal(a.ca50.to_numpy()[:-1], a.ca50_meas.to_numpy()[1:])
    # readable by polars too
    pf = pl.read_parquet(run_path(tmp_path, "oracle", 0))
    assert pf.height == 12 and "slack_active" in pf.columns


def test_executors_and_worker_counts_give_identical_runs(tmp_path: Path) -> None:
    from distributed import LocalCluster

    st = _settings(runs=4, cycles=24)
    run_study(st, tmp_path / "inproc", workers=1, progress=False)
    run_study(st, tmp_path / "pool2", workers=2, progress=False)
    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        run_study(st, tmp_path / "dask", scheduler=cluster.scheduler_address, progress=False)
    _assert_same_runs(tmp_path / "inproc", tmp_path / "pool2")
    _assert_same_runs(tmp_path / "inproc", tmp_path / "dask")
    a = summarize(tmp_path / "inproc", n_boot=300)
    b = summarize(tmp_path / "dask", n_boot=300)
    for c in st.controllers:
        for k in ("ca50_variance", "rmse_ca50", "rmse_imep", "ci95", "misfires"):
            assert a["controllers"][c][k] == b["controllers"][c][k]


def _spawn_study(out: Path, runs: int) -> subprocess.Popen[bytes]:
    cmd = [
        sys.executable,
        "-m",
        "gemsmpc.cli",
        "study",
        "--controllers",
        ",".join(BASELINES),
        "--runs",
        str(runs),
        "--cycles",
        "24",
        "--segment",
        "6",
        "--seed",
        "3",
        "--out",
        str(out),
        "--workers",
        "2",
        "--no-progress",
    ]
    return subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True
    )


def test_resume_after_sigkill_recomputes_nothing_and_matches(tmp_path: Path) -> None:
    runs = 24
    study = tmp_path / "killed"
    proc = _spawn_study(study, runs)
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline:
            if (
                len(list((study / "runs").rglob("*.parquet"))) >= 6
                if (study / "runs").exists()
                else False
            ):
                break
            if proc.poll() is not None:
                pytest.fail(f"study ended before the kill: {proc.stderr.read().decode()}")  # type: ignore[union-attr]
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGKILL)  # the driver and its pool workers, at once
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    before = _files(study)
    assert 6 <= len(before) < 2 * runs, "the kill must land mid-study"
    # a temporary file as a kill during a write would leave it
    stray = study / "runs" / "oracle" / ".run_0023.parquet.99999.tmp"
    stray.write_bytes(b"partial")

    computed: list[tuple[str, int]] = []
    res = run_study(
        _settings(runs=runs),
        study,
        workers=1,
        progress=False,
        on_run=lambda c, r, p: computed.append((c, r)),
    )
    assert res.resumed and res.skipped == len(before)
    assert len(computed) == 2 * runs - len(before)  # the recompute counter
    after = _files(study)
    for name, stamp in before.items():  # finished files untouched (same inode, same mtime)
        assert after[name] == stamp
    finished = {(Path(n).parent.name, int(Path(n).stem.split("_")[1])) for n in before}
    assert not finished & set(computed)
    assert not stray.exists()

    # identical numbers to an uninterrupted study
    ref = tmp_path / "reference"
    run_study(_settings(runs=runs), ref, workers=1, progress=False)
    _assert_same_runs(study, ref)

    # a second restart of a complete study computes nothing
    again = run_study(_settings(runs=runs), study, workers=2, progress=False)
    assert again.skipped == 2 * runs
    assert again.computed == [] and _files(study) == after


def test_other_settings_into_the_same_directory_is_refused(tmp_path: Path) -> None:
    run_study(_settings(runs=2, cycles=12), tmp_path, workers=1, progress=False)
    with pytest.raises(StudyMismatchError, match=r"runs: 2 in the directory, 3 now"):
        run_study(_settings(runs=3, cycles=12), tmp_path, workers=1, progress=False)
    with pytest.raises(StudyMismatchError, match="seed"):
        run_study(_settings(runs=2, cycles=12, seed=9), tmp_path, workers=1, progress=False)
    with pytest.raises(StudyMismatchError, match="controllers"):
        run_study(_settings(runs=2, cycles=12, controllers=("oracle",)), tmp_path, progress=False)


def test_non_study_directory_and_foreign_run_files_are_refused(tmp_path: Path) -> None:
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match="not empty"):
        run_study(_settings(runs=1, cycles=6), tmp_path / "other", progress=False)
    study = tmp_path / "s"
    study.mkdir()
    (study / ".manifest.json.4242.tmp").write_text("{")  # killed while writing the manifest
    run_study(_settings(runs=2, cycles=6), study, progress=False)
    assert not (study / ".manifest.json.4242.tmp").exists()
    # a corrupt file in place of a finished run: named in the error, not silently replaced
    run_path(study, "oracle", 1).write_bytes(b"not parquet")
    with pytest.raises(ValueError, match="run_0001.parquet is not a readable run file"):
        run_study(_settings(runs=2, cycles=6), study, progress=False)


def test_a_failing_solve_is_recorded_and_the_previous_input_applied() -> None:
    from gemsmpc.experiments.closed_loop import simulate_run

    class Flaky:
        def __init__(self) -> None:
            self.k = 0

        def reset(self) -> None:
            self.k = 0

        def solve(self, x, reference):  # type: ignore[no-untyped-def]
            self.k += 1
            if self.k == 2:
                raise ArithmeticError("boom")
            from gemsmpc.controllers.baselines import BaselineSolution

            return BaselineSolution(
                u0=np.array([200.0, 0.7, 0.1]) if self.k != 3 else np.array([np.nan, 0, 0]),
                status="ok",
                success=True,
                iterations=1,
                wall_time=0.0,
                slacks=np.array([0.0, 0.5]),
            )

    plant = VirtualEnginePlant()
    st = _settings(runs=1, cycles=4, controllers=("oracle",))
    safe = load_system("virtual-engine").safe_input
    cols = simulate_run(Flaky(), plant, st, 0, np.array([7.0, 2.8, 2.0]), safe, "x")
    assert cols["success"].tolist() == [True, False, False, True]
    assert cols["fallback"].tolist() == [False, True, True, False]
    assert cols["status"][1].startswith("exception: ArithmeticError: boom")
    np.testing.assert_array_equal(cols["nvo"], [200.0, 200.0, 200.0, 200.0])
    # the mis-shaped solution still reported its slacks; the exception reported none
    assert cols["slack_active"].tolist() == [True, False, True, True]
    assert cols["slack_max"][0] == 0.5
