"""Figures of the excitation campaign (training data): time series, histograms, residuals.

Each ``plot_*`` writes one PNG and returns its path. Every panel is labelled from the
dataset's system (`Dataset.system`, its state and input labels and units): one panel per
state and per input. The residual figure needs the plant's conditional mean; ``plant``
defaults to ``system.make_plant()`` (``engine``, the old argument, is accepted as the plant:
an object with ``f(x, u)`` as its mean). Optional plant methods it uses: ``stress(x)``
(colours the residuals, ``(...)`` in [0, 1]) and ``residual(x, w)`` (draws of the residual on
the residual states, ``(..., n_r)``, for the reference clouds; else ``step − mean`` at the safe
input, one draw at a time).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from matplotlib.figure import Figure

from gemsmpc.plant.campaign import failure_count_key, failure_name
from gemsmpc.plant.dataset import Dataset
from gemsmpc.report.png import save_png

F64 = npt.NDArray[np.float64]

TIMESERIES_NAME = "data_timeseries.png"
HISTOGRAMS_NAME = "data_histograms.png"
RESIDUALS_NAME = "data_residuals.png"

_DPI = 120
#: Reference draws at an operating point when the plant has no vectorised `residual`.
_SLOW_REFERENCE_DRAWS = 2000
#: Records of the residual figure (drawn seeded when there are more): the true residual needs
#: the plant's mean at every record (the CSTR's: a quadrature, 1.7 ms a record).
MAX_RESIDUAL_RECORDS = 10_000


def unit_text(unit: str) -> str:
    """A unit as printed on figures and summaries: "deg" becomes "°" ("degCA" -> "°CA",
    "bar/degCA" -> "bar/°CA")."""
    return unit.replace("deg", "°")


def axis_label(label: str, unit: str) -> str:
    """"label [unit]" (just the label for a unitless quantity)."""
    u = unit_text(unit)
    return f"{label} [{u}]" if u else label


def _system(ds: Dataset) -> Any:
    from gemsmpc.system import load_system

    return load_system(getattr(ds, "system", None))


def _plant(system: Any, plant: Any, engine: Any) -> Any:
    if plant is not None and engine is not None:
        raise ValueError("give plant or engine (its old name), not both")
    p = plant if plant is not None else engine
    return system.make_plant() if p is None else p


def _save(fig: Figure, path: str | os.PathLike[str]) -> Path:
    return save_png(fig, path, dpi=_DPI)


def _runs(mask: npt.NDArray[np.bool_]) -> list[tuple[int, int]]:
    """[start, stop) index pairs of the True runs of a 1-D bool array."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(m))
    return list(zip(edges[0::2].tolist(), edges[1::2].tolist(), strict=True))


def _state_range(ds: Dataset, j: int, low: float, high: float) -> tuple[float, float]:
    """Plot range of state j: its box and the 0.1–99.9 % range of the records fit for
    training, padded by a tenth (the other states of a failed record may be meaningless;
    they are clipped to this range)."""
    y = ds.x[ds.valid_mask(), j]
    lo, hi = low, high
    if y.size:
        qlo, qhi = np.quantile(y, [0.001, 0.999])
        lo, hi = min(lo, float(qlo)), max(hi, float(qhi))
    pad = 0.1 * (hi - lo)
    return lo - pad, hi + pad


def plot_timeseries(
    ds: Dataset,
    path: str | os.PathLike[str],
    *,
    start: int | None = None,
    length: int = 300,
) -> Path:
    """States and applied inputs over ``length`` consecutive records from ``start``, one
    panel per state and per input.

    Default ``start``: 60 records before the first failure (else the first safety
    intervention, else 0), so the excerpt shows the filter at work. Safety records are shaded,
    failed outcomes marked; states are clipped to the plot range and dashed lines are the
    constraint box (dotted: the input box).
    """
    system = _system(ds)
    n = len(ds)
    if n == 0:
        raise ValueError("cannot plot the time series of an empty dataset")
    if length < 2:
        raise ValueError(f"length must be >= 2, got {length}")
    if start is None:
        events = np.flatnonzero(ds.failed)
        if events.size == 0:
            events = np.flatnonzero(ds.safety)
        start = max(0, int(events[0]) - 60) if events.size else 0
    start = int(np.clip(start, 0, max(0, n - 2)))
    stop = min(n, start + length)
    k = ds.cycle[start:stop]
    x = ds.x[start:stop]
    u = ds.u[start:stop]
    fail = ds.failed[start:stop]
    saf = ds.safety[start:stop]
    n_x, n_u = system.dims.n_x, system.dims.n_u
    fname = failure_name(system)

    fig = Figure(figsize=(11, max(4.0, 10.0 * (n_x + n_u) / 6.0)), layout="constrained")
    axes = np.atleast_1d(fig.subplots(n_x + n_u, 1, sharex=True))
    ylims = [_state_range(ds, j, system.x_low[j], system.x_high[j]) for j in range(n_x)]
    for j in range(n_x):
        ax = axes[j]
        lo, hi = ylims[j]
        ax.plot(k, np.clip(x[:, j], lo, hi), lw=0.9, color="C0")
        ax.axhline(system.x_low[j], ls="--", lw=0.8, color="0.4")
        ax.axhline(system.x_high[j], ls="--", lw=0.8, color="0.4")
        ax.set_ylim(lo, hi)
        ax.set_ylabel(axis_label(system.state_labels[j], system.state_units[j]))
    for j in range(n_u):
        ax = axes[n_x + j]
        ax.step(k, u[:, j], where="post", lw=0.9, color="C2")
        ax.axhline(system.u_low[j], ls=":", lw=0.8, color="0.4")
        ax.axhline(system.u_high[j], ls=":", lw=0.8, color="0.4")
        ax.set_ylabel(axis_label(system.input_labels[j], system.input_units[j]))
    for a, b in _runs(saf):
        for ax in axes:
            ax.axvspan(k[a] - 0.5, k[b - 1] + 0.5, color="orange", alpha=0.25, lw=0)
    # failed[k] flags x_{k+1}: mark it at cycle k + 1.
    kf = k[fail] + 1
    for j, (lo, hi) in enumerate(ylims):
        axes[j].plot(kf, np.full(kf.shape, hi - 0.07 * (hi - lo)), "v", color="red", ms=5,
                     ls="none")
    handles = [
        axes[0].plot([], [], "v", color="red", ls="none", label=f"{fname} (x_{{k+1}})")[0],
        axes[0].fill_between([], [], color="orange", alpha=0.25, label="safety filter active"),
        axes[0].plot([], [], "--", color="0.4", label="constraint box")[0],
    ]
    axes[0].legend(handles=handles, loc="upper right", fontsize=8, ncol=3)
    axes[-1].set_xlabel("cycle k")
    fig.suptitle(
        f"Excitation campaign of {system.name}, cycles {int(k[0])}–{int(k[-1])}: "
        f"{int(fail.sum())} {failure_count_key(system)}, {len(_runs(saf))} safety "
        "interventions in this excerpt"
    )
    return _save(fig, path)


def plot_histograms(ds: Dataset, path: str | os.PathLike[str]) -> Path:
    """Histograms of the states x_k (records fit for training, top row) and of the applied
    inputs (bottom row), one panel each.

    States exclude failure-related records (`Dataset.valid_mask`); the binning range is the
    0.2–99.8 % quantile range, the count outside is given in the title.
    """
    system = _system(ds)
    if len(ds) == 0:
        raise ValueError("cannot plot histograms of an empty dataset")
    n_x, n_u = system.dims.n_x, system.dims.n_u
    valid = ds.valid_mask()
    ncol = max(n_x, n_u)
    fig = Figure(figsize=(max(4.0 * ncol, 10.0), 6.5), layout="constrained")
    axes = np.asarray(fig.subplots(2, ncol, squeeze=False))
    xs = ds.x[valid]
    for j in range(n_x):
        ax = axes[0, j]
        y = xs[:, j]
        name = axis_label(system.state_labels[j], system.state_units[j])
        if y.size:
            lo, hi = np.quantile(y, [0.002, 0.998])
            inside = (y >= lo) & (y <= hi)
            ax.hist(y[inside], bins=80, color="C0", alpha=0.85, histtype="stepfilled")
            ax.set_title(f"{name}  ({int((~inside).sum())} outside range)", fontsize=9)
        ax.axvline(system.x_low[j], ls="--", lw=0.8, color="0.3")
        ax.axvline(system.x_high[j], ls="--", lw=0.8, color="0.3")
        ax.set_xlabel(name)
    axes[0, 0].set_ylabel("records")
    for j in range(n_u):
        ax = axes[1, j]
        layers = ((~ds.safety, "C2", 0.85, "APRBS"), (ds.safety, "orange", 0.9, "safety filter"))
        for rows, color, alpha, name in layers:  # on the same bins
            ax.hist(
                ds.u[rows, j],
                bins=60,
                range=(system.u_low[j], system.u_high[j]),
                color=color,
                alpha=alpha,
                histtype="stepfilled",
                label=name,
            )
        ax.set_xlabel(axis_label(system.input_labels[j], system.input_units[j]))
        ax.set_yscale("log")
    for row, used in ((0, n_x), (1, n_u)):
        for j in range(used, ncol):
            axes[row, j].set_visible(False)
    axes[1, 0].set_ylabel("records (log)")
    axes[1, 0].legend(fontsize=8)
    fig.suptitle(
        f"Campaign of {len(ds)} records: states of {int(valid.sum())} records without "
        f"{failure_name(system)} (top), applied inputs (bottom)"
    )
    return _save(fig, path)


def _mean_fn(plant: Any) -> Any:
    for name in ("mean", "f"):  # f: the old engine object's mean
        m = getattr(plant, name, None)
        if callable(m):
            return m
    return None


def _batch_mean(plant: Any, x: F64, u: F64, n_x: int) -> F64:
    """The plant's mean at every row of x (m, n_x), u (m, n_u): one vectorised call if the
    plant's mean broadcasts, else one call per row."""
    mean = _mean_fn(plant)
    if mean is None:
        raise ValueError(f"the residual figure needs the plant's mean(x, u); "
                         f"{type(plant).__name__} has none")
    m = x.shape[0]
    try:
        out = np.asarray(mean(x, u), dtype=np.float64)
        if out.shape == (m, n_x):
            return out
    except (ValueError, TypeError, IndexError):
        pass
    out = np.empty((m, n_x), dtype=np.float64)
    for i in range(m):
        out[i] = np.asarray(mean(x[i].copy(), u[i].copy()), dtype=np.float64).reshape(n_x)
    return out


def _stress(plant: Any, x: F64) -> F64 | None:
    s = getattr(plant, "stress", None)
    return np.asarray(s(x), dtype=np.float64) if callable(s) else None


def true_residuals(
    ds: Dataset, engine: Any = None, *, plant: Any = None, max_records: int | None = None,
    seed: int = 0,
) -> tuple[Any, ...]:
    """(r, b, mask): the true residual r = x_{k+1} − mean(x_k, u_k) on the system's residual
    states, shape (m, n_r), the plant's stress b(x_k) (m,) (None if the plant has no
    `stress`), for the records of `Dataset.valid_mask` (mask (n,)); with `max_records`, at
    most that many of them, drawn uniformly (seeded; a plant's mean may cost milliseconds a
    call: the CSTR's is a quadrature)."""
    system = _system(ds)
    p = _plant(system, plant, engine)
    res = list(system.dims.residual)
    mask = ds.valid_mask()
    idx = np.flatnonzero(mask)
    if max_records is not None and len(idx) > max_records:
        keep = np.random.default_rng(seed).choice(len(idx), max_records, replace=False)
        mask = np.zeros_like(mask)
        mask[idx[np.sort(keep)]] = True
    x = np.ascontiguousarray(ds.x[mask])
    u = np.ascontiguousarray(ds.u[mask])
    fx = _batch_mean(p, x, u, system.dims.n_x)
    r = ds.x_next[mask][:, res] - fx[:, res]
    return r, _stress(p, x), mask


def _reference_draws(system: Any, plant: Any, x_op: F64, n_draws: int, seed: int) -> F64:
    """Draws (N, n_r) of the residual at the state x_op (n_x,), w ~ N(0, I) seeded: the
    plant's `residual(x, w)` if it has one (n_draws), else step − mean at the safe input
    (at most `_SLOW_REFERENCE_DRAWS`, one plant step each)."""
    res = list(system.dims.residual)
    rng = np.random.default_rng(seed)
    residual = getattr(plant, "residual", None)
    if callable(residual):
        w = rng.standard_normal((n_draws, system.dims.noise_dim))
        x_ref = np.broadcast_to(x_op, (n_draws, system.dims.n_x)).copy()
        return np.asarray(residual(x_ref, w), dtype=np.float64).reshape(n_draws, len(res))
    n = min(n_draws, _SLOW_REFERENCE_DRAWS)
    w = rng.standard_normal((n, system.dims.noise_dim))
    u = np.array(system.safe_input, dtype=np.float64)
    mean = np.asarray(_mean_fn(plant)(x_op.copy(), u.copy()), dtype=np.float64)
    out = np.empty((n, len(res)), dtype=np.float64)
    for i in range(n):
        out[i] = (np.asarray(plant.step(x_op.copy(), u.copy(), w[i]), dtype=np.float64)
                  - mean)[res]
    return out


def plot_residuals(
    ds: Dataset,
    path: str | os.PathLike[str],
    *,
    engine: Any = None,
    plant: Any = None,
    n_reference: int = 20_000,
    seed: int = 0,
    max_records: int = MAX_RESIDUAL_RECORDS,
) -> Path:
    """The true residual on the residual states, coloured by the plant's stress b(x_k) if
    it has one: a scatter of the first two residual states (a histogram for one).

    Left: the records fit for training (at most ``max_records``, drawn seeded). Then, per
    operating point of the system's `[campaign]` table (the engine: (7 °CA, 3 bar) and
    (2 °CA, 2.2 bar), ±0.5 °CA / ±0.1 bar), the records whose x_k lies within its
    tolerances, over ``n_reference`` grey draws of the plant's residual there (w ~ N(0, I),
    seeded; the other states at their box centre): the conditional distribution the
    uncertainty model has to learn there.
    """
    system = _system(ds)
    p = _plant(system, plant, engine)
    r, b, mask = true_residuals(ds, plant=p, max_records=max_records, seed=seed)
    if r.shape[0] == 0:
        raise ValueError(f"no records without {failure_name(system)}: nothing to plot")
    res = list(system.dims.residual)
    labels = [system.state_labels[i] for i in res]
    units = [unit_text(system.state_units[i]) for i in res]
    scatter = len(res) >= 2
    cp = system.campaign
    idx = [system.state_index(s) for s in cp.operating_states]
    xs = ds.x[mask]
    n_panels = 1 + len(cp.operating_points)
    fig = Figure(figsize=(5 * n_panels, 5), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, n_panels))

    def draw(ax: Any, rr: F64, bb: F64 | None, **kw: Any) -> Any:
        if not scatter:
            return ax.hist(rr[:, 0], bins=60, density=True, alpha=0.7, color="C0",
                           label=kw.get("label"))
        if bb is None:
            return ax.scatter(rr[:, 0], rr[:, 1], color="C0", lw=0, **kw)
        # on the colour bar's one 0..1 scale
        return ax.scatter(rr[:, 0], rr[:, 1], c=bb, cmap="viridis", vmin=0, vmax=1, lw=0, **kw)

    sc = None
    if b is not None and scatter:
        order = np.argsort(b)  # high stress on top
        sc = draw(axes[0], r[order], b[order], s=2, rasterized=True)
    else:
        draw(axes[0], r, None, s=2, rasterized=True)
    lo0, hi0 = np.quantile(r[:, 0], [0.001, 0.999])
    pad0 = max(0.05 * (hi0 - lo0), 1e-12)
    axes[0].set_xlim(lo0 - pad0, hi0 + pad0)
    if scatter:
        lo1, hi1 = np.quantile(r[:, 1], [0.001, 0.999])
        pad1 = max(0.05 * (hi1 - lo1), 1e-12)
        axes[0].set_ylim(lo1 - pad1, hi1 + pad1)
    n_ok = int(ds.valid_mask().sum())
    which = "all" if r.shape[0] == n_ok else f"{r.shape[0]} of {n_ok}"
    axes[0].set_title(f"{which} records without {failure_name(system)}", fontsize=10)
    centre = (np.asarray(system.x_low) + np.asarray(system.x_high)) / 2.0
    state_units = [unit_text(u) for u in system.state_units]
    for ax, point in zip(axes[1:], cp.operating_points, strict=True):
        near = np.ones(xs.shape[0], dtype=np.bool_)
        for j, v, tol in zip(idx, point, cp.operating_tolerance, strict=True):
            near &= np.abs(xs[:, j] - v) <= tol
        x_op = centre.copy()
        x_op[idx] = point
        ref = _reference_draws(system, p, x_op, n_reference, seed)
        where = ", ".join(f"{v:g} {state_units[j]}".rstrip()
                          for j, v in zip(idx, point, strict=True))
        tols = ", ".join(f"±{t} {state_units[j]}".rstrip()
                         for j, t in zip(idx, cp.operating_tolerance, strict=True))
        b_op = _stress(p, x_op)
        stress = f", b = {float(b_op):.3f}" if b_op is not None else ""
        if scatter:
            ax.scatter(ref[:, 0], ref[:, 1], s=1, color="0.75", rasterized=True, lw=0,
                       label=f"plant residual at x_op, {ref.shape[0]} draws")
            draw(ax, r[near], None if b is None else b[near], s=8,
                 label=f"data, {int(near.sum())} records")
        else:
            ax.hist(ref[:, 0], bins=60, density=True, color="0.75",
                    label=f"plant residual at x_op, {ref.shape[0]} draws")
            if near.any():
                ax.hist(r[near, 0], bins=30, density=True, alpha=0.7, color="C0",
                        label=f"data, {int(near.sum())} records")
        ax.set_title(f"near ({where}){stress}: {tols}", fontsize=10)
        ax.legend(fontsize=8, loc="lower left", markerscale=4)
        # The reference cloud's far tail would squash the data into a corner.
        qlo, qhi = np.quantile(ref, [0.0005, 0.9995], axis=0)
        pad = np.maximum(0.08 * (qhi - qlo), 1e-12)
        ax.set_xlim(qlo[0] - pad[0], qhi[0] + pad[0])
        if scatter:
            ax.set_ylim(qlo[1] - pad[1], qhi[1] + pad[1])
    for ax in axes:
        ax.set_xlabel(axis_label(f"residual {labels[0]}", units[0]))
        if scatter:
            ax.axhline(0, lw=0.5, color="0.5")
        ax.axvline(0, lw=0.5, color="0.5")
    axes[0].set_ylabel(axis_label(f"residual {labels[1]}", units[1]) if scatter else "density")
    if sc is not None:
        fig.colorbar(sc, ax=axes, label="stress b(x_k)", shrink=0.9)
    shown = ", ".join(labels[:2])
    fig.suptitle(f"True residual r = x_{{k+1}} − mean(x_k, u_k) of {system.name} ({shown})")
    return _save(fig, path)


def plot_all(
    ds: Dataset, directory: str | os.PathLike[str], *, engine: Any = None, plant: Any = None
) -> list[Path]:
    """All data figures into ``directory``; returns the PNG paths. The residual figure
    needs the plant's mean: for a plant without one it is not drawn (an old one is
    removed)."""
    d = Path(directory)
    system = _system(ds)
    p = _plant(system, plant, engine)
    out = [plot_timeseries(ds, d / TIMESERIES_NAME), plot_histograms(ds, d / HISTOGRAMS_NAME)]
    if _mean_fn(p) is not None:
        out.append(plot_residuals(ds, d / RESIDUALS_NAME, plant=p))
    else:
        (d / RESIDUALS_NAME).unlink(missing_ok=True)
    return out


def plot_coverage(ds: Any, report: dict[str, Any], path: str | os.PathLike[str], *,
                  system: Any = None) -> Path:
    """The coverage report's figure (`gemsmpc.plant.coverage`): one histogram per state
    (records fit for model fitting) and per input (all records) on the report's bins over the
    system's box (dashed: the box; bins below the covered count light), the reference
    points' values marked on their states (red: thin), and, for points on two or more states,
    the records on the first two of them with each neighbourhood drawn and its count.
    Written atomically (rendered in memory, then `atomic_write`)."""
    import io

    from matplotlib.patches import Rectangle

    from gemsmpc.fileio import atomic_write
    from gemsmpc.plant.coverage import COVERED_BIN_RECORDS
    from gemsmpc.system import load_system

    sys_ = load_system(system if system is not None else getattr(ds, "system", None))
    x = np.asarray(ds.x, dtype=np.float64)
    u = np.asarray(ds.u, dtype=np.float64)
    valid = ~np.asarray(ds.failed, dtype=np.bool_) & ~sys_.failure_mask(x)
    n_x, n_u = sys_.dims.n_x, sys_.dims.n_u
    points = report["points"]
    pair = next((p["states"][:2] for p in points if len(p["states"]) >= 2), None)
    ncol = max(n_x, n_u)
    fig = Figure(figsize=(max(10.0, 3.6 * ncol + (5.0 if pair else 0.0)), 6.5),
                 layout="constrained")
    grid = fig.add_gridspec(2, ncol + (2 if pair else 0))

    def panel(ax: Any, values: F64, entry: dict[str, Any], label: str, unit: str) -> None:
        lo, hi = entry["low"], entry["high"]
        counts = np.asarray(entry["bin_counts"])
        edges = np.linspace(lo, hi, counts.size + 1)
        colors = ["C0" if c >= COVERED_BIN_RECORDS else "#c6dbef" for c in counts]
        ax.bar(edges[:-1], counts, width=np.diff(edges), align="edge", color=colors, lw=0)
        ax.axvline(lo, ls="--", lw=0.8, color="0.3")
        ax.axvline(hi, ls="--", lw=0.8, color="0.3")
        out = entry["share_below"] + entry["share_above"]
        ax.set_title(f"{axis_label(label, unit)}\ncovered {entry['covered_share']:.0%}, "
                     f"outside box {out:.1%}", fontsize=9)
        ax.set_xlim(lo - 0.05 * (hi - lo), hi + 0.05 * (hi - lo))

    for j, name in enumerate(sys_.state_names):
        ax = fig.add_subplot(grid[0, j])
        panel(ax, x[valid, j], report["box"]["states"][name], sys_.state_labels[j],
              sys_.state_units[j])
        for p in points:
            if name in p["states"]:
                v = p["values"][p["states"].index(name)]
                ax.axvline(v, lw=1.2, color="red" if p["thin"] else "green", alpha=0.8)
        if j == 0:
            ax.set_ylabel("records (states fit for fitting)")
    for j, name in enumerate(sys_.input_names):
        ax = fig.add_subplot(grid[1, j])
        panel(ax, u[:, j], report["box"]["inputs"][name], sys_.input_labels[j],
              sys_.input_units[j])
        if j == 0:
            ax.set_ylabel("records")
    if pair:
        a, b = (sys_.state_index(s) for s in pair)
        ax = fig.add_subplot(grid[:, ncol:])
        def padded(j: int) -> tuple[float, float]:
            lo, hi = float(sys_.x_low[j]), float(sys_.x_high[j])
            return lo - 0.05 * (hi - lo), hi + 0.05 * (hi - lo)

        ax.hist2d(x[valid, a], x[valid, b], bins=80, range=[padded(a), padded(b)],
                  cmap="Greys", cmin=1)
        for p in points:
            if p["states"][:2] != pair:
                continue
            (va, vb), (ha, hb) = p["values"][:2], p["half_width"][:2]
            color = "red" if p["thin"] else "green"
            ax.add_patch(Rectangle((va - ha, vb - hb), 2 * ha, 2 * hb, fill=False,
                                   edgecolor=color, lw=1.5))
            ax.annotate(str(p["records"]), (va + ha, vb + hb), color=color, fontsize=8)
        ax.set_xlabel(axis_label(sys_.state_labels[a], sys_.state_units[a]))
        ax.set_ylabel(axis_label(sys_.state_labels[b], sys_.state_units[b]))
        ax.set_title("records near each reference point (red: thin)", fontsize=9)
    fig.suptitle(f"Coverage of {report['n_records']} records: bins with >= "
                 f"{COVERED_BIN_RECORDS} records dark; reference points green, thin red")
    buf = io.BytesIO()
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    fig.savefig(buf, format="png", dpi=_DPI)
    out = Path(path)
    atomic_write(out, buf.getvalue())
    return out
