"""Trim (steady state) of the prediction model f̂ for a reference of the tracked states.

f̂(x, u) = x fixes n_x equations in n_x + n_u unknowns; the reference fixes the tracked states
x_T, leaving the free states x_F and the n_u inputs: n_u − n_T degrees of freedom too many
when there are more inputs than tracked states. The rule used here (all in
normalised coordinates):

    minimise ‖u_n − u_nom,n‖²  over y = (x_F,n, u_n)
    subject to f̂(x_n, u_n) = x_n with x_n[T] = the reference, x_n[F] = x_F,n,  u_n in the box,

i.e. the steady state for the reference that is closest to a nominal input u_nom (by default the
system's safe input; for the engine the calibration point u = (195, 0.735, 0.10), the safe point
of the bench campaign). It is a small equality-constrained NLP solved with SLSQP (exact
Jacobians of f̂), started from u_nom and x_F from a damped fixed-point iteration; if SLSQP does
not reach a steady state (‖f̂(x, u) − x‖∞ > `tol` in normalised units), restarts from other
inputs in the box are tried and the first steady state found is taken (a local rule: the trim is
unique only near u_nom), else TrimError. Results are cached per reference by `TrimSolver`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.optimize

from gemsmpc.blas import one_blas_thread

# f̂ on normalised z = [x_n (n_x), u_n (n_u)] -> x_n' (n_x), and its Jacobian (n_x, n_x + n_u).
ModelFn = Callable[[np.ndarray], np.ndarray]


class TrimError(ValueError):
    """No steady state of the model holds the reference inside the input box."""


@dataclass(frozen=True)
class Trim:
    """Trim point in normalised coordinates: x_ref (n_x,), u_trim (n_u,); `residual` =
    ‖f̂ − x‖∞."""

    x_ref: np.ndarray
    u_trim: np.ndarray
    residual: float


def trim_point(
    f: ModelFn,
    jac: ModelFn,
    values_n: Sequence[float] | np.ndarray,
    u_nom_n: np.ndarray,
    u_lo_n: np.ndarray,
    u_hi_n: np.ndarray,
    *,
    tracked: Sequence[int],
    n_x: int,
    tol: float = 1e-8,
) -> Trim:
    """The steady state of f̂ with x_n[tracked] = values_n closest to u_nom_n (module doc).

    `tracked`: the state indices of the reference (any subset of 0..n_x−1, in the order of
    `values_n`); the other states are free.

    # Errors
    TrimError (a ValueError) if no steady state with these coordinates exists inside the
    input box (the message gives the normalised coordinates; `TrimSolver` says the physical
    reference).
    """
    u_nom = np.asarray(u_nom_n, dtype=np.float64)
    lo = np.asarray(u_lo_n, dtype=np.float64)
    hi = np.asarray(u_hi_n, dtype=np.float64)
    tr = [int(t) for t in tracked]
    vals = [float(v) for v in values_n]
    if len(vals) != len(tr) or len(set(tr)) != len(tr) or any(not 0 <= t < n_x for t in tr):
        raise ValueError(f"trim: {len(vals)} values for the tracked states {tr} of n_x = {n_x}")
    free = [k for k in range(n_x) if k not in tr]
    nf = len(free)

    def state(y: np.ndarray) -> np.ndarray:
        x = np.empty(n_x)
        x[tr] = vals
        x[free] = y[:nf]
        return x

    def cons(y: np.ndarray) -> np.ndarray:
        x = state(y)
        return np.asarray(f(np.concatenate([x, y[nf:]])), dtype=np.float64) - x

    def cons_jac(y: np.ndarray) -> np.ndarray:
        x = state(y)
        j = np.asarray(jac(np.concatenate([x, y[nf:]])), dtype=np.float64)
        out = np.empty((n_x, nf + u_nom.size))
        out[:, :nf] = j[:, free]
        for c, k in enumerate(free):
            out[k, c] -= 1.0
        out[:, nf:] = j[:, n_x:]
        return out

    def obj(y: np.ndarray) -> float:
        d = y[nf:] - u_nom
        return float(d @ d)

    def obj_grad(y: np.ndarray) -> np.ndarray:
        return np.concatenate([np.zeros(nf), 2.0 * (y[nf:] - u_nom)])

    def free_guess(u: np.ndarray) -> np.ndarray:
        # damped fixed point of the free states' equations with the tracked ones held
        d = np.zeros(nf)
        x = np.empty(n_x)
        x[tr] = vals
        for _ in range(50):
            x[free] = d
            d = 0.5 * d + 0.5 * np.asarray(f(np.concatenate([x, u])), dtype=np.float64)[free]
        return d

    starts = [u_nom, 0.5 * (lo + hi), lo + 0.25 * (hi - lo), lo + 0.75 * (hi - lo)]
    best: Trim | None = None
    for u0 in starts:
        u0 = np.clip(u0, lo, hi)
        y0 = np.concatenate([free_guess(u0), u0])
        # One BLAS thread: SLSQP's iterates otherwise depend on the thread count (gemsmpc.blas).
        with one_blas_thread():
            sol = scipy.optimize.minimize(
                obj,
                y0,
                jac=obj_grad,
                method="SLSQP",
                bounds=[(None, None)] * nf + list(zip(lo, hi, strict=True)),
                constraints=[{"type": "eq", "fun": cons, "jac": cons_jac}],
                options={"maxiter": 300, "ftol": 1e-14},
            )
        y = sol.x
        res = float(np.abs(cons(y)).max())
        if sol.success and res <= tol:
            best = Trim(x_ref=state(y), u_trim=np.clip(y[nf:], lo, hi), residual=res)
            break
    if best is None:
        coords = ", ".join(f"x[{t}] = {v:.4g}" for t, v in zip(tr, vals, strict=True))
        raise TrimError(
            f"trim: no steady state of the model with normalised {coords} inside the input box"
        )
    return best


def solve_trim(
    f: ModelFn,
    jac: ModelFn,
    a_n: float,
    b_n: float,
    u_nom_n: np.ndarray,
    u_lo_n: np.ndarray,
    u_hi_n: np.ndarray,
    tol: float = 1e-8,
) -> Trim:
    """`trim_point` of a three-state model with states 0 and 1 tracked at (a_n, b_n) and
    state 2 free (the form of the earlier two-reference API, kept for its callers)."""
    return trim_point(f, jac, (a_n, b_n), u_nom_n, u_lo_n, u_hi_n, tracked=(0, 1), n_x=3,
                      tol=tol)


class TrimSolver:
    """Cached `trim_point` per reference (physical values of the tracked states, rounded to
    1e-9); its TrimError names the reference in physical units. A failure is cached too
    (the trim is deterministic): an unreachable reference held for many cycles raises at
    once from the second cycle on, instead of repeating the failing search (about a second
    per cycle on the test tank).

    `tracked`, `n_x`: the tracked state indices and the number of states (default: two
    tracked states 0, 1 of three); `names`, `units`: the tracked states' labels and units
    for the messages (default "x[i]", no unit).
    """

    def __init__(
        self,
        f: ModelFn,
        jac: ModelFn,
        normalise_x: Callable[[np.ndarray], np.ndarray],
        u_nom_n: np.ndarray,
        u_lo_n: np.ndarray,
        u_hi_n: np.ndarray,
        *,
        tracked: Sequence[int] = (0, 1),
        n_x: int = 3,
        names: Sequence[str] | None = None,
        units: Sequence[str] | None = None,
    ) -> None:
        self._f, self._jac, self._nx = f, jac, normalise_x
        self._u = (np.asarray(u_nom_n), np.asarray(u_lo_n), np.asarray(u_hi_n))
        self._tracked = tuple(int(t) for t in tracked)
        self._n_x = int(n_x)
        self._names = tuple(names) if names is not None else tuple(f"x[{t}]" for t in tracked)
        self._units = tuple(units) if units is not None else ("",) * len(self._tracked)
        self._cache: dict[tuple[float, ...], Trim] = {}
        self._failed: dict[tuple[float, ...], str] = {}

    def __len__(self) -> int:
        """The number of references solved so far (trims and cached failures)."""
        return len(self._cache) + len(self._failed)

    def __call__(self, *reference: float) -> Trim:
        """The trim of the reference: one physical value per tracked state (as arguments,
        or one sequence)."""
        if len(reference) == 1 and np.ndim(reference[0]) == 1:
            reference = tuple(reference[0])
        key = tuple(round(float(r), 9) for r in reference)
        if key in self._failed:
            raise TrimError(self._failed[key])
        hit = self._cache.get(key)
        if hit is None:
            x = np.zeros(self._n_x)
            tr = list(self._tracked)
            if len(reference) != len(tr):
                raise ValueError(f"reference: expected {len(tr)} values "
                                 f"({', '.join(self._names)}), got {len(reference)}")
            x[tr] = [float(r) for r in reference]
            xn = self._nx(x)
            try:
                hit = trim_point(self._f, self._jac, [float(xn[t]) for t in tr], *self._u,
                                 tracked=tr, n_x=self._n_x)
            except TrimError:
                ref = ", ".join(
                    f"{n} = {float(r):.4g}" + (f" {u}" if u else "")
                    for n, r, u in zip(self._names, reference, self._units, strict=True)
                )
                msg = (
                    f"trim: no steady state of the model with {ref} inside the input box (a "
                    "reference outside what the models learned to hold in steady state: "
                    "choose one inside the training data's range, or retrain on data that "
                    "covers it)"
                )
                self._failed[key] = msg
                raise TrimError(msg) from None
            self._cache[key] = hit
        return hit


def prime_trims(controller: object, references: object) -> int:
    """Solve and cache `controller.trim` for the distinct rows of `references` (cycles,
    n_tracked; physical values) now, so that no later solve spends its own time on one
    (an SLSQP search each, tens of milliseconds). A reference without a trim stays a
    cached failure: the solve that meets it raises as it would have. A controller without
    `trim` is left alone. Returns the number of distinct references."""
    trim = getattr(controller, "trim", None)
    r = np.asarray(references, dtype=np.float64)
    rows = np.unique(r.reshape(r.shape[0], -1), axis=0) if r.size else r.reshape(0, 0)
    if trim is None:
        return int(rows.shape[0])
    for row in rows:
        try:
            trim(*(float(v) for v in row))
        except TrimError:
            pass  # cached by the solver; the cycle that needs it fails as before
    return int(rows.shape[0])

