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
