"""Type stubs of the Rust extension `gemsmpc._core` (hand-written).

All arrays are float64 numpy arrays, C-contiguous; shapes are given per function.
Shape, range and NaN errors raise ValueError; numerical failures ArithmeticError.
"""

import numpy as np
import numpy.typing as npt

__version__: str

F64 = npt.NDArray[np.float64]

# --- engine -------------------------------------------------------------------------------

ENGINE_VERSION: str
ENGINE_INPUT_LOW: list[float]
ENGINE_INPUT_HIGH: list[float]
ENGINE_STATE_LOW: list[float]
ENGINE_STATE_HIGH: list[float]
ENGINE_SAFE_INPUT: list[float]
ENGINE_MISFIRE_IMEP: float
ENGINE_W_CLIP: float

def engine_f(x: F64, u: F64) -> F64:
    """Deterministic part f(x, u): x (n, 3), u (n, 3) -> (n, 3); u clipped to the box."""

def engine_residual(x: F64, w: F64) -> F64:
    """Residual r(x, w): x (n, 2) = (CA50, IMEP), w (n, 2) -> (n, 2)."""

def engine_stress(x: F64) -> F64:
    """Stress b(CA50, IMEP): x (n, 2) -> (n,)."""

def engine_step(x: F64, u: F64, w: F64) -> tuple[F64, npt.NDArray[np.bool_]]:
    """Plant step: x (n, 3), u (n, 3), w (n, 2) -> (x_next (n, 3), misfire (n,) bool)."""

def engine_steady_state(u: F64, require_stable: bool = True) -> F64:
    """Steady state for u (3,) -> (3,); ArithmeticError if none is found (or not attracting)."""

def engine_centring(b: F64) -> F64:
    """Centring constants (m_S, s_S, m_h, m_v, m_w) at stress values b (n,) -> (n, 5)."""

# --- mlp ----------------------------------------------------------------------------------

# --- pce ----------------------------------------------------------------------------------

# --- ocp ----------------------------------------------------------------------------------
