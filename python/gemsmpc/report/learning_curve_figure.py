"""The learning-curve figure: held-out scores against the training records n (log axis).

Three panels, every score in the fixed normalised units of the test split
(:mod:`gemsmpc.models.scores`): f̂'s MSE per state, the energy score of the uncertainty model
and of the Gaussian model, their CRPS per residual state. A line joins the means over the
seeds at each n, the error bar spans the seeds' smallest to largest value and the dots are
the seeds themselves.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import NullFormatter

from gemsmpc.report.png import save_png

NAME = "learning_curve.png"
_DPI = 110


def _series(points: list[dict[str, Any]], get: Callable[[dict[str, Any]], float],
            ) -> tuple[list[int], list[list[float]]]:
    """(sizes ascending, the values of the seeds at each size)."""
    by: dict[int, list[float]] = {}
    for p in points:
        v = get(p)
        if v is not None and np.isfinite(v):
            by.setdefault(int(p["size"]), []).append(float(v))
    sizes = sorted(by)
    return sizes, [by[n] for n in sizes]


def _line(ax: Any, points: list[dict[str, Any]], get: Callable[[dict[str, Any]], float],
          label: str, color: str, style: str = "-") -> None:
    sizes, vals = _series(points, get)
    if not sizes:
        return
    mean = np.array([np.mean(v) for v in vals])
    lo = mean - np.array([min(v) for v in vals])
    hi = np.array([max(v) for v in vals]) - mean
    ax.errorbar(sizes, mean, yerr=[lo, hi], color=color, linestyle=style, marker="o",
                markersize=4, capsize=3, label=label)
    for n, v in zip(sizes, vals, strict=True):
        ax.plot([n] * len(v), v, ".", color=color, alpha=0.5, markersize=3)


def plot_learning_curve(doc: dict[str, Any], out: str | os.PathLike[str]) -> Path:
    """Write the figure of a learning_curve.json document ``doc`` to ``out`` (a PNG path)."""
    pts = list(doc.get("points", []))
    labels = list(doc["test"]["scale"])
    res_labels = list(doc["test"]["residual_labels"])
    kind = doc["settings"]["uncertainty"]
    closed = [p for p in pts if p.get("closed_loop")]
    fig = Figure(figsize=(18.0 if closed else 13.5, 4.2), layout="constrained")
    axes = fig.subplots(1, 4 if closed else 3)
    for i, lab in enumerate(labels):
        _line(axes[0], pts, lambda p, lab=lab: p["fhat_mse"]["normalised"][lab], lab, f"C{i}")
    axes[0].set_title("f̂ test MSE per state (normalised²)")
    for key, name, col in (("uncertainty", kind, "C3"), ("gaussian", "Gaussian", "C2")):
        _line(axes[1], pts, lambda p, key=key: p[key]["energy_score"], name, col)
        for j, lab in enumerate(res_labels):
            _line(axes[2], pts, lambda p, key=key, lab=lab: p[key]["crps_normalised"][lab],
                  f"{name}, {lab}", f"C{j}" if key == "uncertainty" else f"C{j + 5}",
                  "-" if key == "uncertainty" else "--")
    if closed:  # the closed loop: the share of the room each row realises
        metric = next(iter(closed[0]["closed_loop"]["room"]))
        for j, row in enumerate(closed[0]["closed_loop"]["share"]):
            _line(axes[3], closed, lambda p, row=row: p["closed_loop"]["share"][row][metric]
                  ["value"], {"pc": "PC-SMPC", "gem": "GEM-SMPC"}.get(row, row), f"C{j}")
        axes[3].axhline(1.0, color="0.5", lw=0.8, ls="--")
        axes[3].axhline(0.0, color="0.5", lw=0.8)
        axes[3].set_title(f"share of the {metric} room (1 = ceiling)")
    axes[1].set_title("energy score of the residual law (normalised)")
    axes[2].set_title("CRPS per residual state (normalised)")
    sizes = sorted({int(p["size"]) for p in pts})
    for ax in axes:
        ax.set_xscale("log")
        if sizes:  # the sizes themselves as ticks, in plain numbers
            ax.set_xticks(sizes, [str(n) for n in sizes])
            ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("training records n (first n of the training split)")
        ax.grid(True, which="both", alpha=0.3)
        if ax.has_data():
            ax.legend(fontsize=8)
    axes[0].set_yscale("log")
    n_test = doc["test"]["n_used"]
    fig.suptitle(f"learning curve of system {doc['settings']['system']['name']}: scores on the "
                 f"fixed test split ({n_test} usable records); bars: seeds' range", fontsize=10)
    return save_png(fig, out, dpi=_DPI)
