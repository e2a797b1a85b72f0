"""The plant of a closed-loop study, behind one small protocol, and the helpers generic code
calls on it.

`Plant` is all a study needs of a plant, of any dimensions: `step(x, u, w) -> x_next`. A
user's class satisfies it without inheriting from anything of this package. Optional
methods: `failed(x_next) -> bool` (a failure flag such as the engine's misfire; without it
the system file's `[failure]` rule decides, see `plant_failed`), `mean(x, u)` (the
conditional mean E[x_{k+1} | x_k, u_k], needed only by the labelled baselines that know the
plant: the oracle, the open loop, the truth ceiling), `steady_state(u)`, `begin_run(w)` (called
by the closed loop before each run with a standard normal (noise_dim,) draw of the run's own
stream, `gemsmpc.experiments.protocol.run_draw`: a plant whose parameters are constant
through a run draws them from it) and `ode()` (the plant's ODE description, a
`gemsmpc.plant.ode.OdeModel`, needed only by the rows that know the plant's model
structure: the do-mpc peers on the ODE model).

The plant's dimensions, names, boxes and safe input live in its `gemsmpc.system.System`
(`system.make_plant()` builds the plant). `trim_input` and `initial_state` find the start
of a study; they still speak of the engine's CA50 and IMEP (the experiments layer
generalises them).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares

if TYPE_CHECKING:
    from gemsmpc.system import System

F64 = npt.NDArray[np.float64]

__all__ = [
    "Plant",
    "has_mean",
    "has_ode",
    "initial_state",
    "make_plant",
    "mean_refusal",
    "ode_refusal",
    "plant_failed",
    "require_mean",
    "require_ode",
    "trim_input",
]


@runtime_checkable
class Plant(Protocol):
    """What a study needs of a plant (physical units, float64); users need not inherit.

    Only `step` is required (so `isinstance(obj, Plant)` checks just that). Optional:
    `failed(x_next) -> bool`, `mean(x, u) -> (n_x,)`, `steady_state(u) -> (n_x,)`,
    `ode() -> gemsmpc.plant.ode.OdeModel`.
    """

    def step(self, x: F64, u: F64, w: F64) -> F64:
        """x_{k+1} (n_x,) from x_k (n_x,), u_k (n_u,) and the noise w_k (noise_dim,),
        a standard normal draw."""
        ...


def _method(plant: Any, name: str) -> Callable[..., Any] | None:
    m = getattr(plant, name, None)
    return m if callable(m) else None


def has_mean(plant: Any) -> bool:
    """True if the plant offers its conditional mean `mean(x, u)`."""
    return _method(plant, "mean") is not None


def has_ode(plant: Any) -> bool:
    """True if the plant offers its ODE description `ode()`."""
    return _method(plant, "ode") is not None


def ode_refusal(plant_name: str, needs: str = "the ODE-model controllers") -> str:
    """The one-line refusal when something needs the plant's ODE description."""
    return f"{needs} need(s) the plant's ode() (its ODE model); {plant_name} has none"


def require_ode(plant: Any, system: System, needs: str = "the ODE-model controllers") -> Any:
    """The plant's checked ODE description (`gemsmpc.plant.ode.check_ode` against `system`);
    ValueError (one line, `ode_refusal`) if it has none."""
    from gemsmpc.plant.ode import check_ode

    ode = _method(plant, "ode")
    if ode is None:
        raise ValueError(ode_refusal(f"the plant {system.plant!r} of system {system.name!r}",
                                     needs))
    return check_ode(ode(), system)


def plant_failed(system: System, plant: Any, x_next: F64) -> bool:
    """The failure flag of a step that gave `x_next` (n_x,): the plant's own `failed` if
    it has one, else the system's `[failure]` rule, else False."""
    failed = _method(plant, "failed")
    if failed is not None:
        return bool(failed(x_next))
    if system.failure is not None:
        return system.failure_of(x_next)
    return False


def mean_refusal(plant_name: str, needs: str = "the oracle/truth ceiling") -> str:
    """The one-line refusal when something needs the plant's conditional mean."""
    return f"{needs} needs the plant's mean(x, u); {plant_name} has none"


def require_mean(
    plant: Any, plant_name: str | None = None, needs: str = "the oracle/truth ceiling"
) -> Callable[[F64, F64], F64]:
    """The plant's `mean(x, u)`; ValueError (`mean_refusal`, one line) if it has none.
    `plant_name` names it in the message (default: its class name)."""
    mean = _method(plant, "mean")
    if mean is None:
        raise ValueError(mean_refusal(plant_name or type(plant).__name__, needs))
    return mean


def make_plant(name: str = "virtual-engine") -> Plant:
    """The plant of the system `name` (a shipped system's name or a system file):
    `load_system(name).make_plant()`, kept for callers that name a plant."""
    from gemsmpc.system import load_system

    return load_system(name).make_plant()


def trim_input(
    system: System, plant: Any, ca50: float, imep: float, tw: float | None = None
) -> F64:
    """Input (3,) whose steady state under the plant's true mean has (CA50, IMEP) =
    (ca50, imep), within the system's input box.

    Two equations, three inputs: the ethanol duration is pulled weakly towards `tw` (default:
    the safe input's), so the solution is unique. Solved by bounded least squares on the
    steady-state residual mean(x*, u) − x* at x* = (ca50, imep, ·).

    # Errors
    ValueError if the plant has no mean, or no input in the box reaches the target within
    1e-6 (°CA, bar).
    """
    mean = require_mean(plant, system.plant, "the trim input")
    lo, hi = system.u_low, system.u_high
    span = hi - lo
    tw0 = system.safe_input[2] if tw is None else float(tw)
    target = np.array([ca50, imep])

    def residual(z: F64) -> F64:
        u = lo + z * span
        x = np.array([ca50, imep, 0.0])
        fx = mean(x, u)
        return np.array([fx[0] - ca50, (fx[1] - imep) * 10.0, 1e-3 * (u[2] - tw0) / span[2]])

    z0 = np.clip((system.safe_input - lo) / span, 0.0, 1.0)
    sol = least_squares(residual, z0, bounds=(0.0, 1.0), xtol=1e-14, ftol=1e-14, gtol=1e-14)
    u = lo + sol.x * span
    x = np.array([ca50, imep, 0.0])
    err = mean(x, u)[:2] - target
    if not np.all(np.abs(err) < 1e-6):
        raise ValueError(
            f"no input in the box holds CA50 = {ca50} °CA, IMEP = {imep} bar in steady state "
            f"(best residual {err})"
        )
    return np.asarray(u, dtype=np.float64)


def initial_state(
    system: System, plant: Any, policy: str, ca50: float, imep: float
) -> tuple[F64, F64]:
    """(x0 (3,), u_start (3,)): the state every run starts from, and the input that holds it.

    "trim": the plant's steady state under `trim_input(system, plant, ca50, imep)`;
    "safe": the steady state under the system's safe input.
    """
    steady = _method(plant, "steady_state")
    if steady is None:
        raise ValueError(
            f"the start state needs the plant's steady_state(u); {system.plant} has none"
        )
    safe = np.array(system.safe_input, dtype=np.float64)
    if policy == "trim":
        u = trim_input(system, plant, ca50, imep)
    elif policy == "safe":
        return np.asarray(steady(safe.copy()), dtype=np.float64), safe
    else:
        raise ValueError(f"start: unknown policy {policy!r}")
    x0 = np.asarray(steady(u), dtype=np.float64)
    # The steady-state search can land on another equilibrium (the engine has several).
    if not np.allclose(x0[:2], [ca50, imep], atol=1e-4):
        raise ValueError(
            f"the plant's steady state under the trim input {u} is {x0}, not the target "
            f"({ca50}, {imep}): another equilibrium"
        )
    return x0, u
