"""One validated configuration of the four controllers, with the paper's defaults.

Frozen dataclasses; every field is checked in `__post_init__` and a bad value raises
ValueError naming the field. Matrices are stored as tuples of tuples (hashable, immutable);
`ControllerConfig.q()` etc. return numpy copies.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, is_dataclass, replace
from typing import Any, Literal

import numpy as np

from gemsmpc.checks import positive_number
from gemsmpc.nlp.ipopt import CROSSINGS, IpoptConfig
from gemsmpc.nlp.ocp import DEFAULT_KERNEL_SMOOTHING, MMD_KERNELS, kappa
from gemsmpc.nlp.pce import ESTIMATORS
from gemsmpc.nlp.threads import check_threads
from gemsmpc.system import load_system

Matrix = tuple[tuple[float, ...], ...]

# `ControllerConfig()` holds the engine's defaults (boxes, safe input, weights, horizon,
# chance level); their one home is its system file (systems/virtual-engine.toml, numbers of
# docs/virtual-engine.md, "Signals"); other systems: `ControllerConfig.for_system`.
_ENGINE = load_system("virtual-engine")
STATE_BOX: tuple[tuple[float, float], ...] = tuple(
    (float(lo), float(hi)) for lo, hi in zip(_ENGINE.x_low, _ENGINE.x_high, strict=True)
)
INPUT_BOX: tuple[tuple[float, float], ...] = tuple(
    (float(lo), float(hi)) for lo, hi in zip(_ENGINE.u_low, _ENGINE.u_high, strict=True)
)
SAFE_INPUT: tuple[float, ...] = tuple(float(v) for v in _ENGINE.safe_input)
_ENGINE_Q: Matrix = tuple(tuple(float(v) for v in row) for row in _ENGINE.q)
_ENGINE_R: Matrix = tuple(tuple(float(v) for v in row) for row in _ENGINE.r)


def _matrix(value: Any, n: int, name: str) -> Matrix:
    """A (n, n) matrix from a full matrix or its diagonal; ValueError naming `name`."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: not a numeric matrix ({exc})") from None
    if a.shape == (n,):
        a = np.diag(a)
    if a.shape != (n, n):
        raise ValueError(f"{name}: expected shape ({n}, {n}) or ({n},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains NaN or infinity")
    if not np.allclose(a, a.T, rtol=0.0, atol=1e-12 * max(1.0, np.abs(a).max())):
        raise ValueError(f"{name}: not symmetric")
    return tuple(tuple(float(x) for x in row) for row in a)


def _psd(m: Matrix, name: str, strict: bool) -> None:
    ev = np.linalg.eigvalsh(np.asarray(m))
    tol = 1e-12 * max(1.0, float(np.abs(ev).max()))
    if strict and ev.min() <= tol:
        raise ValueError(f"{name}: must be positive definite (smallest eigenvalue {ev.min():.3g})")
    if ev.min() < -tol:
        raise ValueError(
            f"{name}: must be positive semidefinite (smallest eigenvalue {ev.min():.3g})"
        )


def _box(value: Any, n: int, name: str) -> tuple[tuple[float, float], ...]:
    a = np.asarray(value, dtype=np.float64)
    if a.shape != (n, 2):
        raise ValueError(f"{name}: expected shape ({n}, 2) of (low, high), got {a.shape}")
    if not np.all(np.isfinite(a)) or np.any(a[:, 0] >= a[:, 1]):
        raise ValueError(f"{name}: every row must be finite with low < high")
    return tuple((float(lo), float(hi)) for lo, hi in a)


@dataclass(frozen=True)
class PceStepConfig:
    """Polynomial-chaos settings of one prediction step (fixed draws, ridge projection).

    `weights[d]` is the ridge weight of the basis terms of total degree d (the diagonal of W);
    `lam` the density scaling λ of eq. ls_problem.
    """

    n_draws: int
    degree: int
    lam: float
    weights: tuple[float, ...]

    def __post_init__(self) -> None:
        if not isinstance(self.n_draws, int | np.integer) or self.n_draws < 2:
            raise ValueError(f"n_draws: must be an integer >= 2, got {self.n_draws!r}")
        if not isinstance(self.degree, int | np.integer) or self.degree < 1:
            raise ValueError(f"degree: must be an integer >= 1, got {self.degree!r}")
        positive_number(self.lam, "lam")
        w = tuple(float(x) for x in self.weights)
        if len(w) != self.degree + 1:
            raise ValueError(
                f"weights: need one weight per degree 0..{self.degree} "
                f"({self.degree + 1}), got {len(w)}"
            )
        for i, x in enumerate(w):
            positive_number(x, f"weights[{i}]")
        object.__setattr__(self, "weights", w)


def _default_pce0() -> PceStepConfig:
    return PceStepConfig(n_draws=20, degree=3, lam=200.0, weights=(1.0, 0.3, 0.1, 0.03))


def _default_pce() -> PceStepConfig:
    return PceStepConfig(n_draws=45, degree=2, lam=2000.0, weights=(1.0, 0.3, 0.1))


def _eps(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, float | int) or not (
        0.0 < float(value) < 1.0
    ):
        raise ValueError(f"{name}: must lie in the open interval (0, 1), got {value!r}")
    return float(value)


def _choice(value: Any, name: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"{name}: one of {', '.join(map(repr, allowed))}, got {value!r}")


def _flag(value: Any, name: str) -> None:
    if not isinstance(value, bool):
        raise ValueError(f"{name}: expected a bool, got {value!r}")


@dataclass(frozen=True)
class CostOptions:
    """The objective: stage weights `Q` (n_x, n_x) PSD and `R` (n_u, n_u) PD (normalised
    units; a diagonal is accepted), `Q_T` (n_x, n_x) the state weight of the terminal cost's
    infinite-horizon tail (None: Q; the terminal weight is the LQR tail cost under Q_T and R,
    `terminal.py`), the MMD kernel of GEM-SMPC (`mmd_kernel`, `mmd_bandwidth` h,
    `mmd_smoothing` ε; see `ControllerConfig`), the slack penalty ρ and the Frobenius weight
    of the relaxed covariance match."""

    Q: Any = _ENGINE_Q
    R: Any = _ENGINE_R
    Q_T: Any = None
    mmd_bandwidth: float = 2.5
    mmd_kernel: Literal["gaussian", "energy", "laplacian"] = "gaussian"
    mmd_smoothing: float = DEFAULT_KERNEL_SMOOTHING
    slack_penalty: float = 1e3
    frobenius_weight: float = 1e2

    def __post_init__(self) -> None:
        put = object.__setattr__
        q = _matrix(self.Q, _side(self.Q, "Q"), "Q")
        _psd(q, "Q", strict=False)
        r = _matrix(self.R, _side(self.R, "R"), "R")
        _psd(r, "R", strict=True)
        put(self, "Q", q)
        put(self, "R", r)
        if self.Q_T is not None:
            qt = _matrix(self.Q_T, len(q), "Q_T")
            _psd(qt, "Q_T", strict=False)
            put(self, "Q_T", qt)
        put(self, "mmd_bandwidth", positive_number(self.mmd_bandwidth, "mmd_bandwidth"))
        _choice(self.mmd_kernel, "mmd_kernel", MMD_KERNELS)
        put(self, "mmd_smoothing", positive_number(self.mmd_smoothing, "mmd_smoothing"))
        put(self, "slack_penalty", positive_number(self.slack_penalty, "slack_penalty"))
        put(self, "frobenius_weight", positive_number(self.frobenius_weight, "frobenius_weight"))


@dataclass(frozen=True)
class ConstraintOptions:
    """The constraints: the physical boxes `state_box` (n_x, 2) and `input_box` (n_u, 2) of
    (low, high) rows, the Cantelli violation levels `eps_x`, `eps_u` in (0, 1)
    (κ = sqrt((1 − ε)/ε)), and `u_nominal` (n_u,) the physical input the trim stays closest
    to (the system's safe input by default; `trim.py`)."""

    state_box: Any = STATE_BOX
    input_box: Any = INPUT_BOX
    eps_x: float = _ENGINE.chance_eps
    eps_u: float = _ENGINE.chance_eps
    u_nominal: Any = SAFE_INPUT

    def __post_init__(self) -> None:
        put = object.__setattr__
        for name in ("eps_x", "eps_u"):
            put(self, name, _eps(getattr(self, name), name))
        put(self, "state_box", _box(self.state_box, _rows(self.state_box), "state_box"))
        put(self, "input_box", _box(self.input_box, _rows(self.input_box), "input_box"))
        n_u = len(self.input_box)
        un = np.asarray(self.u_nominal, dtype=np.float64)
        if un.shape != (n_u,) or not np.all(np.isfinite(un)):
            raise ValueError(f"u_nominal: expected {n_u} finite values (n_u = {n_u} inputs "
                             f"in input_box), got {self.u_nominal!r}")
        put(self, "u_nominal", tuple(float(x) for x in un))


@dataclass(frozen=True)
class PropagationOptions:
    """How the sample OCPs propagate and estimate the distribution: the PCE settings
    (`pce0`, `pce`, `pce_seed`, `pce_estimator`), the covariance match (`covariance_mode`,
    `covariance_jitter`), the smooth input saturation of the samples (`input_saturation`)
    and the guess repair (`repair_guess`); see `ControllerConfig`."""

    pce0: PceStepConfig = field(default_factory=_default_pce0)
    pce: PceStepConfig = field(default_factory=_default_pce)
    pce_seed: int = 20250101
    pce_estimator: str = "cubature"
    covariance_mode: Literal["equality", "frobenius"] = "equality"
    covariance_jitter: float = 1e-4
    input_saturation: float = 0.05
    repair_guess: bool = True

    def __post_init__(self) -> None:
        for name in ("pce0", "pce"):
            if not isinstance(getattr(self, name), PceStepConfig):
                raise ValueError(f"{name}: expected a PceStepConfig")
        if isinstance(self.pce_seed, bool) or not isinstance(
            self.pce_seed, int | np.integer
        ) or self.pce_seed < 0:
            raise ValueError(f"pce_seed: must be a non-negative integer, got {self.pce_seed!r}")
        _choice(self.pce_estimator, "pce_estimator", ESTIMATORS)
        _choice(self.covariance_mode, "covariance_mode", ("equality", "frobenius"))
        object.__setattr__(
            self,
            "covariance_jitter",
            positive_number(self.covariance_jitter, "covariance_jitter", allow_zero=True),
        )
        sat = self.input_saturation
        if isinstance(sat, bool) or not isinstance(sat, float | int) or not (0.0 <= sat <= 0.5):
            raise ValueError(
                f"input_saturation: a fraction of the input box width in [0, 0.5] "
                f"(0: off), got {sat!r}"
            )
        object.__setattr__(self, "input_saturation", float(sat))
        _flag(self.repair_guess, "repair_guess")


@dataclass(frozen=True)
class SolverOptions:
    """How the OCPs are solved: the `backend` ("rust" or "casadi"), the warm start
    (`warm_start`, `warm_dual`, `warm_retarget`, `retry_cold`), the cold guess's gains
    (`cold_gains`), the IPOPT options (`ipopt`) and how IPOPT reaches the Rust NLP
    (`crossing`: "native", CasADi calling the core's C functions, or "python", CasADi
    callbacks in Python; the same solves bit for bit, `gemsmpc.nlp.ipopt.CROSSINGS`), the
    threads of a PC-/GEM-SMPC evaluation (`threads`: "auto" or n >= 1; the same solves bit
    for bit, `gemsmpc.nlp.threads`); see `ControllerConfig`."""

    backend: Literal["rust", "casadi"] = "rust"
    warm_start: Literal["auto", "shift", "reuse", "none"] = "auto"
    warm_dual: bool = True
    warm_retarget: bool = True
    retry_cold: bool = True
    cold_gains: Literal["auto", "template", "zero"] = "auto"
    ipopt: IpoptConfig = field(default_factory=IpoptConfig)
    crossing: Literal["native", "python"] = "native"
    threads: int | Literal["auto"] = "auto"

    def __post_init__(self) -> None:
        check_threads(self.threads)
        if not isinstance(self.ipopt, IpoptConfig):
            raise ValueError("ipopt: expected an IpoptConfig")
        _choice(self.backend, "backend", ("rust", "casadi"))
        _choice(self.crossing, "crossing", CROSSINGS)
        _choice(self.warm_start, "warm_start", ("auto", "shift", "reuse", "none"))
        _choice(self.cold_gains, "cold_gains", ("auto", "template", "zero"))
        for name in ("warm_dual", "warm_retarget", "retry_cold"):
            _flag(getattr(self, name), name)


def _side(value: Any, name: str) -> int:
    """The side n of a weight given as a (n,) diagonal or a (n, n) matrix."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: not a numeric matrix ({exc})") from None
    if a.ndim not in (1, 2) or a.size == 0:
        raise ValueError(f"{name}: expected a (n,) diagonal or a (n, n) matrix, got {a.shape}")
    return int(a.shape[0])


def _rows(value: Any) -> int:
    a = np.asarray(value, dtype=np.float64)
    return int(a.shape[0]) if a.ndim >= 1 else 0


#: The option groups of `ControllerConfig`: group field name -> class.
GROUPS: dict[str, type] = {
    "cost": CostOptions,
    "constraints": ConstraintOptions,
    "propagation": PropagationOptions,
    "solver": SolverOptions,
}
#: Every option by its flat name (the JSON names of `--controller-config`) -> its group.
FLAT: dict[str, str] = {f.name: g for g, cls in GROUPS.items() for f in fields(cls)}


@dataclass(frozen=True, init=False)
class ControllerConfig:
    """Configuration shared by NMPC, Gaussian SMPC, PC-SMPC and GEM-SMPC: the horizon and
    four option groups, `cost` (`CostOptions`), `constraints` (`ConstraintOptions`),
    `propagation` (`PropagationOptions`) and `solver` (`SolverOptions`).

    `ControllerConfig()` holds the virtual engine's defaults (the paper's);
    `ControllerConfig.for_system(system)` the defaults of any system (boxes, safe input,
    weights, horizon, chance levels and IPOPT options from its file). Options are set and
    read by their flat names too: `ControllerConfig(eps_x=0.3)`, `config.eps_x`,
    `config.with_(ipopt={"max_iter": 100})` (the names of `--controller-config`), or by group
    (`config.with_(cost={"mmd_kernel": "energy"})`). The dimensions of every option agree:
    n_x from the state box, n_u from the input box (`n_x`, `n_u`); the controllers check them
    against their system once, at construction.

    Weights and bandwidths are in normalised units. `eps_x`, `eps_u` are the Cantelli
    violation levels ε (κ = sqrt((1 − ε)/ε)); `covariance_mode` selects the covariance moment
    match: "equality" (eq. covariance_constraint) or "frobenius" (the relaxed penalty).
    `warm_start`: "shift" (plan shifted by one step) or "reuse" (previous plan as is) as the
    primal guess; "none" solves cold every time; "auto" (default) is each controller's
    measured best: "reuse" for GEM-SMPC, "shift" for the others (docs/controllers.md).
    `warm_dual`: also pass the (shifted) multipliers and run IPOPT's warm-start instance
    (primal-dual); False: primal guess only. `warm_retarget`: when the reference changed
    since the plan that warm-starts a solve, move that plan with the trim (inputs by
    Δu_trim, predicted states by Δx_ref; `OcpController._retarget`). `retry_cold`: when a
    warm-started solve fails, solve again from the cold guess before falling back.
    `u_nominal`: the physical input the trim rule stays closest to (see `trim.py`).
    `mmd_kernel` (GEM-SMPC): the kernel k(x, y) = φ(‖x − y‖²) of the MMD objective on the
    normalised states, one of `gemsmpc.nlp.ocp.MMD_KERNELS`: "gaussian" (default, the
    paper's) `exp(−s/(2h²))`; "energy" `(δ − sqrt(s + δ²))/h`, the (smoothed) energy-distance
    kernel; "laplacian" `exp(−(sqrt(s + δ²) − δ)/h)`. `mmd_bandwidth` h (normalised units,
    default 2.5) means per kernel: the Gaussian's length scale (distances ≪ h count
    quadratically, MMD² ≈ ‖mean − x_ref‖²/h² near the target); the Laplacian's length scale
    (distances ≪ h count linearly); for the energy kernel, which has no length scale, the
    unit of the objective: MMD² = energy distance / h (the Laplacian's short-distance form,
    so h weighs tracking against the input cost as for the Laplacian). `mmd_smoothing` ε > 0
    (default 0.2): δ = ε h (0.5 at the default h), the smoothing of the distance
    `sqrt(s + δ²)` in the energy and Laplacian kernels (quadratic within about δ, linear
    beyond), which gives them an exact Hessian where samples meet and keeps the sample
    sets' rule accurate for them (smaller ε: the OCP underestimates their MMD², its
    objective by 14–20 % at ε = 0.02; unused by the Gaussian); docs/method.md, "The MMD kernel".
    `pce_estimator` (sample OCPs): the estimator of the sample sets, one of
    `gemsmpc.nlp.pce.ESTIMATORS`: "cubature" (default: positive cubature weights, every
    expectation an average) or "paper" (the paper's random draws and ridge regression, whose
    mean row has negative entries); `pce0`/`pce` draw counts, λ and ridge weights apply to
    "paper" only (docs/method.md, "Expectations must be averages").
    `input_saturation` (sample OCPs): the half-width δ of the smooth saturation of the sample
    inputs to the input box, as a fraction of each input's box width (0 < δ ≤ 0.5; default
    0.05), or 0: unsaturated sample inputs.
    `covariance_jitter` (sample OCPs): ε ≥ 0 (normalised variance, default 1e-4) added to the
    diagonal of the covariance the moment equalities match, X̃ᵀX̃ + εI = LLᵀ: a state
    without a residual has no spread at step 1, an exactly singular
    covariance under the cubature estimator, which would pin a row of L₁ at zero where the
    equality's gradient vanishes. The paper's formulation is
    `pce_estimator="paper", input_saturation=0, covariance_jitter=0`.
    `repair_guess` (sample OCPs): propagate every initial guess (cold or shifted) through the
    PCE once so that it satisfies the moment equalities (see `sample.py`).
    `cold_gains` (sample OCPs): the feedback gains K̃ of a cold guess, "template" (those of
    one solve at the mean operating point, made at construction) or "zero"; "auto" (default)
    is each controller's measured best: "zero" for both with the energy-score default models
    (docs/controllers.md, "Cold guess gains"; the template had been GEM-SMPC's best with the
    earlier WAE models).
    """

    horizon: int
    cost: CostOptions
    constraints: ConstraintOptions
    propagation: PropagationOptions
    solver: SolverOptions

    def __init__(
        self,
        horizon: int = _ENGINE.horizon,
        cost: CostOptions | None = None,
        constraints: ConstraintOptions | None = None,
        propagation: PropagationOptions | None = None,
        solver: SolverOptions | None = None,
        **options: Any,
    ) -> None:
        groups: dict[str, Any] = {
            "cost": cost, "constraints": constraints, "propagation": propagation,
            "solver": solver,
        }
        flat: dict[str, dict[str, Any]] = {g: {} for g in GROUPS}
        for k, v in options.items():
            if k not in FLAT:
                known = sorted(["horizon", *GROUPS, *FLAT])
                raise ValueError(f"unknown configuration field(s): {k} (known: "
                                 f"{', '.join(known)})")
            flat[FLAT[k]][k] = v
        for g, cls in GROUPS.items():
            obj = groups[g]
            if obj is None:
                obj = cls(**flat[g])
            else:
                if not isinstance(obj, cls):
                    raise ValueError(f"{g}: expected a {cls.__name__}, got "
                                     f"{type(obj).__name__}")
                if flat[g]:
                    obj = replace(obj, **flat[g])
            object.__setattr__(self, g, obj)
        if isinstance(horizon, bool) or not isinstance(horizon, int | np.integer):
            raise ValueError(f"horizon: must be an integer, got {horizon!r}")
        if horizon < 1:
            raise ValueError(f"horizon: must be >= 1, got {horizon}")
        object.__setattr__(self, "horizon", int(horizon))
        self._check_dims()

    def _check_dims(self) -> None:
        """Every option of the state (input) dimension agrees with the state (input) box."""
        n_x, n_u = self.n_x, self.n_u
        c = self.cost
        for name, m, n, what in (("Q", c.Q, n_x, "n_x"), ("R", c.R, n_u, "n_u"),
                                 ("Q_T", c.Q_T, n_x, "n_x")):
            if m is not None and len(m) != n:
                raise ValueError(f"{name}: expected shape ({n}, {n}) = ({what}, {what}) or "
                                 f"({n},), got ({len(m)}, {len(m)}) (n_x = {n_x} states in "
                                 f"state_box, n_u = {n_u} inputs in input_box)")

    @classmethod
    def for_system(cls, system: Any = None, **options: Any) -> ControllerConfig:
        """The defaults of `system` (a System, a shipped name or a file; None: the virtual
        engine, whose defaults are `ControllerConfig()`'s): horizon, weights q, r, q_t, the
        boxes, the safe input as `u_nominal`, the chance levels (`eps_x` the strictest
        (smallest) level of the states: the OCPs have one κ for all state rows; `eps_u` the
        system's level) and the IPOPT options of its `[solver]` table; then `options` (flat
        or grouped names, as `with_`)."""
        s = load_system(system)
        eps_x = min(st.chance_eps if st.chance_eps is not None else s.chance_eps
                    for st in s.states)
        ipopt = IpoptConfig.from_options(s.solver) if s.solver else IpoptConfig()
        cost = CostOptions(Q=s.q, R=s.r, Q_T=None if np.array_equal(s.q_t, s.q) else s.q_t)
        constraints = ConstraintOptions(
            state_box=np.column_stack([s.x_low, s.x_high]),
            input_box=np.column_stack([s.u_low, s.u_high]),
            eps_x=_eps_of(eps_x, "eps_x", s), eps_u=_eps_of(s.chance_eps, "eps_u", s),
            u_nominal=s.safe_input,
        )
        base = cls(s.horizon, cost=cost, constraints=constraints,
                   solver=SolverOptions(ipopt=ipopt))
        return base.with_(**options) if options else base

    # --- derived values ---------------------------------------------------------------------
    @property
    def n_x(self) -> int:
        """Number of states (rows of the state box)."""
        return len(self.constraints.state_box)

    @property
    def n_u(self) -> int:
        """Number of inputs (rows of the input box)."""
        return len(self.constraints.input_box)

    @property
    def kappa_x(self) -> float:
        """Cantelli factor of the state chance constraints (`gemsmpc.nlp.ocp.kappa`)."""
        return kappa(self.eps_x)

    @property
    def kappa_u(self) -> float:
        """Cantelli factor of the input chance constraints (`gemsmpc.nlp.ocp.kappa`)."""
        return kappa(self.eps_u)

    def q(self) -> np.ndarray:
        """(n_x, n_x) stage state weight."""
        return np.array(self.cost.Q)

    def r(self) -> np.ndarray:
        """(n_u, n_u) stage input weight."""
        return np.array(self.cost.R)

    def q_t(self) -> np.ndarray:
        """(n_x, n_x) state weight of the terminal tail cost (Q unless set)."""
        return np.array(self.cost.Q if self.cost.Q_T is None else self.cost.Q_T)

    def x_box(self) -> np.ndarray:
        """(n_x, 2) physical state box."""
        return np.array(self.constraints.state_box)

    def u_box(self) -> np.ndarray:
        """(n_u, 2) physical input box."""
        return np.array(self.constraints.input_box)

    def with_(self, **changes: Any) -> ControllerConfig:
        """A validated copy with some options replaced, by flat name (`eps_x=0.3`) or by
        group (`cost={"mmd_kernel": "energy"}` or a `CostOptions`).

        A nested setting (`ipopt`, `pce0`, `pce`, a group) takes either its dataclass or a
        dict of changes to the current value (JSON: `{"ipopt": {"max_iter": 100}}`); see
        `replace_nested`. ValueError names an unknown option by its full path.
        """
        if not changes:
            return self
        per: dict[str, dict[str, Any]] = {g: {} for g in GROUPS}
        grouped: dict[str, dict[str, Any]] = {g: {} for g in GROUPS}
        whole: dict[str, Any] = {}
        horizon = changes.pop("horizon", self.horizon)
        bad = []
        for k, v in changes.items():
            if k in GROUPS:
                if isinstance(v, dict):
                    grouped[k].update(v)
                else:
                    whole[k] = v
            elif k in FLAT:
                per[FLAT[k]][k] = v
            else:
                bad.append(k)
        if bad:
            known = sorted(["horizon", *GROUPS, *FLAT])
            raise ValueError(f"unknown configuration field(s): {', '.join(sorted(bad))} "
                             f"(known: {', '.join(known)})")
        groups = {}
        for g in GROUPS:
            cur = whole.get(g, getattr(self, g))
            if grouped[g]:  # by group: unknown names are named by their path, e.g. cost.x
                cur = replace_nested(cur, grouped[g], f"{g}.")
            groups[g] = replace_nested(cur, per[g], "") if per[g] else cur
        return ControllerConfig(horizon, **groups)


def _eps_of(eps: float, name: str, system: Any) -> float:
    if not 0.0 < eps < 1.0:
        raise ValueError(f"{name}: the chance level {eps} of system {system.name!r} must lie "
                         "in the open interval (0, 1) for the controllers")
    return float(eps)


def _flat_property(group: str, name: str) -> property:
    def get(self: ControllerConfig) -> Any:
        return getattr(getattr(self, group), name)

    get.__doc__ = f"`{group}.{name}` (see `{GROUPS[group].__name__}`)."
    return property(get)


for _name, _group in FLAT.items():
    setattr(ControllerConfig, _name, _flat_property(_group, _name))


def replace_nested(obj: Any, changes: dict[str, Any], prefix: str) -> Any:
    """A validated copy of the frozen dataclass `obj` with `changes` applied.

    A field that holds a dataclass takes a dict of changes to its current value (applied
    recursively); the IPOPT `extra`/`warm_extra` option lists take a dict {option: value}.
    ValueError names an unknown field by its full path (e.g. `ipopt.max_itr`).
    """
    if not isinstance(changes, dict):
        raise ValueError(f"{prefix or 'config'}: expected an object of settings, got {changes!r}")
    names = {f.name for f in fields(obj)}
    bad = sorted(set(changes) - names)
    if bad:
        raise ValueError(
            f"unknown configuration field(s): {', '.join(prefix + b for b in bad)} "
            f"(known{' in ' + prefix.rstrip('.') if prefix else ''}: {', '.join(sorted(names))})"
        )
    resolved: dict[str, Any] = {}
    for key, value in changes.items():
        current = getattr(obj, key)
        if is_dataclass(current) and isinstance(value, dict):
            value = replace_nested(current, value, f"{prefix}{key}.")
        elif key in ("extra", "warm_extra") and isinstance(value, dict):
            value = tuple(value.items())
        resolved[key] = value
    return replace(obj, **resolved)
