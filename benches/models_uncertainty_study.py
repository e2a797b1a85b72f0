"""Uncertainty-model study: conditional fidelity of every type over the grid, per seed, and
the decoder's cost in the OCP per size.

    python benches/models_uncertainty_study.py --data results/data --seeds 0 1 2 \\
        --out results/unc_study
    python benches/models_uncertainty_study.py --decoder-cost-only

Per training seed S: `train_models` with TrainConfig(seed=S) (f̂, the default uncertainty
type, the Gaussian model: exactly `gemsmpc train --seed S`), then every other type on the
same f̂ residuals with the stream `gemsmpc train --uncertainty K --seed S` uses
(`train_uncertainty`), then one `evaluate_models` of all of them (evaluation seed 0, so
every training seed is compared with the same truth draws). Writes
`OUT/evaluation_seed{S}.json`, `OUT/fidelity.md` (worst case per target, type and seed, and
the per-state table), the grid figures of seed 0 with every type and (`--save-models`) the
model sets. Lobe shares from 10⁶ draws where the truth's is ≥ 0.5 % (`--lobe-samples`).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

KINDS = ("energy", "wae", "wae-paper", "truth")


def decoder_cost(repeats: int = 2000) -> list[str]:
    """Rust decoder cost per size (45 samples = one OCP step's batch, SiLU)."""
    from gemsmpc.models.networks import MlpSpec, build_mlp, deterministic_torch

    rng = np.random.default_rng(0)
    x = rng.standard_normal((45, 4))
    lam = rng.standard_normal((45, 2))
    lines = ["| decoder | parameters | forward µs | jacobian µs | contracted Hessian µs |",
             "|---|---|---|---|---|"]
    for hidden in ((30, 30, 30), (45, 45, 45), (60, 60, 60), (30, 30, 30, 30), (20, 20, 20)):
        with deterministic_torch(0):
            spec = MlpSpec.from_torch(build_mlp([4, *hidden, 2], "silu"))
        net = spec.to_core()
        cells = []
        for fn in (lambda n=net: n.forward(x), lambda n=net: n.jacobian(x),
                   lambda n=net: n.hessian_contracted(x, lam)):
            fn()
            best = np.inf
            for _ in range(3):  # best of three blocks: the machine is shared
                t = time.perf_counter()
                for _ in range(repeats // 3):
                    fn()
                best = min(best, (time.perf_counter() - t) / (repeats // 3))
            cells.append(f"{1e6 * best:.1f}")
        lines.append(f"| {'×'.join(map(str, hidden))} | {spec.n_parameters()} | "
                     + " | ".join(cells) + " |")
    return lines


def _fmt_worst(f: dict[str, Any]) -> str:
    out = []
    for key, v in f.items():
        if isinstance(v, dict) and "worst" in v and v["worst"] is not None:
            st = f"({v['state'][0]:g}, {v['state'][1]:g})"
            val = f"{100 * v['worst']:.1f} %" if key.endswith("std") or key in (
                "ca50_std_core", "ca50_std_other", "imep_std", "lobe") else f"{v['worst']:.3f}"
            if key == "lobe_factor":
                val = f"×{v['worst']:.2f}"
            out.append(f"{val} {st}{'' if v['passed'] else ' **miss**'}")
    return " | ".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path)
    ap.add_argument("--out", type=Path, default=Path("results/unc_study"))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    ap.add_argument("--eval-samples", type=int, default=100_000)
    ap.add_argument("--lobe-samples", type=int, default=1_000_000,
                    help="draws for the lobe shares at states whose truth share is >= 0.5 %%")
    ap.add_argument("--energy", type=json.loads, default=None, metavar="JSON",
                    help="EnergyConfig field changes for the energy type, e.g. "
                         "'{\"epochs\": 600}'")
    ap.add_argument("--decoder-cost-only", action="store_true")
    ap.add_argument("--save-models", action="store_true",
                    help="write OUT/models_seed{S}_{type}/ (each with the seed's f̂)")
    a = ap.parse_args()
    cost = decoder_cost()
    print("\n".join(cost), flush=True)
    if a.decoder_cost_only:
        return
    if a.data is None:
        ap.error("--data is required")

    from gemsmpc.models import TrainConfig, train_models
    from gemsmpc.models.evaluation import (
        EvaluationConfig,
        evaluate_models,
        format_fidelity,
        row_name,
    )
    from gemsmpc.models.io import _jsonable
    from gemsmpc.models.training import train_uncertainty
    from gemsmpc.models.uncertainty import get_type
    from gemsmpc.plant.dataset import load_dataset
    from gemsmpc.plant.engine import VirtualEngine
    from gemsmpc.report.engine_figures import plot_fidelity_grid, plot_visit_energy

    a.out.mkdir(parents=True, exist_ok=True)
    ds = load_dataset(a.data)
    eng = VirtualEngine()
    first, rest = a.kinds[0], a.kinds[1:]
    md = ["# Uncertainty-model fidelity study", "",
          f"data {a.data}, seeds {a.seeds}, {a.eval_samples} draws per state; worst case over "
          f"the 35 grid states (value, state); targets in gemsmpc.models.engine_fidelity", ""]
    summaries: dict[int, Any] = {}
    for seed in a.seeds:
        def cfg_of(kind: str) -> Any:
            c = get_type(kind).default_config()
            if kind == "energy" and a.energy:
                c = replace(c, **a.energy)
            return c

        t0 = time.perf_counter()
        base = train_models(ds, TrainConfig(seed=seed, uncertainty=first,
                                            uncertainty_config=cfg_of(first)), engine=eng)
        times = {first: base.info["training"]["timings"]["uncertainty_s"],
                 "fhat": base.info["training"]["timings"]["prediction_s"]}
        others = {}
        for kind in rest:
            t1 = time.perf_counter()
            others[row_name(kind)], _ = train_uncertainty(ds, base.prediction, kind,
                                                          cfg_of(kind), seed, engine=eng)
            times[kind] = time.perf_counter() - t1
        if a.save_models:
            from gemsmpc.models import save_models

            save_models(base, a.out / f"models_seed{seed}_{first}")
            for name, mdl in others.items():
                save_models(replace(base, uncertainty=mdl), a.out / f"models_seed{seed}_{name}")
        t1 = time.perf_counter()
        ev = evaluate_models(base, ds, eng, EvaluationConfig(n_samples=a.eval_samples, seed=0,
                                                          n_lobe_samples=a.lobe_samples),
                             others=others)
        times["evaluation"] = time.perf_counter() - t1
        s = ev.summary
        s["timings"] = times
        summaries[seed] = s
        (a.out / f"evaluation_seed{seed}.json").write_text(
            json.dumps(_jsonable(s), indent=1, allow_nan=False) + "\n")
        print(f"seed {seed}: {time.perf_counter() - t0:.0f} s, timings "
              + ", ".join(f"{k} {v:.0f} s" for k, v in times.items()), flush=True)
        print(format_fidelity(s), flush=True)
        if seed == a.seeds[0]:
            plot_fidelity_grid(s, a.out / "models_fidelity_grid.png")
            plot_visit_energy(s, a.out / "models_visit_energy.png")

    names = [row_name(k) for k in a.kinds]
    md += ["## Worst case per target", ""]
    for name in names:
        md.append(f"### {summaries[a.seeds[0]]['labels'][name]}")
        md.append("")
        keys = [k for k, v in summaries[a.seeds[0]]["fidelity"][name].items()
                if isinstance(v, dict) and "worst" in v]
        md.append("| seed | " + " | ".join(keys) + " | all |")
        md.append("|---" * (len(keys) + 2) + "|")
        for seed, s in summaries.items():
            f = s["fidelity"][name]
            md.append(f"| {seed} | {_fmt_worst(f)} | {'pass' if f['passed'] else 'FAIL'} |")
        md.append("")
    md += ["## Visit-weighted energy distance (seeds " + ", ".join(map(str, a.seeds)) + ")", "",
           f"weights: {summaries[a.seeds[0]]['visit_weighted_energy']['weights_provenance']}", "",
           "| model | " + " | ".join(f"seed {s}" for s in a.seeds) + " |",
           "|---" * (len(a.seeds) + 1) + "|"]
    for name in [*names, "gaussian", "truth_resample"]:
        vals = [summaries[s]["visit_weighted_energy"]["models"].get(name) for s in a.seeds]
        md.append(f"| {name} | " + " | ".join(f"{v:.4f}" for v in vals) + " |")
    md += ["", "## Per grid state (truth; each model: CA50 std error, IMEP std error, "
           "skewness difference, lobe share, mean, over the seeds: min … max)", ""]
    md.append("| state | truth std CA50 / IMEP, skew, P(>5) | "
              + " | ".join(names) + " |")
    md.append("|---" * (len(names) + 2) + "|")
    s0 = summaries[a.seeds[0]]
    for i, e in enumerate(s0["conditional"]):
        if not e["on_grid"]:
            continue
        t = e["truth"]
        cells = []
        for name in names:
            rows = [summaries[s]["conditional"][i]["models"][name] for s in a.seeds]
            es0 = [100 * (r["std_ratio"][0] - 1) for r in rows]
            es1 = [100 * (r["std_ratio"][1] - 1) for r in rows]
            sk = [r["skewness"][0] - t["skewness"][0] for r in rows]
            lo = [r["p_ca50_gt_5"] for r in rows]
            mu = [r["mean"][0] for r in rows]
            cells.append(f"{min(es0):+.1f}…{max(es0):+.1f} %, {min(es1):+.1f}…{max(es1):+.1f} %,"
                         f" {min(sk):+.2f}…{max(sk):+.2f}, {min(lo):.4f}…{max(lo):.4f}, "
                         f"{min(mu):+.3f}…{max(mu):+.3f}")
        md.append(f"| ({e['state'][0]:g}, {e['state'][1]:g}){'*' if e['core'] else ''} | "
                  f"{t['std'][0]:.3f} / {t['std'][1]:.4f}, {t['skewness'][0]:+.2f}, "
                  f"{t['p_ca50_gt_5']:.4f} | " + " | ".join(cells) + " |")
    md += ["", "## Training times [s]", "",
           "| seed | " + " | ".join(summaries[a.seeds[0]]["timings"]) + " |",
           "|---" * (len(summaries[a.seeds[0]]["timings"]) + 1) + "|"]
    for seed, s in summaries.items():
        md.append(f"| {seed} | " + " | ".join(f"{v:.0f}" for v in s["timings"].values()) + " |")
    md += ["", "## Decoder cost (Rust, 45 samples, SiLU, best of 3 blocks)", "", *cost, ""]
    (a.out / "fidelity.md").write_text("\n".join(md))
    print(f"wrote {a.out / 'fidelity.md'}")


if __name__ == "__main__":
    main()
