"""The study's metrics, defined once, with bootstrap confidence intervals over runs.

Trajectories are (R, K) arrays: R runs × K cycles, physical units, row r = run r, column k =
the outcome of cycle k (`closed_loop`). Every run metric is written as a function of a
run-weight matrix C (B, R): row b gives how often each run enters resample b. The point
estimate is C = ones((1, R)); a bootstrap resample over runs is a row of multinomial counts.
So the point estimate and its bootstrap use the same formula, and pairing two controllers is
using the same C for both.

The metrics of a system (`run_metric_functions`; all over the pooled run × cycle values
unless said otherwise), for every tracked state t, then the system's declared metrics, then
per state:
- `<t>_variance`: sample variance (ddof = 1) of all R·K values of t about their grand mean.
- `<t>_variance_across_runs`: mean over cycles of the across-run variance (ddof = 1) at
  each cycle (the spread between runs only, without the mean trajectory's movement).
- declared metrics (`[[metric]]` of the system file): `share_ge` / `share_le`, the fraction
  (0–1) of values of their state ≥ / ≤ their threshold (`share_<state>_ge_<threshold>`);
  `mean_excess`, the mean of max(0, y − threshold) over all values (the time-average
  excess, 0 for a run that never crosses); `max_excess`, the mean over runs of each run's
  largest excess max_k max(0, y_k − threshold) (the expected worst excess of one run);
  `input_effort`, the mean over runs and steps k = 1..K−1 of
  Σ_j ((u_j,k − u_j,k−1) / span_j)² (input moves in units of the input box; the first
  cycle has no predecessor in the trajectories and is left out; NaN for K = 1). All three
  are linear in the run weights, like the shares: their bootstrap replicates need no
  correction.
- `rmse_<t>`: RMSE over cycles of the run-mean trajectory of t against its reference.
- `violation_<state>`: the fraction of values of every state outside its constraint box
  (the chance constraints of the OCPs bound this share per state).
A metric is computed when the trajectories hold its state (and, for the RMSE, its
reference).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from gemsmpc.system import System, load_system

F64 = npt.NDArray[np.float64]

#: The default real-time budget of a solve [s] (`solve_statistics`' `share_within_cycle`;
#: a system file has no sampling time): one cycle of the shipped engine at 1,500 rpm.
CYCLE_TIME_S = 0.08


class Trajectories:
    """One controller's outcome trajectories: per state name (R, K) arrays, per tracked
    state its reference (K,), optionally per input name the applied inputs (R, K)
    (physical units; the `input_effort` metric needs them).

    `Trajectories(states={name: (R, K)}, refs={tracked name: (K,)}, inputs={name: (R, K)})`;
    the old form
    `Trajectories(y_1, ..., ref_1, ...)` (or by keyword) takes the default system's tracked
    states and their references, in order. Attributes: `t.<state>` is `states[<state>]`,
    `t.ref_<state>` is `refs[<state>]`.
    """

    __slots__ = ("inputs", "refs", "states")

    def __init__(
        self,
        *legacy: F64,
        states: Mapping[str, F64] | None = None,
        refs: Mapping[str, F64] | None = None,
        inputs: Mapping[str, F64] | None = None,
        **legacy_named: F64,
    ) -> None:
        if legacy or legacy_named:
            if states is not None or refs is not None:
                raise TypeError("Trajectories: give states/refs or the old four arrays")
            tracked = load_system(None).reference.tracked
            names = [*tracked, *(f"ref_{t}" for t in tracked)]
            if len(legacy) > len(names):
                raise TypeError(f"Trajectories: at most {len(names)} arrays ({', '.join(names)})")
            given = dict(zip(names, legacy, strict=False))
            for k, v in legacy_named.items():
                if k not in names or k in given:
                    raise TypeError(f"Trajectories: unexpected or repeated argument {k!r}")
                given[k] = v
            missing = [n for n in names if n not in given]
            if missing:
                raise TypeError(f"Trajectories: missing {', '.join(missing)}")
            states = {t: given[t] for t in tracked}
            refs = {t: given[f"ref_{t}"] for t in tracked}
        if not states:
            raise ValueError("trajectories need at least one state")
        st = {k: np.asarray(v) for k, v in states.items()}
        rf = {k: np.asarray(v) for k, v in (refs or {}).items()}
        shapes = {v.shape for v in st.values()}
        first = next(iter(st.values()))
        if first.ndim != 2 or len(shapes) != 1:
            raise ValueError(
                f"{', '.join(st)} must be (runs, cycles) of one shape, got "
                f"{' and '.join(str(v.shape) for v in st.values())}"
            )
        k = first.shape[1]
        for name, r in rf.items():
            if r.shape != (k,):
                raise ValueError(f"references must be ({k},), got {r.shape} for {name}")
        if first.shape[0] < 1 or k < 1:
            raise ValueError("trajectories need at least one run and one cycle")
        ins = {k_: np.asarray(v) for k_, v in (inputs or {}).items()}
        for name, v in ins.items():
            if v.shape != first.shape:
                raise ValueError(f"inputs must be {first.shape} like the states, got "
                                 f"{v.shape} for {name}")
        object.__setattr__(self, "states", st)
        object.__setattr__(self, "refs", rf)
        object.__setattr__(self, "inputs", ins)

    def __getattr__(self, name: str) -> F64:
        states = object.__getattribute__(self, "states")
        if name in states:
            return states[name]  # type: ignore[no-any-return]
        refs = object.__getattribute__(self, "refs")
        if name.startswith("ref_") and name[4:] in refs:
            return refs[name[4:]]  # type: ignore[no-any-return]
        raise AttributeError(f"Trajectories has no state or reference {name!r} (states: "
                             f"{', '.join(states)}; references: {', '.join(refs)})")

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError("Trajectories is read-only")

    @property
    def n_runs(self) -> int:
        return int(next(iter(self.states.values())).shape[0])

    @property
    def n_cycles(self) -> int:
        return int(next(iter(self.states.values())).shape[1])

    def subset(self, rows: list[int] | slice, cycles: slice | None = None) -> Trajectories:
        """The trajectories of runs `rows` (and cycles `cycles`)."""
        c = slice(None) if cycles is None else cycles
        return Trajectories(states={k: v[rows][:, c] for k, v in self.states.items()},
                            refs={k: v[c] for k, v in self.refs.items()},
                            inputs={k: v[rows][:, c] for k, v in self.inputs.items()})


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


def share_outside(y: F64, low: float, high: float, c: npt.ArrayLike | None = None) -> F64:
    """(B,) fraction of run × cycle values outside [low, high] (strictly; weighted runs)."""
    r, k = y.shape
    c = _weights(np.ones(r) if c is None else c, r)
    return (c @ np.sum((y < low) | (y > high), axis=1)) / (c.sum(axis=1) * k)


def mean_excess(y: F64, threshold: float, c: npt.ArrayLike | None = None) -> F64:
    """(B,) mean of max(0, y − threshold) over all run × cycle values (weighted runs)."""
    r, k = y.shape
    c = _weights(np.ones(r) if c is None else c, r)
    return (c @ np.sum(np.maximum(0.0, y - threshold), axis=1)) / (c.sum(axis=1) * k)


def max_excess(y: F64, threshold: float, c: npt.ArrayLike | None = None) -> F64:
    """(B,) weighted mean over runs of each run's largest excess max_k max(0, y − threshold)."""
    r, _ = y.shape
    c = _weights(np.ones(r) if c is None else c, r)
    return (c @ np.max(np.maximum(0.0, y - threshold), axis=1)) / c.sum(axis=1)


def input_effort(u: list[F64], span: list[float], c: npt.ArrayLike | None = None) -> F64:
    """(B,) mean over runs and steps k = 1..K−1 of Σ_j ((u_j,k − u_j,k−1) / span_j)² for
    the inputs u (each (R, K)) with box spans `span` (weighted runs; NaN for K = 1)."""
    r, k = u[0].shape
    c = _weights(np.ones(r) if c is None else c, r)
    if k < 2:
        return np.full(c.shape[0], np.nan)
    per_run = sum(np.sum((np.diff(uj, axis=1) / sj) ** 2, axis=1)
                  for uj, sj in zip(u, span, strict=True))
    return (c @ per_run) / (c.sum(axis=1) * (k - 1))


def rmse_of_mean(y: F64, ref: F64, c: npt.ArrayLike | None = None) -> F64:
    """(B,) RMSE over cycles of the (weighted) run-mean trajectory against ref (K,)."""
    r, _ = y.shape
    c = _weights(np.ones(r) if c is None else c, r)
    mean = (c @ y) / c.sum(axis=1)[:, None]
    return np.sqrt(np.mean((mean - ref[None, :]) ** 2, axis=1))


MetricFn = Callable[[Trajectories, F64], F64]


@dataclass(frozen=True)
class RunMetric:
    """One run metric: `name`, `kind` (variance, across_runs, share_ge, share_le,
    mean_excess, max_excess, input_effort, rmse, violation), the `state` it reads ("" for
    input_effort, which reads `inputs`), its threshold or box, and
    `fn(traj, C (B, R)) -> (B,)`."""

    name: str
    kind: str
    state: str
    fn: MetricFn
    low: float = float("nan")
    high: float = float("nan")
    inputs: tuple[str, ...] = ()


def _variance(s: str) -> MetricFn:
    return lambda t, c: pooled_variance(t.states[s], c)


def _across(s: str) -> MetricFn:
    return lambda t, c: across_run_variance(t.states[s], c)


def _share(kind: str, s: str, threshold: float) -> MetricFn:
    fn = {"share_ge": share_ge, "share_le": share_le, "mean_excess": mean_excess,
          "max_excess": max_excess}[kind]
    return lambda t, c: fn(t.states[s], threshold, c)


def _effort(names: tuple[str, ...], span: list[float]) -> MetricFn:
    return lambda t, c: input_effort([t.inputs[n] for n in names], span, c)


def _rmse(s: str) -> MetricFn:
    return lambda t, c: rmse_of_mean(t.states[s], t.refs[s], c)


def _violation(s: str, low: float, high: float) -> MetricFn:
    return lambda t, c: share_outside(t.states[s], low, high, c)


def run_metric_list(system: System | None = None) -> list[RunMetric]:
    """The run metrics of `system` (default: the virtual engine), in summary order (module
    doc)."""
    system = load_system(system)
    out: list[RunMetric] = []
    tracked = system.reference.tracked
    for t in tracked:
        out.append(RunMetric(f"{t}_variance", "variance", t, _variance(t)))
        out.append(RunMetric(f"{t}_variance_across_runs", "across_runs", t, _across(t)))
    for m in system.metrics:
        if m.kind == "input_effort":
            names = tuple(u.name for u in system.inputs)
            span = [u.high - u.low for u in system.inputs]
            out.append(RunMetric(m.name, m.kind, "", _effort(names, span), inputs=names))
            continue
        assert m.threshold is not None
        out.append(RunMetric(m.name, m.kind, m.state, _share(m.kind, m.state, m.threshold),
                             low=m.threshold, high=m.threshold))
    for t in tracked:
        out.append(RunMetric(f"rmse_{t}", "rmse", t, _rmse(t)))
    for s in system.states:
        out.append(RunMetric(f"violation_{s.name}", "violation", s.name,
                             _violation(s.name, s.low, s.high), low=s.low, high=s.high))
    names = [m.name for m in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"system {system.name!r}: the metric name(s) {', '.join(dup)} occur "
                         "twice (a declared metric collides with a metric of the study)")
    return out


def run_metric_functions(system: System | None = None) -> dict[str, MetricFn]:
    """name -> f(trajectories, C (B, R)) -> (B,) of every run metric of `system`."""
    return {m.name: m.fn for m in run_metric_list(system)}


def _applicable(metrics: list[RunMetric], traj: Trajectories) -> list[RunMetric]:
    def holds(m: RunMetric) -> bool:
        if m.kind == "input_effort":
            return all(n in traj.inputs for n in m.inputs)
        return m.state in traj.states and (m.kind != "rmse" or m.state in traj.refs)

    return [m for m in metrics if holds(m)]


def __getattr__(name: str) -> Any:
    # the default system's metric functions, for callers from before systems
    if name == "RUN_METRICS":
        return run_metric_functions(None)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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


def bootstrap_replicates(
    name: str, traj: Trajectories, counts: F64, system: System | None = None
) -> F64:
    """(B,) bootstrap replicates of metric `name` (of `system`, default the virtual engine)
    for resample counts (B, R).

    The across-run variance is rescaled by R/(R − 1) (the bootstrap expectation of a
    ddof = 1 variance of R resampled runs is (R − 1)/R of it). For the RMSE metrics each
    replicate is sqrt(max(0, rmse*² − excess)) with the excess of `rmse_resampling_excess`:
    without it every replicate lies above the estimate (the bootstrap counts the noise floor
    twice) and the interval misses the estimate. The CI then covers the RMSE a study with R
    runs gives in expectation (noise floor included, as in the paper's definition); it is
    conservative when that floor dominates.
    """
    metric = {m.name: m for m in run_metric_list(system)}.get(name)
    if metric is None:
        raise ValueError(f"unknown metric {name!r}")
    return _replicates(metric, traj, counts)


def _replicates(metric: RunMetric, traj: Trajectories, counts: F64) -> F64:
    rep = metric.fn(traj, counts)
    if metric.kind == "across_runs":
        # E*[s*²] = (R − 1)/R · s² for the ddof = 1 variance of R resampled runs.
        r = traj.n_runs
        rep = rep * r / (r - 1.0) if r > 1 else rep
    if metric.kind == "rmse":
        excess = rmse_resampling_excess(traj.states[metric.state])
        rep = np.sqrt(np.maximum(0.0, rep * rep - excess))
    return rep


def run_metrics(
    traj: Trajectories,
    counts: F64 | None = None,
    level: float = 0.95,
    system: System | None = None,
) -> tuple[dict[str, float], dict[str, list[float]], dict[str, F64]]:
    """(point estimates, BCa CIs, bootstrap replicates) of every run metric of `system`
    (default: the virtual engine) whose state the trajectories hold."""
    metrics = _applicable(run_metric_list(system), traj)
    r = traj.n_runs
    ones = np.ones((1, r))
    point = {m.name: float(m.fn(traj, ones)[0]) for m in metrics}
    if counts is None:
        return point, {}, {}
    jw = jackknife_weights(r) if r >= 3 else None
    boot, ci = {}, {}
    for m in metrics:
        boot[m.name] = _replicates(m, traj, counts)
        jack = m.fn(traj, jw) if jw is not None else None
        ci[m.name] = bca_ci(point[m.name], boot[m.name], jack, level)
    return point, ci, boot


def solve_statistics(
    solve_time_s: F64,
    iterations: npt.NDArray[np.integer[Any]],
    success: npt.NDArray[np.bool_],
    fallback: npt.NDArray[np.bool_],
    slack_active: npt.NDArray[np.bool_],
    failed: npt.NDArray[np.bool_],
    *,
    count_key: str | None = None,
    cycle_time_s: float | None = CYCLE_TIME_S,
) -> dict[str, Any]:
    """Solver and plant counts over all solves (any shapes; flattened). `failed`: the
    plant's failure flag per cycle, counted under `count_key` (default: the default
    system's `failure_count_key`); `cycle_time_s`: the real-time budget of a solve [s] for
    `share_within_cycle` (None: not computed)."""
    if count_key is None:
        count_key = failure_count_key(None)
    t = np.asarray(solve_time_s, dtype=np.float64).ravel()
    it = np.asarray(iterations).ravel()
    it = it[it >= 0]
    times: dict[str, float] = {
        "mean": float(np.mean(t)),
        "median": float(np.median(t)),
        "p95": float(np.percentile(t, 95)),
        "p99": float(np.percentile(t, 99)),
        "max": float(np.max(t)),
    }
    if cycle_time_s is not None:
        times["share_within_cycle"] = float(np.mean(t <= cycle_time_s))
    return {
        "solves": int(t.size),
        "solve_time_s": times,
        "iterations": {
            "mean": float(np.mean(it)) if it.size else None,
            "median": float(np.median(it)) if it.size else None,
        },
        "failures": int(np.sum(~np.asarray(success, dtype=bool))),
        "fallbacks": int(np.sum(np.asarray(fallback, dtype=bool))),
        "slack_active_share": float(np.mean(np.asarray(slack_active, dtype=bool))),
        count_key: int(np.sum(np.asarray(failed, dtype=bool))),
    }


#: Keys of a controller's summary entry besides the run metrics (a failure count must not
#: take one of them).
SUMMARY_KEYS = ("runs", "cycles", "solves", "solve_time_s", "iterations", "failures",
                "fallbacks", "slack_active_share", "plan_check", "guard_fallbacks",
                "solve_time_s_policy", "per_segment")


def failure_count_key(system: System | None = None) -> str:
    """The summary key of the failure count of `system`: its `failure.count_metric`, else
    `failed_cycles`.

    # Errors
    ValueError (one line) if it collides with another key of a summary entry."""
    system = load_system(system)
    key = system.failure.count_metric if system.failure is not None else "failed_cycles"
    taken = {*SUMMARY_KEYS, *(m.name for m in run_metric_list(system))}
    if key in taken:
        raise ValueError(f"system {system.name!r}: failure.count_metric {key!r} collides with "
                         "another key of the study summary; choose another name")
    return key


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
