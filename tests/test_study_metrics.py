"""Metric definitions on hand-made trajectories, the bootstrap, and summary.json plumbing."""

from __future__ import annotations

import json

import numpy as np
import pytest
from gemsmpc.experiments.closed_loop import COLUMNS
from gemsmpc.experiments.metrics import (
    Trajectories,
    across_run_variance,
    bca_ci,
    bootstrap_counts,
    bootstrap_replicates,
    jackknife_weights,
    percentile_ci,
    pooled_variance,
    rmse_of_mean,
    run_metrics,
    share_ge,
    share_le,
    solve_statistics,
)
from gemsmpc.experiments.protocol import StudySettings
from gemsmpc.experiments.storage import SUMMARY, make_manifest, open_study_dir, write_run
from gemsmpc.experiments.summary import summarize


def test_pooled_variance_by_hand() -> None:
    # values 1,2,3,3,4,5: mean 3, squared deviations 4+1+0+0+1+4 = 10, ddof 1 -> 10/5
    y = np.array([[1.0, 2.0, 3.0], [3.0, 4.0, 5.0]])
    assert pooled_variance(y)[0] == pytest.approx(2.0)
    # weights (2, 0): run 0 twice -> values 1,1,2,2,3,3: mean 2, deviations 1+1+0+0+1+1 = 4, /5
    assert pooled_variance(y, [2.0, 0.0])[0] == pytest.approx(0.8)
    # large offset: the centred formula stays exact
    assert pooled_variance(y + 1e8)[0] == pytest.approx(2.0, rel=1e-9)


def test_across_run_variance_by_hand() -> None:
    # every cycle has the pair (a, a + 2): across-run variance 2 at each cycle
    y = np.array([[1.0, 2.0, 3.0], [3.0, 4.0, 5.0]])
    assert across_run_variance(y)[0] == pytest.approx(2.0)
    # the mean movement over cycles does not count here, it does in the pooled variance
    y2 = np.array([[0.0, 10.0], [0.0, 10.0]])
    assert across_run_variance(y2)[0] == pytest.approx(0.0)
    assert pooled_variance(y2)[0] == pytest.approx(100.0 / 3.0)


def test_shares_count_the_bounds_inclusive() -> None:
    y = np.array([[13.0, 12.9, 14.0], [1.0, 2.0, 2.1]])
    assert share_ge(y, 13.0)[0] == pytest.approx(2 / 6)
    assert share_le(y, 2.0)[0] == pytest.approx(2 / 6)
    # run 0 counted three times, run 1 once: (3*2 + 0) / 12 and (0 + 2) / 12
    assert share_ge(y, 13.0, [3.0, 1.0])[0] == pytest.approx(6 / 12)
    assert share_le(y, 2.0, [3.0, 1.0])[0] == pytest.approx(2 / 12)


def test_rmse_is_of_the_run_mean_trajectory() -> None:
    y = np.array([[7.0, 8.0, 5.0], [9.0, 8.0, 5.0]])
    ref = np.array([7.0, 7.0, 7.0])
    # mean trajectory (8, 8, 5): errors 1, 1, -2 -> sqrt(6/3)
    assert rmse_of_mean(y, ref)[0] == pytest.approx(np.sqrt(2.0))
    # not the mean of per-run RMSEs: run errors cancel in the mean first
    y2 = np.array([[6.0, 6.0], [8.0, 8.0]])
    assert rmse_of_mean(y2, np.array([7.0, 7.0]))[0] == pytest.approx(0.0)


def test_run_metrics_and_trajectory_validation() -> None:
    t = Trajectories(
        ca50=np.array([[13.0, 2.0], [7.0, 8.0]]),
        imep=np.array([[3.0, 3.2], [3.0, 3.0]]),
        ref_ca50=np.array([7.0, 7.0]),
        ref_imep=np.array([3.0, 3.0]),
    )
    point, ci, boot = run_metrics(t)
    assert point["share_ca50_ge_13"] == pytest.approx(0.25)
    assert point["share_ca50_le_2"] == pytest.approx(0.25)
    assert point["rmse_ca50"] == pytest.approx(np.sqrt((3.0**2 + 2.0**2) / 2))
    assert point["rmse_imep"] == pytest.approx(np.sqrt((0.0 + 0.1**2) / 2))
    assert ci == {} and boot == {}
    with pytest.raises(ValueError, match="runs, cycles"):
        Trajectories(np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="references"):
        Trajectories(np.zeros((2, 3)), np.zeros((2, 3)), np.zeros(2), np.zeros(3))


def test_bootstrap_counts_are_seeded_multinomial() -> None:
    c = bootstrap_counts(7, 300, seed=5)
    assert c.shape == (300, 7)
    np.testing.assert_array_equal(c.sum(axis=1), 7.0)
    np.testing.assert_array_equal(c, bootstrap_counts(7, 300, seed=5))
    assert not np.array_equal(c, bootstrap_counts(7, 300, seed=6))
    # every run is drawn with probability 1/R: mean count 1
    assert np.mean(c) == pytest.approx(1.0)
    assert abs(np.mean(bootstrap_counts(7, 20000, 1), axis=0) - 1.0).max() < 0.03
    with pytest.raises(ValueError):
        bootstrap_counts(0, 10, 0)


def test_jackknife_weights_drop_one_run() -> None:
    w = jackknife_weights(4)
    np.testing.assert_array_equal(np.diag(w), 0.0)
    np.testing.assert_array_equal(w.sum(axis=1), 3.0)


def test_ci_of_a_constant_is_the_constant() -> None:
    assert bca_ci(0.0, np.zeros(100), np.zeros(10)) == [0.0, 0.0]
    assert percentile_ci(np.full(50, 3.0)) == [3.0, 3.0]


def test_bca_matches_percentile_for_a_symmetric_unbiased_statistic() -> None:
    rng = np.random.default_rng(0)
    boot = rng.standard_normal(20000)
    jack = rng.standard_normal(50) * 0.01
    lo, hi = bca_ci(0.0, boot, jack)
    plo, phi = percentile_ci(boot)
    assert lo == pytest.approx(plo, abs=0.05) and hi == pytest.approx(phi, abs=0.05)
    assert lo == pytest.approx(-1.96, abs=0.06) and hi == pytest.approx(1.96, abs=0.06)


def _coverage(metric: str, truth_fn, r: int, k: int, reps: int) -> float:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(42)
    counts = bootstrap_counts(r, 400, seed=0)
    jw = jackknife_weights(r)
    hits = 0
    mu = 7.0 + 0.5 * np.sin(np.arange(k))
    for _ in range(reps):
        y = mu + 2.0 * rng.standard_normal((r, k))
        t = Trajectories(y, 3.0 + 0.0 * y, np.full(k, 7.0), np.full(k, 3.0))
        point, _, _ = run_metrics(t)
        from gemsmpc.experiments.metrics import RUN_METRICS

        boot = bootstrap_replicates(metric, t, counts)
        lo, hi = bca_ci(point[metric], boot, RUN_METRICS[metric](t, jw))
        hits += lo <= truth_fn(r, k, mu) <= hi
        assert lo <= point[metric] <= hi  # the estimate lies in its own interval
    return hits / reps


def test_bootstrap_ci_coverage_of_the_pooled_variance() -> None:
    # y = mu_k + 2 e: pooled variance -> 4 + var over cycles of mu (ddof 0, large R)
    def truth(r: int, k: int, mu: np.ndarray) -> float:
        n = r * k
        return float((4.0 * (n - 1) + k * r * np.var(mu)) / (n - 1))

    cov = _coverage("ca50_variance", truth, r=30, k=20, reps=150)
    assert 0.88 <= cov <= 1.0


def test_bootstrap_ci_coverage_of_the_rmse() -> None:
    # E[rmse^2] of an R-run mean = rmse(mu)^2 + sigma^2 / R (the noise floor of R runs)
    def truth(r: int, k: int, mu: np.ndarray) -> float:
        return float(np.sqrt(np.mean((mu - 7.0) ** 2) + 4.0 / r))

    cov = _coverage("rmse_ca50", truth, r=30, k=20, reps=150)
    assert cov >= 0.9  # conservative by design when the noise floor is large


def test_solve_statistics_by_hand() -> None:
    t = np.array([[0.01, 0.02, 0.03, 0.04], [0.05, 0.06, 0.07, 0.5]])
    it = np.array([[3, 5, -1, 7], [4, 4, 4, 4]])
    ok = np.array([[True, True, False, True], [True, True, True, False]])
    fb = np.array([[False, False, True, False], [False, False, False, False]])
    slack = np.array([[False, True, False, False], [False, False, False, False]])
    mis = np.zeros((2, 4), dtype=bool)
    mis[1, 1] = True
    s = solve_statistics(t, it, ok, fb, slack, mis)
    assert s["solves"] == 8
    assert s["solve_time_s"]["mean"] == pytest.approx(0.78 / 8)
    assert s["solve_time_s"]["median"] == pytest.approx(0.045)
    assert s["solve_time_s"]["max"] == pytest.approx(0.5)
    assert s["solve_time_s"]["p95"] == pytest.approx(np.percentile(t, 95))
    assert s["solve_time_s"]["share_within_cycle"] == pytest.approx(7 / 8)
    assert s["iterations"]["mean"] == pytest.approx(31 / 7)  # -1 = not reported, left out
    assert s["iterations"]["median"] == pytest.approx(4.0)
    assert (s["failures"], s["fallbacks"], s["misfires"]) == (2, 1, 1)
    assert s["slack_active_share"] == pytest.approx(1 / 8)


def _hand_run(settings: StudySettings, name: str, run: int, ca50: np.ndarray) -> dict:
    k = settings.cycles
    ref = settings.reference()
    cols = {c: np.zeros(k, dtype=object if t == "str" else t) for c, t in COLUMNS.items()}
    cols["controller"][:] = name
    cols["status"][:] = "ok"
    cols["run"][:] = run
    cols["cycle"][:] = np.arange(k)
    cols["ca50"][:] = ca50
    cols["imep"][:] = ref[:, 1] + 0.1 * (run + 1)
    cols["ref_ca50"][:], cols["ref_imep"][:] = ref[:, 0], ref[:, 1]
    cols["success"][:] = True
    cols["solve_time_s"][:] = 0.001 * (run + 1)
    return cols


def test_summary_of_hand_made_runs(tmp_path) -> None:  # type: ignore[no-untyped-def]
    st = StudySettings(controllers=("oracle", "openloop"), runs=2, cycles=3)
    open_study_dir(tmp_path, make_manifest(st, "hand-made", np.zeros(3), np.zeros(3), None))
    # oracle: CA50 runs (1,2,3), (3,4,5); openloop: (7,7,7), (7,7,13)
    write_run(tmp_path, st, "oracle", 0, _hand_run(st, "oracle", 0, np.array([1.0, 2.0, 3.0])))
    write_run(tmp_path, st, "oracle", 1, _hand_run(st, "oracle", 1, np.array([3.0, 4.0, 5.0])))
    write_run(tmp_path, st, "openloop", 0, _hand_run(st, "openloop", 0, np.full(3, 7.0)))
    write_run(tmp_path, st, "openloop", 1, _hand_run(st, "openloop", 1, np.array([7.0, 7, 13])))
    s = summarize(tmp_path, n_boot=200)
    assert json.loads((tmp_path / SUMMARY).read_text())["controllers"].keys() == {
        "oracle",
        "openloop",
    }
    o, p = s["controllers"]["oracle"], s["controllers"]["openloop"]
    assert o["ca50_variance"] == pytest.approx(2.0)
    assert o["share_ca50_le_2"] == pytest.approx(2 / 6)
    # mean trajectory (2, 3, 4) against 7: errors 5, 4, 3
    assert o["rmse_ca50"] == pytest.approx(np.sqrt((25 + 16 + 9) / 3))
    # IMEP: run means ref + 0.15 everywhere
    assert o["rmse_imep"] == pytest.approx(0.15)
    assert p["share_ca50_ge_13"] == pytest.approx(1 / 6)
    assert p["rmse_ca50"] == pytest.approx(np.sqrt(9 / 3))
    assert o["solve_time_s"]["mean"] == pytest.approx(0.0015)
    # paired differences against the first controller listed (no gem in this study)
    assert s["study"]["paired_reference"] == "oracle"
    d = p["paired_difference_vs_oracle"]
    assert d["rmse_ca50"]["mean"] == pytest.approx(p["rmse_ca50"] - o["rmse_ca50"])
    assert d["runs"] == 2
    assert s["study"]["complete"] is True
