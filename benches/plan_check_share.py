"""May a study check the plans of a share of its cycles only? (`--plan-check-every K`)

Usage: python benches/plan_check_share.py STUDY_DIR [--every 2,3,4,6] [--boot 2000] [--seed 0]

STUDY_DIR is a study whose sample controllers (PC-, GEM-SMPC) had every plan checked
(`--plan-check-every 1`, the default). For each K the script keeps the cycles k of run r with
(k + r) mod K = 0 (the cycles a study with `--plan-check-every K` checks, with the same draws)
and recomputes every statistic of the summary's `plan_check`
(`gemsmpc.experiments.metrics.plan_check_statistics`) on them. It prints those that fall
outside the full check's bootstrap 95 % CI: runs resampled with replacement, `--boot` times.
The main job's K is the largest share whose statistics all stay inside (docs/controllers.md,
"The plan check").
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from gemsmpc.experiments.metrics import plan_check_statistics
from gemsmpc.experiments.storage import load_runs, manifest_settings, read_manifest
from gemsmpc.experiments.summary import PLAN_COLUMNS


def _flat(d: dict, prefix: str = "") -> dict[str, float]:
    out: dict[str, float] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        elif k != "cycles":
            out[prefix + k] = float(v)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study", type=Path)
    ap.add_argument("--every", default="2,3,4,6", help="shares to test, K,K,...")
    ap.add_argument("--boot", type=int, default=2000, help="bootstrap resamples of the runs")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    settings = manifest_settings(read_manifest(a.study), str(a.study))
    if settings.plan_check_draws == 0 or settings.plan_check_every != 1:
        raise SystemExit(f"{a.study}: needs a study with every plan checked "
                         f"(plan_check_every 1, draws > 0), got every "
                         f"{settings.plan_check_every}, draws {settings.plan_check_draws}")
    tables = load_runs(a.study)
    rng = np.random.default_rng(a.seed)
    for c, t in tables.items():
        if not all(k in t.column_names for k in PLAN_COLUMNS):
            continue
        runs = np.asarray(t.column("run").to_numpy())
        cycles = np.asarray(t.column("cycle").to_numpy())
        n_r, n_k = settings.runs, settings.cycles
        grid = {k: np.full((n_r, n_k), np.nan) for k in PLAN_COLUMNS}
        for k in PLAN_COLUMNS:
            grid[k][runs, cycles] = t.column(k).to_numpy()
        if np.isnan(grid["plan_objective_mc"]).all():
            continue  # not a sample controller
        full = _flat(plan_check_statistics(*(grid[k] for k in PLAN_COLUMNS)))
        boots = [_flat(plan_check_statistics(*(grid[k][idx] for k in PLAN_COLUMNS)))
                 for idx in (rng.integers(0, n_r, n_r) for _ in range(a.boot))]
        lo = {k: np.percentile([b[k] for b in boots], 2.5) for k in full}
        hi = {k: np.percentile([b[k] for b in boots], 97.5) for k in full}
        r_i, k_i = np.meshgrid(np.arange(n_r), np.arange(n_k), indexing="ij")
        for every in (int(v) for v in a.every.split(",")):
            keep = (k_i + r_i) % every == 0
            sub = _flat(plan_check_statistics(*(np.where(keep, grid[k], np.nan)
                                                for k in PLAN_COLUMNS)))
            out = [f"{k} {sub[k]:.5g} not in [{lo[k]:.5g}, {hi[k]:.5g}]" for k in full
                   if not lo[k] <= sub[k] <= hi[k]]
            print(f"{c} K={every}: " + ("every statistic inside the full check's CI" if not out
                                        else "outside: " + "; ".join(out)))
        print(f"{c} full check: " + ", ".join(f"{k} {full[k]:.5g} [{lo[k]:.5g}, {hi[k]:.5g}]"
                                              for k in ("rel_error.median", "rel_error.p95")))


if __name__ == "__main__":
    main()
