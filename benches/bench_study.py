"""Wall time of closed-loop runs: per run, per solve, and the projected full study.

    .venv/bin/python benches/bench_study.py [--controllers oracle,openloop] [--models DIR]
        [--runs 4] [--cycles 120] [--workers 1]

Runs a small study into a temporary folder and prints JSON: total wall time, mean wall
time per run and per solve (from the run files), and the projection to the paper's study
(4 controllers × 50 runs × 120 cycles) on `--workers` workers, assuming per-run time
scales linearly.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from gemsmpc.commands.study import controller_list, positive_int
from gemsmpc.experiments import StudySettings, load_runs, run_study


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--controllers", type=controller_list, default=("oracle", "openloop"))
    p.add_argument("--models", type=Path, default=None)
    p.add_argument("--runs", type=positive_int, default=4)
    p.add_argument("--cycles", type=positive_int, default=120)
    p.add_argument("--workers", type=positive_int, default=1)
    args = p.parse_args()
    settings = StudySettings(controllers=args.controllers, runs=args.runs, cycles=args.cycles)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        run_study(settings, tmp, models_dir=args.models, workers=args.workers, progress=False)
        wall = time.perf_counter() - t0
        tables = load_runs(Path(tmp))
        out: dict[str, object] = {"wall_s": wall, "workers": args.workers, "controllers": {}}
        for c, t in tables.items():
            st = t.column("solve_time_s").to_numpy()
            out["controllers"][c] = {  # type: ignore[index]
                "runs": args.runs,
                "solve_mean_s": float(st.mean()),
                "solve_sum_per_run_s": float(st.sum() / args.runs),
                "projected_50_runs_s": float(st.sum() / args.runs * 50),
            }
        per_run_total = sum(
            v["solve_sum_per_run_s"]  # type: ignore[index]
            for v in out["controllers"].values()  # type: ignore[attr-defined]
        )
        out["projected_paper_study_s"] = per_run_total * 50 / args.workers
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
