"""The four controllers on a small trained model set (tests/tinymodels.py)."""

from __future__ import annotations

import numpy as np
import pytest
from gemsmpc.controllers import (
    OCP,
    ControllerConfig,
    IpoptConfig,
    PceStepConfig,
    make_controller,
)
from gemsmpc.experiments.benchmark import AGREEMENT_RTOL
from gemsmpc.nlp.ipopt import RustNlpSolver
from gemsmpc.nlp.ocp import tri_to_mat
from gemsmpc.plant.engine import VirtualEngine
from tinymodels import tiny_models

U_LO = np.array([172.0, 0.5, 0.0])
U_HI = np.array([232.0, 0.97, 0.4])

# (state, IMEP reference): near the set points and off them
CASES = [
    (np.array([7.0, 2.8, 2.4]), 2.8),
    (np.array([9.5, 2.5, 1.8]), 3.2),
    (np.array([5.0, 3.6, 3.5]), 2.2),
    (np.array([11.0, 3.0, 1.5]), 3.9),
]


@pytest.fixture(scope="module")
def models():
    return tiny_models()


# GEM-SMPC's cold solves are erratic (a nonconvex MMD landscape: 50-250 iterations), so the
# tests allow more iterations than the default cap.
ROOMY = ControllerConfig(ipopt=IpoptConfig(max_iter=1000))


@pytest.fixture(scope="module")
def rust(models):
    return {name: make_controller(name, models, ROOMY) for name in OCP}


@pytest.mark.parametrize("name", OCP)
def test_solves_and_respects_the_hard_input_box(rust, name):
    c = rust[name]
    for x, ref in CASES:
        c.reset()
        sol = c.solve(x, ref)
        assert sol.success, (name, sol.status, sol.error)
        assert sol.fallback is None
        # the planned first input (before the final clip) lies in the box: a hard bound
        span = U_HI - U_LO
        assert np.all(sol.u_plan[0] >= U_LO - 1e-6 * span)
        assert np.all(sol.u_plan[0] <= U_HI + 1e-6 * span)
        assert np.all(sol.u0 >= U_LO) and np.all(sol.u0 <= U_HI)
        np.testing.assert_allclose(sol.u0, np.clip(sol.u_plan[0], U_LO, U_HI))
        assert sol.x_mean.shape == (c.horizon + 1, 3) and sol.x_cov.shape == (c.horizon + 1, 3, 3)
        np.testing.assert_allclose(sol.x_mean[0], x)
        assert np.all(sol.x_cov[0] == 0)
        assert np.all(np.isfinite(sol.x_mean)) and np.all(np.isfinite(sol.x_cov))


def test_nmpc_at_its_trim_applies_the_trim(rust):
    c = rust["nmpc"]
    c.reset()
    x_ref, u_trim = c.trim_physical(7.0, 2.8)
    sol = c.solve(x_ref, 2.8)
    assert sol.success
    np.testing.assert_allclose(sol.u0, u_trim, rtol=1e-5)
    # zero up to the slack penalty of IPOPT's bound relaxation (s >= -1e-8, ρ = 1e3)
    assert sol.objective == pytest.approx(0.0, abs=1e-4)
    assert not sol.slack_active


def _constraint_values(c, v):
    nlp = c.rust_nlp()
    _, g = nlp.eval_f_g(v)
    return np.asarray(g)


@pytest.mark.parametrize("name", ["gaussian", "pc", "gem"])
def test_backoffs_are_the_cantelli_formula(models, name):
    # κ ≈ 1.53: backoffs clearly visible. GEM's cold solves at this κ can be long (from
    # CASES[3] the test models' SiLU decoder exceeds the default cap of 300 iterations);
    # the backoff identity needs a converged solution, hence the roomy cap.
    cfg = ControllerConfig(eps_x=0.3, eps_u=0.3, ipopt=IpoptConfig(max_iter=3000))
    c = make_controller(name, models, cfg)
    x, ref = CASES[3]
    sol = c.solve(x, ref)
    assert sol.success, (name, sol.status)
    v = c._last_good.v
    g = _constraint_values(c, v)
    kappa = np.sqrt((1 - 0.3) / 0.3)
    s = v[c.vsl["s"]]
    std = c.norm.x_std
    for i in range(1, c.horizon):
        mean_n = c.norm.x_to_n(sol.x_mean[i])
        cov_n = sol.x_cov[i] / np.outer(std, std)
        if name == "gaussian":
            sigma = np.sqrt(np.diag(cov_n))
        else:
            lmat = tri_to_mat(v[c.vsl[f"L_{i}"]])
            np.testing.assert_allclose(lmat @ lmat.T, cov_n, atol=1e-12)
            sigma = np.sqrt(np.sum(lmat**2, axis=1) + 1e-12)
        want_hi = mean_n + kappa * sigma - s[:3]
        want_lo = -mean_n + kappa * sigma - s[:3]
        np.testing.assert_allclose(g[c.gsl[f"x_hi_{i}"]], want_hi, atol=1e-9)
        np.testing.assert_allclose(g[c.gsl[f"x_lo_{i}"]], want_lo, atol=1e-9)
        assert np.all(want_hi <= c.x_hi_n + 1e-6) and np.all(want_lo <= -c.x_lo_n + 1e-6)


# The CasADi SX reference builds its exact Hessian symbolically: seconds per sample NLP at
# the paper's 20/45 draws, so the backend comparison of the sample NLPs uses fewer draws.
SMALL_PCE = ControllerConfig(
    horizon=3,
    pce0=PceStepConfig(6, 2, 200.0, (1.0, 0.3, 0.1)),
    pce=PceStepConfig(8, 1, 2000.0, (1.0, 0.3)),
    ipopt=IpoptConfig(max_iter=1000, tol=1e-10),
)
TIGHT = ControllerConfig(ipopt=IpoptConfig(max_iter=1000, tol=1e-10))


SLACK_PENALTY = ControllerConfig().slack_penalty  # ρ of every config of this file


def _same(a, b, rel=1e-8, penalty=SLACK_PENALTY):
    """The same optimum, reached by two computations (backends, or a cold and a warm solve).

    The objective holds ρ Σ s (ρ = `penalty`, the configs' slack penalty). Inactive slacks sit
    inside IPOPT's relaxed bound band (s ≥ −1e-8), where their place depends on the iterate
    path, which the two backends' different rounding of the derivatives changes: measured
    1.8e-12 apart, hence objectives 1.8e-9 apart (3e-8 relative) with the libraries forced to
    their baseline kernels. So the slacks are held to 1e-10 (a hundredth of the band) and
    ρ Σ |Δs| is allowed on top of the objective's relative tolerance."""
    assert a.success and b.success, (a.status, b.status)
    ds = np.abs(np.asarray(a.slacks, dtype=float) - np.asarray(b.slacks, dtype=float))
    assert np.all(ds <= 1e-10), ds
    assert abs(a.objective - b.objective) <= rel * abs(b.objective) + 1e-10 + penalty * ds.sum(), (
        a.objective, b.objective)
    assert np.all(np.abs(a.u0 - b.u0) <= 1e-7 * (U_HI - U_LO)), (a.u0, b.u0)


@pytest.mark.parametrize("name", OCP)
def test_rust_and_casadi_backends_reach_the_same_optimum(models, name):
    cfg = SMALL_PCE if name in ("pc", "gem") else TIGHT
    r = make_controller(name, models, cfg)
    c = make_controller(name, models, cfg.with_(backend="casadi"))
    for x, ref in CASES[:3]:
        # cold, from the same guess: the same optimum (with the paper's estimator GEM's
        # landscape had many local optima and the backends could part; see the paper test)
        r.reset()
        c.reset()
        a = r.solve(x, ref, warm=False)
        b = c.solve(x, ref, warm=False)
        _same(a, b)
        # each backend started at the other's optimum (primal-dual) stays there
        for src, dst in ((r, c), (c, r)):
            src.reset()
            s0 = src.solve(x, ref, warm=False)
            if not s0.success:
                continue
            dst.reset()
            dst._warm = src._last_good
            mode, dst.warm_mode = dst.warm_mode, "reuse"
            try:
                s1 = dst.solve(x, ref)
            finally:
                dst.warm_mode = mode
            assert s1.warm and s1.iterations <= 10, s1.iterations
            # a warm start pushes the iterate off its bounds (IPOPT's bound push), so the
            # objective is as close as the KKT tolerance makes it: the benchmark's agreement
            # criterion (AGREEMENT_RTOL, 1e-6 relative; measured 3e-7 for GEM-SMPC)
            _same(s0, s1, rel=AGREEMENT_RTOL)


def test_backends_agree_for_another_mmd_kernel(models):
    """GEM-SMPC with the energy kernel (φ(0) = 0, the constants differ from the Gaussian's):
    the configuration reaches both NLPs and the Rust and CasADi backends reach the same cold
    optimum from the same guess; the optimum differs from the Gaussian kernel's (the kernel
    changes the objective). One kernel here (the CasADi controller's construction dominates
    the time); every kernel and pair term agrees at the NLP level (tests/test_ocp.py)."""
    kernel = "energy"
    cfg = SMALL_PCE.with_(mmd_kernel=kernel, mmd_smoothing=0.05)
    r = make_controller("gem", models, cfg)
    c = make_controller("gem", models, cfg.with_(backend="casadi"))
    nlp = r.rust_nlp()
    assert (nlp.kernel, nlp.kernel_smoothing, nlp.bandwidth) == (kernel, 0.05, 2.5)
    x, ref = CASES[1]
    a = r.solve(x, ref, warm=False)
    _same(a, c.solve(x, ref, warm=False))
    g = make_controller("gem", models, SMALL_PCE).solve(x, ref, warm=False)
    assert g.success and abs(g.objective - a.objective) > 1e-3 * abs(g.objective)


@pytest.mark.parametrize("name", ["pc", "gem"])
def test_warm_start_reduces_iterations_along_a_closed_loop(models, name):
    eng = VirtualEngine()
    rng = np.random.default_rng(0)
    warm = make_controller(name, models, ROOMY)
    cold = make_controller(name, models, ROOMY.with_(warm_start="none"))
    x = np.array([7.0, 2.8, 2.4])
    it_w, it_c = [], []
    for _ in range(6):
        sw = warm.solve(x, 2.8)
        sc = cold.solve(x, 2.8)
        # warm starts must succeed; a GEM cold start may not (it is flagged, with fallback)
        assert sw.success and (sc.success or name == "gem")
        it_w.append(sw.iterations)
        it_c.append(sc.iterations)
        if name == "pc":  # one optimum; GEM's landscape has several local ones
            assert np.all(np.abs(sw.u0 - sc.u0) <= 1e-4 * (U_HI - U_LO))
        x, _ = eng.step(x, sw.u0, rng.standard_normal(2))
    assert sum(it_w[1:]) < sum(it_c[1:]), (it_w, it_c)


def _recording(solve, seen):
    """`solve` that first records the primal guess it is given."""

    def wrapped(v0, *args, **kwargs):
        seen.append(np.array(v0))
        return solve(v0, *args, **kwargs)

    return wrapped


@pytest.mark.parametrize("name", ["nmpc", "pc", "gem"])
def test_a_reference_change_moves_the_warm_plan_with_the_trim(models, name):
    # the warm guess after a reference change: inputs moved by Δu_trim, predicted states
    # (i >= 1) by Δx_ref, everything else as the previous plan (after its shift, if any);
    # with warm_retarget=False the plan as it was
    x = np.array([7.0, 2.8, 2.4])
    for retarget in (True, False):
        c = make_controller(name, models, ROOMY.with_(warm_retarget=retarget))
        first = c.solve(x, 2.8)
        assert first.success
        prev = c.warm_state()
        seen: list[np.ndarray] = []
        c.solver.solve = _recording(c.solver.solve, seen)
        sol = c.solve(x, 3.2)
        assert sol.success and seen
        base = prev.v if c.warm_mode == "reuse" else c._shift(prev.v, prev.lam_g, prev.lam_x)[0]
        old, new = c.trim(7.0, 2.8), c.trim(7.0, 3.2)
        expect = np.array(base, copy=True)
        if retarget:
            for key, sl in c.vsl.items():
                kind, _, step = key.rpartition("_")
                if kind == "u":
                    expect[sl] += new.u_trim - old.u_trim
                elif kind in ("x", "xbar") and int(step) >= 1:
                    expect[sl] += new.x_ref - old.x_ref
        np.testing.assert_allclose(seen[0], expect, rtol=0, atol=1e-12)
        # the same reference again: nothing moves
        seen.clear()
        prev = c.warm_state()
        c.solve(x, 3.2)
        base = prev.v if c.warm_mode == "reuse" else c._shift(prev.v, prev.lam_g, prev.lam_x)[0]
        np.testing.assert_allclose(seen[0], base, rtol=0, atol=1e-12)


def test_failure_falls_back_and_is_recorded(models):
    good = make_controller("nmpc", models)
    bad_cfg = ControllerConfig(ipopt=IpoptConfig(max_iter=1))
    c = make_controller("nmpc", models, bad_cfg)
    x, ref = CASES[1]
    sol = c.solve(x, ref)
    assert not sol.success and sol.fallback == "trim input"
    np.testing.assert_allclose(sol.u0, np.clip(c.trim_physical(7.0, ref)[1], U_LO, U_HI))
    # with a previous successful plan, its second input is applied
    ok = good.solve(x, ref)
    assert ok.success
    good.solver = RustNlpSolver(good.rust_nlp(), {"max_iter": 1})  # the same OCP, now failing
    sol2 = good.solve(x, ref, warm=False)
    assert not sol2.success and sol2.fallback == "previous plan, input 1"
    np.testing.assert_allclose(sol2.u0, np.clip(ok.u_plan[1], U_LO, U_HI))
    sol3 = good.solve(x, ref, warm=False)
    assert sol3.fallback == "previous plan, input 2"
    np.testing.assert_allclose(sol3.u0, np.clip(ok.u_plan[2], U_LO, U_HI))


def test_gem_cold_guess_starts_from_the_gain_template(models, rust):
    # "auto" is zero gains for both sample controllers (the measured best); the template is
    # an option, made at construction
    assert rust["gem"].cold_gains == "zero" and rust["pc"].cold_gains == "zero"
    assert rust["gem"].gain_template is None and rust["gem"].template_solution is None
    gem = make_controller("gem", models, ROOMY.with_(cold_gains="template"))
    assert gem.cold_gains == "template"
    assert gem.template_solution is not None and gem.template_solution.success
    x, ref = CASES[1]
    x_n = gem.norm.x_to_n(x)
    trim = gem.trim(7.0, ref)
    gem._nlp.set_parameters(**gem._params(x_n, trim))
    guess = gem._cold_guess(x_n, trim)
    names = [f"K_{i}" for i in range(1, gem.horizon)]
    assert sorted(gem.gain_template) == names
    for k in names:
        np.testing.assert_array_equal(guess[gem.vsl[k]], gem.gain_template[k])
        assert np.any(gem.gain_template[k] != 0.0)
    plain = make_controller("gem", models, ROOMY.with_(cold_gains="zero"))
    assert plain.gain_template is None
    plain._nlp.set_parameters(**plain._params(x_n, trim))
    guess0 = plain._cold_guess(x_n, trim)
    for k in names:
        np.testing.assert_array_equal(guess0[plain.vsl[k]], 0.0)
    # the template is what a cold solve of the same OCP from zero gains finds at that point
    imep = float(gem.norm.x_mean[1])
    x_t, _ = plain.trim_physical(7.0, imep)
    sol = plain.solve(x_t, (7.0, imep), warm=False)
    assert sol.success
    for k in names:
        np.testing.assert_allclose(plain._last_good.v[plain.vsl[k]], gem.gain_template[k])


def test_bad_arguments(models, rust):
    with pytest.raises(ValueError, match="controller"):
        make_controller("lqr", models)
    with pytest.raises(ValueError, match="x"):
        rust["nmpc"].solve(np.array([7.0, np.nan, 2.0]), 2.8)
    with pytest.raises(ValueError, match="reference"):
        rust["nmpc"].solve(np.array([7.0, 2.8, 2.0]), (7.0, 2.8, 1.0))
    with pytest.raises(ValueError, match="horizon"):
        make_controller("gem", models, ControllerConfig(horizon=0))
