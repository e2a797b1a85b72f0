"""The sound sample OCP (docs/method.md, "Expectations must be averages"): positive weights,
inputs as the plant applies them, plans whose objective agrees with a Monte Carlo evaluation
of the same policy, the predicted samples on `Solution`; and the paper's estimator still
showing the behaviour that motivated the change."""

from __future__ import annotations

import numpy as np
import pytest
from gemsmpc.controllers import ControllerConfig, IpoptConfig, make_controller
from gemsmpc.controllers.plan_check import check_plan, weighted_mmd2
from tinymodels import tiny_models

# (state, IMEP reference): near the set point and off it (as in test_controllers.py)
CASES = [
    (np.array([7.0, 2.8, 2.4]), 2.8),
    (np.array([9.5, 2.5, 1.8]), 3.2),
    (np.array([5.0, 3.6, 3.5]), 2.2),
]
ROOMY = ControllerConfig(ipopt=IpoptConfig(max_iter=1000))
PAPER = ROOMY.with_(pce_estimator="paper", input_saturation=0.0, covariance_jitter=0.0)


@pytest.fixture(scope="module")
def models():
    return tiny_models()


@pytest.fixture(scope="module")
def sound(models):
    return {name: make_controller(name, models, ROOMY) for name in ("pc", "gem")}


def _slack_penalty(c, v):
    return c.config.slack_penalty * float(np.sum(v[c.vsl["s"]]))


@pytest.mark.parametrize("name", ["pc", "gem"])
def test_plan_objective_agrees_with_monte_carlo(sound, name):
    """At cold optima of the default (sound) OCP, its objective agrees with 10,000 fresh draws
    of the same policy, inputs clipped as the plant clips them: within 10 % or 0.01 (the
    study's criterion); term by term the per-step estimates too. The check's own sum is the
    Rust objective without the slack penalty."""
    c = sound[name]
    for k, (x, ref) in enumerate(CASES):
        c.reset()
        sol = c.solve(x, ref)
        assert sol.success, sol.status
        chk = c.check_last_plan(10_000, seed=k)
        assert chk is not None and chk.kind == name and chk.n_draws == 10_000
        v = c._last_solve[0]
        assert chk.ocp_objective == pytest.approx(sol.objective - _slack_penalty(c, v), abs=1e-10)
        assert chk.agrees(0.10, 0.01), (chk.ocp_objective, chk.mc_objective)
        np.testing.assert_allclose(chk.ocp_terms, chk.mc_terms, rtol=0.25, atol=0.01)
        assert chk.min_weight >= 0.0
        assert 0.0 <= chk.u_out_share <= 1.0 and 0.0 <= chk.mc_u_out_share <= 1.0
        if name == "gem":
            assert np.all(chk.ocp_terms >= 0.0)  # a squared norm with weights >= 0


@pytest.mark.parametrize("kernel", ["energy", "laplacian"])
def test_plan_check_agrees_for_the_other_mmd_kernels(models, kernel):
    """The plan check evaluates the OCP's kernel: at cold optima of the sound GEM OCP with the
    energy or Laplacian kernel (default smoothing), its OCP side is the Rust objective (slack
    penalty excluded) and the objective agrees with 10,000 fresh draws as for the Gaussian
    (10 % or 0.01; term by term too); the product-rule MMD² with weights >= 0 summing to one
    is >= 0."""
    c = make_controller("gem", models, ROOMY.with_(mmd_kernel=kernel))
    assert c.rust_nlp().kernel == kernel
    for k, (x, ref) in enumerate(CASES):
        c.reset()
        sol = c.solve(x, ref)
        assert sol.success, sol.status
        chk = c.check_last_plan(10_000, seed=k)
        v = c._last_solve[0]
        assert chk.ocp_objective == pytest.approx(sol.objective - _slack_penalty(c, v), abs=1e-10)
        assert chk.agrees(0.10, 0.01), (chk.ocp_objective, chk.mc_objective)
        np.testing.assert_allclose(chk.ocp_terms, chk.mc_terms, rtol=0.25, atol=0.01)
        assert np.all(chk.ocp_terms >= 0.0)


def test_sharp_kernels_are_underestimated_by_the_rule(models):
    """Why the energy and Laplacian kernels are smoothed at δ = 0.2 h by default: nearly
    unsmoothed (ε = 0.02, a cone at d = 0), their expectations are not what the sample sets'
    low-degree rule integrates exactly, and the OCP's MMD² of steps >= 2 at its optimum lies
    well below the Monte Carlo value of the same plan (measured 0.78 of it), so the check
    does not confirm the objective; the same plan check with the default smoothing does
    (test above)."""
    c = make_controller("gem", models, ROOMY.with_(mmd_kernel="energy", mmd_smoothing=0.02))
    x, ref = CASES[0]
    sol = c.solve(x, ref)
    assert sol.success
    chk = c.check_last_plan(10_000, seed=0)
    assert chk.ocp_terms[0] == pytest.approx(chk.mc_terms[0], rel=0.10)
    assert chk.ocp_terms[1:].sum() < 0.85 * chk.mc_terms[1:].sum()
    assert not chk.agrees(0.10, 0.01)


def test_monte_carlo_check_is_deterministic_and_converges(sound):
    """Same seed, same numbers; the Monte Carlo value moves by little between seeds (its noise
    is far below the tolerance it is compared with)."""
    c = sound["gem"]
    x, ref = CASES[0]
    c.reset()
    assert c.check_last_plan() is None  # no solve since the reset
    c.solve(x, ref)
    a, b = c.check_last_plan(10_000, seed=3), c.check_last_plan(10_000, seed=3)
    assert a.mc_objective == b.mc_objective
    mcs = [c.check_last_plan(10_000, seed=s).mc_objective for s in range(4)]
    assert np.ptp(mcs) < 0.02 * abs(np.mean(mcs)) + 1e-3, mcs


def test_the_paper_estimator_still_misleads(models):
    """The paper's regression weights (negative mass) and unclipped sample inputs: the old
    behaviour stays reproducible as a named estimator, and the plan check shows why it is not
    the default: an objective below zero (impossible for an MMD²) that a Monte Carlo
    evaluation of the same policy does not confirm."""
    c = make_controller("gem", models, PAPER)
    assert c._sets.estimator == "paper" and c._sets.pair_term == "paper"
    assert c.rust_nlp().pair_term == "paper" and c.rust_nlp().saturation is None
    assert min(np.min(w) for w in c._sets.expectation_weights) < -0.1
    x, ref = CASES[0]
    sol = c.solve(x, ref)
    assert sol.success
    chk = c.check_last_plan(10_000, seed=0)
    assert chk.min_weight < 0.0
    assert chk.ocp_objective < 0.0 < chk.mc_objective
    assert not chk.agrees(0.25, 0.01)


def test_solution_exposes_the_predicted_samples(models, sound):
    """Shapes, units and consistency of `Solution.x_samples`, `u_samples`, `sample_weights`."""
    c = sound["gem"]
    x, ref = CASES[1]
    c.reset()
    sol = c.solve(x, ref)
    n = c.horizon
    sets = c._sets
    assert len(sol.x_samples) == n and len(sol.sample_weights) == n
    assert len(sol.u_samples) == n - 1
    sizes = [sets.z0.shape[0], *(z.shape[0] for z in sets.z)]
    for i in range(n):
        assert sol.x_samples[i].shape == (sizes[i], 3)
        assert sol.sample_weights[i].shape == (sizes[i],)
        w = sol.sample_weights[i]
        assert np.all(w >= 0) and w.sum() == pytest.approx(1.0, abs=1e-14)
    for i in range(n - 1):
        assert sol.u_samples[i].shape == (sizes[i + 1], 3)
    # physical units: the weighted means are the predicted means of the plan (x_mean rows
    # 1..N; rows 1..N-1 are the decision variables, matched to these means)
    for i in range(1, n + 1):
        np.testing.assert_allclose(
            sol.sample_weights[i - 1] @ sol.x_samples[i - 1], sol.x_mean[i], rtol=1e-6, atol=1e-6
        )
    # the sample inputs lie in the physical input box (saturated), around the planned input
    lo, hi = c.u_lo, c.u_hi
    for i in range(n - 1):
        u = sol.u_samples[i]
        assert np.all(u >= lo - 1e-9) and np.all(u <= hi + 1e-9)
        assert np.all(np.abs(sol.sample_weights[i + 1] @ u - sol.u_plan[i + 1]) < 0.2 * (hi - lo))
    # normalised twins: the NLP's own samples
    v = c._last_solve[0]
    np.testing.assert_allclose(c.norm.x_to_n(sol.x_samples[2]), c.rust_nlp().samples(v)[2])
    # the mean controllers plan no samples
    nm = make_controller("nmpc", models, ROOMY).solve(x, ref)
    assert nm.x_samples == () and nm.u_samples == () and nm.sample_weights == ()


def test_weighted_mmd_matches_the_rust_objective(sound):
    """The check's OCP-side MMD² is the Rust core's: the GEM objective minus the input terms
    and the slack penalty, for the product pair term (default) and the paper's."""
    c = sound["gem"]
    x, ref = CASES[0]
    c.reset()
    c.solve(x, ref)
    v, x_n, trim = c._last_solve
    chk = check_plan(c, v, x_n, trim.x_ref, trim.u_trim, n_draws=100, seed=0)
    f, _ = c.rust_nlp().eval_f_g(v)
    assert chk.ocp_terms.sum() + chk.ocp_inputs.sum() == pytest.approx(
        f - _slack_penalty(c, v), abs=1e-12
    )
    rng = np.random.default_rng(0)
    xs = rng.standard_normal((7, 3))
    a = rng.random(7)
    a /= a.sum()
    ref3 = rng.standard_normal(3)
    k = np.exp(-((xs[:, None] - xs[None]) ** 2).sum(-1) / (2 * 2.5**2))
    kr = np.exp(-((xs - ref3) ** 2).sum(-1) / (2 * 2.5**2))
    assert weighted_mmd2(xs, a, ref3, 2.5, "product") == pytest.approx(1 + a @ k @ a - 2 * a @ kr)
    paper = 1 + sum(a[j] * (k[j].sum() - 1) / 6 for j in range(7)) - 2 * a @ kr
    assert weighted_mmd2(xs, a, ref3, 2.5, "paper") == pytest.approx(paper)
    with pytest.raises(ValueError, match="pair_term"):
        weighted_mmd2(xs, a, ref3, 2.5, "u-statistic")
    # the other kernels, with their constants φ(0) = k(x, x) (energy 0, Laplacian 1)
    d2 = ((xs[:, None] - xs[None]) ** 2).sum(-1)
    dr2 = ((xs - ref3) ** 2).sum(-1)
    delta = 0.1 * 2.5
    for kernel, phi in (
        ("energy", lambda s: (delta - np.sqrt(s + delta**2)) / 2.5),
        ("laplacian", lambda s: np.exp(-(np.sqrt(s + delta**2) - delta) / 2.5)),
    ):
        k, kr, p0 = phi(d2), phi(dr2), phi(0.0)
        got = weighted_mmd2(xs, a, ref3, 2.5, "product", kernel, 0.1)
        assert got == pytest.approx(p0 + a @ k @ a - 2 * a @ kr)
        paper = p0 + sum(a[j] * (k[j].sum() - p0) / 6 for j in range(7)) - 2 * a @ kr
        assert weighted_mmd2(xs, a, ref3, 2.5, "paper", kernel, 0.1) == pytest.approx(paper)
    with pytest.raises(ValueError, match="n_draws"):
        check_plan(c, v, x_n, trim.x_ref, trim.u_trim, n_draws=1)


@pytest.mark.parametrize("name", ["pc", "gem"])
def test_plan_check_step_one_is_the_batch_pass(sound, name):
    """The check evaluates f̂ once at step 1 (every draw starts at (x₀, ũ₀)); its samples of
    x₁ equal the pass of all draws through f̂ and the decoder, from the same draws."""
    c = sound[name]
    x, ref = CASES[0]
    c.reset()
    c.solve(x, ref)
    v, x_n, trim = c._last_solve
    n = 500
    chk = check_plan(c, v, x_n, trim.x_ref, trim.u_trim, n_draws=n, seed=3, keep_draws=True)
    w = np.random.default_rng(3).standard_normal((n, c.n_w))  # the check's first draws
    net, res = c.networks, list(c.system.dims.residual)
    u0 = v[c.vsl["u_0"]]
    x1 = np.asarray(net.fhat.forward(np.tile(np.concatenate([x_n, u0]), (n, 1))))
    x1[:, res] += np.asarray(net.decoder.forward(np.column_stack([w, np.tile(x_n[res], (n, 1))])))
    np.testing.assert_allclose(chk.mc_samples[0], x1, rtol=1e-13, atol=1e-13)
    assert not np.array_equal(chk.mc_samples[0][0], chk.mc_samples[0][1])  # w differs by draw


def test_bad_sound_settings_are_named(models):
    for kw, match in (
        ({"pce_estimator": "nnls"}, "pce_estimator"),
        ({"input_saturation": 0.7}, "input_saturation"),
        ({"input_saturation": True}, "input_saturation"),
        ({"covariance_jitter": -1.0}, "covariance_jitter"),
    ):
        with pytest.raises(ValueError, match=match):
            ControllerConfig(**kw)
    # off switches are valid
    c = make_controller("pc", models, ROOMY.with_(input_saturation=0.0))
    assert c.rust_nlp().saturation is None


def _numpy_mc_mmd2(xs, x_ref, h, kernel, smoothing, shifts):
    """The numpy twin of the plan check's Monte Carlo MMD² (its code before the Rust core
    had it): pairs (j, j − s mod n) by np.roll, components summed in order."""
    from gemsmpc.nlp.ocp import mmd_kernel_values

    cols = [np.ascontiguousarray(xs[:, a]) for a in range(xs.shape[1])]
    pair = 0.0
    for s in range(1, shifts + 1):
        d2 = sum((c - np.roll(c, s)) ** 2 for c in cols)
        pair += float(mmd_kernel_values(kernel, d2, h, smoothing).mean())
    dr = sum((c - x_ref[a]) ** 2 for a, c in enumerate(cols))
    kr = float(mmd_kernel_values(kernel, dr, h, smoothing).mean())
    return float(mmd_kernel_values(kernel, 0.0, h, smoothing)) + pair / shifts - 2.0 * kr


@pytest.mark.parametrize("kernel", ["gaussian", "energy", "laplacian"])
def test_monte_carlo_mmd_is_its_numpy_twin(kernel):
    """plan_check._mc_mmd2 (the Rust core's estimator) against the numpy code it replaced, to
    rounding, on a skewed cloud near and far from the point; and its errors."""
    from gemsmpc import _core
    from gemsmpc.controllers.plan_check import SHIFTS, _mc_mmd2

    rng = np.random.default_rng(4)
    xs = rng.standard_normal((10_000, 3)) * [0.3, 1.0, 2.0] + rng.exponential(0.5, (10_000, 1))
    for x_ref in (np.zeros(3), np.array([1.5, -2.0, 0.7])):
        for h, eps in ((2.5, 0.2), (0.4, 0.05)):
            want = _numpy_mc_mmd2(xs, x_ref, h, kernel, eps, SHIFTS)
            assert _mc_mmd2(xs, x_ref, h, kernel, eps) == pytest.approx(want, rel=1e-12,
                                                                        abs=1e-14)
    with pytest.raises(ValueError, match="shifts"):
        _core.mc_mmd2_to_point(xs[:5], x_ref, kernel, 1.0, 0.2, 5)
    with pytest.raises(ValueError, match="x_ref"):
        _core.mc_mmd2_to_point(xs, x_ref[:2], kernel, 1.0, 0.2, 3)
    with pytest.raises(ValueError, match="NaN"):
        _core.mc_mmd2_to_point(np.full((4, 3), np.nan), x_ref, kernel, 1.0, 0.2, 3)
    with pytest.raises(ValueError, match="kernel"):
        _core.mc_mmd2_to_point(xs, x_ref, "cosine", 1.0, 0.2, 3)
    with pytest.raises(ValueError, match="C-contiguous"):
        _core.mc_mmd2_to_point(xs[:, ::-1][:, :3].T.T[:, ::2], x_ref[:2], kernel, 1.0, 0.2, 3)
