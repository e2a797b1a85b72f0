"""The virtual engine as a `gemsmpc.Plant` (the plant of the shipped system
``virtual-engine``, ``systems/virtual-engine.toml``).

It has no `failed`: the misfire flag is the system file's failure rule (IMEP below 0.5 bar),
the same comparison as the engine's own flag.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from gemsmpc.plant.engine import VirtualEngine

F64 = npt.NDArray[np.float64]

__all__ = ["VirtualEnginePlant"]


class VirtualEnginePlant:
    """`gemsmpc.plant.engine.VirtualEngine` seen through `gemsmpc.Plant`: x (3,), u (3,),
    w (2,) standard normal; units of `VirtualEngine`."""

    def __init__(self) -> None:
        self._engine = VirtualEngine()

    def step(self, x: F64, u: F64, w: F64) -> F64:
        """x_{k+1} (3,) = f(x, u) + r(x, w) (DPmax recomputed)."""
        x_next, _misfire = self._engine.step(x, u, w)
        return np.asarray(x_next, dtype=np.float64).reshape(3)

    def mean(self, x: F64, u: F64) -> F64:
        """Conditional mean E[x_{k+1} | x, u] = f(x, u): (3,) for x (3,), u (3,); leading
        dimensions broadcast ((m, 3) for rows (m, 3))."""
        return np.asarray(self._engine.f(x, u), dtype=np.float64)

    def residual(self, x: F64, w: F64) -> F64:
        """The residual r(x, w) on the residual states (CA50, IMEP), (..., 2), for
        x (..., 3) and w (..., 2) (the data figures' reference clouds)."""
        return np.asarray(self._engine.residual(x, w), dtype=np.float64)

    def stress(self, x: F64) -> F64:
        """The engine's stress b(x) in [0, 1], (...) for x (..., 3) (colours the data
        figures' residuals)."""
        return np.asarray(self._engine.stress(x), dtype=np.float64)

    def residual_law(self) -> VirtualEngine:
        """The engine's true residual law (its `residual(x, w)` and `f(x, u)`): what the
        truth ceiling and the evaluation against the truth need
        (`gemsmpc.models.truth.truth_law`)."""
        return self._engine

    def steady_state(self, u: F64) -> F64:
        """Steady state (3,) of f under the constant input u (3,)."""
        return np.asarray(self._engine.steady_state(u), dtype=np.float64).reshape(3)

    def __repr__(self) -> str:
        return f"VirtualEnginePlant(version={VirtualEngine.VERSION!r})"
