"""PC-SMPC and GEM-SMPC: the sample-based PCE NLP (the Rust `SampleOcp`, kind "pc" | "gem").

Decision variables per step i ≥ 1: mean x̲_i, Cholesky factor L_i (row-major lower triangle),
feedback K̃_i, feed-forward ũ_i; step 0: ũ_0 with the hard input box; global slacks s.

Cold guess: ũ_i = u_trim, x̲_i the f̂ rollout under u_trim, L_i the Cholesky factor of the
one-step residual covariance of the linear-Gaussian model (C Cᵀ on the residual states, plus
a small variance on the others), a scale the moment constraints will not be far from, and
K̃_i = 0 (`cold_gains="zero"`) or the gain template: the gains of one cold solve (from K̃ = 0)
at the trim of the training means of the tracked states (`template_reference`), made at
construction
(`cold_gains="template"`). "auto"
is the measured best: zero for both controllers with the energy-score default models
(docs/controllers.md, "Cold guess gains": the template led GEM-SMPC's cold solves at the
2.8 bar reference through ~100 iterations to worse optima).

The sample sets, the MMD pair term, the input saturation and the covariance jitter come from
the configuration (`pce_estimator`, `input_saturation`, `covariance_jitter`; the MMD kernel
from `mmd_kernel`, `mmd_bandwidth`, `mmd_smoothing`; docs/method.md,
"Expectations must be averages"); `check_last_plan` checks the last plan against a Monte
Carlo evaluation of its policy (`gemsmpc.controllers.plan_check`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from gemsmpc.controllers.base import OcpController, Plan
from gemsmpc.controllers.config import ControllerConfig
from gemsmpc.controllers.plan_check import PlanCheck, check_plan
from gemsmpc.controllers.trim import Trim
from gemsmpc.nlp.ipopt import RustNlpSolver, SolveResult
from gemsmpc.nlp.ocp import OcpOptions, mat_to_tri, tri_to_mat
from gemsmpc.nlp.threads import resolve_threads

#: Variance (normalised) of the cold guess's L on the states without a residual.
FREE_STATE_VARIANCE = 0.05


class _SampleController(OcpController):
    kind = "gem"
    default_cold_gains = "zero"

    def __init__(self, models: Any, config: ControllerConfig | None = None) -> None:
        super().__init__(models, config)
        self.gain_template: dict[str, np.ndarray] | None = None
        self.template_solution: SolveResult | None = None
        cg = self.config.cold_gains
        self.cold_gains: str = self.default_cold_gains if cg == "auto" else cg
        if self.cold_gains == "template":
            self._make_gain_template()

    def template_reference(self) -> tuple[float, ...]:
        """The reference of the gain template (physical): each tracked state at its mean
        in the training data, except the states the system's schedule holds constant, which
        keep their scheduled value."""
        sched = np.array([v for _, v in self.system.reference.schedule], dtype=np.float64)
        out = []
        for j, t in enumerate(self.system.dims.tracked):
            col = sched[:, j]
            held = len(self.system.dims.tracked) > 1 and np.all(col == col[0])
            out.append(float(col[0]) if held else float(self.norm.x_mean[t]))
        return tuple(out)

    def _make_gain_template(self) -> None:
        """Solve once from K̃ = 0 at the trim of `template_reference` and keep the gains K̃_i
        (normalised) for later cold guesses; always on the Rust NLP, so both backends start
        cold from the same guess. A failed solve leaves K̃ = 0."""
        solver = self.solver
        if self.config.backend != "rust":
            solver = RustNlpSolver(
                self._nlp, *self.ipopt_options(), crossing=self.config.crossing)
        trim = self.trim(*self.template_reference())
        solver.set_parameters(self._params(trim.x_ref, trim))
        res = solver.solve(self._cold_guess(trim.x_ref, trim), warm=False)
        if res.success:
            self.gain_template = {
                f"K_{i}": res.x[self.vsl[f"K_{i}"]].copy() for i in range(1, self.horizon)
            }
        self.template_solution = res

    def check_last_plan(
        self,
        n_draws: int = 10_000,
        seed: int | np.random.SeedSequence = 0,
        keep_draws: bool = False,
    ) -> PlanCheck | None:
        """The plan of the last solve against a Monte Carlo evaluation of the same policy
        (`gemsmpc.controllers.plan_check.check_plan`), or None if the last solve failed (or
        there was none since `reset()`)."""
        with self._lock:
            if self._last_solve is None:
                return None
            v, x_n, trim = self._last_solve
            return check_plan(self, v, x_n, trim.x_ref, trim.u_trim, n_draws, seed, keep_draws)

    def _sample_sets(self) -> Any:
        from gemsmpc.nlp.pce import PceSettings, build_sample_sets

        c = self.config
        settings = PceSettings(
            n_w=self.n_w,
            n_xi=self.n_x,
            n_draws0=c.pce0.n_draws,
            degree0=c.pce0.degree,
            lam0=c.pce0.lam,
            weights0=c.pce0.weights,
            n_draws=c.pce.n_draws,
            degree=c.pce.degree,
            lam=c.pce.lam,
            weights=c.pce.weights,
            estimator=c.pce_estimator,  # type: ignore[arg-type]
        )
        return build_sample_sets(settings, horizon=self.horizon, seed=c.pce_seed)

    @property
    def n_w(self) -> int:
        """The latent dimension of the uncertainty model (its one home: the system's
        `dims.n_w`, which the trained decoder must match; checked at construction)."""
        return int(self.system.dims.n_w)

    def _check_decoder(self) -> None:
        d = self.system.dims
        n_in, n_out = int(self.networks.decoder.n_in), int(self.networks.decoder.n_out)
        if (n_in, n_out) != (d.n_w + d.n_r, d.n_r):
            raise ValueError(
                f"models: the decoder maps R^{n_in} -> R^{n_out}, but system "
                f"{self.system.name!r} needs R^{d.n_w + d.n_r} -> R^{d.n_r} "
                f"([w (n_w = {d.n_w}), x[residual] (n_r = {d.n_r})] -> n_r)"
            )

    def saturation_widths(self) -> np.ndarray | None:
        """The saturation half-widths δ (n_u,) of the sample inputs, normalised units (a fraction
        `input_saturation` of each input's normalised box width), or None when off."""
        frac = self.config.input_saturation
        if frac == 0.0:
            return None
        return frac * (self.u_hi_n - self.u_lo_n)

    def ocp_options(self) -> OcpOptions:
        """The options of this controller's NLP (the same for both backends)."""
        c = self.config
        if not hasattr(self, "_sets"):
            self._check_decoder()
            self._sets = self._sample_sets()
        return OcpOptions(
            x_box=self.x_box_n,
            u_box=self.u_box_n,
            eps_x=c.eps_x,
            eps_u=c.eps_u,
            rho=c.slack_penalty,
            bandwidth=c.mmd_bandwidth,
            kernel=c.mmd_kernel,
            kernel_smoothing=c.mmd_smoothing,
            covariance=c.covariance_mode,
            frobenius_weight=c.frobenius_weight,
            q=c.q(),
            r=c.r(),
            q_t=self.terminal.QT,
            pair_term=self._sets.pair_term,  # type: ignore[arg-type]
            saturation=self.saturation_widths(),
            jitter=c.covariance_jitter,
            residual=self.system.dims.residual,
        )

    def _make_rust_nlp(self) -> Any:
        from gemsmpc.nlp import ocp as ocp_mod

        o = self.ocp_options()
        nlp = ocp_mod.sample_ocp(self.kind, self.networks.fhat, self.networks.decoder,
                                 self._sets, o)
        nlp.set_threads(resolve_threads(self.config.threads, nlp.horizon))
        return nlp

    def _make_casadi_nlp(self) -> Any:
        from gemsmpc.nlp import casadi_ref as ocp_casadi

        o = self.ocp_options()
        return ocp_casadi.sample_nlp(self.kind, self.networks.fhat, self.networks.decoder,
                                     self._sets, o)

    def _l_guess(self) -> np.ndarray:
        g = self.models.gaussian.normalised()
        c = np.asarray(g.C, dtype=np.float64)
        res = list(self.system.dims.residual)
        cov = np.diag([0.0 if k in res else FREE_STATE_VARIANCE for k in range(self.n_x)])
        cov[np.ix_(res, res)] += c @ c.T
        return mat_to_tri(np.linalg.cholesky(cov))

    def _params(self, x_n: np.ndarray, trim: Trim) -> dict[str, Any]:
        return {"x0": x_n, "x_ref": trim.x_ref, "u_trim": trim.u_trim}

    def _cold_guess(self, x_n: np.ndarray, trim: Trim) -> np.ndarray:
        n = self.horizon
        u = np.tile(trim.u_trim, (n, 1))
        x = self.rollout(x_n, u)
        v = np.zeros(int(self._nlp.n_vars()))
        v[self.vsl["u_0"]] = trim.u_trim
        lg = self._l_guess()
        for i in range(1, n):
            v[self.vsl[f"xbar_{i}"]] = x[i]
            v[self.vsl[f"L_{i}"]] = lg
            v[self.vsl[f"u_{i}"]] = trim.u_trim
        for name, k in (self.gain_template or {}).items():
            v[self.vsl[name]] = k
        return self._repair(v) if self.config.repair_guess else v

    def _repair(self, v: np.ndarray) -> np.ndarray:
        """Make a guess consistent with the moment equalities by propagating it: step by step,
        x̲_i and L_i become the PCE mean and the Cholesky factor of the PCE covariance of the
        samples propagated from step i−1 with the guess's inputs and gains (the parameters
        x₀, x_ref, u_trim must be set). The inputs, gains and slacks are kept."""
        v = v.copy()
        sets = self._sets
        projections = [np.asarray(sets.A0)] + [np.asarray(a) for a in sets.A]
        for i in range(1, self.horizon):
            xs = self._nlp.stage_samples(v, i - 1)  # that stage alone: the same numbers
            coef = projections[i - 1] @ xs
            eye = np.eye(self.n_x)
            cov = coef[1:].T @ coef[1:] + self.config.covariance_jitter * eye
            v[self.vsl[f"xbar_{i}"]] = coef[0]
            try:
                lm = np.linalg.cholesky(cov + 1e-10 * eye)
            except np.linalg.LinAlgError:
                lm = np.diag(np.sqrt(np.maximum(np.diag(cov), 1e-10)))
            v[self.vsl[f"L_{i}"]] = mat_to_tri(lm)
        return v

    def _shift(
        self, v: np.ndarray, lam_g: np.ndarray, lam_x: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        v1, lg, lx = super()._shift(v, lam_g, lam_x)
        return (self._repair(v1) if self.config.repair_guess else v1), lg, lx

    def _last_moments(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """PCE mean (n_x,) and covariance (n_x, n_x) of the state at step N."""
        return self._nlp.terminal_moments(v)

    def _decode(self, v: np.ndarray, x_n: np.ndarray) -> Plan:
        n = self.horizon
        u = np.array([v[self.vsl[f"u_{i}"]] for i in range(n)])
        xm = [x_n]
        cov = [np.zeros((self.n_x, self.n_x))]
        for i in range(1, n):
            xm.append(v[self.vsl[f"xbar_{i}"]].copy())
            lm = tri_to_mat(v[self.vsl[f"L_{i}"]])
            cov.append(lm @ lm.T)
        mean_n, cov_n = self._last_moments(v)
        xm.append(np.asarray(mean_n))
        cov.append(np.asarray(cov_n))
        return Plan(
            u=u,
            x_mean=np.array(xm),
            x_cov=np.array(cov),
            slacks=v[self.vsl["s"]].copy(),
            x_samples=tuple(np.asarray(x) for x in self._nlp.samples(v)),
            u_samples=tuple(np.asarray(x) for x in self._nlp.sample_inputs(v)),
            sample_weights=self._sets.expectation_weights,
        )


class PCSMPC(_SampleController):
    """PC-SMPC: PCE propagation through f̂ and the decoder, quadratic moment objective."""

    name = "pc"
    kind = "pc"


class GEMSMPC(_SampleController):
    """GEM-SMPC: PCE propagation through f̂ and the decoder, MMD objective.

    Warm start by reuse, not shift: each step has its own fixed nodes and the gains of a step
    are fitted to them, so a plan shifted onto the next step's nodes is farther from that
    step's optimum (measured, 60 closed-loop states: sound estimator median 12 warm
    iterations shifted against 6 reused, before the objective scaling; with the paper's
    estimator, which leans on the signs of its weights A[0, :], 63 against 4).
    """

    name = "gem"
    kind = "gem"
    default_warm_start = "reuse"

    def objective_scale(self) -> float:
        """100 with the sound estimator: its MMD² objective is O(1e-2) at good plans (0.002
        per step), a hundredth of the scale IPOPT's defaults (tolerances, the barrier's
        mu_init 0.1) assume; scaled, warm solves take 4 instead of 6 iterations (median, 60
        closed-loop states; docs/controllers.md). 1 with the paper's estimator (its
        objective is O(1))."""
        return 1.0 if self.config.pce_estimator == "paper" else 100.0
