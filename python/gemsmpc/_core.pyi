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

class Mlp:
    """Batched MLP y = m(x) with analytic Jacobians and contracted Hessians.

    ``weights[l]`` is (out, in) as torch's ``nn.Linear.weight``, ``biases[l]`` is (out,),
    ``activations[l]`` in {"identity", "relu", "tanh", "softplus", "silu"} is applied after
    layer l. Inputs must be float64 C-contiguous arrays (zero-copy views; anything else is a
    ValueError naming the argument); the GIL is released during compute. Picklable.
    """

    def __init__(self, weights: list[F64], biases: list[F64], activations: list[str]) -> None: ...
    @property
    def n_in(self) -> int: ...
    @property
    def n_out(self) -> int: ...
    @property
    def dims(self) -> list[int]:
        """Layer widths [n_in, h_1, ..., n_out]."""
    @property
    def activations(self) -> list[str]: ...
    def weights(self) -> list[F64]:
        """Copies of the weights, each (out, in)."""
    def biases(self) -> list[F64]:
        """Copies of the biases, each (out,)."""
    def forward(self, x: F64) -> F64:
        """Outputs (n, n_out) for inputs x (n, n_in)."""
    def jacobian(self, x: F64) -> F64:
        """Jacobians (n, n_out, n_in): jac[j, o, i] = dy_o/dx_i at x[j]."""
    def hessian_contracted(self, x: F64, lam: F64) -> F64:
        """Contracted Hessians (n, n_in, n_in): sum_o lam[j, o] d2y_o/dx2 at x[j].

        ``lam`` is (n, n_out).
        """
    def forward_jacobian_hessian(self, x: F64, lam: F64) -> tuple[F64, F64, F64]:
        """(forward, jacobian, hessian_contracted) in one pass."""

# --- pce ----------------------------------------------------------------------------------

# --- ocp ----------------------------------------------------------------------------------
