"""Runs copied from another study with the same closed loop (`gemsmpc.experiments.reuse`):
the ablation of `gemsmpc paper` takes NMPC, PC- and GEM-SMPC from the main study. A copied
run equals the run computed in place, column by column (timing aside), with the plan check's
columns as the target study records them."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from gemsmpc.experiments.closed_loop import TIMING_COLUMNS
from gemsmpc.experiments.protocol import StudySettings
from gemsmpc.experiments.reuse import PLAN_COLUMNS, loop_key
from gemsmpc.experiments.runner import run_study
from gemsmpc.experiments.storage import run_path
from gemsmpc.models import save_models
from tinymodels import tiny_models

CYCLES = 6


def _settings(controllers, runs, draws=500, every=2, **kw):
    return StudySettings(tuple(controllers), runs=runs, cycles=CYCLES, segment=2,
                         plan_check_draws=draws, plan_check_every=every, **kw)


@pytest.fixture(scope="module")
def main_study(tmp_path_factory):
    d = tmp_path_factory.mktemp("reuse")
    save_models(tiny_models(), d / "models")
    res = run_study(_settings(("nmpc", "pc"), 3), d / "main", models_dir=d / "models",
                    progress=False)
    assert len(res.computed) == 6
    return d


def _table(study, c, r):
    return pq.read_table(run_path(study, c, r))


def test_an_ablation_copies_the_shared_runs_and_they_equal_computed_ones(main_study):
    d = main_study
    target = _settings(("nmpc", "pc", "gaussian"), 2, draws=0, every=1)
    res = run_study(target, d / "abl", models_dir=d / "models", progress=False,
                    reuse_from=d / "main")
    assert sorted(res.reused) == [("nmpc", 0), ("nmpc", 1), ("pc", 0), ("pc", 1)]
    assert sorted(res.computed) == [("gaussian", 0), ("gaussian", 1)]
    # the same study computed in place
    fresh = run_study(target, d / "fresh", models_dir=d / "models", progress=False)
    assert len(fresh.computed) == 6 and not fresh.reused
    for c in ("nmpc", "pc"):
        for r in (0, 1):
            got, want = _table(d / "abl", c, r), _table(d / "fresh", c, r)
            assert got.schema.equals(want.schema, check_metadata=False)
            for col in want.column_names:
                if col in TIMING_COLUMNS:
                    continue
                a, b = got.column(col).to_numpy(zero_copy_only=False), want.column(
                    col).to_numpy(zero_copy_only=False)
                if col in PLAN_COLUMNS:
                    assert np.isnan(a.astype(float)).all() and np.isnan(b.astype(float)).all()
                else:
                    np.testing.assert_array_equal(a, b, err_msg=f"{c} run {r}: {col}")
            meta = json.loads(got.schema.metadata[b"gemsmpc.study"])
            assert meta["reused_from"]["study"] == str((d / "main").resolve())
            # the source's timings: the same solves
            np.testing.assert_array_equal(
                got.column("solve_time_s").to_numpy(),
                _table(d / "main", c, r).column("solve_time_s").to_numpy())


def test_the_same_plan_check_keeps_the_source_columns_and_another_one_is_not_reused(
        main_study):
    d = main_study
    same = run_study(_settings(("pc",), 2), d / "same", models_dir=d / "models",
                     progress=False, reuse_from=d / "main")
    assert sorted(same.reused) == [("pc", 0), ("pc", 1)] and not same.computed
    for col in PLAN_COLUMNS:
        np.testing.assert_array_equal(_table(d / "same", "pc", 1).column(col).to_numpy(),
                                      _table(d / "main", "pc", 1).column(col).to_numpy())
    other = run_study(_settings(("pc",), 1, every=3), d / "other", models_dir=d / "models",
                      progress=False, reuse_from=d / "main")
    assert other.computed == [("pc", 0)] and not other.reused


def test_other_loop_settings_or_options_are_not_reused(main_study, tmp_path):
    d = main_study
    seeded = run_study(_settings(("nmpc",), 1, seed=1), tmp_path / "a",
                       models_dir=d / "models", progress=False, reuse_from=d / "main")
    assert seeded.computed == [("nmpc", 0)] and not seeded.reused
    opts = {"nmpc": {"horizon": 3}}
    tuned = run_study(_settings(("nmpc",), 1, controller_config=opts), tmp_path / "b",
                      models_dir=d / "models", progress=False, reuse_from=d / "main")
    assert tuned.computed == [("nmpc", 0)] and not tuned.reused
    # a missing source is no source
    alone = run_study(_settings(("nmpc",), 1), tmp_path / "c", models_dir=d / "models",
                      progress=False, reuse_from=tmp_path / "nowhere")
    assert alone.computed == [("nmpc", 0)]
    a, b = _settings(("nmpc", "pc"), 3), _settings(("nmpc",), 9, draws=0)
    assert loop_key(a, "nmpc") == loop_key(b, "nmpc")
    assert loop_key(a, "nmpc") != loop_key(_settings(("nmpc",), 3, seed=2), "nmpc")
