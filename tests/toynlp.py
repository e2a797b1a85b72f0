"""A small nonlinear MPC problem with hand-written exact derivatives (numpy) and the same NLP in
CasADi SX: the test double of the Rust OCP objects' duck-typed interface.

Damped pendulum x = (angle, rate), input u (torque), horizon N, multiple shooting:
v = [u_0, x_1, u_1, x_2, ..., u_{N-1}, x_N] (3 per step).

- dynamics (2 per step, equalities): x_{k+1} - F(x_k, u_k) = 0 with
  F(x, u) = (x1 + dt x2, x2 + dt (-a sin x1 - c x2 + b u)), x_0 a parameter;
- path (1 per step k = 1..N, inequality): x1^2 + x2^2 + 0.5 x1 x2 <= r_max^2;
- objective: sum_k q1 d^2 + 0.1 d^4 + q2 x2^2 + rho u^2 + 0.3 u_k x1_{k+1}, d = x1 - ref;
- bounds: |u| <= u_max, |x2| <= 3.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

DT, A, B, C = 0.2, 4.0, 2.0, 0.3
Q1, Q2, RHO, CROSS = 4.0, 0.2, 0.1, 0.3


class ToyNlp:
    """Exact-derivative pendulum NLP with the interface of `gemsmpc._core.SampleOcp`."""

    def __init__(self, horizon: int = 6, u_max: float = 1.5, r_max: float = 2.5) -> None:
        self.N = horizon
        self.u_max = u_max
        self.r_max = r_max
        self.x0 = np.array([0.0, 0.0])
        self.ref = 1.0
        self.calls = {"eval_f_g": 0, "eval_grad_jac": 0, "eval_hess": 0}
        self.fail_when = None  # optional callable v -> bool: raise ArithmeticError then
        self._build_sparsity()

    # --- layout -----------------------------------------------------------------------------
    def iu(self, k: int) -> int:
        return 3 * k

    def ix(self, k: int) -> tuple[int, int]:
        """Indices of x_k, k >= 1."""
        return 3 * (k - 1) + 1, 3 * (k - 1) + 2

    def n_vars(self) -> int:
        return 3 * self.N

    def n_cons(self) -> int:
        return 3 * self.N

    def layout(self) -> dict:
        return {
            "u": [self.iu(k) for k in range(self.N)],
            "x": [self.ix(k) for k in range(1, self.N + 1)],
        }

    def bounds(self):
        n = self.n_vars()
        lbx, ubx = np.full(n, -np.inf), np.full(n, np.inf)
        for k in range(self.N):
            lbx[self.iu(k)], ubx[self.iu(k)] = -self.u_max, self.u_max
            _, j2 = self.ix(k + 1)
            lbx[j2], ubx[j2] = -3.0, 3.0
        lbg = np.concatenate([np.zeros(2 * self.N), np.full(self.N, -np.inf)])
        ubg = np.concatenate([np.zeros(2 * self.N), np.full(self.N, self.r_max**2)])
        return lbx, ubx, lbg, ubg

    def set_parameters(self, x0, x_ref) -> None:
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (2,):
            raise ValueError(f"x0: expected shape (2,), got {x0.shape}")
        self.x0 = x0.copy()
        self.ref = float(x_ref)

    def _state(self, v, k):
        if k == 0:
            return self.x0[0], self.x0[1]
        j1, j2 = self.ix(k)
        return v[j1], v[j2]

    # --- sparsity (deliberately not in column-major order) ------------------------------------
    def _build_sparsity(self) -> None:
        jr, jc, hr, hc = [], [], [], []
        N = self.N
        for k in range(N):
            j1, j2 = self.ix(k + 1)
            u = self.iu(k)
            # row 2k: x1' - x1 - dt x2
            jr += [2 * k]
            jc += [j1]
            if k >= 1:
                p1, p2 = self.ix(k)
                jr += [2 * k, 2 * k]
                jc += [p1, p2]
            # row 2k+1: x2' - x2 + dt a sin x1 + dt c x2 - dt b u
            jr += [2 * k + 1, 2 * k + 1]
            jc += [j2, u]
            if k >= 1:
                p1, p2 = self.ix(k)
                jr += [2 * k + 1, 2 * k + 1]
                jc += [p1, p2]
        for k in range(1, N + 1):
            j1, j2 = self.ix(k)
            jr += [2 * N + k - 1, 2 * N + k - 1]
            jc += [j2, j1]
        for k in range(N):
            u = self.iu(k)
            j1, j2 = self.ix(k + 1)
            # lower triangle: row >= col
            hr += [j2, j1, u, j1, j2]
            hc += [j1, j1, u, u, j2]
        self._jac = (np.array(jr), np.array(jc))
        self._hess = (np.array(hr), np.array(hc))

    def jac_sparsity(self):
        return self._jac

    def hess_sparsity(self):
        return self._hess

    # --- evaluations -------------------------------------------------------------------------
    def _check(self, v):
        v = np.asarray(v, dtype=float)
        if v.shape != (self.n_vars(),):
            raise ValueError(f"v: expected shape ({self.n_vars()},), got {v.shape}")
        if self.fail_when is not None and self.fail_when(v):
            raise ArithmeticError("toy NLP: evaluation failed (injected)")
        return v

    def eval_f_g(self, v):
        v = self._check(v)
        self.calls["eval_f_g"] += 1
        N = self.N
        f = 0.0
        g = np.zeros(3 * N)
        for k in range(N):
            u = v[self.iu(k)]
            x1, x2 = self._state(v, k)
            y1, y2 = self._state(v, k + 1)
            d = y1 - self.ref
            f += Q1 * d**2 + 0.1 * d**4 + Q2 * y2**2 + RHO * u**2 + CROSS * u * y1
            g[2 * k] = y1 - x1 - DT * x2
            g[2 * k + 1] = y2 - x2 + DT * A * np.sin(x1) + DT * C * x2 - DT * B * u
            g[2 * N + k] = y1**2 + y2**2 + 0.5 * y1 * y2
        return f, g

    def eval_grad_jac(self, v):
        v = self._check(v)
        self.calls["eval_grad_jac"] += 1
        N = self.N
        grad = np.zeros(self.n_vars())
        jac = []
        for k in range(N):
            ui = self.iu(k)
            u = v[ui]
            j1, j2 = self.ix(k + 1)
            y1, y2 = v[j1], v[j2]
            d = y1 - self.ref
            grad[ui] += 2 * RHO * u + CROSS * y1
            grad[j1] += 2 * Q1 * d + 0.4 * d**3 + CROSS * u
            grad[j2] += 2 * Q2 * y2
            x1, _ = self._state(v, k)
            jac.append(1.0)
            if k >= 1:
                jac += [-1.0, -DT]
            jac += [1.0, -DT * B]
            if k >= 1:
                jac += [DT * A * np.cos(x1), -1.0 + DT * C]
        for k in range(1, N + 1):
            j1, j2 = self.ix(k)
            y1, y2 = v[j1], v[j2]
            jac += [2 * y2 + 0.5 * y1, 2 * y1 + 0.5 * y2]
        return grad, np.array(jac)

    def eval_hess(self, v, sigma, lam):
        v = self._check(v)
        lam = np.asarray(lam, dtype=float)
        self.calls["eval_hess"] += 1
        N = self.N
        out = []
        for k in range(N):
            j1, j2 = self.ix(k + 1)
            d = v[j1] - self.ref
            mu = lam[2 * N + k]
            # x1_{k+1} also enters row 2(k+1)+1 through sin, if k+1 < N
            dyn = -DT * A * np.sin(v[j1]) * lam[2 * (k + 1) + 1] if k + 1 < N else 0.0
            h11 = sigma * (2 * Q1 + 1.2 * d**2) + 2 * mu + dyn
            out += [0.5 * mu, h11, sigma * 2 * RHO, sigma * CROSS, sigma * 2 * Q2 + 2 * mu]
        return np.array(out)

    def eval_all(self, v, sigma, lam):
        f, g = self.eval_f_g(v)
        grad, jac = self.eval_grad_jac(v)
        return f, g, grad, jac, self.eval_hess(v, sigma, lam)


def toy_sx(nlp: ToyNlp) -> dict:
    """The same NLP in CasADi SX (parameters baked in): {'x','f','g'}."""
    N = nlp.N
    v = ca.SX.sym("v", nlp.n_vars())
    f = 0
    g = [None] * (3 * N)
    for k in range(N):
        u = v[nlp.iu(k)]
        if k == 0:
            x1, x2 = nlp.x0[0], nlp.x0[1]
        else:
            x1, x2 = v[nlp.ix(k)[0]], v[nlp.ix(k)[1]]
        y1, y2 = v[nlp.ix(k + 1)[0]], v[nlp.ix(k + 1)[1]]
        d = y1 - nlp.ref
        f += Q1 * d**2 + 0.1 * d**4 + Q2 * y2**2 + RHO * u**2 + CROSS * u * y1
        g[2 * k] = y1 - x1 - DT * x2
        g[2 * k + 1] = y2 - x2 + DT * A * ca.sin(x1) + DT * C * x2 - DT * B * u
        g[2 * N + k] = y1**2 + y2**2 + 0.5 * y1 * y2
    return {"x": v, "f": f, "g": ca.vertcat(*g)}
