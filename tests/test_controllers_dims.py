"""The controller layer at other dimensions: the tank (tests/plants/tank.toml: 2 states, 1
input, the residual on the level, the temperature tracked), and the engine's forms kept."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from gemsmpc._core import Mlp
from gemsmpc.controllers.base import ReferenceParser, check_config_dims, check_state
from gemsmpc.controllers.baselines import (
    OpenLoopController,
    OracleController,
    decade_weights,
    true_trim_input,
)
from gemsmpc.controllers.config import ControllerConfig, CostOptions
from gemsmpc.controllers.gaussian import embedding, propagate_covariance
from gemsmpc.controllers.trim import TrimError, TrimSolver, solve_trim, trim_point
from gemsmpc.nlp import casadi_ref, ocp, pce
from gemsmpc.nlp.ipopt import IpoptConfig
from gemsmpc.system import load_system

TANK = Path(__file__).parent / "plants" / "tank.toml"


@pytest.fixture(scope="module")
def tank():
    return load_system(TANK)


def random_mlp(dims: list[int], acts: list[str], seed: int) -> Mlp:
    rng = np.random.default_rng(seed)
    pairs = zip(dims[:-1], dims[1:], strict=True)
    ws = [rng.standard_normal((o, i)) * 1.5 / np.sqrt(i) for i, o in pairs]
    bs = [0.3 * rng.standard_normal(o) for o in dims[1:]]
    return Mlp(ws, bs, acts)


# --- configuration ----------------------------------------------------------------------------


def test_config_for_the_tank_takes_every_default_from_its_system(tank) -> None:
    c = ControllerConfig.for_system(tank)
    assert (c.n_x, c.n_u, c.horizon) == (2, 1, 5)
    np.testing.assert_array_equal(c.q(), np.diag([1.0, 5.0]))
    np.testing.assert_array_equal(c.r(), [[0.5]])
    np.testing.assert_array_equal(c.q_t(), c.q())
    assert c.x_box().tolist() == [[0.05, 3.0], [280.0, 360.0]]
    assert c.u_box().tolist() == [[0.2, 0.8]]
    assert c.u_nominal == (0.5,)
    # one kappa for every state row: the strictest level (T has 0.9, h the system's 0.95)
    assert (c.eps_x, c.eps_u) == (0.9, 0.95)
    # options by flat name and by group, JSON-style nested changes
    d = c.with_(horizon=3, mmd_kernel="energy", ipopt={"max_iter": 50},
                cost={"slack_penalty": 10.0})
    assert (d.horizon, d.cost.mmd_kernel, d.ipopt.max_iter, d.slack_penalty) == (
        3, "energy", 50, 10.0)
    assert d.n_x == 2 and d.constraints == c.constraints


def test_the_engine_defaults_are_its_system_file() -> None:
    assert ControllerConfig() == ControllerConfig.for_system(None)
    assert ControllerConfig() == ControllerConfig.for_system("virtual-engine")
    assert hash(ControllerConfig()) == hash(ControllerConfig.for_system(None))


def test_config_shapes_must_agree_and_name_the_dimension(tank) -> None:
    c = ControllerConfig.for_system(tank)
    with pytest.raises(ValueError, match=r"Q: expected shape \(2, 2\) = \(n_x, n_x\)"):
        c.with_(Q=(1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match=r"u_nominal: expected 1 finite values"):
        c.with_(u_nominal=(0.5, 0.5))
    with pytest.raises(ValueError, match="unknown configuration field.*cost.bogus"):
        c.with_(cost={"bogus": 1})
    with pytest.raises(ValueError, match=r"system 'tank' has n_x = 2, n_u = 1"):
        check_config_dims(ControllerConfig(), tank)
    with pytest.raises(ValueError, match="Q_T"):
        CostOptions(Q=(1.0, 1.0), R=(1.0,), Q_T=(1.0, -1.0))


def test_solver_table_of_a_system_sets_ipopt_options() -> None:
    ip = IpoptConfig.from_options({"max_iter": 77, "tol": 1e-6, "bound_relax_factor": 0.0})
    assert (ip.max_iter, ip.tol) == (77, 1e-6)
    assert ip.cold()["bound_relax_factor"] == 0.0
    with pytest.raises(ValueError, match="ipopt.max_iter"):
        IpoptConfig.from_options({"max_iter": 0})


# --- states and references ----------------------------------------------------------------------


def test_reference_parser_for_the_tank_and_the_engine(tank) -> None:
    p = ReferenceParser(tank)
    assert p(345.0) == (345.0,) and p([340.0]) == (340.0,)
    with pytest.raises(ValueError, match=r"expected shape \(1,\) = \(n_tracked,\) of system "
                       r"'tank' \(T\)"):
        p([340.0, 1.0])
    with pytest.raises(ValueError, match="finite"):
        p(np.nan)
    eng = ReferenceParser(load_system(None))
    # CA50 is held at 7 in the engine's schedule: one number is the IMEP reference
    assert eng(2.8) == (7.0, 2.8) and eng((6.0, 3.0)) == (6.0, 3.0)
    with pytest.raises(ValueError, match=r"\(n_tracked,\).*or one value of imep"):
        eng((7.0, 2.8, 1.0))
    with pytest.raises(ValueError, match=r"x: expected shape \(2,\) = \(n_x,\) of system "
                       r"'tank', got \(3,\)"):
        check_state(np.zeros(3), tank)


# --- trim ---------------------------------------------------------------------------------------


def _linear(n_x: int, n_u: int, seed: int):
    rng = np.random.default_rng(seed)
    M = 0.3 * rng.normal(size=(n_x, n_x))
    N = rng.normal(size=(n_x, n_u))
    c = 0.1 * rng.normal(size=n_x)
    return M, N, c, (lambda z: M @ z[:n_x] + N @ z[n_x:] + c), (lambda z: np.hstack([M, N]))


@pytest.mark.parametrize(("n_x", "n_u", "tracked"), [(2, 1, (1,)), (2, 1, (0,)),
                                                     (4, 2, (0, 2)), (3, 3, (2,))])
def test_trim_of_any_tracked_subset_is_the_closest_steady_state(n_x, n_u, tracked) -> None:
    M, N, c, f, jac = _linear(n_x, n_u, 3 + n_x)
    rng = np.random.default_rng(9)
    vals = 0.3 * rng.normal(size=len(tracked))
    u_nom = 0.2 * rng.normal(size=n_u)
    lo, hi = -5 * np.ones(n_u), 5 * np.ones(n_u)
    t = trim_point(f, jac, vals, u_nom, lo, hi, tracked=tracked, n_x=n_x)
    np.testing.assert_allclose(f(np.concatenate([t.x_ref, t.u_trim])), t.x_ref, atol=1e-8)
    np.testing.assert_array_equal(t.x_ref[list(tracked)], vals)
    # closed form: (M - I) x + N u + c = 0, x[T] fixed: linear in y = (x_F, u); the point of
    # that affine set closest to u_nom (KKT system)
    free = [k for k in range(n_x) if k not in tracked]
    A = M - np.eye(n_x)
    E = np.hstack([A[:, free], N])
    rhs = -c - A[:, list(tracked)] @ vals
    S = np.hstack([np.zeros((n_u, len(free))), np.eye(n_u)])
    ny = len(free) + n_u
    kkt = np.block([[S.T @ S, E.T], [E, np.zeros((n_x, n_x))]])
    if np.linalg.matrix_rank(kkt) == kkt.shape[0]:
        sol = np.linalg.solve(kkt, np.concatenate([S.T @ u_nom, rhs]))
        np.testing.assert_allclose(t.u_trim, sol[len(free):ny], atol=1e-6)
        np.testing.assert_allclose(t.x_ref[free], sol[:len(free)], atol=1e-6)


def test_engine_trim_form_is_the_generic_trim_bit_for_bit() -> None:
    rng = np.random.default_rng(4)
    A = np.hstack([0.5 * np.eye(3) + 0.05 * rng.normal(size=(3, 3)), 0.4 * rng.normal(size=(3, 3))])
    B = rng.normal(size=(8, 6))
    C = 0.3 * rng.normal(size=(3, 8))

    def f(z):
        return A @ z + C @ np.tanh(B @ z)

    def jac(z):
        return A + C @ ((1 - np.tanh(B @ z) ** 2)[:, None] * B)

    u_nom, lo, hi = np.array([0.1, -0.2, 0.3]), -2 * np.ones(3), 2 * np.ones(3)
    a = solve_trim(f, jac, 0.3, -0.2, u_nom, lo, hi)
    b = trim_point(f, jac, [0.3, -0.2], u_nom, lo, hi, tracked=(0, 1), n_x=3)
    assert a.x_ref.tobytes() == b.x_ref.tobytes() and a.u_trim.tobytes() == b.u_trim.tobytes()


def test_trim_solver_names_the_reference_in_the_systems_units(tank) -> None:
    M, N, c, f, jac = _linear(2, 1, 1)
    ts = TrimSolver(f, jac, lambda x: x, np.zeros(1), -1e-3 * np.ones(1), 1e-3 * np.ones(1),
                    tracked=(1,), n_x=2, names=["T"], units=["K"])
    with pytest.raises(TrimError, match=r"with T = 50 K inside the input box"):
        ts(50.0)
    with pytest.raises(ValueError, match=r"expected 1 values \(T\), got 2"):
        ts(1.0, 2.0)


def test_trim_solver_caches_a_failure() -> None:
    """An unreachable reference raises the same TrimError again without a new search (a
    study holds a reference for many cycles; the search took about a second per cycle)."""
    M, N, c, f, jac = _linear(2, 1, 1)
    calls = []

    def counted(z):
        calls.append(1)
        return f(z)

    ts = TrimSolver(counted, jac, lambda x: x, np.zeros(1), -1e-3 * np.ones(1),
                    1e-3 * np.ones(1), tracked=(1,), n_x=2, names=["T"], units=["K"])
    with pytest.raises(TrimError) as first:
        ts(50.0)
    n = len(calls)
    assert n > 0
    with pytest.raises(TrimError) as again:
        ts(50.0)
    assert str(again.value) == str(first.value) and len(calls) == n
    # a reachable reference (the steady state at u = 0) still solves
    t_ss = np.linalg.solve(np.eye(2) - M, c)[1]
    np.testing.assert_allclose(ts(t_ss).x_ref[1], t_ss)


# --- Gaussian SMPC's covariance -----------------------------------------------------------------


def test_covariance_propagation_with_the_residual_on_any_states() -> None:
    rng = np.random.default_rng(3)
    n_x, res = 4, (1, 3)
    jac = 0.4 * rng.normal(size=(3, n_x, n_x))
    B = 0.2 * rng.normal(size=(2, 2))
    C = 0.3 * rng.normal(size=(2, 3))
    sig = propagate_covariance(jac, B, C, res)
    e = embedding(n_x, res)
    s = np.zeros((n_x, n_x))
    for i in range(3):
        a = jac[i] + e @ B @ e.T
        s = a @ s @ a.T + e @ C @ C.T @ e.T
        np.testing.assert_allclose(sig[i + 1], s, atol=1e-12)
    assert np.all(sig[1][[0, 2]] == 0.0)  # no spread yet on the states without a residual
    with pytest.raises(ValueError, match=r"\(n_r, n_r\), \(n_r, n_w\)"):
        propagate_covariance(jac, np.eye(3), C, res)


# --- the NLPs at the tank's dimensions ----------------------------------------------------------


@pytest.fixture(scope="module")
def tank_nets():
    # f̂: [x (2), u (1)] -> x (2); decoder: [w (1), x_h (1)] -> residual on h (1)
    return random_mlp([3, 5, 2], ["tanh", "identity"], 1), random_mlp([2, 4, 1],
                                                                       ["tanh", "identity"], 2)


def _tank_options(**kw):
    return ocp.OcpOptions(x_box=[[-2.0, 2.0], [-1.5, 1.5]], u_box=[[-1.0, 1.0]],
                          q=[1.0, 5.0], r=[0.5], **kw)


def test_tank_sample_sets() -> None:
    sets = pce.build_sample_sets(pce.PceSettings(n_w=1, n_xi=2), horizon=5, seed=3)
    assert sets.z0.shape[1] == 1 and all(z.shape[1] == 3 for z in sets.z)
    for a in sets.expectation_weights:
        assert np.all(a > 0) and abs(a.sum() - 1.0) < 1e-12


@pytest.mark.parametrize("kind", ["gem", "pc"])
def test_casadi_sample_nlp_at_the_tanks_dims(tank_nets, kind) -> None:
    fhat, dec = tank_nets
    sets = pce.build_sample_sets(pce.PceSettings(n_w=1, n_xi=2), horizon=4, seed=5)
    nlp = casadi_ref.sample_nlp(kind, fhat, dec, sets, _tank_options(saturation=[0.1]))
    lay = {n: (s, k) for n, s, k in nlp.var_layout}
    # blocks [xbar (2), L (3), K (1 x 2), u (1)] = 8; u_0 (1); slacks (2 + 1)
    assert nlp.v.numel() == 1 + 8 * 3 + 3
    assert lay["L_1"] == (3, 3) and lay["K_2"] == (9 + 5, 2) and lay["s"] == (25, 3)
    assert nlp.p.numel() == 2 + 2 + 1
    rng = np.random.default_rng(7)
    v = 0.3 * rng.standard_normal(nlp.v.numel())
    x0, xr, ut = np.array([0.2, -0.1]), np.array([0.0, 0.3]), np.array([0.1])
    p = nlp.parameters(x0, xr, ut)
    f, g, grad, jac, _ = nlp.evaluate(v, p, 1.0, np.zeros(nlp.g.numel()))
    # the mean of step 1, independently: samples f̂(x0, u0) + [g(w_j, x0_h); 0]
    y0 = fhat.forward(np.concatenate([x0, v[:1]])[None, :])[0]
    r = dec.forward(np.column_stack([sets.z0, np.full(len(sets.z0), x0[0])]))[:, 0]
    xs = np.tile(y0, (len(r), 1))
    xs[:, 0] += r
    gl = {n: (s, k) for n, s, k in nlp.con_layout}
    s, k = gl["mean_1"]
    np.testing.assert_allclose(g[s:s + k], sets.A0[0] @ xs - v[lay["xbar_1"][0]:][:2],
                               atol=1e-12)
    assert gl["cov_1"][1] == 3 and gl["x_hi_1"][1] == 2 and gl["u_lo_1"][1] == 1
    # the objective's gradient against central differences
    h = 1e-6
    fd = np.array([
        (nlp.evaluate(v + h * e, p, 1.0, np.zeros(nlp.g.numel()))[0]
         - nlp.evaluate(v - h * e, p, 1.0, np.zeros(nlp.g.numel()))[0]) / (2 * h)
        for e in np.eye(v.size)
    ])
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-6)
    assert np.isfinite(f)


def test_casadi_mean_nlp_at_the_tanks_dims(tank_nets) -> None:
    fhat, _ = tank_nets
    a, b = np.array([0.05]), np.array([[0.2]])
    nlp = casadi_ref.mean_nlp(fhat, 3, _tank_options(residual=(0,), residual_a=a,
                                                     residual_b=b))
    assert nlp.v.numel() == 1 + 3 * 2 + 2 + 3 and nlp.n_backoffs == 6 * 2
    rng = np.random.default_rng(8)
    v = 0.3 * rng.standard_normal(nlp.v.numel())
    x0 = np.array([0.4, -0.2])
    p = nlp.parameters(x0, np.zeros(2), np.zeros(1), np.zeros((2, 6)))
    _, g, *_ = nlp.evaluate(v, p, 1.0, np.zeros(nlp.g.numel()))
    lay = {n: (s, k) for n, s, k in nlp.var_layout}
    x1 = v[lay["x_1"][0]:][:2]
    pred = fhat.forward(np.concatenate([x0, v[:1]])[None, :])[0] + np.array(
        [a[0] + b[0, 0] * x0[0], 0.0])
    np.testing.assert_allclose(g[0:2], x1 - pred, atol=1e-12)


def test_nlp_options_name_the_dimension(tank_nets) -> None:
    fhat, dec = tank_nets
    sets = pce.build_sample_sets(pce.PceSettings(n_w=1, n_xi=2), horizon=3, seed=5)
    bad = ocp.OcpOptions(x_box=np.zeros((3, 2)), u_box=[[-1.0, 1.0]])
    with pytest.raises(ValueError, match=r"x_box: expected shape \(2, 2\) = \(n_x, 2\)"):
        casadi_ref.sample_nlp("gem", fhat, dec, sets, bad)
    with pytest.raises(ValueError, match=r"saturation: expected shape \(1,\)"):
        casadi_ref.sample_nlp("gem", fhat, dec, sets, _tank_options(saturation=[0.1, 0.1]))
    with pytest.raises(ValueError, match="unknown OCP option"):
        casadi_ref.mean_nlp(fhat, 3, _tank_options(), rho_=1.0)
    with pytest.raises(ValueError, match=r"decoder: expected \(n_in, n_out\)"):
        ocp.sample_dims(fhat, random_mlp([1, 3, 1], ["tanh", "identity"], 4))
    assert ocp.sample_dims(fhat, dec) == ocp.OcpDims(2, 1, (0,), 1)
    assert ocp.tri_index(2) == ((0, 0), (1, 0), (1, 1))
    m = np.array([[1.0, 0.0], [2.0, 3.0]])
    np.testing.assert_array_equal(ocp.tri_to_mat(ocp.mat_to_tri(m)), m)


# --- the labelled baselines on the tank ---------------------------------------------------------


def test_open_loop_and_oracle_on_the_tank(tank) -> None:
    plant = tank.make_plant()
    assert decade_weights(tank).tolist() == [1.0]
    np.testing.assert_array_equal(decade_weights(load_system(None)), [1.0, 10.0])
    u = true_trim_input(tank, plant, [345.0], "test")
    x_ss = plant.steady_state(u)
    assert abs(x_ss[1] - 345.0) < 1e-5 and tank.u_low[0] <= u[0] <= tank.u_high[0]
    ol = OpenLoopController(tank, plant)
    np.testing.assert_array_equal(ol.solve(x_ss, np.array([345.0])).u0, u)
    # steady temperatures under F in [0.2, 0.8] lie in about [341.7, 347.7] K
    with pytest.raises(ValueError, match="no input in the box holds T = 335.0"):
        true_trim_input(tank, plant, [335.0], "test")
    orc = OracleController(tank, plant, weight_u=1e-4)
    x = np.array([1.2, 342.0])
    sol = orc.solve(x, np.array([343.0]))
    assert sol.success and tank.u_low[0] <= sol.u0[0] <= tank.u_high[0]
    # one cycle ahead, the mean temperature is on the reference (the pull to the trim input
    # is weak)
    assert abs(plant.mean(x, sol.u0)[1] - 343.0) < 1e-3
    with pytest.raises(ValueError, match=r"weights: expected 1 positive numbers"):
        OracleController(tank, plant, weights=[1.0, 2.0])
