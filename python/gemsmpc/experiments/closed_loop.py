"""One closed-loop run: receding horizon, common random numbers, one record per cycle.

Cycle k: the controller sees the measured state x_k (the previous cycle's combustion) and
the reference r_k, returns u0; u0 (clipped to the box) is applied, and the plant gives
x_{k+1} = f(x_k, u_k) + r(x_k, w_k) with run r's noise w_k. Row k of the record holds
x_k (`*_meas`), r_k, u_k and the outcome x_{k+1} (`ca50`, `imep`, `dpmax`): the metrics
compare the outcome of cycle k with the reference of cycle k.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from gemsmpc.controllers.base import Controller
from gemsmpc.experiments.protocol import StudySettings, plan_check_entropy, run_noise
from gemsmpc.plant.interface import Plant, plant_failed
from gemsmpc.system import System, load_system

F64 = npt.NDArray[np.float64]

#: Per-cycle columns of a run record, in file order, with their numpy dtype.
COLUMNS: dict[str, str] = {
    "controller": "str",
    "run": "int32",
    "cycle": "int32",
    "ca50_meas": "float64",  # x_k [°CA], what the controller saw
    "imep_meas": "float64",  # [bar]
    "dpmax_meas": "float64",  # [bar/°CA]
    "ref_ca50": "float64",  # r_k [°CA]
    "ref_imep": "float64",  # [bar]
    "nvo": "float64",  # applied u_k [°CA]
    "tf": "float64",  # [ms]
    "tw": "float64",  # [ms]
    "ca50": "float64",  # outcome x_{k+1} [°CA]
    "imep": "float64",  # [bar]
    "dpmax": "float64",  # [bar/°CA]
    "misfire": "bool",  # the plant's misfire flag for this cycle
    "w1": "float64",  # the noise draw w_k (common to all controllers)
    "w2": "float64",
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
    """Simulate run `run` of one controller; returns the columns of `COLUMNS` (length cycles).

    The controller is `reset()` first, so a reused controller gives the same run as a fresh
    one. A solve that raises, or returns a non-finite u0, applies the previous input (the
    start input at cycle 0) and is recorded as failed with `fallback` set.
    `on_solve(k, result)` sees each cycle's solve result (None when the solve raised).
    With `settings.plan_check_draws` > 0, a controller with `check_last_plan` (the sample
    controllers) has each successful plan checked (the `plan_*` columns); the check runs
    after the solve's timing and draws from its own stream. `system` (default: the system
    `settings.plant` names) gives the input box and the failure rule (`plant_failed`).
    """
    n = settings.cycles
    ref = settings.reference()
    w = run_noise(settings.seed, run, n)
    out: dict[str, npt.NDArray[Any]] = {
        k: np.empty(n, dtype=object if t == "str" else t) for k, t in COLUMNS.items()
    }
    sys_ = load_system(settings.plant if system is None else system)
    u_low, u_high = sys_.u_low, sys_.u_high
    controller.reset()
    x = np.asarray(x0, dtype=np.float64).copy()
    u_prev = np.clip(np.asarray(u_start, dtype=np.float64), u_low, u_high)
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
        if settings.plan_check_draws > 0 and checker is not None and ok:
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
            if u_sol.shape != (3,) or not np.all(np.isfinite(u_sol)):
                u_sol, success, fallback = None, False, True
                status = f"non-finite or mis-shaped u0; {status}"
        u = u_prev if u_sol is None else np.clip(u_sol, u_low, u_high)
        x_next = np.asarray(plant.step(x, u, w[k]), dtype=np.float64)
        misfire = plant_failed(sys_, plant, x_next)

        out["controller"][k] = controller_name
        out["run"][k] = run
        out["cycle"][k] = k
        out["ca50_meas"][k], out["imep_meas"][k], out["dpmax_meas"][k] = x
        out["ref_ca50"][k], out["ref_imep"][k] = ref[k]
        out["nvo"][k], out["tf"][k], out["tw"][k] = u
        out["ca50"][k], out["imep"][k], out["dpmax"][k] = x_next
        out["misfire"][k] = misfire
        out["w1"][k], out["w2"][k] = w[k]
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
