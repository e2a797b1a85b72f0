"""`summary.json` of a study: metrics per controller, bootstrap CIs, paired differences.

Keys are documented in the README ("The closed-loop study"). The bootstrap is seeded from
the study seed and resamples runs; all controllers with the same runs share one resample
matrix, which makes the differences to GEM-SMPC paired (run r of both controllers saw the
same plant noise).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from gemsmpc.experiments.ablation import room_and_gain
from gemsmpc.experiments.closed_loop import failure_column
from gemsmpc.experiments.metrics import (
    CYCLE_TIME_S,
    Trajectories,
    bca_ci,
    bootstrap_counts,
    bootstrap_replicates,
    failure_count_key,
    jackknife_weights,
    plan_check_statistics,
    run_metric_functions,
    run_metrics,
    solve_statistics,
)
from gemsmpc.experiments.protocol import check_study_memory
from gemsmpc.experiments.start import is_shipped_engine
from gemsmpc.experiments.storage import SUMMARY, load_runs, manifest_settings, read_manifest
from gemsmpc.fileio import atomic_write_json, jsonable
from gemsmpc.system import System, load_system

REFERENCE_CONTROLLER = "gem"
#: The plan-check columns of the closed loop (absent in runs written before they existed).
PLAN_COLUMNS = (
    "plan_objective",
    "plan_objective_mc",
    "plan_u_out",
    "plan_u_out_mc",
    "plan_min_weight",
)
#: Version of the summary's layout: a report recomputes an older summary.
SUMMARY_VERSION = 3


def _grid(table: pa.Table, column: str, runs: list[int], cycles: int) -> np.ndarray:
    """(R, K) array of `column`, rows in the order of `runs`."""
    run = table.column("run").to_numpy()
    cyc = table.column("cycle").to_numpy()
    val = table.column(column).to_numpy(zero_copy_only=False)
    pos = {r: i for i, r in enumerate(runs)}
    out = np.empty((len(runs), cycles), dtype=val.dtype)
    out[[pos[r] for r in run], cyc] = val
    return out


def controller_arrays(
    table: pa.Table, cycles: int, system: System | None = None
) -> dict[str, Any]:
    """Per-run grids (R, K) of one controller's table of `system` (default: the virtual
    engine); keys: runs, traj (every state, the tracked states' references), the solve
    columns and `failed` (the system's failure column)."""
    system = load_system(system)
    runs = sorted(set(table.column("run").to_pylist()))
    states = system.state_names
    refs = [f"ref_{t}" for t in system.reference.tracked]
    fail = failure_column(system)
    g = {
        c: _grid(table, c, runs, cycles)
        for c in (
            *states,
            *system.input_names,
            *refs,
            "solve_time_s",
            "iterations",
            "success",
            "fallback",
            "slack_active",
            fail,
            *PLAN_COLUMNS,
            "status",
        )
        if c in table.column_names
    }
    missing = [c for c in (*states, *refs, fail) if c not in g]
    if missing:
        raise ValueError(f"run table: missing column(s) {', '.join(missing)} of system "
                         f"{system.name!r}")
    traj = Trajectories(
        states={s: g[s].astype(np.float64) for s in states},
        refs={t: g[f"ref_{t}"][0].astype(np.float64) for t in system.reference.tracked},
        inputs={u: g[u].astype(np.float64) for u in system.input_names if u in g},
    )
    return {"runs": runs, "traj": traj, **g, "failed": g[fail]}


def summarize(
    study_dir: str | Path,
    n_boot: int = 2000,
    level: float = 0.95,
    write: bool = True,
    reference: str | None = None,
) -> dict[str, Any]:
    """Compute the summary of the study in `study_dir` (its finished runs); write summary.json.

    Paired differences are against `reference` (default: GEM-SMPC if in the study, else
    the first controller listed), key `paired_difference_vs_<reference>`, for every other
    controller.

    # Errors
    FileNotFoundError if it is not a study directory; ValueError if it has no finished run
    or an invalid manifest; ResourceLimitError if the bootstrap cannot fit in memory.
    """
    study_dir = Path(study_dir)
    manifest = read_manifest(study_dir)
    s = manifest["settings"]
    settings = manifest_settings(manifest, str(study_dir / "manifest.json"))
    system = settings.system
    check_study_memory(settings, n_boot)
    cycles, seed = settings.cycles, settings.seed
    count_key = failure_count_key(system)
    budget = CYCLE_TIME_S if is_shipped_engine(system) else None
    functions = run_metric_functions(system)
    tables = load_runs(study_dir)
    if not tables:
        raise ValueError(f"{study_dir} holds no finished runs to summarise")
    arrays = {c: controller_arrays(t, cycles, system) for c, t in tables.items()}
    if reference is None:
        reference = (
            REFERENCE_CONTROLLER
            if REFERENCE_CONTROLLER in s["controllers"]
            else (s["controllers"][0])
        )
    counts_by_r: dict[int, np.ndarray] = {}

    def counts_for(n: int) -> np.ndarray:
        if n not in counts_by_r:
            counts_by_r[n] = bootstrap_counts(n, n_boot, seed)
        return counts_by_r[n]

    ci_key = f"ci{round(level * 100)}"
    out: dict[str, Any] = {}
    for c, a in arrays.items():
        point, ci, _ = run_metrics(a["traj"], counts_for(len(a["runs"])), level, system)
        entry: dict[str, Any] = {"runs": len(a["runs"]), "cycles": cycles, **point, ci_key: ci}
        entry.update(
            solve_statistics(
                a["solve_time_s"],
                a["iterations"],
                a["success"],
                a["fallback"],
                a["slack_active"],
                a["failed"],
                count_key=count_key,
                cycle_time_s=budget,
            )
        )
        if all(k in a for k in PLAN_COLUMNS):
            check = plan_check_statistics(*(a[k] for k in PLAN_COLUMNS))
            if check is not None:
                entry["plan_check"] = check
        entry.update(guard_statistics(a["status"], a["solve_time_s"]))
        entry["per_segment"] = per_segment(a["traj"], system)
        out[c] = entry

    ref = arrays.get(reference)
    if ref is not None:
        for c, a in arrays.items():
            if c == reference:
                continue
            common = sorted(set(a["runs"]) & set(ref["runs"]))
            if not common:
                continue
            ta, tr = _subset(a, common), _subset(ref, common)
            counts = counts_for(len(common))
            ones = np.ones((1, len(common)))
            jw = jackknife_weights(len(common)) if len(common) >= 3 else None
            diff = {}
            for name, fn in functions.items():
                d_point = float(fn(ta, ones)[0] - fn(tr, ones)[0])
                d_boot = bootstrap_replicates(name, ta, counts, system) - bootstrap_replicates(
                    name, tr, counts, system
                )
                d_jack = fn(ta, jw) - fn(tr, jw) if jw is not None else None
                diff[name] = {"mean": d_point, ci_key: bca_ci(d_point, d_boot, d_jack, level)}
            out[c][f"paired_difference_vs_{reference}"] = {"runs": len(common), **diff}

    expected = int(s["runs"])
    summary = {
        "study": {
            "summary_version": SUMMARY_VERSION,
            "settings": s,
            "settings_digest": manifest["settings_digest"],
            "plant_version": manifest.get("plant_version"),
            "system": {"name": system.name, "version": system.version,
                       "digest": system.digest()},
            "paired_reference": reference,
            "complete": all(
                len(arrays.get(c, {"runs": []})["runs"]) == expected for c in s["controllers"]
            ),
            "bootstrap": {
                "method": "BCa over runs",
                "resamples": n_boot,
                "level": level,
                "seed_entropy": [seed, 0xB0075],
            },
        },
        "controllers": out,
    }
    ablation = room_and_gain(arrays, _subset, counts_for, level, ci_key, system)
    if ablation is not None:  # NMPC and a truth-ceiling row in the study
        summary.update(ablation)
    if write:
        atomic_write_json(study_dir / SUMMARY, jsonable(summary), sort_keys=False)
    return summary


def guard_statistics(status: np.ndarray, solve_time_s: np.ndarray) -> dict[str, Any]:
    """`guard_fallbacks`: decisions a learned policy handed over (status "guard: ...",
    `gemsmpc.controllers.policy`), 0 for the other controllers; for a policy controller
    (a status "policy" or a guard row) also `solve_time_s_policy`: the time statistics of
    the decisions the policy made itself (the guard's hand-overs excluded) [s]."""
    st = np.asarray(status, dtype=object).ravel()
    t = np.asarray(solve_time_s, dtype=np.float64).ravel()
    guarded = np.array([str(v).startswith("guard:") for v in st], dtype=bool)
    own = np.array([v == "policy" for v in st], dtype=bool)
    out: dict[str, Any] = {"guard_fallbacks": int(guarded.sum())}
    if own.any() or guarded.any():
        tp = t[own]
        out["solve_time_s_policy"] = {
            "decisions": int(tp.size),
            **({
                "mean": float(np.mean(tp)),
                "median": float(np.median(tp)),
                "p95": float(np.percentile(tp, 95)),
                "p99": float(np.percentile(tp, 99)),
                "max": float(np.max(tp)),
            } if tp.size else {}),
        }
    return out


def per_segment(traj: Trajectories, system: System | None = None) -> list[dict[str, Any]]:
    """Point metrics per reference segment (maximal runs of cycles with one reference):
    cycles [first, last], `ref_<t>` and `mean_<t>` of every tracked state t, then the run
    metrics of `system` (default: the virtual engine) on the segment."""
    tracked = list(traj.refs)
    ref = np.stack([traj.refs[t] for t in tracked], axis=1)
    change = np.flatnonzero(np.any(np.diff(ref, axis=0) != 0, axis=1)) + 1
    bounds = [0, *change.tolist(), ref.shape[0]]
    out = []
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
        t = traj.subset(slice(None), slice(lo, hi))
        point, _, _ = run_metrics(t, system=system)
        out.append(
            {
                "cycles": [lo, hi - 1],
                **{f"ref_{n}": float(traj.refs[n][lo]) for n in tracked},
                **{f"mean_{n}": float(np.mean(t.states[n])) for n in tracked},
                **point,
            }
        )
    return out


def _subset(a: dict[str, Any], runs: list[int]) -> Trajectories:
    pos = [a["runs"].index(r) for r in runs]
    t: Trajectories = a["traj"]
    return t.subset(pos)
