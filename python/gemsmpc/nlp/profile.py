"""Where a solve spends its time (`OcpController.set_profile(True)`, `gemsmpc bench --profile`).

A profiled `Controller.solve` returns `Solution.profile`, a dict of integer nanoseconds and
counts (the raw record); `split(profile)` turns it into the four parts of the solve, which
add up to its wall time exactly (they are differences of nested wall-clock intervals):

- `eval`: the NLP evaluations. Rust backend: the wall time of the Rust core calls made from
  the callbacks (`eval_f_g`, `eval_grad_jac`, `eval_hess`), `time.perf_counter_ns` around
  each call, so it includes PyO3's argument and result conversion; CasADi backend: CasADi's
  own time in its SX functions (`t_wall_nlp_*` of `solver.stats()`).
- `crossing`: the callbacks' time as CasADi reports it (`t_wall_nlp_*` and
  `t_wall_callback_fun` of `solver.stats()`, CasADi's wall clock around each oracle call)
  minus `eval`. Rust backend only (0 on the CasADi backend, except a deadline's iteration
  callback). Of it, `py_glue` is the time inside the Python callbacks' bodies
  (perf_counter_ns) outside the Rust calls (cache keys, copies, finiteness checks, output
  writes) and `dispatch` the rest: CasADi's oracle call and MX evaluation of f and g, SWIG's
  crossing into Python and back.
- `ipopt`: the `nlpsol` call (perf_counter_ns around `solver(**args)`) minus all the
  callbacks: IPOPT itself, MUMPS, CasADi's argument handling.
- `python`: the rest of `Controller.solve` (perf_counter_ns from its start to the returned
  Solution): per-solve Python work, split into `reference` (state check, reference parse,
  trim lookup; a trim solve when the reference is new, `trims_new` counts them),
  `before_solve` (Gaussian SMPC's covariance propagation), `parameters` (building them and
  `set_parameters` on the Rust NLP), `guess` (shift / reuse, retarget, guess repair, or the
  cold guess), `solver_glue` (the solver's own work outside `nlpsol`: bounds, argument
  arrays, `solver.stats()`, result arrays), `finish` (decoding the plan, the Solution) and
  `profiling` (the profile's own bookkeeping in the solver: reading the counters, the record;
  the laps' clock reads are in the items they separate).

Rust calls made outside IPOPT (`set_parameters`, the guess repair's sample propagation, the
decoding's samples) count in `python`. `cpu_ns` is the process CPU time
(`time.process_time_ns`) of the whole solve and of the `nlpsol` calls, beside their wall
times: under load the wall time includes time the process waited for a core.

Profiling only reads clocks and counters; it changes no number of the solve (tested:
`tests/test_bench_profile.py`). Off (the default), the only cost is a few `is None` tests
per solve.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

#: The four parts of a solve (`split`), in this order.
PARTS = ("eval", "crossing", "ipopt", "python")
#: The items of `python` (`Solution.profile["python_ns"]`).
PYTHON_ITEMS = ("reference", "before_solve", "parameters", "guess", "solver_glue", "finish",
                "profiling")


class Laps:
    """A stopwatch of named laps (perf_counter_ns), started at construction."""

    __slots__ = ("start", "start_cpu", "last", "laps")

    def __init__(self) -> None:
        self.start_cpu = time.process_time_ns()
        self.start = self.last = time.perf_counter_ns()
        self.laps: dict[str, int] = {}

    def lap(self, name: str) -> None:
        """Add the time since the previous lap (or the start) to lap `name`."""
        t = time.perf_counter_ns()
        self.laps[name] = self.laps.get(name, 0) + t - self.last
        self.last = t

    def record(self, solver: Mapping[str, Any] | None, trims_new: int) -> dict[str, Any]:
        """The controller's profile record: laps, totals, and the solver's record."""
        cpu = time.process_time_ns() - self.start_cpu
        laps = dict(self.laps)
        s = dict(solver or {})
        nlpsol = int(s.get("nlpsol_ns", 0))
        own = int(s.get("profiling_ns", 0))
        py = {k: int(laps.get(k, 0)) for k in PYTHON_ITEMS if k not in ("solver_glue", "profiling")}
        py["solver_glue"] = int(laps.get("solver", 0)) - nlpsol - own
        py["profiling"] = own
        return {
            "total_ns": int(self.last - self.start),
            "cpu_ns": int(cpu),
            "python_ns": py,
            "trims_new": int(trims_new),
            "solver": s,
        }


def merge(a: Mapping[str, Any] | None, b: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """Two solver records of one controller solve (a warm try and its cold retry) added up,
    key by key (nested dicts too)."""
    if a is None or b is None:
        return dict(b or a) if (a or b) else None
    out: dict[str, Any] = dict(a)
    for k, v in b.items():
        if isinstance(v, Mapping):
            out[k] = merge(out.get(k) or {}, v)
        else:
            out[k] = out.get(k, 0) + v
    return out


def split(profile: Mapping[str, Any]) -> dict[str, Any]:
    """The parts of one profiled solve in ns (`PARTS`, summing to `total`), the Python items,
    the crossing's `py_glue` / `dispatch`, call counts and iterations."""
    s = profile.get("solver") or {}
    cb_wall = s.get("cb_wall_ns", {})
    cb_total = int(sum(cb_wall.values()))
    nlpsol = int(s.get("nlpsol_ns", 0))
    total = int(profile["total_ns"])
    if s.get("backend") == "rust":
        ev = int(sum(s.get("rust_ns", {}).values()))
        py_cb = int(s.get("py_callback_ns", 0))
    else:  # CasADi's SX functions are the evaluations; a Python iteration callback crosses
        ev = int(sum(v for k, v in cb_wall.items() if k.startswith("nlp_")))
        py_cb = 0
    crossing = cb_total - ev
    parts = {
        "eval": ev,
        "crossing": crossing,
        "ipopt": nlpsol - cb_total,
        "python": total - nlpsol,
    }
    return {
        "total": total,
        "cpu": int(profile.get("cpu_ns", 0)),
        "nlpsol_cpu": int(s.get("nlpsol_cpu_ns", 0)),
        "nlpsol": nlpsol,
        "parts": parts,
        "crossing_items": {"py_glue": py_cb - ev if py_cb else 0,
                           "dispatch": cb_total - py_cb if py_cb else crossing},
        "python_items": dict(profile.get("python_ns", {})),
        "trims_new": int(profile.get("trims_new", 0)),
        "iterations": int(s.get("iterations", 0)),
        "nlpsol_calls": int(s.get("nlpsol_calls", 0)),
        "cb_calls": dict(s.get("cb_calls", {})),
        "rust_calls": dict(s.get("rust_calls", {})),
    }


def summarise(profiles: Iterable[Mapping[str, Any] | None]) -> dict[str, Any] | None:
    """The profile of a set of solves: `shares` of the four parts in the summed wall time
    (they sum to 1 up to float rounding), each part's median per solve [ms], the Python items'
    and the crossing items' shares of the total (and the Python items' medians [ms]), calls
    per IPOPT iteration (the callbacks as CasADi counts them, `nlp_*`; the Rust calls behind
    them), the process CPU time over the wall time, solves with a new trim (their trim solve
    is in `python`; `steady_shares`: the shares over the other solves, `steady_n` of them).
    None if no solve was profiled."""
    sp = [split(p) for p in profiles if p]
    if not sp:
        return None
    total = sum(x["total"] for x in sp)
    den = total if total > 0 else 1
    steady = [x for x in sp if x["trims_new"] == 0]
    den_s = sum(x["total"] for x in steady) or 1
    med = {k: float(np.median([x["parts"][k] for x in sp]) * 1e-6) for k in PARTS}
    iters = sum(x["iterations"] for x in sp)

    def per_iter(key: str) -> dict[str, float]:
        names = sorted({n for x in sp for n in x[key]})
        d = {n: sum(x[key].get(n, 0) for x in sp) / iters for n in names} if iters else {}
        if d:
            d["total"] = sum(d.values())
        return d

    nlpsol = sum(x["nlpsol"] for x in sp)
    return {
        "n": len(sp),
        "clock": "wall (perf_counter_ns; CasADi's t_wall_* for the callbacks)",
        "total_ms_median": float(np.median([x["total"] for x in sp]) * 1e-6),
        "shares": {k: sum(x["parts"][k] for x in sp) / den for k in PARTS},
        "ms_median": med,
        "crossing_shares": {k: sum(x["crossing_items"][k] for x in sp) / den
                            for k in ("py_glue", "dispatch")},
        "python_shares": {k: sum(x["python_items"].get(k, 0) for x in sp) / den
                          for k in PYTHON_ITEMS},
        "python_ms_median": {k: float(np.median([x["python_items"].get(k, 0) for x in sp]) * 1e-6)
                             for k in PYTHON_ITEMS},
        "iterations": iters,
        "nlpsol_calls": sum(x["nlpsol_calls"] for x in sp),
        "callbacks_per_iteration": per_iter("cb_calls"),
        "rust_calls_per_iteration": per_iter("rust_calls"),
        "cpu_over_wall": sum(x["cpu"] for x in sp) / den,
        "nlpsol_cpu_over_wall": (sum(x["nlpsol_cpu"] for x in sp) / nlpsol) if nlpsol else 0.0,
        "trims_new": sum(x["trims_new"] for x in sp),
        "steady_n": len(steady),
        "steady_shares": {k: sum(x["parts"][k] for x in steady) / den_s for k in PARTS},
    }
