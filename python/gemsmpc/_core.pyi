"""Type stubs of the Rust extension `gemsmpc._core` (hand-written).

All arrays are float64 numpy arrays, C-contiguous; shapes are given per function.
Shape, range and NaN errors raise ValueError; numerical failures ArithmeticError.
"""

from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

__version__: str

def simd_level() -> str:
    """The build of the core's run-time dispatched kernels (the MLP, the MMD loops) in this
    process: "avx512", "avx2" or "portable" — the CPU's best, capped by the environment
    variable GEMSMPC_SIMD (native | avx512 | avx2 | portable; any other value makes the
    import fail with a ValueError naming it)."""

F64 = npt.NDArray[np.float64]

# --- engine -------------------------------------------------------------------------------

ENGINE_VERSION: str
ENGINE_INPUT_LOW: list[float]
ENGINE_INPUT_HIGH: list[float]
ENGINE_STATE_LOW: list[float]
ENGINE_STATE_HIGH: list[float]
ENGINE_SAFE_INPUT: list[float]
ENGINE_MISFIRE_IMEP: float
ENGINE_CA50_SET_POINT: float
ENGINE_IMEP_REFERENCES: list[float]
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

I64 = npt.NDArray[np.int64]
Layout = list[tuple[str, int, int]]

PAPER_EPS: float
"""The paper's chance-constraint level eps of the state and input constraints (0.95)."""

MMD_KERNELS: tuple[str, ...]
"""The names of the MMD kernels of SampleOcp: ("gaussian", "energy", "laplacian")."""

DEFAULT_KERNEL_SMOOTHING: float
"""Default smoothing ε = δ/h of the energy and Laplacian MMD kernels (0.2)."""

def mc_mmd2_to_point(xs: F64, x_ref: F64, kernel: str, bandwidth: float, smoothing: float,
                     shifts: int) -> float:
    """Unbiased Monte Carlo MMD² of i.i.d. draws ``xs`` (n, d) (C-contiguous) to ``x_ref``
    (d,): φ(0) + (1/S) Σ_s mean_j φ(‖x_j − x_{(j−s) mod n}‖²) − 2 mean_j φ(‖x_j − x_ref‖²)
    over S = ``shifts`` cyclic shifts (1 ≤ S < n), the OCP's kernel ``kernel`` of bandwidth
    ``bandwidth`` and smoothing ``smoothing``. ValueError naming a bad shape, shift count,
    parameter or non-finite value."""

def cantelli_kappa(eps: float) -> float:
    """Cantelli factor sqrt((1 - eps) / eps) for a chance level eps in (0, 1]; ValueError
    otherwise. ``cantelli_kappa(PAPER_EPS)`` is the default of both factors of SampleOcp."""

class _CasadiExternal:
    """The methods both NLPs have for the CasADi external functions of this module
    (gemsmpc_nlp_fg, gemsmpc_nlp_grad_f, gemsmpc_nlp_jac_g, gemsmpc_nlp_hess_l; parameter
    p = the NLP's handle): the native crossing of gemsmpc.nlp.ipopt.RustNlpSolver. (A stub
    base only: at run time each class has its own methods.)"""

    def casadi_begin(self) -> int:
        """This NLP's handle, its patterns made the ones casadi.external reads until
        casadi_end()."""
    def casadi_end(self) -> None: ...
    def casadi_reset(self) -> None:
        """Zero the functions' counters and last error; drop their cached point."""
    def casadi_stats(self) -> dict[str, Any]:
        """{"calls": {method: n}, "ns": {method: ns}, "last_error": str | None} since
        casadi_reset (methods eval_f_g, eval_grad_jac, eval_hess)."""

class SampleOcp(_CasadiExternal):
    """GEM-SMPC (kind "gem") / PC-SMPC (kind "pc") NLP with exact derivatives (normalised units).

    Dimensions: n_x = ``fhat.n_out``, n_u = ``fhat.n_in − n_x`` (f̂: [x, u] -> x); ``residual``:
    the sorted, unique state indices the decoder's residual acts on (default
    ``range(decoder.n_out)``), n_r = len(residual); the decoder maps [w (n_w), x_residual (n_r)]
    -> n_r with n_w = ``decoder.n_in − n_r`` >= 1. One sample of the next state is
    ``fhat(x, u) + E_res g(w, x_res)``. The engine: n_x = n_u = 3, residual (0, 1), n_w = 2.
    Decision vector ``v = [u_0 (n_u); for i = 1..N-1: xbar_i (n_x), L_i (n_x(n_x+1)/2, rows of
    the triangle: L00 L10 L11 L20 ...), K_i (n_u n_x, row-major), u_i (n_u); s (n_x + n_u)]``,
    ``n_vars = n_u + nb (N-1) + n_x + n_u`` with ``nb = n_x + n_x(n_x+1)/2 + n_u n_x + n_u``
    (21 for the engine); N = len(z) + 1.
    Constraints per step i = 1..N-1: mean (n_x, = 0), covariance (n_x(n_x+1)/2 lower-triangle
    entries of X̃ᵀX̃ − LLᵀ, = 0; equality mode only), x_hi (n_x), x_lo (n_x), u_hi (n_u), u_lo
    (n_u) (<= bound).
    Sample sets: ``z0 (n0, n_w)``, ``a0 (P0, n0)``; per step ``z[i-1] (n, n_x + n_w)`` with
    columns (xi, w), ``a[i-1] (P, n)``. Boxes x_lo, x_hi (n_x,), u_lo, u_hi (n_u,), may be ±inf.
    ``q, q_t`` (n_x, n_x), ``r`` (n_u, n_u) symmetric (defaults for n_x = n_u = 3 the paper's
    diag(10, 10, 0.1), diag(0.2, 1, 0.5), diag(10, 10, 0.1), identities otherwise); q, q_t only
    for "pc". A shape that does not fit is a ValueError naming the dimension (``x0: expected
    shape (2,) = (n_x,), got (3,)``).
    ``pair_term``: the MMD's pair term, "paper" (each sample's pair term the uniform average
    over the others) or "product" (``Σ_j Σ_z a_j a_z k(x_j, x_z)``, the rule of the weights
    a = A[0, :] on the product measure). ``kernel``: the MMD kernel on the normalised states,
    radial in ``s = ‖x − y‖²``: "gaussian" (the paper's, ``exp(−s/(2h²))``, h = ``bandwidth``
    its length scale), "energy" (``(δ − sqrt(s + δ²))/h``, the smoothed energy-distance
    kernel: the MMD² is the energy distance over h) or "laplacian"
    (``exp(−(sqrt(s + δ²) − δ)/h)``), with ``δ = kernel_smoothing · h`` (unused by the
    Gaussian; > 0, default 0.2; docs/method.md, "The MMD kernel"). An unknown name is a
    ValueError. ``saturation``: None (the paper: unsaturated sample
    inputs) or the half-widths δ (n_u,) of the C² saturation of the sample inputs of steps >= 1
    to the input box (finite box, ``0 < 2 δ_r <= u_hi_r − u_lo_r``); the input terms of the
    objective then go through the saturated samples (GEM: ``(Σ_j a_j s_j − u_trim)ᵀR(·)``, PC:
    ``Σ_j a_j (s_j − u_trim)ᵀR(·)``). ``jitter``: ε >= 0 added to the diagonal of the matched
    covariance (``X̃ᵀX̃ + εI − LLᵀ``).
    Sparse values follow ``jac_sparsity()`` / ``hess_sparsity()`` (compressed-column order;
    Hessian: lower triangle, row >= col). Evaluations cache the last v and release the GIL.
    """

    def __init__(
        self,
        kind: str,
        fhat: Mlp,
        decoder: Mlp,
        z0: F64,
        a0: F64,
        z: list[F64],
        a: list[F64],
        x_lo: F64,
        x_hi: F64,
        u_lo: F64,
        u_hi: F64,
        *,
        kappa_x: float = ...,  # cantelli_kappa(PAPER_EPS)
        kappa_u: float = ...,  # cantelli_kappa(PAPER_EPS)
        rho: float = 1e3,
        bandwidth: float = 2.5,
        kernel: str = "gaussian",
        kernel_smoothing: float = 0.2,
        sigma_smoothing: float = 1e-6,
        covariance: str = "equality",
        frobenius_weight: float = 1e2,
        q: F64 | None = None,
        r: F64 | None = None,
        q_t: F64 | None = None,
        pair_term: str = "paper",
        saturation: F64 | None = None,
        jitter: float = 0.0,
        residual: Sequence[int] | None = None,
    ) -> None: ...
    @property
    def horizon(self) -> int: ...
    @property
    def dims(self) -> dict[str, Any]:
        """{"nx": n_x, "nu": n_u, "residual": tuple of state indices, "n_r": n_r, "n_w": n_w}."""
    @property
    def kind(self) -> str: ...
    @property
    def covariance(self) -> str: ...
    @property
    def pair_term(self) -> str: ...
    @property
    def kernel(self) -> str: ...
    @property
    def bandwidth(self) -> float: ...
    @property
    def kernel_smoothing(self) -> float: ...
    @property
    def saturation(self) -> F64 | None: ...
    @property
    def jitter(self) -> float: ...
    @property
    def threads(self) -> int:
        """Threads of every evaluation's passes (1: the calling thread)."""
    def set_threads(self, n: int) -> None:
        """Run the passes on ``n`` threads (1 <= n <= horizon; ValueError otherwise): the
        calling thread and n - 1 helpers take stages from a shared counter. The results are
        bitwise the same for every n (``gemsmpc.nlp.threads``)."""
    def n_vars(self) -> int: ...
    def n_cons(self) -> int: ...
    def bounds(self) -> tuple[F64, F64, F64, F64]:
        """(lbx, ubx, lbg, ubg); infinite bounds are ±inf."""
    def jac_sparsity(self) -> tuple[I64, I64]:
        """(rows, cols) of the Jacobian nonzeros, compressed-column order, exact pattern."""
    def hess_sparsity(self) -> tuple[I64, I64]:
        """(rows, cols) of the lower-triangle Hessian nonzeros, compressed-column order."""
    def layout(self) -> dict[str, slice]:
        """Named slices of v ("u_0", "xbar_1", "L_1", "K_1", "u_1", ..., "s")."""
    def var_layout(self) -> Layout:
        """[(name, start, length)] of v."""
    def con_layout(self) -> Layout:
        """[(name, start, length)] of g ("mean_1", "cov_1", "x_hi_1", ...)."""
    def set_parameters(self, x0: F64, x_ref: F64, u_trim: F64) -> None:
        """Measured state (n_x,), reference (n_x,) and trim input (n_u,); invalidates the cache."""
    def parameters(self) -> tuple[F64, F64, F64]: ...
    def eval_f_g(self, v: F64) -> tuple[float, F64]:
        """(f, g (n_cons,))."""
    def eval_grad_jac(self, v: F64) -> tuple[F64, F64]:
        """(grad (n_vars,), jacobian values (nnz,))."""
    def eval_hess(self, v: F64, sigma: float, lam: F64) -> F64:
        """Lower-triangle values of sigma ∇²f + Σ lam_k ∇²g_k; lam (n_cons,)."""
    def eval_all(self, v: F64, sigma: float, lam: F64) -> tuple[float, F64, F64, F64, F64]:
        """(f, g, grad, jacobian values, hessian values) in one pass."""
    def terminal_moments(self, v: F64) -> tuple[F64, F64]:
        """PCE mean (n_x,) and covariance (n_x, n_x) of the state at step N."""
    def samples(self, v: F64) -> list[F64]:
        """Propagated samples of x_1..x_N, each (n_s, n_x)."""
    def stage_samples(self, v: F64, stage: int) -> F64:
        """``samples(v)[stage]`` (n_s, n_x), propagating that stage alone (ValueError if
        stage >= horizon)."""
    def sample_inputs(self, v: F64) -> list[F64]:
        """The inputs the samples of steps 1..N-1 are propagated with, each (n_s, n_u):
        ``K_i xi_j + u_i``, saturated if ``saturation`` is set."""

class MeanOcp(_CasadiExternal):
    """Mean-only NLP of NMPC and Gaussian SMPC (normalised units), multiple shooting.

    Dimensions: n_x = ``fhat.n_out``, n_u = ``fhat.n_in − n_x``; ``residual``: the sorted,
    unique state indices of the residual mean (default ``range(len(residual_a))``, else the size
    of ``residual_b``, else all states; the engine passes (2,) and (2, 2): states 0, 1).
    ``v = [u_0 (n_u); for i = 1..N-1: x_i (n_x), u_i (n_u); x_N (n_x); s (n_x + n_u)]``,
    ``n_vars = n_u + (n_x + n_u)(N-1) + n_x + n_x + n_u`` (6N + 6 for the engine).
    Constraints: dyn_0 (n_x), then per step i = 1..N-1: dyn_i (n_x)
    ``x_{i+1} − F(x_i, u_i) = 0``, x_hi, x_lo (n_x each), u_hi, u_lo (n_u each)
    ``±x_{i,r} + backoff − s_r <= ±bound``; ``F(x, u) = fhat(x, u) + E_res (a + B x_res)``
    with a (n_r,) = ``residual_a``, B (n_r, n_r) = ``residual_b`` (zeros by default).
    ``n_cons = n_x + (3 n_x + 2 n_u)(N-1)`` (3 + 15 (N-1) for the engine). Boxes, weights and
    parameters as for SampleOcp; shape errors are ValueErrors naming the dimension.
    """

    def __init__(
        self,
        fhat: Mlp,
        horizon: int,
        x_lo: F64,
        x_hi: F64,
        u_lo: F64,
        u_hi: F64,
        *,
        rho: float = 1e3,
        q: F64 | None = None,
        r: F64 | None = None,
        q_t: F64 | None = None,
        residual_a: F64 | None = None,
        residual_b: F64 | None = None,
        residual: Sequence[int] | None = None,
    ) -> None: ...
    @property
    def horizon(self) -> int: ...
    @property
    def dims(self) -> dict[str, Any]:
        """{"nx": n_x, "nu": n_u, "residual": tuple of state indices, "n_r": n_r, "n_w": None}."""
    def n_vars(self) -> int: ...
    def n_cons(self) -> int: ...
    def bounds(self) -> tuple[F64, F64, F64, F64]: ...
    def jac_sparsity(self) -> tuple[I64, I64]: ...
    def hess_sparsity(self) -> tuple[I64, I64]: ...
    def layout(self) -> dict[str, slice]:
        """Named slices of v ("u_0", "x_1", "u_1", ..., "x_N", "s")."""
    def var_layout(self) -> Layout: ...
    def con_layout(self) -> Layout: ...
    def set_parameters(self, x0: F64, x_ref: F64, u_trim: F64, backoffs: F64 | None = None) -> None:
        """x0, x_ref (n_x,), u_trim (n_u,); backoffs (N-1, 2 n_x + 2 n_u) (or flat), per step
        [x_hi (n_x), x_lo (n_x), u_hi (n_u), u_lo (n_u)], default zeros."""
    def eval_f_g(self, v: F64) -> tuple[float, F64]: ...
    def eval_grad_jac(self, v: F64) -> tuple[F64, F64]: ...
    def eval_hess(self, v: F64, sigma: float, lam: F64) -> F64: ...
    def eval_all(self, v: F64, sigma: float, lam: F64) -> tuple[float, F64, F64, F64, F64]: ...
