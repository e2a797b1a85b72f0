"""Figures of the excitation campaign (training data): time series, histograms, residuals.

Each ``plot_*`` writes one PNG and returns its path. ``engine`` arguments default to
``gemsmpc.plant.engine.VirtualEngine()``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from matplotlib.figure import Figure

from gemsmpc.plant.campaign import OPERATING_POINT_TOL, OPERATING_POINTS
from gemsmpc.plant.dataset import Dataset
from gemsmpc.report.png import save_png

TIMESERIES_NAME = "data_timeseries.png"
HISTOGRAMS_NAME = "data_histograms.png"
RESIDUALS_NAME = "data_residuals.png"

_STATE_LABELS = ("CA50 [°CA]", "IMEP [bar]", "DPmax [bar/°CA]")
_INPUT_LABELS = ("NVO [°CA]", "gasoline inj. [ms]", "ethanol inj. [ms]")
_DPI = 120


def _engine(engine: Any) -> Any:
    if engine is not None:
        return engine
    from gemsmpc.plant.engine import VirtualEngine

    return VirtualEngine()


def _save(fig: Figure, path: str | os.PathLike[str]) -> Path:
    return save_png(fig, path, dpi=_DPI)


def _runs(mask: npt.NDArray[np.bool_]) -> list[tuple[int, int]]:
    """[start, stop) index pairs of the True runs of a 1-D bool array."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(m))
    return list(zip(edges[0::2].tolist(), edges[1::2].tolist(), strict=True))


def _box(ds: Dataset, key: str, fallback: tuple[float, ...]) -> list[float]:
    return list(ds.metadata.get("settings", {}).get(key, fallback))


def plot_timeseries(
    ds: Dataset,
    path: str | os.PathLike[str],
    *,
    start: int | None = None,
    length: int = 300,
) -> Path:
    """States and applied inputs over ``length`` consecutive records from ``start``.

    Default ``start``: 60 records before the first misfire (else the first safety
    intervention, else 0), so the excerpt shows the filter at work. Safety records are shaded,
    misfire outcomes marked; CA50 is clipped to the plot range (a misfire's CA50 is
    meaningless) and dashed lines are the constraint box.
    """
    n = len(ds)
    if n == 0:
        raise ValueError("cannot plot the time series of an empty dataset")
    if length < 2:
        raise ValueError(f"length must be >= 2, got {length}")
    if start is None:
        events = np.flatnonzero(ds.misfire)
        if events.size == 0:
            events = np.flatnonzero(ds.safety)
        start = max(0, int(events[0]) - 60) if events.size else 0
    start = int(np.clip(start, 0, max(0, n - 2)))
    stop = min(n, start + length)
    k = ds.cycle[start:stop]
    x = ds.x[start:stop]
    u = ds.u[start:stop]
    mis = ds.misfire[start:stop]
    saf = ds.safety[start:stop]
    slo, shi = _box(ds, "state_low", (2, 2, 0)), _box(ds, "state_high", (13, 4.5, 5))
    ulo, uhi = _box(ds, "input_low", (172, 0.5, 0)), _box(ds, "input_high", (232, 0.97, 0.4))

    fig = Figure(figsize=(11, 10), layout="constrained")
    axes = fig.subplots(6, 1, sharex=True)
    ylims = [(-10.0, 30.0), (-0.5, 6.0), (0.0, 20.0)]
    for j in range(3):
        ax = axes[j]
        y = x[:, j]
        lo, hi = ylims[j]
        ax.plot(k, np.clip(y, lo, hi), lw=0.9, color="C0")
        ax.axhline(slo[j], ls="--", lw=0.8, color="0.4")
        ax.axhline(shi[j], ls="--", lw=0.8, color="0.4")
        ax.set_ylim(lo, hi)
        ax.set_ylabel(_STATE_LABELS[j])
    for j in range(3):
        ax = axes[3 + j]
        ax.step(k, u[:, j], where="post", lw=0.9, color="C2")
        ax.axhline(ulo[j], ls=":", lw=0.8, color="0.4")
        ax.axhline(uhi[j], ls=":", lw=0.8, color="0.4")
        ax.set_ylabel(_INPUT_LABELS[j])
    for a, b in _runs(saf):
        for ax in axes:
            ax.axvspan(k[a] - 0.5, k[b - 1] + 0.5, color="orange", alpha=0.25, lw=0)
    # misfire[k] flags x_{k+1}: mark it at cycle k + 1.
    km = k[mis] + 1
    for j, (_lo, hi) in enumerate(ylims):
        axes[j].plot(km, np.full(km.shape, hi * 0.93), "v", color="red", ms=5, ls="none")
    handles = [
        axes[0].plot([], [], "v", color="red", ls="none", label="misfire (x_{k+1})")[0],
        axes[0].fill_between([], [], color="orange", alpha=0.25, label="safety filter active"),
        axes[0].plot([], [], "--", color="0.4", label="constraint box")[0],
    ]
    axes[0].legend(handles=handles, loc="upper right", fontsize=8, ncol=3)
    axes[-1].set_xlabel("cycle k")
    fig.suptitle(
        f"Excitation campaign, cycles {int(k[0])}–{int(k[-1])}: "
        f"{int(mis.sum())} misfires, {len(_runs(saf))} safety interventions in this excerpt"
    )
    return _save(fig, path)


def plot_histograms(ds: Dataset, path: str | os.PathLike[str]) -> Path:
    """Histograms of the states x_k (records fit for training) and of the applied inputs.

    States exclude misfire-related records (`Dataset.valid_mask`); the binning range is the
    0.2–99.8 % quantile range, the count outside is given in the title.
    """
    if len(ds) == 0:
        raise ValueError("cannot plot histograms of an empty dataset")
    valid = ds.valid_mask()
    slo, shi = _box(ds, "state_low", (2, 2, 0)), _box(ds, "state_high", (13, 4.5, 5))
    ulo, uhi = _box(ds, "input_low", (172, 0.5, 0)), _box(ds, "input_high", (232, 0.97, 0.4))
    fig = Figure(figsize=(12, 6.5), layout="constrained")
    axes = fig.subplots(2, 3)
    xs = ds.x[valid]
    for j in range(3):
        ax = axes[0, j]
        y = xs[:, j]
        if y.size:
            lo, hi = np.quantile(y, [0.002, 0.998])
            inside = (y >= lo) & (y <= hi)
            ax.hist(y[inside], bins=80, color="C0", alpha=0.85, histtype="stepfilled")
            ax.set_title(f"{_STATE_LABELS[j]}  ({int((~inside).sum())} outside range)", fontsize=9)
        ax.axvline(slo[j], ls="--", lw=0.8, color="0.3")
        ax.axvline(shi[j], ls="--", lw=0.8, color="0.3")
        ax.set_xlabel(_STATE_LABELS[j])
    axes[0, 0].set_ylabel("records")
    for j in range(3):
        ax = axes[1, j]
        layers = ((~ds.safety, "C2", 0.85, "APRBS"), (ds.safety, "orange", 0.9, "safety filter"))
        for rows, color, alpha, name in layers:  # on the same bins
            ax.hist(
                ds.u[rows, j],
                bins=60,
                range=(ulo[j], uhi[j]),
                color=color,
                alpha=alpha,
                histtype="stepfilled",
                label=name,
            )
        ax.set_xlabel(_INPUT_LABELS[j])
        ax.set_yscale("log")
    axes[1, 0].set_ylabel("records (log)")
    axes[1, 0].legend(fontsize=8)
    fig.suptitle(
        f"Campaign of {len(ds)} records: states of {int(valid.sum())} records without misfire "
        f"(top), applied inputs (bottom)"
    )
    return _save(fig, path)


def true_residuals(ds: Dataset, engine: Any = None) -> tuple[npt.NDArray[np.float64], ...]:
    """(r, b, mask): the true residual r = x_{k+1} − f(x_k, u_k) on (CA50, IMEP), shape
    (m, 2), the stress b(x_k) (m,), for the records of `Dataset.valid_mask` (mask (n,))."""
    eng = _engine(engine)
    mask = ds.valid_mask()
    x = np.ascontiguousarray(ds.x[mask])
    u = np.ascontiguousarray(ds.u[mask])
    fx = np.asarray(eng.f(x, u), dtype=np.float64)
    r = ds.x_next[mask, :2] - fx[:, :2]
    b = np.asarray(eng.stress(x), dtype=np.float64)
    return r, b, mask


def _stress_scatter(ax: Any, r: np.ndarray, b: np.ndarray, **kw: Any) -> Any:
    """Residuals r (CA50, IMEP) coloured by the stress b on the colour bar's one 0..1 scale."""
    return ax.scatter(r[:, 0], r[:, 1], c=b, cmap="viridis", vmin=0, vmax=1, lw=0, **kw)


def plot_residuals(
    ds: Dataset,
    path: str | os.PathLike[str],
    *,
    engine: Any = None,
    n_reference: int = 20_000,
    seed: int = 0,
) -> Path:
    """Scatter of the true residual (CA50 vs IMEP) coloured by the stress b(x_k).

    Left: all records fit for training. Middle/right: records whose x_k lies within
    ±0.5 °CA / ±0.1 bar of the paper's operating points (7, 3) and (2, 2.2), over
    ``n_reference`` grey draws of the engine's residual r(x_op, w), w ~ N(0, I) (seeded):
    the conditional distribution the uncertainty model has to learn there.
    """
    eng = _engine(engine)
    r, b, mask = true_residuals(ds, eng)
    if r.shape[0] == 0:
        raise ValueError("no records without misfire: nothing to plot")
    xs = ds.x[mask]
    fig = Figure(figsize=(15, 5), layout="constrained")
    axes = fig.subplots(1, 3)
    order = np.argsort(b)  # high stress on top
    sc = _stress_scatter(axes[0], r[order], b[order], s=2, rasterized=True)
    lo0, hi0 = np.quantile(r[:, 0], [0.001, 0.999])
    lo1, hi1 = np.quantile(r[:, 1], [0.001, 0.999])
    axes[0].set_xlim(lo0 - 1, hi0 + 1)
    axes[0].set_ylim(lo1 - 0.1, hi1 + 0.1)
    axes[0].set_title(f"all {r.shape[0]} records without misfire", fontsize=10)
    rng = np.random.default_rng(seed)
    w = rng.standard_normal((n_reference, 2))
    for ax, (ca50, imep) in zip(axes[1:], OPERATING_POINTS, strict=True):
        near = (np.abs(xs[:, 0] - ca50) <= OPERATING_POINT_TOL[0]) & (
            np.abs(xs[:, 1] - imep) <= OPERATING_POINT_TOL[1]
        )
        x_op = np.array([ca50, imep, 0.0])
        x_ref = np.broadcast_to(x_op, (n_reference, 3)).copy()
        ref = np.asarray(eng.residual(x_ref, w), dtype=np.float64)
        b_op = float(np.asarray(eng.stress(x_op)))
        ax.scatter(
            ref[:, 0],
            ref[:, 1],
            s=1,
            color="0.75",
            rasterized=True,
            lw=0,
            label=f"engine r(x_op, w), {n_reference} draws",
        )
        _stress_scatter(ax, r[near], b[near], s=8, label=f"data, {int(near.sum())} records")
        ax.set_title(
            f"near ({ca50:g} °CA, {imep:g} bar), b = {b_op:.3f}: ±{OPERATING_POINT_TOL[0]} °CA, "
            f"±{OPERATING_POINT_TOL[1]} bar",
            fontsize=10,
        )
        ax.legend(fontsize=8, loc="lower left", markerscale=4)
        # The reference cloud's far tail would squash the data into a corner.
        qlo, qhi = np.quantile(ref, [0.0005, 0.9995], axis=0)
        pad = 0.08 * (qhi - qlo)
        ax.set_xlim(qlo[0] - pad[0], qhi[0] + pad[0])
        ax.set_ylim(qlo[1] - pad[1], qhi[1] + pad[1])
    for ax in axes:
        ax.set_xlabel("residual CA50 [°CA]")
        ax.axhline(0, lw=0.5, color="0.5")
        ax.axvline(0, lw=0.5, color="0.5")
    axes[0].set_ylabel("residual IMEP [bar]")
    fig.colorbar(sc, ax=axes, label="stress b(x_k)", shrink=0.9)
    fig.suptitle("True residual r = x_{k+1} − f(x_k, u_k) of the virtual engine (CA50, IMEP)")
    return _save(fig, path)


def plot_all(ds: Dataset, directory: str | os.PathLike[str], *, engine: Any = None) -> list[Path]:
    """All data figures into ``directory``; returns the PNG paths."""
    d = Path(directory)
    return [
        plot_timeseries(ds, d / TIMESERIES_NAME),
        plot_histograms(ds, d / HISTOGRAMS_NAME),
        plot_residuals(ds, d / RESIDUALS_NAME, engine=engine),
    ]
