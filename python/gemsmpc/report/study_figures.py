"""Figures of the closed-loop study (the paper's trajectory and mean figures, solve times),
labelled from the system's state labels and units.

Inputs are the per-controller grids of `gemsmpc.experiments.summary.controller_arrays`
((R, K) arrays, physical units). Rendering uses `matplotlib.figure.Figure` with the Agg
canvas: no pyplot state, no display. `system` defaults to the default system everywhere.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from gemsmpc.controllers.table import colour, label
from gemsmpc.experiments.metrics import CYCLE_TIME_S
from gemsmpc.experiments.start import is_shipped_engine
from gemsmpc.report.png import save_png
from gemsmpc.system import System, load_system

BAND = (5.0, 95.0)  # percentiles of the shaded band across runs
PAPER_SOLVE_TIME_S = 1.25  # GEM-SMPC's mean solve time in the paper (its engine)
_PNG_META = {"Software": None}  # reproducible bytes


def _save(fig: Figure, path: Path) -> Path:
    return save_png(fig, path, dpi=130, metadata=_PNG_META)


def display_unit(unit: str) -> str:
    """A unit for display: "deg" written as the degree sign ("degCA" -> "°CA")."""
    return unit.replace("deg", "°")


def state_label(system: System, name: str) -> str:
    """The label of state `name` (its `label`, default its name)."""
    return system.state_labels[system.state_index(name)]


def state_unit(system: System, name: str, power: int = 1) -> str:
    """The display unit of state `name`, squared for `power` 2 ("°CA²", "(bar/°CA)²")."""
    u = display_unit(system.state_units[system.state_index(name)])
    if power == 1 or not u:
        return u
    sup = {2: "²", 3: "³"}.get(power, f"^{power}")
    return f"({u}){sup}" if any(ch in u for ch in "/ ·*") else f"{u}{sup}"


def axis_label(text: str, unit: str) -> str:
    """`text [unit]`, or `text` for a dimensionless quantity."""
    return f"{text} [{unit}]" if unit else text


def metric_label(system: System, name: str) -> tuple[str, bool]:
    """(label with unit, is a share) of a summary metric of `system` ("<label> variance
    [<unit>²]", "share <label> ≥ <threshold>", "RMSE <label> [<unit>]", labels and units from
    the system file)."""
    for m in system.metrics:
        if m.name != name:
            continue
        if m.kind == "input_effort":
            return "input effort [(input box)²]", False
        lab, unit = state_label(system, m.state), state_unit(system, m.state)
        if m.kind == "mean_excess":
            return axis_label(f"mean excess {lab} over {m.threshold:g}", unit), False
        if m.kind == "max_excess":
            return axis_label(f"largest excess {lab} over {m.threshold:g} per run", unit), False
        op = "≥" if m.kind == "share_ge" else "≤"
        return f"share {lab} {op} {m.threshold:g}", True
    for s in system.state_names:
        lab = state_label(system, s)
        if name == f"{s}_variance":
            return axis_label(f"{lab} variance", state_unit(system, s, 2)), False
        if name == f"{s}_variance_across_runs":
            return axis_label(f"{lab} variance across runs", state_unit(system, s, 2)), False
        if name == f"rmse_{s}":
            return axis_label(f"RMSE {lab}", state_unit(system, s)), False
        if name == f"violation_{s}":
            return f"share {lab} outside its box", True
    return name, False


def _phase_lines(ax: Any, refs: Mapping[str, np.ndarray]) -> None:
    ref = np.stack(list(refs.values()), axis=1)
    for k in np.flatnonzero(np.any(np.diff(ref, axis=0) != 0, axis=1)) + 1:
        ax.axvline(k - 0.5, color="0.85", lw=0.8, zorder=0)


def trajectory_state(system: System) -> str:
    """The state of the per-controller trajectory figure: the first tracked state."""
    return system.reference.tracked[0]


def plot_state_trajectories(
    arrays: Mapping[str, Mapping[str, Any]], path: Path, system: System | None = None,
    state: str | None = None,
) -> Path:
    """One panel per controller: the mean outcome of `state` (default: the first tracked
    state) (bold), 5–95 % band across runs, its reference if tracked, its constraint box
    (the paper's trajectory figure for its first tracked state)."""
    system = load_system(system)
    state = trajectory_state(system) if state is None else state
    spec = system.states[system.state_index(state)]
    ylab = axis_label(state_label(system, state), state_unit(system, state))
    names = list(arrays)
    ncols = 2 if len(names) > 1 else 1
    nrows = int(np.ceil(len(names) / ncols))
    fig = Figure(figsize=(6.0 * ncols, 3.0 * nrows), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False, sharex=True, sharey=True)
    for ax, name in zip(axes.ravel(), names, strict=False):
        a = arrays[name]
        y = a["traj"].states[state]
        k = np.arange(y.shape[1])
        lo, hi = np.percentile(y, BAND, axis=0)
        c = colour(name) or "k"
        _phase_lines(ax, a["traj"].refs)
        ax.fill_between(k, lo, hi, color=c, alpha=0.25, lw=0, label=f"{BAND[0]:g}–{BAND[1]:g} %")
        ax.plot(k, y.mean(axis=0), color=c, lw=2.0, label="mean")
        if state in a["traj"].refs:
            ax.plot(k, a["traj"].refs[state], "k--", lw=1.0, label="set point")
        for bound in (spec.low, spec.high):
            ax.axhline(bound, color="0.4", lw=0.8, ls=":")
        ax.set_title(f"{label(name)} ({y.shape[0]} runs)")
        ax.set_ylabel(ylab)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(names) :]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel("cycle")
    axes.ravel()[0].legend(loc="upper right", fontsize=8)
    return _save(fig, path)


def plot_mean_trajectories(
    arrays: Mapping[str, Mapping[str, Any]], path: Path, system: System | None = None
) -> Path:
    """The mean outcome of every tracked state (one row each) of
    every controller against the reference (the paper's Fig. exp:mean)."""
    system = load_system(system)
    tracked = system.reference.tracked
    fig = Figure(figsize=(8.0, 3.0 * len(tracked)), layout="constrained")
    axes = fig.subplots(len(tracked), 1, sharex=True, squeeze=False)[:, 0]
    first = next(iter(arrays.values()))["traj"]
    k = np.arange(first.n_cycles)
    for ax in axes:
        _phase_lines(ax, first.refs)
    for name, a in arrays.items():
        t = a["traj"]
        c = colour(name)
        lab = label(name)
        for ax, s in zip(axes, tracked, strict=True):
            ax.plot(k, t.states[s].mean(axis=0), color=c, lw=1.5, label=lab)
    for ax, s in zip(axes, tracked, strict=True):
        ax.step(k, first.refs[s], "k--", lw=1.0, where="mid", label="reference")
        ax.set_ylabel(axis_label(f"mean {state_label(system, s)}", state_unit(system, s)))
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("cycle")
    axes[0].legend(fontsize=8, ncol=3)
    return _save(fig, path)


def plot_solve_times(
    arrays: Mapping[str, Mapping[str, Any]], path: Path, system: System | None = None
) -> Path:
    """Histogram of solve times per controller (log axis); for the virtual engine with the
    80 ms engine cycle and the paper's 1.25 s mean."""
    engine = is_shipped_engine(load_system(system))
    fig = Figure(figsize=(8.0, 3.5), layout="constrained")
    ax = fig.subplots()
    all_t = np.concatenate([np.ravel(a["solve_time_s"]) for a in arrays.values()])
    lo = max(float(np.min(all_t)), 1e-5)
    hi = max(float(np.max(all_t)), PAPER_SOLVE_TIME_S if engine else 0.0) * 1.2
    if not engine:  # a decade at least (the engine's axis reaches the paper's 1.25 s)
        hi = max(hi, lo * 10.0)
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
    if engine:
        ax.axvline(CYCLE_TIME_S, color="k", ls=":", lw=1.0, label="one cycle (80 ms)")
        ax.axvline(PAPER_SOLVE_TIME_S, color="k", ls="--", lw=1.0,
                   label="paper GEM-SMPC mean (1.25 s)")
    ax.set_xscale("log")
    ax.set_xlabel("solve time [s]")
    ax.set_ylabel("solves")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plotted_pair(system: System) -> tuple[int, ...]:
    """The state indices of the predicted-distribution figure: the first two states that
    are tracked or carry the residual, in state order, completed
    by the next states (one index for a one-state system)."""
    d = system.dims
    first = [i for i in range(d.n_x) if i in d.tracked or i in d.residual]
    rest = [i for i in range(d.n_x) if i not in first]
    return tuple((first + rest)[: min(2, d.n_x)])


def plot_predicted_distributions(
    plans: Mapping[str, Any], cycle: int, path: Path, system: System | None = None
) -> Path:
    """The distributions the controllers plan for at one cycle (the paper's figure of
    predicted distributions): one row per controller, one column per predicted step
    i = 1..N, the two states of `plotted_pair` against each other (a one-state system: the
    state against 0). Sample controllers: the OCP's predicted
    samples (marker area ∝ expectation weight) and a Monte Carlo cloud of the same policy
    (grey); every controller: the predicted mean (×) and its 2σ ellipse; the reference (★).

    `plans[name]`: a `gemsmpc.report.plans.CyclePlan` (physical units)."""
    system = load_system(system)
    pair = plotted_pair(system)
    ix, iy = pair[0], pair[-1]
    flat = len(pair) == 1

    def xy(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = np.asarray(a)
        return a[..., ix], (np.zeros(a.shape[:-1]) if flat else a[..., iy])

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
                mx, my = xy(p.mc_samples[i - 1])
                ax.scatter(mx, my, s=2, color="0.6", alpha=0.3, lw=0,
                           label="Monte Carlo, same policy")
            if i - 1 < len(sol.x_samples):
                xs, w = sol.x_samples[i - 1], sol.sample_weights[i - 1]
                area = 400.0 * np.clip(w, 0.0, None) / max(float(np.max(np.abs(w))), 1e-12)
                sx, sy = xy(xs)
                ax.scatter(sx, sy, s=area + 2.0, color=c, alpha=0.7, lw=0,
                           label="OCP samples (area ∝ weight)")
            if i < sol.x_mean.shape[0]:
                idx = list(pair)
                cov = np.asarray(sol.x_cov[i])[np.ix_(idx, idx)]
                m = np.asarray(sol.x_mean[i])[idx]
                if flat:
                    m = np.array([m[0], 0.0])
                    cov = np.array([[cov[0, 0], 0.0], [0.0, 0.0]])
                ax.plot(m[0], m[1], "x", color="k", ms=7, mew=1.5, label="predicted mean")
                ev, evec = np.linalg.eigh(0.5 * (cov + cov.T))
                ell = evec @ (2.0 * np.sqrt(np.clip(ev, 0.0, None))[:, None] * circle)
                ax.plot(m[0] + ell[0], m[1] + ell[1], color="k", lw=0.8, label="2σ")
            rx, ry = xy(sol.x_ref)
            ax.plot(rx, ry, "*", color="k", ms=9, label="reference")
            ax.set_title(f"{label(name)}: step {i}", fontsize=9)
            ax.grid(alpha=0.3)
            names_ = system.state_names
            if i == 1 and not flat:
                ax.set_ylabel(axis_label(state_label(system, names_[iy]),
                                         state_unit(system, names_[iy])))
            if row == len(names) - 1:
                ax.set_xlabel(axis_label(state_label(system, names_[ix]),
                                         state_unit(system, names_[ix])))
        axes[row, 0].legend(fontsize=6, loc="best")
    fig.suptitle(f"Predicted distributions at cycle {cycle} of run 0", fontsize=10)
    return _save(fig, path)


def tradeoff_pairs(system: System) -> list[tuple[str, str]]:
    """The (x, y) metric pairs of the trade-off figure: the RMSE of the last tracked state
    against the variance of the first; then the second declared metric against the first,
    or, with one declared metric, the first tracked state's box violations against it."""
    tracked = system.reference.tracked
    pairs = [(f"rmse_{tracked[-1]}", f"{tracked[0]}_variance")]
    declared = [m.name for m in system.metrics]
    if len(declared) >= 2:
        pairs.append((declared[1], declared[0]))
    elif declared:
        pairs.append((f"violation_{tracked[0]}", declared[0]))
    return pairs


def plot_tradeoff(summary: Mapping[str, Any], path: Path, system: System | None = None) -> Path:
    """The trade-offs a control engineer weighs, one point per controller with its 95 % CI
    cross (`tradeoff_pairs`, one panel each). `summary` is a study's
    summary.json."""
    system = load_system(system)
    ctrls = summary["controllers"]
    pairs = tradeoff_pairs(system)
    fig = Figure(figsize=(5.0 * len(pairs), 4.2))
    for i, (mx, my) in enumerate(pairs):
        (xl, x_share), (yl, y_share) = metric_label(system, mx), metric_label(system, my)
        sx, sy = (100.0 if x_share else 1.0), (100.0 if y_share else 1.0)
        if x_share:
            xl += " [%]"
        if y_share:
            yl += " [%]"
        ax = fig.add_subplot(1, len(pairs), i + 1)
        for c, e in ctrls.items():
            if mx not in e or my not in e:
                continue
            ci = e.get("ci95", {})
            x, y = sx * e[mx], sy * e[my]
            xe = [[x - sx * ci[mx][0]], [sx * ci[mx][1] - x]] if mx in ci else None
            ye = [[y - sy * ci[my][0]], [sy * ci[my][1] - y]] if my in ci else None
            ax.errorbar(x, y, xerr=xe, yerr=ye, fmt="o", color=colour(c), capsize=3,
                        label=label(c))
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.grid(alpha=0.3)
    fig.axes[0].legend(fontsize=7, loc="best")
    fig.suptitle("Trade-offs: lower-left is better (95 % CI crosses)")
    fig.tight_layout()
    return _save(fig, path)
