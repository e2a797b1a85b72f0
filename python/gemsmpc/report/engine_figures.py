"""The virtual engine's model figures over its fidelity grid (CA50 × IMEP, the grid of
:mod:`gemsmpc.models.engine_fidelity`): drawn by :func:`gemsmpc.report.model_figures.plot_all`
only when the evaluation holds grid states, i.e. for a plant with a true residual law on the
engine's grid."""

from __future__ import annotations

import os
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from gemsmpc.report.model_figures import _UNC, _color, _model_label, _save


def _grid_entries(summary: dict[str, Any]) -> list[dict[str, Any]]:
    return [e for e in summary["conditional"] if e.get("on_grid")]


def plot_fidelity_grid(summary: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """CA50 std, IMEP std and the lobe share P(r_CA50 > 5 °CA) over the grid: truth r(x, w)
    against each model, one panel per IMEP level, CA50 on the abscissa."""
    grid = _grid_entries(summary)
    if not grid:
        raise ValueError("plot_fidelity_grid: no grid states were evaluated")
    imeps = sorted({e["state"][1] for e in grid})
    names = [*summary.get("uncertainty_models", _UNC), "gaussian"]
    stats = (("CA50 std [°CA]", lambda r: r["std"][0]), ("IMEP std [bar]",
                                                         lambda r: r["std"][1]),
             ("P(r_CA50 > 5 °CA)", lambda r: r["p_ca50_gt_5"]))
    fig = Figure(figsize=(3.3 * len(imeps), 3.0 * len(stats)), layout="constrained")
    axes = np.atleast_2d(fig.subplots(len(stats), len(imeps), sharex=True, sharey="row"))
    for c, im in enumerate(imeps):
        row = sorted((e for e in grid if e["state"][1] == im), key=lambda e: e["state"][0])
        ca = [e["state"][0] for e in row]
        for r, (lab, fn) in enumerate(stats):
            ax = axes[r, c]
            ax.plot(ca, [fn(e["truth"]) for e in row], "k-o", lw=2, ms=5, label="truth r(x,w)")
            for i, k in enumerate(names):
                ax.plot(ca, [fn(e["models"][k]) for e in row], marker="sDvP^"[i % 5], ls="--",
                        color="C2" if k == "gaussian" else _color(k, i), ms=5,
                        label=_model_label(summary, k))
            if c == 0:
                ax.set_ylabel(lab)
            if r == 0:
                ax.set_title(f"IMEP {im:g} bar")
            if r == len(stats) - 1:
                ax.set_xlabel("CA50 [°CA]")
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("Conditional spread and lobe share over the grid: truth against each model")
    return _save(fig, path)


def plot_visit_energy(summary: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """Energy distance to the truth averaged with the closed-loop state-visit frequencies
    (bars, with the sampling floor), and the visit frequencies and per-state energy distance
    of the first uncertainty model over the grid."""
    vw = summary["visit_weighted_energy"]
    names = [k for k, v in vw["models"].items() if v is not None]
    vals = [vw["models"][k] for k in names]
    fig = Figure(figsize=(13, 4.2), layout="constrained")
    ax1, ax2, ax3 = fig.subplots(1, 3)
    colors = ["0.6" if k == "truth_resample" else ("C2" if k == "gaussian" else _color(k, i))
              for i, k in enumerate(names)]
    ax1.bar(range(len(names)), vals, color=colors)
    for i, v in enumerate(vals):
        ax1.annotate(f"{v:.4f}", (i, v), ha="center", va="bottom", fontsize=7)
    se = vw.get("floor_se")
    if se:
        ax1.axhline(2 * se, color="0.3", ls=":", lw=1, label=f"2 × floor s.e. ({2 * se:.4f})")
        ax1.legend(fontsize=7)
    ax1.set_xticks(range(len(names)),
                   ["sampling floor" if k == "truth_resample" else _model_label(summary, k)
                    for k in names], rotation=25, ha="right", fontsize=8)
    ax1.set_yscale("symlog", linthresh=1e-4)
    ax1.set_ylabel("visit-weighted energy distance (scaled units)")
    ax1.set_title("energy distance to r(x, w), weighted by visits", fontsize=9)
    ax1.grid(alpha=0.3, axis="y")
    grid = _grid_entries(summary)
    ca = sorted({e["state"][0] for e in grid})
    im = sorted({e["state"][1] for e in grid})
    wmap = np.full((len(im), len(ca)), np.nan)
    emap = np.full((len(im), len(ca)), np.nan)
    first = (summary.get("uncertainty_models") or ["gaussian"])[0]
    for e in grid:
        i, j = im.index(e["state"][1]), ca.index(e["state"][0])
        wmap[i, j] = vw["weights"].get(f"({e['state'][0]:g}, {e['state'][1]:g})", np.nan)
        emap[i, j] = e["models"][first]["energy_distance"]
    for ax, m, title in ((ax2, wmap, "visit frequency"),
                         (ax3, emap, f"energy distance: {_model_label(summary, first)}")):
        imh = ax.imshow(m, origin="lower", aspect="auto", cmap="viridis")
        ax.set_xticks(range(len(ca)), [f"{v:g}" for v in ca])
        ax.set_yticks(range(len(im)), [f"{v:g}" for v in im])
        ax.set_xlabel("CA50 [°CA]")
        ax.set_ylabel("IMEP [bar]")
        ax.set_title(title, fontsize=9)
        fig.colorbar(imh, ax=ax)
    fig.suptitle("\n".join(textwrap.wrap(f"Visit-weighted fidelity; weights: "
                                          f"{vw['weights_provenance']}", 150)), fontsize=8)
    return _save(fig, path)
