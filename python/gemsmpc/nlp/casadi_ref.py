"""Pure CasADi (SX) formulation of the same NLPs as :mod:`gemsmpc.nlp.ocp` (the Rust core): an
independent reference for tests and the basis of a ``casadi`` backend.

:func:`sample_nlp` and :func:`mean_nlp` take the same arguments as
:func:`gemsmpc.nlp.ocp.sample_ocp` and :func:`gemsmpc.nlp.ocp.mean_ocp` and return a
:class:`CasadiNlp`: symbols ``v`` (decision vector, same layout as the Rust NLP) and ``p``
(parameters), expressions ``f`` and ``g``, and the bounds. The networks are rebuilt
symbolically from the weights of the :class:`gemsmpc._core.Mlp` objects.

Parameters ``p``: ``[x0 (n_x), x_ref (n_x), u_trim (n_u)]`` for the sample NLP, followed by
the backoffs ``(N-1, 2 n_x + 2 n_u)`` row-major for the mean NLP (see
:meth:`CasadiNlp.parameters`). The dimensions come from the networks, as for the Rust NLPs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np
import numpy.typing as npt

from gemsmpc._core import Mlp
from gemsmpc.nlp.ocp import (
    MMD_KERNELS,
    OcpDims,
    OcpOptions,
    SampleSetsLike,
    checked_arrays,
    kappa,
    mean_dims,
    ocp_options,
    pair_term_of,
    sample_dims,
    tri_index,
)

__all__ = ["CasadiNlp", "mean_nlp", "mlp_sx", "sample_nlp"]

F64 = npt.NDArray[np.float64]
Layout = list[tuple[str, int, int]]
Q_DEFAULT = np.diag([10.0, 10.0, 0.1])
R_DEFAULT = np.diag([0.2, 1.0, 0.5])


@dataclass
class CasadiNlp:
    """A symbolic NLP: minimise f(v, p) s.t. lbg <= g(v, p) <= ubg, lbx <= v <= ubx."""

    v: ca.SX
    p: ca.SX
    f: ca.SX
    g: ca.SX
    lbx: F64
    ubx: F64
    lbg: F64
    ubg: F64
    var_layout: Layout
    con_layout: Layout
    horizon: int
    n_backoffs: int = 0
    _fns: dict[str, ca.Function] = field(default_factory=dict, repr=False)

    def parameters(
        self,
        x0: npt.ArrayLike,
        x_ref: npt.ArrayLike,
        u_trim: npt.ArrayLike,
        backoffs: npt.ArrayLike | None = None,
    ) -> F64:
        """The parameter vector p for these values (backoffs only for the mean NLP)."""
        parts = [np.asarray(a, dtype=np.float64).ravel() for a in (x0, x_ref, u_trim)]
        if self.n_backoffs:
            b = np.zeros(self.n_backoffs) if backoffs is None else np.asarray(backoffs)
            parts.append(np.asarray(b, dtype=np.float64).ravel())
        p = np.concatenate(parts)
        if p.shape != (self.p.numel(),):
            raise ValueError(f"parameters: expected {self.p.numel()} values, got {p.size}")
        return p

    def derivative_function(self) -> ca.Function:
        """``(v, p, sigma, lam) -> (f, g, grad f, jac g, hess L)`` with the dense Lagrangian
        Hessian ``sigma ∇²f + Σ lam_k ∇²g_k`` (built once, cached)."""
        if "all" not in self._fns:
            sig = ca.SX.sym("sigma")
            lam = ca.SX.sym("lam", self.g.numel())
            lag = sig * self.f + ca.dot(lam, self.g)
            hess = ca.hessian(lag, self.v)[0]
            self._fns["all"] = ca.Function(
                "nlp_all",
                [self.v, self.p, sig, lam],
                [self.f, self.g, ca.gradient(self.f, self.v), ca.jacobian(self.g, self.v), hess],
            )
        return self._fns["all"]

    def evaluate(
        self, v: npt.ArrayLike, p: npt.ArrayLike, sigma: float, lam: npt.ArrayLike
    ) -> tuple[float, F64, F64, F64, F64]:
        """Numeric ``(f, g, grad, jac (n_cons, n_vars), hess (n_vars, n_vars))``."""
        out = self.derivative_function()(v, p, sigma, lam)
        f, g, grad, jac, hess = (np.array(o.full()) for o in out)
        return float(f.squeeze()), g.ravel(), grad.ravel(), jac, hess


def _activation(name: str, z: ca.SX) -> ca.SX:
    if name == "identity":
        return z
    if name == "tanh":
        return ca.tanh(z)
    if name == "relu":
        return ca.fmax(z, 0)
    if name == "softplus":
        return ca.log1p(ca.exp(z))
    if name == "silu":
        return z / (1 + ca.exp(-z))
    raise ValueError(f"activation {name!r} has no CasADi counterpart")


def mlp_sx(mlp: Mlp, x: ca.SX) -> ca.SX:
    """The network applied to a column ``x`` (n_in × 1), from its weights."""
    a = x
    for w, b, act in zip(mlp.weights(), mlp.biases(), mlp.activations, strict=True):
        a = _activation(act, ca.mtimes(ca.DM(w), a) + ca.DM(b))
    return a


def _weights(a: dict[str, Any], d: OcpDims) -> tuple[F64, F64, F64]:
    """(q, r, q_t), checked as for the Rust NLP; where not given the Rust core's defaults:
    the paper's diag(10, 10, 0.1), diag(0.2, 1, 0.5) at (n_x, n_u) = (3, 3), identities
    otherwise."""
    paper = (d.n_x, d.n_u) == (3, 3)
    dq = Q_DEFAULT if paper else np.eye(d.n_x)
    dr = R_DEFAULT if paper else np.eye(d.n_u)
    pick = [a[k] if a[k] is not None else dflt for k, dflt in (("q", dq), ("r", dr), ("q_t", dq))]
    return pick[0], pick[1], pick[2]


def _x_bounds(nv: int, u_lo: F64, u_hi: F64) -> tuple[F64, F64]:
    """Bounds of v: u_0 in its box, everything else free (callers add their own)."""
    lbx = np.full(nv, -np.inf)
    ubx = np.full(nv, np.inf)
    n_u = u_lo.size
    lbx[0:n_u], ubx[0:n_u] = u_lo, u_hi
    return lbx, ubx


def _embed(res: ca.SX, residual: tuple[int, ...], n_x: int) -> ca.SX:
    """The residual (n_r × 1) on the states `residual` of an n_x column (zeros elsewhere)."""
    at = {k: j for j, k in enumerate(residual)}
    return ca.vertcat(*[res[at[k]] if k in at else 0 for k in range(n_x)])


@dataclass
class _Constraints:
    """The rows of g in the order they are added, with their bounds and layout."""

    g: list[ca.SX] = field(default_factory=list)
    lbg: list[float] = field(default_factory=list)
    ubg: list[float] = field(default_factory=list)
    layout: Layout = field(default_factory=list)

    def add(self, name: str, expr: ca.SX, lb: list[float], ub: list[float]) -> None:
        self.layout.append((name, len(self.lbg), len(lb)))
        self.g.append(expr)
        self.lbg += lb
        self.ubg += ub

    def add_zero(self, name: str, expr: ca.SX, n: int) -> None:
        """``expr == 0`` (n rows)."""
        self.add(name, expr, [0.0] * n, [0.0] * n)

    def add_upper(self, i: int, rows: list[tuple[str, list[ca.SX], F64]]) -> None:
        """Rows ``(name, exprs, ub)`` of ``exprs <= ub``, named ``{name}_{i}``."""
        for name, exprs, ub in rows:
            self.add(f"{name}_{i}", ca.vertcat(*exprs), [-np.inf] * len(exprs), list(ub))

    def nlp(
        self,
        v: ca.SX,
        p: ca.SX,
        f: ca.SX,
        bounds: tuple[F64, F64],
        layout: Layout,
        horizon: int,
        n_backoffs: int = 0,
    ) -> CasadiNlp:
        lbx, ubx = bounds
        return CasadiNlp(
            v=v,
            p=p,
            f=f,
            g=ca.vertcat(*self.g) if self.g else ca.SX(0, 1),
            lbx=lbx,
            ubx=ubx,
            lbg=np.array(self.lbg),
            ubg=np.array(self.ubg),
            var_layout=layout,
            con_layout=self.layout,
            horizon=horizon,
            n_backoffs=n_backoffs,
        )


def _quad(m: F64, d: ca.SX) -> ca.SX:
    return ca.mtimes([d.T, ca.DM(m), d])


@dataclass(frozen=True)
class _Kernel:
    """The MMD kernel k(a, b) = φ(‖a − b‖²): "gaussian" exp(−s/(2h²)), "energy" (δ − r)/h,
    "laplacian" exp(−(r − δ)/h), r = sqrt(s + δ²), δ = smoothing · h (written out here
    independently of the Rust core's `ocp::kernel`)."""

    name: str
    h: float
    smoothing: float

    def phi(self, s: ca.SX | float) -> ca.SX:
        h, d = self.h, self.smoothing * self.h
        if self.name == "gaussian":
            return ca.exp(-s / (2 * h * h))
        r = ca.sqrt(s + d * d)
        return (d - r) / h if self.name == "energy" else ca.exp(-(r - d) / h)

    def __call__(self, a: ca.SX, b: ca.SX) -> ca.SX:
        e = a - b
        return self.phi(ca.dot(e, e))

    @property
    def phi0(self) -> float:
        """k(x, x) = φ(0): 1 (gaussian, laplacian) or 0 (energy)."""
        return float(ca.DM(self.phi(0.0)))


def _mmd(xs: list[ca.SX], a0: F64, x_ref: ca.SX, k: _Kernel, pair_term: str) -> ca.SX:
    """"paper": φ(0) + Σ_j a0_j [(1/(n−1)) Σ_{z≠j} k(x_j, x_z) − 2 k(x_ref, x_j)] (paper eq.
    MMD_obj, φ(0) = 1 for the paper's Gaussian); "product": φ(0) + Σ_j Σ_z a0_j a0_z
    k(x_j, x_z) − 2 Σ_j a0_j k(x_ref, x_j), with k(x_j, x_j) = φ(0)."""
    n = len(xs)
    km = [[None] * n for _ in range(n)]
    for j in range(n):
        for z in range(j + 1, n):
            km[j][z] = km[z][j] = k(xs[j], xs[z])
    phi0 = k.phi0
    total = ca.SX(phi0)
    for j in range(n):
        if pair_term == "product":
            chi = float(a0[j]) * phi0 + sum(
                (float(a0[z]) * km[j][z] for z in range(n) if z != j), ca.SX(0.0)
            )
        else:
            chi = sum((km[j][z] for z in range(n) if z != j), ca.SX(0.0)) / (n - 1)
        chi = chi - 2 * k(x_ref, xs[j])
        total = total + float(a0[j]) * chi
    return total


def _saturate(u: ca.SX, lo: float, hi: float, d: float) -> ca.SX:
    """The C² saturation of one input to [lo, hi] with half-width d (the Rust core's
    `saturation` module): identity on [lo + d, hi − d], clipped beyond ±d of the bounds, a
    quartic ``hi − d + 2d (t − t³ + t⁴/2)``, ``t = (u − hi + d)/(2d)``, in between (mirrored
    at lo)."""

    lo, hi, d = float(lo), float(hi), float(d)

    def quartic(t: ca.SX) -> ca.SX:
        return 2 * d * (t - t**3 + t**4 / 2)

    upper = hi - d + quartic((u - hi + d) / (2 * d))
    lower = lo + d - quartic((lo + d - u) / (2 * d))
    return ca.if_else(
        u >= hi + d,
        hi,
        ca.if_else(
            u > hi - d, upper, ca.if_else(u >= lo + d, u, ca.if_else(u > lo - d, lower, lo))
        ),
    )


def _pce(a: F64, xs: list[ca.SX]) -> tuple[ca.SX, ca.SX]:
    """Mean (n_x × 1) and covariance X̃ᵀX̃ (n_x × n_x) of the samples through projection A."""
    xbar = ca.horzcat(*xs).T  # n × n_x
    xhat = ca.mtimes(ca.DM(a), xbar)  # P × n_x
    xt = xhat[1:, :]
    return xhat[0, :].T, ca.mtimes(xt.T, xt)


def sample_nlp(
    kind: Literal["gem", "pc"],
    fhat: Mlp,
    decoder: Mlp,
    sample_sets: SampleSetsLike,
    options: OcpOptions | None = None,
    **keywords: Any,
) -> CasadiNlp:
    """GEM-SMPC / PC-SMPC as CasADi SX (same layout, constraints and objective as the Rust
    ``SampleOcp``, including the pair term, the MMD kernel and the input saturation; the same
    options and dimensions, see :func:`gemsmpc.nlp.ocp.sample_ocp`)."""
    o = ocp_options(options, keywords)
    if kind not in ("gem", "pc"):
        raise ValueError(f"kind: expected 'gem' or 'pc', got {kind!r}")
    covariance = o.covariance
    if covariance not in ("equality", "frobenius"):
        raise ValueError(f"covariance: expected 'equality' or 'frobenius', got {covariance!r}")
    pair = pair_term_of(sample_sets) if o.pair_term is None else o.pair_term
    if pair not in ("paper", "product"):
        raise ValueError(f"pair_term: expected 'paper' or 'product', got {pair!r}")
    if o.kernel not in MMD_KERNELS:
        raise ValueError(
            f"kernel: expected one of {', '.join(map(repr, MMD_KERNELS))}, got {o.kernel!r}"
        )
    if not (np.isfinite(o.kernel_smoothing) and o.kernel_smoothing > 0):
        raise ValueError(f"kernel_smoothing must be finite and > 0, got {o.kernel_smoothing}")
    d = sample_dims(fhat, decoder, o.residual)
    nx, nu, nt, res_idx = d.n_x, d.n_u, d.n_tri, d.residual
    tri = tri_index(nx)
    mmd_kernel = _Kernel(o.kernel, float(o.bandwidth), float(o.kernel_smoothing))
    arrays = checked_arrays(o, d)
    x_lo, x_hi, u_lo, u_hi = (arrays[k] for k in ("x_lo", "x_hi", "u_lo", "u_hi"))
    sat = arrays["saturation"]
    if sat is not None:
        width = u_hi - u_lo
        if not np.all(np.isfinite(width)) or not np.all((sat > 0) & (2 * sat <= width)):
            raise ValueError(
                f"saturation: need {nu} half-widths with 0 < 2 delta <= hi - lo of a finite "
                f"input box, got {sat} for widths {width}"
            )
    qm, rm, qtm = _weights(arrays, d)
    kx, ku = kappa(o.eps_x), kappa(o.eps_u)
    d2 = o.sigma_smoothing**2
    jitter, frobenius_weight, rho = o.jitter, o.frobenius_weight, o.rho
    z0 = np.asarray(sample_sets.z0, dtype=np.float64)
    a0 = np.asarray(sample_sets.A0, dtype=np.float64)
    zs = [np.asarray(z, dtype=np.float64) for z in sample_sets.z]
    As = [np.asarray(a, dtype=np.float64) for a in sample_sets.A]
    n = len(zs) + 1
    # a block of steps i >= 1: [xbar (n_x), L (n_tri), K (n_u n_x, row-major), u (n_u)]
    nb = nx + nt + nu * nx + nu
    ns = nx + nu
    lo_, ko, uo = nx, nx + nt, nx + nt + nu * nx
    nv = nu + nb * (n - 1) + ns
    v = ca.SX.sym("v", nv)
    p = ca.SX.sym("p", 2 * nx + nu)
    x0, x_ref, u_trim = p[0:nx], p[nx : 2 * nx], p[2 * nx : 2 * nx + nu]

    layout: Layout = [("u_0", 0, nu)]
    blocks = []
    for i in range(1, n):
        o_ = nu + nb * (i - 1)
        layout += [(f"xbar_{i}", o_, nx), (f"L_{i}", o_ + lo_, nt), (f"K_{i}", o_ + ko, nu * nx)]
        layout += [(f"u_{i}", o_ + uo, nu)]
        lm = ca.SX.zeros(nx, nx)
        for k, (a, b) in enumerate(tri):
            lm[a, b] = v[o_ + lo_ + k]
        km = ca.reshape(v[o_ + ko : o_ + uo], nx, nu).T  # row-major
        blocks.append({"xm": v[o_ : o_ + nx], "L": lm, "K": km, "u": v[o_ + uo : o_ + nb]})
    so = nu + nb * (n - 1)
    layout.append(("s", so, ns))
    s = v[so : so + ns]
    u0 = v[0:nu]

    # Propagation: samples of x_1 .. x_N.
    y0 = mlp_sx(fhat, ca.vertcat(x0, u0))
    samples: list[list[ca.SX]] = []
    cur = []
    for j in range(z0.shape[0]):
        res = mlp_sx(decoder, ca.vertcat(ca.DM(z0[j]), *[x0[k] for k in res_idx]))
        cur.append(y0 + _embed(res, res_idx, nx))
    samples.append(cur)
    # The inputs the samples of steps 1..N-1 are propagated with (saturated if asked).
    sample_u: list[list[ca.SX]] = []
    for i in range(1, n):
        blk = blocks[i - 1]
        cur = []
        us = []
        for row in zs[i - 1]:
            xi, w = ca.DM(row[:nx]), ca.DM(row[nx:])
            x = ca.mtimes(blk["L"], xi) + blk["xm"]
            u = ca.mtimes(blk["K"], xi) + blk["u"]
            if sat is not None:
                parts = [_saturate(u[r], u_lo[r], u_hi[r], sat[r]) for r in range(nu)]
                u = ca.vertcat(*parts)
            us.append(u)
            res = mlp_sx(decoder, ca.vertcat(w, *[x[k] for k in res_idx]))
            cur.append(mlp_sx(fhat, ca.vertcat(x, u)) + _embed(res, res_idx, nx))
        samples.append(cur)
        sample_u.append(us)
    projections = [a0, *As]

    f = rho * ca.sum1(s)
    f = f + _quad(rm, u0 - u_trim)
    if kind == "pc":
        f = f + _quad(qm, x0 - x_ref)
    cons = _Constraints()
    for i in range(1, n):
        blk = blocks[i - 1]
        mean, cov = _pce(projections[i - 1], samples[i - 1])
        if jitter:
            cov = cov + float(jitter) * ca.SX.eye(nx)
        llt = ca.mtimes(blk["L"], blk["L"].T)
        cons.add_zero(f"mean_{i}", mean - blk["xm"], nx)
        if covariance == "equality":
            cons.add_zero(f"cov_{i}", ca.vertcat(*[cov[a, b] - llt[a, b] for a, b in tri]), nt)
        else:
            e = cov - llt
            f = f + frobenius_weight * ca.sum1(ca.sum2(e * e))
        sig = [ca.sqrt(ca.sumsqr(blk["L"][rr, :]) + d2) for rr in range(nx)]
        tau = [ca.sqrt(ca.sumsqr(blk["K"][rr, :]) + d2) for rr in range(nu)]
        rows = [
            ("x_hi", [blk["xm"][rr] + kx * sig[rr] - s[rr] for rr in range(nx)], x_hi),
            ("x_lo", [-blk["xm"][rr] + kx * sig[rr] - s[rr] for rr in range(nx)], -x_lo),
            ("u_hi", [blk["u"][rr] + ku * tau[rr] - s[nx + rr] for rr in range(nu)], u_hi),
            ("u_lo", [-blk["u"][rr] + ku * tau[rr] - s[nx + rr] for rr in range(nu)], -u_lo),
        ]
        cons.add_upper(i, rows)
        if sat is None:
            f = f + _quad(rm, blk["u"] - u_trim)
        else:
            # The input terms through the saturated samples, weights a = A_i[0, :].
            a = projections[i][0]
            us = sample_u[i - 1]
            if kind == "gem":
                ubar = sum((float(a[j]) * us[j] for j in range(len(us))), ca.SX.zeros(nu))
                f = f + _quad(rm, ubar - u_trim)
            else:
                f = f + sum(
                    (float(a[j]) * _quad(rm, us[j] - u_trim) for j in range(len(us))), ca.SX(0)
                )
        if kind == "pc":
            f = f + _quad(qm, blk["xm"] - x_ref)
            f = f + ca.trace(ca.mtimes(ca.DM(qm), llt))
            if sat is None:
                f = f + ca.trace(ca.mtimes([ca.DM(rm), blk["K"], blk["K"].T]))
    if kind == "gem":
        for i in range(1, n + 1):
            f = f + _mmd(samples[i - 1], projections[i - 1][0], x_ref, mmd_kernel, pair)
    else:
        mean, cov = _pce(projections[n - 1], samples[n - 1])
        f = f + _quad(qtm, mean - x_ref) + ca.trace(ca.mtimes(ca.DM(qtm), cov))

    lbx, ubx = _x_bounds(nv, u_lo, u_hi)
    diag = [lo_ + a * (a + 1) // 2 + a for a in range(nx)]  # L's diagonal, >= 0
    for i in range(1, n):
        o_ = nu + nb * (i - 1)
        lbx[[o_ + k for k in diag]] = 0.0
    lbx[so : so + ns] = 0.0
    return cons.nlp(v, p, f, (lbx, ubx), layout, n)


def mean_nlp(
    fhat: Mlp,
    horizon: int,
    options: OcpOptions | None = None,
    **keywords: Any,
) -> CasadiNlp:
    """NMPC / Gaussian SMPC mean NLP as CasADi SX (same layout, options and dimensions as the
    Rust ``MeanOcp``, see :func:`gemsmpc.nlp.ocp.mean_ocp`)."""
    o = ocp_options(options, keywords)
    n = int(horizon)
    if n < 1:
        raise ValueError(f"horizon: must be >= 1, got {horizon}")
    d = mean_dims(fhat, o)
    nx, nu, nr, res_idx = d.n_x, d.n_u, d.n_r, d.residual
    arrays = checked_arrays(o, d)
    x_lo, x_hi, u_lo, u_hi = (arrays[k] for k in ("x_lo", "x_hi", "u_lo", "u_hi"))
    qm, rm, qtm = _weights(arrays, d)
    ra = np.zeros(nr) if o.residual_a is None else np.asarray(o.residual_a, dtype=np.float64)
    rb = np.zeros((nr, nr)) if o.residual_b is None else np.asarray(o.residual_b,
                                                                   dtype=np.float64)
    if ra.shape != (nr,) or rb.shape != (nr, nr):
        raise ValueError(f"residual_a, residual_b: expected ({nr},), ({nr}, {nr}) = (n_r,), "
                         f"(n_r, n_r), got {ra.shape}, {rb.shape}")
    rho = o.rho
    step = nx + nu
    ns = nx + nu
    nrow = 2 * nx + 2 * nu
    nv = nu + step * (n - 1) + nx + ns
    nb = nrow * (n - 1)
    v = ca.SX.sym("v", nv)
    p = ca.SX.sym("p", 2 * nx + nu + nb)
    x0, x_ref, u_trim = p[0:nx], p[nx : 2 * nx], p[2 * nx : 2 * nx + nu]
    bo = p[2 * nx + nu :]

    def x_at(i: int) -> ca.SX:
        return x0 if i == 0 else v[nu + step * (i - 1) : nu + step * (i - 1) + nx]

    def u_at(i: int) -> ca.SX:
        return v[0:nu] if i == 0 else v[nu + step * (i - 1) + nx : nu + step * i]

    def dyn(x: ca.SX, u: ca.SX) -> ca.SX:
        res = ca.DM(ra) + ca.mtimes(ca.DM(rb), ca.vertcat(*[x[k] for k in res_idx]))
        return mlp_sx(fhat, ca.vertcat(x, u)) + _embed(res, res_idx, nx)

    layout: Layout = [("u_0", 0, nu)]
    for i in range(1, n):
        layout += [(f"x_{i}", nu + step * (i - 1), nx), (f"u_{i}", nu + step * (i - 1) + nx, nu)]
    so = nu + step * (n - 1) + nx
    layout += [(f"x_{n}", nu + step * (n - 1), nx), ("s", so, ns)]
    s = v[so : so + ns]
    cons = _Constraints()
    f = rho * ca.sum1(s) + _quad(qm, x0 - x_ref)
    for i in range(n):
        x, u = x_at(i), u_at(i)
        cons.add_zero(f"dyn_{i}", x_at(i + 1) - dyn(x, u), nx)
        f = f + _quad(rm, u - u_trim)
        if i > 0:
            f = f + _quad(qm, x - x_ref)
            b = bo[nrow * (i - 1) : nrow * i]
            rows = [
                ("x_hi", [x[k] + b[k] - s[k] for k in range(nx)], x_hi),
                ("x_lo", [-x[k] + b[nx + k] - s[k] for k in range(nx)], -x_lo),
                ("u_hi", [u[k] + b[2 * nx + k] - s[nx + k] for k in range(nu)], u_hi),
                ("u_lo", [-u[k] + b[2 * nx + nu + k] - s[nx + k] for k in range(nu)], -u_lo),
            ]
            cons.add_upper(i, rows)
    f = f + _quad(qtm, x_at(n) - x_ref)
    lbx, ubx = _x_bounds(nv, u_lo, u_hi)
    lbx[so:] = 0.0
    return cons.nlp(v, p, f, (lbx, ubx), layout, n, n_backoffs=nb)
