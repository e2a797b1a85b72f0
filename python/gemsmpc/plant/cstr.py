"""The continuous stirred-tank reactor (CSTR) of do-mpc's example, as a `gemsmpc.Plant`.

Source of the model and its parameters: do-mpc, ``examples/CSTR/template_model.py``
(https://github.com/do-mpc/do-mpc, file last changed in commit
0d202d9df649a565e812b0fcbf2e86ede0cdb6af, read at 90e0d7ada888a4cc75ea3769214de5105764c640,
release 5.1.1). do-mpc is LGPL-3; this module is our own code of the published equations
(see docs/cstr.md). The reaction scheme is the van de Vusse A -> B -> C, 2A -> D.

States x = (C_a, C_b [mol/l], T_R, T_K [°C]); inputs u = (F [1/h], Q_dot [kW]); uncertain
parameters alpha (scales the activation energy of 2A -> D) and beta (scales the rate of
A -> B). Continuous time (hours):

    dC_a/dt = F (C_A0 − C_a) − k1 C_a − k3 C_a²
    dC_b/dt = −F C_b + k1 C_a − k2 C_b
    dT_R/dt = (k1 C_a H_ab + k2 C_b H_bc + k3 C_a² H_ad) / (−ρ Cp) + F (T_in − T_R)
              + K_w A_R (T_K − T_R) / (ρ Cp V_R)
    dT_K/dt = (Q_dot + K_w A_R (T_R − T_K)) / (m_k Cp_k)

    k1 = β k0_ab exp(−E_ab / (T_R + 273.15)), k2 = k0_bc exp(−E_bc / (T_R + 273.15)),
    k3 = k0_ad exp(−α E_ad / (T_R + 273.15))

`rhs` is the one right-hand side: it takes numpy arrays (leading dimensions broadcast) or
CasADi symbols (``xp=casadi``), so the do-mpc controllers of this package and the plant
share it.
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]

__all__ = ["rhs", "integrate"]

# --- Parameters, each as in do-mpc's examples/CSTR/template_model.py (commit above) ---
K0_AB = 1.287e12  # K0_ab [1/h]
K0_BC = 1.287e12  # K0_bc [1/h]
K0_AD = 9.043e9  # K0_ad [l/(mol h)]
E_AB = 9758.3  # E_A_ab, used as E/R [K] (do-mpc's file comments out the * R_gas)
E_BC = 9758.3  # E_A_bc [K]
E_AD = 8560.0  # E_A_ad [K]
H_AB = 4.2  # H_R_ab [kJ/mol A]
H_BC = -11.0  # H_R_bc [kJ/mol B], exothermic
H_AD = -41.85  # H_R_ad [kJ/mol A], exothermic
RHO = 0.9342  # Rou, density [kg/l]
CP = 3.01  # Cp, heat capacity [kJ/(kg K)]
CP_K = 2.0  # Cp_k, coolant heat capacity [kJ/(kg K)]
A_R = 0.215  # A_R, reactor wall area [m²]
V_R = 10.01  # V_R, reactor volume [l]
M_K = 5.0  # m_k, coolant mass [kg]
T_IN = 130.0  # T_in, inflow temperature [°C]
K_W = 4032.0  # K_w [kJ/(h m² K)]
C_A0 = (5.7 + 4.5) / 2.0  # C_A0 = 5.1 [mol/l], the midpoint of 4.5 .. 5.7 as in do-mpc
KELVIN = 273.15  # °C -> K, as in do-mpc's rate laws

T_STEP = 0.005  # sampling period [h] (do-mpc's t_step)


def _parts(v: Any, n: int, xp: ModuleType) -> list[Any]:
    if xp is np:
        a = np.asarray(v, dtype=np.float64)
        return [a[..., i] for i in range(n)]
    return [v[i] for i in range(n)]


def rhs(x: Any, u: Any, alpha: Any = 1.0, beta: Any = 1.0, xp: ModuleType = np) -> Any:
    """dx/dt [per hour] of the CSTR at x = (C_a, C_b, T_R, T_K), u = (F, Q_dot).

    numpy (default): x (..., 4), u (..., 2), alpha, beta scalars or (...) arrays; returns
    (..., 4) (leading dimensions broadcast). CasADi (``xp=casadi``): x, u column vectors
    (SX/MX/DM) of 4 and 2 entries, alpha, beta scalars or symbols; returns a 4×1 vertcat.
    """
    ca, cb, tr, tk = _parts(x, 4, xp)
    f, qdot = _parts(u, 2, xp)
    temp = tr + KELVIN
    k1 = beta * K0_AB * xp.exp(-E_AB / temp)
    k2 = K0_BC * xp.exp(-E_BC / temp)
    k3 = K0_AD * xp.exp(-alpha * E_AD / temp)
    d_ca = f * (C_A0 - ca) - k1 * ca - k3 * ca**2
    d_cb = -f * cb + k1 * ca - k2 * cb
    d_tr = (
        (k1 * ca * H_AB + k2 * cb * H_BC + k3 * ca**2 * H_AD) / (-RHO * CP)
        + f * (T_IN - tr)
        + K_W * A_R * (tk - tr) / (RHO * CP * V_R)
    )
    d_tk = (qdot + K_W * A_R * (tr - tk)) / (M_K * CP_K)
    if xp is np:
        return np.stack(np.broadcast_arrays(d_ca, d_cb, d_tr, d_tk), axis=-1)
    return xp.vertcat(d_ca, d_cb, d_tr, d_tk)


SUBSTEPS = 20  # RK4 substeps per sampling period (checked against CVODES in the tests)


def integrate(
    x: F64,
    u: F64,
    alpha: Any = 1.0,
    beta: Any = 1.0,
    dt: float = T_STEP,
    substeps: int = SUBSTEPS,
) -> F64:
    """x after `dt` hours under the constant input u: classical RK4 with `substeps` equal
    substeps, vectorised over leading dimensions (x (..., 4), u (..., 2), alpha, beta
    scalars or (...) arrays broadcasting with them)."""
    x = np.asarray(x, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    alpha = np.asarray(alpha, dtype=np.float64)
    beta = np.asarray(beta, dtype=np.float64)
    h = dt / substeps
    for _ in range(substeps):
        k1 = rhs(x, u, alpha, beta)
        k2 = rhs(x + 0.5 * h * k1, u, alpha, beta)
        k3 = rhs(x + 0.5 * h * k2, u, alpha, beta)
        k4 = rhs(x + h * k3, u, alpha, beta)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x
