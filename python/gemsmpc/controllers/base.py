"""The common receding-horizon machinery of the four controllers.

`OcpController.solve(x, reference)` normalises the measured state, looks up the trim of the
reference, sets the OCP's parameters, builds the initial guess (the previous solution shifted
by one step, or reused as is, with its multipliers: a primal-dual warm start; or a cold guess
from a rollout at the trim input), runs IPOPT and returns a `Solution` in physical units.

Failure rule (documented fallback): when IPOPT does not report success, the applied input is
the next unused input of the last successful plan (its second input after one failure, its
third after two, ...), or the trim input once that plan is used up or if there never was one.
The failure, its status and the fallback are recorded in the `Solution`; the next solve then
starts cold (the failed iterate is not trusted as a warm start).

Threads: a controller may be shared between threads. Every public method that touches its
state or its solver (`solve`, `reset`, `warm_state`, `restore_warm_state`, `last_iterate`,
`trim`, `trim_physical`, `rollout`) holds the controller's own lock (`threading.RLock`), so
calls from several threads run one after the other and give the answers of some sequential
order of the same calls; they never run concurrently inside CasADi/IPOPT (which is not
thread-safe: a concurrent solve on one controller crashed the process). Separate controllers
have separate locks and may solve in parallel threads, but the solves hold the GIL for most of
their time, so threads buy no speed: parallel studies use processes
(`gemsmpc.experiments.runner`). Note that the warm start is per controller: two threads
that interleave solves of different closed loops on one controller warm-start each other's
solves (correct answers, but not the answers of two separate controllers); give each closed
loop its own controller, or `reset()`/`restore_warm_state` around the solves.
"""

from __future__ import annotations

import copy
import math
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from gemsmpc.controllers.config import ControllerConfig
from gemsmpc.controllers.layout import as_layout, shift_index, slices, step_index
from gemsmpc.controllers.model_fns import FhatFns
from gemsmpc.controllers.terminal import terminal_cost
from gemsmpc.controllers.trim import Trim, TrimSolver
from gemsmpc.nlp.ipopt import DEADLINE_STATUS, RustNlpSolver, SolveResult, SxNlpSolver
from gemsmpc.nlp.profile import Laps, merge
from gemsmpc.system import System, load_system

SLACK_ACTIVE_TOL = 1e-6


class Decision(Protocol):
    """What the closed loop reads of one solve (every controller's result has these).

    `u0` (n_u,) physical input to apply; `wall_time` [s] the controller's own figure;
    `slacks` (n_s,) normalised slack values; `fallback` names the fallback rule when the
    applied input is not the solver's optimum (None otherwise).
    """

    u0: np.ndarray
    status: str
    success: bool
    iterations: int
    wall_time: float
    slacks: np.ndarray
    slack_active: bool
    fallback: str | None


class Controller(Protocol):
    """The interface of every controller of a study: `solve(x (n_x,), reference
    (n_tracked,))` returns a `Decision`; `reset()` forgets the warm start (a new run)."""

    def solve(self, x: np.ndarray, reference: Any) -> Decision: ...

    def reset(self) -> None: ...


@dataclass
class Plan:
    """A decoded OCP solution in normalised units: inputs u (N, n_u), state means
    (N+1, n_x) (row 0 is the measured state), state covariances (N+1, n_x, n_x), slacks
    (n_s,) = (n_x + n_u,); for the
    sample OCPs the predicted samples (see `Solution`), empty tuples otherwise."""

    u: np.ndarray
    x_mean: np.ndarray
    x_cov: np.ndarray
    slacks: np.ndarray
    x_samples: tuple[np.ndarray, ...] = ()
    u_samples: tuple[np.ndarray, ...] = ()
    sample_weights: tuple[np.ndarray, ...] = ()


@dataclass
class Solution:
    """One controller solve, physical units.

    `u0` is the input to apply (clipped to the input box; the fallback input on failure);
    `u_plan` (N, n_u) the planned mean inputs; `x_mean` (N+1, n_x) and `x_cov`
    (N+1, n_x, n_x) the
    predicted state means and covariances (row 0: the measured state, zero covariance);
    `slacks` the slack values (normalised units) and `slack_active` whether any exceeds 1e-6.
    `warm`: the solve started from the previous solution; `retried`: the status of a failed
    warm-started attempt that was followed by a cold one (iterations and times are totals).

    The distribution the sample OCPs (PC-SMPC, GEM-SMPC) plan for, physical units (empty
    tuples for NMPC, Gaussian SMPC and after a failure without a previous plan):
    `profile`: where the solve spent its time when the controller profiles
    (`set_profile(True)`; the record of `gemsmpc.nlp.profile`), else None.

    `x_samples[i-1]` (n_i, n_x) the predicted samples of the state at step i = 1..N (the OCP's
    propagation x̄_i through f̂ and the decoder), `sample_weights[i-1]` (n_i,) their
    expectation weights (every expectation of the OCP at step i is this weighted average;
    ≥ 0 and summing to 1 with the default estimator), `u_samples[i-1]` (n_i', n_u) the inputs
    the samples of step i = 1..N−1 are propagated with (saturated to the input box by
    default), so `x_samples[i]` is the propagation of `u_samples[i-1]`.
    """

    u0: np.ndarray
    u_plan: np.ndarray
    x_mean: np.ndarray
    x_cov: np.ndarray
    slacks: np.ndarray
    slack_active: bool
    objective: float
    success: bool
    status: str
    iterations: int
    wall_time: float
    solver_time: float
    callback_time: float
    warm: bool
    fallback: str | None = None
    error: str | None = None
    retried: str | None = None
    x_ref: np.ndarray = field(default_factory=lambda: np.zeros(0))
    u_trim: np.ndarray = field(default_factory=lambda: np.zeros(0))
    x_samples: tuple[np.ndarray, ...] = ()
    u_samples: tuple[np.ndarray, ...] = ()
    sample_weights: tuple[np.ndarray, ...] = ()
    profile: dict[str, Any] | None = None


def check_deadline(deadline_s: Any) -> float:
    """`deadline_s` as a positive finite float [s]; ValueError (one line) otherwise."""
    if isinstance(deadline_s, bool) or not isinstance(deadline_s, int | float | np.floating):
        raise ValueError(f"deadline_s: expected a number of seconds, got {deadline_s!r}")
    d = float(deadline_s)
    if not (math.isfinite(d) and d > 0):
        raise ValueError(f"deadline_s: must be a positive finite number of seconds, got {d!r}")
    return d


def _moved(a: Trim, b: Trim) -> bool:
    """The trim changed (another reference): its state or input differ."""
    return not (np.array_equal(a.x_ref, b.x_ref) and np.array_equal(a.u_trim, b.u_trim))


@dataclass
class _WarmState:
    v: np.ndarray
    lam_g: np.ndarray
    lam_x: np.ndarray
    plan: Plan
    used: int = 1  # inputs of `plan` already applied
    trim: Trim | None = None  # the trim of the reference the plan was made for


class ReferenceParser:
    """The reference of a system's tracked states from what callers pass (one home).

    `parser(reference)` -> tuple (n_tracked,) of physical values: a sequence with one value
    per tracked state, in the system's order (`system.reference.tracked`); or one number,
    accepted when exactly one tracked state varies over the system's reference schedule
    (n_tracked == 1 included): the number is that state's value, the others take their
    (constant) scheduled values. ValueError (one line, naming the tracked
    states and the system) otherwise.
    """

    def __init__(self, system: System) -> None:
        self.system = system
        ref = system.reference
        self.tracked = tuple(ref.tracked)
        self.n = len(self.tracked)
        values = np.array([v for _, v in ref.schedule], dtype=np.float64).reshape(-1, self.n)
        varying = [j for j in range(self.n) if np.any(values[:, j] != values[0, j])]
        if self.n == 1:
            varying = [0]
        self._scalar_at = varying[0] if len(varying) == 1 else None
        self._held = tuple(float(v) for v in values[0])

    def __call__(self, reference: Any) -> tuple[float, ...]:
        if np.ndim(reference) == 0:
            at = self._scalar_at
            if at is None:
                raise ValueError(
                    f"reference: one number given, but system {self.system.name!r} tracks "
                    f"{self.n} states ({', '.join(self.tracked)}) that vary together; give "
                    f"{self.n} values"
                )
            vals = list(self._held)
            vals[at] = float(reference)
            out = tuple(vals)
        else:
            r = np.asarray(reference, dtype=np.float64).ravel()
            if r.shape != (self.n,):
                one = (f" or one value of {self.tracked[self._scalar_at]}"
                       if self._scalar_at is not None else "")
                raise ValueError(
                    f"reference: expected shape ({self.n},) = (n_tracked,) of system "
                    f"{self.system.name!r} ({', '.join(self.tracked)}){one}, got {r.shape}"
                )
            out = tuple(float(v) for v in r)
        if not all(np.isfinite(out)):
            raise ValueError(f"reference: must be finite, got {out}")
        return out


def parse_reference(reference: Any, system: System | None = None) -> tuple[float, ...]:
    """The tracked states' reference of `system` (default: the virtual engine) from a
    sequence or one number (`ReferenceParser`)."""
    return ReferenceParser(load_system(system))(reference)


def system_of(models: Any) -> System:
    """The System the models were trained for (`models.system`; the virtual engine for
    models that do not record one)."""
    return getattr(models, "system", None) or load_system(None)


def check_state(x: Any, system: System) -> np.ndarray:
    """The measured state as a float64 (n_x,) array; ValueError naming the system's
    dimension for a wrong shape, or for non-finite values."""
    x = np.asarray(x, dtype=np.float64).ravel()
    n_x = len(system.states)
    if x.shape != (n_x,):
        raise ValueError(f"x: expected shape ({n_x},) = (n_x,) of system {system.name!r}, "
                         f"got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"x: expected {n_x} finite values, got {x}")
    return x


def check_config_dims(config: ControllerConfig, system: System) -> None:
    """ValueError unless the configuration's boxes (and so its weights and nominal input)
    have the system's n_x and n_u."""
    d = system.dims
    if (config.n_x, config.n_u) != (d.n_x, d.n_u):
        raise ValueError(
            f"controller config: its state box has {config.n_x} rows and its input box "
            f"{config.n_u}, but system {system.name!r} has n_x = {d.n_x}, n_u = {d.n_u} "
            "(make it with ControllerConfig.for_system(system))"
        )


def check_network_dims(networks: Any, system: System) -> None:
    """ValueError unless f̂ maps n_x + n_u -> n_x of the system (the seam's check)."""
    d = system.dims
    n_in, n_out = int(networks.fhat.n_in), int(networks.fhat.n_out)
    if (n_in, n_out) != (d.n_x + d.n_u, d.n_x):
        raise ValueError(
            f"models: f̂ maps R^{n_in} -> R^{n_out}, but system {system.name!r} needs "
            f"R^{d.n_x + d.n_u} -> R^{d.n_x} (n_x + n_u -> n_x)"
        )


def init_model_parts(ctrl: Any, models: Any, config: ControllerConfig) -> None:
    """What every controller on the models derives from them and its configuration, set on
    `ctrl`: `models`, `system` (`system_of(models)`), `norm`, the boxes in normalised units
    (`x_lo_n`, `x_hi_n`, `u_lo_n`, `u_hi_n`, `x_box_n` (n_x, 2), `u_box_n` (n_u, 2)) and
    physical (`u_lo`, `u_hi`), the OCP networks, f̂ with its derivatives (`fhat`), the
    reference parser (`_reference`), the trim solver (`_trims`) and the terminal cost."""
    ctrl.models = models
    system = ctrl.system = system_of(models)
    check_config_dims(config, system)
    d = system.dims
    ctrl.n_x, ctrl.n_u = d.n_x, d.n_u
    norm = ctrl.norm = models.normalisation
    box_x, box_u = config.x_box(), config.u_box()
    ctrl.x_lo_n, ctrl.x_hi_n = norm.x_to_n(box_x[:, 0]), norm.x_to_n(box_x[:, 1])
    ctrl.u_lo_n, ctrl.u_hi_n = norm.u_to_n(box_u[:, 0]), norm.u_to_n(box_u[:, 1])
    ctrl.u_lo, ctrl.u_hi = box_u[:, 0], box_u[:, 1]
    ctrl.x_box_n = np.column_stack([ctrl.x_lo_n, ctrl.x_hi_n])
    ctrl.u_box_n = np.column_stack([ctrl.u_lo_n, ctrl.u_hi_n])
    ctrl.networks = models.ocp_networks()
    check_network_dims(ctrl.networks, system)
    fhat = ctrl.fhat = FhatFns(ctrl.networks.fhat_spec, d.n_x, d.n_u)
    ctrl._reference = ReferenceParser(system)
    ctrl._trims = TrimSolver(
        fhat.f, fhat.jac, norm.x_to_n, norm.u_to_n(np.asarray(config.u_nominal)),
        ctrl.u_lo_n, ctrl.u_hi_n, tracked=d.tracked, n_x=d.n_x,
        names=[system.states[t].label or system.states[t].name for t in d.tracked],
        units=[system.states[t].unit for t in d.tracked],
    )
    # mean operating point: the training means (the origin of the z-score coordinates)
    a, b = fhat.jac_x_u(norm.x_to_n(norm.x_mean), norm.u_to_n(norm.u_mean))
    ctrl.terminal = terminal_cost(a, b, config.q_t(), config.r())


class OcpController(ABC):
    """Receding-horizon controller over one OCP. Subclasses define the OCP.

    Common parts, all in normalised units: f̂ (`self.fhat`), the trim per reference
    (`trim`, cached), the terminal weight Q_T (`self.terminal`: DARE gain and Lyapunov
    equation on f̂ linearised at the mean operating point, i.e. the training means), the Rust
    NLP (`rust_nlp()`) and its layouts, the shift of the previous solution by name.

    Subclass hooks: `_make_rust_nlp()` → the Rust NLP object; `_make_casadi_nlp()` → the same
    NLP in CasADi SX (`gemsmpc.nlp.casadi_ref.CasadiNlp`);
    `_params(x_n, trim)` → `set_parameters` keywords; `_cold_guess(x_n, trim)` → v;
    `_decode(v, x_n)` → `Plan`.
    """

    name: str = "controller"
    default_warm_start: str = "shift"
    _profiling: bool = False

    def __init__(self, models: Any, config: ControllerConfig | None = None) -> None:
        # Serialises every public method (see the module doc, "Threads").
        self._lock = threading.RLock()
        self.config = (
            config if config is not None else ControllerConfig.for_system(system_of(models))
        )
        ws = self.config.warm_start
        self.warm_mode: str = self.default_warm_start if ws == "auto" else ws
        init_model_parts(self, models, self.config)
        self._warm: _WarmState | None = None
        self._last_good: _WarmState | None = None
        # (v, x_n, trim) of the last solve if it succeeded (plan checks), else None.
        self._last_solve: tuple[np.ndarray, np.ndarray, Trim] | None = None
        self._nlp = self._make_rust_nlp()
        self.var_layout = as_layout(self._nlp.var_layout())
        self.con_layout = as_layout(self._nlp.con_layout())
        self.vsl = slices(self.var_layout)
        self.gsl = slices(self.con_layout)
        nv, ng = int(self._nlp.n_vars()), int(self._nlp.n_cons())
        self._vshift = shift_index(self.var_layout, nv)
        self._gshift = shift_index(self.con_layout, ng) if ng else np.zeros(0, dtype=int)
        # what `_retarget` moves: every input, and the predicted states (means) of steps >= 1
        self._u_index = step_index(self.var_layout, ("u",))
        self._x_index = step_index(self.var_layout, ("x", "xbar"), min_step=1)
        if self.config.backend == "rust":
            self.solver: Any = RustNlpSolver(
                self._nlp, *self.ipopt_options(), crossing=self.config.crossing)
        else:
            self.solver = self._make_casadi_solver()

    # --- hooks ---------------------------------------------------------------------------------
    @abstractmethod
    def _make_rust_nlp(self) -> Any: ...

    @abstractmethod
    def _make_casadi_nlp(self) -> Any: ...

    def _make_casadi_solver(self) -> Any:
        nlp = self._make_casadi_nlp()
        if nlp.v.numel() != int(self._nlp.n_vars()) or nlp.g.numel() != int(self._nlp.n_cons()):
            raise ValueError("the CasADi and Rust NLPs differ in size")
        return SxNlpSolver(
            {"x": nlp.v, "p": nlp.p, "f": nlp.f, "g": nlp.g},
            lambda: (nlp.lbx, nlp.ubx, nlp.lbg, nlp.ubg),
            lambda params: nlp.parameters(**params),
            *self.ipopt_options(),
        )

    def objective_scale(self) -> float:
        """IPOPT's `obj_scaling_factor` for this controller's OCP, unless the configuration's
        `ipopt.extra` sets one: 1 (subclasses whose objective has another natural scale
        override it; docs/controllers.md, "IPOPT options")."""
        return 1.0

    def ipopt_options(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """(cold, warm) IPOPT options of this controller: the configuration's, with the
        controller's `objective_scale` (the same for both backends)."""
        ip = self.config.ipopt
        cold = ip.cold()
        if "obj_scaling_factor" not in cold and self.objective_scale() != 1.0:
            cold["obj_scaling_factor"] = self.objective_scale()
        return cold, ip.warm()

    @abstractmethod
    def _params(self, x_n: np.ndarray, trim: Trim) -> dict[str, Any]: ...

    @abstractmethod
    def _cold_guess(self, x_n: np.ndarray, trim: Trim) -> np.ndarray: ...

    @abstractmethod
    def _decode(self, v: np.ndarray, x_n: np.ndarray) -> Plan: ...

    def _solve_cold(self, x_n: np.ndarray, trim: Trim, deadline: Any, prof: Any) -> Any:
        """A cold solve from `_cold_guess` (the first solve, or the retry of a failed warm
        one), with the profile's laps when profiling."""
        v0 = self._cold_guess(x_n, trim)
        if prof is not None:
            prof.lap("guess")
        res = self.solver.solve(v0, warm=False, deadline=deadline)
        if prof is not None:
            prof.lap("solver")
        return res

    def _set_parameters(self, params: dict[str, Any]) -> None:
        """Set the OCP's parameters once per solve: on the Rust NLP through its solver (which
        drops its evaluation cache), and, on the CasADi backend, on both NLPs (the Rust NLP
        also serves the guesses: sample propagation)."""
        if not isinstance(self.solver, RustNlpSolver) or self.solver.nlp is not self._nlp:
            self._nlp.set_parameters(**params)
        self.solver.set_parameters(params)

    def _shift(
        self, v: np.ndarray, lam_g: np.ndarray, lam_x: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The previous solution moved one step back (by layout name)."""
        return v[self._vshift], lam_g[self._gshift], lam_x[self._vshift]

    def _retarget(self, v: np.ndarray, old: Trim, new: Trim) -> np.ndarray:
        """The warm plan carried over a reference change: every input u_i moved by
        Δu_trim and every predicted state (mean) x_i / x̲_i, i ≥ 1, by Δx_ref (normalised),
        i.e. the plan kept in deviations from the trim; gains K̃_i, covariance factors L_i,
        slacks and multipliers as they were (`warm_retarget`, docs/controllers.md: warm
        iterations at the reference changes of four closed loops 281 → 174 for GEM-SMPC)."""
        out = v.copy()
        out[self._u_index] += new.u_trim - old.u_trim  # one row per step: (steps, n_u)
        out[self._x_index] += new.x_ref - old.x_ref
        return out

    def trim(self, *reference: float) -> Trim:
        """Trim of f̂ for the reference (physical values of the tracked states, as
        arguments or one sequence, e.g. `trim(7.0, 2.8)` for two tracked states), normalised,
        cached."""
        with self._lock:
            return self._trims(*reference)

    def trim_physical(self, *reference: float) -> tuple[np.ndarray, np.ndarray]:
        """(x_ref, u_trim) of the reference in physical units."""
        with self._lock:
            t = self.trim(*reference)
            return self.norm.x_from_n(t.x_ref), self.norm.u_from_n(t.u_trim)

    def rust_nlp(self) -> Any:
        """The Rust NLP object (also built for the CasADi backend: layouts, benchmarks)."""
        return self._nlp

    def rollout(self, x_n: np.ndarray, u_n: np.ndarray) -> np.ndarray:
        """Mean prediction (len(u)+1, n_x) of this controller's model from x_n under inputs
        u_n."""
        with self._lock:
            xs = [np.asarray(x_n, dtype=np.float64)]
            for u in np.atleast_2d(u_n):
                xs.append(self._mean_step(xs[-1], u))
            return np.asarray(xs)

    def _mean_step(self, x_n: np.ndarray, u_n: np.ndarray) -> np.ndarray:
        return self.fhat.step(x_n, u_n)

    def _before_solve(self, x_n: np.ndarray, trim: Trim, warm: bool) -> None:
        """Per-solve preparation (e.g. Gaussian SMPC's covariance propagation)."""
        return None

    # --- public API ----------------------------------------------------------------------------
    @property
    def horizon(self) -> int:
        return self.config.horizon

    def set_profile(self, on: bool = True) -> None:
        """Record where each solve spends its time in `Solution.profile` (the Rust calls, the
        callback crossings, IPOPT, the per-solve Python work: `gemsmpc.nlp.profile`). Only
        clocks and counters are read: every number of the solves stays the same."""
        with self._lock:
            self._profiling = bool(on)
            self.solver.set_profile(self._profiling)

    def reset(self) -> None:
        """Forget the previous solution (the next solve starts cold)."""
        with self._lock:
            self._warm = None
            self._last_good = None
            self._last_solve = None

    def warm_state(self) -> Any:
        """A copy of what the next solve warm-starts from (opaque; None after `reset()` or a
        failure). `restore_warm_state` puts it back, on this controller or on another one
        with the same NLP layout (benchmarks hand one backend's state to the other)."""
        with self._lock:
            return copy.deepcopy(self._warm)

    def restore_warm_state(self, state: Any) -> None:
        """Continue as if the solve that left `state` (from `warm_state`) had just run."""
        state = copy.deepcopy(state)
        with self._lock:
            self._warm = state
            self._last_good = state

    def last_iterate(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(v, λ_g) of the last successful solve (normalised NLP vectors), or None."""
        with self._lock:
            w = self._last_good
            return None if w is None else (w.v.copy(), w.lam_g.copy())

    def solve(
        self,
        x: np.ndarray,
        reference: float | Sequence[float],
        warm: bool | None = None,
        deadline_s: float | None = None,
    ) -> Solution:
        """One receding-horizon step at the measured physical state x (n_x,).

        `reference`: the tracked states' physical values (n_tracked,), or one number when
        one tracked state varies (`ReferenceParser`). `warm=False` forces a
        cold start (benchmarks); by default the previous solution warm-starts this one.
        Raises ValueError only for a malformed state or reference; solver failures are
        returned as flagged Solutions with the fallback input. Thread-safe: concurrent calls
        on one controller run one after the other (module doc, "Threads"); `wall_time`
        counts from the moment the call holds the controller.

        `deadline_s` [s] (> 0): IPOPT stops at the end of its first iteration past this time
        from the call's start (status `DEADLINE_STATUS`, the fallback input, no cold retry);
        the next solve warm-starts from the iterate it reached. None: no deadline (the
        solver instances without the deadline's callback: numbers as before).
        """
        with self._lock:
            return self._solve(x, reference, warm, deadline_s)

    def _solve(
        self,
        x: np.ndarray,
        reference: float | Sequence[float],
        warm: bool | None,
        deadline_s: float | None = None,
    ) -> Solution:
        # profiling: laps of the per-solve work (gemsmpc.nlp.profile); None when off
        prof = Laps() if self._profiling else None
        t0 = time.perf_counter()
        deadline = None if deadline_s is None else t0 + check_deadline(deadline_s)
        x = check_state(x, self.system)
        if prof is not None:
            n_trims = len(self._trims)
        trim = self._trims(*self._reference(reference))
        x_n = self.norm.x_to_n(x)
        use_warm = self._warm is not None and self.warm_mode != "none"
        if warm is not None:
            use_warm = use_warm and warm
        retried: str | None = None
        if prof is not None:
            prof.lap("reference")
        try:
            self._before_solve(x_n, trim, use_warm)
            if prof is not None:
                prof.lap("before_solve")
            self._set_parameters(self._params(x_n, trim))
            if prof is not None:
                prof.lap("parameters")
            if use_warm:
                assert self._warm is not None
                w = self._warm
                if self.warm_mode == "shift":
                    v0, lg0, lx0 = self._shift(w.v, w.lam_g, w.lam_x)
                else:
                    v0, lg0, lx0 = w.v, w.lam_g, w.lam_x
                if self.config.warm_retarget and w.trim is not None and _moved(w.trim, trim):
                    v0 = self._retarget(v0, w.trim, trim)
                if prof is not None:
                    prof.lap("guess")
                if self.config.warm_dual:
                    res = self.solver.solve(v0, lg0, lx0, warm=True, deadline=deadline)
                else:
                    res = self.solver.solve(v0, warm=False, deadline=deadline)
                if prof is not None:
                    prof.lap("solver")
                if (not res.success and self.config.retry_cold
                        and res.status != DEADLINE_STATUS):
                    first = res
                    res = self._solve_cold(x_n, trim, deadline, prof)
                    if prof is not None:
                        res.profile = merge(first.profile, res.profile)
                    res.iterations += first.iterations
                    res.wall_time += first.wall_time
                    res.callback_time += first.callback_time
                    res.warm = True
                    retried = first.status
            else:
                res = self._solve_cold(x_n, trim, deadline, prof)
        except Exception as exc:  # a hook failed: flag, never raise
            res = SolveResult(
                x=np.full(1, np.nan),
                f=float("nan"),
                g=np.zeros(0),
                lam_g=np.zeros(0),
                lam_x=np.zeros(0),
                success=False,
                status="Exception",
                iterations=0,
                wall_time=0.0,
                callback_time=0.0,
                warm=use_warm,
                error=f"{type(exc).__name__}: {exc}",
            )
        sol = self._finish(res, x_n, trim, t0)
        sol.retried = retried
        # the wall time to the end of the solve, the Solution built: the interval the
        # profile's laps cover (a pause in the sample conversions counted in both)
        sol.wall_time = time.perf_counter() - t0
        if prof is not None:
            prof.lap("finish")
            sol.profile = prof.record(res.profile, len(self._trims) - n_trims)
        return sol

    # --- internals -----------------------------------------------------------------------------
    def _iterate_state(self, res: SolveResult, x_n: np.ndarray, trim: Trim) -> _WarmState | None:
        """The warm start after a solve stopped at its deadline: the iterate IPOPT reached
        (its plan decoded), so the next cycle goes on from there; None after other failures
        (the next solve starts cold) or when the iterate is not finite."""
        if res.status != DEADLINE_STATUS or res.iterations == 0:
            return None
        if not (np.all(np.isfinite(res.x)) and np.all(np.isfinite(res.lam_g))
                and np.all(np.isfinite(res.lam_x))):
            return None
        try:
            plan = self._decode(res.x, x_n)
        except Exception:  # an iterate that does not decode: start cold
            return None
        return _WarmState(res.x.copy(), res.lam_g.copy(), res.lam_x.copy(), plan, trim=trim)

    def _finish(self, res: SolveResult, x_n: np.ndarray, trim: Trim, t0: float) -> Solution:
        fallback = None
        plan = None
        if res.success:
            try:
                plan = self._decode(res.x, x_n)
            except Exception as exc:
                res.success, res.status = False, "DecodeFailed"
                res.error = f"{type(exc).__name__}: {exc}"
        if res.success and plan is not None:
            state = _WarmState(res.x.copy(), res.lam_g.copy(), res.lam_x.copy(), plan, trim=trim)
            self._warm = state
            self._last_good = state
            self._last_solve = (res.x.copy(), np.asarray(x_n).copy(), trim)
            u0_n = plan.u[0]
        else:
            self._warm = self._iterate_state(res, x_n, trim)
            self._last_solve = None
            good = self._last_good
            if good is not None and good.used < good.plan.u.shape[0]:
                u0_n = good.plan.u[good.used]
                fallback = f"previous plan, input {good.used}"
                good.used += 1
                plan = good.plan
            else:
                u0_n = trim.u_trim
                fallback = "trim input"
                self._last_good = None
        u0 = np.clip(self.norm.u_from_n(u0_n), self.u_lo, self.u_hi)
        n = self.horizon
        if plan is None:
            nx = self.n_x
            plan = Plan(
                u=np.tile(trim.u_trim, (n, 1)),
                x_mean=np.vstack([x_n, np.full((n, nx), np.nan)]),
                x_cov=np.full((n + 1, nx, nx), np.nan),
                slacks=np.full(nx + self.n_u, np.nan),
            )
        std = self.norm.x_std
        x_cov = plan.x_cov * std[None, :, None] * std[None, None, :]
        slacks = np.asarray(plan.slacks, dtype=np.float64)
        return Solution(
            u0=u0,
            u_plan=self.norm.u_from_n(plan.u),
            x_mean=self.norm.x_from_n(plan.x_mean),
            x_cov=x_cov,
            slacks=slacks,
            slack_active=bool(np.nanmax(slacks, initial=0.0) > SLACK_ACTIVE_TOL),
            objective=float(res.f),
            success=bool(res.success),
            status=res.status,
            iterations=int(res.iterations),
            wall_time=time.perf_counter() - t0,
            solver_time=float(res.wall_time),
            callback_time=float(res.callback_time),
            warm=bool(res.warm),
            fallback=fallback,
            error=res.error,
            x_ref=self.norm.x_from_n(trim.x_ref),
            u_trim=self.norm.u_from_n(trim.u_trim),
            x_samples=tuple(self.norm.x_from_n(x) for x in plan.x_samples),
            u_samples=tuple(self.norm.u_from_n(u) for u in plan.u_samples),
            sample_weights=tuple(w.copy() for w in plan.sample_weights),
        )
