"""Whole warm chains under configuration variants: iterations and optima, state by state.

    .venv/bin/python benches/bench_warm_chains.py --models DIR [--seeds 0 1 2 3]
        [--controllers gem,pc,nmpc,gaussian] [--variants JSON]

For each seed: records the closed loop of `gemsmpc bench` (GEM-SMPC with the defaults), then
each controller solves warm along all its states (cycles 1..119, as in closed loop, the
inputs not applied) once per variant (`{"label": {ControllerConfig changes}}`, default: the
defaults against `warm_retarget` off). Prints per (seed, controller, variant) the IPOPT
iterations (median, p95, max, sum), failures, cold retries, the wall time (median, p95 ms;
noisy on a shared machine) and, against the first variant, at how many states the optimum
is lower / higher by more than 1e-5 relative. The chains diverge after a different optimum,
so the counts compare chains, not single solves.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from gemsmpc.controllers import ControllerConfig, make_controller
from gemsmpc.experiments import benchmark as B
from gemsmpc.models import load_models

DEFAULT_VARIANTS = {"default": {}, "warm_retarget off": {"warm_retarget": False}}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--models", type=Path, required=True)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    p.add_argument("--controllers", default="gem,pc,nmpc,gaussian")
    p.add_argument("--variants", default=None, help="JSON {label: {config changes}}")
    args = p.parse_args()
    variants = json.loads(args.variants) if args.variants else DEFAULT_VARIANTS
    models = load_models(args.models)
    for seed in args.seeds:
        settings, states, _ = B.closed_loop(make_controller("gem", models), seed=seed)
        refs = settings.reference()
        idx = np.arange(1, len(states))
        for name in args.controllers.split(","):
            first = None
            for label, changes in variants.items():
                c = make_controller(name, models, ControllerConfig().with_(**changes))
                _, sols = B.warm_chain(c, states, refs, idx)
                it = np.array([s.iterations for s in sols])
                obj = np.array([s.objective for s in sols])
                ms = 1e3 * np.array([s.wall_time for s in sols])
                first = obj if first is None else first
                rel = (obj - first) / np.abs(first)
                print(
                    f"seed {seed} {name:<8} {label:<20} iterations median {np.median(it):.0f} "
                    f"p95 {np.percentile(it, 95):.0f} max {it.max()} sum {it.sum()} | failures "
                    f"{sum(not s.success for s in sols)} retried "
                    f"{sum(s.retried is not None for s in sols)} | ms median {np.median(ms):.1f} "
                    f"p95 {np.percentile(ms, 95):.1f} | optimum vs first: lower "
                    f"{int((rel < -1e-5).sum())} higher {int((rel > 1e-5).sum())}",
                    flush=True,
                )


if __name__ == "__main__":
    main()
