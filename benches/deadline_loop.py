"""The controller in a hand-written loop with a deadline, against the same loop without one.

    python benches/deadline_loop.py --models results/models --runs 84 --deadline 0.02 \
        --out deadline.json

R paired runs of the study protocol of the models' system (its reference schedule and start;
run r has the study's plant noise `run_noise(seed, r)` in both arms). Per run the two arms
alternate (no deadline, then the deadline), so both see the same machine load. Reported:
every decision's return time (largest, p99, median), the share of decisions past the
deadline plus `DEADLINE_MARGIN_S` (must be 0), the fallbacks by rule, and the run metrics of
both arms with the paired difference (deadline − none) and its 95 % percentile bootstrap CI
over runs (the same resample of runs for both arms).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

import gemsmpc
import numpy as np
from gemsmpc.controllers.loop import DEADLINE_MARGIN_S
from gemsmpc.experiments.metrics import (
    Trajectories,
    bootstrap_counts,
    bootstrap_replicates,
    run_metrics,
)
from gemsmpc.experiments.protocol import StudySettings, run_noise
from gemsmpc.experiments.start import start_state
from gemsmpc.progress import progress_bar


def run_arm(ctrl, plant, x0, ref, noise, deadline):
    """One closed-loop run: (states (K, n_x), return times (K,), fallbacks, deadline hits)."""
    ctrl.reset()
    x = x0.copy()
    xs, times, fallbacks, hits = [], [], [], 0
    for k in range(len(ref)):
        d = ctrl.solve(x, ref[k], deadline_s=deadline)
        times.append(d.wall_time_s)
        fallbacks.append(d.fallback)
        hits += d.deadline_hit
        x = np.asarray(plant.step(x, d.u, noise[k]), dtype=np.float64)
        xs.append(x)
    return np.array(xs), np.array(times), fallbacks, hits


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--models", type=Path, required=True)
    p.add_argument("--controller", default="gem")
    p.add_argument("--runs", type=int, default=84)
    p.add_argument("--cycles", type=int, default=120)
    p.add_argument("--deadline", type=float, default=0.02)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--policy", type=Path, default=None)
    p.add_argument("--boot", type=int, default=2000)
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    ctrl = gemsmpc.load_controller(a.controller, a.models, policy=a.policy)
    system = ctrl.system
    plant = system.make_plant()
    st = StudySettings(controllers=("nmpc",), runs=a.runs, cycles=a.cycles, seed=a.seed,
                       system=system)
    ref = st.reference()
    x0, _u0 = start_state(system, plant, st.start, ref[0])
    arms = {"none": None, "deadline": a.deadline}
    states = {k: [] for k in arms}
    times = {k: [] for k in arms}
    fallbacks = {k: Counter() for k in arms}
    hits = dict.fromkeys(arms, 0)
    t_start = time.perf_counter()
    for r in progress_bar(range(a.runs), desc="paired runs", unit="run"):
        noise = run_noise(a.seed, r, a.cycles, system.noise_dim)
        for arm, dl in arms.items():
            xs, ts, fb, h = run_arm(ctrl, plant, x0, ref, noise, dl)
            states[arm].append(xs)
            times[arm].append(ts)
            fallbacks[arm].update(f for f in fb if f is not None)
            hits[arm] += h
    names = system.state_names
    tracked = system.reference.tracked
    counts = bootstrap_counts(a.runs, a.boot, a.seed)
    out: dict = {"controller": a.controller, "models": str(a.models), "runs": a.runs,
                 "cycles": a.cycles, "deadline_s": a.deadline, "margin_s": DEADLINE_MARGIN_S,
                 "decisions_per_arm": a.runs * a.cycles, "seconds": None, "arms": {}}
    reps = {}
    for arm in arms:
        x = np.stack(states[arm])  # (R, K, n_x)
        traj = Trajectories(states={n: x[:, :, i] for i, n in enumerate(names)},
                            refs={t: ref[:, j] for j, t in enumerate(tracked)})
        point, ci, _ = run_metrics(traj, system=system)
        reps[arm] = {m: bootstrap_replicates(m, traj, counts, system=system) for m in point}
        t = np.concatenate(times[arm])
        n = t.size
        out["arms"][arm] = {
            "return_time_s": {"max": float(t.max()), "p99": float(np.quantile(t, 0.99)),
                              "median": float(np.median(t))},
            "late": int(np.sum(t > a.deadline + DEADLINE_MARGIN_S)) if arm == "deadline" else None,
            "deadline_hits": hits[arm], "deadline_hit_share": hits[arm] / n,
            "fallbacks": dict(fallbacks[arm]),
            "fallback_share": sum(fallbacks[arm].values()) / n,
            "metrics": point, "ci": ci,
        }
    diff = {}
    for m, base in out["arms"]["none"]["metrics"].items():
        d = out["arms"]["deadline"]["metrics"][m] - base
        rep = reps["deadline"][m] - reps["none"][m]
        diff[m] = {"difference": d, "ci": [float(np.quantile(rep, 0.025)),
                                           float(np.quantile(rep, 0.975))]}
    out["paired_difference"] = diff
    out["seconds"] = time.perf_counter() - t_start
    a.out.write_text(json.dumps(out, indent=2, default=float))
    dl = out["arms"]["deadline"]
    rt = dl["return_time_s"]
    print(f"deadline {a.deadline * 1e3:.0f} ms: largest return {rt['max'] * 1e3:.1f} ms "
          f"(p99 {rt['p99'] * 1e3:.1f}, median {rt['median'] * 1e3:.1f}); later than deadline + "
          f"{DEADLINE_MARGIN_S * 1e3:.0f} ms: {dl['late']}; fallbacks "
          f"{dl['fallback_share']:.1%} {dl['fallbacks']}")
    none = out["arms"]["none"]
    print(f"no deadline: largest return {none['return_time_s']['max'] * 1e3:.1f} ms, median "
          f"{none['return_time_s']['median'] * 1e3:.1f} ms")
    for m, v in diff.items():
        print(f"  {m}: none {none['metrics'][m]:.4g}, deadline {dl['metrics'][m]:.4g}, "
              f"difference {v['difference']:+.4g} [{v['ci'][0]:+.4g}, {v['ci'][1]:+.4g}]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
