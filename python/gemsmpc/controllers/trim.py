"""Trim (steady state) of the prediction model f̂ for a reference (CA50_ref, IMEP_ref).

f̂(x, u) = x fixes three equations in six unknowns; the reference fixes x_CA50 and x_IMEP,
leaving DPmax and the three inputs: one degree of freedom too many. The rule used here (all in
normalised coordinates):

    minimise ‖u_n − u_nom,n‖²  over (x_DP,n, u_n)
    subject to f̂([ca50_n, imep_n, x_DP,n], u_n) = [ca50_n, imep_n, x_DP,n],  u_n in the box,

i.e. the steady state for the reference that is closest to a nominal input u_nom (by default the
engine's calibration point u = (195, 0.735, 0.10), the safe point of the bench campaign). It is
a small equality-constrained NLP solved with SLSQP (exact Jacobians of f̂), started from u_nom
and x_DP from a damped fixed-point iteration; if SLSQP does not reach a steady state
(‖f̂(x, u) − x‖∞ > `tol` in normalised units), restarts from other inputs in the box are
tried and the first steady state found is taken (a local rule: the trim is unique only near
u_nom), else ValueError. Results are cached per reference by `TrimSolver`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.optimize

from gemsmpc.blas import one_blas_thread

# f̂ on normalised z = [x_n (3), u_n (3)] -> x_n' (3), and its Jacobian (3, 6).
ModelFn = Callable[[np.ndarray], np.ndarray]


class TrimError(ValueError):
    """No steady state of the model holds the reference inside the input box."""


@dataclass(frozen=True)
class Trim:
    """Trim point in normalised coordinates: x_ref (3,), u_trim (3,); `residual` = ‖f̂ − x‖∞."""

    x_ref: np.ndarray
    u_trim: np.ndarray
    residual: float


def solve_trim(
    f: ModelFn,
    jac: ModelFn,
    ca50_n: float,
    imep_n: float,
    u_nom_n: np.ndarray,
    u_lo_n: np.ndarray,
    u_hi_n: np.ndarray,
    tol: float = 1e-8,
) -> Trim:
    """The steady state of f̂ with x_CA50 = ca50_n, x_IMEP = imep_n closest to u_nom_n.

    # Errors
    TrimError (a ValueError) if no steady state with these two coordinates exists inside
    the input box (the message gives the normalised coordinates; `TrimSolver` says the
    physical reference).
    """
    u_nom = np.asarray(u_nom_n, dtype=np.float64)
    lo = np.asarray(u_lo_n, dtype=np.float64)
    hi = np.asarray(u_hi_n, dtype=np.float64)

    def state(y: np.ndarray) -> np.ndarray:
        return np.array([ca50_n, imep_n, y[0]])

    def cons(y: np.ndarray) -> np.ndarray:
        x = state(y)
        return np.asarray(f(np.concatenate([x, y[1:]])), dtype=np.float64) - x

    def cons_jac(y: np.ndarray) -> np.ndarray:
        x = state(y)
        j = np.asarray(jac(np.concatenate([x, y[1:]])), dtype=np.float64)
        out = np.empty((3, 4))
        out[:, 0] = j[:, 2]
        out[2, 0] -= 1.0
        out[:, 1:] = j[:, 3:]
        return out

    def obj(y: np.ndarray) -> float:
        d = y[1:] - u_nom
        return float(d @ d)

    def obj_grad(y: np.ndarray) -> np.ndarray:
        return np.concatenate([[0.0], 2.0 * (y[1:] - u_nom)])

    def dp_guess(u: np.ndarray) -> float:
        # damped fixed point of the DPmax equation with CA50 and IMEP held
        d = 0.0
        for _ in range(50):
            d = 0.5 * d + 0.5 * float(f(np.concatenate([[ca50_n, imep_n, d], u]))[2])
        return d

    starts = [u_nom, 0.5 * (lo + hi), lo + 0.25 * (hi - lo), lo + 0.75 * (hi - lo)]
    best: Trim | None = None
    for u0 in starts:
        u0 = np.clip(u0, lo, hi)
        y0 = np.concatenate([[dp_guess(u0)], u0])
        # One BLAS thread: SLSQP's iterates otherwise depend on the thread count (gemsmpc.blas).
        with one_blas_thread():
            sol = scipy.optimize.minimize(
                obj,
                y0,
                jac=obj_grad,
                method="SLSQP",
                bounds=[(None, None)] + list(zip(lo, hi, strict=True)),
                constraints=[{"type": "eq", "fun": cons, "jac": cons_jac}],
                options={"maxiter": 300, "ftol": 1e-14},
            )
        y = sol.x
        res = float(np.abs(cons(y)).max())
        if sol.success and res <= tol:
            best = Trim(x_ref=state(y), u_trim=np.clip(y[1:], lo, hi), residual=res)
            break
    if best is None:
        raise TrimError(
            f"trim: no steady state of the model with normalised CA50 = {ca50_n:.4g}, "
            f"IMEP = {imep_n:.4g} inside the input box"
        )
    return best


class TrimSolver:
    """Cached `solve_trim` per reference (physical CA50 and IMEP, rounded to 1e-9); its
    TrimError names the reference in physical units (°CA, bar)."""

    def __init__(
        self,
        f: ModelFn,
        jac: ModelFn,
        normalise_x: Callable[[np.ndarray], np.ndarray],
        u_nom_n: np.ndarray,
        u_lo_n: np.ndarray,
        u_hi_n: np.ndarray,
    ) -> None:
        self._f, self._jac, self._nx = f, jac, normalise_x
        self._u = (np.asarray(u_nom_n), np.asarray(u_lo_n), np.asarray(u_hi_n))
        self._cache: dict[tuple[float, float], Trim] = {}

    def __call__(self, ca50: float, imep: float) -> Trim:
        key = (round(float(ca50), 9), round(float(imep), 9))
        hit = self._cache.get(key)
        if hit is None:
            xn = self._nx(np.array([ca50, imep, 0.0]))
            try:
                hit = solve_trim(self._f, self._jac, float(xn[0]), float(xn[1]), *self._u)
            except TrimError:
                raise TrimError(
                    f"trim: no steady state of the model with CA50 = {float(ca50):.4g} °CA, "
                    f"IMEP = {float(imep):.4g} bar inside the input box (a reference outside "
                    "what the models learned to hold in steady state: choose one inside the "
                    "training data's range, or retrain on data that covers it)"
                ) from None
            self._cache[key] = hit
        return hit
