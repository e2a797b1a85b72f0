"""Figures of the learned models (the paper's uncertainty figures and training diagnostics).

Each ``plot_*`` writes one PNG (Agg canvas, no pyplot state) and returns its path. Inputs are
the ``samples`` of :class:`gemsmpc.models.evaluation.Evaluation` (physical residuals (n, n_r)).
Axes are labelled from the system (``system``; None: the virtual engine): the residual
states' labels and units. The marginal figures show the first two residual states (one
residual state: histograms); the conditional and fidelity figures exist only for a plant with
a true residual law (the virtual engine's grid, :mod:`gemsmpc.models.engine_fidelity`).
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
#: How units are written on the axes.
_UNIT_DISPLAY = {"degCA": "°CA"}
FIDELITY_GRID_NAME = "models_fidelity_grid.png"
VISIT_ENERGY_NAME = "models_visit_energy.png"
_COLORS = {"truth": "C0", "wae": "C1", "gaussian": "C2", "engine": "0.4", "energy": "C3",
           "wae-paper": "C4", "truth-ceiling": "C5"}
_TITLES = {"truth": "test data", "wae": "WAE", "gaussian": "Gaussian", "engine": "engine r(x,w)",
           "energy": "energy score", "wae-paper": "WAE (paper)"}
_UNC = ("wae",)  # uncertainty-model sample keys when the caller does not name them
_MAX_POINTS = 20_000  # scatter plots draw at most this many points per set


def _unit(u: str) -> str:
    return _UNIT_DISPLAY.get(u, u)


def residual_axis_labels(system: Any = None) -> tuple[str, ...]:
    """"<label> residual [<unit>]" of each residual state, label and unit from the system
    file (`[[state]] label`, `unit`)."""
    from gemsmpc.system import load_system

    s = load_system(system)
    return tuple(f"{s.state_labels[i]} residual [{_unit(s.state_units[i])}]"
                 for i in s.dims.residual)


def _residual_names(system: Any) -> tuple[tuple[str, ...], tuple[str, ...], tuple[str, ...]]:
    """(axis labels, labels, displayed units) of the residual states (at least two: the
    conditional figures show a pair)."""
    from gemsmpc.system import load_system

    s = load_system(system)
    r = s.dims.residual
    if len(r) < 2:
        raise ValueError(f"the conditional figures need two residual states; system "
                         f"{s.name!r} has {len(r)}")
    return (residual_axis_labels(s), tuple(s.state_labels[i] for i in r),
            tuple(_unit(s.state_units[i]) for i in r))


def _title(k: str) -> str:
    if k == "truth-ceiling":
        return "truth ceiling (simulated plants only)"
    return _TITLES.get(k, k)


def _color(k: str, i: int = 0) -> str:
    return _COLORS.get(k, f"C{(6 + i) % 10}")


def _model_label(summary: dict[str, Any], k: str) -> str:
    return summary.get("labels", {}).get(k, _title(k))


def _save(fig: Figure, path: str | os.PathLike[str]) -> Path:
    return save_png(fig, path, dpi=_DPI)


def _limits(*sets: np.ndarray, q: float = 0.002) -> list[tuple[float, float]]:
    allv = np.concatenate([s for s in sets if len(s)])
    lims = []
    for j in range(min(2, allv.shape[1])):
        lo, hi = np.quantile(allv[:, j], [q, 1 - q])
        pad = 0.05 * (hi - lo)
        lims.append((float(lo - pad), float(hi + pad)))
    return lims


def _hist1d(samples: dict[str, Any], names: list[str], path: str | os.PathLike[str],
            label: str, title: str) -> Path:
    """One residual state: the density of each set (step histograms, one panel)."""
    lims = _limits(*(samples[k] for k in names))
    bins = np.linspace(*lims[0], 60)
    fig = Figure(figsize=(7.5, 4.2), layout="constrained")
    ax = fig.subplots()
    for i, k in enumerate(names):
        v = samples[k][:, 0]
        ax.hist(v, bins=bins, density=True, histtype="step", lw=1.6, color=_color(k, i),
                label=f"{_title(k)} (n = {len(v)}, std {v.std():.3g})")
    ax.set_xlabel(label)
    ax.set_ylabel("density")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.suptitle(title)
    return _save(fig, path)


def plot_marginal_scatter(samples: dict[str, Any], path: str | os.PathLike[str],
                          models: tuple[str, ...] = _UNC, system: Any = None) -> Path:
    """Marginal residuals: test data, uncertainty-model and Gaussian draws at the same test
    states (the first two residual states; one residual state: its densities)."""
    labels = residual_axis_labels(system)
    names = [k for k in ("truth", *models, "gaussian", "engine") if k in samples]
    title = "Marginal residual distribution at the test states"
    if len(labels) == 1:
        return _hist1d(samples, names, path, labels[0], title)
    lims = _limits(*(samples[k] for k in names))
    fig = Figure(figsize=(4.2 * len(names), 4.2), layout="constrained")
    axes = fig.subplots(1, len(names), sharex=True, sharey=True)
    for i, (ax, k) in enumerate(zip(np.atleast_1d(axes), names, strict=True)):
        s = samples[k][:_MAX_POINTS]
        ax.scatter(s[:, 0], s[:, 1], s=2, alpha=0.25, color=_color(k, i), rasterized=True)
        ax.set_title(f"{_title(k)} (n = {len(s)})")
        ax.set_xlim(*lims[0])
        ax.set_ylim(*lims[1])
        ax.set_xlabel(labels[0])
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].set_ylabel(labels[1])
    fig.suptitle(title)
    return _save(fig, path)


def plot_marginal_hist2d(samples: dict[str, Any], path: str | os.PathLike[str],
                         bins: int = 40, models: tuple[str, ...] = _UNC,
                         system: Any = None) -> Path:
    """2-D histogram heatmaps (the paper's 3-D histograms, readable), shared colour scale, of
    the first two residual states (one residual state: its densities)."""
    from gemsmpc.system import load_system

    labels = residual_axis_labels(system)
    names = [k for k in ("truth", *models, "gaussian") if k in samples]
    if len(labels) == 1:
        return _hist1d(samples, names, path, labels[0], "Marginal residual density")
    s_ = load_system(system)
    units = [_unit(s_.state_units[i]) for i in s_.dims.residual[:2]]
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
        ax.set_title(_title(k))
        ax.set_xlabel(labels[0])
    np.atleast_1d(axes)[0].set_ylabel(labels[1])
    if im is not None:
        fig.colorbar(im, ax=list(np.atleast_1d(axes)),
                     label=f"density [1/({units[0]}·{units[1]})]")
    fig.suptitle("Marginal residual density (2-D histograms, same colour scale, "
                 "square-root colour map to show the tails)")
    return _save(fig, path)


def plot_conditional(cond: list[dict[str, Any]], path: str | os.PathLike[str],
                     points: tuple[tuple[float, ...], ...] | None = None,
                     tolerance: tuple[float, ...] = (0.5, 0.1),
                     models: tuple[str, ...] = _UNC, system: Any = None) -> Path:
    """Conditional residual laws at the paper's two states: truth r(x, w), the uncertainty
    models' and Gaussian draws (scatter), observed data near the state in red, and the
    densities of the first two residual states (a true law's figure: the engine's states)."""
    labels, names, units = _residual_names(system)
    entries = (list(cond) if points is None else
               [e for p in points for e in cond if np.allclose(e["state"], p)])
    if not entries:
        raise ValueError("plot_conditional: none of the requested states was evaluated")
    keys = ("truth", *models, "gaussian")
    colors = ("0.4", *(_color(k, i) for i, k in enumerate(models)), "C2")
    fig = Figure(figsize=(4.2 * (len(keys) + 2), 4.2 * len(entries)), layout="constrained")
    axes = np.atleast_2d(fig.subplots(len(entries), len(keys) + 2))
    for row, e in zip(axes, entries, strict=True):
        st = e["state"]
        where = ", ".join(f"{v:g} {u}" for v, u in zip(st, units, strict=False))
        near = e["data_near"]
        lims = _limits(*(e[k] for k in keys))
        for ax, k, color in zip(row[:len(keys)], keys, colors, strict=True):
            s = e[k][:_MAX_POINTS]
            ax.scatter(s[:, 0], s[:, 1], s=2, alpha=0.15, color=color, rasterized=True)
            if len(near):
                ax.scatter(near[:, 0], near[:, 1], s=9 if len(near) < 300 else 4, color="red",
                           alpha=0.8 if len(near) < 300 else 0.5,
                           label="data near (" + ", ".join(
                               f"±{t:g} {u}" for t, u in zip(tolerance, units, strict=False))
                           + f"), n = {len(near)}")
            name = "truth r(x, w)" if k == "truth" else _title(k)
            ax.set_title(f"{name} at ({where})", fontsize=9 if len(st) > 2 else None)
            ax.set_xlim(*lims[0])
            ax.set_ylim(*lims[1])
            ax.set_xlabel(labels[0])
            ax.set_ylabel(labels[1])
            ax.grid(alpha=0.3)
        row[0].legend(loc="upper right", fontsize=8)
        for j, ax in enumerate(row[len(keys):]):
            bins = np.linspace(*lims[j], 60)
            for k, color in zip(keys, ("k", *colors[1:]), strict=True):
                lab = "truth" if k == "truth" else _title(k)
                ax.hist(e[k][:, j], bins=bins, density=True, histtype="step", color=color,
                        lw=1.6, label=f"{lab} (std {e[k][:, j].std():.3g})")
            if len(near) >= 5:
                ax.hist(near[:, j], bins=bins[::3], density=True, histtype="stepfilled",
                        color="red", alpha=0.25, label=f"data near (n = {len(near)})")
            ax.set_xlabel(labels[j])
            ax.set_ylabel("density")
            ax.legend(fontsize=8)
            ax.set_title(f"{names[j]} residual at (" + ", ".join(f"{v:g}" for v in st) + ")",
                         fontsize=9 if len(st) > 2 else None)
    fig.suptitle("Conditional residual distributions")
    return _save(fig, path)


def plot_conditional_grid(summary: dict[str, Any], path: str | os.PathLike[str],
                          system: Any = None) -> Path:
    """Std of the first two residual states and their correlation, of each model vs the truth
    at every evaluated state (a true law's figure)."""
    _, names, units = _residual_names(system)
    cond = summary["conditional"]
    labels = ["(" + ",".join(f"{v:.3g}" for v in e["state"]) + ")" for e in cond]
    xs = np.arange(len(cond))
    fig = Figure(figsize=(13, 3.8), layout="constrained")
    axes = fig.subplots(1, 3)
    series = (("truth", "k", "o"),
              *((k, _color(k, i), "sDvP"[i % 4]) for i, k in enumerate(
                  summary.get("uncertainty_models", _UNC))),
              ("gaussian", "C2", "^"))
    for ax, (what, j, title) in zip(
        axes, (("std", 0, f"{names[0]} std [{units[0]}]"),
               ("std", 1, f"{names[1]} std [{units[1]}]"),
               ("corr", None, f"corr({names[0]}, {names[1]})")), strict=True,
    ):
        for k, color, marker in series:
            vals = [(e["truth"] if k == "truth" else e["models"][k])[what] for e in cond]
            vals = [v[j] for v in vals] if j is not None else vals
            ax.plot(xs, vals, marker=marker, color=color, ls="none", ms=7,
                    label="truth r(x,w)" if k == "truth" else _model_label(summary, k))
        ax.set_xticks(xs, labels, rotation=45, fontsize=8)
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Conditional spread and correlation over the evaluated states "
                 f"(state = ({names[0]} {units[0]}, {names[1]} {units[1]}))")
    return _save(fig, path)


def plot_training(info: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """Loss histories of f̂ and the uncertainty model."""
    tr = info.get("training", {})
    ph = tr.get("prediction_history", {}).get("epoch_loss", [])
    wh = tr.get("uncertainty_history", tr.get("wae_history", {}))
    kind = tr.get("uncertainty_type", "wae-paper")
    fig = Figure(figsize=(11, 3.8), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    ax1.semilogy(np.arange(1, len(ph) + 1), ph)
    ax1.set_title("f̂: training MSE (normalised units)")
    ax1.set_xlabel("epoch")
    ax1.grid(alpha=0.3)
    for key, v in wh.items():
        v = np.asarray(v, dtype=np.float64)
        if len(v) and np.any(v != 0):
            ax2.plot(np.arange(1, len(v) + 1), v, marker="o" if len(v) < 40 else None,
                     label=key.removeprefix("epoch_"))
    ax2.set_yscale("symlog", linthresh=1e-4)
    titles = {"wae": "WAE: loss = MSE + λ·MMD²", "wae-paper": "WAE: loss = MSE + λ·MMD²",
              "energy": "energy-score generator: energy score (+ mean penalty)",
              "truth": "truth ceiling (simulated plants only): MSE to r(x, w)"}
    ax2.set_title(titles.get(kind, kind) + " (residual z-scores)")
    ax2.set_xlabel("epoch")
    ax2.legend()
    ax2.grid(alpha=0.3)
    return _save(fig, path)


def plot_all(evaluation: Any, info: dict[str, Any], out_dir: str | os.PathLike[str],
             system: Any = None) -> list[Path]:
    """All model figures of ``system``'s models (None: the virtual engine) into ``out_dir``;
    returns their paths. The conditional figures only if the evaluation has conditional
    states (a plant with a true residual law)."""
    out = Path(out_dir)
    s = evaluation.samples
    summary = evaluation.summary
    models = tuple(summary.get("uncertainty_models", _UNC))
    figs = [
        plot_marginal_scatter(s["marginal"], out / MARGINAL_SCATTER_NAME, models=models,
                              system=system),
        plot_marginal_hist2d(s["marginal"], out / MARGINAL_HIST_NAME, models=models,
                             system=system),
    ]
    if s["conditional"]:
        figs.append(plot_conditional(s["conditional"], out / CONDITIONAL_NAME,
                                     tolerance=tuple(summary["config"]["near_tolerance"]),
                                     models=models, system=system))
    if summary["conditional"]:
        figs.append(plot_conditional_grid(summary, out / GRID_NAME, system=system))
    figs.append(plot_training(info, out / HISTORY_NAME))
    if "fidelity" in summary:  # the virtual engine's fidelity protocol
        from gemsmpc.report.engine_figures import plot_fidelity_grid, plot_visit_energy

        figs.append(plot_fidelity_grid(summary, out / FIDELITY_GRID_NAME))
        figs.append(plot_visit_energy(summary, out / VISIT_ENERGY_NAME))
    return figs
