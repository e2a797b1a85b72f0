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

# --- ocp ----------------------------------------------------------------------------------
