"""Robust multi-stage NMPC built with do-mpc: the external reference (issue 15).

Not a method of the paper: the tool a control engineer in Python would reach for to handle
uncertainty, do-mpc's (TU Dortmund) multi-stage NMPC, which describes the uncertainty as a
scenario tree and solves with IPOPT through CasADi. It runs on the same models and settings
as PC-SMPC, so it tells whether GEM-SMPC (and our implementation) is worth the switch.

The do-mpc model (discrete time, CasADi SX, normalised units as in our OCPs)::

    x_{k+1} = f̂(x_k, u_k) + [h_k r + (1 − h_k) r̄; 0]

- f̂ is `gemsmpc.nlp.casadi_ref.mlp_sx` of the same weights as the Rust network;
- the residual r (2, normalised state units) is do-mpc's *uncertain parameter*; its
  scenarios are our uncertainty model at the measured state, r_j = g(w_j, x_0) for the
  quadrature points w_j of N(0, I) (`scenario_points`), with the quadrature weights ω_j as
  a second uncertain parameter (`scenarios`); r̄ = Σ_j ω_j r_j;
- h_k (a time-varying parameter) is 1 inside the robust horizon (k < n_robust), and after
  it 1 (`after_robust="hold"`: do-mpc's own behaviour, the branch's residual held over the
  rest of the horizon like a fixed parameter) or 0 (`"mean"`: every scenario continues
  with the quadrature mean r̄ of the residual at x_0).

Objective: the expected quadratic cost of PC-SMPC over the scenario tree, with the same
Q, R, terminal weight Q_T (DARE + Lyapunov on f̂, `terminal.py`) and trim
(`trim.py`): Σ_j ω_j [Σ_{k<N} (x_k − x_ref)ᵀQ(·) + (u_k − u_trim)ᵀR(·) + (x_N − x_ref)ᵀQ_T(·)].
do-mpc weighs the scenarios equally (1/S per stage), so the stage and terminal terms are
multiplied by S ω_j (the branch's weight parameter); with `n_robust = 1` the weight of a
scenario is the weight of its one branch, which is why the robust horizon is 1 (a deeper
tree would need path products of weights, which do-mpc's per-branch parameter cannot give).

Constraints: the engine's boxes, as for PC-SMPC: the input box on every input (hard: do-mpc's
bounds; every scenario's inputs are applied inputs), the state box on the predicted states
x_1 .. x_{N−1} of every scenario, softened with do-mpc's soft constraints (one slack per
bound row and scenario, shared over the horizon, penalty ρ = `slack_penalty`, unweighted by
scenario: do-mpc's rule; the penalty is exact, so the optimum is the hard-constrained one
whenever that is feasible). do-mpc evaluates a constraint of stage k at x_k, so the boxes
are written on the predicted next state f̂(x_k, u_k) + residual, masked off at k = N − 1
(PC-SMPC leaves x_N free).

Warm start: do-mpc's `make_step` reuses its previous solution (unshifted) as the next guess
and passes the multipliers, which IPOPT ignores without `warm_start_init_point`; with
`ControllerConfig.warm_dual` (default) the warm solves run a second IPOPT instance on the
same do-mpc NLP with our warm options (`IpoptConfig.warm()`), swapped in for do-mpc's
solver during `make_step`. A failed warm solve is retried cold (`retry_cold`), a failed
solve falls back as in `base.py` (next input of the last good plan, else the trim input).
Cold guess: do-mpc's `set_initial_guess` (every state x_0, every input u_trim).
"""

from __future__ import annotations

import copy
import itertools
import threading
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any, Literal

import numpy as np

from gemsmpc.controllers.base import (
    SLACK_ACTIVE_TOL,
    Solution,
    check_state,
    init_model_parts,
    system_of,
)
from gemsmpc.controllers.config import ControllerConfig
from gemsmpc.controllers.trim import Trim
from gemsmpc.errors import MissingExtraError

EXTRA = "multistage"
INSTALL_HINT = (
    "the multistage controller needs do-mpc, an optional extra: "
    "pip install 'gemsmpc[multistage]' (or pip install do-mpc)"
)

ScenarioSet = Literal["nominal", "axes", "gauss-hermite"]
AfterRobust = Literal["mean", "hold"]


def timed_build(build: Any, do_mpc: Any) -> float:
    """Run `build(do_mpc)` (a controller's do-mpc setup) and return its wall time [s];
    do-mpc's setup calls numpy functions on CasADi values, so CasADi 3.8's notice about them
    is silenced for it."""
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=FutureWarning, module="casadi")
        build(do_mpc)
    return time.perf_counter() - t0


def import_do_mpc() -> Any:
    """The `do_mpc` module; `MissingExtraError` (an ImportError) naming the extra when it is
    not installed."""
    try:
        with warnings.catch_warnings():
            # do-mpc announces at import that its optional OPC UA and ONNX parts are missing
            warnings.filterwarnings("ignore", message=r"The \w+ feature is not available")
            import do_mpc
    except ImportError as exc:
        raise MissingExtraError(f"{INSTALL_HINT} ({exc})") from None
    return do_mpc


@dataclass(frozen=True)
class MultistageConfig:
    """The settings of the multistage controller that `ControllerConfig` has not.

    `scenarios`: the quadrature of w ~ N(0, I_{n_w}) that makes the scenario tree
    (`scenario_points`): "nominal" (w = 0, one scenario), "axes" (0 and ±√3 e_i, weights
    1/3 and 1/6 for n_w = 2: a degree-3 rule, 2 n_w + 1 scenarios) or "gauss-hermite"
    (the 3-point Gauss–Hermite rule per latent coordinate, tensor product, 3^n_w
    scenarios). `after_robust`: what the residual does after the robust horizon, "mean"
    (the quadrature mean at x_0) or "hold" (the branch's value, do-mpc's behaviour).
    `n_robust`: robust horizon (stages that branch); only 1 (module doc). `cse`: CasADi's
    common-subexpression elimination in the NLP's oracle (halves the cold solve times,
    docs/controllers.md).
    """

    # defaults chosen by measurement (docs/controllers.md, benches/multistage_scenario_sets.py)
    scenarios: ScenarioSet = "axes"
    after_robust: AfterRobust = "hold"
    n_robust: int = 1
    cse: bool = True

    def __post_init__(self) -> None:
        if self.scenarios not in ("nominal", "axes", "gauss-hermite"):
            raise ValueError(
                f"scenarios: 'nominal', 'axes' or 'gauss-hermite', got {self.scenarios!r}"
            )
        if self.after_robust not in ("mean", "hold"):
            raise ValueError(f"after_robust: 'mean' or 'hold', got {self.after_robust!r}")
        if isinstance(self.n_robust, bool) or self.n_robust != 1:
            raise ValueError(
                f"n_robust: only 1 is supported (do-mpc passes a scenario only its last "
                f"branch's parameter, so the quadrature weights of a deeper tree cannot enter "
                f"the cost), got {self.n_robust!r}"
            )
        if not isinstance(self.cse, bool):
            raise ValueError(f"cse: expected a bool, got {self.cse!r}")


MULTISTAGE_FIELDS = frozenset(f.name for f in fields(MultistageConfig))


def split_options(
    options: dict[str, Any], system: Any = None
) -> tuple[ControllerConfig, MultistageConfig]:
    """The controller options of the table (`--controller-config`) split into the shared
    `ControllerConfig` fields (over the defaults of `system`, default the virtual engine) and
    the `MultistageConfig` fields; ValueError naming a bad one (an unknown key names the
    fields of both)."""
    own = {k: v for k, v in options.items() if k in MULTISTAGE_FIELDS}
    rest = {k: v for k, v in options.items() if k not in MULTISTAGE_FIELDS}
    try:
        base = ControllerConfig.for_system(system).with_(**rest)
    except ValueError as exc:
        if "unknown configuration field" in str(exc):
            raise ValueError(
                f"{exc}; multistage fields: {', '.join(sorted(MULTISTAGE_FIELDS))}"
            ) from None
        raise
    return base, MultistageConfig(**own)


def scenario_points(kind: ScenarioSet, n_w: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadrature nodes (S, n_w) and weights (S,) (≥ 0, sum 1) of w ~ N(0, I_{n_w}).

    "nominal": w = 0. "axes": 0 and ±sqrt(3) e_i with weights (3 − n_w)/3 and 1/6 (exact
    for polynomials of degree 3 and for E w_i⁴ = 3; n_w ≤ 3 so that the centre weight is
    ≥ 0). "gauss-hermite": the probabilists' 3-point rule {−√3, 0, √3} with weights
    {1/6, 2/3, 1/6} per coordinate, tensor product (exact to degree 5 per coordinate).
    """
    if not isinstance(n_w, int | np.integer) or n_w < 1:
        raise ValueError(f"n_w: must be an integer >= 1, got {n_w!r}")
    if kind == "nominal":
        return np.zeros((1, n_w)), np.ones(1)
    s3 = float(np.sqrt(3.0))
    if kind == "axes":
        if n_w > 3:
            raise ValueError(f"scenarios 'axes': needs n_w <= 3 (centre weight >= 0), got {n_w}")
        pts = [np.zeros(n_w)]
        wts = [(3.0 - n_w) / 3.0]
        for i in range(n_w):
            for sgn in (1.0, -1.0):
                e = np.zeros(n_w)
                e[i] = sgn * s3
                pts.append(e)
                wts.append(1.0 / 6.0)
        return np.array(pts), np.array(wts)
    if kind == "gauss-hermite":
        nodes = (-s3, 0.0, s3)
        w1 = (1.0 / 6.0, 2.0 / 3.0, 1.0 / 6.0)
        pts_l, wts_l = [], []
        for idx in itertools.product(range(3), repeat=n_w):
            pts_l.append([nodes[i] for i in idx])
            wts_l.append(float(np.prod([w1[i] for i in idx])))
        return np.array(pts_l), np.array(wts_l)
    raise ValueError(f"scenarios: 'nominal', 'axes' or 'gauss-hermite', got {kind!r}")


@dataclass
class _Warm:
    x: np.ndarray  # do-mpc's opt_x_num
    lam_x: np.ndarray
    lam_g: np.ndarray
    u_plan: np.ndarray  # (N, n_u) normalised, quadrature-weighted mean input per stage
    used: int = 1


class MultistageController:
    """do-mpc's robust multi-stage NMPC on f̂ and the learned residual model (module doc).

    `models`: a `gemsmpc.models.Models` (f̂ and the uncertainty model; the truth-ceiling
    models give the truth-ceiling variant); `config`: the shared `ControllerConfig` (horizon,
    Q, R, boxes, slack penalty, trim rule, IPOPT options, warm start); `multistage`: the
    `MultistageConfig`. `solve(x (n_x,) physical, reference)` returns a `Solution` like the
    OCP controllers (plan and moments are the quadrature-weighted mean and covariance over
    the scenarios). ImportError naming the extra without do-mpc.
    """

    name = "multistage"
    backends = ("do-mpc",)

    def __init__(
        self,
        models: Any,
        config: ControllerConfig | None = None,
        multistage: MultistageConfig | None = None,
    ) -> None:
        do_mpc = import_do_mpc()
        self._lock = threading.RLock()
        self.config = (
            config if config is not None else ControllerConfig.for_system(system_of(models))
        )
        self.ms = multistage if multistage is not None else MultistageConfig()
        self.uncertainty = models.uncertainty
        init_model_parts(self, models, self.config)
        self._res_idx = np.array(self.system.dims.residual, dtype=np.intp)
        n_w = int(self.system.dims.n_w)
        if int(self.uncertainty.latent_dim) != n_w:
            raise ValueError(
                f"models: the uncertainty model's latent dimension is "
                f"{int(self.uncertainty.latent_dim)}, but system {self.system.name!r} has "
                f"n_w = {n_w} (latent_dim)"
            )
        self.w_points, self.w_weights = scenario_points(self.ms.scenarios, n_w)
        self.n_scenarios = int(self.w_weights.size)
        self._warm: _Warm | None = None
        self._last_good: _Warm | None = None
        self.setup_time = timed_build(self._build, do_mpc)

    # --- the do-mpc problem ---------------------------------------------------------------------
    def _build(self, do_mpc: Any) -> None:
        import casadi as ca

        from gemsmpc.nlp.casadi_ref import mlp_sx

        c, n, ns = self.config, self.config.horizon, self.n_scenarios
        nx, nu, nr = self.n_x, self.n_u, self.system.dims.n_r
        at = {k: j for j, k in enumerate(self.system.dims.residual)}
        model = do_mpc.model.Model("discrete", "SX")
        model.set_variable("_x", "x", shape=(nx, 1))
        model.set_variable("_u", "u", shape=(nu, 1))
        model.set_variable("_p", "r", shape=(nr, 1))
        model.set_variable("_p", "omega")
        model.set_variable("_tvp", "x_ref", shape=(nx, 1))
        model.set_variable("_tvp", "u_trim", shape=(nu, 1))
        model.set_variable("_tvp", "hold")
        model.set_variable("_tvp", "r_mean", shape=(nr, 1))
        model.set_variable("_tvp", "boxed")

        def next_state() -> Any:
            # the model's variables as do-mpc holds them (its structs are rebuilt by setup)
            x, u = model.x["x"], model.u["u"]
            hold = model.tvp["hold"]
            res = hold * model.p["r"] + (1 - hold) * model.tvp["r_mean"]
            full = ca.vertcat(*[res[at[k]] if k in at else 0 for k in range(nx)])
            return mlp_sx(self.networks.fhat, ca.vertcat(x, u)) + full

        model.set_rhs("x", next_state())
        model.setup()
        self.model = model
        x, u, om = model.x["x"], model.u["u"], model.p["omega"]
        x_ref, u_trim, boxed = model.tvp["x_ref"], model.tvp["u_trim"], model.tvp["boxed"]
        x_next = next_state()

        mpc = do_mpc.controller.MPC(model)
        mpc.settings.n_horizon = n
        mpc.settings.n_robust = self.ms.n_robust
        mpc.settings.t_step = 1.0
        mpc.settings.store_full_solution = False
        mpc.settings.nl_cons_single_slack = True
        mpc.settings.nlpsol_opts = self._nlpsol_opts(c.ipopt.cold())

        def quad(m: np.ndarray, d: Any) -> Any:
            return ca.mtimes([d.T, ca.DM(m), d])

        scale = ns * om  # do-mpc weighs each scenario 1/S: the quadrature weight enters here
        lterm = scale * (quad(c.q(), x - x_ref) + quad(c.r(), u - u_trim))
        mterm = scale * quad(self.terminal.QT, x - x_ref)
        mpc.set_objective(lterm=lterm, mterm=mterm)
        mpc.set_rterm(u=np.zeros(nu))  # no move penalty (PC-SMPC has none)
        mpc.bounds["lower", "_u", "u"] = self.u_lo_n
        mpc.bounds["upper", "_u", "u"] = self.u_hi_n
        rho = float(c.slack_penalty)
        mpc.set_nl_cons("x_hi", boxed * (x_next - ca.DM(self.x_hi_n)), ub=0.0,
                        soft_constraint=True, penalty_term_cons=rho)
        mpc.set_nl_cons("x_lo", boxed * (ca.DM(self.x_lo_n) - x_next), ub=0.0,
                        soft_constraint=True, penalty_term_cons=rho)

        self._p_template = mpc.get_p_template(ns)
        mpc.set_p_fun(lambda _t: self._p_template)
        self._tvp_template = mpc.get_tvp_template()
        mpc.set_tvp_fun(lambda _t: self._tvp_template)
        mpc.setup()
        self.mpc = mpc
        self._cold_solver = mpc.S
        warm_opts = {**c.ipopt.cold(), **c.ipopt.warm()}
        self._warm_solver = ca.nlpsol("S_warm", "ipopt", mpc.nlp, self._nlpsol_opts(warm_opts))
        self._index = self._solution_index()
        self._f_fun = ca.Function("objective", [mpc.nlp["x"], mpc.nlp["p"]], [mpc.nlp["f"]])
        for k in range(n + 1):
            hold_k = 1.0 if (k < self.ms.n_robust or self.ms.after_robust == "hold") else 0.0
            self._tvp_template["_tvp", k, "hold"] = hold_k
            self._tvp_template["_tvp", k, "boxed"] = 1.0 if k < n - 1 else 0.0

    def _solution_index(self) -> dict[str, np.ndarray]:
        """Positions in do-mpc's decision vector: "x" (N+1, S, n_x) (every scenario at stage
        0 is the one root node), "u" (N, S, n_u) (likewise), "eps" (S, 2, n_x) (x_hi, x_lo)."""
        import casadi as ca

        mpc, n, ns = self.mpc, self.horizon, self.n_scenarios
        pos = mpc._opt_x(ca.DM(np.arange(mpc.n_opt_x, dtype=np.float64)))

        def at(*key: Any) -> np.ndarray:
            return np.asarray(pos[key]).ravel().round().astype(np.int64)

        x = np.array([[at("_x", k, s if k else 0, -1) for s in range(ns)] for k in range(n + 1)])
        u = np.array([[at("_u", k, s if k else 0) for s in range(ns)] for k in range(n)])
        eps = np.array([[at("_eps", 0, s, name) for name in ("x_hi", "x_lo")] for s in range(ns)])
        return {"x": x, "u": u, "eps": eps}

    def _nlpsol_opts(self, ipopt: dict[str, Any]) -> dict[str, Any]:
        opts: dict[str, Any] = {f"ipopt.{k}": v for k, v in ipopt.items()}
        opts["print_time"] = False
        if self.ms.cse:
            opts["oracle_options"] = {"cse": True}
        return opts

    # --- scenarios ------------------------------------------------------------------------------
    def scenarios(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Residual scenarios at the physical state x (n_x,), or its residual states (n_r,):
        (S, n_r) in normalised state units, r_j = g(w_j, x_r) of the uncertainty model, and
        their weights (S,)."""
        x = np.asarray(x, dtype=np.float64)
        res = list(self.system.dims.residual)
        full = np.zeros(self.n_x)
        full[res] = x[res] if x.shape == (self.n_x,) else x
        return self._scenarios_n(self.norm.x_to_n(full)[res]), self.w_weights.copy()

    def _scenarios_n(self, xn2: np.ndarray) -> np.ndarray:
        return np.asarray(self.uncertainty.decode_n(self.w_points, xn2), dtype=np.float64)

    def trim(self, *reference: float) -> Trim:
        """Trim of f̂ for the reference (physical values of the tracked states), normalised,
        cached."""
        with self._lock:
            return self._trims(*reference)

    def predict(self, x_n: np.ndarray, u_n: np.ndarray, scenario: int, stage: int = 0) -> Any:
        """x_{k+1} of the do-mpc model (normalised) at x_n, u_n for `scenario`'s residual
        at `stage` (with the residual parameters of the last `set_scenarios`)."""
        p = self._p_template["_p", scenario]
        tvp = self._tvp_template["_tvp", stage]
        fn = self.model._rhs_fun
        out = fn(x_n, u_n, self.model._z(0), tvp, p, self.model._w(0))
        return np.asarray(out.full()).ravel()

    def set_scenarios(self, x_n: np.ndarray, trim: Trim) -> np.ndarray:
        """Write the scenario and reference parameters of a solve at the normalised state
        x_n; returns the residual scenarios (S, n_r)."""
        r = self._scenarios_n(x_n[self._res_idx])
        for j in range(self.n_scenarios):
            self._p_template["_p", j, "r"] = r[j]
            self._p_template["_p", j, "omega"] = float(self.w_weights[j])
        r_mean = self.w_weights @ r
        for k in range(self.config.horizon + 1):
            self._tvp_template["_tvp", k, "x_ref"] = trim.x_ref
            self._tvp_template["_tvp", k, "u_trim"] = trim.u_trim
            self._tvp_template["_tvp", k, "r_mean"] = r_mean
        return r

    # --- receding horizon -----------------------------------------------------------------------
    @property
    def horizon(self) -> int:
        return self.config.horizon

    def reset(self) -> None:
        """Forget the previous solution (the next solve starts cold)."""
        with self._lock:
            self._warm = None
            self._last_good = None

    def warm_state(self) -> Any:
        """A copy of what the next solve warm-starts from (None when cold)."""
        with self._lock:
            return copy.deepcopy(self._warm)

    def restore_warm_state(self, state: Any) -> None:
        """Continue as if the solve that left `state` (from `warm_state`) had just run."""
        state = copy.deepcopy(state)
        with self._lock:
            self._warm = state
            self._last_good = state

    def solve(
        self, x: np.ndarray, reference: float | Sequence[float], warm: bool | None = None
    ) -> Solution:
        """One receding-horizon step at the measured physical state x (n_x,) (see
        `OcpController.solve`: same arguments, same failure rule, never raises for solver
        failures)."""
        with self._lock:
            return self._solve(x, reference, warm)

    def _run(self, x_n: np.ndarray, trim: Trim, warm: _Warm | None) -> dict[str, Any]:
        import casadi as ca

        mpc = self.mpc
        if warm is None:
            # nothing of an earlier solve may leak into a cold one (a reused controller must
            # give the runs of a fresh one): zero the whole guess, slacks included
            mpc.opt_x_num.master = ca.DM.zeros(mpc.n_opt_x)
            mpc.x0 = x_n
            mpc.u0 = trim.u_trim
            mpc.set_initial_guess()
            mpc.flags["initial_run"] = False  # no multipliers passed
            mpc.S = self._cold_solver
        else:
            mpc.opt_x_num.master = ca.DM(warm.x)
            mpc.lam_x_num = warm.lam_x
            mpc.lam_g_num = warm.lam_g
            mpc.flags["initial_run"] = True
            mpc.S = self._warm_solver if self.config.warm_dual else self._cold_solver
        t0 = time.perf_counter()
        try:
            mpc.make_step(x_n)
        finally:
            mpc.S = self._cold_solver
            mpc.reset_history()
        wall = time.perf_counter() - t0
        st = mpc.solver_stats
        return {
            "success": bool(st.get("success", False)),
            "status": str(st.get("return_status", "unknown")),
            "iterations": int(st.get("iter_count", 0)),
            "wall": wall,
        }

    def _solve(
        self, x: np.ndarray, reference: float | Sequence[float], warm: bool | None
    ) -> Solution:
        t0 = time.perf_counter()
        x = check_state(x, self.system)
        trim = self._trims(*self._reference(reference))
        x_n = self.norm.x_to_n(x)
        use_warm = self._warm is not None and self.config.warm_start != "none"
        if warm is not None:
            use_warm = use_warm and warm
        retried = None
        error = None
        try:
            self.set_scenarios(x_n, trim)
            out = self._run(x_n, trim, self._warm if use_warm else None)
            if use_warm and not out["success"] and self.config.retry_cold:
                first = out
                out = self._run(x_n, trim, None)
                out["iterations"] += first["iterations"]
                out["wall"] += first["wall"]
                retried = first["status"]
        except Exception as exc:  # flag, never raise
            out = {"success": False, "status": "Exception", "iterations": 0, "wall": 0.0}
            error = f"{type(exc).__name__}: {exc}"
        return self._finish(out, x_n, trim, t0, use_warm, retried, error)

    def _objective(self) -> float:
        """do-mpc's objective at its last solution (normalised units)."""
        mpc = self.mpc
        return float(self._f_fun(mpc.opt_x_num.master, mpc.opt_p_num.master))

    def _decode(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(u (N, n_u), x mean (N+1, n_x), x cov (N+1, n_x, n_x), slacks (n_x + n_u,)),
        normalised, from
        do-mpc's solution: quadrature-weighted over the scenarios."""
        ix = self._index
        sol = np.asarray(self.mpc.opt_x_num.master.full()).ravel()
        w = self.w_weights
        xs = sol[ix["x"]]  # (N+1, S, n_x)
        us = sol[ix["u"]]  # (N, S, n_u)
        x_mean = np.einsum("s,ksi->ki", w, xs)
        d = xs - x_mean[:, None, :]
        x_cov = np.einsum("s,ksi,ksj->kij", w, d, d)
        u_plan = np.einsum("s,ksi->ki", w, us)
        eps = sol[ix["eps"]]  # (S, 2, n_x)
        slacks = np.concatenate([eps.max(axis=(0, 1)), np.zeros(self.n_u)])
        return u_plan, x_mean, x_cov, slacks

    def _finish(
        self,
        out: dict[str, Any],
        x_n: np.ndarray,
        trim: Trim,
        t0: float,
        warm: bool,
        retried: str | None,
        error: str | None,
    ) -> Solution:
        n = self.horizon
        fallback = None
        ok = out["success"]
        plan = None
        if ok:
            try:
                plan = self._decode()
            except Exception as exc:
                ok, out["status"] = False, "DecodeFailed"
                error = f"{type(exc).__name__}: {exc}"
        if ok and plan is not None:
            mpc = self.mpc
            state = _Warm(
                np.asarray(mpc.opt_x_num.master.full()).ravel().copy(),
                np.asarray(mpc.lam_x_num.full()).ravel().copy(),
                np.asarray(mpc.lam_g_num.full()).ravel().copy(),
                plan[0].copy(),
            )
            self._warm = state
            self._last_good = state
            u0_n = plan[0][0]
            u_plan, x_mean, x_cov, slacks = plan
        else:
            self._warm = None
            good = self._last_good
            if good is not None and good.used < good.u_plan.shape[0]:
                u0_n = good.u_plan[good.used]
                fallback = f"previous plan, input {good.used}"
                good.used += 1
                u_plan = good.u_plan
            else:
                u0_n = trim.u_trim
                fallback = "trim input"
                self._last_good = None
                u_plan = np.tile(trim.u_trim, (n, 1))
            x_mean = np.vstack([x_n, np.full((n, self.n_x), np.nan)])
            x_cov = np.full((n + 1, self.n_x, self.n_x), np.nan)
            slacks = np.full(self.n_x + self.n_u, np.nan)
        std = self.norm.x_std
        u0 = np.clip(self.norm.u_from_n(u0_n), self.u_lo, self.u_hi)
        return Solution(
            u0=u0,
            u_plan=self.norm.u_from_n(u_plan),
            x_mean=self.norm.x_from_n(x_mean),
            x_cov=x_cov * std[None, :, None] * std[None, None, :],
            slacks=slacks,
            slack_active=bool(np.nanmax(slacks, initial=0.0) > SLACK_ACTIVE_TOL),
            objective=self._objective() if ok else float("nan"),
            success=bool(ok),
            status=str(out["status"]),
            iterations=int(out["iterations"]),
            wall_time=time.perf_counter() - t0,
            solver_time=float(out["wall"]),
            callback_time=0.0,
            warm=bool(warm),
            fallback=fallback,
            error=error,
            retried=retried,
            x_ref=self.norm.x_from_n(trim.x_ref),
            u_trim=self.norm.u_from_n(trim.u_trim),
        )


def build(models: Any, options: dict[str, Any]) -> MultistageController:
    """The controller from the table's options (`split_options`) on the models' system."""
    base, ms = split_options(options, system_of(models))
    return MultistageController(models, base, ms)


def check_options(options: dict[str, Any], system: Any = None) -> None:
    """ValueError naming the first bad option (nothing built, do-mpc not needed)."""
    split_options(options, system)

