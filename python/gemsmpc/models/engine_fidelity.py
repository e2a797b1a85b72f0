"""Conditional fidelity of the uncertainty models against the virtual engine's true
residual law: the evaluation states, the grid, the targets of issue 11, the lobe share, the
done criterion and the closed-loop visit weights.

This is the engine's module of the models layer: every number here is the engine's (its
operating region in (CA50 °CA, IMEP bar)). :mod:`gemsmpc.models.evaluation` uses it only
when the plant provides its true residual law (:func:`gemsmpc.models.truth.truth_law`),
which of the shipped systems only the virtual engine does.

Grid: CA50 ∈ {2, 4, 6, 7, 8, 10, 12} °CA × IMEP ∈ {2.2, 2.6, 3.0, 3.4, 3.9} bar (35 states),
the closed-loop operating region and its boundary. "Core" states: IMEP ≥ 2.6 bar and CA50
in 4–10 °CA (where the closed loop operates and the data is dense).

Targets (per model, every grid state; all against the engine's true r(x, w)):

- CA50 std within 6 % of the truth at core states, within 10 % elsewhere;
- IMEP std within 12 %;
- CA50 skewness within 0.3 (absolute);
- lobe share P(r_CA50 > 5 °CA) within a factor 1.25 where the truth's is ≥ 1 %;
- |mean CA50 residual| ≤ 0.1 °CA (the truth's conditional mean is zero);
- truth ceiling (simulated plants only): std (both components) within 3 %, lobe share within
  10 % (where the truth's is ≥ 1 %).

Visit weights (:data:`VISIT_WEIGHTS`): the share of closed-loop cycles whose state is
nearest to each grid state (in normalised-like units: CA50 / 2 °CA, IMEP / 0.4 bar), from
the NMPC closed loop on the study protocol (see :data:`VISIT_PROVENANCE`); they weigh the
per-state energy distances into one number per model (:func:`visit_weighted`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from gemsmpc.models.networks import F64

#: The paper's two conditional states and the six earlier ones (CA50 °CA, IMEP bar).
PAPER_POINTS = ((7.0, 3.0), (2.0, 2.2))
GRID_POINTS = ((4.0, 2.6), (4.0, 3.4), (10.0, 2.6), (10.0, 3.4), (12.0, 3.9), (6.5, 2.5))
#: Summary key of the lobe share P(r_CA50 > 5 °CA).
LOBE_KEY = "p_ca50_gt_5"
#: The note on f̂'s noise floor against the engine's own f.
NOISE_FLOOR_NOTE = ("noise floor = RMSE of the engine's own f on the same records; for DPmax "
                    "f gives D(f_CA50, f_IMEP), not E[D], so f̂ may undercut it there")
GRID_CA50 = (2.0, 4.0, 6.0, 7.0, 8.0, 10.0, 12.0)
GRID_IMEP = (2.2, 2.6, 3.0, 3.4, 3.9)
LOBE_THRESHOLD = 5.0  # °CA
NEAREST_SCALE = (2.0, 0.4)  # °CA, bar: the distance used to assign visits to grid states
#: Half-widths of "data near" a conditional state (CA50 °CA, IMEP bar).
NEAR_TOLERANCE = (0.5, 0.1)

TARGETS: dict[str, float] = {
    "ca50_std_core": 0.06,
    "ca50_std_other": 0.10,
    "imep_std": 0.12,
    "ca50_skewness": 0.3,
    "lobe_factor": 1.25,
    "lobe_min_truth": 0.01,
    "ca50_mean": 0.1,
}
CEILING_TARGETS: dict[str, float] = {"std": 0.03, "lobe": 0.10, "lobe_min_truth": 0.01}


def grid_points() -> tuple[tuple[float, float], ...]:
    """The 35 grid states (CA50, IMEP), IMEP-major."""
    return tuple((c, i) for i in GRID_IMEP for c in GRID_CA50)


#: The states evaluated by default: the paper's two, the earlier six, then the rest of the
#: grid (35 states).
ALL_POINTS = PAPER_POINTS + GRID_POINTS + tuple(
    p for p in grid_points() if not any(np.allclose(p, q) for q in PAPER_POINTS + GRID_POINTS))


def on_grid(state: Sequence[float]) -> bool:
    return any(np.allclose(state, p) for p in grid_points())


def is_core(state: Sequence[float]) -> bool:
    """IMEP ≥ 2.6 bar and CA50 in [4, 10] °CA."""
    return bool(state[1] >= 2.6 - 1e-12 and 4.0 - 1e-12 <= state[0] <= 10.0 + 1e-12)


def lobe_share(samples: F64) -> float:
    """P(r_CA50 > 5 °CA) of samples (n, 2) (physical)."""
    return float(np.mean(np.asarray(samples)[:, 0] > LOBE_THRESHOLD))


def _worst(items: list[tuple[float, list[float]]], limit: float, larger_is_worse: bool = True
           ) -> dict[str, Any]:
    if not items:
        return {"worst": None, "state": None, "limit": limit, "passed": True, "n_states": 0}
    vals = [v for v, _ in items]
    j = int(np.argmax(vals)) if larger_is_worse else int(np.argmin(vals))
    return {"worst": float(vals[j]), "state": list(items[j][1]), "limit": limit,
            "passed": bool(max(vals) <= limit), "n_states": len(items)}


def check(conditional: Sequence[Mapping[str, Any]], name: str, ceiling: bool = False
          ) -> dict[str, Any]:
    """Worst case of each target for model ``name`` over the grid states of the evaluation's
    ``conditional`` entries (``truth`` and ``models[name]`` rows with ``std``, ``skewness``,
    ``mean``, ``p_ca50_gt_5``). ``ceiling``: the truth-ceiling targets instead."""
    grid = [e for e in conditional if on_grid(e["state"]) and name in e["models"]]
    res: dict[str, Any] = {"model": name, "n_grid_states": len(grid)}
    lobes = []
    for e in grid:
        t, g = e["truth"], e["models"][name]
        if t[LOBE_KEY] >= TARGETS["lobe_min_truth"]:
            lobes.append((e["state"], t[LOBE_KEY], g[LOBE_KEY]))
    if ceiling:
        res["std"] = _worst([(max(abs(e["models"][name]["std"][j] / e["truth"]["std"][j] - 1)
                                  for j in (0, 1)), e["state"]) for e in grid],
                            CEILING_TARGETS["std"])
        res["lobe"] = _worst([(abs(gl / tl - 1), s) for s, tl, gl in lobes],
                             CEILING_TARGETS["lobe"])
        keys = ("std", "lobe")
    else:
        def rel(e: Mapping[str, Any], j: int) -> float:
            return abs(e["models"][name]["std"][j] / e["truth"]["std"][j] - 1)

        res["ca50_std_core"] = _worst([(rel(e, 0), e["state"]) for e in grid
                                       if is_core(e["state"])], TARGETS["ca50_std_core"])
        res["ca50_std_other"] = _worst([(rel(e, 0), e["state"]) for e in grid
                                        if not is_core(e["state"])], TARGETS["ca50_std_other"])
        res["imep_std"] = _worst([(rel(e, 1), e["state"]) for e in grid], TARGETS["imep_std"])
        res["ca50_skewness"] = _worst(
            [(abs(e["models"][name]["skewness"][0] - e["truth"]["skewness"][0]), e["state"])
             for e in grid], TARGETS["ca50_skewness"])
        res["lobe_factor"] = _worst(
            [(max(gl / tl, tl / gl) if gl > 0 else float("inf"), s) for s, tl, gl in lobes],
            TARGETS["lobe_factor"])
        res["ca50_mean"] = _worst([(abs(e["models"][name]["mean"][0]), e["state"])
                                   for e in grid], TARGETS["ca50_mean"])
        keys = ("ca50_std_core", "ca50_std_other", "imep_std", "ca50_skewness", "lobe_factor",
                "ca50_mean")
    res["passed"] = bool(grid) and all(res[k]["passed"] for k in keys)
    res["targets"] = dict(CEILING_TARGETS if ceiling else TARGETS)
    return res


# --- closed-loop visit weights --------------------------------------------------------------

#: Share of closed-loop cycles nearest to each grid state (same order as :func:`grid_points`).
#: Measured by ``benches/grid_visits.py`` (see :data:`VISIT_PROVENANCE`).
VISIT_WEIGHTS: tuple[float, ...] = (
    0.00233, 0.04250, 0.06200, 0.03333, 0.03183, 0.02567, 0.02483,
    0.00583, 0.02117, 0.02617, 0.03050, 0.03500, 0.02217, 0.00483,
    0.00300, 0.03433, 0.06767, 0.06800, 0.05567, 0.02617, 0.00417,
    0.00117, 0.02467, 0.04417, 0.03400, 0.02350, 0.00367, 0.00083,
    0.00133, 0.02850, 0.07167, 0.05383, 0.05983, 0.02333, 0.00233,
)
VISIT_PROVENANCE = ("NMPC closed loop, study protocol (50 runs x 120 cycles, study seed 0, "
                    "IMEP 2.8/2.2/3.2/3.9 bar), f̂ of the 50,000-cycle data set (seed 0); fixed "
                    "weights measured once (benches/grid_visits.py)")


def nearest_grid_counts(states: F64) -> F64:
    """Visits per grid state: each state (n, 2|3) counted at its nearest grid state (distance
    in units of :data:`NEAREST_SCALE`). Returns (35,) counts."""
    s = np.asarray(states, dtype=np.float64)[:, :2]
    s = s[np.all(np.isfinite(s), axis=1)]
    g = np.asarray(grid_points())
    d = (((s[:, None, :] - g[None]) / np.asarray(NEAREST_SCALE)) ** 2).sum(-1)
    return np.bincount(np.argmin(d, axis=1), minlength=len(g)).astype(np.float64)


def visit_weights() -> tuple[F64, str]:
    """(weights (35,) summing to 1, provenance); uniform if none were measured."""
    n = len(grid_points())
    if len(VISIT_WEIGHTS) == n:
        w = np.asarray(VISIT_WEIGHTS, dtype=np.float64)
        return w / w.sum(), VISIT_PROVENANCE
    return np.full(n, 1.0 / n), "uniform over the grid (no closed-loop visit weights stored)"


def visit_weighted(conditional: Sequence[Mapping[str, Any]], names: Sequence[str],
                   key: str = "energy_distance") -> dict[str, Any]:
    """Σ_s π_s · row[key] over the grid states for each model name, plus the sampling floor
    (``truth_resample``) and its standard error (``floor_se``, from the per-state floor
    values), with the weights π and their provenance."""
    w, prov = visit_weights()
    index = {tuple(np.round(p, 6)): i for i, p in enumerate(grid_points())}
    out: dict[str, Any] = {"weights_provenance": prov, "statistic": key, "models": {}}
    per_state: dict[str, list[float]] = {}
    for e in conditional:
        i = index.get(tuple(np.round(e["state"], 6)))
        if i is None:
            continue
        for name in [*names, "truth_resample"]:
            if name in e["models"]:
                per_state.setdefault(name, [0.0, 0.0])
                per_state[name][0] += w[i] * float(e["models"][name][key])
                per_state[name][1] += w[i]
    for name, (s, tot) in per_state.items():
        out["models"][name] = s / tot if tot > 0 else None
    # the floor's standard error: Σ π_s² · (truth-resample value)², a sampling-noise scale
    floor = [(w[index[tuple(np.round(e["state"], 6))]], float(e["models"]["truth_resample"][key]))
             for e in conditional if tuple(np.round(e["state"], 6)) in index
             and "truth_resample" in e["models"]]
    if floor:
        tot = sum(wi for wi, _ in floor)
        out["floor_se"] = float(np.sqrt(sum((wi / tot) ** 2 * v * v for wi, v in floor)))
    out["weights"] = {f"({p[0]:g}, {p[1]:g})": float(wi) for p, wi in zip(grid_points(), w,
                                                                          strict=True)}
    return out


# --- the engine's done criterion and grid table (moved from gemsmpc.models.evaluation) -----


def done_criterion(conditional: list[dict[str, Any]], point: tuple[float, float] = (7.0, 3.0),
                   rel_tol: float = 0.2) -> dict[str, Any]:
    """At ``point``: generated CA50 std within ``rel_tol`` of the truth's, and the CA50–IMEP
    correlation of the truth's sign, for each model."""
    entry = next((e for e in conditional if np.allclose(e["state"], point)), None)
    if entry is None:
        return {"point": list(point), "available": False}
    t_std = entry["truth"]["std"][0]
    t_corr = entry["truth"]["corr"]
    out: dict[str, Any] = {"point": list(point), "truth_ca50_std": t_std, "truth_corr": t_corr}
    for name in [k for k in entry["models"] if k != "truth_resample"]:
        row = entry["models"][name]
        ratio = row["std"][0] / t_std
        out[name] = {
            "ca50_std": row["std"][0],
            "ca50_std_rel_error": ratio - 1.0,
            "corr": row["corr"],
            "std_within_tolerance": bool(abs(ratio - 1.0) <= rel_tol),
            "corr_sign_matches": bool(np.sign(row["corr"]) == np.sign(t_corr)),
        }
        out[name]["passed"] = out[name]["std_within_tolerance"] and out[name]["corr_sign_matches"]
    return out


def format_done_criterion(d: Mapping[str, Any]) -> list[str]:
    """The done-criterion lines of :func:`done_criterion`'s result."""
    lines = []
    for name in [k for k in d if isinstance(d[k], dict) and "passed" in d[k]]:
        r = d[name]
        lines.append(f"done criterion at {tuple(d['point'])} [{name}]: CA50 std "
                     f"{r['ca50_std']:.3f} vs truth {d['truth_ca50_std']:.3f} "
                     f"({100 * r['ca50_std_rel_error']:+.1f} %), corr {r['corr']:.2f} vs "
                     f"{d['truth_corr']:.2f} -> {'PASS' if r['passed'] else 'FAIL'}")
    return lines


def format_fidelity(summary: dict[str, Any]) -> str:
    """The grid table (per state: truth and each uncertainty model's CA50 / IMEP std, CA50
    skewness, lobe share, mean, energy distance) and the worst case of each target."""
    names = [*summary["uncertainty_models"], "gaussian"]
    lines = [f"conditional fidelity over the grid (vs the engine's r(x, w); std relative to "
             f"the truth; '*' = core state): models {', '.join(names)}"]
    lines.append(f"{'state':13s} {'model':14s} {'std CA50':>8s} {'IMEP':>7s} {'skew':>6s} "
                 f"{'P(>5)':>7s} {'mean':>7s} {'energy':>7s}")
    for e in summary["conditional"]:
        if not e.get("on_grid"):
            continue
        t = e["truth"]
        st = f"({e['state'][0]:g}, {e['state'][1]:g}){'*' if e.get('core') else ''}"
        lines.append(f"{st:13s} {'truth':14s} {t['std'][0]:8.3f} {t['std'][1]:7.4f} "
                     f"{t['skewness'][0]:+6.2f} {t[LOBE_KEY]:7.4f} {t['mean'][0]:+7.3f} "
                     f"{e['models']['truth_resample']['energy_distance']:7.4f}")
        for k in names:
            r = e["models"][k]
            lines.append(f"{'':13s} {k:14s} {100 * (r['std_ratio'][0] - 1):+7.1f}% "
                         f"{100 * (r['std_ratio'][1] - 1):+6.1f}% "
                         f"{r['skewness'][0] - t['skewness'][0]:+6.2f} "
                         f"{r[LOBE_KEY]:7.4f} {r['mean'][0]:+7.3f} "
                         f"{r['energy_distance']:7.4f}")
    for k, f in summary["fidelity"].items():
        parts = []
        for key, v in f.items():
            if isinstance(v, dict) and "worst" in v and v["worst"] is not None:
                parts.append(f"{key} {v['worst']:.3f}/{v['limit']:g}"
                             f"{'' if v['passed'] else '!'}")
        lines.append(f"targets [{k}]: {'PASS' if f['passed'] else 'FAIL'}  " + ", ".join(parts))
    vw = summary.get("visit_weighted_energy")
    if vw:
        lines.append("visit-weighted energy distance (" + vw["weights_provenance"] + "): "
                     + ", ".join(f"{k} {v:.4f}" for k, v in vw["models"].items()
                                 if v is not None))
    return "\n".join(lines)
