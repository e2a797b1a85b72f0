"""Nominal NMPC and Gaussian SMPC: multiple shooting on the mean (the Rust `MeanOcp`).

- NMPC: f̂ alone (no residual model), quadratic objective on the nominal trajectory, the box
  constraints softened by the global slacks (zero backoffs).
- Gaussian SMPC: mean dynamics f̂(x, u) + E (a + B x_r) with the linear-Gaussian residual
  model on the residual states r (E embeds them into the state);
  covariances propagated by linearising f̂ along the previous plan (shifted; the cold guess
  on the first solve), see `gaussian.py`; state backoffs κ_x σ in the Cantelli constraints.
  The covariance is fixed during a solve, so Tr(Q Σ) is a constant and the quadratic
  objective on the means is the paper's objective_ref up to that constant.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from gemsmpc.controllers.base import OcpController, Plan, system_of
from gemsmpc.controllers.config import ControllerConfig
from gemsmpc.controllers.gaussian import propagate_covariance, state_backoffs
from gemsmpc.controllers.trim import Trim
from gemsmpc.nlp.ocp import OcpOptions


class _MeanController(OcpController):
    uses_residual = False

    def __init__(self, models: Any, config: Any = None) -> None:
        system = system_of(models)
        d = system.dims
        # a slice when the residual states are contiguous (the engine's 0, 1): views, no
        # fancy-index copies on the per-step path
        res = d.residual
        contiguous = res == tuple(range(res[0], res[0] + len(res)))
        self._res_idx: Any = (slice(res[0], res[0] + len(res)) if contiguous
                              else np.array(res, dtype=np.intp))
        self._res_a = np.zeros(d.n_r)
        self._res_b = np.zeros((d.n_r, d.n_r))
        self._res_c = np.zeros((d.n_r, d.n_w))
        if self.uses_residual:
            g = models.gaussian.normalised()
            self._res_a = np.asarray(g.a, dtype=np.float64)
            self._res_b = np.asarray(g.B, dtype=np.float64)
            self._res_c = np.asarray(g.C, dtype=np.float64)
        n = (config if config is not None else ControllerConfig.for_system(system)).horizon
        self._backoffs = np.zeros((max(n - 1, 0), 2 * d.n_x + 2 * d.n_u))
        self._cov = np.zeros((n + 1, d.n_x, d.n_x))
        super().__init__(models, config)

    # --- model ---------------------------------------------------------------------------------
    def _mean_step(self, x_n: np.ndarray, u_n: np.ndarray) -> np.ndarray:
        y = self.fhat.step(x_n, u_n)
        r = self._res_idx
        y[r] += self._res_a + self._res_b @ x_n[r]
        return y

    def ocp_options(self) -> OcpOptions:
        """The options of this controller's NLP (the same for both backends)."""
        res = self.uses_residual
        return OcpOptions(
            x_box=self.x_box_n,
            u_box=self.u_box_n,
            rho=self.config.slack_penalty,
            q=self.config.q(),
            r=self.config.r(),
            q_t=self.terminal.QT,
            residual=self.system.dims.residual if res else None,
            residual_a=self._res_a if res else None,
            residual_b=self._res_b if res else None,
        )

    def _make_rust_nlp(self) -> Any:
        from gemsmpc.nlp import ocp as ocp_mod

        return ocp_mod.mean_ocp(self.networks.fhat, self.horizon, self.ocp_options())

    def _make_casadi_nlp(self) -> Any:
        from gemsmpc.nlp import casadi_ref as ocp_casadi

        return ocp_casadi.mean_nlp(self.networks.fhat, self.horizon, self.ocp_options())

    # --- layout --------------------------------------------------------------------------------
    def _unpack(self, v: np.ndarray, x_n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Inputs (N, n_u) and states (N+1, n_x) (row 0 = x_n) of a decision vector."""
        n = self.horizon
        u = np.array([v[self.vsl[f"u_{i}"]] for i in range(n)])
        x = np.array([x_n] + [v[self.vsl[f"x_{i}"]] for i in range(1, n + 1)])
        return u, x

    def _pack(self, u: np.ndarray, x: np.ndarray, s: np.ndarray) -> np.ndarray:
        v = np.zeros(int(self._nlp.n_vars()))
        for i in range(self.horizon):
            v[self.vsl[f"u_{i}"]] = u[i]
        for i in range(1, self.horizon + 1):
            v[self.vsl[f"x_{i}"]] = x[i]
        v[self.vsl["s"]] = s
        return v

    # --- hooks ---------------------------------------------------------------------------------
    def _params(self, x_n: np.ndarray, trim: Trim) -> dict[str, Any]:
        return {
            "x0": x_n,
            "x_ref": trim.x_ref,
            "u_trim": trim.u_trim,
            "backoffs": np.ascontiguousarray(self._backoffs.ravel()),
        }

    def _cold_guess(self, x_n: np.ndarray, trim: Trim) -> np.ndarray:
        u = np.tile(trim.u_trim, (self.horizon, 1))
        return self._pack(u, self.rollout(x_n, u), np.zeros(self.n_x + self.n_u))

    def _covariances(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.zeros((self.horizon + 1, self.n_x, self.n_x))

    def _decode(self, v: np.ndarray, x_n: np.ndarray) -> Plan:
        u, x = self._unpack(v, x_n)
        return Plan(u=u, x_mean=x, x_cov=self._covariances(x, u), slacks=v[self.vsl["s"]].copy())


class NMPC(_MeanController):
    """Nominal NMPC: f̂ alone, quadratic objective, softened boxes."""

    name = "nmpc"


class GaussianSMPC(_MeanController):
    """Gaussian SMPC: linear-Gaussian residual, linearised covariance, Cantelli backoffs."""

    name = "gaussian"
    uses_residual = True

    def _covariances(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The covariances behind this solve's backoffs (linearised along the start plan)."""
        return self._cov.copy()

    def _linearised_covariances(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        jac = np.array([self.fhat.jac_x_u(x[i], u[i])[0] for i in range(self.horizon)])
        return propagate_covariance(jac, self._res_b, self._res_c, self.system.dims.residual)

    def _before_solve(self, x_n: np.ndarray, trim: Trim, warm: bool) -> None:
        # linearise along the plan the solver starts from
        if warm and self._warm is not None:
            v0 = self._warm.v[self._vshift] if self.warm_mode == "shift" else self._warm.v
            u, x = self._unpack(v0, x_n)
        else:
            u = np.tile(trim.u_trim, (self.horizon, 1))
            x = self.rollout(x_n, u)
        self._cov = self._linearised_covariances(x, u)
        b = state_backoffs(self._cov, self.config.kappa_x)
        n, nx = self.horizon, self.n_x
        self._backoffs = np.zeros((n - 1, 2 * nx + 2 * self.n_u))
        self._backoffs[:, 0:nx] = b[1:n]
        self._backoffs[:, nx : 2 * nx] = b[1:n]
