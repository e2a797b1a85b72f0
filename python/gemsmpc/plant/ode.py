"""The optional ODE description of a plant: what the controllers that know the plant's model
structure (the do-mpc peers, `gemsmpc.controllers.dompc_ode`) are built from.

A plant offers it through the optional protocol method `ode() -> OdeModel` (see
`gemsmpc.plant.interface`): the continuous-time right-hand side, written once for numpy and
CasADi (`rhs(x, u, *parameters, xp=casadi)` returns dx/dt as a column of n_x entries), the
uncertain parameters with their nominal and scenario values, the sampling period of one
plant step in the rhs's time unit, and, where the model comes from a published MPC example,
that example's controller setup (`PublishedMpc`: horizon, robust horizon, discretisation,
objective weights, move penalties, soft state bounds, scaling), so that a peer row can run
the example as its authors did. A plant without `ode()` is refused by those rows with one
line (`ode_refusal`), as a plant without `mean` is by the rows that need its mean.

Nothing here names a particular plant; names are the system's state and input names.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

__all__ = ["OdeModel", "PublishedMpc", "SoftBound", "UncertainParameter", "check_ode"]


@dataclass(frozen=True)
class UncertainParameter:
    """An uncertain parameter of the rhs: its name, nominal value and scenario values (the
    first scenario value is the nominal one, as in do-mpc's `set_uncertainty_values`)."""

    name: str
    nominal: float
    values: tuple[float, ...]

    def __post_init__(self) -> None:
        vals = tuple(float(v) for v in self.values)
        if not vals or not all(np.isfinite(vals)):
            raise ValueError(f"parameter {self.name!r}: give at least one finite scenario value")
        if vals[0] != float(self.nominal):
            raise ValueError(f"parameter {self.name!r}: the first scenario value {vals[0]} "
                             f"must be the nominal value {self.nominal}")
        object.__setattr__(self, "values", vals)
        object.__setattr__(self, "nominal", float(self.nominal))


@dataclass(frozen=True)
class SoftBound:
    """A state bound of a published setup that is a soft constraint, not a hard bound:
    `state` (a system state name), `side` ("upper" or "lower"), its `value` and the
    `penalty` of its slack (do-mpc's `penalty_term_cons`)."""

    state: str
    side: Literal["upper", "lower"]
    value: float
    penalty: float


@dataclass(frozen=True)
class PublishedMpc:
    """The controller setup of a published MPC example of the model (all names are the
    system's). Objective (do-mpc's form): stage cost Σ_s lterm[s] (x_s − ref_s)², terminal
    cost Σ_s mterm[s] (x_s − ref_s)², ref_s the reference of tracked state s, plus the move
    penalty Σ_i rterm[i] (u_i,k − u_i,k−1)². Hard bounds: the system's boxes, except the
    `soft` bounds, which are soft constraints. `scaling`: a factor per state or input name
    (do-mpc's `mpc.scaling`). `discretisation`: do-mpc settings (state_discretization,
    collocation_type, collocation_deg, collocation_ni). `source`: where the setup is from."""

    n_horizon: int
    n_robust: int
    lterm: Mapping[str, float]
    mterm: Mapping[str, float]
    rterm: Mapping[str, float]
    soft: tuple[SoftBound, ...] = ()
    scaling: Mapping[str, float] = field(default_factory=dict)
    discretisation: Mapping[str, Any] = field(default_factory=dict)
    source: str = ""


@dataclass(frozen=True)
class OdeModel:
    """A plant's ODE (module doc). `rhs(x, u, *p, xp=module)`: dx/dt with the parameters in
    the order of `parameters`; `t_step`: one plant step in the rhs's time unit."""

    rhs: Callable[..., Any]
    t_step: float
    parameters: tuple[UncertainParameter, ...] = ()
    published: PublishedMpc | None = None
    source: str = ""

    @property
    def nominal(self) -> tuple[float, ...]:
        """The nominal parameter values, in order."""
        return tuple(p.nominal for p in self.parameters)

    @property
    def n_scenarios(self) -> int:
        """Scenarios of the full tree's one branching (the product of the value counts)."""
        return int(np.prod([len(p.values) for p in self.parameters], dtype=np.int64))


def check_ode(ode: Any, system: Any) -> OdeModel:
    """`ode` if it is an `OdeModel` that fits `system` (its rhs gives n_x numbers at the
    system's box middle and safe input, every name of its published setup is a state or
    input of the system, every objective state is tracked); ValueError (one line) naming the
    first misfit otherwise."""
    if not isinstance(ode, OdeModel):
        raise ValueError(f"ode() must return a gemsmpc.plant.ode.OdeModel, got "
                         f"{type(ode).__name__}")
    if not (np.isfinite(ode.t_step) and ode.t_step > 0):
        raise ValueError(f"ode(): t_step must be a positive number, got {ode.t_step!r}")
    x = 0.5 * (system.x_low + system.x_high)
    dx = np.asarray(ode.rhs(x, system.safe_input, *ode.nominal), dtype=np.float64).ravel()
    if dx.shape != (system.dims.n_x,):
        raise ValueError(f"ode(): rhs returns {dx.size} values, system {system.name!r} has "
                         f"n_x = {system.dims.n_x}")
    pub = ode.published
    if pub is None:
        return ode
    states, inputs = set(system.state_names), set(system.input_names)
    tracked = set(system.reference.tracked)
    for key, names, allowed in (("lterm", pub.lterm, tracked), ("mterm", pub.mterm, tracked),
                                ("rterm", pub.rterm, inputs),
                                ("soft", [s.state for s in pub.soft], states),
                                ("scaling", pub.scaling, states | inputs)):
        bad = sorted(set(names) - allowed)
        if bad:
            what = {"lterm": "tracked states", "mterm": "tracked states", "rterm": "inputs",
                    "soft": "states"}.get(key, "states or inputs")
            raise ValueError(f"ode(): the published setup's {key} names {', '.join(bad)}, "
                             f"not among the {what} of system {system.name!r} "
                             f"({', '.join(sorted(allowed))})")
    return ode
