"""What each part buys: the room on the bench and the share of it each controller realises.

For a metric where lower is better (`ablation_metrics`: the variance of the first tracked
state and the system's declared `share_ge` metrics of that state):

- ``room.<metric>`` = metric(NMPC) − min over the truth-ceiling rows (controllers of the
  table on the ``truth`` variant, e.g. ``pc-truth``, ``gem-truth``) of their metric: how much
  better than nominal control a controller gets with a perfect uncertainty model;
- ``gain_realised.<controller>.<metric>`` = (metric(NMPC) − metric(controller)) / room.

Both with paired BCa bootstrap CIs over the runs that every controller involved finished
(the same resample counts for all of them: the runs saw the same plant noise). A replicate
whose room is ≤ 0 gives no gain ratio and is left out of the ratio's interval (counted in
``replicates_without_room``).

The truth-ceiling rows run on a decoder distilled from the plant's true residual law, and the
labelled baselines (oracle, open loop) invert the plant's true mean: `check_plant_rows`
refuses them, with one line, for a plant without `mean(x, u)`, and the do-mpc rows on the
plant's ODE model (`ControllerEntry.needs_ode`) for a plant without `ode()`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from gemsmpc.experiments.metrics import (
    Trajectories,
    bca_ci,
    bootstrap_replicates,
    jackknife_weights,
    run_metric_functions,
)
from gemsmpc.plant.interface import has_mean, has_ode, mean_refusal, ode_refusal
from gemsmpc.system import System, load_system

#: The labelled baselines that use the plant's true mean (`OracleController`,
#: `OpenLoopController`).
PLANT_MEAN_BASELINES = ("oracle", "openloop")
#: The nominal controller the room is measured from.
NOMINAL = "nmpc"
#: The variant of the ceiling rows.
CEILING_VARIANT = "truth"


def study_controllers() -> tuple[str, ...]:
    """The controllers of the ablation study (`gemsmpc paper`): NMPC, the sound PC- and
    GEM-SMPC, then every ablation row of the controller table (`table.ABLATION`)."""
    from gemsmpc.controllers.table import ABLATION

    return (NOMINAL, "pc", "gem", *ABLATION)


def model_variants() -> tuple[str, ...]:
    """The uncertainty-model variants the ablation rows run on (`gemsmpc train --variants`)."""
    from gemsmpc.controllers.table import ABLATION, TABLE

    return tuple(dict.fromkeys(v for n in ABLATION if (v := TABLE[n].variant) is not None))


def ablation_metrics(system: System | None = None) -> tuple[str, ...]:
    """The metrics of the ablation (lower is better for each): the variance of the first
    tracked state, then the declared `share_ge` metrics of that state (e.g. `h_variance`,
    `share_h_ge_4`), then the declared `mean_excess` metrics of any state (the CSTR's
    `mean_excess_tr_140`: what a chance constraint's controller buys on the excess)."""
    system = load_system(system)
    first = system.reference.tracked[0]
    shares = [m.name for m in system.metrics if m.kind == "share_ge" and m.state == first]
    excess = [m.name for m in system.metrics if m.kind == "mean_excess"]
    return (f"{first}_variance", *shares, *excess)


def needs_plant_mean(name: str) -> bool:
    """Whether controller `name` uses the plant's true mean: a labelled baseline that knows
    the plant, or a truth-ceiling row."""
    from gemsmpc.controllers.table import TABLE

    e = TABLE.get(name)
    return name in PLANT_MEAN_BASELINES or (e is not None and e.variant == CEILING_VARIANT)


def needs_plant_ode(name: str) -> bool:
    """Whether controller `name` is built on the plant's ODE model (`Plant.ode()`)."""
    from gemsmpc.controllers.table import TABLE

    e = TABLE.get(name)
    return e is not None and e.needs_ode


def check_plant_rows(system: System, plant: object, controllers: list[str] | tuple[str, ...]
                     ) -> None:
    """ValueError (one line, `mean_refusal`) if a controller of `controllers` needs the
    plant's true mean (`needs_plant_mean`) and the plant has none; likewise (`ode_refusal`)
    for the rows built on the plant's ODE model (`needs_plant_ode`) and a plant without
    `ode()`."""
    ode_rows = [c for c in controllers if needs_plant_ode(c)]
    if ode_rows and not has_ode(plant):
        raise ValueError(ode_refusal(f"the plant {system.plant!r} of system {system.name!r}",
                                     f"the controller(s) {', '.join(ode_rows)}"))
    if has_mean(plant):
        return
    rows = [c for c in controllers if needs_plant_mean(c)]
    if rows:
        raise ValueError(mean_refusal(f"the plant {system.plant!r} of system {system.name!r}",
                                      f"the controller(s) {', '.join(rows)} (oracle, open loop "
                                      "or truth ceiling)"))


def ceiling_rows(controllers: list[str]) -> list[str]:
    """The controllers of `controllers` that run on the truth-ceiling variant."""
    from gemsmpc.controllers.table import TABLE

    return [c for c in controllers if c in TABLE and TABLE[c].variant == CEILING_VARIANT]


def room_and_gain(
    arrays: dict[str, dict[str, Any]],
    subset: Callable[[dict[str, Any], list[int]], Trajectories],
    counts_for: Callable[[int], np.ndarray],
    level: float,
    ci_key: str,
    system: System | None = None,
) -> dict[str, Any] | None:
    """`{"room": ..., "gain_realised": ...}` from the per-controller arrays of a study
    (`summary.controller_arrays`) of `system` (default: the virtual engine), or None
    without NMPC or without a truth-ceiling row."""
    system = load_system(system)
    functions = run_metric_functions(system)
    ceil = ceiling_rows(list(arrays))
    if NOMINAL not in arrays or not ceil:
        return None
    others = [c for c in arrays if c != NOMINAL]
    common = sorted(set.intersection(*(set(arrays[c]["runs"]) for c in [NOMINAL, *others])))
    if len(common) < 2:
        return None
    counts = counts_for(len(common))
    ones = np.ones((1, len(common)))
    jw = jackknife_weights(len(common)) if len(common) >= 3 else None
    traj = {c: subset(arrays[c], common) for c in [NOMINAL, *others]}
    room: dict[str, Any] = {"runs": len(common), "nominal": NOMINAL, "ceiling_rows": ceil}
    gain: dict[str, Any] = {c: {} for c in others}
    for m in ablation_metrics(system):
        fn = functions[m]
        point = {c: float(fn(t, ones)[0]) for c, t in traj.items()}
        boot = {c: bootstrap_replicates(m, t, counts, system) for c, t in traj.items()}
        jack = {c: fn(t, jw) for c, t in traj.items()} if jw is not None else None
        best = min(ceil, key=lambda c: point[c])
        r_point = point[NOMINAL] - point[best]
        r_boot = boot[NOMINAL] - np.min([boot[c] for c in ceil], axis=0)
        r_jack = (jack[NOMINAL] - np.min([jack[c] for c in ceil], axis=0)
                  if jack is not None else None)
        room[m] = {"value": r_point, ci_key: bca_ci(r_point, r_boot, r_jack, level),
                   "best_ceiling_row": best}
        for c in others:
            g_point = (point[NOMINAL] - point[c]) / r_point if r_point > 0 else float("nan")
            ok = r_boot > 0
            g_boot = np.where(ok, (boot[NOMINAL] - boot[c]) / np.where(ok, r_boot, 1.0), np.nan)
            g_jack = None
            if jack is not None and r_jack is not None and np.all(r_jack > 0):
                g_jack = (jack[NOMINAL] - jack[c]) / r_jack
            ci = (bca_ci(g_point, g_boot, g_jack, level) if np.isfinite(g_point)
                  else [float("nan"), float("nan")])
            gain[c][m] = {"value": g_point, ci_key: ci,
                          "replicates_without_room": int(np.count_nonzero(~ok))}
    return {"room": room, "gain_realised": gain}


def __getattr__(name: str) -> Any:
    # `ABLATION_METRICS`: the default system's, for callers from before systems existed
    if name == "ABLATION_METRICS":
        return ablation_metrics(None)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
