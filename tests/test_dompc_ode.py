"""The do-mpc peers on the plant's ODE model (issue 22, item 3): `dompc-ms-ode` and
`dompc-nominal-ode` are do-mpc's example set up from the plant's `ode()`, they follow the
study's reference, start every run as the example starts, are refused for a plant without
`ode()`, and run in `gemsmpc study` without models (tests/plants/reactor.toml: the CSTR's
physics; and the shipped `cstr` system)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from gemsmpc.cli import main
from gemsmpc.controllers.dompc_ode import DompcOdeController, check_options
from gemsmpc.controllers.table import TABLE, build_controller, check_config
from gemsmpc.experiments.ablation import check_plant_rows
from gemsmpc.plant import cstr, cstr_mpc
from gemsmpc.plant.ode import OdeModel, PublishedMpc, UncertainParameter, check_ode
from gemsmpc.system import load_system

pytest.importorskip("do_mpc")

PLANTS = Path(__file__).resolve().parent / "plants"
REACTOR = PLANTS / "reactor.toml"
X0 = np.array([0.8, 0.5, 134.14, 130.0])


@pytest.fixture(scope="module")
def system():
    return load_system(REACTOR)


@pytest.fixture(scope="module")
def plant(system):
    return system.make_plant()


@pytest.fixture(scope="module")
def ms(system, plant):
    return DompcOdeController(system, plant, robust=True)


@pytest.fixture(scope="module")
def nominal(system, plant):
    return DompcOdeController(system, plant, robust=False)


def user_setup(robust: bool):
    """do-mpc's CSTR example as a user writes it against do-mpc's API (the settings of
    examples/CSTR/template_mpc.py, written out independently of `cstr_mpc.PUBLISHED`), on the
    package's one rhs."""
    import casadi as ca
    import do_mpc

    model = do_mpc.model.Model("continuous", "SX")
    names = ("C_a", "C_b", "T_R", "T_K")
    xs = [model.set_variable("_x", n, shape=(1, 1)) for n in names]
    f = model.set_variable("_u", "F")
    q = model.set_variable("_u", "Q_dot")
    alpha = model.set_variable("_p", "alpha")
    beta = model.set_variable("_p", "beta")
    dx = cstr.rhs(ca.vertcat(*xs), ca.vertcat(f, q), alpha, beta, xp=ca)
    for i, n in enumerate(names):
        model.set_rhs(n, dx[i])
    model.setup()
    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon = 20
    mpc.settings.n_robust = 1 if robust else 0
    mpc.settings.open_loop = 0
    mpc.settings.t_step = 0.005
    mpc.settings.state_discretization = "collocation"
    mpc.settings.collocation_type = "radau"
    mpc.settings.collocation_deg = 2
    mpc.settings.collocation_ni = 1
    mpc.settings.supress_ipopt_output()
    mpc.scaling["_x", "T_R"] = 100
    mpc.scaling["_x", "T_K"] = 100
    mpc.scaling["_u", "Q_dot"] = 2000
    mpc.scaling["_u", "F"] = 100
    cost = (model.x["C_b"] - 0.6) ** 2
    mpc.set_objective(mterm=cost, lterm=cost)
    mpc.set_rterm(F=0.1, Q_dot=1e-3)
    for n, lo in zip(names, (0.1, 0.1, 50, 50), strict=True):
        mpc.bounds["lower", "_x", n] = lo
    mpc.bounds["upper", "_x", "C_a"] = 2
    mpc.bounds["upper", "_x", "C_b"] = 2
    mpc.bounds["upper", "_x", "T_K"] = 140
    mpc.bounds["lower", "_u", "F"] = 5
    mpc.bounds["lower", "_u", "Q_dot"] = -8500
    mpc.bounds["upper", "_u", "F"] = 100
    mpc.bounds["upper", "_u", "Q_dot"] = 0.0
    mpc.set_nl_cons("T_R", model.x["T_R"], ub=140, soft_constraint=True, penalty_term_cons=1e2)
    if robust:
        mpc.set_uncertainty_values(alpha=np.array([1.0, 1.05, 0.95]),
                                   beta=np.array([1.0, 1.1, 0.9]))
    else:
        mpc.set_uncertainty_values(alpha=np.array([1.0]), beta=np.array([1.0]))
    mpc.setup()
    mpc.x0 = X0.reshape(-1, 1)
    mpc.set_initial_guess()
    return mpc


def closed_loop(step, n: int) -> np.ndarray:
    """Inputs of n steps from X0 on the plant at alpha = beta = 1 without noise."""
    x, us = X0.copy(), []
    for _ in range(n):
        u = np.asarray(step(x), dtype=np.float64).ravel()
        us.append(u)
        x = cstr.integrate(x, u)
    return np.array(us)


@pytest.mark.parametrize("robust", [True, False], ids=["multi-stage", "nominal"])
def test_rows_are_the_example_as_a_user_writes_it(request, robust: bool) -> None:
    """The rows' inputs over 4 closed-loop steps equal those of the example written against
    do-mpc's API (same plant, same start) to 1e-7 relative: the names, bounds, soft bound,
    scaling, objective, move penalty, scenarios and start are do-mpc's example.
    (benches/dompc_cstr_example.py compares with do-mpc's own example files: 6e-9 over 10
    steps, docs/controllers.md.)"""
    ctrl = request.getfixturevalue("ms" if robust else "nominal")
    ctrl.reset()
    mine = closed_loop(lambda x: ctrl.solve(x, [0.6]).u0, 4)
    mpc = user_setup(robust)
    theirs = closed_loop(lambda x: mpc.make_step(x.reshape(-1, 1)), 4)
    np.testing.assert_allclose(mine, theirs, rtol=1e-7, atol=1e-9)
    assert ctrl.n_scenarios == (9 if robust else 1)
    assert ctrl.mpc.n_combinations == (9 if robust else 1)


def test_nominal_differs_from_multi_stage(ms, nominal) -> None:
    ms.reset()
    nominal.reset()
    a, b = ms.solve(X0, [0.6]), nominal.solve(X0, [0.6])
    assert a.success and b.success
    assert abs(a.u0[1] - b.u0[1]) > 10.0  # kW: the robust plan cools much harder


def test_reset_starts_the_run_as_a_fresh_controller(system, plant, nominal) -> None:
    """A reused controller gives the inputs of a fresh one after reset() (do-mpc's warm start
    and its previous input u0 are forgotten), and the decision's fields are filled."""
    nominal.reset()
    first = closed_loop(lambda x: nominal.solve(x, [0.6]).u0, 3)
    nominal.solve(X0 + 0.01, [0.7])
    nominal.reset()
    again = closed_loop(lambda x: nominal.solve(x, [0.6]).u0, 3)
    np.testing.assert_array_equal(first, again)
    fresh = DompcOdeController(system, plant, robust=False)
    np.testing.assert_array_equal(closed_loop(lambda x: fresh.solve(x, [0.6]).u0, 3), first)
    sol = fresh.solve(X0, [0.6])
    assert sol.success and sol.fallback is None and sol.iterations > 0
    assert sol.status == "Solve_Succeeded" and 0 < sol.solver_time <= sol.wall_time
    assert sol.slacks.shape == (1,) and sol.slacks[0] < 1e-6 and not sol.slack_active


def test_the_reference_is_the_studys(nominal) -> None:
    """The tracked state's target is the reference given to solve (do-mpc's tvp), every
    stage: a new reference changes the input and is what the NLP's parameter holds."""
    nominal.reset()
    u6 = nominal.solve(X0, [0.6]).u0
    nominal.reset()
    u8 = nominal.solve(X0, [0.8]).u0
    tvp = np.asarray(nominal.mpc.opt_p_num["_tvp"], dtype=np.float64).ravel()
    np.testing.assert_array_equal(tvp, np.full(21, 0.8))
    assert np.max(np.abs(u8 - u6) / np.array([95.0, 8500.0])) > 1e-3


def test_soft_bound_slack_is_reported(system, plant) -> None:
    """Started above the soft T_R limit, the slack is positive (per box width) and active."""
    c = DompcOdeController(system, plant, robust=False, n_horizon=5)
    sol = c.solve(np.array([0.8, 0.5, 141.0, 130.0]), [0.6])
    assert sol.slacks[0] >= 1.0 / 90.0 - 1e-6 and sol.slack_active


def test_a_plant_without_ode_is_refused_with_one_line(system) -> None:
    bare = sys.modules[type(system.make_plant()).__module__].NoOde()
    with pytest.raises(ValueError, match=r"need\(s\) the plant's ode\(\)") as e:
        check_plant_rows(system, bare, ["oracle", "dompc-ms-ode", "dompc-nominal-ode"])
    assert "dompc-ms-ode, dompc-nominal-ode" in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(ValueError, match="ode()"):
        build_controller("dompc-nominal-ode", bare, None, system=system)
    check_plant_rows(system, system.make_plant(), ["dompc-ms-ode"])  # has ode(): fine


def test_the_engine_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["study", "--controllers", "dompc-nominal-ode", "--runs", "1", "--cycles", "2",
               "--out", str(tmp_path / "s"), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc != 0 and "ode()" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "s").exists()


def test_options_are_checked(system) -> None:
    check_options({"n_horizon": 10, "n_robust": 2, "ipopt": {"max_iter": 50}}, True)
    with pytest.raises(ValueError, match="unknown option"):
        check_options({"n_robust": 1}, False)
    with pytest.raises(ValueError, match="n_horizon"):
        check_options({"n_horizon": 0}, True)
    with pytest.raises(ValueError, match="exceed"):
        check_options({"n_horizon": 2, "n_robust": 3}, True)
    with pytest.raises(ValueError, match="dompc-ms-ode.*unknown option"):
        check_config({"dompc-ms-ode": {"horizon": 5}}, ["dompc-ms-ode"], system)
    with pytest.raises(ValueError, match="model controllers"):
        check_config({"*": {"horizon": 5}}, ["dompc-ms-ode"], system)
    e = TABLE["dompc-ms-ode"]
    assert e.needs_ode and not e.needs_models and not e.paper and not e.ablation


def test_ode_descriptions_are_checked(system) -> None:
    ode = cstr_mpc.ode_model()
    assert check_ode(ode, system) is ode
    assert ode.n_scenarios == 9 and ode.nominal == (1.0, 1.0)
    pub = PublishedMpc(n_horizon=5, n_robust=1, lterm={"tr": 1.0}, mterm={}, rterm={})
    bad = OdeModel(cstr.rhs, 0.005, ode.parameters, pub)
    with pytest.raises(ValueError, match="lterm names tr, not among the tracked states"):
        check_ode(bad, system)
    with pytest.raises(ValueError, match="rhs returns 2 values"):
        check_ode(OdeModel(lambda x, u, *p, xp=np: np.zeros(2), 0.005), system)
    with pytest.raises(ValueError, match="first scenario value"):
        UncertainParameter("a", 1.0, (1.1, 1.0))


def _study(argv: list[str], out: Path) -> tuple[dict, list]:
    assert main([*argv, "--out", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    tables = [pq.read_table(p).to_pandas() for p in sorted((out / "runs").rglob("*.parquet"))]
    return summary, tables


def _check_study(summary: dict, tables: list, runs: int, cycles: int) -> None:
    import pandas as pd

    df = pd.concat(tables)
    assert set(df["controller"]) == {"dompc-ms-ode", "dompc-nominal-ode"}
    assert len(df) == 2 * runs * cycles
    assert df["success"].all() and not df["fallback"].any()
    assert (df["solve_time_s"] > 0).all() and np.isfinite(df["solver_time_s"]).all()
    assert (df["solver_time_s"] <= df["solve_time_s"]).all()
    # the same noise for both rows
    for r in range(runs):
        a = df[(df.controller == "dompc-ms-ode") & (df.run == r)][["w1", "w2"]].to_numpy()
        b = df[(df.controller == "dompc-nominal-ode") & (df.run == r)][["w1", "w2"]].to_numpy()
        np.testing.assert_array_equal(a, b)
    for name in ("dompc-ms-ode", "dompc-nominal-ode"):
        vals = summary["controllers"][name] if "controllers" in summary else summary[name]
        flat = [v for v in _numbers(vals)]
        assert flat and all(np.isfinite(flat))


def _numbers(d):
    if isinstance(d, dict):
        for v in d.values():
            yield from _numbers(v)
    elif isinstance(d, list):
        for v in d:
            yield from _numbers(v)
    elif isinstance(d, int | float) and not isinstance(d, bool):
        yield float(d)


def test_study_of_the_test_reactor_without_models(tmp_path: Path) -> None:
    summary, tables = _study(["study", "--system", str(REACTOR), "--controllers",
                              "dompc-ms-ode,dompc-nominal-ode", "--runs", "2", "--cycles", "3"],
                             tmp_path / "s")
    _check_study(summary, tables, 2, 3)


def test_study_of_the_shipped_cstr_without_models(tmp_path: Path) -> None:
    """The issue's command: `gemsmpc study --system cstr --controllers
    dompc-ms-ode,dompc-nominal-ode` without --models (here 2 runs x 4 cycles)."""
    summary, tables = _study(["study", "--system", "cstr", "--controllers",
                              "dompc-ms-ode,dompc-nominal-ode", "--runs", "2", "--cycles", "4"],
                             tmp_path / "s")
    _check_study(summary, tables, 2, 4)
