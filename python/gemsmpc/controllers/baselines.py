"""Labelled baselines that know the plant (not methods of the paper).

ORACLE (`OracleController`): a one-step controller that knows the plant's true conditional
mean f. OPEN LOOP (`OpenLoopController`): applies the true trim input of the current
reference, no feedback.

ORACLE details:

Not a method of the paper and not one of the four compared controllers. It inverts the
plant's own f (which no real controller may see) one cycle ahead: it picks the input u in
the box that puts E[x_{k+1} | x_k, u] on the reference, with a weak pull towards the trim
input of that reference (three inputs, two targets). It has no model error and no
horizon, so it shows what the noise alone leaves (docs/virtual-engine.md quotes var(CA50)
≈ 4.6–5.0 °CA², IMEP RMSE ≈ 0.13 bar for it), and it is fast: the tests of the study
machinery run on it. Its interface is the controllers' (`solve`, `reset`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares

from gemsmpc.plant.interface import Plant, require_mean, trim_input
from gemsmpc.system import System, load_system

F64 = npt.NDArray[np.float64]


@dataclass
class BaselineSolution:
    """Result of one baseline solve (a `gemsmpc.controllers.base.Decision`)."""

    u0: F64  # (3,) physical input to apply
    status: str
    success: bool
    iterations: int
    wall_time: float  # [s]
    slacks: F64 = field(default_factory=lambda: np.zeros(0))
    slack_active: bool = False
    fallback: str | None = None


class OracleController:
    """One-step inversion of the plant's true f (labelled ORACLE baseline, see module doc).

    `weight_u` weighs ‖(u − u_trim)/box span‖ against the CA50 error [°CA] and 10× the IMEP
    error [bar]. Warm start: the previous solution.
    """

    def __init__(
        self, plant: Plant, weight_u: float = 0.02, *, system: System | None = None
    ) -> None:
        # `system` (default: the virtual engine's) gives the box; the controller table does
        # not pass one yet
        self._system = load_system(system)
        self._plant = plant
        self._mean = require_mean(plant, self._system.plant, "the oracle")
        self._lo = self._system.u_low.copy()
        self._span = self._system.u_high - self._system.u_low
        self._weight_u = float(weight_u)
        self._trims: dict[tuple[float, float], F64] = {}
        self._z_prev: F64 | None = None

    def reset(self) -> None:
        """Forget the warm start (a new run). The trim inputs are kept: they are pure."""
        self._z_prev = None

    def _trim(self, reference: F64) -> F64:
        key = (float(reference[0]), float(reference[1]))
        if key not in self._trims:
            self._trims[key] = trim_input(self._system, self._plant, key[0], key[1])
        return self._trims[key]

    def solve(self, x: F64, reference: F64) -> BaselineSolution:
        """Input for the measured state x (3,) and reference (CA50, IMEP) (2,)."""
        t0 = time.perf_counter()
        x = np.asarray(x, dtype=np.float64)
        reference = np.asarray(reference, dtype=np.float64)
        z_trim = (self._trim(reference) - self._lo) / self._span
        mean, lo, span, wu = self._mean, self._lo, self._span, self._weight_u

        def residual(z: F64) -> F64:
            fx = mean(x, lo + z * span)
            return np.concatenate(
                ([fx[0] - reference[0], 10.0 * (fx[1] - reference[1])], wu * (z - z_trim))
            )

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

    Shows what the engine does on its own at the right mean input (labelled baseline).
    """

    def __init__(self, plant: Plant, *, system: System | None = None) -> None:
        self._system = load_system(system)
        self._plant = plant
        require_mean(plant, self._system.plant, "the open loop")
        self._trims: dict[tuple[float, float], F64] = {}

    def reset(self) -> None:
        """Nothing to forget (no warm start)."""

    def solve(self, x: F64, reference: F64) -> BaselineSolution:
        t0 = time.perf_counter()
        key = (float(reference[0]), float(reference[1]))
        if key not in self._trims:
            self._trims[key] = trim_input(self._system, self._plant, key[0], key[1])
        return BaselineSolution(
            u0=self._trims[key].copy(),
            status="open loop",
            success=True,
            iterations=0,
            wall_time=time.perf_counter() - t0,
        )
