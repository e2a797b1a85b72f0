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
from gemsmpc.nlp.ipopt import IpoptConfig
from gemsmpc.nlp.ocp import DEFAULT_KERNEL_SMOOTHING, MMD_KERNELS, kappa
from gemsmpc.nlp.pce import ESTIMATORS
from gemsmpc.system import load_system

Matrix = tuple[tuple[float, ...], ...]

# The plant's boxes and safe input are the defaults; their one home is the engine's system
# file (systems/virtual-engine.toml, numbers of docs/virtual-engine.md, "Signals").
_ENGINE = load_system("virtual-engine")
STATE_BOX: tuple[tuple[float, float], ...] = tuple(
    (float(lo), float(hi)) for lo, hi in zip(_ENGINE.x_low, _ENGINE.x_high, strict=True)
)
INPUT_BOX: tuple[tuple[float, float], ...] = tuple(
    (float(lo), float(hi)) for lo, hi in zip(_ENGINE.u_low, _ENGINE.u_high, strict=True)
)
SAFE_INPUT: tuple[float, ...] = tuple(float(v) for v in _ENGINE.safe_input)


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


@dataclass(frozen=True)
class ControllerConfig:
    """Configuration shared by NMPC, Gaussian SMPC, PC-SMPC and GEM-SMPC (paper's defaults).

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
    diagonal of the covariance the moment equalities match, X̃ᵀX̃ + εI = LLᵀ: the state of
    step 1 has no DPmax spread (no residual on DPmax), an exactly singular covariance under
    the cubature estimator, which would pin L₁'s last row at zero where the equality's
    gradient vanishes. The paper's formulation is
    `pce_estimator="paper", input_saturation=0, covariance_jitter=0`.
    `repair_guess` (sample OCPs): propagate every initial guess (cold or shifted) through the
    PCE once so that it satisfies the moment equalities (see `sample.py`).
    `cold_gains` (sample OCPs): the feedback gains K̃ of a cold guess, "template" (those of
    one solve at the mean operating point, made at construction) or "zero"; "auto" (default)
    is each controller's measured best: "zero" for both with the energy-score default models
    (docs/controllers.md, "Cold guess gains"; the template had been GEM-SMPC's best with the
    earlier WAE models).
    """

    horizon: int = 4
    Q: Any = (10.0, 10.0, 0.1)
    R: Any = (0.2, 1.0, 0.5)
    eps_x: float = 0.95
    eps_u: float = 0.95
    mmd_bandwidth: float = 2.5
    mmd_kernel: Literal["gaussian", "energy", "laplacian"] = "gaussian"
    mmd_smoothing: float = DEFAULT_KERNEL_SMOOTHING
    pce0: PceStepConfig = field(default_factory=_default_pce0)
    pce: PceStepConfig = field(default_factory=_default_pce)
    pce_seed: int = 20250101
    slack_penalty: float = 1e3
    covariance_mode: Literal["equality", "frobenius"] = "equality"
    frobenius_weight: float = 1e2
    state_box: Any = STATE_BOX
    input_box: Any = INPUT_BOX
    backend: Literal["rust", "casadi"] = "rust"
    warm_start: Literal["auto", "shift", "reuse", "none"] = "auto"
    warm_dual: bool = True
    warm_retarget: bool = True
    retry_cold: bool = True
    repair_guess: bool = True
    cold_gains: Literal["auto", "template", "zero"] = "auto"
    u_nominal: Any = SAFE_INPUT
    pce_estimator: str = "cubature"
    input_saturation: float = 0.05
    covariance_jitter: float = 1e-4
    ipopt: IpoptConfig = field(default_factory=IpoptConfig)

    def __post_init__(self) -> None:
        if not isinstance(self.horizon, int | np.integer) or isinstance(self.horizon, bool):
            raise ValueError(f"horizon: must be an integer, got {self.horizon!r}")
        if self.horizon < 1:
            raise ValueError(f"horizon: must be >= 1, got {self.horizon}")
        q = _matrix(self.Q, 3, "Q")
        _psd(q, "Q", strict=False)
        r = _matrix(self.R, 3, "R")
        _psd(r, "R", strict=True)
        object.__setattr__(self, "Q", q)
        object.__setattr__(self, "R", r)
        for name in ("eps_x", "eps_u"):
            e = getattr(self, name)
            if not isinstance(e, float | int) or not (0.0 < float(e) < 1.0):
                raise ValueError(f"{name}: must lie in the open interval (0, 1), got {e!r}")
            object.__setattr__(self, name, float(e))
        object.__setattr__(
            self, "mmd_bandwidth", positive_number(self.mmd_bandwidth, "mmd_bandwidth")
        )
        if self.mmd_kernel not in MMD_KERNELS:
            raise ValueError(
                f"mmd_kernel: one of {', '.join(map(repr, MMD_KERNELS))}, got {self.mmd_kernel!r}"
            )
        object.__setattr__(
            self, "mmd_smoothing", positive_number(self.mmd_smoothing, "mmd_smoothing")
        )
        object.__setattr__(
            self, "slack_penalty", positive_number(self.slack_penalty, "slack_penalty")
        )
        object.__setattr__(
            self, "frobenius_weight", positive_number(self.frobenius_weight, "frobenius_weight")
        )
        for name in ("pce0", "pce"):
            if not isinstance(getattr(self, name), PceStepConfig):
                raise ValueError(f"{name}: expected a PceStepConfig")
        if not isinstance(self.ipopt, IpoptConfig):
            raise ValueError("ipopt: expected an IpoptConfig")
        if self.covariance_mode not in ("equality", "frobenius"):
            raise ValueError(
                f"covariance_mode: 'equality' or 'frobenius', got {self.covariance_mode!r}"
            )
        if self.backend not in ("rust", "casadi"):
            raise ValueError(f"backend: 'rust' or 'casadi', got {self.backend!r}")
        if self.warm_start not in ("auto", "shift", "reuse", "none"):
            raise ValueError(
                f"warm_start: 'auto', 'shift', 'reuse' or 'none', got {self.warm_start!r}"
            )
        if self.cold_gains not in ("auto", "template", "zero"):
            raise ValueError(f"cold_gains: 'auto', 'template' or 'zero', got {self.cold_gains!r}")
        if not isinstance(self.pce_seed, int | np.integer) or self.pce_seed < 0:
            raise ValueError(f"pce_seed: must be a non-negative integer, got {self.pce_seed!r}")
        for name in ("warm_dual", "warm_retarget", "retry_cold", "repair_guess"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: expected a bool, got {getattr(self, name)!r}")
        un = np.asarray(self.u_nominal, dtype=np.float64)
        if un.shape != (3,) or not np.all(np.isfinite(un)):
            raise ValueError(f"u_nominal: expected 3 finite values, got {self.u_nominal!r}")
        object.__setattr__(self, "u_nominal", tuple(float(x) for x in un))
        object.__setattr__(self, "state_box", _box(self.state_box, 3, "state_box"))
        if self.pce_estimator not in ESTIMATORS:
            raise ValueError(
                f"pce_estimator: one of {', '.join(map(repr, ESTIMATORS))}, "
                f"got {self.pce_estimator!r}"
            )
        sat = self.input_saturation
        if isinstance(sat, bool) or not isinstance(sat, float | int) or not (0.0 <= sat <= 0.5):
            raise ValueError(
                f"input_saturation: a fraction of the input box width in [0, 0.5] "
                f"(0: off), got {sat!r}"
            )
        object.__setattr__(self, "input_saturation", float(sat))
        object.__setattr__(
            self,
            "covariance_jitter",
            positive_number(self.covariance_jitter, "covariance_jitter", allow_zero=True),
        )
        object.__setattr__(self, "input_box", _box(self.input_box, 3, "input_box"))

    # --- derived values ---------------------------------------------------------------------
    @property
    def kappa_x(self) -> float:
        """Cantelli factor of the state chance constraints (`gemsmpc.nlp.ocp.kappa`)."""
        return kappa(self.eps_x)

    @property
    def kappa_u(self) -> float:
        """Cantelli factor of the input chance constraints (`gemsmpc.nlp.ocp.kappa`)."""
        return kappa(self.eps_u)

    def q(self) -> np.ndarray:
        return np.array(self.Q)

    def r(self) -> np.ndarray:
        return np.array(self.R)

    def x_box(self) -> np.ndarray:
        """(3, 2) physical state box."""
        return np.array(self.state_box)

    def u_box(self) -> np.ndarray:
        """(3, 2) physical input box."""
        return np.array(self.input_box)

    def with_(self, **changes: Any) -> ControllerConfig:
        """A validated copy with some fields replaced.

        A nested setting (`ipopt`, `pce0`, `pce`) takes either its dataclass or a dict of
        changes to the current value (JSON: `{"ipopt": {"max_iter": 100}}`); see
        `replace_nested`.
        """
        return replace_nested(self, changes, "")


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
