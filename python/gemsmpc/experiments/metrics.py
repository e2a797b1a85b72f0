"""The study's metrics, defined once, with bootstrap confidence intervals over runs.

Trajectories are (R, K) arrays: R runs × K cycles, physical units, row r = run r, column k =
the outcome of cycle k (`closed_loop`). Every run metric is written as a function of a
run-weight matrix C (B, R): row b gives how often each run enters resample b. The point
estimate is C = ones((1, R)); a bootstrap resample over runs is a row of multinomial counts.
So the point estimate and its bootstrap use the same formula, and pairing two controllers is
using the same C for both.

Definitions (all over the pooled run × cycle values unless said otherwise):
- `ca50_variance`: sample variance (ddof = 1) of all R·K CA50 values about their grand mean.
- `ca50_variance_across_runs`: mean over cycles of the across-run variance (ddof = 1) at each
  cycle (the spread between runs only, without the mean trajectory's movement).
- `share_ca50_ge_13`, `share_ca50_le_2`: fraction (0–1) of values with CA50 ≥ 13 / ≤ 2 °CA.
- `rmse_ca50`, `rmse_imep`: RMSE over cycles of the run-mean trajectory against the reference.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]

CA50_UPPER = 13.0  # °CA, the CA50 box (docs/virtual-engine.md)
CA50_LOWER = 2.0
CYCLE_TIME_S = 0.08  # one engine cycle at 1,500 rpm: the real-time budget of a solve


@dataclass(frozen=True)
class Trajectories:
    """One controller's outcome trajectories: ca50, imep (R, K); references (K,)."""

    ca50: F64
    imep: F64
    ref_ca50: F64
    ref_imep: F64

    def __post_init__(self) -> None:
        if self.ca50.ndim != 2 or self.ca50.shape != self.imep.shape:
            raise ValueError(
                f"ca50 and imep must be (runs, cycles) of one shape, got {self.ca50.shape} "
                f"and {self.imep.shape}"
            )
        k = self.ca50.shape[1]
        if self.ref_ca50.shape != (k,) or self.ref_imep.shape != (k,):
            raise ValueError(f"references must be ({k},), got {self.ref_ca50.shape}")
        if self.ca50.shape[0] < 1 or k < 1:
            raise ValueError("trajectories need at least one run and one cycle")


def _weights(c: npt.ArrayLike, n_runs: int) -> F64:
    c = np.asarray(c, dtype=np.float64)
    if c.ndim == 1:
        c = c[None, :]
    if c.ndim != 2 or c.shape[1] != n_runs:
        raise ValueError(f"run weights must be (B, {n_runs}), got {c.shape}")
    return c


def pooled_variance(y: F64, c: npt.ArrayLike | None = None) -> F64:
    """(B,) sample variance (ddof = 1) of all run × cycle values, runs weighted by c (B, R)."""
    r, k = y.shape
    c = _weights(np.ones(r) if c is None else c, r)
    # Centre first: the sum-of-squares formula is then well conditioned.
    d = y - np.mean(y)
    n = c.sum(axis=1) * k
    s = c @ d.sum(axis=1)
    q = c @ (d * d).sum(axis=1)
    return (q - s * s / n) / (n - 1.0)


def across_run_variance(y: F64, c: npt.ArrayLike | None = None) -> F64:
    """(B,) mean over cycles of the across-run variance (ddof = 1, weighted runs)."""
    r, _ = y.shape
    c = _weights(np.ones(r) if c is None else c, r)
    if r < 2:  # one run has no across-run spread
        return np.full(c.shape[0], np.nan)
    d = y - np.mean(y)
    n = c.sum(axis=1)[:, None]
    m1 = (c @ d) / n
    m2 = (c @ (d * d)) / n
    var = (m2 - m1 * m1) * n / (n - 1.0)
    return np.mean(var, axis=1)


def share_ge(y: F64, threshold: float, c: npt.ArrayLike | None = None) -> F64:
    """(B,) fraction of run × cycle values ≥ threshold (weighted runs)."""
    r, k = y.shape
    c = _weights(np.ones(r) if c is None else c, r)
    return (c @ np.sum(y >= threshold, axis=1)) / (c.sum(axis=1) * k)


def share_le(y: F64, threshold: float, c: npt.ArrayLike | None = None) -> F64:
    """(B,) fraction of run × cycle values ≤ threshold (weighted runs)."""
    r, k = y.shape
    c = _weights(np.ones(r) if c is None else c, r)
    return (c @ np.sum(y <= threshold, axis=1)) / (c.sum(axis=1) * k)


def rmse_of_mean(y: F64, ref: F64, c: npt.ArrayLike | None = None) -> F64:
    """(B,) RMSE over cycles of the (weighted) run-mean trajectory against ref (K,)."""
    r, _ = y.shape
    c = _weights(np.ones(r) if c is None else c, r)
    mean = (c @ y) / c.sum(axis=1)[:, None]
    return np.sqrt(np.mean((mean - ref[None, :]) ** 2, axis=1))


#: The run metrics of the summary: name -> f(trajectories, C (B, R)) -> (B,).
RUN_METRICS: dict[str, Callable[[Trajectories, F64], F64]] = {
    "ca50_variance": lambda t, c: pooled_variance(t.ca50, c),
    "ca50_variance_across_runs": lambda t, c: across_run_variance(t.ca50, c),
    "share_ca50_ge_13": lambda t, c: share_ge(t.ca50, CA50_UPPER, c),
    "share_ca50_le_2": lambda t, c: share_le(t.ca50, CA50_LOWER, c),
    "rmse_ca50": lambda t, c: rmse_of_mean(t.ca50, t.ref_ca50, c),
    "rmse_imep": lambda t, c: rmse_of_mean(t.imep, t.ref_imep, c),
}


def bootstrap_counts(n_runs: int, n_boot: int, seed: int) -> F64:
    """(n_boot, n_runs) multinomial resample counts over runs (seeded, float64)."""
    if n_runs < 1 or n_boot < 1:
        raise ValueError(f"bootstrap needs n_runs >= 1 and n_boot >= 1, got {n_runs}, {n_boot}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xB0075, n_runs]))
    idx = rng.integers(0, n_runs, size=(n_boot, n_runs))
    counts = np.zeros((n_boot, n_runs))
    np.add.at(counts, (np.arange(n_boot)[:, None], idx), 1.0)
    return counts


def jackknife_weights(n_runs: int) -> F64:
    """(n_runs, n_runs) leave-one-run-out weights (row i drops run i)."""
    return np.ones((n_runs, n_runs)) - np.eye(n_runs)


def percentile_ci(samples: F64, level: float = 0.95) -> list[float]:
    """[lo, hi] percentile interval of bootstrap samples (NaNs dropped)."""
    s = np.asarray(samples, dtype=np.float64)
    s = s[np.isfinite(s)]
    if s.size == 0:
        return [float("nan"), float("nan")]
    a = (1.0 - level) / 2.0
    lo, hi = np.quantile(s, [a, 1.0 - a])
    return [float(lo), float(hi)]


def bca_ci(point: float, boot: F64, jack: F64 | None, level: float = 0.95) -> list[float]:
    """[lo, hi] bias-corrected and accelerated (BCa) bootstrap interval (Efron 1987).

    `boot` (B,) bootstrap replicates, `jack` (R,) leave-one-out values (None or R < 3: no
    acceleration). The bias correction matters here: the RMSE of a run-mean trajectory is
    biased upwards under resampling, and a plain percentile interval can miss the estimate.
    """
    from scipy.special import ndtr, ndtri

    b = np.asarray(boot, dtype=np.float64)
    b = b[np.isfinite(b)]
    if b.size == 0 or not np.isfinite(point):
        return [float("nan"), float("nan")]
    prop = (np.sum(b < point) + 0.5 * np.sum(b == point)) / b.size
    prop = float(np.clip(prop, 0.5 / b.size, 1.0 - 0.5 / b.size))
    z0 = float(ndtri(prop))
    acc = 0.0
    if jack is not None and np.size(jack) >= 3 and np.all(np.isfinite(jack)):
        d = np.mean(jack) - np.asarray(jack, dtype=np.float64)
        den = 6.0 * np.sum(d * d) ** 1.5
        acc = float(np.sum(d**3) / den) if den > 0 else 0.0
    za = ndtri(np.array([(1.0 - level) / 2.0, (1.0 + level) / 2.0]))
    alphas = ndtr(z0 + (z0 + za) / (1.0 - acc * (z0 + za)))
    lo, hi = np.quantile(b, np.clip(alphas, 0.0, 1.0))
    return [float(lo), float(hi)]


def rmse_resampling_excess(y: F64) -> float:
    """Mean over cycles of the across-run population variance, divided by R.

    Resampling R runs with replacement adds this (in expectation, exactly) to the square of
    the RMSE of the run-mean trajectory, on top of the R-run noise floor the estimate already
    carries. `bootstrap_replicates` subtracts it, so the replicates centre on the estimate.
    """
    return float(np.mean(np.var(y, axis=0)) / y.shape[0])


def bootstrap_replicates(name: str, traj: Trajectories, counts: F64) -> F64:
    """(B,) bootstrap replicates of metric `name` for resample counts (B, R).

    The across-run variance is rescaled by R/(R − 1) (the bootstrap expectation of a
    ddof = 1 variance of R resampled runs is (R − 1)/R of it). For the RMSE metrics each
    replicate is sqrt(max(0, rmse*² − excess)) with the excess of `rmse_resampling_excess`:
    without it every replicate lies above the estimate (the bootstrap counts the noise floor
    twice) and the interval misses the estimate. The CI then covers the RMSE a study with R
    runs gives in expectation (noise floor included, as in the paper's definition); it is
    conservative when that floor dominates.
    """
    rep = RUN_METRICS[name](traj, counts)
    if name == "ca50_variance_across_runs":
        # E*[s*²] = (R − 1)/R · s² for the ddof = 1 variance of R resampled runs.
        r = traj.ca50.shape[0]
        rep = rep * r / (r - 1.0) if r > 1 else rep
    if name in _RMSE_SIGNAL:
        excess = rmse_resampling_excess(getattr(traj, _RMSE_SIGNAL[name]))
        rep = np.sqrt(np.maximum(0.0, rep * rep - excess))
    return rep


_RMSE_SIGNAL = {"rmse_ca50": "ca50", "rmse_imep": "imep"}


def run_metrics(
    traj: Trajectories, counts: F64 | None = None, level: float = 0.95
) -> tuple[dict[str, float], dict[str, list[float]], dict[str, F64]]:
    """(point estimates, BCa CIs, bootstrap replicates) of every `RUN_METRICS` entry."""
    r = traj.ca50.shape[0]
    ones = np.ones((1, r))
    point = {name: float(fn(traj, ones)[0]) for name, fn in RUN_METRICS.items()}
    if counts is None:
        return point, {}, {}
    jw = jackknife_weights(r) if r >= 3 else None
    boot, ci = {}, {}
    for name, fn in RUN_METRICS.items():
        boot[name] = bootstrap_replicates(name, traj, counts)
        jack = fn(traj, jw) if jw is not None else None
        ci[name] = bca_ci(point[name], boot[name], jack, level)
    return point, ci, boot


def solve_statistics(
    solve_time_s: F64,
    iterations: npt.NDArray[np.integer[Any]],
    success: npt.NDArray[np.bool_],
    fallback: npt.NDArray[np.bool_],
    slack_active: npt.NDArray[np.bool_],
    misfire: npt.NDArray[np.bool_],
) -> dict[str, Any]:
    """Solver and plant counts over all solves (any shapes; flattened)."""
    t = np.asarray(solve_time_s, dtype=np.float64).ravel()
    it = np.asarray(iterations).ravel()
    it = it[it >= 0]
    return {
        "solves": int(t.size),
        "solve_time_s": {
            "mean": float(np.mean(t)),
            "median": float(np.median(t)),
            "p95": float(np.percentile(t, 95)),
            "p99": float(np.percentile(t, 99)),
            "max": float(np.max(t)),
            "share_within_cycle": float(np.mean(t <= CYCLE_TIME_S)),
        },
        "iterations": {
            "mean": float(np.mean(it)) if it.size else None,
            "median": float(np.median(it)) if it.size else None,
        },
        "failures": int(np.sum(~np.asarray(success, dtype=bool))),
        "fallbacks": int(np.sum(np.asarray(fallback, dtype=bool))),
        "slack_active_share": float(np.mean(np.asarray(slack_active, dtype=bool))),
        "misfires": int(np.sum(np.asarray(misfire, dtype=bool))),
    }


#: The plan check's tolerances (docs/controllers.md): the OCP's objective within a relative
#: error of its Monte Carlo value or an absolute one, whichever is larger.
PLAN_TOLERANCES: tuple[tuple[float, float], ...] = ((0.10, 0.01), (0.25, 0.01))


def plan_check_statistics(
    ocp: F64, mc: F64, u_out: F64, u_out_mc: F64, min_weight: F64
) -> dict[str, Any] | None:
    """The distribution over checked cycles of the plan check (`plan_*` columns of the
    closed loop; NaN rows are cycles without a check): the OCP's objective and its Monte
    Carlo value, their absolute and relative differences (median, p95), the share of cycles
    within each tolerance of `PLAN_TOLERANCES` (key `within_<rel>_or_<abs>`), the share of
    the OCP's sample inputs outside the input box and the same share under the policy
    (median, p95), the smallest expectation weight. None if no cycle was checked."""
    o = np.asarray(ocp, dtype=np.float64).ravel()
    m = np.asarray(mc, dtype=np.float64).ravel()
    ok = np.isfinite(o) & np.isfinite(m)
    if not ok.any():
        return None
    o, m = o[ok], m[ok]
    err = np.abs(o - m)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = err / np.abs(m)

    def dist(x: F64) -> dict[str, float]:
        x = x[np.isfinite(x)]
        if not x.size:
            return {"median": float("nan"), "p95": float("nan")}
        return {"median": float(np.median(x)), "p95": float(np.percentile(x, 95))}

    out: dict[str, Any] = {
        "cycles": int(ok.sum()),
        "ocp_objective": dist(o),
        "mc_objective": dist(m),
        "abs_error": dist(err),
        "rel_error": dist(rel),
    }
    for r_tol, a_tol in PLAN_TOLERANCES:
        within = err <= np.maximum(r_tol * np.abs(m), a_tol)
        out[f"within_{r_tol:g}_or_{a_tol:g}"] = float(np.mean(within))
    uo = np.asarray(u_out, dtype=np.float64).ravel()[ok]
    um = np.asarray(u_out_mc, dtype=np.float64).ravel()[ok]
    out["u_out_share"] = dist(uo)
    out["u_out_share_mc"] = dist(um)
    out["min_weight"] = float(np.nanmin(np.asarray(min_weight, dtype=np.float64).ravel()[ok]))
    return out
