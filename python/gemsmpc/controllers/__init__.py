"""The four controllers of the study on one OCP interface (see docs in each module).

`make_controller(name, models, config)` with name in `CONTROLLERS` = ("nmpc", "gaussian",
"pc", "gem"); every controller has `solve(x, reference) -> Solution` and `reset()`.
"""

from __future__ import annotations

from typing import Any

from gemsmpc.controllers.base import Controller, Plan, Solution
from gemsmpc.controllers.config import ControllerConfig, IpoptConfig, PceStepConfig
from gemsmpc.controllers.mean import NMPC, GaussianSMPC
from gemsmpc.controllers.sample import GEMSMPC, PCSMPC

CONTROLLERS: tuple[str, ...] = ("nmpc", "gaussian", "pc", "gem")
_CLASSES: dict[str, type[Controller]] = {
    "nmpc": NMPC,
    "gaussian": GaussianSMPC,
    "pc": PCSMPC,
    "gem": GEMSMPC,
}


def make_controller(name: str, models: Any, config: ControllerConfig | None = None) -> Controller:
    """The controller `name` ∈ CONTROLLERS on `models` (a `gemsmpc.models.Models`)."""
    try:
        cls = _CLASSES[name]
    except KeyError:
        raise ValueError(
            f"controller: unknown {name!r}; choose from {', '.join(CONTROLLERS)}"
        ) from None
    return cls(models, config)


__all__ = [
    "CONTROLLERS",
    "GEMSMPC",
    "NMPC",
    "PCSMPC",
    "Controller",
    "ControllerConfig",
    "GaussianSMPC",
    "IpoptConfig",
    "PceStepConfig",
    "Plan",
    "Solution",
    "make_controller",
]
