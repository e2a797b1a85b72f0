"""Tests of gemsmpc.nlp.pce: basis, multi-indices, projection matrix, moments, sample sets."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from gemsmpc import _core
from gemsmpc.nlp import cubature, pce
from numpy.polynomial import hermite_e


def tensor_gauss_hermite(dim: int, q: int) -> tuple[np.ndarray, np.ndarray]:
    """Tensor probabilists' Gauss-Hermite rule, weights normalised to sum 1 (N(0, I))."""
    x, w = hermite_e.hermegauss(q)
    w = w / w.sum()
    nodes = np.array(list(itertools.product(x, repeat=dim)))
    weights = np.array([np.prod(c) for c in itertools.product(w, repeat=dim)])
    return nodes, weights


def literal_a(z, idx, lam, weights):
    """A as printed in eq. ls_solution, with Gamma peak-normalised, via numpy."""
    phi = pce.basis(z, idx)
    g2 = np.exp(-np.sum(z**2, axis=1))  # Gamma^T Gamma
    w = np.asarray(weights)[idx.sum(axis=1)]
    m = lam * phi.T @ (g2[:, None] * phi) + np.diag(w**2)
    return np.linalg.solve(m, lam * phi.T * g2[None, :])


# --- multi-indices and basis -------------------------------------------------------------


def test_multi_index_order_dim2_degree2():
    idx = pce.multi_indices(2, 2)
    assert idx.dtype == np.int64
    assert idx.tolist() == [[0, 0], [1, 0], [0, 1], [2, 0], [1, 1], [0, 2]]


@pytest.mark.parametrize("dim", [1, 2, 3, 5])
@pytest.mark.parametrize("degree", [0, 1, 2, 3, 4])
def test_multi_index_count_and_grading(dim, degree):
    idx = pce.multi_indices(dim, degree)
    assert idx.shape == (math.comb(dim + degree, degree), dim)
    tot = idx.sum(axis=1)
    assert np.all(np.diff(tot) >= 0) and tot.max() == degree and np.all(idx >= 0)
    assert idx[0].tolist() == [0] * dim
    assert len({tuple(r) for r in idx}) == len(idx)
    for d in range(degree + 1):
        rows = [tuple(r) for r in idx[tot == d]]
        assert rows == sorted(rows, reverse=True)  # descending lexicographic
        assert len(rows) == math.comb(dim + d - 1, d)


def test_default_sizes():
    assert pce.multi_indices(2, 3).shape == (10, 2)
    assert pce.multi_indices(5, 2).shape == (21, 5)


def test_basis_matches_hermite_e():
    rng = np.random.default_rng(3)
    z = rng.standard_normal((7, 3))
    idx = pce.multi_indices(3, 4)
    phi = pce.basis(z, idx)
    assert phi.shape == (7, len(idx))
    expect = np.ones_like(phi)
    for k, alpha in enumerate(idx):
        for i, a in enumerate(alpha):
            coef = np.zeros(a + 1)
            coef[a] = 1.0
            expect[:, k] *= hermite_e.hermeval(z[:, i], coef) / math.sqrt(math.factorial(a))
    np.testing.assert_allclose(phi, expect, rtol=1e-13, atol=1e-13)
    # Any memory layout through the Python wrapper (it copies to C order).
    np.testing.assert_array_equal(pce.basis(np.asfortranarray(z), idx), phi)
    np.testing.assert_array_equal(pce.basis(z[::-1][::-1], idx[:, :].tolist()), phi)


@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("degree", [1, 2, 3, 4])
def test_basis_orthonormal_under_quadrature(dim, degree):
    # q points integrate degree 2q - 1 exactly; products reach 2 * degree per variable.
    nodes, weights = tensor_gauss_hermite(dim, degree + 1)
    phi = pce.basis(nodes, pce.multi_indices(dim, degree))
    gram = phi.T @ (weights[:, None] * phi)
    assert np.max(np.abs(gram - np.eye(len(gram)))) <= 1e-12


# --- projection matrix -------------------------------------------------------------------

CASES = [
    # dim, degree, n, lam, weights       (P vs n)
    (2, 3, 20, 200.0, (1.0, 0.3, 0.1, 0.03)),  # step-0 default, P = 10 < n
    (5, 2, 45, 2000.0, (1.0, 0.3, 0.1)),  # steps >= 1 default, P = 21 < n
    (5, 2, 12, 2000.0, (1.0, 0.3, 0.1)),  # P = 21 > n
    (2, 3, 6, 5.0, (1.0, 0.5, 0.2, 0.1)),  # P = 10 > n
    (3, 2, 10, 1.0, (2.0, 1.0, 0.5)),  # P = n
]


@pytest.mark.parametrize("dim,degree,n,lam,weights", CASES)
@pytest.mark.parametrize("method", ["auto", "direct", "woodbury"])
def test_projection_equals_numpy_formula(dim, degree, n, lam, weights, method):
    z = np.random.default_rng(n + dim).standard_normal((n, dim))
    idx = pce.multi_indices(dim, degree)
    a = pce.projection_matrix(z, idx, lam, weights, method)
    assert a.shape == (len(idx), n)
    ref = literal_a(z, idx, lam, weights)
    assert np.max(np.abs(a - ref)) <= 1e-10 * max(1.0, np.max(np.abs(ref)))


@pytest.mark.parametrize("dim,degree,n,lam,weights", CASES)
def test_woodbury_equals_direct_and_paper_identity(dim, degree, n, lam, weights):
    z = np.random.default_rng(7 * n + dim).standard_normal((n, dim))
    idx = pce.multi_indices(dim, degree)
    a_d = pce.projection_matrix(z, idx, lam, weights, "direct")
    a_w = pce.projection_matrix(z, idx, lam, weights, "woodbury")
    # Measured: <= 2e-11 (Woodbury with P < n is the less accurate one: cond ~1e4 at step 0).
    assert np.max(np.abs(a_d - a_w)) <= 1e-10 * max(1.0, np.max(np.abs(a_d)))
    # The paper's printed Woodbury form of the inverse, evaluated literally.
    phi = pce.basis(z, idx)
    g = np.diag(np.exp(-0.5 * np.sum(z**2, axis=1)))
    w2inv = np.diag(1.0 / np.asarray(weights)[idx.sum(axis=1)] ** 2)
    inner = np.eye(n) + lam * g @ phi @ w2inv @ phi.T @ g
    minv = w2inv - lam * w2inv @ phi.T @ g @ np.linalg.solve(inner, g @ phi @ w2inv)
    a_paper = minv @ (lam * phi.T @ g @ g)
    assert np.max(np.abs(a_paper - a_d)) <= 1e-10 * max(1.0, np.max(np.abs(a_d)))


def test_projection_exact_identity_on_span():
    """A Phi = I - M^-1 W^2 exactly (M = lam Phi^T G^2 Phi + W^2): the bias is the ridge term."""
    dim, degree, n, lam, weights = 5, 2, 45, 2000.0, (1.0, 0.3, 0.1)
    z = np.random.default_rng(11).standard_normal((n, dim))
    idx = pce.multi_indices(dim, degree)
    phi = pce.basis(z, idx)
    a = pce.projection_matrix(z, idx, lam, weights)
    g2 = np.exp(-np.sum(z**2, axis=1))
    w2 = np.diag(np.asarray(weights)[idx.sum(axis=1)] ** 2)
    m = lam * phi.T @ (g2[:, None] * phi) + w2
    np.testing.assert_allclose(a @ phi, np.eye(len(idx)) - np.linalg.solve(m, w2), atol=1e-10)


@pytest.mark.parametrize("dim,degree,n", [(1, 4, 8), (2, 3, 20), (3, 2, 30), (5, 2, 45)])
def test_projection_recovers_polynomial_in_span(dim, degree, n):
    """With W -> 0 (weights 1e-9) and n >= P, the projection is unregularised weighted least
    squares, which reproduces any polynomial of the span; measured error ~1e-8 or better."""
    rng = np.random.default_rng(dim * 100 + degree)
    z = rng.standard_normal((n, dim))
    idx = pce.multi_indices(dim, degree)
    coef = rng.standard_normal((len(idx), 3))
    nu = pce.basis(z, idx) @ coef
    a = pce.projection_matrix(z, idx, 1.0, [1e-9] * (degree + 1))
    np.testing.assert_allclose(a @ nu, coef, atol=1e-8)


def test_mean_covariance_equal_quadrature_moments():
    # f: R^2 -> R^2, polynomial of total degree 3, inside the degree-3 span.
    def f(z):
        z1, z2 = z[:, 0], z[:, 1]
        return np.stack([1.0 + 2.0 * z1 + z1 * z2 - 0.5 * z2**3, z1**2 - 0.5 * z2 + 3.0], axis=1)

    nodes, weights = tensor_gauss_hermite(2, 8)  # exact to degree 15 >= 6
    fq = f(nodes)
    mean_q = weights @ fq
    cov_q = (fq - mean_q).T @ (weights[:, None] * (fq - mean_q))
    idx = pce.multi_indices(2, 3)
    coeffs = pce.basis(nodes, idx).T @ (weights[:, None] * fq)  # Galerkin projection
    np.testing.assert_allclose(pce.mean(coeffs), mean_q, atol=1e-12)
    np.testing.assert_allclose(pce.covariance(coeffs), cov_q, atol=1e-12)
    np.testing.assert_allclose(mean_q, [1.0, 4.0], atol=1e-12)
    # The same moments from sampled data through the (nearly unregularised) projection.
    z = np.random.default_rng(5).standard_normal((20, 2))
    c_ls = pce.projection_matrix(z, idx, 1.0, [1e-9] * 4) @ f(z)
    np.testing.assert_allclose(pce.mean(c_ls), mean_q, atol=1e-8)
    np.testing.assert_allclose(pce.covariance(c_ls), cov_q, atol=1e-7)


def test_mean_covariance_shapes():
    c = np.arange(6.0).reshape(3, 2)
    assert pce.mean(c).tolist() == [0.0, 1.0]
    np.testing.assert_array_equal(pce.covariance(c), c[1:].T @ c[1:])
    assert pce.covariance(np.array([1.0, 2.0, 3.0])).shape == (1, 1)


# --- bad input ---------------------------------------------------------------------------


def test_bad_inputs_raise_value_error():
    z = np.random.default_rng(0).standard_normal((10, 2))
    idx = pce.multi_indices(2, 2)
    w = (1.0, 0.3, 0.1)
    bad = [
        lambda: pce.projection_matrix(z, idx, 0.0, w),
        lambda: pce.projection_matrix(z, idx, -1.0, w),
        lambda: pce.projection_matrix(z, idx, np.nan, w),
        lambda: pce.projection_matrix(z, idx, "big", w),
        lambda: pce.projection_matrix(z, idx, 1.0, (1.0, 0.3)),
        lambda: pce.projection_matrix(z, idx, 1.0, (1.0, 0.3, 0.0)),
        lambda: pce.projection_matrix(z, idx, 1.0, (1.0, 0.3, np.inf)),
        lambda: pce.projection_matrix(z, idx, 1.0, w, "cholesky"),
        lambda: pce.projection_matrix(z[:, :1], idx, 1.0, w),
        lambda: pce.projection_matrix(z[0], idx, 1.0, w),
        lambda: pce.projection_matrix(np.where(z > 1, np.nan, z), idx, 1.0, w),
        lambda: pce.projection_matrix(z[:0], idx, 1.0, w),
        lambda: pce.basis(z, -idx),
        lambda: pce.basis(z, idx.astype(float)),
        lambda: pce.basis(z, idx[:0]),
        lambda: pce.basis(z, idx[0]),
        lambda: pce.multi_indices(0, 2),
        lambda: pce.multi_indices(2, -1),
        lambda: pce.multi_indices(60, 60),
        lambda: pce.mean(np.zeros((0, 2))),
        lambda: pce.covariance([[np.nan]]),
        # The binding itself: non-contiguous views and unknown methods.
        lambda: _core.pce_basis(np.asfortranarray(z), idx),
        lambda: _core.pce_projection_matrix(z, idx, 1.0, np.array(w), "qr"),
    ]
    for i, call in enumerate(bad):
        with pytest.raises(ValueError):
            call()
            pytest.fail(f"case {i} did not raise")


def test_overflow_is_arithmetic_error():
    with pytest.raises(ArithmeticError):
        pce.basis(np.array([[1e200, 0.0]]), pce.multi_indices(2, 3))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"lam": 0.0},
        {"lam0": -1.0},
        {"weights": (1.0, 0.3)},
        {"weights0": (1.0, 0.3, 0.1, -0.03)},
        {"n_draws": 0},
        {"n_w": 0},
        {"degree": 1.5},
        {"method": "lu"},
    ],
)
def test_settings_validation(kwargs):
    with pytest.raises(ValueError):
        pce.PceSettings(**kwargs)


def test_build_sample_sets_validation():
    with pytest.raises(ValueError):
        pce.build_sample_sets(horizon=0)
    with pytest.raises(ValueError):
        pce.build_sample_sets(seed=-1)


# --- sample sets -------------------------------------------------------------------------


PAPER = pce.PceSettings(estimator="paper")


def test_paper_sample_sets_shapes_and_reproducibility():
    """The "paper" estimator: the paper's random draws and ridge projection, as before."""
    s = PAPER
    assert (s.dim0, s.dim) == (2, 5)
    a = pce.build_sample_sets(s, horizon=4, seed=20250101)
    b = pce.build_sample_sets(s, horizon=4, seed=20250101)
    c = pce.build_sample_sets(s, horizon=4, seed=1)
    assert a.z0.shape == (20, 2) and a.A0.shape == (10, 20)
    assert len(a.z) == len(a.A) == 3
    assert all(zi.shape == (45, 5) for zi in a.z)
    assert all(ai.shape == (21, 45) for ai in a.A)
    assert a.indices0.shape == (10, 2) and a.indices.shape == (21, 5)
    for x, y in zip([a.z0, a.A0, *a.z, *a.A], [b.z0, b.A0, *b.z, *b.A], strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.z0, c.z0)
    # Independent draws per step, from one documented stream.
    rng = np.random.default_rng(20250101)
    np.testing.assert_array_equal(a.z0, rng.standard_normal((20, 2)))
    for zi in a.z:
        np.testing.assert_array_equal(zi, rng.standard_normal((45, 5)))
    assert not np.array_equal(a.z[0], a.z[1])
    np.testing.assert_allclose(a.A[1], pce.projection_matrix(a.z[1], a.indices, 2000.0, s.weights))
    assert not a.A0.flags.writeable and not a.z[0].flags.writeable
    assert len(pce.build_sample_sets(s, horizon=1).A) == 0
    assert a.pair_term == "paper" and a.estimator == "paper"


def test_row0_sum_paper_sets():
    """Sum_j A[0, j] = 1 - w_0^2 (M^-1)_00 lies in (0, 1) by construction (A applied to the
    constant 1). Measured for the paper's sets (seed 20250101): step 0: 0.97958; steps 1..3:
    0.99465, 0.97027, 0.99391. Over seeds 0..299: step 0 min 0.895 / median 0.991, steps >= 1
    min 0.966 / median 0.995, so the step-2 value here is a low but ordinary draw. The same
    rows have negative mass -1.73, -0.51, -2.07, -1.27: no average (docs/method.md)."""
    s = pce.build_sample_sets(PAPER)
    sums = [s.A0[0].sum(), *(a[0].sum() for a in s.A)]
    np.testing.assert_allclose(sums, [0.97958, 0.99465, 0.97027, 0.99391], atol=1e-5)
    assert all(0.96 < v < 1.0 for v in sums)
    neg = [w[w < 0].sum() for w in s.expectation_weights]
    np.testing.assert_allclose(neg, [-1.7253, -0.5068, -2.0732, -1.2710], atol=1e-4)


# --- the sound default: positive cubature rules ------------------------------------------


@pytest.mark.parametrize("seed", [20250101, 0, 7])
@pytest.mark.parametrize("horizon", [1, 2, 4])
def test_default_sets_have_averages_as_expectations(seed, horizon):
    """Every expectation weight of the built default sets is >= 0 and each step's sum to 1;
    the other rows annihilate constants, so the covariance is the weighted sample covariance."""
    s = pce.build_sample_sets(horizon=horizon, seed=seed)
    assert s.estimator == "cubature" and s.pair_term == "product"
    assert len(s.expectation_weights) == horizon
    assert s.z0.shape == (16, 2) and s.A0.shape == (16, 16)
    assert all(z.shape == (43, 5) for z in s.z) and all(a.shape == (43, 43) for a in s.A)
    rng = np.random.default_rng(1)
    for a, w in zip((s.A0, *s.A), s.expectation_weights, strict=True):
        np.testing.assert_array_equal(a[0], w)
        assert np.all(w >= 0) and abs(w.sum() - 1.0) < 1e-14
        np.testing.assert_allclose(a.T @ a, np.diag(w), atol=1e-13)
        x = rng.standard_normal((len(w), 3))
        c = a @ x
        m = w @ x
        np.testing.assert_allclose(c[0], m, atol=1e-14)
        np.testing.assert_allclose(
            pce.covariance(c), (x - m).T @ (w[:, None] * (x - m)), atol=1e-13
        )
    assert not s.A0.flags.writeable and all(not z.flags.writeable for z in s.z)
    # Deterministic in the seed; the steps differ (their own rotations).
    t = pce.build_sample_sets(horizon=horizon, seed=seed)
    for x, y in zip((s.z0, *s.z), (t.z0, *t.z), strict=True):
        np.testing.assert_array_equal(x, y)
    if horizon > 2:
        assert not np.allclose(s.z[0], s.z[1])


def test_cubature_sets_integrate_polynomials_exactly():
    """The spectral coefficients on the rules are exact: degree <= 5 moments of the steps >= 1
    rule (degree <= 7 at step 0), and the projection of a degree-2 polynomial reproduces it."""
    s = pce.build_sample_sets()
    for z, deg in ((s.z0, 7), (s.z[1], 5)):
        w = s.expectation_weights[0] if z is s.z0 else s.expectation_weights[2]
        cubature.check_exactness(z, w, deg, tol=1e-11)
    z, a = s.z[0], s.A[0]
    x = 1.0 + 2.0 * z[:, 0] - 0.5 * z[:, 3] * z[:, 4] + 0.3 * z[:, 1] ** 2
    c = a[:21] @ x
    np.testing.assert_allclose(pce.basis(z, s.indices) @ c, x, atol=1e-12)
    np.testing.assert_allclose(a[21:] @ x, 0.0, atol=1e-12)
    # mean 1 + 0.3, variance 4 + 0.25 + 0.3^2 * 2
    moments = [c[0], pce.covariance(c)[0, 0]]
    np.testing.assert_allclose(moments, [1.3, 4.0 + 0.25 + 0.18], atol=1e-12)


def test_cubature_rules_and_their_checks():
    for dim in cubature.SIMPLEX_DIMS:
        nodes, w = cubature.simplex_degree5(dim)
        assert nodes.shape == (dim * dim + 3 * dim + 3, dim) and np.all(w > 0)
        assert cubature.check_exactness(nodes, w, 5) < 1e-12
    assert cubature.simplex_degree5(5)[0].shape == (43, 5)
    for dim in (1, 7):
        with pytest.raises(ValueError, match="positive weights"):
            cubature.simplex_degree5(dim)
    nodes, w = cubature.gauss_hermite(2, 4)
    assert nodes.shape == (16, 2) and cubature.check_exactness(nodes, w, 7) < 1e-12
    # Not exact beyond its degree, and negative weights are refused.
    with pytest.raises(ValueError, match="not exact"):
        cubature.check_exactness(nodes, w, 8)
    with pytest.raises(ValueError, match="negative"):
        cubature.check_exactness(nodes, -w, 1)
    q = cubature.random_rotation(5, np.random.default_rng(0))
    np.testing.assert_allclose(q @ q.T, np.eye(5), atol=1e-14)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"estimator": "nnls"}, "estimator"),
        ({"degree": 3, "weights": (1.0, 0.3, 0.1, 0.03)}, "degree"),
        ({"n_xi": 5}, "2 <= n_xi"),
    ],
)
def test_cubature_settings_are_checked(kwargs, match):
    with pytest.raises(ValueError, match=match):
        pce.PceSettings(**kwargs)
    if "estimator" not in kwargs:  # the paper's regression has no such limits
        pce.PceSettings(**kwargs, estimator="paper")


def test_spectral_projection_refuses_bad_rules():
    z = np.random.default_rng(0).standard_normal((30, 2))
    w = np.full(30, 1 / 30)
    with pytest.raises(ValueError, match="orthonormal"):
        pce.spectral_projection(z, w, pce.multi_indices(2, 2))
    nodes, wg = cubature.gauss_hermite(2, 4)
    with pytest.raises(ValueError, match="sum to 1"):
        pce.spectral_projection(nodes, 2 * wg, pce.multi_indices(2, 1))
    with pytest.raises(ValueError, match="positive"):
        pce.spectral_projection(nodes, -wg, pce.multi_indices(2, 1))
    with pytest.raises(ValueError, match="basis functions"):
        pce.spectral_projection(nodes[:3], np.full(3, 1 / 3), pce.multi_indices(2, 2))
