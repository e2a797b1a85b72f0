"""The candidate estimators of the sample OCP's expectations, measured (docs/method.md,
"Expectations must be averages").

    .venv/bin/python benches/bench_estimators.py --models DIR [--states 20] [--seed 0]

For each candidate set of expectation weights (row 0 of the projections A) it prints the
weights' negative mass, sum and point count per step, then solves GEM-SMPC cold at `--states`
states of a GEM-SMPC closed loop (the default controller records it) with those sets, every
other setting the default (saturated sample inputs, covariance jitter), and checks each
optimum against 10,000 Monte Carlo draws of the same policy (`check_last_plan`): the share
of optima within 10 % or 0.01 of the Monte Carlo objective, the median relative error, the
share of sample inputs outside the box, iterations and wall time. Candidates:

- `paper`: the paper's 45 random draws per step and its ridge regression (all rows).
- `mean`: the same draws and rows ≥ 1, row 0 replaced by the sample mean 1/n (the issue's
  first measurement), the paper's pair term (then exactly the U-statistic).
- `nnls`: the same draws and rows ≥ 1, row 0 the non-negative least-squares weights that
  integrate the degree ≤ 2 basis exactly (as far as possible), normalised to sum 1; product
  pair term.
- `cubature-pce`: the default rules with the truncated spectral projection (the 21 Hermite
  rows only): the covariance is the degree-2 PCE's, below the rule's own.
- `cubature`: the default (complete spectral projection on the positive rules).

At the `cubature` optima it also prints two diagnostics of the default's design choices,
against the Monte Carlo samples of the same policy (medians over states and steps 2..N):
the variance of CA50 and IMEP of the truncated degree-2 PCE and of the rule's own weighted
samples, each over the Monte Carlo variance; and the relative error of each step's MMD² with
the product-rule pair term and with the weighted U-statistic (diagonal dropped,
renormalised by 1 − Σ w²).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from typing import Any

import numpy as np
from gemsmpc.controllers import ControllerConfig, make_controller
from gemsmpc.controllers.sample import GEMSMPC
from gemsmpc.experiments import benchmark as B
from gemsmpc.models import load_models
from gemsmpc.nlp import pce
from scipy.optimize import nnls


@dataclasses.dataclass(frozen=True)
class Sets:
    """A sample-set object with the attributes the OCP and the plan check read."""

    z0: np.ndarray
    A0: np.ndarray
    z: tuple[np.ndarray, ...]
    A: tuple[np.ndarray, ...]
    pair_term: str
    indices: np.ndarray

    @property
    def expectation_weights(self) -> tuple[np.ndarray, ...]:
        return (self.A0[0], *(a[0] for a in self.A))


def _with_row0(a: np.ndarray, w: np.ndarray) -> np.ndarray:
    out = np.array(a, dtype=np.float64)
    out[0] = w
    return out


def _nnls_row(z: np.ndarray, idx: np.ndarray) -> np.ndarray:
    phi = pce.basis(z, idx)
    target = np.zeros(phi.shape[1])
    target[0] = 1.0
    w, _ = nnls(phi.T, target)
    return w / w.sum()


def candidates(horizon: int, seed: int) -> dict[str, Sets]:
    paper = pce.build_sample_sets(pce.PceSettings(estimator="paper"), horizon, seed)
    cub = pce.build_sample_sets(pce.PceSettings(), horizon, seed)
    z = (paper.z0, *paper.z)
    a = (paper.A0, *paper.A)
    idx = (paper.indices0, *([paper.indices] * len(paper.z)))

    def make(rows: list[np.ndarray], pair: str, src: Any = paper) -> Sets:
        return Sets(src.z0, rows[0], tuple(src.z), tuple(rows[1:]), pair, src.indices)

    mean = [_with_row0(ai, np.full(ai.shape[1], 1.0 / ai.shape[1])) for ai in a]
    nn = [_with_row0(ai, _nnls_row(zi, ii)) for ai, zi, ii in zip(a, z, idx, strict=True)]
    p0 = len(cub.indices0)
    p = len(cub.indices)
    trunc = [cub.A0[:p0], *(ai[:p] for ai in cub.A)]
    return {
        "paper": make(list(a), "paper"),
        "mean": make(mean, "paper"),
        "nnls": make(nn, "product"),
        "cubature-pce": make(trunc, "product", cub),
        "cubature": make([cub.A0, *cub.A], "product", cub),
    }


class WithSets(GEMSMPC):
    """GEM-SMPC on given sample sets (class attribute `SETS`)."""

    SETS: Sets

    def _sample_sets(self) -> Any:
        return self.SETS


def diagnostics(c: Any, checks: list[Any]) -> dict[str, Any]:
    """Variance ratios (truncated PCE / rule over Monte Carlo) and pair-term errors at the
    optima whose checks kept their draws (see the module doc)."""
    from gemsmpc.controllers.plan_check import weighted_mmd2

    h = c.config.mmd_bandwidth
    p = len(c._sets.indices)
    var_pce, var_rule, err_prod, err_u = [], [], [], []
    for k, v, x_ref in checks:
        samples = c.rust_nlp().samples(v)
        for i in range(2, c.horizon + 1):
            xs = np.asarray(samples[i - 1])
            w = c._sets.expectation_weights[i - 1]
            a = np.asarray(c._sets.A[i - 2])
            coef = a[:p] @ xs
            mc = k.mc_samples[i - 1]
            vm = mc.var(axis=0)[:2]
            var_pce.append(np.sum(coef[1:, :2] ** 2, axis=0) / vm)
            m = w @ xs
            var_rule.append((w @ (xs - m) ** 2)[:2] / vm)
            prod = weighted_mmd2(xs, w, x_ref, h, "product")
            s2 = float(w @ w)
            kk = np.exp(-((xs[:, None] - xs[None]) ** 2).sum(-1) / (2 * h * h))
            kr = np.exp(-((xs - x_ref) ** 2).sum(-1) / (2 * h * h))
            u_stat = 1 + (w @ kk @ w - s2) / (1 - s2) - 2 * w @ kr
            t = k.mc_terms[i - 1]
            err_prod.append(abs(prod - t) / abs(t))
            err_u.append(abs(u_stat - t) / abs(t))
    vp, vr = np.array(var_pce), np.array(var_rule)
    return {
        "var_ratio_pce_ca50_imep": np.median(vp, axis=0).tolist(),
        "var_ratio_rule_ca50_imep": np.median(vr, axis=0).tolist(),
        "mmd_rel_error_product": float(np.median(err_prod)),
        "mmd_rel_error_weighted_u": float(np.median(err_u)),
    }


def weight_stats(s: Sets) -> list[dict[str, float]]:
    return [
        {
            "points": int(w.size),
            "negative_mass": float(w[w < 0].sum()),
            "sum": float(w.sum()),
            "min": float(w.min()),
        }
        for w in s.expectation_weights
    ]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--models", required=True)
    p.add_argument("--states", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    models = load_models(args.models)
    cfg = ControllerConfig()
    gem = make_controller("gem", models, cfg)
    settings, states, _ = B.closed_loop(gem, seed=args.seed)
    refs = settings.reference()
    idx = np.unique(np.linspace(1, len(states) - 1, args.states).round().astype(int))
    out: dict[str, Any] = {"states": int(idx.size)}
    for name, sets in candidates(cfg.horizon, cfg.pce_seed).items():
        cls = type(f"Gem_{name}", (WithSets,), {"SETS": sets})
        c = cls(models, cfg)
        sols, checks, kept = [], [], []
        for j in idx:
            c.reset()
            t0 = time.perf_counter()
            sols.append(c.solve(states[j], refs[j], warm=False))
            sols[-1].wall_time = time.perf_counter() - t0
            k = c.check_last_plan(10_000, seed=int(j), keep_draws=name == "cubature")
            if k is not None:
                checks.append(k)
                if name == "cubature":
                    v, _, trim = c._last_solve
                    kept.append((k, v, trim.x_ref))
        rel = [k.error / abs(k.mc_objective) for k in checks]
        row = {
            "weights": weight_stats(sets),
            "failures": int(sum(not s.success for s in sols)),
            "iterations_median": float(np.median([s.iterations for s in sols])),
            "wall_ms_median": 1e3 * float(np.median([s.wall_time for s in sols])),
            "ocp_objective_median": float(np.median([k.ocp_objective for k in checks])),
            "mc_objective_median": float(np.median([k.mc_objective for k in checks])),
            "within_10pct_or_0.01": float(np.mean([k.agrees(0.10, 0.01) for k in checks])),
            "rel_error_median": float(np.median(rel)),
            "rel_error_p95": float(np.percentile(rel, 95)),
            "u_out_share_median": float(np.median([k.u_out_share for k in checks])),
        }
        if kept:
            row["diagnostics"] = diagnostics(c, kept)
        out[name] = row
        neg = ", ".join(f"{w['negative_mass']:.2f}" for w in row["weights"])
        print(
            f"{name:<13} points {[w['points'] for w in row['weights']]} negative mass [{neg}]"
            f" | it {row['iterations_median']:.0f} {row['wall_ms_median']:.0f} ms"
            f" fail {row['failures']} | OCP {row['ocp_objective_median']:.4f}"
            f" MC {row['mc_objective_median']:.4f} within {100 * row['within_10pct_or_0.01']:.0f}%"
            f" rel med {row['rel_error_median']:.3f} p95 {row['rel_error_p95']:.3f}"
            f" u out {100 * row['u_out_share_median']:.1f}%",
            flush=True,
        )
        if kept:
            print("  diagnostics (medians, Monte Carlo = 1):", json.dumps(row["diagnostics"]))
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
