"""The start of a study's runs for any system: the start state x0 and the input that holds it.

A study starts every run from one state (`StudySettings.start`, default the system's
`reference.start`):

- explicit state values (n_x): x0 is them, the start input is the system's safe input;
- "safe": the plant's steady state under the safe input (needs `steady_state(u)`);
- "trim": the plant's steady state under the trim input of the first reference: the input
  that holds the tracked states at their first reference values in steady state of the
  plant's true mean (needs `mean(x, u)` and `steady_state(u)`).

The trim of the shipped virtual engine is `gemsmpc.plant.interface.initial_state` (its own
formulation, kept so that the engine's studies start from exactly the same bits as before);
every other system uses `trim_steady_state` below.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares

from gemsmpc.plant.interface import initial_state, require_mean
from gemsmpc.system import System, load_system

F64 = npt.NDArray[np.float64]

__all__ = ["is_shipped_engine", "start_state", "trim_steady_state"]

#: Largest steady-state residual of a trim, relative to each state's box width.
TRIM_TOL = 1e-6


def is_shipped_engine(system: System) -> bool:
    """True if `system` is the shipped virtual engine (equal definition): its studies keep
    the engine's own trim, its report quotes the paper's numbers."""
    return bool(system == load_system(None))


def trim_steady_state(system: System, plant: Any, reference: F64) -> tuple[F64, F64]:
    """(x* (n_x,), u* (n_u,)): a steady state x* = mean(x*, u*) of the plant whose tracked
    states equal `reference` (n_tracked,), with u* in the input box and as close to the safe
    input as that allows.

    Solved by bounded least squares over the inputs and the untracked states (each scaled
    to its box): the steady-state residual (mean(x, u) − x) / box width of every state with
    a weak pull 1e-3 · (u − u_safe) / input span (it picks one of many solutions), then the
    residual alone from there (the pull must not move the steady state).

    # Errors
    ValueError (one line) if the plant has no `mean`, or no input in the box and no state in
    the box holds the reference within `TRIM_TOL` of each state's box width.
    """
    mean = require_mean(plant, system.plant, "the trim start")
    d = system.dims
    ref = np.asarray(reference, dtype=np.float64).reshape(-1)
    if ref.shape != (len(d.tracked),):
        raise ValueError(f"reference: expected shape ({len(d.tracked)},) = (n_tracked,) of "
                         f"system {system.name!r}, got {ref.shape}")
    free = [i for i in range(d.n_x) if i not in d.tracked]
    x_lo, x_span = system.x_low, system.x_high - system.x_low
    u_lo, u_span = system.u_low, system.u_high - system.u_low
    z_safe = (system.safe_input - u_lo) / u_span

    def unpack(z: F64) -> tuple[F64, F64]:
        u = u_lo + z[: d.n_u] * u_span
        x = np.empty(d.n_x)
        x[list(d.tracked)] = ref
        x[free] = x_lo[free] + z[d.n_u:] * x_span[free]
        return x, u

    def gap_of(z: F64) -> F64:
        x, u = unpack(z)
        return (np.asarray(mean(x, u), dtype=np.float64) - x) / x_span

    def pulled(z: F64) -> F64:
        return np.concatenate((gap_of(z), 1e-3 * (z[: d.n_u] - z_safe)))

    tol = {"xtol": 1e-14, "ftol": 1e-14, "gtol": 1e-14}
    z0 = np.concatenate((np.clip(z_safe, 0.0, 1.0), np.full(len(free), 0.5)))
    sol = least_squares(pulled, z0, bounds=(0.0, 1.0), **tol)
    sol = least_squares(gap_of, sol.x, bounds=(0.0, 1.0), **tol)
    x, u = unpack(sol.x)
    gap = (np.asarray(mean(x, u), dtype=np.float64) - x) / x_span
    if not np.all(np.abs(gap) < TRIM_TOL):
        shown = ", ".join(f"{t} = {v:g}" for t, v in zip(system.reference.tracked, ref,
                                                         strict=True))
        raise ValueError(f"no input in the box of system {system.name!r} holds {shown} in "
                         f"steady state (largest relative residual {np.abs(gap).max():.3g})")
    return x, u


def start_state(
    system: System, plant: Any, start: str | tuple[float, ...], reference: F64
) -> tuple[F64, F64]:
    """(x0 (n_x,), u_start (n_u,)) of a study (module doc); `reference` (n_tracked,) is the
    reference of cycle 0.

    # Errors
    ValueError (one line) for an unknown policy, a plant without the method the policy
    needs, or a trim that does not exist.
    """
    safe = np.array(system.safe_input, dtype=np.float64)
    ref = np.asarray(reference, dtype=np.float64).reshape(-1)
    if not isinstance(start, str):
        x0 = np.asarray(start, dtype=np.float64).reshape(-1)
        if x0.shape != (system.dims.n_x,):
            raise ValueError(f"start: expected {system.dims.n_x} state values (n_x of system "
                             f"{system.name!r}), got {x0.size}")
        return x0.copy(), safe
    if start not in ("trim", "safe"):
        raise ValueError(f"start: unknown policy {start!r} (trim, safe or state values)")
    if start == "trim" and is_shipped_engine(system):
        # the engine's own trim (its numbers: the start of every engine study so far)
        return initial_state(system, plant, "trim", float(ref[0]), float(ref[1]))
    if start == "trim":
        require_mean(plant, system.plant, "the trim start")
    steady = getattr(plant, "steady_state", None)
    if not callable(steady):
        raise ValueError(f"start {start!r} needs the plant's steady_state(u); {system.plant} "
                         "has none (give the start state's values instead)")
    if start == "safe":
        return np.asarray(steady(safe.copy()), dtype=np.float64).reshape(-1), safe
    _, u = trim_steady_state(system, plant, ref)
    x0 = np.asarray(steady(u.copy()), dtype=np.float64).reshape(-1)
    tracked = list(system.dims.tracked)
    scale = (system.x_high - system.x_low)[tracked]
    # steady_state may land on another equilibrium than the one the trim found
    if not np.all(np.abs(x0[tracked] - ref) <= 1e-4 * scale):
        raise ValueError(f"the plant's steady state under the trim input {u.tolist()} is "
                         f"{x0.tolist()}, not the reference {ref.tolist()} of the tracked "
                         f"states: another equilibrium")
    return x0, u
