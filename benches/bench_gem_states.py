"""GEM-SMPC's solves state by state: the 50 states of `gemsmpc bench`, cold and warm.

    .venv/bin/python benches/bench_gem_states.py --models DIR [--states 50] [--seed 0]
        [--casadi] [--controller-config JSON] [--out FILE.json]

Records the closed loop of `gemsmpc bench` (GEM-SMPC, Rust backend, `--seed`), then at
`--states` of its states: the warm solve along the recorded trajectory and a cold solve
(iterations, wall time in ms, objective), and with `--casadi` the cold solve of the CasADi
backend from the same guess and the relative difference of the two optima (the bench's
`cold_agreement`, state by state). Prints one line per state (cycle, IMEP reference [bar])
and the medians / p95 of the times; the GEM process alone, so its times are those of one
controller in one process (`gemsmpc bench` builds every controller of the table).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from gemsmpc.controllers import ControllerConfig, make_controller
from gemsmpc.experiments import benchmark as B
from gemsmpc.models import load_models


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--models", type=Path, required=True)
    p.add_argument("--states", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--casadi", action="store_true", help="cold solves on CasADi too (slow)")
    p.add_argument("--controller-config", default="{}", help="changes to ControllerConfig")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    models = load_models(args.models)
    cfg = ControllerConfig().with_(**json.loads(args.controller_config))
    settings, states, _ = B.closed_loop(
        make_controller("gem", models, cfg.with_(backend="rust")), seed=args.seed
    )
    refs = settings.reference()
    idx = np.unique(np.linspace(1, len(states) - 1, args.states).round().astype(int))
    rust = make_controller("gem", models, cfg.with_(backend="rust"))
    _, warm = B.warm_chain(rust, states, refs, idx)
    cold = B.time_cold(rust, states, refs, idx)
    rows = [
        {
            "cycle": int(j),
            "imep_ref": float(refs[j, 1]),
            "warm_iterations": w.iterations,
            "warm_ms": 1e3 * w.wall_time,
            "cold_iterations": c.iterations,
            "cold_ms": 1e3 * c.wall_time,
            "cold_objective": c.objective,
            "success": bool(w.success and c.success),
        }
        for j, w, c in zip(idx, warm, cold, strict=True)
    ]
    if args.casadi:
        cas = make_controller("gem", models, cfg.with_(backend="casadi"))
        for r, c in zip(rows, B.time_cold(cas, states, refs, idx), strict=True):
            a, b = r["cold_objective"], c.objective
            r["casadi_iterations"] = c.iterations
            r["casadi_objective"] = b
            r["relative_difference"] = abs(a - b) / max(abs(a), abs(b), 1e-300)
    for r in rows:
        line = (
            f"cycle {r['cycle']:4d} IMEP_ref {r['imep_ref']:.2f} | warm {r['warm_iterations']:3d} "
            f"it {r['warm_ms']:7.1f} ms | cold {r['cold_iterations']:3d} it {r['cold_ms']:7.1f} "
            f"ms objective {r['cold_objective']:.8g}"
        )
        if args.casadi:
            line += (
                f" | casadi {r['casadi_iterations']:3d} it {r['casadi_objective']:.8g} "
                f"rel. diff {r['relative_difference']:.1e}"
            )
        print(line)
    w = np.array([r["warm_ms"] for r in rows])
    c = np.array([r["cold_ms"] for r in rows])
    print(f"warm median / p95 {np.median(w):.1f} / {np.percentile(w, 95):.1f} ms; "
          f"cold {np.median(c):.1f} / {np.percentile(c, 95):.1f} ms")
    if args.casadi:
        rel = np.array([r["relative_difference"] for r in rows])
        print(f"same cold optimum (rel. {B.AGREEMENT_RTOL:g}) at "
              f"{100 * np.mean(rel <= B.AGREEMENT_RTOL):.0f} % of {len(rows)} states")
    if args.out is not None:
        args.out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
