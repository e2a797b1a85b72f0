"""The solver settings of the sound sample OCP, measured on the same closed-loop states
(docs/controllers.md, "Decisions": cold gains, IPOPT options, covariance jitter, warm start).

    .venv/bin/python benches/bench_sound_solver.py --models DIR [--states 30] [--seed 0]
        [--controllers gem,pc]

Records one GEM-SMPC closed loop (the default controller), then for each controller and each
variant (changes to the default `ControllerConfig`) solves cold at `--states` of its states
and warm along the recorded trajectory (as `gemsmpc bench`), and prints the median and
largest IPOPT iteration counts, failures, retries, the median wall time (noisy on a shared
machine; the iterations are the robust figure) and the median optimum. Variants: the
default; a monotone cold barrier (the former default; the only variant for NMPC and Gaussian
SMPC); warm bound pushes of 1e-9 (the former default; every controller); no objective
scaling (GEM); jitter 1e-6 and 0; the gain template as cold gains (GEM, the former default);
shifted warm starts (GEM).
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np
from gemsmpc.controllers import ControllerConfig, IpoptConfig, make_controller
from gemsmpc.experiments import benchmark as B
from gemsmpc.models import load_models

VARIANTS: dict[str, dict[str, Any]] = {
    "default": {},
    "monotone cold barrier": {"ipopt": IpoptConfig(mu_strategy="monotone")},
    "objective scale 1": {"ipopt": IpoptConfig(extra=(("obj_scaling_factor", 1.0),))},
    "jitter 1e-6": {"covariance_jitter": 1e-6},
    "jitter 0": {"covariance_jitter": 0.0},
    "warm bound push 1e-9": {"ipopt": IpoptConfig(warm_bound_push=1e-9)},
    "template cold gains": {"cold_gains": "template"},
    "shifted warm start": {"warm_start": "shift"},
}
ONLY_GEM = ("objective scale 1", "template cold gains", "shifted warm start")
#: The variants that apply to the mean OCPs (NMPC, Gaussian SMPC).
MEAN = ("default", "monotone cold barrier", "warm bound push 1e-9")


def stats(sols: list[Any]) -> dict[str, Any]:
    it = np.array([s.iterations for s in sols])
    return {
        "iterations_median": float(np.median(it)),
        "iterations_p95": float(np.percentile(it, 95)),
        "iterations_max": int(it.max()),
        "failures": int(sum(not s.success for s in sols)),
        "retried": int(sum(getattr(s, "retried", None) is not None for s in sols)),
        "wall_ms_median": 1e3 * float(np.median([s.wall_time for s in sols])),
        "wall_ms_p95": 1e3 * float(np.percentile([s.wall_time for s in sols], 95)),
        "objective_median": float(np.median([s.objective for s in sols])),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--models", required=True)
    p.add_argument("--states", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--controllers", default="gem,pc,nmpc,gaussian")
    args = p.parse_args()
    models = load_models(args.models)
    gem = make_controller("gem", models, ControllerConfig())
    settings, states, _ = B.closed_loop(gem, seed=args.seed)
    refs = settings.reference()
    idx = np.unique(np.linspace(1, len(states) - 1, args.states).round().astype(int))
    out: dict[str, Any] = {"states": int(idx.size)}
    for name in args.controllers.split(","):
        for label, changes in VARIANTS.items():
            if (label in ONLY_GEM and name != "gem") or (
                name in ("nmpc", "gaussian") and label not in MEAN
            ):
                continue
            c = make_controller(name, models, ControllerConfig(**changes))
            cold = stats(B.time_cold(c, states, refs, idx))
            _, warm_sols = B.warm_chain(c, states, refs, idx)
            row = {"cold": cold, "warm": stats(warm_sols)}
            out[f"{name}: {label}"] = row
            w = row["warm"]
            print(
                f"{name:<4} {label:<22} cold it {cold['iterations_median']:4.0f} "
                f"(p95 {cold['iterations_p95']:3.0f}, max {cold['iterations_max']:3d}, "
                f"fail {cold['failures']}) {cold['wall_ms_median']:6.1f} ms | warm it "
                f"{w['iterations_median']:3.0f} (p95 {w['iterations_p95']:3.0f}, "
                f"max {w['iterations_max']:3d}, fail {w['failures']}, "
                f"retried {w['retried']}) {w['wall_ms_median']:6.1f} ms | "
                f"optimum {cold['objective_median']:.5g} / warm {w['objective_median']:.5g}",
                flush=True,
            )
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
