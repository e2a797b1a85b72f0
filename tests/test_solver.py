"""RustNlpSolver plumbing on a toy NLP with the Rust OCP objects' interface (tests/toynlp.py)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from gemsmpc.nlp.ipopt import RustNlpSolver
from toynlp import ToyNlp, toy_sx


def _dense_lower(nlp, vals):
    n = nlp.n_vars()
    h = np.zeros((n, n))
    r, c = nlp.hess_sparsity()
    h[r, c] = vals
    return h + np.tril(h, -1).T


def _reference(nlp, x0=None):
    """IPOPT through CasADi's own SX derivatives on the same NLP."""
    lbx, ubx, lbg, ubg = nlp.bounds()
    s = ca.nlpsol(
        "ref",
        "ipopt",
        toy_sx(nlp),
        {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.tol": 1e-10},
    )
    x0 = np.zeros(nlp.n_vars()) if x0 is None else x0
    out = s(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    assert s.stats()["success"]
    return {k: np.asarray(out[k]).ravel() for k in ("x", "f", "lam_g", "lam_x")}


def test_toy_derivatives_match_central_differences():
    nlp = ToyNlp()
    nlp.set_parameters([0.4, -0.2], 1.1)
    rng = np.random.default_rng(1)
    v = rng.normal(size=nlp.n_vars())
    lam = rng.normal(size=nlp.n_cons())
    sigma = 0.7
    grad, jacv = nlp.eval_grad_jac(v)
    jac = np.zeros((nlp.n_cons(), nlp.n_vars()))
    r, c = nlp.jac_sparsity()
    jac[r, c] = jacv
    hess = _dense_lower(nlp, nlp.eval_hess(v, sigma, lam))
    h = 1e-6
    fd_grad = np.zeros_like(grad)
    fd_jac = np.zeros_like(jac)
    fd_hess = np.zeros_like(hess)

    def lag_grad(w):
        gr, jv = nlp.eval_grad_jac(w)
        j = np.zeros_like(jac)
        j[r, c] = jv
        return sigma * gr + j.T @ lam

    for i in range(nlp.n_vars()):
        e = np.zeros_like(v)
        e[i] = h
        fp, gp = nlp.eval_f_g(v + e)
        fm, gm = nlp.eval_f_g(v - e)
        fd_grad[i] = (fp - fm) / (2 * h)
        fd_jac[:, i] = (gp - gm) / (2 * h)
        fd_hess[:, i] = (lag_grad(v + e) - lag_grad(v - e)) / (2 * h)
    np.testing.assert_allclose(grad, fd_grad, atol=1e-6)
    np.testing.assert_allclose(jac, fd_jac, atol=1e-6)
    np.testing.assert_allclose(hess, fd_hess, atol=1e-5)


@pytest.mark.parametrize(
    "x0, ref", [([0.0, 0.0], 1.0), ([0.3, 0.2], 1.8), ([-0.5, 1.0], 0.5), ([1.5, -1.0], 2.0)]
)
def test_solution_equals_casadi_sx(x0, ref):
    nlp = ToyNlp()
    solver = RustNlpSolver(nlp, {"tol": 1e-10})
    res = solver.solve(params={"x0": x0, "x_ref": ref})
    assert res.success, (res.status, res.error)
    want = _reference(nlp)
    np.testing.assert_allclose(res.x, want["x"], atol=1e-7)
    np.testing.assert_allclose(res.f, want["f"][0], rtol=1e-10)
    np.testing.assert_allclose(res.lam_g, want["lam_g"], atol=1e-6)
    np.testing.assert_allclose(res.lam_x, want["lam_x"], atol=1e-6)
    # the bound on u is active in some cases (IPOPT relaxes bounds by 1e-8 relative)
    lbx, ubx, lbg, ubg = nlp.bounds()
    assert np.all(res.x >= lbx - 1e-7) and np.all(res.x <= ubx + 1e-7)
    assert np.all(res.g <= ubg + 1e-7) and np.all(res.g >= lbg - 1e-7)


def test_constant_number_of_core_calls_per_iteration():
    nlp = ToyNlp(horizon=10)
    solver = RustNlpSolver(nlp)
    res = solver.solve(params={"x0": [1.2, -0.5], "x_ref": 2.0})
    assert res.success
    it = res.iterations
    assert it >= 5
    # one grad/jac and one Hessian per iteration (+ the starting point); f/g once per trial
    # point, and IPOPT's line search rarely needs more than one or two trial points.
    assert res.calls["eval_grad_jac"] <= it + 1
    assert res.calls["eval_hess"] <= it + 1
    assert res.calls["eval_f_g"] <= 3 * (it + 1)
    # the same numbers the NLP object itself counted: nothing is evaluated twice at one point
    assert sum(res.calls.values()) == sum(nlp.calls.values())
    stats = solver._cold.stats()
    casadi_calls = stats["n_call_nlp_f"] + stats["n_call_nlp_g"] + stats["n_call_nlp_grad_f"]
    assert res.calls["eval_f_g"] < casadi_calls  # the shared cache absorbs repeated points


def test_parameters_invalidate_the_cache():
    nlp = ToyNlp()
    solver = RustNlpSolver(nlp)
    a = solver.solve(params={"x0": [0.0, 0.0], "x_ref": 1.0})
    b = solver.solve(x0_guess=a.x, params={"x0": [0.0, 0.0], "x_ref": 1.5})
    assert a.success and b.success
    want = _reference(nlp)
    np.testing.assert_allclose(b.x, want["x"], atol=1e-6)


def test_primal_dual_warm_start_reduces_iterations():
    nlp = ToyNlp(horizon=10)
    solver = RustNlpSolver(nlp)
    prev = solver.solve(params={"x0": [0.2, 0.0], "x_ref": 1.5})
    assert prev.success
    cold, primal, dual = [], [], []
    for dx in (0.02, -0.03, 0.05, 0.01):
        p = {"x0": [0.2 + dx, 0.1 * dx], "x_ref": 1.5}
        cold.append(solver.solve(params=p))
        primal.append(solver.solve(prev.x, params=p))
        dual.append(solver.solve(prev.x, prev.lam_g, prev.lam_x, params=p))
        assert all(r.success for r in (cold[-1], primal[-1], dual[-1]))
        np.testing.assert_allclose(dual[-1].x, cold[-1].x, atol=1e-6)
        assert dual[-1].warm and not primal[-1].warm
    it = {k: sum(r.iterations for r in v) for k, v in (("c", cold), ("p", primal), ("d", dual))}
    assert it["d"] < it["p"] <= it["c"], it


def test_infeasible_problem_is_flagged_not_raised():
    nlp = ToyNlp(r_max=0.1)  # the state starts outside the path constraint's reach
    solver = RustNlpSolver(nlp, {"max_iter": 100})
    res = solver.solve(params={"x0": [2.0, 2.0], "x_ref": 1.0})
    assert not res.success
    assert res.status != "Solve_Succeeded"
    assert res.x.shape == (nlp.n_vars(),)


def test_iteration_limit_is_flagged():
    nlp = ToyNlp()
    solver = RustNlpSolver(nlp, {"max_iter": 1})
    res = solver.solve(params={"x0": [1.0, 0.0], "x_ref": 2.0})
    assert not res.success and res.status == "Maximum_Iterations_Exceeded"
    assert res.iterations == 1


def test_evaluation_errors_are_flagged_not_raised():
    nlp = ToyNlp()
    nlp.fail_when = lambda v: True
    solver = RustNlpSolver(nlp)
    res = solver.solve(params={"x0": [1.0, 0.0], "x_ref": 2.0})
    assert not res.success
    assert "injected" in (res.error or "")


def test_transient_evaluation_errors_are_survived():
    # failures far from the start: IPOPT cuts the step back and still converges
    nlp = ToyNlp()
    nlp.fail_when = lambda v: np.abs(v).max() > 2.9
    solver = RustNlpSolver(nlp)
    res = solver.solve(params={"x0": [0.1, 0.0], "x_ref": 1.0})
    assert res.success


def test_bad_arguments_are_flagged():
    solver = RustNlpSolver(ToyNlp())
    res = solver.solve(x0_guess=np.zeros(3), params={"x0": [0.0, 0.0], "x_ref": 1.0})
    assert not res.success and "x0_guess" in res.error
    res = solver.solve(params={"x0": [0.0, 0.0, 0.0], "x_ref": 1.0})
    assert not res.success and "x0" in res.error


def test_malformed_sparsity_raises_at_construction():
    class Upper(ToyNlp):
        def hess_sparsity(self):
            r, c = super().hess_sparsity()
            return c, r

    class Duplicate(ToyNlp):
        def jac_sparsity(self):
            r, c = super().jac_sparsity()
            return np.append(r, r[0]), np.append(c, c[0])

    with pytest.raises(ValueError, match="lower triangle"):
        RustNlpSolver(Upper())
    with pytest.raises(ValueError, match="duplicate"):
        RustNlpSolver(Duplicate())


def test_sx_backend_matches_callback_backend():
    from gemsmpc.nlp.ipopt import SxNlpSolver

    nlp = ToyNlp()
    x0p, refp = ca.SX.sym("x0", 2), ca.SX.sym("ref")
    # the toy's SX builder bakes the parameters in: substitute symbols for them
    nlp.set_parameters([0.0, 0.0], 0.0)
    nlp.x0 = x0p
    nlp.ref = refp
    prob = toy_sx(nlp)
    prob["p"] = ca.vertcat(x0p, refp)
    nlp2 = ToyNlp()
    sx = SxNlpSolver(prob, nlp2.bounds, lambda p: np.r_[p["x0"], p["x_ref"]], {"tol": 1e-10})
    rust = RustNlpSolver(nlp2, {"tol": 1e-10})
    for p in ({"x0": [0.3, 0.2], "x_ref": 1.8}, {"x0": [1.5, -1.0], "x_ref": 2.0}):
        a, b = sx.solve(params=p), rust.solve(params=p)
        assert a.success and b.success
        np.testing.assert_allclose(a.x, b.x, atol=1e-7)
        assert abs(a.f - b.f) < 1e-9
        w = sx.solve(a.x, a.lam_g, a.lam_x, params=p)
        assert w.success and w.warm and w.iterations <= a.iterations
    bad = sx.solve(np.zeros(2), params=p)
    assert not bad.success and "x0_guess" in bad.error


class _NonFinite(ToyNlp):
    """The toy with one output made non-finite: `part` in "f", "g", "grad", "jac", "hess"."""

    def __init__(self, part):
        super().__init__()
        self.part = part

    def eval_f_g(self, v):
        f, g = super().eval_f_g(v)
        g = np.array(g, dtype=float)
        if self.part == "g":
            g[0] = np.nan
        return (np.inf if self.part == "f" else f), g

    def eval_grad_jac(self, v):
        grad, jac = (np.array(a, dtype=float) for a in super().eval_grad_jac(v))
        if self.part == "grad":
            grad[0] = np.nan
        if self.part == "jac":
            jac[0] = np.nan
        return grad, jac

    def eval_hess(self, v, sigma, lam):
        h = np.array(super().eval_hess(v, sigma, lam), dtype=float)
        if self.part == "hess":
            h[0] = np.inf
        return h


@pytest.mark.parametrize("part, what", [("f", "f or g"), ("g", "f or g"), ("grad", "gradient"),
                                        ("jac", "Jacobian"), ("hess", "Hessian")])
def test_non_finite_values_are_evaluation_errors(part, what):
    # checked once per evaluation (the cache's flags), reported on every callback reading them
    res = RustNlpSolver(_NonFinite(part)).solve(params={"x0": [1.0, 0.0], "x_ref": 2.0})
    assert not res.success
    assert f"non-finite {what}" in (res.error or ""), res.error


def _keyword_and_buffered(max_iter=50):
    """One toy nlpsol instance twice over: called by keyword and through `_BufferedNlpsol`."""
    from gemsmpc.nlp.ipopt import _BufferedNlpsol

    x = ca.MX.sym("x", 4)
    p = ca.MX.sym("p", 1)
    nlp = {"x": x, "p": p, "f": ca.sumsqr(x - p) + ca.sumsqr(ca.sin(x)),
           "g": ca.vertcat(x[0] + x[1], x[2] - x[3])}
    opts = {"ipopt": {"print_level": 0, "sb": "yes", "max_iter": max_iter},
            "print_time": False, "error_on_fail": False}
    buffered = _BufferedNlpsol(ca.nlpsol("buf", "ipopt", nlp, opts))
    return ca.nlpsol("kw", "ipopt", nlp, opts), buffered


def test_buffered_nlpsol_is_the_keyword_call():
    """The FunctionBuffer call gives the keyword call's results bit for bit, its defaults for
    absent arguments, fresh result arrays, and per-call statistics (the buffer's counters
    run on from call to call; the wrapper reports each call's share)."""
    kw, buf = _keyword_and_buffered()
    cases = [
        dict(x0=np.zeros(4), p=[1.0]),
        dict(x0=np.ones(4), p=[0.5], lbx=-np.ones(4), ubx=np.full(4, 0.7), lbg=[-1.0, 0.0],
             ubg=[1.0, 0.0]),
        dict(x0=np.full(4, 0.3), p=[2.0], lam_x0=np.full(4, 0.1), lam_g0=[0.2, -0.2]),
        dict(p=[1.5]),  # x0 absent: CasADi's default (zeros)
    ]
    held = []
    for args in cases * 2:
        want = kw(**args)
        got = buf(**args)
        for k in ("x", "f", "g", "lam_x", "lam_g"):
            assert np.asarray(want[k]).ravel().tobytes() == got[k].tobytes(), k
        a, b = kw.stats(), buf.stats()
        assert a["return_status"] == b["return_status"] == "Solve_Succeeded"
        assert a["iter_count"] == b["iter_count"]
        for k in a:
            if k.startswith("n_call_"):
                assert a[k] == b[k], k
        held.append(got["x"])
    assert all(h is not held[0] for h in held[1:])  # results are copies, not the buffer
    assert not np.array_equal(held[0], held[1])


def test_buffered_nlpsol_errors_name_the_problem():
    _, buf = _keyword_and_buffered()
    with pytest.raises(ValueError, match="unknown arguments.*'x_0'"):
        buf(x_0=np.zeros(4))
    with pytest.raises(ValueError, match="x0 needs 4 values, got 3"):
        buf(x0=np.zeros(3))
    with pytest.raises(RuntimeError, match="LBX"):  # CasADi's own check, as for the keyword call
        buf(x0=np.zeros(4), p=[1.0], lbx=np.ones(4), ubx=np.zeros(4))
    res = buf(x0=np.zeros(4), p=[1.0])  # the buffer still works after an error
    assert buf.stats()["return_status"] == "Solve_Succeeded" and np.all(np.isfinite(res["x"]))


def test_an_ill_posed_bound_is_flagged_not_raised():
    class Crossed(ToyNlp):
        def bounds(self):
            lbx, ubx, lbg, ubg = (np.array(b, dtype=float) for b in super().bounds())
            lbx[0], ubx[0] = 1.0, 0.0
            return lbx, ubx, lbg, ubg

    res = RustNlpSolver(Crossed()).solve(params={"x0": [0.0, 0.0], "x_ref": 1.0})
    assert not res.success and res.status == "Exception" and "LBX" in (res.error or "")
