"""GEM-SMPC: nonlinear stochastic MPC with a learned generative uncertainty model.

Polynomial-chaos uncertainty propagation and a maximum-mean-discrepancy objective, applied
to ignition-timing and load control of a (virtual) HCCI engine, or to any plant described
by a system file (`System`, `load_system`; the plant protocol `Plant`). Numerics run in the
Rust core `gemsmpc._core`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from gemsmpc._core import __version__

if TYPE_CHECKING:
    from gemsmpc.controllers.loop import Decision, load_controller
    from gemsmpc.errors import SystemFileError
    from gemsmpc.plant.interface import Plant
    from gemsmpc.system import System, load_system

__all__ = ["Decision", "Plant", "System", "SystemFileError", "__version__", "load_controller",
           "load_system"]

# Imported on first use: `import gemsmpc` stays cheap (the CLI's --version, the workers).
_LAZY = {
    "System": "gemsmpc.system",
    "load_system": "gemsmpc.system",
    "SystemFileError": "gemsmpc.errors",
    "Plant": "gemsmpc.plant.interface",
    "load_controller": "gemsmpc.controllers.loop",
    "Decision": "gemsmpc.controllers.loop",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'gemsmpc' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value
