"""One closed-loop run: receding horizon, common random numbers, one record per cycle.

Cycle k: the controller sees the measured state x_k (the previous cycle's outcome) and the
reference r_k, returns u0; u0 (clipped to the box) is applied, and the plant gives x_{k+1}
from x_k, u_k and run r's noise w_k. Row k of the record holds x_k (`<state>_meas`), r_k
(`ref_<tracked state>`), u_k (the input names) and the outcome x_{k+1} (the state names):
the metrics compare the outcome of cycle k with the reference of cycle k.

The columns come from the system (`run_columns`); `COLUMNS` are the default system's.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from gemsmpc.controllers.base import Controller
from gemsmpc.controllers.trim import prime_trims
from gemsmpc.experiments.protocol import (
    StudySettings,
    plan_check_cycle,
    plan_check_entropy,
    run_draw,
    run_noise,
)
from gemsmpc.plant.interface import Plant, plant_failed
from gemsmpc.system import System, load_system

F64 = npt.NDArray[np.float64]

#: The column of the failure flag of a system without a `[failure]` rule (always False
#: unless its plant has `failed`).
FAILED_COLUMN = "failed"

#: The columns before the system's own: the record's key.
KEY_COLUMNS: dict[str, str] = {"controller": "str", "run": "int32", "cycle": "int32"}

#: The solver columns after the system's own, in file order, with their numpy dtype.
SOLVER_COLUMNS: dict[str, str] = {
    "solve_time_s": "float64",  # wall time of controller.solve, measured by the study
    "solver_time_s": "float64",  # the controller's own wall_time_s (NaN if not reported)
    "iterations": "int32",  # solver iterations (-1 if not reported)
    "status": "str",  # solver status text
    "success": "bool",  # the solver reported success
    "fallback": "bool",  # the applied input is not the solver's optimum (fallback/failure)
    "slack_max": "float64",  # largest slack value of the solution (0 if none)
    "slack_active": "bool",  # slack_max > settings.slack_tol
    # Plan check of the sample controllers (NaN for the others, failed solves, or when off):
    # the OCP's objective without the slack penalty and its Monte Carlo evaluation
    # (normalised units), the share of the OCP's sample inputs outside the input box, the
    # same share under the policy (Monte Carlo), the smallest expectation weight.
    "plan_objective": "float64",
    "plan_objective_mc": "float64",
    "plan_u_out": "float64",
    "plan_u_out_mc": "float64",
    "plan_min_weight": "float64",
}

#: Columns that are wall-clock measurements: they differ between repeated runs.
TIMING_COLUMNS: tuple[str, ...] = ("solve_time_s", "solver_time_s")


def failure_column(system: System) -> str:
    """The name of the failure flag's column: the `[failure]` name, else `FAILED_COLUMN`."""
    return system.failure.name if system.failure is not None else FAILED_COLUMN


def noise_columns(system: System) -> tuple[str, ...]:
    """`w1`..`w<noise_dim>`: the noise draw w_k (common to all controllers)."""
    return tuple(f"w{i + 1}" for i in range(system.noise_dim))


def run_columns(system: System | None = None) -> dict[str, str]:
    """Per-cycle columns of a run record of `system` (default: the default system), in file
    order, with their numpy dtype: controller, run, cycle; `<state>_meas` per state (x_k,
    what the controller saw); `ref_<tracked>` per tracked state (r_k); the inputs (the
    applied u_k); the states (the outcome x_{k+1}); the failure flag; `w1`..`w<noise_dim>`;
    then `SOLVER_COLUMNS`. Units: the system's.

    # Errors
    ValueError (one line) if a name of the system collides with another column.
    """
    system = load_system(system)
    cols: dict[str, str] = dict(KEY_COLUMNS)
    names = [
        *(f"{s}_meas" for s in system.state_names),
        *(f"ref_{t}" for t in system.reference.tracked),
        *system.input_names,
        *system.state_names,
    ]
    kinds = ["float64"] * len(names) + ["bool"] + ["float64"] * system.noise_dim
    names += [failure_column(system), *noise_columns(system)]
    for name, kind in [*zip(names, kinds, strict=True), *SOLVER_COLUMNS.items()]:
        if name in cols:
            raise ValueError(f"system {system.name!r}: the run-file column {name!r} occurs "
                             "twice (a state, input or failure name collides with another "
                             "column; rename it in the system file)")
        cols[name] = kind
    return cols


def __getattr__(name: str) -> Any:
    # `COLUMNS`: the default system's columns, for callers from before systems existed
    if name == "COLUMNS":
        return run_columns(None)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def simulate_run(
    controller: Controller,
    plant: Plant,
    settings: StudySettings,
    run: int,
    x0: F64,
    u_start: F64,
    controller_name: str,
    on_solve: Callable[[int, Any], None] | None = None,
    *,
    system: System | None = None,
) -> dict[str, npt.NDArray[Any]]:
    """Simulate run `run` of one controller; returns the columns of `run_columns(system)`
    (length cycles).

    The controller is `reset()` first, so a reused controller gives the same run as a fresh
    one, and its trims of the run's references are solved before cycle 0 (`prime_trims`:
    no cycle's `solve_time_s` holds a trim solve; the trims do not depend on when they are
    solved, so the run is the same). A solve that raises, or returns a non-finite u0,
    applies the previous input (the start input at cycle 0) and is recorded as failed with
    `fallback` set.
    `on_solve(k, result)` sees each cycle's solve result (None when the solve raised).
    With `settings.plan_check_draws` > 0, a controller with `check_last_plan` (the sample
    controllers) has each successful plan checked (the `plan_*` columns; on the cycles of
    `plan_check_cycle`, NaN on the others); the check runs
    after the solve's timing and draws from its own stream. `system` (default: the
    settings' system) gives the columns, the input box and the failure rule
    (`plant_failed`); x0 (n_x,), u_start (n_u,) in its units. A plant with a
    `begin_run(w)` method gets the run's own draw `run_draw(seed, run, noise_dim)` before the
    first cycle (a plant whose parameters are drawn once per run holds them from it).
    """
    sys_ = settings.system if system is None else load_system(system)
    d = sys_.dims
    n = settings.cycles
    ref = settings.reference()
    w = run_noise(settings.seed, run, n, sys_.noise_dim)
    out: dict[str, npt.NDArray[Any]] = {
        k: np.empty(n, dtype=object if t == "str" else t) for k, t in run_columns(sys_).items()
    }
    meas = [out[f"{s}_meas"] for s in sys_.state_names]
    refs = [out[f"ref_{t}"] for t in sys_.reference.tracked]
    inputs = [out[u] for u in sys_.input_names]
    outcome = [out[s] for s in sys_.state_names]
    noise = [out[c] for c in noise_columns(sys_)]
    failed_col = out[failure_column(sys_)]
    u_low, u_high = sys_.u_low, sys_.u_high
    controller.reset()
    # every trim of the run's schedule before its first cycle: no solve's time holds one
    prime_trims(controller, ref)
    begin_run = getattr(plant, "begin_run", None)
    if callable(begin_run):
        begin_run(run_draw(settings.seed, run, sys_.noise_dim))
    x = np.asarray(x0, dtype=np.float64).copy()
    if x.shape != (d.n_x,):
        raise ValueError(f"x0: expected shape ({d.n_x},) = (n_x,) of system {sys_.name!r}, "
                         f"got {x.shape}")
    u_prev = np.clip(np.asarray(u_start, dtype=np.float64), u_low, u_high)
    if u_prev.shape != (d.n_u,):
        raise ValueError(f"u_start: expected shape ({d.n_u},) = (n_u,) of system "
                         f"{sys_.name!r}, got {u_prev.shape}")
    for k in range(n):
        t0 = time.perf_counter()
        try:
            sol = controller.solve(x.copy(), ref[k].copy())
            err = None
        except Exception as exc:  # recorded as a failure; the study goes on
            sol, err = None, exc
        dt = time.perf_counter() - t0
        if on_solve is not None:
            on_solve(k, sol)
        check = None
        checker = getattr(controller, "check_last_plan", None)
        ok = sol is not None and sol.success and sol.fallback is None
        if checker is not None and ok and plan_check_cycle(settings, run, k):
            entropy = plan_check_entropy(settings.seed, run, k)
            check = checker(settings.plan_check_draws, np.random.SeedSequence(entropy))

        if sol is None:
            u_sol = None
            status = f"exception: {type(err).__name__}: {err}"
            success, fallback = False, True
            iters, solver_t, slack_max = -1, math.nan, 0.0
        else:
            u_sol = np.asarray(sol.u0, dtype=np.float64).reshape(-1)
            status = str(sol.status)
            success = bool(sol.success)
            fallback = sol.fallback is not None
            iters = int(sol.iterations)
            solver_t = float(sol.wall_time)
            slack = np.asarray(sol.slacks, dtype=float)
            slack_max = float(np.max(np.abs(slack))) if slack.size else 0.0
            if u_sol.shape != (d.n_u,) or not np.all(np.isfinite(u_sol)):
                u_sol, success, fallback = None, False, True
                status = f"non-finite or mis-shaped u0; {status}"
        u = u_prev if u_sol is None else np.clip(u_sol, u_low, u_high)
        x_next = np.asarray(plant.step(x, u, w[k]), dtype=np.float64)
        if x_next.shape != (d.n_x,):
            raise ValueError(f"plant.step returned shape {x_next.shape}, expected "
                             f"({d.n_x},) = (n_x,) of system {sys_.name!r}")
        failed = plant_failed(sys_, plant, x_next)

        out["controller"][k] = controller_name
        out["run"][k] = run
        out["cycle"][k] = k
        for col, v in zip(meas, x, strict=True):
            col[k] = v
        for col, v in zip(refs, ref[k], strict=True):
            col[k] = v
        for col, v in zip(inputs, u, strict=True):
            col[k] = v
        for col, v in zip(outcome, x_next, strict=True):
            col[k] = v
        failed_col[k] = failed
        for col, v in zip(noise, w[k], strict=True):
            col[k] = v
        out["solve_time_s"][k] = dt
        out["solver_time_s"][k] = solver_t
        out["iterations"][k] = iters
        out["status"][k] = status
        out["success"][k] = success
        out["fallback"][k] = fallback
        out["slack_max"][k] = slack_max
        out["slack_active"][k] = slack_max > settings.slack_tol
        nan = math.nan
        out["plan_objective"][k] = nan if check is None else check.ocp_objective
        out["plan_objective_mc"][k] = nan if check is None else check.mc_objective
        out["plan_u_out"][k] = nan if check is None else check.u_out_share
        out["plan_u_out_mc"][k] = nan if check is None else check.mc_u_out_share
        out["plan_min_weight"][k] = nan if check is None else check.min_weight
        x = x_next
        u_prev = u
    return out
