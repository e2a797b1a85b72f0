"""Labelled baselines that know the plant (not methods of the paper).

ORACLE (`OracleController`): a one-step controller that knows the plant's true conditional
mean f. OPEN LOOP (`OpenLoopController`): applies the true trim input of the current
reference, no feedback.

ORACLE details:

Not a method of the paper and not one of the four compared controllers. It inverts the
plant's own f (which no real controller may see) one cycle ahead: it picks the input u in
the box that puts the tracked states of E[x_{k+1} | x_k, u] on the reference, with a weak
pull towards the true trim input of that reference (more inputs than tracked states leave
a choice). It has no model error and no horizon, so it shows what the noise alone leaves
(docs/virtual-engine.md quotes the shipped engine's figures for it), and it is fast: the
tests of the study machinery run on it. Its interface is the controllers' (`solve`, `reset`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares

from gemsmpc.plant.interface import require_mean, trim_input
from gemsmpc.system import System, load_system

F64 = npt.NDArray[np.float64]


@dataclass
class BaselineSolution:
    """Result of one baseline solve (a `gemsmpc.controllers.base.Decision`)."""

    u0: F64  # (n_u,) physical input to apply
    status: str
    success: bool
    iterations: int
    wall_time: float  # [s]
    slacks: F64 = field(default_factory=lambda: np.zeros(0))
    slack_active: bool = False
    fallback: str | None = None


def _system_and_plant(first: Any, plant: Any, system: Any) -> tuple[System, Any]:
    """(system, plant) of the forms `Cls(system, plant)` and `Cls(plant, system=...)`."""
    if isinstance(first, System | str) and plant is not None:
        return load_system(first), plant
    if plant is not None:
        raise ValueError("give the system and the plant: Cls(system, plant)")
    return load_system(system), first


def decade_weights(system: System) -> F64:
    """The default weights of the tracked states' errors: powers of ten that bring each
    tracked state's box width into the decade of the first one's (a first state of box width
    11 and a second of width 2.5: weights 1 and 10)."""
    tr = system.dims.tracked
    width = system.x_high - system.x_low
    return np.array([10.0 ** round(float(np.log10(width[tr[0]] / width[t]))) for t in tr])


def true_trim_input(system: System, plant: Any, reference: Any, needs: str) -> F64:
    """The input (n_u,) whose steady state under the plant's true mean holds the tracked
    states at `reference`, near the safe input. For two tracked states 0, 1 of three states
    and three inputs (the engine's shape) `gemsmpc.plant.interface.trim_input`; otherwise
    bounded least squares over (inputs in the box, free states, from the plant's steady state
    under the safe input if it has `steady_state`, else the box centre) on the steady-state
    residual mean(x*, u) − x* (x*[tracked] = reference, rows per state box width), with a weak pull
    (1e-3 per input box width) of the inputs to the safe input, then polished on the
    steady-state residual alone.

    # Errors
    ValueError if the plant has no mean, or no input reaches the target within 1e-6."""
    d = system.dims
    ref = np.asarray(reference, dtype=np.float64).ravel()
    if ref.shape != (len(d.tracked),):
        raise ValueError(f"reference: expected shape ({len(d.tracked)},) = (n_tracked,) of "
                         f"system {system.name!r}, got {ref.shape}")
    if (d.n_x, d.n_u, d.tracked) == (3, 3, (0, 1)):
        return trim_input(system, plant, float(ref[0]), float(ref[1]))
    mean = require_mean(plant, system.plant, needs)
    lo, span = system.u_low, system.u_high - system.u_low
    tr = list(d.tracked)
    free = [k for k in range(d.n_x) if k not in tr]
    xs = (system.x_high - system.x_low)
    z_safe = np.clip((system.safe_input - lo) / span, 0.0, 1.0)

    def state(y: F64) -> F64:
        x = np.empty(d.n_x)
        x[tr] = ref
        x[free] = y[d.n_u:]
        return x

    def residual(y: F64) -> F64:
        x = state(y)
        fx = np.asarray(mean(x, lo + y[: d.n_u] * span), dtype=np.float64)
        return np.concatenate([(fx - x) / xs, 1e-3 * (y[: d.n_u] - z_safe)])

    # free states start at the steady state under the safe input when the plant has one
    # (the box centre can lie in another basin: the CSTR's T_R = 95 there), else the centre
    x_mid = 0.5 * (system.x_low + system.x_high)
    steady = getattr(plant, "steady_state", None)
    if callable(steady):
        x_s = np.asarray(steady(system.safe_input.copy()), dtype=np.float64).reshape(-1)
        if x_s.shape == (d.n_x,) and np.all(np.isfinite(x_s)):
            x_mid = np.clip(x_s, system.x_low, system.x_high)
    y0 = np.concatenate([z_safe, x_mid[free]])
    bounds = (np.concatenate([np.zeros(d.n_u), system.x_low[free]]),
              np.concatenate([np.ones(d.n_u), system.x_high[free]]))
    sol = least_squares(residual, y0, bounds=bounds, xtol=1e-14, ftol=1e-14, gtol=1e-14)

    def steady(y: F64) -> F64:
        x = state(y)
        return (np.asarray(mean(x, lo + y[: d.n_u] * span), dtype=np.float64) - x) / xs

    # polish on the equations alone: the pull selects among the steady states; where they
    # are isolated (as many unknowns as equations) it must not move the solution off them
    sol = least_squares(steady, sol.x, bounds=bounds, xtol=1e-15, ftol=1e-15, gtol=1e-15)
    x = state(sol.x)
    u = lo + sol.x[: d.n_u] * span
    err = np.asarray(mean(x, u), dtype=np.float64) - x
    if not np.all(np.abs(err) < 1e-6 * np.maximum(1.0, np.abs(x))):
        names = ", ".join(f"{system.state_names[t]} = {v}" for t, v in zip(tr, ref, strict=True))
        raise ValueError(f"no input in the box holds {names} in steady state (best residual "
                         f"{err})")
    return np.asarray(u, dtype=np.float64)


class OracleController:
    """One-step inversion of the plant's true f (labelled ORACLE baseline, see module doc).

    `OracleController(system, plant, weight_u=0.02, weights=None)` (also the earlier form
    `OracleController(plant, weight_u, system=...)`): `weights` (n_tracked,) weigh the
    tracked states' errors (default `decade_weights`), `weight_u` weighs
    ‖(u − u_trim)/box span‖ against them. Warm start: the previous solution. The plant must
    have `mean(x, u)` (ValueError otherwise).
    """

    def __init__(
        self,
        system: Any,
        plant: Any = None,
        /,
        weight_u: float = 0.02,
        weights: Any = None,
        **kw: Any,
    ) -> None:
        if isinstance(plant, int | float) and not isinstance(plant, bool):
            # the earlier positional form OracleController(plant, weight_u)
            weight_u, plant = float(plant), None
        legacy = kw.pop("system", None)
        if kw:
            raise TypeError(f"unexpected keyword(s) {', '.join(sorted(kw))}")
        self._system, self._plant = _system_and_plant(system, plant, legacy)
        self._mean = require_mean(self._plant, self._system.plant, "the oracle")
        self._lo = self._system.u_low.copy()
        self._span = self._system.u_high - self._system.u_low
        self._weight_u = float(weight_u)
        self._tracked = np.array(self._system.dims.tracked, dtype=np.intp)
        w = decade_weights(self._system) if weights is None else np.asarray(
            weights, dtype=np.float64)
        if w.shape != (self._tracked.size,) or not np.all(np.isfinite(w)) or np.any(w <= 0):
            raise ValueError(f"weights: expected {self._tracked.size} positive numbers "
                             f"(n_tracked), got {weights!r}")
        self._w = w
        self._trims: dict[tuple[float, ...], F64] = {}
        self._z_prev: F64 | None = None

    def reset(self) -> None:
        """Forget the warm start (a new run). The trim inputs are kept: they are pure."""
        self._z_prev = None

    def _trim(self, reference: F64) -> F64:
        key = tuple(float(r) for r in reference)
        if key not in self._trims:
            self._trims[key] = true_trim_input(self._system, self._plant, key, "the oracle")
        return self._trims[key]

    def solve(self, x: F64, reference: F64) -> BaselineSolution:
        """Input for the measured state x (n_x,) and the reference (n_tracked,)."""
        t0 = time.perf_counter()
        x = np.asarray(x, dtype=np.float64)
        reference = np.asarray(reference, dtype=np.float64)
        z_trim = (self._trim(reference) - self._lo) / self._span
        mean, lo, span, wu = self._mean, self._lo, self._span, self._weight_u
        tr, w = self._tracked, self._w
        if tr.size == 2 and w[0] == 1.0:
            # the same operations as the two-target form the engine's studies were run with
            w1 = float(w[1])

            def residual(z: F64) -> F64:
                fx = mean(x, lo + z * span)
                return np.concatenate(
                    ([fx[tr[0]] - reference[0], w1 * (fx[tr[1]] - reference[1])],
                     wu * (z - z_trim))
                )
        else:
            def residual(z: F64) -> F64:
                fx = np.asarray(mean(x, lo + z * span), dtype=np.float64)
                return np.concatenate((w * (fx[tr] - reference), wu * (z - z_trim)))

        z0 = z_trim if self._z_prev is None else self._z_prev
        sol = least_squares(residual, z0, bounds=(0.0, 1.0), xtol=1e-10, ftol=1e-10)
        self._z_prev = sol.x.copy()
        return BaselineSolution(
            u0=lo + sol.x * span,
            status=str(sol.message),
            success=bool(sol.success),
            iterations=int(sol.nfev),
            wall_time=time.perf_counter() - t0,
        )


class OpenLoopController:
    """OPEN-LOOP baseline: the plant's true trim input of the reference, no feedback.

    `OpenLoopController(system, plant)` (also `OpenLoopController(plant, system=...)`).
    Shows what the plant does on its own at the right mean input (labelled baseline).
    """

    def __init__(self, system: Any, plant: Any = None, /, **kw: Any) -> None:
        legacy = kw.pop("system", None)
        if kw:
            raise TypeError(f"unexpected keyword(s) {', '.join(sorted(kw))}")
        self._system, self._plant = _system_and_plant(system, plant, legacy)
        require_mean(self._plant, self._system.plant, "the open loop")
        self._trims: dict[tuple[float, ...], F64] = {}

    def reset(self) -> None:
        """Nothing to forget (no warm start)."""

    def solve(self, x: F64, reference: F64) -> BaselineSolution:
        t0 = time.perf_counter()
        key = tuple(float(r) for r in np.asarray(reference, dtype=np.float64).ravel())
        if key not in self._trims:
            self._trims[key] = true_trim_input(self._system, self._plant, key,
                                               "the open loop")
        return BaselineSolution(
            u0=self._trims[key].copy(),
            status="open loop",
            success=True,
            iterations=0,
            wall_time=time.perf_counter() - t0,
        )
