"""The plans of one cycle of a study, for the report's figure of predicted distributions.

The study files hold what happened, not what the controllers planned. `replay_plans` rebuilds
each model controller of the study (its models and options) and replays run 0 of its closed
loop up to one cycle (the loop is deterministic: the same plant noise, the same warm starts),
which gives that cycle's `Solution` with its predicted samples, and for the sample
controllers a Monte Carlo cloud of the same policy (the plan check's draws).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from gemsmpc.controllers.base import Solution
from gemsmpc.controllers.table import build_controller, entry
from gemsmpc.experiments.closed_loop import simulate_run
from gemsmpc.experiments.protocol import StudySettings, plan_check_entropy
from gemsmpc.experiments.start import start_state

F64 = npt.NDArray[np.float64]

#: Monte Carlo draws kept per step for the figure's cloud.
CLOUD_DRAWS = 2000


@dataclass
class CyclePlan:
    """One controller's plan at the replayed cycle: its `Solution` (physical units), the
    Monte Carlo samples of x_1..x_N under the same policy (physical, (CLOUD_DRAWS, n_x) each;
    empty for NMPC and Gaussian SMPC), and whether the replay met the recorded state."""

    solution: Solution
    mc_samples: tuple[F64, ...]
    state_matches: bool


def replay_cycle(settings: StudySettings) -> int:
    """The cycle the figure shows: the middle of the second reference segment, or of the
    first when the study has one, or the last cycle of a shorter study."""
    segments = settings.segments()
    lo, hi = segments[1] if len(segments) > 1 else segments[0]
    if len(segments) > 1 and hi == settings.cycles - 1:
        # the last segment runs to the end: its length is that of the one before
        hi = min(hi, lo + (segments[0][1] - segments[0][0]))
    return min(settings.cycles - 1, lo + (hi - lo + 1) // 2)


def replay_plans(
    settings: StudySettings,
    models_dir: str | Path,
    recorded: dict[str, F64] | None = None,
    cycle: int | None = None,
) -> dict[str, CyclePlan]:
    """The plans of cycle `cycle` (default `replay_cycle`) of run 0, per model controller of
    the study that plans (not a learned policy, `gem-policy`: its decisions hold no
    predicted trajectory). `recorded[name]` (cycles, n_x): the recorded measured states of
    run 0, to check the replay against (a mismatch is reported in `state_matches`, not an
    error)."""
    from gemsmpc.models import load_models

    k = replay_cycle(settings) if cycle is None else int(cycle)
    short = dataclasses.replace(settings, cycles=k + 1, plan_check_draws=0)
    models = load_models(Path(models_dir))
    system = settings.system
    plant = system.make_plant()
    x0, u_start = start_state(system, plant, settings.start, settings.reference()[0])
    out: dict[str, CyclePlan] = {}
    for name in settings.controllers:
        if not entry(name).needs_models:
            continue
        ctrl: Any = build_controller(name, plant, models, settings.controller_config,
                                     system=system)
        got: dict[str, Any] = {}

        def on_solve(j: int, sol: Any, got: dict[str, Any] = got, ctrl: Any = ctrl) -> None:
            if j == k and sol is not None:
                got["sol"] = sol
                checker = getattr(ctrl, "check_last_plan", None)
                if checker is not None:
                    seed = np.random.SeedSequence(plan_check_entropy(settings.seed, 0, j))
                    got["check"] = checker(CLOUD_DRAWS, seed, keep_draws=True)

        cols = simulate_run(
            ctrl, plant, short, 0, x0, u_start, name, on_solve=on_solve, system=system
        )
        if "sol" not in got or getattr(got["sol"], "x_mean", None) is None:
            continue  # no plan: a learned policy's decision predicts nothing
        state = np.array([cols[f"{s}_meas"][k] for s in system.state_names])
        rec = None if recorded is None else recorded.get(name)
        matches = bool(rec is not None and np.array_equal(np.asarray(rec)[k], state))
        check = got.get("check")
        norm = getattr(ctrl, "norm", None)
        clouds: tuple[F64, ...] = ()
        if check is not None and norm is not None:
            clouds = tuple(norm.x_from_n(x) for x in check.mc_samples)
        out[name] = CyclePlan(got["sol"], clouds, matches)
    return out
