"""Solve times of the do-mpc multistage controller with and without CasADi's common-
subexpression elimination (`cse`) and the primal-dual warm start (`warm_dual`).

    PYTHONPATH=python .venv/bin/python benches/multistage_options.py --models DIR \
        [--states 30] [--scenarios axes,gauss-hermite]

On the states of `gemsmpc bench` (one GEM-SMPC closed loop, seed 0): cold solves at
`--states` of them and the warm chain along the loop (as `gemsmpc bench`), for each scenario
set and each variant: default (cse, warm_dual), no cse, primal-only warm start (do-mpc's
own: the multipliers are passed but IPOPT ignores them without warm_start_init_point).
Prints JSON: setup time, cold and warm statistics (seconds, `gemsmpc bench`'s keys).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from gemsmpc.controllers import ControllerConfig, make_controller
from gemsmpc.controllers.multistage import MultistageConfig, MultistageController
from gemsmpc.experiments import benchmark as B
from gemsmpc.models import load_models

VARIANTS = {
    "default": ({}, {}),
    "no_cse": ({"cse": False}, {}),
    "primal_warm": ({}, {"warm_dual": False}),
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--models", type=Path, required=True)
    p.add_argument("--states", type=int, default=30)
    p.add_argument("--scenarios", default="axes,gauss-hermite")
    a = p.parse_args()
    models = load_models(a.models)
    gem = make_controller("gem", models, ControllerConfig())
    settings, states, _ = B.closed_loop(gem, seed=0)
    refs = settings.reference()
    idx = np.unique(np.linspace(1, len(states) - 1, a.states).round().astype(int))
    out: dict = {"n_states": int(idx.size)}
    for sset in a.scenarios.split(","):
        for name, (ms_changes, cfg_changes) in VARIANTS.items():
            t0 = time.perf_counter()
            c = MultistageController(models, ControllerConfig().with_(**cfg_changes),
                                     MultistageConfig(scenarios=sset, **ms_changes))
            setup = time.perf_counter() - t0
            cold = B.time_cold(c, states, refs, idx)
            _, warm = B.warm_chain(c, states, refs, idx)
            out[f"{sset}/{name}"] = {"setup_s": setup, "cold": B.solve_stats(cold),
                                     "warm": B.solve_stats(warm)}
            r = out[f"{sset}/{name}"]
            print(f"{sset:<14} {name:<12} setup {setup:6.1f} s  cold median "
                  f"{1e3 * r['cold']['median_s']:7.1f} ms p95 {1e3 * r['cold']['p95_s']:7.1f} "
                  f"it {r['cold']['iterations_median']:.0f}  warm median "
                  f"{1e3 * r['warm']['median_s']:7.1f} ms p95 {1e3 * r['warm']['p95_s']:7.1f} "
                  f"it {r['warm']['iterations_median']:.0f}  fail "
                  f"{r['cold']['failures']}/{r['warm']['failures']}", flush=True)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
