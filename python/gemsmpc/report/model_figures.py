"""Figures of the learned models (the paper's uncertainty figures and training diagnostics).

Each ``plot_*`` writes one PNG (Agg canvas, no pyplot state) and returns its path. Inputs are
the ``samples`` of :class:`gemsmpc.models.evaluation.Evaluation` (physical residuals).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.colors import PowerNorm
from matplotlib.figure import Figure

from gemsmpc.report.png import save_png

MARGINAL_SCATTER_NAME = "models_marginal_scatter.png"
MARGINAL_HIST_NAME = "models_marginal_hist2d.png"
CONDITIONAL_NAME = "models_conditional.png"
GRID_NAME = "models_conditional_grid.png"
HISTORY_NAME = "models_training.png"
_DPI = 110
_LABELS = ("CA50 residual [°CA]", "IMEP residual [bar]")
_COLORS = {"truth": "C0", "wae": "C1", "gaussian": "C2", "engine": "0.4"}
_TITLES = {"truth": "test data", "wae": "WAE", "gaussian": "Gaussian", "engine": "engine r(x,w)"}


def _save(fig: Figure, path: str | os.PathLike[str]) -> Path:
    return save_png(fig, path, dpi=_DPI)


def _limits(*sets: np.ndarray, q: float = 0.002) -> list[tuple[float, float]]:
    allv = np.concatenate([s for s in sets if len(s)])
    lims = []
    for j in range(2):
        lo, hi = np.quantile(allv[:, j], [q, 1 - q])
        pad = 0.05 * (hi - lo)
        lims.append((float(lo - pad), float(hi + pad)))
    return lims


def plot_marginal_scatter(samples: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """Marginal residuals: test data, WAE and Gaussian draws at the same test states."""
    names = [k for k in ("truth", "wae", "gaussian", "engine") if k in samples]
    lims = _limits(*(samples[k] for k in names))
    fig = Figure(figsize=(4.2 * len(names), 4.2), layout="constrained")
    axes = fig.subplots(1, len(names), sharex=True, sharey=True)
    for ax, k in zip(np.atleast_1d(axes), names, strict=True):
        s = samples[k]
        ax.scatter(s[:, 0], s[:, 1], s=2, alpha=0.25, color=_COLORS[k], rasterized=True)
        ax.set_title(f"{_TITLES[k]} (n = {len(s)})")
        ax.set_xlim(*lims[0])
        ax.set_ylim(*lims[1])
        ax.set_xlabel(_LABELS[0])
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].set_ylabel(_LABELS[1])
    fig.suptitle("Marginal residual distribution at the test states")
    return _save(fig, path)


def plot_marginal_hist2d(samples: dict[str, Any], path: str | os.PathLike[str],
                         bins: int = 40) -> Path:
    """2-D histogram heatmaps (the paper's 3-D histograms, readable), shared colour scale."""
    names = [k for k in ("truth", "wae", "gaussian") if k in samples]
    lims = _limits(*(samples[k] for k in names))
    edges = [np.linspace(*lims[0], bins + 1), np.linspace(*lims[1], bins + 1)]
    hists = [np.histogram2d(samples[k][:, 0], samples[k][:, 1], bins=edges, density=True)[0]
             for k in names]
    vmax = max(float(h.max()) for h in hists)
    fig = Figure(figsize=(4.4 * len(names) + 0.8, 4.2), layout="constrained")
    axes = fig.subplots(1, len(names), sharex=True, sharey=True)
    im = None
    for ax, k, h in zip(np.atleast_1d(axes), names, hists, strict=True):
        im = ax.pcolormesh(edges[0], edges[1], h.T, norm=PowerNorm(0.5, 0.0, vmax),
                           cmap="viridis", rasterized=True)
        ax.set_title(_TITLES[k])
        ax.set_xlabel(_LABELS[0])
    np.atleast_1d(axes)[0].set_ylabel(_LABELS[1])
    if im is not None:
        fig.colorbar(im, ax=list(np.atleast_1d(axes)), label="density [1/(°CA·bar)]")
    fig.suptitle("Marginal residual density (2-D histograms, same colour scale, "
                 "square-root colour map to show the tails)")
    return _save(fig, path)


def plot_conditional(cond: list[dict[str, Any]], path: str | os.PathLike[str],
                     points: tuple[tuple[float, float], ...] = ((7.0, 3.0), (2.0, 2.2)),
                     tolerance: tuple[float, float] = (0.5, 0.1)) -> Path:
    """Conditional residual laws at the paper's two states: truth r(x, w), WAE and Gaussian
    draws (scatter), observed data near the state in red, and the CA50 / IMEP densities."""
    entries = [e for p in points for e in cond if np.allclose(e["state"], p)]
    if not entries:
        raise ValueError("plot_conditional: none of the requested states was evaluated")
    fig = Figure(figsize=(21, 4.2 * len(entries)), layout="constrained")
    axes = np.atleast_2d(fig.subplots(len(entries), 5))
    for row, e in zip(axes, entries, strict=True):
        st = e["state"]
        near = e["data_near"]
        lims = _limits(e["truth"], e["wae"], e["gaussian"])
        for ax, k, color in zip(row[:3], ("truth", "wae", "gaussian"), ("0.4", "C1", "C2"),
                                strict=True):
            s = e[k]
            ax.scatter(s[:, 0], s[:, 1], s=2, alpha=0.15, color=color, rasterized=True)
            if len(near):
                ax.scatter(near[:, 0], near[:, 1], s=9 if len(near) < 300 else 4, color="red",
                           alpha=0.8 if len(near) < 300 else 0.5,
                           label=f"data near (±{tolerance[0]:g} °CA, ±{tolerance[1]:g} bar), "
                                 f"n = {len(near)}")
            name = "truth r(x, w)" if k == "truth" else _TITLES[k]
            ax.set_title(f"{name} at ({st[0]:g} °CA, {st[1]:g} bar)")
            ax.set_xlim(*lims[0])
            ax.set_ylim(*lims[1])
            ax.set_xlabel(_LABELS[0])
            ax.set_ylabel(_LABELS[1])
            ax.grid(alpha=0.3)
        row[0].legend(loc="upper right", fontsize=8)
        for j, ax in enumerate(row[3:]):
            bins = np.linspace(*lims[j], 60)
            for k, color, lab in (("truth", "k", "truth"), ("wae", "C1", "WAE"),
                                  ("gaussian", "C2", "Gaussian")):
                ax.hist(e[k][:, j], bins=bins, density=True, histtype="step", color=color,
                        lw=1.6, label=f"{lab} (std {e[k][:, j].std():.3g})")
            if len(near) >= 5:
                ax.hist(near[:, j], bins=bins[::3], density=True, histtype="stepfilled",
                        color="red", alpha=0.25, label=f"data near (n = {len(near)})")
            ax.set_xlabel(_LABELS[j])
            ax.set_ylabel("density")
            ax.legend(fontsize=8)
            ax.set_title(f"{('CA50', 'IMEP')[j]} residual at ({st[0]:g}, {st[1]:g})")
    fig.suptitle("Conditional residual distributions")
    return _save(fig, path)


def plot_conditional_grid(summary: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """Std (CA50, IMEP) and correlation of each model vs the truth at every evaluated state."""
    cond = summary["conditional"]
    labels = [f"({e['state'][0]:g},{e['state'][1]:g})" for e in cond]
    xs = np.arange(len(cond))
    fig = Figure(figsize=(13, 3.8), layout="constrained")
    axes = fig.subplots(1, 3)
    series = (("truth", "k", "o"), ("wae", "C1", "s"), ("gaussian", "C2", "^"))
    for ax, (what, j, title) in zip(
        axes, (("std", 0, "CA50 std [°CA]"), ("std", 1, "IMEP std [bar]"),
               ("corr", None, "corr(CA50, IMEP)")), strict=True,
    ):
        for k, color, marker in series:
            vals = [(e["truth"] if k == "truth" else e["models"][k])[what] for e in cond]
            vals = [v[j] for v in vals] if j is not None else vals
            ax.plot(xs, vals, marker=marker, color=color, ls="none", ms=7,
                    label={"truth": "truth r(x,w)", "wae": "WAE", "gaussian": "Gaussian"}[k])
        ax.set_xticks(xs, labels, rotation=45, fontsize=8)
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Conditional spread and correlation over the evaluated states "
                 "(state = (CA50 °CA, IMEP bar))")
    return _save(fig, path)


def plot_training(info: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """Loss histories of f̂ and the WAE."""
    tr = info.get("training", {})
    ph = tr.get("prediction_history", {}).get("epoch_loss", [])
    wh = tr.get("wae_history", {})
    fig = Figure(figsize=(11, 3.8), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    ax1.semilogy(np.arange(1, len(ph) + 1), ph)
    ax1.set_title("f̂: training MSE (normalised units)")
    ax1.set_xlabel("epoch")
    ax1.grid(alpha=0.3)
    for key, lab in (("epoch_loss", "loss"), ("epoch_mse", "MSE"), ("epoch_mmd", "MMD²")):
        v = np.asarray(wh.get(key, []), dtype=np.float64)
        if len(v):
            ax2.plot(np.arange(1, len(v) + 1), v, marker="o", label=lab)
    ax2.set_yscale("symlog", linthresh=1e-4)
    ax2.set_title("WAE: loss = MSE + λ·MMD² (residual z-scores)")
    ax2.set_xlabel("epoch")
    ax2.legend()
    ax2.grid(alpha=0.3)
    return _save(fig, path)


def plot_all(evaluation: Any, info: dict[str, Any], out_dir: str | os.PathLike[str]) -> list[Path]:
    """All model figures into ``out_dir``; returns their paths."""
    out = Path(out_dir)
    s = evaluation.samples
    return [
        plot_marginal_scatter(s["marginal"], out / MARGINAL_SCATTER_NAME),
        plot_marginal_hist2d(s["marginal"], out / MARGINAL_HIST_NAME),
        plot_conditional(s["conditional"], out / CONDITIONAL_NAME,
                         tolerance=tuple(evaluation.summary["config"]["near_tolerance"])),
        plot_conditional_grid(evaluation.summary, out / GRID_NAME),
        plot_training(info, out / HISTORY_NAME),
    ]
