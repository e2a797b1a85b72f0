"""The do-mpc multistage controller (issue 15): its model is f̂ plus the scenario residual,
its scenarios are our uncertainty model's values at the state with the quadrature weights,
it runs closed loop through the study machinery, and without do-mpc it says which extra to
install."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from gemsmpc.controllers.multistage import (
    MultistageConfig,
    MultistageController,
    scenario_points,
    split_options,
)
from gemsmpc.controllers.table import check_config
from gemsmpc.errors import MissingExtraError
from tinymodels import tiny_models


@pytest.fixture(scope="module")
def models():
    return tiny_models()


@pytest.fixture(scope="module")
def ctrl(models):
    return MultistageController(models, multistage=MultistageConfig(
        scenarios="gauss-hermite", after_robust="mean"))


STATE = np.array([8.0, 3.1, 3.5])  # physical (CA50 °CA, IMEP bar, DPmax bar/°CA)


def test_model_prediction_equals_fhat_plus_scenario_residual(ctrl) -> None:
    """x_{k+1} of the do-mpc model = f̂ (the Rust network of the same weights) + [r_j; 0],
    to 1e-10, for every scenario at stage 0, and with the quadrature mean residual after the
    robust horizon (`after_robust="mean"`)."""
    x_n = ctrl.norm.x_to_n(STATE)
    trim = ctrl.trim(7.0, 2.8)
    r = ctrl.set_scenarios(x_n, trim)
    rng = np.random.default_rng(3)
    fhat = ctrl.networks.fhat  # the Rust network
    r_mean = ctrl.w_weights @ r
    for j in range(ctrl.n_scenarios):
        u_n = trim.u_trim + 0.3 * rng.standard_normal(3)
        want = np.asarray(fhat.forward(np.concatenate([x_n, u_n])[None]))[0]
        got0 = ctrl.predict(x_n, u_n, j, stage=0)
        np.testing.assert_allclose(got0, want + np.r_[r[j], 0.0], rtol=0, atol=1e-10)
        got1 = ctrl.predict(x_n, u_n, j, stage=1)
        np.testing.assert_allclose(got1, want + np.r_[r_mean, 0.0], rtol=0, atol=1e-10)


def test_hold_keeps_the_branch_residual(models) -> None:
    c = MultistageController(models, multistage=MultistageConfig(
        scenarios="axes", after_robust="hold"))
    x_n = c.norm.x_to_n(STATE)
    trim = c.trim(7.0, 2.8)
    r = c.set_scenarios(x_n, trim)
    u_n = trim.u_trim
    want = np.asarray(c.networks.fhat.forward(np.concatenate([x_n, u_n])[None]))[0]
    for j in range(c.n_scenarios):
        for stage in range(c.horizon):
            np.testing.assert_allclose(c.predict(x_n, u_n, j, stage), want + np.r_[r[j], 0.0],
                                       rtol=0, atol=1e-10)


def test_scenarios_are_the_uncertainty_model_at_the_state(ctrl, models) -> None:
    """The residual scenarios are g(w_j, x) of the uncertainty model at the given state
    (physical units through its own decode), w_j the Gauss–Hermite nodes, and the weights
    are the quadrature weights (≥ 0, sum 1); the solve hands exactly these to do-mpc."""
    r_n, wts = ctrl.scenarios(STATE)
    w_pts, w_ref = scenario_points("gauss-hermite", models.uncertainty.latent_dim)
    phys = ctrl.norm.residual_from_n(r_n)
    np.testing.assert_allclose(phys, models.uncertainty.decode(w_pts, STATE), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(wts, w_ref)
    assert np.all(wts >= 0) and abs(wts.sum() - 1.0) < 1e-14
    assert r_n.shape == (9, 2) and np.ptp(r_n, axis=0).min() > 0  # distinct scenarios
    sol = ctrl.solve(STATE, 2.8)
    assert sol.success
    for j in range(ctrl.n_scenarios):
        p = ctrl.mpc.opt_p_num["_p", j]
        np.testing.assert_allclose(np.asarray(p).ravel(), np.r_[r_n[j], wts[j]], atol=1e-15)


@pytest.mark.parametrize("kind", ["nominal", "axes", "gauss-hermite"])
def test_quadrature_rules(kind: str) -> None:
    pts, wts = scenario_points(kind, 2)
    assert np.all(wts >= 0) and abs(wts.sum() - 1.0) < 1e-14
    assert pts.shape == (wts.size, 2)
    if kind == "nominal":
        assert wts.size == 1 and not pts.any()
        return
    assert wts.size == {"axes": 5, "gauss-hermite": 9}[kind]
    np.testing.assert_allclose(wts @ pts, 0.0, atol=1e-15)
    np.testing.assert_allclose(np.einsum("s,si,sj->ij", wts, pts, pts), np.eye(2), atol=1e-14)
    np.testing.assert_allclose(wts @ pts**4, [3.0, 3.0], atol=1e-13)  # E w⁴ of N(0, 1)


def test_solution_fields_and_warm_start(ctrl) -> None:
    ctrl.reset()
    cold = ctrl.solve(STATE, 2.8)
    warm = ctrl.solve(STATE, 2.8)
    assert cold.success and warm.success and not cold.warm and warm.warm
    assert warm.iterations <= cold.iterations
    np.testing.assert_allclose(warm.u0, cold.u0, rtol=1e-5)
    assert cold.u_plan.shape == (4, 3) and cold.x_mean.shape == (5, 3)
    np.testing.assert_allclose(cold.x_mean[0], STATE, atol=1e-9)
    # step 0 is the measured state in every scenario: its spread is zero up to the rounding of
    # the weighted mean (Σ w_s x_0 with Σ w_s = 1 to an ulp), whose square is O(1e-32); seen
    # 4.8e-32 with OpenBLAS's Prescott kernels, exactly 0 with Haswell's
    assert cold.x_cov.shape == (5, 3, 3) and np.abs(cold.x_cov[0]).max() <= 1e-26
    assert np.all(np.diagonal(cold.x_cov[1], axis1=0, axis2=1)[:2] > 0)  # the scenarios spread
    lo, hi = ctrl.u_lo, ctrl.u_hi
    assert np.all(cold.u0 >= lo) and np.all(cold.u0 <= hi)


def test_cold_solve_forgets_earlier_solves(ctrl) -> None:
    """A reused controller gives the answer of a fresh one after `reset()` (the study
    reuses one controller per worker for many runs)."""
    ctrl.reset()
    first = ctrl.solve(STATE, 2.8)
    ctrl.solve(STATE + [3.0, -0.4, 1.0], 3.2)
    ctrl.solve(STATE + [-2.0, 0.5, -1.0], 2.2)
    ctrl.reset()
    again = ctrl.solve(STATE, 2.8)
    np.testing.assert_array_equal(again.u0, first.u0)
    assert again.iterations == first.iterations


def test_options_are_checked() -> None:
    base, ms = split_options({"horizon": 3, "scenarios": "axes", "after_robust": "hold"})
    assert base.horizon == 3 and ms.scenarios == "axes" and ms.after_robust == "hold"
    with pytest.raises(ValueError, match="scenarios: 'nominal', 'axes' or 'gauss-hermite'"):
        check_config({"multistage": {"scenarios": "sobol"}}, ["multistage"])
    with pytest.raises(ValueError, match="n_robust: only 1 is supported"):
        MultistageConfig(n_robust=2)
    with pytest.raises(ValueError, match="multistage fields: after_robust, cse, n_robust"):
        split_options({"scenario": "axes"})
    with pytest.raises(ValueError, match="centre weight"):
        scenario_points("axes", 4)


def test_missing_extra_names_it(models, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "do_mpc", None)  # `import do_mpc` raises ImportError
    with pytest.raises(ImportError, match=r"pip install 'gemsmpc\[multistage\]'") as exc:
        MultistageController(models)
    assert isinstance(exc.value, MissingExtraError)


def test_missing_extra_cli_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from gemsmpc.cli import main
    from gemsmpc.models import save_models

    save_models(tiny_models(), tmp_path / "models")
    models_dir = tmp_path / "models"
    monkeypatch.setitem(sys.modules, "do_mpc", None)
    out = tmp_path / "study"
    rc = main(["study", "--models", str(models_dir), "--controllers", "multistage",
               "--runs", "1", "--cycles", "2", "--workers", "1", "--out", str(out),
               "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and "gemsmpc[multistage]" in err[0], err
    assert not out.exists()


def test_closed_loop_smoke_through_the_study(models, tmp_path: Path) -> None:
    """A few cycles of a study with the multistage controller beside NMPC (in-process)."""
    from gemsmpc.experiments import StudySettings, load_study, run_study
    from gemsmpc.models import save_models

    save_models(models, tmp_path / "models")
    models_dir = tmp_path / "models"
    settings = StudySettings(controllers=("nmpc", "multistage"), runs=1, cycles=4, seed=0,
                             controller_config={"multistage": {"scenarios": "axes"}})
    run_study(settings, tmp_path / "study", models_dir=models_dir, workers=1, progress=False)
    df = load_study(tmp_path / "study")
    ms = df[df.controller == "multistage"]
    assert len(ms) == 4 and ms.success.all() and not ms.fallback.any()
    assert np.isfinite(ms[["ca50", "imep", "dpmax", "nvo", "tf", "tw"]].to_numpy()).all()
    assert (ms.solve_time_s > 0).all() and (ms.iterations > 0).all()
    # the report carries it in its tables, labelled as do-mpc's method
    from gemsmpc.report.document import build_report

    md = build_report(tmp_path / "study", tmp_path / "report", n_boot=200).read_text()
    for table in ("CA50 variance and constraint violations", "Mean tracking", "Solve times"):
        section = md.split(table, 1)[1].split("\n#", 1)[0]
        assert "do-mpc multi-stage NMPC" in section, table
    assert "Not methods of the paper: **do-mpc multi-stage NMPC**" in md
