"""Cold solves of PC- and GEM-SMPC with and without the gain template, on the same states.

    .venv/bin/python benches/bench_cold_guess.py --models DIR [--states 50] [--seed 0]
        [--controllers gem,pc] [--compare DIR ...]

Records one GEM-SMPC closed loop (the states of `gemsmpc bench`), then solves cold at
`--states` of them for each controller with `cold_gains="zero"` and `"template"`, and
prints JSON: construction time (the template solve included), the statistics of `gemsmpc
bench` (seconds) with the p90 of the IPOPT iterations and the median objective, and per
controller how many states' optima differ between the two starts by more than 1 %
(relative; "template worse" / "template better"), and by more than 1e-4, and the median
relative difference (template − zero). The models of
`--models` record the loop; `--compare DIR ...` adds the same cold and warm measurements for
other model directories (e.g. other decoder activations) on the same states.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from gemsmpc.controllers import ControllerConfig, make_controller
from gemsmpc.experiments import benchmark as B
from gemsmpc.models import load_models


def _summary(sols: list[Any]) -> dict[str, Any]:
    """`gemsmpc bench`'s statistics plus the p90 of the iterations and the median optimum."""
    return {
        **B.solve_stats(sols),
        "iterations_p90": float(np.percentile([s.iterations for s in sols], 90)),
        "iterations_p95": float(np.percentile([s.iterations for s in sols], 95)),
        "objective_median": float(np.median([s.objective for s in sols])),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--models", type=Path, required=True)
    p.add_argument("--states", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--controllers", default="gem,pc")
    p.add_argument("--compare", type=Path, nargs="*", default=[])
    args = p.parse_args()
    models = load_models(args.models)
    gem = make_controller("gem", models, ControllerConfig())
    settings, states, _ = B.closed_loop(gem, seed=args.seed)
    refs = settings.reference()
    idx = np.unique(np.linspace(1, len(states) - 1, args.states).round().astype(int))
    out: dict[str, Any] = {"n_states": int(idx.size), "cold_gains": {}, "compare": {}}
    for name in args.controllers.split(","):
        optima = {}
        for gains in ("zero", "template"):
            t0 = time.perf_counter()
            c = make_controller(name, models, ControllerConfig(cold_gains=gains))
            row = {"construct_ms": 1e3 * (time.perf_counter() - t0)}
            sols = B.time_cold(c, states, refs, idx)
            optima[gains] = np.array([s.objective for s in sols])
            row.update(_summary(sols))
            out["cold_gains"][f"{name}.{gains}"] = row
            print(name, gains, json.dumps(row), flush=True)
        rel = (optima["template"] - optima["zero"]) / np.abs(optima["zero"])
        diff = {
            "template_worse": int(np.sum(rel > 0.01)),
            "template_better": int(np.sum(rel < -0.01)),
            # the local optima of GEM-SMPC's NLP differ by ~1e-3 relative
            "template_worse_by_1e-4": int(np.sum(rel > 1e-4)),
            "template_better_by_1e-4": int(np.sum(rel < -1e-4)),
            "median_relative_difference": float(np.median(rel)),
        }
        out["cold_gains"][f"{name}.optima_differ_by_1pct"] = diff
        print(name, "optima differing by > 1 %:", json.dumps(diff), flush=True)
    for d in args.compare:
        m = load_models(d)
        c = make_controller("gem", m, ControllerConfig())
        act = m.ocp_networks().decoder_spec.activations
        row = {"decoder": list(act), "cold": _summary(B.time_cold(c, states, refs, idx))}
        _, warm = B.warm_chain(c, states, refs, idx)
        row["warm"] = _summary(warm)
        out["compare"][str(d)] = row
        print(d, json.dumps(row), flush=True)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
