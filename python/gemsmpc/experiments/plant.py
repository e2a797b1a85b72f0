"""The plant of a closed-loop study, behind one small interface.

`Plant` is what the study needs from the engine: the step with explicit noise, the
conditional-mean map f, steady states, the input box and the safe input. `make_plant(name)`
builds it: "virtual-engine" is `gemsmpc.engine.VirtualEngine` (the project's test bench and
the plant of every study). The name is part of the study settings, so another plant can be
added without touching the runner.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares

F64 = npt.NDArray[np.float64]


class Plant(Protocol):
    """What a study needs from a plant (all physical units, float64)."""

    name: str
    version: str
    u_lower: F64  # (3,) input box
    u_upper: F64  # (3,)
    safe_input: F64  # (3,)

    def step(self, x: F64, u: F64, w: F64) -> tuple[F64, bool]:
        """x_{k+1} (3,) and the misfire flag, from x_k (3,), u_k (3,), noise w_k (2,)."""
        ...

    def f(self, x: F64, u: F64) -> F64:
        """Conditional mean E[x_{k+1} | x_k, u_k] (3,)."""
        ...

    def steady_state(self, u: F64) -> F64:
        """Steady state (3,) of f under the constant input u."""
        ...


class VirtualEnginePlant:
    """`gemsmpc.engine.VirtualEngine` seen through `Plant`."""

    name = "virtual-engine"

    def __init__(self) -> None:
        try:
            from gemsmpc.engine import VirtualEngine
        except ImportError as exc:  # the engine is a separate part of the project
            raise ValueError(
                "plant 'virtual-engine': gemsmpc.engine.VirtualEngine is not available in this "
                f"build ({exc})"
            ) from exc
        self._engine = VirtualEngine()
        eng = self._engine
        self.version = str(getattr(eng, "VERSION", getattr(eng, "version", "unknown")))
        lower, upper = _input_box(eng)
        self.u_lower = lower
        self.u_upper = upper
        self.safe_input = np.asarray(eng.SAFE_INPUT, dtype=np.float64).copy()

    def step(self, x: F64, u: F64, w: F64) -> tuple[F64, bool]:
        x_next, misfire = self._engine.step(x, u, w)
        return np.asarray(x_next, dtype=np.float64).reshape(3), bool(np.asarray(misfire))

    def f(self, x: F64, u: F64) -> F64:
        return np.asarray(self._engine.f(x, u), dtype=np.float64).reshape(3)

    def steady_state(self, u: F64) -> F64:
        return np.asarray(self._engine.steady_state(u), dtype=np.float64).reshape(3)


def _input_box(engine: object) -> tuple[F64, F64]:
    """(lower, upper) input box of the engine, whatever the attribute is called."""
    for lo_name, hi_name in (("INPUT_LOW", "INPUT_HIGH"), ("U_MIN", "U_MAX")):
        if hasattr(engine, lo_name) and hasattr(engine, hi_name):
            lo = np.asarray(getattr(engine, lo_name), dtype=np.float64)
            hi = np.asarray(getattr(engine, hi_name), dtype=np.float64)
            return lo.reshape(3).copy(), hi.reshape(3).copy()
    for box_name in ("INPUT_BOX", "U_BOX", "input_box"):
        if hasattr(engine, box_name):
            box = np.asarray(getattr(engine, box_name), dtype=np.float64)
            if box.shape == (3, 2):
                return box[:, 0].copy(), box[:, 1].copy()
            if box.shape == (2, 3):
                return box[0].copy(), box[1].copy()
    # The box is fixed by docs/virtual-engine.md; use it when the engine does not export it.
    return np.array([172.0, 0.5, 0.0]), np.array([232.0, 0.97, 0.4])


def make_plant(name: str) -> Plant:
    """Build the plant called `name` (only "virtual-engine" so far)."""
    if name == "virtual-engine":
        return VirtualEnginePlant()
    raise ValueError(f"plant: unknown plant {name!r} (known: 'virtual-engine')")


def trim_input(plant: Plant, ca50: float, imep: float, tw: float | None = None) -> F64:
    """Input (3,) whose steady state under the plant's true f has (CA50, IMEP) = (ca50, imep).

    Two equations, three inputs: the ethanol duration is pulled weakly towards `tw` (default:
    the safe input's), so the solution is unique. Solved by bounded least squares on the
    steady-state residual f(x*, u) − x* at x* = (ca50, imep, ·).

    # Errors
    ValueError if no input in the box reaches the target within 1e-6 (°CA, bar).
    """
    lo, hi = plant.u_lower, plant.u_upper
    span = hi - lo
    tw0 = plant.safe_input[2] if tw is None else float(tw)
    target = np.array([ca50, imep])

    def residual(z: F64) -> F64:
        u = lo + z * span
        x = np.array([ca50, imep, 0.0])
        fx = plant.f(x, u)
        return np.array([fx[0] - ca50, (fx[1] - imep) * 10.0, 1e-3 * (u[2] - tw0) / span[2]])

    z0 = np.clip((plant.safe_input - lo) / span, 0.0, 1.0)
    sol = least_squares(residual, z0, bounds=(0.0, 1.0), xtol=1e-14, ftol=1e-14, gtol=1e-14)
    u = lo + sol.x * span
    x = np.array([ca50, imep, 0.0])
    err = plant.f(x, u)[:2] - target
    if not np.all(np.abs(err) < 1e-6):
        raise ValueError(
            f"no input in the box holds CA50 = {ca50} °CA, IMEP = {imep} bar in steady state "
            f"(best residual {err})"
        )
    return u


def initial_state(plant: Plant, policy: str, ca50: float, imep: float) -> tuple[F64, F64]:
    """(x0 (3,), u_start (3,)): the state every run starts from, and the input that holds it.

    "trim": the plant's steady state under `trim_input(plant, ca50, imep)`;
    "safe": the steady state under the plant's safe input.
    """
    if policy == "trim":
        u = trim_input(plant, ca50, imep)
    elif policy == "safe":
        return plant.steady_state(plant.safe_input.copy()), plant.safe_input.copy()
    else:
        raise ValueError(f"start: unknown policy {policy!r}")
    x0 = plant.steady_state(u)
    # The steady-state search can land on another equilibrium (the engine has several).
    if not np.allclose(x0[:2], [ca50, imep], atol=1e-4):
        raise ValueError(
            f"the plant's steady state under the trim input {u} is {x0}, not the target "
            f"({ca50}, {imep}): another equilibrium"
        )
    return x0, u
