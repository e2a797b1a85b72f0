"""Type stubs of the Rust extension `gemsmpc._core` (hand-written).

All arrays are float64 numpy arrays, C-contiguous; shapes are given per function.
Shape, range and NaN errors raise ValueError; numerical failures ArithmeticError.
"""

import numpy as np
import numpy.typing as npt

__version__: str

F64 = npt.NDArray[np.float64]

# --- engine -------------------------------------------------------------------------------

# --- mlp ----------------------------------------------------------------------------------

# --- pce ----------------------------------------------------------------------------------

I64 = npt.NDArray[np.int64]

def pce_multi_indices(dim: int, degree: int) -> I64:
    """All alpha with |alpha| <= degree, (P, dim) int64; graded, then descending lex."""

def pce_basis(z: F64, indices: I64) -> F64:
    """Orthonormal Hermite basis: z (n, dim), indices (P, dim) int64 -> (n, P)."""

def pce_projection_matrix(
    z: F64, indices: I64, lam: float, degree_weights: F64, method: str = "auto"
) -> F64:
    """Ridge projection A (P, n); degree_weights (max|alpha| + 1,); method auto/direct/woodbury."""

# --- ocp ----------------------------------------------------------------------------------
