"""The Rust NLPs (gemsmpc._core.SampleOcp / MeanOcp) against an independent CasADi SX
formulation (gemsmpc.nlp.casadi_ref) and against central finite differences."""

from __future__ import annotations

import inspect
from dataclasses import dataclass

import numpy as np
import pytest
from gemsmpc._core import MeanOcp, Mlp, SampleOcp
from gemsmpc.nlp import casadi_ref as ocp_casadi
from gemsmpc.nlp import ocp, pce

X_BOX = np.array([[-1.0, 1.0], [-1.5, 1.5], [-np.inf, 2.0]])
U_BOX = np.array([[-2.0, 2.0], [-2.0, 2.0], [-2.0, 2.0]])


def random_mlp(dims: list[int], acts: list[str], seed: int) -> Mlp:
    rng = np.random.default_rng(seed)
    pairs = zip(dims[:-1], dims[1:], strict=True)
    ws = [rng.standard_normal((o, i)) * 1.5 / np.sqrt(i) for i, o in pairs]
    bs = [0.3 * rng.standard_normal(o) for o in dims[1:]]
    return Mlp(ws, bs, acts)


def hermite_basis(z: np.ndarray, degree: int) -> np.ndarray:
    """Probabilists' Hermite polynomials He_n/sqrt(n!) tensorised, total degree <= degree."""
    n, d = z.shape
    he = [np.ones_like(z), z]
    for k in range(1, degree):
        he.append(z * he[k] - k * he[k - 1])
    he = [h / np.sqrt(float(np.prod(range(1, k + 1)))) for k, h in enumerate(he)]
    cols = []

    def rec(prefix: list[int], left: int) -> None:
        if len(prefix) == d:
            cols.append(np.prod([he[a][:, i] for i, a in enumerate(prefix)], axis=0))
            return
        for a in range(left + 1):
            rec([*prefix, a], left - a)

    rec([], degree)
    return np.stack(cols, axis=1)


def ridge_projection(z: np.ndarray, degree: int, lam: float = 1e-3) -> np.ndarray:
    phi = hermite_basis(z, degree)
    return np.linalg.solve(phi.T @ phi + lam * np.eye(phi.shape[1]), phi.T)


@dataclass
class Sets:
    z0: np.ndarray
    A0: np.ndarray
    z: list[np.ndarray]
    A: list[np.ndarray]


def sample_sets(horizon: int, n0: int, n: int, seed: int) -> Sets:
    rng = np.random.default_rng(seed)
    z0 = rng.standard_normal((n0, 2))
    z = [rng.standard_normal((n, 5)) for _ in range(horizon - 1)]
    return Sets(z0, ridge_projection(z0, 2), z, [ridge_projection(zi, 1) for zi in z])


def sym(rng: np.random.Generator, diag: float) -> np.ndarray:
    a = 0.3 * rng.standard_normal((3, 3))
    return a + a.T + diag * np.eye(3)


@pytest.fixture(scope="module")
def models() -> tuple[Mlp, Mlp]:
    return (
        random_mlp([6, 5, 4, 3], ["tanh", "tanh", "identity"], 1),
        random_mlp([4, 4, 2], ["softplus", "identity"], 2),
    )


def settings(seed: int, covariance: str) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "x_box": X_BOX,
        "u_box": U_BOX,
        "eps_x": 0.7,
        "eps_u": 0.8,
        "rho": 1.7,
        "bandwidth": 1.3,
        "covariance": covariance,
        "frobenius_weight": 3.0,
        "q": sym(rng, 2.0),
        "r": sym(rng, 1.0),
        "q_t": sym(rng, 3.0),
    }


def random_point(o: SampleOcp | MeanOcp, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    v = 0.5 * rng.standard_normal(o.n_vars())
    for name, sl in o.layout().items():
        if name.startswith("L_"):
            seg = v[sl]
            seg[[0, 2, 5]] = np.abs(seg[[0, 2, 5]]) + 0.1
            v[sl] = seg
        if name == "s":
            v[sl] = np.abs(v[sl])
    return v


def dense(rows: np.ndarray, cols: np.ndarray, vals: np.ndarray, shape) -> np.ndarray:
    d = np.zeros(shape)
    d[rows, cols] = vals
    return d


def rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max(initial=0.0) / max(1.0, np.abs(b).max(initial=0.0)))


def compare(o, ref: ocp_casadi.CasadiNlp, p: np.ndarray, v: np.ndarray, seed: int) -> None:
    rng = np.random.default_rng(seed)
    sigma = 0.5 + rng.random()
    lam = rng.standard_normal(o.n_cons())
    f, g, grad, jac, hess = o.eval_all(v, sigma, lam)
    rf, rg, rgrad, rjac, rhess = ref.evaluate(v, p, sigma, lam)
    nv, ng = o.n_vars(), o.n_cons()
    assert abs(f - rf) <= 1e-9 * max(1.0, abs(rf))
    assert rel(g, rg) <= 1e-9
    assert rel(grad, rgrad) <= 1e-9
    jr, jc = o.jac_sparsity()
    assert rel(dense(jr, jc, jac, (ng, nv)), rjac) <= 1e-9
    # The pattern is exact: CasADi's structural nonzeros at this point are all listed.
    listed = np.zeros((ng, nv), dtype=bool)
    listed[jr, jc] = True
    assert not np.any((np.abs(rjac) > 0) & ~listed)
    hr, hc = o.hess_sparsity()
    assert np.all(hr >= hc)
    assert rel(dense(hr, hc, hess, (nv, nv)), np.tril(rhess)) <= 1e-9
    hl = np.zeros((nv, nv), dtype=bool)
    hl[hr, hc] = True
    assert not np.any((np.abs(np.tril(rhess)) > 0) & ~hl)
    lbx, ubx, lbg, ubg = o.bounds()
    np.testing.assert_array_equal(lbx, ref.lbx)
    np.testing.assert_array_equal(ubx, ref.ubx)
    np.testing.assert_array_equal(lbg, ref.lbg)
    np.testing.assert_array_equal(ubg, ref.ubg)
    assert [tuple(x) for x in o.var_layout()] == ref.var_layout
    assert [tuple(x) for x in o.con_layout()] == ref.con_layout


@pytest.mark.parametrize("kind", ["gem", "pc"])
@pytest.mark.parametrize("covariance", ["equality", "frobenius"])
def test_sample_ocp_matches_casadi(models, kind: str, covariance: str) -> None:
    fhat, dec = models
    sets = sample_sets(3, 6, 8, 11)
    kw = settings(12, covariance)
    o = ocp.sample_ocp(kind, fhat, dec, sets, **kw)
    ref = ocp_casadi.sample_nlp(kind, fhat, dec, sets, **kw)
    x0, xr, ut = np.array([0.2, -0.1, 0.3]), np.array([0.0, 0.2, -0.1]), np.array([0.1, 0, 0.2])
    o.set_parameters(x0, xr, ut)
    p = ref.parameters(x0, xr, ut)
    for seed in (13, 14):
        compare(o, ref, p, random_point(o, seed), seed)


@pytest.mark.parametrize("kernel", ocp.MMD_KERNELS)
@pytest.mark.parametrize("pair_term", ["paper", "product"])
def test_every_mmd_kernel_matches_casadi(models, kernel: str, pair_term: str) -> None:
    """The GEM NLP with each MMD kernel and pair term: the same values, gradient, Jacobian and
    Hessian of the Lagrangian in Rust and in the CasADi reference, at a random point and at
    one where a sample of step 1 sits on x_ref (where the unsmoothed energy and Laplacian
    kernels would have no Hessian)."""
    fhat, dec = models
    sets = sample_sets(3, 6, 8, 71)
    kw = settings(72, "equality") | {
        "kernel": kernel,
        "kernel_smoothing": 0.05,
        "pair_term": pair_term,
    }
    o = ocp.sample_ocp("gem", fhat, dec, sets, **kw)
    ref = ocp_casadi.sample_nlp("gem", fhat, dec, sets, **kw)
    assert (o.kernel, o.bandwidth, o.kernel_smoothing) == (kernel, 1.3, 0.05)
    assert o.pair_term == pair_term
    x0, ut = np.array([0.2, -0.1, 0.3]), np.array([0.1, 0, 0.2])
    v = random_point(o, 73)
    o.set_parameters(x0, np.zeros(3), ut)
    xr = o.samples(v)[0][2].copy()
    o.set_parameters(x0, xr, ut)
    p = ref.parameters(x0, xr, ut)
    compare(o, ref, p, v, 74)
    compare(o, ref, p, random_point(o, 75), 76)


@pytest.mark.parametrize("kernel", ["energy", "laplacian"])
def test_mmd_kernel_finite_differences(models, kernel: str) -> None:
    fhat, dec = models
    kw = settings(34, "equality") | {"kernel": kernel, "pair_term": "product"}
    o = ocp.sample_ocp("gem", fhat, dec, sample_sets(3, 5, 7, 35), **kw)
    o.set_parameters(np.array([0.1, 0.2, -0.1]), np.zeros(3), np.array([0.1, 0.0, 0.0]))
    fd_check(o, random_point(o, 36), 37)


def test_mmd_kernel_names_and_smoothing_are_checked(models) -> None:
    """An unknown kernel name or a smoothing <= 0 is a ValueError naming the argument, at the
    binding (directly and through the typed constructor) and in the CasADi reference."""
    fhat, dec = models
    sets = sample_sets(2, 5, 7, 62)
    box = {"x_box": X_BOX, "u_box": U_BOX}
    for build in (ocp.sample_ocp, ocp_casadi.sample_nlp):
        with pytest.raises(ValueError, match="kernel: expected .*'energy'.* got .rbf."):
            build("gem", fhat, dec, sets, kernel="rbf", **box)  # type: ignore[arg-type]
        for bad in (0.0, -0.1, np.inf):
            with pytest.raises(ValueError, match="kernel_smoothing"):
                build("gem", fhat, dec, sets, kernel="energy", kernel_smoothing=bad, **box)
    z = [np.asarray(zi) for zi in sets.z]
    a = [np.asarray(ai) for ai in sets.A]
    args = ("gem", fhat, dec, sets.z0, sets.A0, z, a, *(X_BOX.T.copy()), *(U_BOX.T.copy()))
    with pytest.raises(ValueError, match="kernel"):
        SampleOcp(*args, kernel="Laplacian")
    assert SampleOcp(*args).kernel == "gaussian"
    with pytest.raises(ValueError, match="kernel"):
        ocp.mmd_kernel_values("rbf", 1.0, 2.5)


def test_mmd_kernel_values_closed_forms() -> None:
    """The numpy twin of the core's kernels (used by the plan check) at a few distances."""
    s = np.array([0.0, 0.3, 4.0])
    h, eps = 2.0, 0.1
    r = np.sqrt(s + (eps * h) ** 2)
    np.testing.assert_allclose(ocp.mmd_kernel_values("gaussian", s, h, eps), np.exp(-s / 8))
    np.testing.assert_allclose(ocp.mmd_kernel_values("energy", s, h, eps), (0.2 - r) / h)
    lap = ocp.mmd_kernel_values("laplacian", s, h, eps)
    np.testing.assert_allclose(lap, np.exp(-(r - 0.2) / h))
    assert ocp.MMD_KERNELS == ("gaussian", "energy", "laplacian")


def cubature_sets(horizon: int, seed: int) -> pce.SampleSets:
    """The default ("cubature") estimator's sets at small degrees (fast CasADi graphs)."""
    s = pce.PceSettings(degree0=1, weights0=(1.0, 0.3), degree=1, weights=(1.0, 0.3))
    return pce.build_sample_sets(s, horizon=horizon, seed=seed)


def large_gains(o: SampleOcp, v: np.ndarray) -> np.ndarray:
    """v with the gains and feed-forward inputs of steps >= 1 scaled up, so that many sample
    inputs reach the saturation's transitions and beyond."""
    v = v.copy()
    for name, sl in o.layout().items():
        if name.startswith("K_") or (name.startswith("u_") and name != "u_0"):
            v[sl] *= 3.0
    return v


@pytest.mark.parametrize("kind", ["gem", "pc"])
@pytest.mark.parametrize("covariance", ["equality", "frobenius"])
def test_sound_sample_ocp_matches_casadi(models, kind: str, covariance: str) -> None:
    """The sound formulation (cubature weights, product pair term, saturated sample inputs)
    has the same values and derivatives in Rust and in the CasADi reference."""
    fhat, dec = models
    sets = cubature_sets(3, 21)
    assert sets.pair_term == "product"
    kw = settings(22, covariance) | {"saturation": np.array([0.5, 0.4, 0.6]), "jitter": 0.01}
    o = ocp.sample_ocp(kind, fhat, dec, sets, **kw)
    ref = ocp_casadi.sample_nlp(kind, fhat, dec, sets, **kw)
    assert o.pair_term == "product" and o.jitter == 0.01
    np.testing.assert_array_equal(o.saturation, kw["saturation"])
    x0, xr, ut = np.array([0.2, -0.1, 0.3]), np.array([0.0, 0.2, -0.1]), np.array([0.1, 0, 0.2])
    o.set_parameters(x0, xr, ut)
    p = ref.parameters(x0, xr, ut)
    for seed in (23, 24):
        v = large_gains(o, random_point(o, seed))
        u = np.concatenate(o.sample_inputs(v))
        clipped = np.isin(u, U_BOX.ravel())
        inside = (u > U_BOX[:, 0] + kw["saturation"]) & (u < U_BOX[:, 1] - kw["saturation"])
        assert clipped.mean() > 0.05 and (~clipped & ~inside).mean() > 0.05
        compare(o, ref, p, v, seed)


@pytest.mark.parametrize(
    ("rust", "reference"),
    [(ocp.sample_ocp, ocp_casadi.sample_nlp), (ocp.mean_ocp, ocp_casadi.mean_nlp)],
)
def test_reference_takes_the_same_arguments(rust, reference) -> None:
    """The reference repeats the signature of the Rust constructor on purpose (callers pass
    one set of keywords to either): names, order, kinds and defaults must agree."""
    assert list(inspect.signature(reference).parameters.values()) == list(
        inspect.signature(rust).parameters.values()
    )


def test_mean_ocp_matches_casadi(models) -> None:
    fhat, _ = models
    kw = settings(20, "equality")
    del kw["eps_x"], kw["eps_u"], kw["bandwidth"], kw["covariance"], kw["frobenius_weight"]
    ra, rb = np.array([0.1, -0.2]), np.array([[0.3, 0.1], [-0.2, 0.4]])
    o = ocp.mean_ocp(fhat, 4, residual_a=ra, residual_b=rb, **kw)
    ref = ocp_casadi.mean_nlp(fhat, 4, residual_a=ra, residual_b=rb, **kw)
    rng = np.random.default_rng(21)
    x0, xr, ut = rng.standard_normal((3, 3)) * 0.4
    bo = 0.1 * rng.random((3, 12))
    o.set_parameters(x0, xr, ut, bo)
    p = ref.parameters(x0, xr, ut, bo)
    for seed in (22, 23):
        compare(o, ref, p, random_point(o, seed), seed)


def fd_check(o, v: np.ndarray, seed: int) -> None:
    rng = np.random.default_rng(seed)
    sigma, lam = 0.9, rng.standard_normal(o.n_cons())
    nv, ng = o.n_vars(), o.n_cons()
    grad, jac = o.eval_grad_jac(v)
    jd = dense(*o.jac_sparsity(), jac, (ng, nv))
    h = 1e-6
    fdg, fdj = np.zeros(nv), np.zeros((ng, nv))
    fdh = np.zeros((nv, nv))

    def lag_grad(x: np.ndarray) -> np.ndarray:
        gr, jv = o.eval_grad_jac(x)
        return sigma * gr + dense(*o.jac_sparsity(), jv, (ng, nv)).T @ lam

    for k in range(nv):
        e = np.zeros(nv)
        e[k] = h
        fp, gp = o.eval_f_g(v + e)
        fm, gm = o.eval_f_g(v - e)
        fdg[k] = (fp - fm) / (2 * h)
        fdj[:, k] = (gp - gm) / (2 * h)
        fdh[:, k] = (lag_grad(v + e) - lag_grad(v - e)) / (2 * h)
    assert rel(grad, fdg) < 1e-6
    assert rel(jd, fdj) < 1e-6
    hd = dense(*o.hess_sparsity(), o.eval_hess(v, sigma, lam), (nv, nv))
    hd = hd + np.tril(hd, -1).T
    assert rel(hd, fdh) < 1e-6


@pytest.mark.parametrize("kind", ["gem", "pc"])
def test_sample_ocp_finite_differences(models, kind: str) -> None:
    fhat, dec = models
    o = ocp.sample_ocp(kind, fhat, dec, sample_sets(3, 5, 7, 30), **settings(31, "frobenius"))
    o.set_parameters(np.array([0.1, 0.2, -0.1]), np.zeros(3), np.array([0.1, 0.0, 0.0]))
    fd_check(o, random_point(o, 32), 33)


def test_mean_ocp_finite_differences(models) -> None:
    fhat, _ = models
    o = ocp.mean_ocp(fhat, 3, x_box=X_BOX, u_box=U_BOX, residual_a=[0.1, 0.0])
    o.set_parameters(np.zeros(3), np.ones(3) * 0.1, np.zeros(3), np.full((2, 12), 0.05))
    fd_check(o, random_point(o, 40), 41)


def test_layout_moments_and_samples(models) -> None:
    fhat, dec = models
    o = ocp.sample_ocp("gem", fhat, dec, sample_sets(4, 5, 7, 50), x_box=X_BOX, u_box=U_BOX)
    assert o.n_vars() == 3 + 21 * 3 + 6 and o.n_cons() == 21 * 3 and o.horizon == 4
    v = random_point(o, 51)
    lm = ocp.tri_to_mat(v[o.layout()["L_2"]])
    assert np.allclose(np.triu(lm, 1), 0.0)
    np.testing.assert_array_equal(ocp.mat_to_tri(lm), v[o.layout()["L_2"]])
    mean, cov = o.terminal_moments(v)
    assert mean.shape == (3,) and cov.shape == (3, 3) and np.allclose(cov, cov.T)
    smp = o.samples(v)
    assert [s.shape for s in smp] == [(5, 3), (7, 3), (7, 3), (7, 3)]
    a3 = sample_sets(4, 5, 7, 50).A[2]
    assert np.allclose(mean, a3[0] @ smp[3])


def test_bad_inputs_raise_value_errors(models) -> None:
    fhat, dec = models
    sets = sample_sets(3, 5, 7, 60)
    o = ocp.sample_ocp("pc", fhat, dec, sets, x_box=X_BOX, u_box=U_BOX)
    v = random_point(o, 61)
    with pytest.raises(ValueError, match="v: expected shape"):
        o.eval_f_g(v[:-1])
    with pytest.raises(ValueError, match="float64"):
        o.eval_f_g(v.astype(np.float32))
    with pytest.raises(ValueError, match="C-contiguous"):
        o.eval_f_g(np.repeat(v, 2)[::2])
    with pytest.raises(ValueError, match="lam"):
        o.eval_hess(v, 1.0, np.zeros(3))
    bad = v.copy()
    bad[0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        o.eval_f_g(bad)
    with pytest.raises(ValueError, match="kind"):
        ocp.sample_ocp("lqr", fhat, dec, sets, x_box=X_BOX, u_box=U_BOX)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="covariance"):
        ocp.sample_ocp("gem", fhat, dec, sets, x_box=X_BOX, u_box=U_BOX, covariance="x")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="prediction model"):
        ocp.sample_ocp("gem", dec, dec, sets, x_box=X_BOX, u_box=U_BOX)
    with pytest.raises(ValueError, match="symmetric"):
        ocp.sample_ocp("gem", fhat, dec, sets, x_box=X_BOX, u_box=U_BOX, q=np.triu(np.ones((3, 3))))
    with pytest.raises(ValueError, match="x0"):
        o.set_parameters(np.zeros(2), np.zeros(3), np.zeros(3))
    m = ocp.mean_ocp(fhat, 3, x_box=X_BOX, u_box=U_BOX)
    with pytest.raises(ValueError, match="backoffs"):
        m.set_parameters(np.zeros(3), np.zeros(3), np.zeros(3), np.zeros((3, 12)))
    with pytest.raises(ValueError, match="eps"):
        ocp.kappa(0.0)


def test_parameters_change_the_values(models) -> None:
    fhat, dec = models
    o = ocp.sample_ocp("gem", fhat, dec, sample_sets(3, 5, 7, 70), x_box=X_BOX, u_box=U_BOX)
    v = random_point(o, 71)
    f1, _ = o.eval_f_g(v)
    o.set_parameters(np.full(3, 0.3), np.zeros(3), np.zeros(3))
    f2, _ = o.eval_f_g(v)
    assert f1 != f2
    np.testing.assert_array_equal(o.parameters()[0], np.full(3, 0.3))
