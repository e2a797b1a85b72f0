"""Scenario-set measurement of the do-mpc multistage controller (docs/controllers.md).

    PYTHONPATH=python .venv/bin/python benches/multistage_scenario_sets.py \
        --models DIR --out DIR [--runs 10] [--cycles 120] [--workers 2]

Runs, through the study machinery (`run_study`, resumable), one study of NMPC and PC-SMPC
(`OUT/ref`) and one study of the multistage controller per candidate (`OUT/<set>_<after>`:
the scenario sets nominal, axes, gauss-hermite × what the residual does after the robust
horizon, mean or hold), all with the same seed, so every run is paired across candidates;
then prints one table: the study metrics with their 95 % BCa CIs, the realised tracking
cost J and the solve times.

J is the choice criterion, fixed before the measurement: the mean over runs × cycles of the
CA50 and IMEP terms of the controllers' own stage weight Q on the outcome,
10 ((CA50 − ref)/σ_CA50)² + 10 ((IMEP − ref)/σ_IMEP)² (σ: the models' normalisation), i.e.
what every controller of the comparison is asked to minimise.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from gemsmpc.controllers.config import ControllerConfig
from gemsmpc.experiments import StudySettings, load_study, run_study
from gemsmpc.models import load_models

CANDIDATES = (
    ("nominal", "mean"),
    ("axes", "mean"),
    ("axes", "hold"),
    ("gauss-hermite", "mean"),
    ("gauss-hermite", "hold"),
)


def tracking_cost(df, x_std: np.ndarray, q: np.ndarray) -> float:
    """J (module doc) of a study's rows."""
    e1 = (df["ca50"].to_numpy() - df["ref_ca50"].to_numpy()) / x_std[0]
    e2 = (df["imep"].to_numpy() - df["ref_imep"].to_numpy()) / x_std[1]
    return float(np.mean(q[0, 0] * e1**2 + q[1, 1] * e2**2))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--models", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--cycles", type=int, default=120)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    a = p.parse_args()
    studies: list[tuple[str, str, dict]] = [("ref", "", {})]
    for s, after in CANDIDATES:
        studies.append((f"{s}_{after}", "multistage",
                        {"multistage": {"scenarios": s, "after_robust": after}}))
    for name, ctrl, cfg in studies:
        controllers = ("nmpc", "pc") if name == "ref" else (ctrl,)
        settings = StudySettings(controllers=controllers, runs=a.runs, cycles=a.cycles,
                                 seed=a.seed, controller_config=cfg)
        run_study(settings, a.out / name, models_dir=a.models, workers=a.workers,
                  progress=False)
    norm = load_models(a.models).normalisation
    q = ControllerConfig().q()
    head = ("candidate", "S", "CA50 var [CI]", "≥13 %", "RMSE IMEP [CI]", "J", "median ms",
            "p95 ms", "≤80 ms %", "fail")
    print(" | ".join(head))
    for name, _ctrl, _cfg in studies:
        d = a.out / name
        summ = json.loads((d / "summary.json").read_text())
        df = load_study(d)
        for c, e in summ["controllers"].items():
            rows = df[df.controller == c]
            ci = e["ci95"]
            t = e["solve_time_s"]
            label = c if name == "ref" else name
            n_s = "-" if name == "ref" else {"nominal": 1, "axes": 5}.get(name.split("_")[0], 9)
            print(" | ".join([
                label, str(n_s),
                f"{e['ca50_variance']:.3f} [{ci['ca50_variance'][0]:.3f}, "
                f"{ci['ca50_variance'][1]:.3f}]",
                f"{100 * e['share_ca50_ge_13']:.2f}",
                f"{e['rmse_imep']:.4f} [{ci['rmse_imep'][0]:.4f}, {ci['rmse_imep'][1]:.4f}]",
                f"{tracking_cost(rows, norm.x_std, q):.4f}",
                f"{1e3 * t['median']:.1f}", f"{1e3 * t['p95']:.1f}",
                f"{100 * t['share_within_cycle']:.1f}", str(e["failures"]),
            ]))


if __name__ == "__main__":
    main()
