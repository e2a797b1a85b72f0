"""Pure CasADi (SX) formulation of the same NLPs as :mod:`gemsmpc.nlp.ocp` (the Rust core): an
independent reference for tests and the basis of a ``casadi`` backend.

:func:`sample_nlp` and :func:`mean_nlp` take the same arguments as
:func:`gemsmpc.nlp.ocp.sample_ocp` and :func:`gemsmpc.nlp.ocp.mean_ocp` and return a
:class:`CasadiNlp`: symbols ``v`` (decision vector, same layout as the Rust NLP) and ``p``
(parameters), expressions ``f`` and ``g``, and the bounds. The networks are rebuilt
symbolically from the weights of the :class:`gemsmpc._core.Mlp` objects.

Parameters ``p``: ``[x0 (3), x_ref (3), u_trim (3)]`` for the sample NLP, followed by the
backoffs ``(N-1, 12)`` row-major for the mean NLP (see :meth:`CasadiNlp.parameters`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import casadi as ca
import numpy as np
import numpy.typing as npt

from gemsmpc._core import Mlp
from gemsmpc.nlp.ocp import (
    DEFAULT_KERNEL_SMOOTHING,
    MMD_KERNELS,
    TRI,
    MmdKernelName,
    SampleSetsLike,
    _box,
    kappa,
    pair_term_of,
)
from gemsmpc.nlp.ocp import _matrix as _checked_matrix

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


def _matrix(name: str, m: npt.ArrayLike | None, default: F64) -> F64:
    """The (3, 3) weight, checked as for the Rust NLP; `default` is the Rust core's."""
    a = _checked_matrix(name, m)
    return default if a is None else a


def _x_bounds(nv: int, u_lo: F64, u_hi: F64) -> tuple[F64, F64]:
    """Bounds of v: u_0 in its box, everything else free (callers add their own)."""
    lbx = np.full(nv, -np.inf)
    ubx = np.full(nv, np.inf)
    lbx[0:3], ubx[0:3] = u_lo, u_hi
    return lbx, ubx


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
    """Mean (3 × 1) and covariance X̃ᵀX̃ (3 × 3) of the samples through projection A."""
    xbar = ca.horzcat(*xs).T  # n × 3
    xhat = ca.mtimes(ca.DM(a), xbar)  # P × 3
    xt = xhat[1:, :]
    return xhat[0, :].T, ca.mtimes(xt.T, xt)


def sample_nlp(
    kind: Literal["gem", "pc"],
    fhat: Mlp,
    decoder: Mlp,
    sample_sets: SampleSetsLike,
    *,
    x_box: npt.ArrayLike,
    u_box: npt.ArrayLike,
    eps_x: float = 0.95,
    eps_u: float = 0.95,
    rho: float = 1e3,
    bandwidth: float = 2.5,
    kernel: MmdKernelName = "gaussian",
    kernel_smoothing: float = DEFAULT_KERNEL_SMOOTHING,
    covariance: Literal["equality", "frobenius"] = "equality",
    frobenius_weight: float = 1e2,
    q: npt.ArrayLike | None = None,
    r: npt.ArrayLike | None = None,
    q_t: npt.ArrayLike | None = None,
    sigma_smoothing: float = 1e-6,
    pair_term: Literal["paper", "product"] | None = None,
    saturation: npt.ArrayLike | None = None,
    jitter: float = 0.0,
) -> CasadiNlp:
    """GEM-SMPC / PC-SMPC as CasADi SX (same layout, constraints and objective as the Rust
    ``SampleOcp``, including the pair term, the MMD kernel and the input saturation; see
    :func:`gemsmpc.nlp.ocp.sample_ocp`)."""
    if kind not in ("gem", "pc"):
        raise ValueError(f"kind: expected 'gem' or 'pc', got {kind!r}")
    if covariance not in ("equality", "frobenius"):
        raise ValueError(f"covariance: expected 'equality' or 'frobenius', got {covariance!r}")
    pair = pair_term_of(sample_sets) if pair_term is None else pair_term
    if pair not in ("paper", "product"):
        raise ValueError(f"pair_term: expected 'paper' or 'product', got {pair!r}")
    if kernel not in MMD_KERNELS:
        raise ValueError(
            f"kernel: expected one of {', '.join(map(repr, MMD_KERNELS))}, got {kernel!r}"
        )
    if not (np.isfinite(kernel_smoothing) and kernel_smoothing > 0):
        raise ValueError(f"kernel_smoothing must be finite and > 0, got {kernel_smoothing}")
    mmd_kernel = _Kernel(kernel, float(bandwidth), float(kernel_smoothing))
    x_lo, x_hi = _box("x_box", x_box)
    u_lo, u_hi = _box("u_box", u_box)
    sat = None if saturation is None else np.asarray(saturation, dtype=np.float64).reshape(-1)
    if sat is not None:
        width = u_hi - u_lo
        if sat.shape != (3,) or not np.all(np.isfinite(width)) or not np.all(
            (sat > 0) & (2 * sat <= width)
        ):
            raise ValueError(
                f"saturation: need 3 half-widths with 0 < 2 delta <= hi - lo of a finite "
                f"input box, got {sat} for widths {width}"
            )
    qm, rm = _matrix("q", q, Q_DEFAULT), _matrix("r", r, R_DEFAULT)
    qtm = _matrix("q_t", q_t, Q_DEFAULT)
    kx, ku = kappa(eps_x), kappa(eps_u)
    d2 = sigma_smoothing**2
    z0 = np.asarray(sample_sets.z0, dtype=np.float64)
    a0 = np.asarray(sample_sets.A0, dtype=np.float64)
    zs = [np.asarray(z, dtype=np.float64) for z in sample_sets.z]
    As = [np.asarray(a, dtype=np.float64) for a in sample_sets.A]
    n = len(zs) + 1
    nv = 3 + 21 * (n - 1) + 6
    v = ca.SX.sym("v", nv)
    p = ca.SX.sym("p", 9)
    x0, x_ref, u_trim = p[0:3], p[3:6], p[6:9]

    layout: Layout = [("u_0", 0, 3)]
    blocks = []
    for i in range(1, n):
        o = 3 + 21 * (i - 1)
        layout += [(f"xbar_{i}", o, 3), (f"L_{i}", o + 3, 6), (f"K_{i}", o + 9, 9)]
        layout += [(f"u_{i}", o + 18, 3)]
        lm = ca.SX.zeros(3, 3)
        for k, (a, b) in enumerate(TRI):
            lm[a, b] = v[o + 3 + k]
        km = ca.reshape(v[o + 9 : o + 18], 3, 3).T  # row-major
        blocks.append({"xm": v[o : o + 3], "L": lm, "K": km, "u": v[o + 18 : o + 21]})
    so = 3 + 21 * (n - 1)
    layout.append(("s", so, 6))
    s = v[so : so + 6]
    u0 = v[0:3]

    # Propagation: samples of x_1 .. x_N.
    y0 = mlp_sx(fhat, ca.vertcat(x0, u0))
    samples: list[list[ca.SX]] = []
    cur = []
    for j in range(z0.shape[0]):
        res = mlp_sx(decoder, ca.vertcat(ca.DM(z0[j]), x0[0], x0[1]))
        cur.append(y0 + ca.vertcat(res, 0))
    samples.append(cur)
    # The inputs the samples of steps 1..N-1 are propagated with (saturated if asked).
    sample_u: list[list[ca.SX]] = []
    for i in range(1, n):
        blk = blocks[i - 1]
        cur = []
        us = []
        for row in zs[i - 1]:
            xi, w = ca.DM(row[:3]), ca.DM(row[3:])
            x = ca.mtimes(blk["L"], xi) + blk["xm"]
            u = ca.mtimes(blk["K"], xi) + blk["u"]
            if sat is not None:
                parts = [_saturate(u[r], u_lo[r], u_hi[r], sat[r]) for r in range(3)]
                u = ca.vertcat(*parts)
            us.append(u)
            res = mlp_sx(decoder, ca.vertcat(w, x[0], x[1]))
            cur.append(mlp_sx(fhat, ca.vertcat(x, u)) + ca.vertcat(res, 0))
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
            cov = cov + float(jitter) * ca.SX.eye(3)
        llt = ca.mtimes(blk["L"], blk["L"].T)
        cons.add_zero(f"mean_{i}", mean - blk["xm"], 3)
        if covariance == "equality":
            cons.add_zero(f"cov_{i}", ca.vertcat(*[cov[a, b] - llt[a, b] for a, b in TRI]), 6)
        else:
            e = cov - llt
            f = f + frobenius_weight * ca.sum1(ca.sum2(e * e))
        sig = [ca.sqrt(ca.sumsqr(blk["L"][rr, :]) + d2) for rr in range(3)]
        tau = [ca.sqrt(ca.sumsqr(blk["K"][rr, :]) + d2) for rr in range(3)]
        rows = [
            ("x_hi", [blk["xm"][rr] + kx * sig[rr] - s[rr] for rr in range(3)], x_hi),
            ("x_lo", [-blk["xm"][rr] + kx * sig[rr] - s[rr] for rr in range(3)], -x_lo),
            ("u_hi", [blk["u"][rr] + ku * tau[rr] - s[3 + rr] for rr in range(3)], u_hi),
            ("u_lo", [-blk["u"][rr] + ku * tau[rr] - s[3 + rr] for rr in range(3)], -u_lo),
        ]
        cons.add_upper(i, rows)
        if sat is None:
            f = f + _quad(rm, blk["u"] - u_trim)
        else:
            # The input terms through the saturated samples, weights a = A_i[0, :].
            a = projections[i][0]
            us = sample_u[i - 1]
            if kind == "gem":
                ubar = sum((float(a[j]) * us[j] for j in range(len(us))), ca.SX.zeros(3))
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
    for i in range(1, n):
        o = 3 + 21 * (i - 1) + 3
        lbx[[o, o + 2, o + 5]] = 0.0
    lbx[so : so + 6] = 0.0
    return cons.nlp(v, p, f, (lbx, ubx), layout, n)


def mean_nlp(
    fhat: Mlp,
    horizon: int,
    *,
    x_box: npt.ArrayLike,
    u_box: npt.ArrayLike,
    rho: float = 1e3,
    q: npt.ArrayLike | None = None,
    r: npt.ArrayLike | None = None,
    q_t: npt.ArrayLike | None = None,
    residual_a: npt.ArrayLike | None = None,
    residual_b: npt.ArrayLike | None = None,
) -> CasadiNlp:
    """NMPC / Gaussian SMPC mean NLP as CasADi SX (same layout as the Rust ``MeanOcp``)."""
    n = int(horizon)
    if n < 1:
        raise ValueError(f"horizon: must be >= 1, got {horizon}")
    x_lo, x_hi = _box("x_box", x_box)
    u_lo, u_hi = _box("u_box", u_box)
    qm, rm = _matrix("q", q, Q_DEFAULT), _matrix("r", r, R_DEFAULT)
    qtm = _matrix("q_t", q_t, Q_DEFAULT)
    ra = np.zeros(2) if residual_a is None else np.asarray(residual_a, dtype=np.float64)
    rb = np.zeros((2, 2)) if residual_b is None else np.asarray(residual_b, dtype=np.float64)
    nv = 6 * n + 6
    nb = 12 * (n - 1)
    v = ca.SX.sym("v", nv)
    p = ca.SX.sym("p", 9 + nb)
    x0, x_ref, u_trim = p[0:3], p[3:6], p[6:9]
    bo = p[9:]

    def x_at(i: int) -> ca.SX:
        return x0 if i == 0 else v[3 + 6 * (i - 1) : 6 + 6 * (i - 1)]

    def u_at(i: int) -> ca.SX:
        return v[0:3] if i == 0 else v[6 + 6 * (i - 1) : 9 + 6 * (i - 1)]

    def dyn(x: ca.SX, u: ca.SX) -> ca.SX:
        res = ca.DM(ra) + ca.mtimes(ca.DM(rb), x[0:2])
        return mlp_sx(fhat, ca.vertcat(x, u)) + ca.vertcat(res, 0)

    layout: Layout = [("u_0", 0, 3)]
    for i in range(1, n):
        layout += [(f"x_{i}", 3 + 6 * (i - 1), 3), (f"u_{i}", 6 + 6 * (i - 1), 3)]
    layout += [(f"x_{n}", 3 + 6 * (n - 1), 3), ("s", 6 * n, 6)]
    s = v[6 * n : 6 * n + 6]
    cons = _Constraints()
    f = rho * ca.sum1(s) + _quad(qm, x0 - x_ref)
    for i in range(n):
        x, u = x_at(i), u_at(i)
        cons.add_zero(f"dyn_{i}", x_at(i + 1) - dyn(x, u), 3)
        f = f + _quad(rm, u - u_trim)
        if i > 0:
            f = f + _quad(qm, x - x_ref)
            b = bo[12 * (i - 1) : 12 * i]
            rows = [
                ("x_hi", [x[k] + b[k] - s[k] for k in range(3)], x_hi),
                ("x_lo", [-x[k] + b[3 + k] - s[k] for k in range(3)], -x_lo),
                ("u_hi", [u[k] + b[6 + k] - s[3 + k] for k in range(3)], u_hi),
                ("u_lo", [-u[k] + b[9 + k] - s[3 + k] for k in range(3)], -u_lo),
            ]
            cons.add_upper(i, rows)
    f = f + _quad(qtm, x_at(n) - x_ref)
    lbx, ubx = _x_bounds(nv, u_lo, u_hi)
    lbx[6 * n :] = 0.0
    return cons.nlp(v, p, f, (lbx, ubx), layout, n, n_backoffs=nb)
