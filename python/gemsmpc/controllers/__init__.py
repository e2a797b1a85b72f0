"""The controllers: the paper's four on one OCP interface, and the labelled baselines.

The controller table (`gemsmpc.controllers.table`) lists them all; build one by name with
`build_controller(name, plant, models, config)` or, for an OCP controller,
`make_controller(name, models, config)`. Every controller has `solve(x, reference)` and
`reset()` (`gemsmpc.controllers.base.Controller`).
"""

from __future__ import annotations

from gemsmpc.controllers.base import Controller, Decision, OcpController, Plan, Solution
from gemsmpc.controllers.config import ControllerConfig, IpoptConfig, PceStepConfig
from gemsmpc.controllers.mean import NMPC, GaussianSMPC
from gemsmpc.controllers.multistage import MultistageConfig, MultistageController
from gemsmpc.controllers.sample import GEMSMPC, PCSMPC
from gemsmpc.controllers.table import (
    BENCH,
    NAMES,
    OCP,
    PAPER,
    TABLE,
    ControllerEntry,
    build_controller,
    make_controller,
)

__all__ = [
    "GEMSMPC",
    "MultistageController",
    "BENCH",
    "NAMES",
    "NMPC",
    "OCP",
    "PAPER",
    "PCSMPC",
    "TABLE",
    "Controller",
    "ControllerConfig",
    "ControllerEntry",
    "Decision",
    "GaussianSMPC",
    "IpoptConfig",
    "MultistageConfig",
    "OcpController",
    "PceStepConfig",
    "Plan",
    "Solution",
    "build_controller",
    "make_controller",
]
