"""Figures of the closed-loop study (the paper's Figs. exp:ca50 and exp:mean, solve times).

Inputs are the per-controller grids of `gemsmpc.experiments.summary.controller_arrays`
((R, K) arrays, physical units). Rendering uses `matplotlib.figure.Figure` with the Agg
canvas: no pyplot state, no display.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from gemsmpc.controllers.table import colour, label
from gemsmpc.experiments.metrics import CA50_LOWER, CA50_UPPER
from gemsmpc.report.png import save_png

BAND = (5.0, 95.0)  # percentiles of the shaded band across runs
CYCLE_TIME_S = 0.08  # one engine cycle at 1,500 rpm
PAPER_SOLVE_TIME_S = 1.25  # GEM-SMPC's mean solve time in the paper
_PNG_META = {"Software": None}  # reproducible bytes


def _save(fig: Figure, path: Path) -> Path:
    return save_png(fig, path, dpi=130, metadata=_PNG_META)


def _phase_lines(ax: Any, ref_imep: np.ndarray) -> None:
    for k in np.flatnonzero(np.diff(ref_imep) != 0) + 1:
        ax.axvline(k - 0.5, color="0.85", lw=0.8, zorder=0)


def plot_ca50_trajectories(arrays: Mapping[str, Mapping[str, Any]], path: Path) -> Path:
    """One panel per controller: mean CA50 (bold), 5–95 % band across runs, set point,
    constraint box [2, 13] (the paper's Fig. exp:ca50)."""
    names = list(arrays)
    ncols = 2 if len(names) > 1 else 1
    nrows = int(np.ceil(len(names) / ncols))
    fig = Figure(figsize=(6.0 * ncols, 3.0 * nrows), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False, sharex=True, sharey=True)
    for ax, name in zip(axes.ravel(), names, strict=False):
        a = arrays[name]
        y = a["traj"].ca50
        k = np.arange(y.shape[1])
        lo, hi = np.percentile(y, BAND, axis=0)
        c = colour(name) or "k"
        _phase_lines(ax, a["traj"].ref_imep)
        ax.fill_between(k, lo, hi, color=c, alpha=0.25, lw=0, label=f"{BAND[0]:g}–{BAND[1]:g} %")
        ax.plot(k, y.mean(axis=0), color=c, lw=2.0, label="mean")
        ax.plot(k, a["traj"].ref_ca50, "k--", lw=1.0, label="set point")
        for bound in (CA50_LOWER, CA50_UPPER):
            ax.axhline(bound, color="0.4", lw=0.8, ls=":")
        ax.set_title(f"{label(name)} ({y.shape[0]} runs)")
        ax.set_ylabel("CA50 [°CA]")
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(names) :]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel("cycle")
    axes.ravel()[0].legend(loc="upper right", fontsize=8)
    return _save(fig, path)


def plot_mean_trajectories(arrays: Mapping[str, Mapping[str, Any]], path: Path) -> Path:
    """Mean CA50 (top) and mean IMEP (bottom) of every controller against the reference
    (the paper's Fig. exp:mean)."""
    fig = Figure(figsize=(8.0, 6.0), layout="constrained")
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    first = next(iter(arrays.values()))["traj"]
    k = np.arange(first.ca50.shape[1])
    for ax in (ax1, ax2):
        _phase_lines(ax, first.ref_imep)
    for name, a in arrays.items():
        t = a["traj"]
        c = colour(name)
        lab = label(name)
        ax1.plot(k, t.ca50.mean(axis=0), color=c, lw=1.5, label=lab)
        ax2.plot(k, t.imep.mean(axis=0), color=c, lw=1.5, label=lab)
    ax1.plot(k, first.ref_ca50, "k--", lw=1.0, label="reference")
    ax2.step(k, first.ref_imep, "k--", lw=1.0, where="mid", label="reference")
    ax1.set_ylabel("mean CA50 [°CA]")
    ax2.set_ylabel("mean IMEP [bar]")
    ax2.set_xlabel("cycle")
    ax1.legend(fontsize=8, ncol=3)
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_solve_times(arrays: Mapping[str, Mapping[str, Any]], path: Path) -> Path:
    """Histogram of solve times per controller (log axis), with the 80 ms engine cycle and
    the paper's 1.25 s mean."""
    fig = Figure(figsize=(8.0, 3.5), layout="constrained")
    ax = fig.subplots()
    all_t = np.concatenate([np.ravel(a["solve_time_s"]) for a in arrays.values()])
    lo = max(float(np.min(all_t)), 1e-5)
    hi = max(float(np.max(all_t)), PAPER_SOLVE_TIME_S) * 1.2
    bins = np.geomspace(lo, hi, 60)
    for name, a in arrays.items():
        ax.hist(
            np.clip(np.ravel(a["solve_time_s"]), bins[0], bins[-1]),
            bins=bins,
            histtype="step",
            lw=1.5,
            color=colour(name),
            label=label(name),
        )
    ax.axvline(CYCLE_TIME_S, color="k", ls=":", lw=1.0, label="one cycle (80 ms)")
    ax.axvline(PAPER_SOLVE_TIME_S, color="k", ls="--", lw=1.0, label="paper GEM-SMPC mean (1.25 s)")
    ax.set_xscale("log")
    ax.set_xlabel("solve time [s]")
    ax.set_ylabel("solves")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_predicted_distributions(plans: Mapping[str, Any], cycle: int, path: Path) -> Path:
    """The distributions the controllers plan for at one cycle (the paper's figure of
    predicted distributions): one row per controller, one column per predicted step
    i = 1..N, CA50 against IMEP. Sample controllers: the OCP's predicted samples (marker area
    ∝ expectation weight) and a Monte Carlo cloud of the same policy (grey); every
    controller: the predicted mean (×) and its 2σ ellipse; the reference (★).

    `plans[name]`: a `gemsmpc.report.plans.CyclePlan` (physical units)."""
    names = list(plans)
    n = max(p.solution.x_mean.shape[0] - 1 for p in plans.values())
    fig = Figure(figsize=(2.9 * n, 2.7 * len(names)), layout="constrained")
    axes = fig.subplots(len(names), n, squeeze=False)
    t = np.linspace(0.0, 2.0 * np.pi, 100)
    circle = np.stack([np.cos(t), np.sin(t)])
    for row, name in enumerate(names):
        p = plans[name]
        sol = p.solution
        c = colour(name) or "k"
        for i in range(1, n + 1):
            ax = axes[row, i - 1]
            if i - 1 < len(p.mc_samples):
                mc = p.mc_samples[i - 1]
                ax.scatter(mc[:, 0], mc[:, 1], s=2, color="0.6", alpha=0.3, lw=0,
                           label="Monte Carlo, same policy")
            if i - 1 < len(sol.x_samples):
                xs, w = sol.x_samples[i - 1], sol.sample_weights[i - 1]
                area = 400.0 * np.clip(w, 0.0, None) / max(float(np.max(np.abs(w))), 1e-12)
                ax.scatter(xs[:, 0], xs[:, 1], s=area + 2.0, color=c, alpha=0.7, lw=0,
                           label="OCP samples (area ∝ weight)")
            if i < sol.x_mean.shape[0]:
                m, cov = sol.x_mean[i], sol.x_cov[i][:2, :2]
                ax.plot(m[0], m[1], "x", color="k", ms=7, mew=1.5, label="predicted mean")
                ev, evec = np.linalg.eigh(0.5 * (cov + cov.T))
                ell = evec @ (2.0 * np.sqrt(np.clip(ev, 0.0, None))[:, None] * circle)
                ax.plot(m[0] + ell[0], m[1] + ell[1], color="k", lw=0.8, label="2σ")
            ax.plot(sol.x_ref[0], sol.x_ref[1], "*", color="k", ms=9, label="reference")
            ax.set_title(f"{label(name)}: step {i}", fontsize=9)
            ax.grid(alpha=0.3)
            if i == 1:
                ax.set_ylabel("IMEP [bar]")
            if row == len(names) - 1:
                ax.set_xlabel("CA50 [°CA]")
        axes[row, 0].legend(fontsize=6, loc="best")
    fig.suptitle(f"Predicted distributions at cycle {cycle} of run 0", fontsize=10)
    return _save(fig, path)


def plot_tradeoff(summary: Mapping[str, Any], path: Path) -> Path:
    """The trade-offs a control engineer weighs, one point per controller with its 95 % CI
    cross: CA50 variance [°CA²] against IMEP RMSE [bar] (left), share CA50 ≥ 13 against
    share CA50 ≤ 2 [%] (right). `summary` is a study's summary.json."""
    ctrls = summary["controllers"]
    fig = Figure(figsize=(10, 4.2))
    pairs = (("rmse_imep", "ca50_variance", 1.0, "RMSE IMEP [bar]", "CA50 variance [°CA²]"),
             ("share_ca50_le_2", "share_ca50_ge_13", 100.0, "share CA50 ≤ 2 [%]",
              "share CA50 ≥ 13 [%]"))
    for i, (mx, my, scale, xl, yl) in enumerate(pairs):
        ax = fig.add_subplot(1, 2, i + 1)
        for c, e in ctrls.items():
            ci = e.get("ci95", {})
            x, y = scale * e[mx], scale * e[my]
            xe = [[x - scale * ci[mx][0]], [scale * ci[mx][1] - x]] if mx in ci else None
            ye = [[y - scale * ci[my][0]], [scale * ci[my][1] - y]] if my in ci else None
            ax.errorbar(x, y, xerr=xe, yerr=ye, fmt="o", color=colour(c), capsize=3,
                        label=label(c))
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.grid(alpha=0.3)
    fig.axes[0].legend(fontsize=7, loc="best")
    fig.suptitle("Trade-offs: lower-left is better (95 % CI crosses)")
    fig.tight_layout()
    return _save(fig, path)
