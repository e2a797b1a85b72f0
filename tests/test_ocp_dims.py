"""The Rust NLPs through the binding at plant dimensions other than the engine's: derivatives
against central finite differences, the dimensions inferred from the models, and shape errors
naming the dimension."""

from __future__ import annotations

import numpy as np
import pytest
from gemsmpc._core import MeanOcp, Mlp, SampleOcp

# (n_x, n_u, residual states)
DIMS = [(2, 1, (0,)), (4, 2, (0, 2, 3))]


def random_mlp(sizes: list[int], seed: int) -> Mlp:
    """tanh hidden layers, identity output; weights ~ N(0, 1.5²/fan_in)."""
    rng = np.random.default_rng(seed)
    pairs = zip(sizes[:-1], sizes[1:], strict=True)
    ws = [rng.standard_normal((o, i)) * 1.5 / np.sqrt(i) for i, o in pairs]
    bs = [0.3 * rng.standard_normal(o) for o in sizes[1:]]
    acts = ["tanh"] * (len(sizes) - 2) + ["identity"]
    return Mlp(ws, bs, acts)


def boxes(nx: int, nu: int) -> dict[str, np.ndarray]:
    x_lo = -1.0 - 0.5 * np.arange(nx)
    x_lo[-1] = -np.inf
    return {
        "x_lo": x_lo,
        "x_hi": 1.0 + 0.5 * np.arange(nx),
        "u_lo": np.full(nu, -2.0),
        "u_hi": np.full(nu, 2.0),
    }


def projection(rng: np.random.Generator, p: int, n: int) -> np.ndarray:
    """Row 0 positive weights summing to one (a mean), the others random."""
    a = rng.standard_normal((p, n)) / n
    w = 1.0 + 0.5 * np.cos(np.arange(n))
    a[0] = w / w.sum()
    return a


def sym(rng: np.random.Generator, n: int, diag: float) -> np.ndarray:
    a = 0.3 * rng.standard_normal((n, n))
    return a + a.T + diag * np.eye(n)


def sample_ocp(kind: str, dims: tuple, n_w: int, seed: int, **kw) -> SampleOcp:
    nx, nu, res = dims
    rng = np.random.default_rng(seed)
    fhat = random_mlp([nx + nu, 5, 4, nx], seed)
    dec = random_mlp([n_w + len(res), 4, len(res)], seed + 1)
    horizon, n0, n = 3, 5, 9
    z0 = rng.standard_normal((n0, n_w))
    z = [rng.standard_normal((n, nx + n_w)) for _ in range(horizon - 1)]
    a0 = projection(rng, 3, n0)
    a = [projection(rng, 4, n) for _ in z]
    b = boxes(nx, nu)
    ocp = SampleOcp(
        kind, fhat, dec, z0, a0, z, a, b["x_lo"], b["x_hi"], b["u_lo"], b["u_hi"],
        kappa_x=0.7, kappa_u=0.4, rho=1.7, bandwidth=1.3,
        q=sym(rng, nx, 2.0), r=sym(rng, nu, 1.0), q_t=sym(rng, nx, 3.0),
        residual=list(res), **kw,
    )  # fmt: skip
    ocp.set_parameters(
        0.5 * rng.standard_normal(nx), 0.5 * rng.standard_normal(nx), 0.5 * rng.standard_normal(nu)
    )
    return ocp


def mean_ocp(dims: tuple, seed: int) -> MeanOcp:
    nx, nu, res = dims
    rng = np.random.default_rng(seed)
    nr = len(res)
    b = boxes(nx, nu)
    ocp = MeanOcp(
        random_mlp([nx + nu, 5, 4, nx], seed), 4, b["x_lo"], b["x_hi"], b["u_lo"], b["u_hi"],
        rho=1.7, q=sym(rng, nx, 2.0), r=sym(rng, nu, 1.0), q_t=sym(rng, nx, 3.0),
        residual_a=0.3 * rng.standard_normal(nr), residual_b=0.3 * rng.standard_normal((nr, nr)),
        residual=list(res),
    )  # fmt: skip
    ocp.set_parameters(
        0.5 * rng.standard_normal(nx),
        0.5 * rng.standard_normal(nx),
        0.5 * rng.standard_normal(nu),
        0.2 * rng.standard_normal((3, 2 * nx + 2 * nu)),
    )
    return ocp


def point(ocp, seed: int, scale: float = 0.5) -> np.ndarray:
    """Random interior point: L diagonals and slacks positive."""
    rng = np.random.default_rng(seed)
    v = scale * rng.standard_normal(ocp.n_vars())
    for name, start, length in ocp.var_layout():
        if name.startswith("L_"):
            nx = ocp.dims["nx"]
            for a in range(nx):
                d = start + a * (a + 1) // 2 + a
                v[d] = abs(v[d]) + 0.1
        elif name == "s":
            v[start : start + length] = np.abs(v[start : start + length])
    return v


def dense(rows: np.ndarray, cols: np.ndarray, vals: np.ndarray, shape: tuple) -> np.ndarray:
    m = np.zeros(shape)
    m[rows, cols] = vals
    return m


def check_derivatives(ocp, v: np.ndarray, seed: int) -> None:
    """∇f, J and ∇²L against central differences of f, g and of σ∇f + Jᵀλ; exact patterns."""
    rng = np.random.default_rng(seed)
    nv, ng = ocp.n_vars(), ocp.n_cons()
    sigma, lam = 0.5 + rng.uniform(), rng.standard_normal(ng)
    h = 1e-6
    grad, jac = ocp.eval_grad_jac(v)
    jr, jc = ocp.jac_sparsity()
    jd = dense(jr, jc, jac, (ng, nv))

    def lag_grad(x: np.ndarray) -> np.ndarray:
        g, j = ocp.eval_grad_jac(x)
        return sigma * g + dense(jr, jc, j, (ng, nv)).T @ lam

    fd_g, fd_j, fd_h = np.zeros(nv), np.zeros((ng, nv)), np.zeros((nv, nv))
    for k in range(nv):
        e = np.zeros(nv)
        e[k] = h
        (fp, gp), (fm, gm) = ocp.eval_f_g(v + e), ocp.eval_f_g(v - e)
        fd_g[k] = (fp - fm) / (2 * h)
        fd_j[:, k] = (gp - gm) / (2 * h)
        fd_h[:, k] = (lag_grad(v + e) - lag_grad(v - e)) / (2 * h)
    scale = max(1.0, np.abs(fd_g).max())
    assert np.abs(grad - fd_g).max() / scale < 1e-7
    assert np.abs(jd - fd_j).max() / max(1.0, np.abs(fd_j).max()) < 1e-7
    listed = np.zeros((ng, nv), dtype=bool)
    listed[jr, jc] = True
    assert np.all(np.abs(fd_j[~listed]) < 1e-9), "Jacobian nonzero outside the pattern"
    assert np.all(np.abs(fd_j[listed]) > 1e-12), "structural zero in the Jacobian pattern"
    hr, hc = ocp.hess_sparsity()
    assert np.all(hr >= hc)
    hv = ocp.eval_hess(v, sigma, lam)
    hd = dense(hr, hc, hv, (nv, nv))
    hd = hd + np.tril(hd, -1).T
    assert np.abs(hd - fd_h).max() / max(1.0, np.abs(fd_h).max()) < 1e-6
    hl = np.zeros((nv, nv), dtype=bool)
    hl[hr, hc] = hl[hc, hr] = True
    assert np.all(np.abs(fd_h[~hl]) < 1e-8), "Hessian nonzero outside the pattern"


@pytest.mark.parametrize("dims", DIMS, ids=["2x1", "4x2"])
@pytest.mark.parametrize("kind", ["gem", "pc"])
@pytest.mark.parametrize("covariance", ["equality", "frobenius"])
def test_sample_ocp_derivatives(dims: tuple, kind: str, covariance: str) -> None:
    nx, nu, res = dims
    n_w = 1 if nx == 2 else 2
    ocp = sample_ocp(kind, dims, n_w, 11 + nx, covariance=covariance, frobenius_weight=3.0)
    assert ocp.dims == {"nx": nx, "nu": nu, "residual": res, "n_r": len(res), "n_w": n_w}
    nt = nx * (nx + 1) // 2
    nb = nx + nt + nu * nx + nu
    assert ocp.n_vars() == nu + nb * 2 + nx + nu
    rows = nx + (nt if covariance == "equality" else 0) + 2 * nx + 2 * nu
    assert ocp.n_cons() == rows * 2
    mean, cov = ocp.terminal_moments(point(ocp, 3))
    assert mean.shape == (nx,) and cov.shape == (nx, nx)
    assert all(s.shape == (9, nx) for s in ocp.samples(point(ocp, 3))[1:])
    assert all(s.shape == (9, nu) for s in ocp.sample_inputs(point(ocp, 3)))
    check_derivatives(ocp, point(ocp, 5), 7)


@pytest.mark.parametrize("dims", DIMS, ids=["2x1", "4x2"])
def test_sample_ocp_saturated_derivatives(dims: tuple) -> None:
    nx, nu, _ = dims
    for kind in ["gem", "pc"]:
        ocp = sample_ocp(kind, dims, 2, 21 + nx, saturation=np.full(nu, 0.4), pair_term="product")
        v = point(ocp, 8)
        for name, start, length in ocp.var_layout():
            if name.startswith("K_") or (name.startswith("u_") and name != "u_0"):
                v[start : start + length] *= 3.0
        u = np.concatenate(ocp.sample_inputs(v))
        assert np.mean(np.abs(u) > 1.6) > 0.1, "the check must exercise the saturation"
        check_derivatives(ocp, v, 9)


@pytest.mark.parametrize("dims", DIMS, ids=["2x1", "4x2"])
def test_mean_ocp_derivatives(dims: tuple) -> None:
    nx, nu, res = dims
    ocp = mean_ocp(dims, 31 + nx)
    assert ocp.dims == {"nx": nx, "nu": nu, "residual": res, "n_r": len(res), "n_w": None}
    assert ocp.n_vars() == nu + (nx + nu) * 3 + nx + nx + nu
    assert ocp.n_cons() == nx + (3 * nx + 2 * nu) * 3
    check_derivatives(ocp, point(ocp, 4), 5)


def test_engine_defaults_unchanged() -> None:
    """The engine's models without `residual`: residual (0, 1) from the decoder's width."""
    b = boxes(3, 3)
    rng = np.random.default_rng(0)
    z0 = rng.standard_normal((5, 2))
    z = [rng.standard_normal((9, 5))]
    ocp = SampleOcp(
        "gem", random_mlp([6, 5, 3], 1), random_mlp([4, 4, 2], 2), z0, projection(rng, 3, 5),
        z, [projection(rng, 4, 9)], b["x_lo"], b["x_hi"], b["u_lo"], b["u_hi"],
    )  # fmt: skip
    assert ocp.dims == {"nx": 3, "nu": 3, "residual": (0, 1), "n_r": 2, "n_w": 2}
    m = MeanOcp(
        random_mlp([6, 5, 3], 1), 3, b["x_lo"], b["x_hi"], b["u_lo"], b["u_hi"],
        residual_a=np.zeros(2), residual_b=np.zeros((2, 2)),
    )  # fmt: skip
    assert m.dims["residual"] == (0, 1)
    assert m.n_vars() == 6 * 3 + 6 and m.n_cons() == 3 + 15 * 2


def test_shape_errors_name_the_dimension() -> None:
    nx, nu, res = 4, 2, (0, 2, 3)
    ocp = sample_ocp("gem", (nx, nu, res), 2, 41)
    with pytest.raises(ValueError, match=r"x0: expected shape \(4,\) = \(n_x,\), got \(3,\)"):
        ocp.set_parameters(np.zeros(3), np.zeros(4), np.zeros(2))
    with pytest.raises(ValueError, match=r"u_trim: expected shape \(2,\) = \(n_u,\), got \(3,\)"):
        ocp.set_parameters(np.zeros(4), np.zeros(4), np.zeros(3))
    with pytest.raises(ValueError, match="out of range"):
        sample_ocp("gem", (nx, nu, (0, 2, 4)), 2, 41)
    with pytest.raises(ValueError, match="sorted and unique"):
        sample_ocp("gem", (nx, nu, (2, 0, 3)), 2, 41)
    b = boxes(nx, nu)
    rng = np.random.default_rng(1)
    fhat = random_mlp([nx + nu, 5, nx], 1)
    z0 = rng.standard_normal((5, 2))
    z = [rng.standard_normal((9, nx + 2))]
    a0, a = projection(rng, 3, 5), [projection(rng, 4, 9)]

    def build(dec: Mlp, **kw) -> SampleOcp:
        args = {**b, **kw}
        return SampleOcp(
            "pc", fhat, dec, z0, a0, kw.pop("z", z), a,
            args["x_lo"], args["x_hi"], args["u_lo"], args["u_hi"], residual=list(res),
        )  # fmt: skip

    dec = random_mlp([2 + 3, 4, 3], 2)
    build(dec)  # the reference construction works
    with pytest.raises(ValueError, match="n_w >= 1"):
        build(random_mlp([3, 4, 3], 2))  # no latent input
    with pytest.raises(ValueError, match="n_r"):
        build(random_mlp([5, 4, 2], 2))  # two outputs for three residual states
    with pytest.raises(ValueError, match=r"x_hi: expected shape \(4,\) = \(n_x,\), got \(3,\)"):
        build(dec, x_hi=np.ones(3))
    with pytest.raises(ValueError, match=r"u_lo: expected shape \(2,\) = \(n_u,\), got \(3,\)"):
        build(dec, u_lo=-np.ones(3))
    with pytest.raises(ValueError, match=r"step 1 draws"):
        SampleOcp("pc", fhat, dec, z0, a0, [rng.standard_normal((9, 5))], a, *b.values())
    with pytest.raises(ValueError, match=r"q: expected shape \(4, 4\) = \(n_x, n_x\)"):
        SampleOcp("pc", fhat, dec, z0, a0, z, a, *b.values(), q=np.eye(3), residual=list(res))
    with pytest.raises(ValueError, match=r"saturation: expected shape \(2,\) = \(n_u,\)"):
        SampleOcp(
            "gem", fhat, dec, z0, a0, z, a, *b.values(), saturation=np.full(3, 0.4),
            residual=list(res),
        )  # fmt: skip
    with pytest.raises(ValueError, match=r"n_x \+ n_u"):
        MeanOcp(random_mlp([4, 5, 4], 3), 3, *b.values())  # 4 -> 4: no input
    with pytest.raises(ValueError, match=r"residual_b: expected shape \(3, 3\) = \(n_r, n_r\)"):
        MeanOcp(fhat, 3, *b.values(), residual_a=np.zeros(3), residual_b=np.zeros((2, 2)))
    m = MeanOcp(fhat, 3, *b.values(), residual=[1])
    assert m.dims["residual"] == (1,)
    m.set_parameters(np.zeros(4), np.zeros(4), np.zeros(2), np.zeros((2, 12)))  # 2 n_x + 2 n_u
    with pytest.raises(ValueError, match=r"backoffs"):
        m.set_parameters(np.zeros(4), np.zeros(4), np.zeros(2), np.zeros((2, 6)))
