"""Configuration validation, terminal cost (DARE + Lyapunov) and trim of the controllers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from gemsmpc.controllers.config import ControllerConfig, IpoptConfig, PceStepConfig
from gemsmpc.controllers.terminal import terminal_cost
from gemsmpc.controllers.trim import TrimSolver, solve_trim


def test_config_defaults_are_the_papers():
    c = ControllerConfig()
    assert c.horizon == 4
    np.testing.assert_array_equal(c.q(), np.diag([10.0, 10.0, 0.1]))
    np.testing.assert_array_equal(c.r(), np.diag([0.2, 1.0, 0.5]))
    assert c.eps_x == c.eps_u == 0.95
    assert math.isclose(c.kappa_x, math.sqrt(0.05 / 0.95)) and abs(c.kappa_x - 0.2294157) < 1e-7
    assert c.mmd_bandwidth == 2.5
    assert c.mmd_kernel == "gaussian" and c.mmd_smoothing == 0.2
    assert (c.pce0.n_draws, c.pce0.degree, c.pce0.lam) == (20, 3, 200.0)
    assert c.pce0.weights == (1.0, 0.3, 0.1, 0.03)
    assert (c.pce.n_draws, c.pce.degree, c.pce.lam) == (45, 2, 2000.0)
    assert c.pce.weights == (1.0, 0.3, 0.1)
    assert c.covariance_mode == "equality" and c.backend == "rust"
    assert c.ipopt.cold()["print_level"] == 0
    assert c.x_box().tolist() == [[2, 13], [2, 4.5], [0, 5]]
    assert c.u_box().tolist() == [[172, 232], [0.5, 0.97], [0, 0.4]]
    hash(c)  # frozen and hashable


@pytest.mark.parametrize(
    "changes, field",
    [
        ({"horizon": 0}, "horizon"),
        ({"horizon": 2.5}, "horizon"),
        ({"eps_x": 0.0}, "eps_x"),
        ({"eps_u": 1.0}, "eps_u"),
        ({"eps_x": 1.5}, "eps_x"),
        ({"Q": (10.0, -1.0, 0.1)}, "Q"),
        ({"Q": [[1.0, 2.0, 0], [2.0, 1.0, 0], [0, 0, 1.0]]}, "Q"),  # indefinite
        ({"Q": [[1.0, 0.5, 0], [0.0, 1.0, 0], [0, 0, 1.0]]}, "Q"),  # not symmetric
        ({"R": (0.2, 0.0, 0.5)}, "R"),
        ({"Q": (1.0, 2.0)}, "Q"),
        ({"mmd_bandwidth": -2.5}, "mmd_bandwidth"),
        ({"mmd_kernel": "rbf"}, "mmd_kernel"),
        ({"mmd_kernel": "Gaussian"}, "mmd_kernel"),
        ({"mmd_smoothing": 0.0}, "mmd_smoothing"),
        ({"mmd_smoothing": float("nan")}, "mmd_smoothing"),
        ({"slack_penalty": 0.0}, "slack_penalty"),
        ({"covariance_mode": "diag"}, "covariance_mode"),
        ({"backend": "torch"}, "backend"),
        ({"warm_start": "maybe"}, "warm_start"),
        ({"cold_gains": "lqr"}, "cold_gains"),
        ({"state_box": [[2, 1], [2, 4.5], [0, 5]]}, "state_box"),
        ({"nonsense": 1}, "nonsense"),
    ],
)
def test_config_rejects_bad_values_naming_the_field(changes, field):
    with pytest.raises(ValueError, match=field):
        ControllerConfig().with_(**changes)


def test_pce_and_ipopt_validation():
    with pytest.raises(ValueError, match=r"weights\[1\]"):
        PceStepConfig(n_draws=20, degree=2, lam=1.0, weights=(1.0, -0.3, 0.1))
    with pytest.raises(ValueError, match="weights"):
        PceStepConfig(n_draws=20, degree=3, lam=1.0, weights=(1.0, 0.3, 0.1))
    with pytest.raises(ValueError, match="lam"):
        PceStepConfig(n_draws=20, degree=2, lam=0.0, weights=(1.0, 0.3, 0.1))
    with pytest.raises(ValueError, match="n_draws"):
        PceStepConfig(n_draws=1, degree=2, lam=1.0, weights=(1.0, 0.3, 0.1))
    with pytest.raises(ValueError, match="ipopt.tol"):
        IpoptConfig(tol=-1.0)
    with pytest.raises(ValueError, match="ipopt.max_iter"):
        IpoptConfig(max_iter=0)
    warm = IpoptConfig().warm()
    assert warm["warm_start_init_point"] == "yes"


def test_terminal_cost_solves_riccati_and_lyapunov():
    rng = np.random.default_rng(3)
    A = 0.6 * rng.normal(size=(3, 3))
    B = rng.normal(size=(3, 3))
    Q = np.diag([10.0, 10.0, 0.1])
    R = np.diag([0.2, 1.0, 0.5])
    t = terminal_cost(A, B, Q, R)
    assert t.riccati_residual(Q, R) < 1e-10 * max(1.0, np.abs(t.P).max())
    assert t.lyapunov_residual(Q, R) < 1e-10 * max(1.0, np.abs(t.QT).max())
    # with the LQR gain, the Lyapunov solution is the Riccati solution
    np.testing.assert_allclose(t.QT, t.P, rtol=1e-9, atol=1e-9)
    assert np.all(np.linalg.eigvalsh(t.QT) > 0)
    assert np.max(np.abs(np.linalg.eigvals(A + B @ t.K))) < 1


def test_terminal_cost_rejects_unstabilisable():
    A = np.diag([2.0, 0.5, 0.5])
    B = np.zeros((3, 3))
    with pytest.raises(ValueError, match="terminal_cost"):
        terminal_cost(A, B, np.eye(3), np.eye(3))


def _linear_model():
    """f(x, u) = M x + N u + c with a known steady-state manifold."""
    rng = np.random.default_rng(5)
    M = 0.3 * rng.normal(size=(3, 3))
    Nm = rng.normal(size=(3, 3))
    c = rng.normal(size=3) * 0.1
    f = lambda z: M @ z[:3] + Nm @ z[3:] + c  # noqa: E731
    jac = lambda z: np.hstack([M, Nm])  # noqa: E731
    return M, Nm, c, f, jac


def test_trim_is_the_closest_steady_state_to_the_nominal_input():
    M, Nm, c, f, jac = _linear_model()
    u_nom = np.array([0.1, -0.2, 0.3])
    lo, hi = -3 * np.ones(3), 3 * np.ones(3)
    t = solve_trim(f, jac, 0.4, -0.5, u_nom, lo, hi)
    assert t.residual < 1e-8
    np.testing.assert_allclose(f(np.concatenate([t.x_ref, t.u_trim])), t.x_ref, atol=1e-8)
    assert t.x_ref[0] == 0.4 and t.x_ref[1] == -0.5
    # closed form: (M - I) x + N u + c = 0 with x = (a, b, d): linear in y = (d, u); the
    # minimum-distance solution to u_nom on that affine set
    E = np.hstack([(M - np.eye(3))[:, 2:3], Nm])
    rhs = -c - (M - np.eye(3))[:, :2] @ np.array([0.4, -0.5])
    # minimise |S y - u_nom|^2, S = [0 I], s.t. E y = rhs: KKT system
    S = np.hstack([np.zeros((3, 1)), np.eye(3)])
    kkt = np.block([[S.T @ S, E.T], [E, np.zeros((3, 3))]])
    sol = np.linalg.solve(kkt, np.concatenate([S.T @ u_nom, rhs]))
    np.testing.assert_allclose(t.u_trim, sol[1:4], atol=1e-6)
    np.testing.assert_allclose(t.x_ref[2], sol[0], atol=1e-6)


def test_trim_unreachable_raises_and_cache_works():
    M, Nm, c, f, jac = _linear_model()
    lo, hi = -1e-3 * np.ones(3), 1e-3 * np.ones(3)
    with pytest.raises(ValueError, match="trim"):
        solve_trim(f, jac, 50.0, -50.0, np.zeros(3), lo, hi)
    calls = []

    def fc(z):
        calls.append(1)
        return f(z)

    ts = TrimSolver(fc, jac, lambda x: x, np.zeros(3), -3 * np.ones(3), 3 * np.ones(3))
    a = ts(0.2, 0.1)
    n = len(calls)
    b = ts(0.2, 0.1)
    assert a is b and len(calls) == n


def test_trim_does_not_depend_on_the_blas_thread_count():
    # scipy's SLSQP calls OpenBLAS dtpmv, which takes a threaded path (other summation order)
    # at any size: without `gemsmpc.blas.one_blas_thread` the trims differ in the last bits
    # between a one-thread caller (a pool or Dask worker) and a multi-thread one
    from threadpoolctl import threadpool_limits

    rng = np.random.default_rng(4)
    A = np.hstack([0.5 * np.eye(3) + 0.05 * rng.normal(size=(3, 3)), 0.4 * rng.normal(size=(3, 3))])
    B = rng.normal(size=(8, 6))
    C = 0.3 * rng.normal(size=(3, 8))
    c = 0.1 * rng.normal(size=3)

    def f(z):
        return A @ z + C @ np.tanh(B @ z) + c

    def jac(z):
        return A + C @ ((1 - np.tanh(B @ z) ** 2)[:, None] * B)

    u_nom, lo, hi = np.array([0.1, -0.2, 0.3]), -2 * np.ones(3), 2 * np.ones(3)

    def trims() -> np.ndarray:
        out = []
        for a, b in [(0.3, -0.2), (-0.5, 0.4), (0.0, 0.0), (0.8, 0.1), (-0.2, -0.7)]:
            t = solve_trim(f, jac, a, b, u_nom, lo, hi)
            out += [t.x_ref, t.u_trim]
        return np.concatenate(out)

    with threadpool_limits(1):
        one = trims()
    with threadpool_limits(4):
        four = trims()
    np.testing.assert_array_equal(one.view(np.int64), four.view(np.int64))


def test_gaussian_covariance_matches_monte_carlo_on_a_linear_model():
    from gemsmpc.controllers.gaussian import propagate_covariance, state_backoffs

    rng = np.random.default_rng(7)
    M = 0.5 * rng.normal(size=(3, 3))
    Bg = 0.2 * rng.normal(size=(2, 2))
    Cg = np.array([[0.3, 0.1], [-0.05, 0.2]])
    n_steps, n_mc = 4, 200_000
    sig = propagate_covariance(np.repeat(M[None], n_steps, axis=0), Bg, Cg)
    x = np.zeros((n_mc, 3))
    for i in range(n_steps):
        w = rng.normal(size=(n_mc, 2))
        y = x[:, :2] @ Bg.T + w @ Cg.T
        x = x @ M.T + np.hstack([y, np.zeros((n_mc, 1))])
        np.testing.assert_allclose(np.cov(x.T), sig[i + 1], atol=0.01 * np.abs(sig[i + 1]).max())
    assert np.all(sig[0] == 0)
    b = state_backoffs(sig, 0.5)
    np.testing.assert_allclose(b[2], 0.5 * np.sqrt(np.diag(sig[2])))


@pytest.mark.parametrize("act", ["tanh", "softplus", "silu", "identity"])
def test_mlp_jacobian_matches_central_differences(act):
    from gemsmpc.controllers.model_fns import FhatFns
    from gemsmpc.models import MlpSpec

    rng = np.random.default_rng(11)
    sizes = [6, 8, 5, 3]
    spec = MlpSpec(
        tuple(rng.normal(size=(o, i)) for i, o in zip(sizes[:-1], sizes[1:], strict=True)),
        tuple(rng.normal(size=o) for o in sizes[1:]),
        (act, act, "identity"),
    )
    z = rng.normal(size=6)
    y, jac = spec.value_jacobian(z)
    np.testing.assert_array_equal(y, spec.forward(z))
    h = 1e-6
    fd = np.array(
        [(spec.forward(z + h * e) - spec.forward(z - h * e)) / (2 * h) for e in np.eye(6)]
    )
    np.testing.assert_allclose(jac, fd.T, atol=1e-8)
    fns = FhatFns(spec)
    a, b = fns.jac_x_u(z[:3], z[3:])
    np.testing.assert_array_equal(np.hstack([a, b]), jac)


def test_layout_shift_moves_every_step_one_back():
    from gemsmpc.controllers.layout import shift_index, slices

    # MeanOcp-like, N = 3: u_0, (x_1, u_1), (x_2, u_2), x_3, s
    lay = [("u_0", 0, 3), ("x_1", 3, 3), ("u_1", 6, 3), ("x_2", 9, 3), ("u_2", 12, 3)]
    lay += [("x_3", 15, 3), ("s", 18, 6)]
    v = np.arange(24.0)
    w = v[shift_index(lay, 24)]
    sl = slices(lay)
    np.testing.assert_array_equal(w[sl["u_0"]], v[sl["u_1"]])
    np.testing.assert_array_equal(w[sl["u_1"]], v[sl["u_2"]])
    np.testing.assert_array_equal(w[sl["u_2"]], v[sl["u_2"]])  # last input repeated
    np.testing.assert_array_equal(w[sl["x_1"]], v[sl["x_2"]])
    np.testing.assert_array_equal(w[sl["x_2"]], v[sl["x_3"]])
    np.testing.assert_array_equal(w[sl["x_3"]], v[sl["x_3"]])
    np.testing.assert_array_equal(w[sl["s"]], v[sl["s"]])
    # constraint layouts with multi-part names
    cl = [("x_hi_1", 0, 3), ("x_lo_1", 3, 3), ("x_hi_2", 6, 3), ("x_lo_2", 9, 3)]
    g = np.arange(12.0)[shift_index(cl, 12)]
    np.testing.assert_array_equal(g, [6, 7, 8, 9, 10, 11, 6, 7, 8, 9, 10, 11])
    with pytest.raises(ValueError, match="cover"):
        shift_index(lay[:-1], 24)


def test_layout_step_index_rows_per_entry():
    from gemsmpc.controllers.layout import step_index

    lay = [("u_0", 0, 3), ("x_1", 3, 3), ("u_1", 6, 3), ("xbar_2", 9, 3), ("x_0", 12, 3)]
    lay += [("L_1", 15, 6), ("s", 21, 6)]
    np.testing.assert_array_equal(step_index(lay, ("u",)), [[0, 1, 2], [6, 7, 8]])
    np.testing.assert_array_equal(step_index(lay, ("x", "xbar"), min_step=1),
                                  [[3, 4, 5], [9, 10, 11]])
    assert step_index(lay, ("K",)).shape == (0, 0)
    with pytest.raises(ValueError, match="length"):
        step_index(lay, ("u", "L"))
