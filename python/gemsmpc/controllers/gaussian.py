"""Linear-Gaussian covariance propagation of Gaussian SMPC (normalised units).

The residual model is y ≈ a + B x₀₁ + C w on (CA50, IMEP), w ~ N(0, I). Linearising f̂ along
a plan (x_i, u_i) with open-loop inputs (the MeanOcp plan has no feedback term),

    x_{i+1} ≈ F(x_i, u_i) + E C w_i,   Ã_i = ∂f̂/∂x(x_i, u_i) + E B S,
    Σ_0 = 0 (x_0 is measured),         Σ_{i+1} = Ã_i Σ_i Ã_iᵀ + E C Cᵀ Eᵀ,

with E (3×2) embedding (CA50, IMEP) into the state and S = [I₂ 0]. The state backoffs of the
Cantelli chance constraints are κ_x σ_{i,r}, σ_{i,r} = sqrt(Σ_{i,rr}) (a box row's standard
deviation); the inputs are deterministic, so their backoffs are zero.
"""

from __future__ import annotations

import numpy as np

E = np.vstack([np.eye(2), np.zeros((1, 2))])


def propagate_covariance(jac_x: np.ndarray, B: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Σ_0..Σ_N (N+1, 3, 3) from the state Jacobians ∂f̂/∂x along the plan, jac_x (N, 3, 3).

    B (2, 2) is the residual's linear term on x₀₁, C (2, n_w) its noise gain.
    """
    jac_x = np.asarray(jac_x, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    C = np.asarray(C, dtype=np.float64)
    if jac_x.ndim != 3 or jac_x.shape[1:] != (3, 3):
        raise ValueError(f"jac_x: expected (N, 3, 3), got {jac_x.shape}")
    if B.shape != (2, 2) or C.ndim != 2 or C.shape[0] != 2:
        raise ValueError(f"B, C: expected (2, 2) and (2, n_w), got {B.shape}, {C.shape}")
    n = jac_x.shape[0]
    W = E @ C @ C.T @ E.T
    EBS = np.zeros((3, 3))
    EBS[:2, :2] = B
    sig = np.zeros((n + 1, 3, 3))
    for i in range(n):
        a = jac_x[i] + EBS
        s = a @ sig[i] @ a.T + W
        sig[i + 1] = 0.5 * (s + s.T)
    return sig


def state_backoffs(sigma: np.ndarray, kappa: float) -> np.ndarray:
    """κ sqrt(diag Σ_i) for every step: (N+1, 3)."""
    d = np.diagonal(np.asarray(sigma), axis1=1, axis2=2)
    return kappa * np.sqrt(np.maximum(d, 0.0))
