"""Linear-Gaussian covariance propagation of Gaussian SMPC (normalised units).

The residual model is y ≈ a + B x_r + C w on the residual states r (n_r of them),
w ~ N(0, I_{n_w}). Linearising f̂ along a plan (x_i, u_i) with open-loop inputs
(the MeanOcp plan has no feedback term),

    x_{i+1} ≈ F(x_i, u_i) + E C w_i,   Ã_i = ∂f̂/∂x(x_i, u_i) + E B S,
    Σ_0 = 0 (x_0 is measured),         Σ_{i+1} = Ã_i Σ_i Ã_iᵀ + E C Cᵀ Eᵀ,

with E (n_x × n_r) embedding the residual states into the state and S = Eᵀ. The state
backoffs of the Cantelli chance constraints are κ_x σ_{i,r}, σ_{i,r} = sqrt(Σ_{i,rr}) (a box
row's standard deviation); the inputs are deterministic, so their backoffs are zero.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: The engine's embedding (residual on states 0, 1 of 3); `embedding(3, (0, 1))`.
E = np.vstack([np.eye(2), np.zeros((1, 2))])


def embedding(n_x: int, residual: Sequence[int]) -> np.ndarray:
    """E (n_x, n_r): column j is the unit vector of state residual[j]."""
    e = np.zeros((n_x, len(residual)))
    for j, k in enumerate(residual):
        e[k, j] = 1.0
    return e


def propagate_covariance(
    jac_x: np.ndarray, B: np.ndarray, C: np.ndarray, residual: Sequence[int] = (0, 1)
) -> np.ndarray:
    """Σ_0..Σ_N (N+1, n_x, n_x) from the state Jacobians ∂f̂/∂x along the plan, jac_x
    (N, n_x, n_x).

    B (n_r, n_r) is the residual's linear term on x_r, C (n_r, n_w) its noise gain, `residual`
    the residual's state indices r (default: states 0, 1, the engine's).
    """
    jac_x = np.asarray(jac_x, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    C = np.asarray(C, dtype=np.float64)
    res = [int(k) for k in residual]
    nr = len(res)
    if jac_x.ndim != 3 or jac_x.shape[1] != jac_x.shape[2]:
        raise ValueError(f"jac_x: expected (N, n_x, n_x), got {jac_x.shape}")
    nx = jac_x.shape[1]
    if B.shape != (nr, nr) or C.ndim != 2 or C.shape[0] != nr:
        raise ValueError(f"B, C: expected ({nr}, {nr}) and ({nr}, n_w) = (n_r, n_r), "
                         f"(n_r, n_w), got {B.shape}, {C.shape}")
    if any(not 0 <= k < nx for k in res):
        raise ValueError(f"residual: state indices {res} out of range for n_x = {nx}")
    e = E if (nx, res) == (3, [0, 1]) else embedding(nx, res)
    n = jac_x.shape[0]
    W = e @ C @ C.T @ e.T
    EBS = np.zeros((nx, nx))
    EBS[np.ix_(res, res)] = B
    sig = np.zeros((n + 1, nx, nx))
    for i in range(n):
        a = jac_x[i] + EBS
        s = a @ sig[i] @ a.T + W
        sig[i + 1] = 0.5 * (s + s.T)
    return sig


def state_backoffs(sigma: np.ndarray, kappa: float) -> np.ndarray:
    """κ sqrt(diag Σ_i) for every step: (N+1, n_x)."""
    d = np.diagonal(np.asarray(sigma), axis1=1, axis2=2)
    return kappa * np.sqrt(np.maximum(d, 0.0))
