"""do-mpc's NMPC on the plant's own ODE model: the peers on their home ground (issue 22).

Two labelled rows of the controller table that know what no learned controller knows: the
plant's true model structure (its ODE, `Plant.ode()`, `gemsmpc.plant.ode.OdeModel`) and the
published example's uncertainty description (its parameter scenarios):

- `dompc-ms-ode`: do-mpc's robust multi-stage NMPC with the uncertain parameters' scenario
  values (every combination, do-mpc's `set_uncertainty_values`) and the published robust
  horizon;
- `dompc-nominal-ode`: do-mpc's nominal NMPC, every parameter at its nominal value (one
  scenario, robust horizon 0).

Both are set up as a do-mpc user runs the published example (`OdeModel.published`, a
`PublishedMpc`): a continuous-time do-mpc model (CasADi SX, one variable per state and input
under the system's names, one `_p` per uncertain parameter) whose rhs is the plant's own
`rhs` (one home for the physics), the example's horizon, step, discretisation (orthogonal
collocation), scaling, objective (lterm and mterm of the tracked states, rterm move
penalties), hard bounds (the system's boxes) and soft state bounds (do-mpc's
`set_nl_cons(..., soft_constraint=True, penalty_term_cons=...)`), IPOPT with do-mpc's
defaults. One difference from the example's script: the reference of a tracked state is a
time-varying parameter (`_tvp` `ref_<state>`) set from the study's reference at each solve,
so a reference change of a study protocol is followed (the example's constant target is the
value of the system's schedule).

Receding horizon as do-mpc's `make_step` does it: its previous solution (unshifted) is the
next initial guess, the move penalty of the first input is against do-mpc's previous
output `u0` (zero at a run's start: do-mpc's default, the example sets none). A run starts
cold: `reset()` makes the next solve zero the guess, set `x0` to the measured state and
`u0` to zero and call `set_initial_guess()`, exactly the example's start, so a reused
controller gives the runs of a fresh one. A failed IPOPT solve applies what do-mpc returns
(its last iterate's first input, as the example's loop does), recorded as not successful
with `fallback` naming it.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gemsmpc.controllers.base import SLACK_ACTIVE_TOL
from gemsmpc.controllers.multistage import import_do_mpc, timed_build
from gemsmpc.plant.interface import require_ode
from gemsmpc.plant.ode import OdeModel
from gemsmpc.system import System

#: The rows' options (`--controller-config '{"dompc-ms-ode": {...}}'`): horizon, robust
#: horizon (multi-stage only), extra IPOPT options (do-mpc's defaults otherwise).
OPTIONS = ("n_horizon", "n_robust", "ipopt")

#: `fallback` of a decision whose solve failed (do-mpc's returned input is applied).
FAILED_SOLVE = "do-mpc's input after a failed solve"


@dataclass
class DompcSolution:
    """One solve of a do-mpc ODE row (a `gemsmpc.controllers.base.Decision`). `slacks`: the
    soft bounds' slacks (largest over the scenarios), each divided by its state's box
    width; `solver_time`: the wall time of do-mpc's `make_step` [s] (IPOPT and do-mpc's
    bookkeeping; `wall_time` adds the reference's parameters and the slacks' read-out)."""

    u0: np.ndarray
    status: str
    success: bool
    iterations: int
    wall_time: float
    slacks: np.ndarray = field(default_factory=lambda: np.zeros(0))
    slack_active: bool = False
    fallback: str | None = None
    solver_time: float = float("nan")


def check_options(options: dict[str, Any], robust: bool) -> None:
    """ValueError naming the first bad option (nothing built, do-mpc not needed)."""
    known = OPTIONS if robust else tuple(o for o in OPTIONS if o != "n_robust")
    bad = sorted(set(options) - set(known))
    if bad:
        raise ValueError(f"unknown option(s) {', '.join(bad)} (known: {', '.join(known)})")
    for key in ("n_horizon", "n_robust"):
        if key in options:
            v = options[key]
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < (
                    1 if key == "n_horizon" else 0):
                raise ValueError(f"{key}: expected an integer >= "
                                 f"{1 if key == 'n_horizon' else 0}, got {v!r}")
    if "n_robust" in options and "n_horizon" in options and \
            options["n_robust"] > options["n_horizon"]:
        raise ValueError("n_robust: must not exceed n_horizon")
    ipopt = options.get("ipopt", {})
    if not isinstance(ipopt, dict) or not all(isinstance(k, str) for k in ipopt):
        raise ValueError(f"ipopt: expected an object of IPOPT options, got {ipopt!r}")


class DompcOdeController:
    """do-mpc's NMPC on the plant's ODE model (module doc).

    `DompcOdeController(system, plant, robust=True, n_horizon=None, n_robust=None,
    ipopt=None)`: `robust` the multi-stage row (every scenario combination of the
    parameters), else the nominal row; `n_horizon`, `n_robust` override the published
    setup's; `ipopt` extra IPOPT options. ValueError (one line) for a plant without `ode()`,
    or without a published setup; ImportError naming the extra without do-mpc.
    """

    backends = ("do-mpc",)

    def __init__(self, system: System, plant: Any, robust: bool = True,
                 n_horizon: int | None = None, n_robust: int | None = None,
                 ipopt: dict[str, Any] | None = None) -> None:
        opts = {k: v for k, v in (("n_horizon", n_horizon), ("n_robust", n_robust),
                                  ("ipopt", ipopt)) if v is not None}
        check_options(opts, robust)
        self.system = system
        self.robust = bool(robust)
        self.name = "dompc-ms-ode" if robust else "dompc-nominal-ode"
        self.ode: OdeModel = require_ode(plant, system, f"controller {self.name!r}")
        pub = self.ode.published
        if pub is None:
            raise ValueError(f"controller {self.name!r} runs a published MPC setup of the "
                             f"plant's ODE; the ode() of system {system.name!r} has none "
                             "(OdeModel.published)")
        self.published = pub
        self.n_horizon = int(pub.n_horizon if n_horizon is None else n_horizon)
        self.n_robust = int(pub.n_robust if n_robust is None else n_robust) if robust else 0
        if self.n_robust > self.n_horizon:
            raise ValueError(f"n_robust ({self.n_robust}) exceeds n_horizon ({self.n_horizon})")
        self.ipopt = dict(ipopt or {})
        self.n_scenarios = self.ode.n_scenarios if robust else 1
        self._tracked = list(system.reference.tracked)
        self._fresh = True
        self.setup_time = timed_build(self._build, import_do_mpc())

    # --- the do-mpc problem ---------------------------------------------------------------------
    def _build(self, do_mpc: Any) -> None:
        import casadi as ca

        s, ode, pub = self.system, self.ode, self.published
        model = do_mpc.model.Model("continuous", "SX")
        xs = [model.set_variable("_x", n, shape=(1, 1)) for n in s.state_names]
        us = [model.set_variable("_u", n, shape=(1, 1)) for n in s.input_names]
        ps = [model.set_variable("_p", p.name) for p in ode.parameters]
        refs = {t: model.set_variable("_tvp", f"ref_{t}") for t in self._tracked}
        dx = ode.rhs(ca.vertcat(*xs), ca.vertcat(*us), *ps, xp=ca)
        dx = ca.vertcat(*dx) if isinstance(dx, list | tuple) else dx
        for i, n in enumerate(s.state_names):
            model.set_rhs(n, dx[i])
        model.setup()
        self.model = model

        mpc = do_mpc.controller.MPC(model)
        st = mpc.settings
        st.n_horizon = self.n_horizon
        st.n_robust = self.n_robust
        st.open_loop = 0
        st.t_step = float(ode.t_step)
        for key, value in pub.discretisation.items():
            setattr(st, key, value)
        st.store_full_solution = False  # the example stores it for its plots; no effect on u
        st.supress_ipopt_output()
        if self.ipopt:
            st.nlpsol_opts.update({f"ipopt.{k}": v for k, v in self.ipopt.items()})
        for name, factor in pub.scaling.items():
            kind = "_x" if name in s.state_names else "_u"
            mpc.scaling[kind, name] = float(factor)

        x_of = dict(zip(s.state_names, xs, strict=True))
        lterm = sum(float(w) * (x_of[t] - refs[t]) ** 2 for t, w in pub.lterm.items())
        mterm = sum(float(w) * (x_of[t] - refs[t]) ** 2 for t, w in pub.mterm.items())
        mpc.set_objective(lterm=lterm + ca.DM(0.0), mterm=mterm + ca.DM(0.0))
        mpc.set_rterm(**{n: float(w) for n, w in pub.rterm.items()})

        soft = {(b.state, b.side): b for b in pub.soft}
        for i, n in enumerate(s.state_names):
            if (n, "lower") not in soft:
                mpc.bounds["lower", "_x", n] = float(s.x_low[i])
            if (n, "upper") not in soft:
                mpc.bounds["upper", "_x", n] = float(s.x_high[i])
        for i, n in enumerate(s.input_names):
            mpc.bounds["lower", "_u", n] = float(s.u_low[i])
            mpc.bounds["upper", "_u", n] = float(s.u_high[i])
        self._soft_names: list[str] = []
        self._soft_width: list[float] = []
        for b in pub.soft:
            expr, ub = (x_of[b.state], b.value) if b.side == "upper" else \
                (-x_of[b.state], -b.value)
            cname = b.state if b.side == "upper" else f"{b.state}_lower"
            mpc.set_nl_cons(cname, expr, ub=float(ub), soft_constraint=True,
                            penalty_term_cons=float(b.penalty))
            self._soft_names.append(cname)
            i = s.state_index(b.state)
            self._soft_width.append(float(s.x_high[i] - s.x_low[i]))

        if self.robust:
            values = {p.name: np.array(p.values) for p in ode.parameters}
        else:
            values = {p.name: np.array([p.nominal]) for p in ode.parameters}
        if values:
            mpc.set_uncertainty_values(**values)
        self._tvp = mpc.get_tvp_template()
        mpc.set_tvp_fun(lambda _t: self._tvp)
        mpc.setup()
        self.mpc = mpc
        self._eps_index = self._slack_index() if self._soft_names else np.zeros((0, 0), int)

    # --- receding horizon -----------------------------------------------------------------------
    @property
    def horizon(self) -> int:
        return self.n_horizon

    def reset(self) -> None:
        """Start the next run cold (module doc): the next solve starts as the example."""
        self._fresh = True

    def _set_reference(self, reference: Any) -> None:
        ref = np.asarray(reference, dtype=np.float64).reshape(-1)
        if ref.shape != (len(self._tracked),):
            raise ValueError(f"reference: expected shape ({len(self._tracked)},) = "
                             f"(n_tracked,) of system {self.system.name!r}, got {ref.shape}")
        for k in range(self.n_horizon + 1):
            for t, v in zip(self._tracked, ref, strict=True):
                self._tvp["_tvp", k, f"ref_{t}"] = float(v)

    def solve(self, x: np.ndarray, reference: Any) -> DompcSolution:
        """One `make_step` at the measured state x (n_x,, physical) for the reference
        (n_tracked,)."""
        import casadi as ca

        t0 = time.perf_counter()
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        if x.shape != (self.system.dims.n_x,):
            raise ValueError(f"x: expected shape ({self.system.dims.n_x},) = (n_x,) of system "
                             f"{self.system.name!r}, got {x.shape}")
        self._set_reference(reference)
        mpc = self.mpc
        x0 = x.reshape(-1, 1)
        if self._fresh:
            mpc.opt_x_num.master = ca.DM.zeros(mpc.n_opt_x)
            mpc.x0 = x0
            mpc.u0 = np.zeros((self.system.dims.n_u, 1))
            mpc.set_initial_guess()
            mpc.flags["initial_run"] = False
            self._fresh = False
        t_step = time.perf_counter()
        try:
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", category=FutureWarning, module="casadi")
                u0 = np.asarray(mpc.make_step(x0), dtype=np.float64).reshape(-1)
            t_step = time.perf_counter() - t_step
        finally:
            mpc.reset_history()
        stats = mpc.solver_stats
        ok = bool(stats.get("success", False))
        slacks = self._slacks()
        return DompcSolution(
            u0=u0,
            status=str(stats.get("return_status", "unknown")),
            success=ok,
            iterations=int(stats.get("iter_count", -1)),
            wall_time=time.perf_counter() - t0,
            slacks=slacks,
            slack_active=bool(np.max(slacks, initial=0.0) > SLACK_ACTIVE_TOL),
            fallback=None if ok else FAILED_SOLVE,
            solver_time=t_step,
        )

    def _slack_index(self) -> np.ndarray:
        """Positions in do-mpc's decision vector of the soft bounds' slacks that enter the
        problem: (used (stage, scenario) pairs, n_soft). do-mpc has one slack per stage and
        scenario (`nl_cons_single_slack` off) and uses, at stage k, the first
        n_combinations^min(k, n_robust) scenarios; the others are free variables."""
        import casadi as ca

        mpc = self.mpc
        pos = mpc._opt_x(ca.DM(np.arange(mpc.n_opt_x, dtype=np.float64)))
        n_eps = 1 if mpc.settings.nl_cons_single_slack else self.n_horizon
        rows = []
        for k in range(n_eps):
            for sc in range(int(mpc.n_combinations) ** min(k, self.n_robust)):
                rows.append([int(round(float(pos["_eps", k, sc, n]))) for n in self._soft_names])
        return np.asarray(rows, dtype=np.int64).reshape(-1, len(self._soft_names))

    def _slacks(self) -> np.ndarray:
        """The soft bounds' slacks (largest over the used stages and scenarios) / box width."""
        if not self._soft_names:
            return np.zeros(0)
        sol = np.asarray(self.mpc.opt_x_num_unscaled.master.full()).ravel()
        per = np.abs(sol[self._eps_index]).max(axis=0)
        return per / np.asarray(self._soft_width)


def build(system: System, plant: Any, options: dict[str, Any], robust: bool
          ) -> DompcOdeController:
    """The row's controller from its options (`OPTIONS`)."""
    check_options(options, robust)
    return DompcOdeController(system, plant, robust=robust, **options)


__all__ = ["DompcOdeController", "DompcSolution", "FAILED_SOLVE", "OPTIONS", "build",
           "check_options"]
