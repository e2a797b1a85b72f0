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

import math
from types import SimpleNamespace
from typing import Any

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]

__all__ = [
    "CSTRConstantPlant",
    "CSTRPlant",
    "ResidualLaw",
    "integrate",
    "mean_next",
    "parameters",
    "rhs",
]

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


def _parts(v: Any, n: int, xp: Any) -> list[Any]:
    if xp is np:
        a = np.asarray(v, dtype=np.float64)
        return [a[..., i] for i in range(n)]
    return [v[i] for i in range(n)]


def rhs(x: Any, u: Any, alpha: Any = 1.0, beta: Any = 1.0, xp: Any = np) -> Any:
    """dx/dt [per hour] of the CSTR at x = (C_a, C_b, T_R, T_K), u = (F, Q_dot).

    numpy (default): x (..., 4), u (..., 2), alpha, beta scalars or (...) arrays; returns
    (..., 4) (leading dimensions broadcast). CasADi (``xp=casadi``): x, u column vectors
    (SX/MX/DM) of 4 and 2 entries, alpha, beta scalars or symbols; returns a 4×1 vertcat.
    ``xp=math``: x, u sequences of floats; returns a 4-tuple of floats.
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
    if hasattr(xp, "vertcat"):  # CasADi
        return xp.vertcat(d_ca, d_cb, d_tr, d_tk)
    return (d_ca, d_cb, d_tr, d_tk)  # xp=math on floats (the fast scalar step)


#: RK4 substeps per sampling period. Against CVODES (abstol 1e-14, reltol 1e-13) on 1,000
#: random steps with states in their boxes (T_R in [50, 145]), inputs in theirs and
#: alpha, beta of the noise law, the largest relative error per state was 1.0e-8 with 40,
#: 4.2e-9 with 50, 2.6e-10 with 100 substeps (tests/test_cstr.py asserts 1e-8).
SUBSTEPS = 50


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
    if x.shape == (4,) and u.shape == (2,) and alpha.ndim == 0 and beta.ndim == 0:
        return np.array(_integrate_floats(x.tolist(), u.tolist(), float(alpha), float(beta),
                                          h, substeps))
    # the same RK4 on the states' component arrays (rhs with a namespace of numpy's exp that
    # returns components: no stacking per evaluation)
    lead = np.broadcast_shapes(x.shape[:-1], u.shape[:-1], alpha.shape, beta.shape)
    xs = [np.broadcast_to(x[..., i], lead).copy() for i in range(4)]
    us = [np.broadcast_to(u[..., i], lead) for i in range(2)]
    xs = _integrate_floats(xs, us, alpha, beta, h, substeps, _COMPONENTS)
    return np.stack(xs, axis=-1)


#: numpy's exp for `rhs` on component arrays (no vertcat: rhs returns the components)
_COMPONENTS = SimpleNamespace(exp=np.exp)


def _integrate_floats(
    x: list[Any], u: list[Any], alpha: Any, beta: Any, h: float, substeps: int,
    xp: Any = math,
) -> list[Any]:
    """The RK4 of `integrate` on components: Python floats (xp=math; about 10 times faster
    than numpy on (4,) arrays: the campaign steps one record at a time) or arrays of one
    shape (xp=_COMPONENTS)."""
    for _ in range(substeps):
        k1 = rhs(x, u, alpha, beta, xp=xp)
        k2 = rhs([a + 0.5 * h * b for a, b in zip(x, k1, strict=True)], u, alpha, beta, xp=xp)
        k3 = rhs([a + 0.5 * h * b for a, b in zip(x, k2, strict=True)], u, alpha, beta, xp=xp)
        k4 = rhs([a + h * b for a, b in zip(x, k3, strict=True)], u, alpha, beta, xp=xp)
        x = [a + (h / 6.0) * (p + 2.0 * q + 2.0 * r + s)
             for a, p, q, r, s in zip(x, k1, k2, k3, k4, strict=True)]
    return x


# --- this project's reading of the uncertainty (issue 22; fixed before any controller ran) ---
#: alpha = 1 + ALPHA_SD w_1, beta = 1 + BETA_SD w_2, w ~ N(0, I_2): do-mpc's scenario values
#: alpha in {1, 1.05, 0.95}, beta in {1, 1.1, 0.9} (template_mpc.py) are the mean and ±1 sd.
ALPHA_SD = 0.05
BETA_SD = 0.1
#: Gauss-Hermite nodes per noise dimension of `mean` (11 x 11 = 121 integrations). At do-mpc's
#: x0 and u = (20, -3000) the relative difference to 15 x 15 nodes was at most 1.3e-8 (C_a;
#: 9 x 9: 1.7e-7, 5 x 5: 1.5e-5), i.e. below 3e-7 of the residual's standard deviation.
#: More nodes reach |w| > 6, where alpha < 0.7 makes 2A -> D stiff for the RK4 step.
QUADRATURE_NODES = 11
#: Inputs of the do-mpc protocol: the start x0 and its reference (examples/CSTR/main.py).
X0_DOMPC = (0.8, 0.5, 134.14, 130.0)


def parameters(w: Any) -> tuple[F64, F64]:
    """(alpha, beta) of the noise w (..., 2), standard normal (the law above)."""
    w = np.asarray(w, dtype=np.float64)
    return 1.0 + ALPHA_SD * w[..., 0], 1.0 + BETA_SD * w[..., 1]


def _nodes(n: int) -> tuple[F64, F64]:
    """(n*n, 2) Gauss-Hermite nodes of N(0, I_2) and their (n*n,) weights (sum 1)."""
    z, wt = np.polynomial.hermite_e.hermegauss(n)
    wt = wt / wt.sum()
    zz = np.stack(np.meshgrid(z, z, indexing="ij"), axis=-1).reshape(-1, 2)
    return zz, np.outer(wt, wt).reshape(-1)


def mean_next(x: Any, u: Any, nodes: int = QUADRATURE_NODES) -> F64:
    """E[x_{k+1} | x, u] over w ~ N(0, I_2) by nodes × nodes Gauss-Hermite quadrature,
    (..., 4) for x (..., 4), u (..., 2). Not the nominal step: alpha sits in an exponent,
    so E[Φ(x, u; alpha, beta)] ≠ Φ(x, u; 1, 1)."""
    x = np.asarray(x, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    lead = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    zz, wt = _nodes(nodes)
    a, b = parameters(zz)
    shape = (*lead, len(wt))
    xs = np.broadcast_to(np.expand_dims(np.broadcast_to(x, (*lead, 4)), -2), (*shape, 4))
    us = np.broadcast_to(np.expand_dims(np.broadcast_to(u, (*lead, 2)), -2), (*shape, 2))
    out = integrate(xs, us, np.broadcast_to(a, shape), np.broadcast_to(b, shape))
    return np.asarray(np.einsum("...nj,n->...j", out, wt))


def _mean_of_distinct(x: F64, u: F64) -> F64:
    """`mean_next(x, u)` (x.shape) for one u (2,), the quadrature once per distinct state
    (draws at one state repeat it: the data report's 20,000, the truth pool's)."""
    if u.shape != (2,) or x.ndim < 2:
        return mean_next(x, u)
    flat = x.reshape(-1, 4)
    uniq, inverse = np.unique(flat, axis=0, return_inverse=True)
    if len(uniq) == len(flat):
        return mean_next(x, u)
    return mean_next(uniq, u)[inverse.reshape(-1)].reshape(x.shape)


def _steady(x0: F64, u: F64, fn: Any) -> F64:
    from scipy.optimize import root

    scale = np.array([1.0, 1.0, 100.0, 100.0])
    sol = root(lambda z: (fn(z * scale) - z * scale) / scale, x0 / scale, method="hybr",
               options={"xtol": 1e-13})
    x = sol.x * scale
    if not sol.success or not np.all(np.abs(fn(x) - x) <= 1e-9 * scale):
        raise ValueError(f"no steady state of the CSTR found under u = {u.tolist()} "
                         f"({sol.message})")
    return np.asarray(x)


def _checked_step(x: F64, u: F64, alpha: float, beta: float) -> F64:
    """One plant step (4,); with 10x the substeps if the RK4 step is not finite (alpha far
    below 1, |w_1| > 6, makes 2A -> D stiff)."""
    out = np.asarray(integrate(x, u, alpha, beta), dtype=np.float64).reshape(4)
    if not np.all(np.isfinite(out)):
        out = np.asarray(integrate(x, u, alpha, beta, substeps=10 * SUBSTEPS)).reshape(4)
    return out


class ResidualLaw:
    """The CSTR's true one-step law as the truth ceiling reads it (`gemsmpc.models.truth`):
    `f(x, u)` the conditional mean (`mean_next`), `residual(x, w, u)` = Φ(x, u; alpha(w),
    beta(w)) − f(x, u) on all four states (..., 4).

    The package's residual models are conditioned on the state only (docs/method.md, 3.);
    the CSTR's residual also depends on u (mostly through F over the step). `residual`
    without u takes `u = reference_input` (the steady input of the do-mpc reference,
    `CSTRPlant.REFERENCE_INPUT`): the truth ceiling is then the best state-conditioned
    decoder at that input, not the exact law at every input (docs/cstr.md measures the gap).
    """

    #: The truth ceiling's sampling box of the residual states: the state boxes, T_R up to
    #: 145 °C (the closed loop crosses the soft limit 140).
    TRUTH_STATE_BOX: tuple[tuple[float, float], ...] = (
        (0.1, 2.0), (0.1, 2.0), (50.0, 145.0), (50.0, 140.0))
    #: The truth ceiling's fixed training set (`gemsmpc.models.truth`): 20,000 states × 16
    #: draws; the conditional mean costs 1.7 ms a state, so fresh draws every epoch (600 ×
    #: 40,000 states) would take hours, this set about 40 s.
    TRUTH_POOL: tuple[int, int] = (20_000, 16)

    def __init__(self, reference_input: Any) -> None:
        self.reference_input = np.asarray(reference_input, dtype=np.float64)

    def f(self, x: Any, u: Any) -> F64:
        return mean_next(x, u)

    def residual(self, x: Any, w: Any, u: Any = None) -> F64:
        x = np.asarray(x, dtype=np.float64)
        u = self.reference_input if u is None else np.asarray(u, dtype=np.float64)
        a, b = parameters(w)
        return np.asarray(integrate(x, u, a, b) - _mean_of_distinct(x, u))


class CSTRPlant:
    """The CSTR as a `gemsmpc.Plant` (system ``cstr``): x (4,) = (C_a, C_b, T_R, T_K),
    u (2,) = (F, Q_dot), w (2,) standard normal, drawn afresh every step: alpha =
    1 + 0.05 w_1, beta = 1 + 0.1 w_2 (i.i.d. per step); one step is T_STEP = 0.005 h.

    No `failed`: the CSTR has no failure flag (T_R > 140 °C is a chance constraint, counted
    by the metrics)."""

    #: The input the truth law's state-only residual is taken at (`ResidualLaw`): the safe
    #: input of systems/cstr.toml, F at its lower bound 5 1/h and the Q_dot whose mean-dynamics
    #: steady state holds C_b = 0.6 mol/l (T_R = 123.1 °C there).
    REFERENCE_INPUT: tuple[float, float] = (5.0, -3301.4)

    def step(self, x: F64, u: F64, w: F64) -> F64:
        """x_{k+1} (4,) = Φ(x, u; alpha(w), beta(w)) over one sampling period."""
        a, b = parameters(w)
        return _checked_step(x, u, float(a), float(b))

    def mean(self, x: F64, u: F64) -> F64:
        """E[x_{k+1} | x, u] (4,) by Gauss-Hermite quadrature (`mean_next`); leading
        dimensions broadcast."""
        return mean_next(x, u)

    def nominal(self, x: F64, u: F64) -> F64:
        """Φ(x, u; 1, 1): the step at do-mpc's nominal parameters (not the mean)."""
        return np.asarray(integrate(x, u, 1.0, 1.0))

    def ode(self) -> Any:
        """The ODE description for the rows that know the model (`gemsmpc.plant.ode`): this
        module's `rhs`, alpha and beta with do-mpc's scenario values, T_STEP and do-mpc's
        published MPC setup of the example (`gemsmpc.plant.cstr_mpc`)."""
        from gemsmpc.plant.cstr_mpc import ode_model

        return ode_model()

    def steady_state(self, u: F64) -> F64:
        """A steady state x* = mean(x*, u) (4,) of the *mean* dynamics under the constant u:
        the one reached from do-mpc's x0 by the nominal dynamics (settled over 10 h),
        then refined on the mean map."""
        u = np.asarray(u, dtype=np.float64).reshape(2)
        x = np.array(X0_DOMPC)
        for _ in range(200):
            x = integrate(x, u, 1.0, 1.0, dt=0.05, substeps=25)
        return _steady(x, u, lambda z: mean_next(z, u))

    def residual(self, x: Any, w: Any) -> F64:
        """The one-step residual at the state x (..., 4) and noise w (..., 2), taken at
        `REFERENCE_INPUT` (the safe input; `ResidualLaw.residual`), vectorised: the data
        report's reference draws (20,000 at once instead of one plant step each)."""
        return ResidualLaw(self.REFERENCE_INPUT).residual(x, w)

    def residual_law(self) -> ResidualLaw:
        """The true one-step law for the truth ceiling (`ResidualLaw`)."""
        return ResidualLaw(self.REFERENCE_INPUT)

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class CSTRConstantPlant(CSTRPlant):
    """The CSTR with alpha, beta constant through each run (system ``cstr-constant``): do-mpc's
    own assumption, on which its multi-stage design is at home.

    The study calls `begin_run(w)` at the start of every closed-loop run with a standard
    normal draw of the run's own stream (the same for every controller); alpha, beta are then
    the law above of that w, held for the whole run, and `step` ignores its w. Before the
    first `begin_run` (the excitation campaign, `make_plant`'s probe) every step draws its
    own alpha, beta from its w, as `CSTRPlant`: the campaign's data have the law of
    ``cstr``'s. Marginally over runs a step has `CSTRPlant`'s law, so `mean` and the truth
    law are the same."""

    def __init__(self) -> None:
        self.params: tuple[float, float] | None = None

    def begin_run(self, w: F64) -> None:
        a, b = parameters(np.asarray(w, dtype=np.float64).reshape(2))
        self.params = (float(a), float(b))

    def step(self, x: F64, u: F64, w: F64) -> F64:
        if self.params is None:
            return super().step(x, u, w)
        a, b = self.params
        return _checked_step(x, u, a, b)
