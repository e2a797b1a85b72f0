"""Terminal cost Q_T: LQR gain from the discrete algebraic Riccati equation, then the discrete
Lyapunov equation Q_T = Q + KᵀRK + (A+BK)ᵀ Q_T (A+BK) (paper, Objective Function).

A (n_x, n_x) and B (n_x, n_u) are f̂ linearised at the mean operating point (state and input
means of the training data) in normalised coordinates; Q, R are the stage weights.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg


@dataclass(frozen=True)
class TerminalCost:
    """Q_T (n_x, n_x), the LQR gain K (n_u, n_x) with u = K x, and the Riccati solution P."""

    QT: np.ndarray
    K: np.ndarray
    P: np.ndarray
    A: np.ndarray
    B: np.ndarray

    def riccati_residual(self, Q: np.ndarray, R: np.ndarray) -> float:
        """Max-abs residual of AᵀPA − P − AᵀPB (R + BᵀPB)⁻¹ BᵀPA + Q."""
        A, B, P = self.A, self.B, self.P
        G = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        return float(np.abs(A.T @ P @ A - P - A.T @ P @ B @ G + Q).max())

    def lyapunov_residual(self, Q: np.ndarray, R: np.ndarray) -> float:
        """Max-abs residual of Q + KᵀRK + (A+BK)ᵀ Q_T (A+BK) − Q_T."""
        Acl = self.A + self.B @ self.K
        return float(np.abs(Q + self.K.T @ R @ self.K + Acl.T @ self.QT @ Acl - self.QT).max())


def terminal_cost(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> TerminalCost:
    """Q_T from the DARE gain and the closed-loop Lyapunov equation.

    # Errors
    ValueError on shape mismatch, or if (A, B) is not stabilisable (no stabilising DARE
    solution, or the closed loop A+BK has a spectral radius ≥ 1).
    """
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    n, m = B.shape
    if A.shape != (n, n) or Q.shape != (n, n) or R.shape != (m, m):
        raise ValueError(
            f"terminal_cost: shapes A {A.shape}, B {B.shape}, Q {Q.shape}, R {R.shape} mismatch"
        )
    try:
        P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ValueError(f"terminal_cost: the DARE has no stabilising solution ({exc})") from None
    K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    Acl = A + B @ K
    rho = float(np.max(np.abs(np.linalg.eigvals(Acl))))
    if not rho < 1.0:
        raise ValueError(f"terminal_cost: closed loop not stable (spectral radius {rho:.4g})")
    # solve_discrete_lyapunov(a, q) solves X = a X aᴴ + q; here a = Aclᵀ.
    QT = scipy.linalg.solve_discrete_lyapunov(Acl.T, Q + K.T @ R @ K)
    QT = 0.5 * (QT + QT.T)
    return TerminalCost(QT=QT, K=K, P=P, A=A, B=B)
