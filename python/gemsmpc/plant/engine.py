"""The virtual HCCI engine: the plant and the data source (``docs/virtual-engine.md``).

One cycle maps x_k to x_{k+1} = f(x_k, u_k) + r(x_k, w_k), w_k ~ N(0, I_2), with state
x = (CA50 [°CA], IMEP [bar], DPmax [bar/°CA]) and input u = (NVO [°CA], gasoline
injection [ms], ethanol injection [ms]). The equations run in the Rust core
(``gemsmpc._core.engine_*``); this module validates, broadcasts and reshapes.

Input rules (the same in every method):

- ``u`` is clipped componentwise to the input box [INPUT_LOW, INPUT_HIGH] before use, as
  the bench cannot apply anything else: an outside-box ``u`` gives exactly the result of
  ``clip_inputs(u)``.
- The state is used as given (no clip to the constraint box); f ignores DPmax x[2]. Two
  guards keep the output finite for every finite input and never act on a physical
  state: CA50 and IMEP are clamped to ±1e300, and T_tdc is floored at 1 K in 8000/T_tdc
  (where the spec's clip of the ignition integral at ln 0.9995 acts anyway). DPmax uses
  max(IMEP, 1e-3) as the spec says.
- The noise ``w`` is clipped to ±50 (no float64 Gaussian draw gets there).
- Leading (batch) dimensions of ``x``, ``u``, ``w`` broadcast with numpy rules; lists are
  accepted; NaN/inf, a wrong last dimension or non-broadcastable shapes raise ValueError
  naming the argument.

A cycle whose realised IMEP is below 0.5 bar is a misfire (flagged by :meth:`step`; the
state is kept as computed). Misfires happen at low NVO with much ethanol: u = (172, 0.5,
0.4) misfires at once from the nominal steady state (CA50' ≈ 81 °CA, IMEP' ≈ 0) and its
attracting steady state is a misfire (76.8 °CA, 0 bar).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from gemsmpc import _core

F64 = npt.NDArray[np.float64]

__all__ = ["VirtualEngine"]


def _const(values: Sequence[float]) -> F64:
    a = np.array(values, dtype=np.float64)
    a.flags.writeable = False
    return a


def _array(name: str, a: Any, widths: tuple[int, ...]) -> F64:
    """`a` as a float64 array whose last dimension is one of `widths`, all finite."""
    try:
        arr = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: cannot convert to a float64 array ({e})") from None
    if arr.ndim == 0 or arr.shape[-1] not in widths:
        want = " or ".join(f"(..., {w})" for w in widths)
        raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or infinity")
    return arr


def _broadcast(named: dict[str, F64]) -> tuple[tuple[int, ...], list[F64]]:
    """Broadcast the leading dimensions; return them and each array as a C-contiguous
    (n, width) block."""
    leads = {k: a.shape[:-1] for k, a in named.items()}
    try:
        lead = np.broadcast_shapes(*leads.values())
    except ValueError:
        desc = ", ".join(f"{k} {s}" for k, s in leads.items())
        raise ValueError(
            f"{', '.join(named)}: leading dimensions do not broadcast ({desc})"
        ) from None
    flat = [
        np.ascontiguousarray(np.broadcast_to(a, lead + a.shape[-1:])).reshape(-1, a.shape[-1])
        for a in named.values()
    ]
    return lead, flat


class VirtualEngine:
    """The virtual HCCI engine (stateless; all methods are pure functions of their inputs).

    Shapes: states ``x`` are (..., 3), inputs ``u`` (..., 3), noise ``w`` (..., 2); leading
    dimensions broadcast. Units: CA50 °CA, IMEP bar, DPmax bar/°CA, NVO °CA, injection ms.
    """

    VERSION: str = _core.ENGINE_VERSION
    INPUT_LOW: F64 = _const(_core.ENGINE_INPUT_LOW)
    INPUT_HIGH: F64 = _const(_core.ENGINE_INPUT_HIGH)
    STATE_LOW: F64 = _const(_core.ENGINE_STATE_LOW)
    STATE_HIGH: F64 = _const(_core.ENGINE_STATE_HIGH)
    SAFE_INPUT: F64 = _const(_core.ENGINE_SAFE_INPUT)
    #: Where the truth ceiling (`gemsmpc.models.truth`) draws its uniform conditioning states
    #: (CA50 °CA, IMEP bar): the closed-loop operating region and its boundary, with a margin.
    TRUTH_STATE_BOX: tuple[tuple[float, float], ...] = ((1.0, 13.0), (2.0, 4.2))
    MISFIRE_IMEP: float = _core.ENGINE_MISFIRE_IMEP
    # The bench's operating protocol (from the Rust core's engine constants; the study and
    # the controllers read them here): CA50 set point [°CA], the IMEP reference steps [bar],
    # each held for REFERENCE_SEGMENT cycles.
    CA50_SET_POINT: float = _core.ENGINE_CA50_SET_POINT
    IMEP_REFERENCES: tuple[float, ...] = tuple(_core.ENGINE_IMEP_REFERENCES)
    REFERENCE_SEGMENT: int = 30
    STATE_NAMES: tuple[str, str, str] = ("ca50", "imep", "dpmax")
    INPUT_NAMES: tuple[str, str, str] = ("nvo", "fuel", "eth")

    def f(self, x: npt.ArrayLike, u: npt.ArrayLike) -> F64:
        """Deterministic part f(x, u) (the conditional mean of the next state), (..., 3)."""
        xa = _array("x", x, (3,))
        ua = _array("u", u, (3,))
        lead, (xf, uf) = _broadcast({"x": xa, "u": ua})
        return _core.engine_f(xf, uf).reshape(lead + (3,))

    def residual(self, x: npt.ArrayLike, w: npt.ArrayLike) -> F64:
        """Residual r(x, w) on (CA50, IMEP), (..., 2). `x` is (..., 2) or (..., 3); only
        CA50 and IMEP are used. E[r | x] = 0 for w ~ N(0, I_2)."""
        xa = _array("x", x, (2, 3))[..., :2]
        wa = _array("w", w, (2,))
        lead, (xf, wf) = _broadcast({"x": xa, "w": wa})
        return _core.engine_residual(xf, wf).reshape(lead + (2,))

    def stress(self, x: npt.ArrayLike) -> F64:
        """Stress b(CA50, IMEP) in [0, 1], shape (...); `x` is (..., 2) or (..., 3)."""
        xa = _array("x", x, (2, 3))[..., :2]
        lead, (xf,) = _broadcast({"x": xa})
        return _core.engine_stress(xf).reshape(lead)

    def step(
        self, x: npt.ArrayLike, u: npt.ArrayLike, w: npt.ArrayLike
    ) -> tuple[F64, npt.NDArray[np.bool_]]:
        """One plant cycle: (x_next (..., 3), misfire (...) bool).

        (CA50', IMEP') = f(x, u)[:2] + r(x, w), DPmax' recomputed from them; misfire if
        IMEP' < 0.5 bar.
        """
        xa = _array("x", x, (3,))
        ua = _array("u", u, (3,))
        wa = _array("w", w, (2,))
        lead, (xf, uf, wf) = _broadcast({"x": xa, "u": ua, "w": wa})
        xn, mf = _core.engine_step(xf, uf, wf)
        return xn.reshape(lead + (3,)), mf.reshape(lead)

    def steady_state(self, u: npt.ArrayLike, *, require_stable: bool = True) -> F64:
        """Steady state x* = f(x*, u) for one input u (3,), shape (3,).

        Damped iteration x <- (x + f(x, u))/2 from (7, 3, 2.4). Raises ArithmeticError if
        it does not converge or (with `require_stable`) the fixed point does not attract.
        """
        ua = _array("u", u, (3,))
        if ua.shape != (3,):
            raise ValueError(f"u: expected shape (3,), got {ua.shape}")
        return _core.engine_steady_state(np.ascontiguousarray(ua), require_stable)

    def clip_inputs(self, u: npt.ArrayLike) -> F64:
        """`u` (..., 3) clipped componentwise to the input box (what the engine applies)."""
        ua = _array("u", u, (3,))
        return np.clip(ua, self.INPUT_LOW, self.INPUT_HIGH)

    def centring(self, b: npt.ArrayLike) -> F64:
        """Centring constants (m_S, s_S, m_h, m_v, m_w) at stress values `b` (...), (..., 5)."""
        try:
            ba = np.asarray(b, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ValueError(f"b: cannot convert to a float64 array ({e})") from None
        if not np.all(np.isfinite(ba)):
            raise ValueError("b: contains NaN or infinity")
        out = _core.engine_centring(np.ascontiguousarray(ba).reshape(-1))
        return out.reshape(ba.shape + (5,))

    def __repr__(self) -> str:
        return f"VirtualEngine(version={self.VERSION!r})"
