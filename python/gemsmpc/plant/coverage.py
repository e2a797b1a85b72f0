"""Data quality before training: where a dataset's records lie against the system's protocol.

The one home of the coverage report that `gemsmpc data` and `gemsmpc import` write into the
data directory (`COVERAGE_NAME`, JSON, and the figure `COVERAGE_FIGURE`) and whose warnings
`gemsmpc train` prints again (docs/data.md, "Coverage report").

Reference operating points
    The distinct rows of the system's reference schedule (`[reference]` schedule, values of
    the tracked states), then the `[campaign]` operating_points (values of the
    operating_states), in that order; a point both give is listed once, with both sources.

Neighbourhood of a point
    Per state of the point, a half-width in the state's unit: the campaign's
    operating_tolerance if the state is one of the operating_states, else
    `DEFAULT_NEIGHBOURHOOD_SHARE` (5 %) of the state's box width. A record is *near* the point
    when its x_k lies within every half-width (inclusive; the campaign's
    `operating_point_counts` rule). The engine: ±0.5 °CA, ±0.1 bar.

Thin
    A point with fewer than `THIN_RECORDS` (200) records near it (all records, both splits):
    the models have seen little of the place the controller is asked to hold, so a warning.
    (The engine's 50,000-cycle campaign: 114 records near (2 °CA, 2.2 bar), the others 246 or
    more.)

Box coverage
    Per state (records fit for model fitting, `Dataset.valid_mask`: a failed state is
    meaningless) and per input (all records): the range, the shares below / inside / above
    the system's box and the counts in `BOX_BINS` (20) equal bins over the box; a bin with at
    least `COVERED_BIN_RECORDS` (10) records is covered, `covered_share` the covered bins'
    share.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
Bool = npt.NDArray[np.bool_]

COVERAGE_NAME = "coverage.json"
COVERAGE_FIGURE = "coverage.png"
FORMAT_NAME = "gemsmpc.coverage"
FORMAT_VERSION = 1
#: Half-width of the neighbourhood of a reference point on a state without a campaign
#: operating_tolerance, as a share of the state's box width.
DEFAULT_NEIGHBOURHOOD_SHARE = 0.05
#: A reference point with fewer records than this near it lies where the data is thin.
THIN_RECORDS = 200
#: Equal bins over each state's and input's box in the box coverage.
BOX_BINS = 20
#: Records a bin needs to count as covered.
COVERED_BIN_RECORDS = 10


@dataclass(frozen=True)
class ReferencePoint:
    """A reference operating point: the ``values`` of the ``states`` (names, the system's
    units), the neighbourhood ``half_width`` per state (same units) and its ``sources``
    ("reference": the reference schedule, "operating_point": the campaign's)."""

    states: tuple[str, ...]
    values: tuple[float, ...]
    half_width: tuple[float, ...]
    sources: tuple[str, ...]


def half_width(system: Any, state: str) -> float:
    """The neighbourhood half-width of ``state`` [its unit] (module doc)."""
    cp = system.campaign
    if state in cp.operating_states:
        return float(cp.operating_tolerance[cp.operating_states.index(state)])
    j = system.state_index(state)
    return DEFAULT_NEIGHBOURHOOD_SHARE * float(system.x_high[j] - system.x_low[j])


def reference_points(system: Any) -> list[ReferencePoint]:
    """The system's reference operating points with their neighbourhoods (module doc)."""
    ref = system.reference
    cp = system.campaign
    found: list[tuple[tuple[str, ...], tuple[float, ...], list[str]]] = []

    def add(states: tuple[str, ...], values: tuple[float, ...], source: str) -> None:
        key = dict(zip(states, values, strict=True))
        for s, v, src in found:
            if set(s) == set(states) and all(key[n] == x for n, x in zip(s, v, strict=True)):
                if source not in src:
                    src.append(source)
                return
        found.append((states, values, [source]))

    for _, row in ref.schedule:
        add(tuple(ref.tracked), tuple(float(v) for v in row), "reference")
    for row in cp.operating_points:
        add(tuple(cp.operating_states), tuple(float(v) for v in row), "operating_point")
    return [ReferencePoint(states=s, values=v, half_width=tuple(half_width(system, n)
                                                                  for n in s),
                           sources=tuple(src)) for s, v, src in found]


def near_mask(system: Any, x: F64, point: ReferencePoint) -> Bool:
    """(n,) bool: the records whose state x_k (n, n_x) lies in the point's neighbourhood."""
    near = np.ones(x.shape[0], dtype=np.bool_)
    for name, v, hw in zip(point.states, point.values, point.half_width, strict=True):
        near &= np.abs(x[:, system.state_index(name)] - v) <= hw
    return near


def _box_entry(values: F64, low: float, high: float, unit: str, counted: str) -> dict[str, Any]:
    n = int(values.size)
    counts, _ = np.histogram(values, bins=BOX_BINS, range=(low, high))
    below = int((values < low).sum())
    above = int((values > high).sum())
    share = (lambda k: k / n) if n else (lambda k: 0.0)
    return {
        "unit": unit,
        "low": float(low),
        "high": float(high),
        "counted": counted,
        "n": n,
        "min": float(values.min()) if n else None,
        "max": float(values.max()) if n else None,
        "share_below": share(below),
        "share_inside": share(n - below - above),
        "share_above": share(above),
        "bin_counts": counts.astype(int).tolist(),
        "covered_share": float((counts >= COVERED_BIN_RECORDS).mean()),
    }


def coverage_report(ds: Any, system: Any = None) -> dict[str, Any]:
    """The coverage report (module doc) of the dataset ``ds`` (a `Dataset`, or any records
    with x (n, n_x), u (n, n_u), failed and is_train (n,) in the system's units) of
    ``system`` (None: ``ds.system``), as a JSON-ready dict; `warnings` lists the thin points
    in words."""
    from gemsmpc.system import load_system

    sys_ = load_system(system if system is not None else getattr(ds, "system", None))
    x = np.asarray(ds.x, dtype=np.float64)
    u = np.asarray(ds.u, dtype=np.float64)
    is_train = np.asarray(ds.is_train, dtype=np.bool_)
    valid = ~np.asarray(ds.failed, dtype=np.bool_) & ~sys_.failure_mask(x)
    n = int(x.shape[0])
    points = []
    for p in reference_points(sys_):
        near = near_mask(sys_, x, p)
        count = int(near.sum())
        points.append({
            "sources": list(p.sources),
            "states": list(p.states),
            "values": list(p.values),
            "half_width": list(p.half_width),
            "records": count,
            "train": int((near & is_train).sum()),
            "test": int((near & ~is_train).sum()),
            "usable_train": int((near & is_train & valid).sum()),
            "thin": count < THIN_RECORDS,
        })
    box = {
        "states": {name: _box_entry(x[valid, j], sys_.x_low[j], sys_.x_high[j],
                                    sys_.state_units[j], "records fit for model fitting")
                   for j, name in enumerate(sys_.state_names)},
        "inputs": {name: _box_entry(u[:, j], sys_.u_low[j], sys_.u_high[j],
                                    sys_.input_units[j], "all records")
                   for j, name in enumerate(sys_.input_names)},
    }
    report: dict[str, Any] = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "system": {"name": sys_.name, "version": sys_.version, "digest": sys_.digest()},
        "data_sha256": (getattr(ds, "metadata", None) or {}).get("data_sha256"),
        "n_records": n,
        "n_train": int(is_train.sum()),
        "n_test": int((~is_train).sum()),
        "n_fit": int(valid.sum()),
        "rules": {
            "neighbourhood": (
                "x_k within the half-width of every state of the point: the campaign's "
                f"operating_tolerance, else {DEFAULT_NEIGHBOURHOOD_SHARE:g} of the state's box "
                "width"),
            "default_neighbourhood_share": DEFAULT_NEIGHBOURHOOD_SHARE,
            "thin": f"fewer than {THIN_RECORDS} records (both splits) near the point",
            "thin_records": THIN_RECORDS,
            "box_bins": BOX_BINS,
            "covered_bin_records": COVERED_BIN_RECORDS,
        },
        "points": points,
        "box": box,
    }
    report["warnings"] = thin_warnings(report, sys_)
    return report


def point_text(system: Any, point: dict[str, Any]) -> tuple[str, str]:
    """("(2 °CA, 2.2 bar)", "±0.5 °CA/±0.1 bar"): a point and its neighbourhood in words."""
    from gemsmpc.report.data_figures import unit_text

    units = [unit_text(system.state_units[system.state_index(s)]) for s in point["states"]]
    where = ", ".join(f"{v:g} {u}".rstrip() for v, u in zip(point["values"], units,
                                                           strict=True))
    tol = "/".join(f"±{h:g} {u}".rstrip() for h, u in zip(point["half_width"], units,
                                                         strict=True))
    return f"({where})", tol


def thin_warnings(report: dict[str, Any], system: Any) -> list[str]:
    """One line per thin point of ``report`` (`coverage_report`)."""
    out = []
    for p in report["points"]:
        if not p["thin"]:
            continue
        where, tol = point_text(system, p)
        what = " and ".join("a reference" if s == "reference" else "an operating point"
                            for s in p["sources"])
        out.append(
            f"{what} of the protocol, {', '.join(p['states'])} = {where}, lies where the data "
            f"is thin: {p['records']} records within {tol} ({p['usable_train']} fit for "
            f"training) in {report['n_records']}, fewer than {THIN_RECORDS}"
        )
    return out


def summary_lines(report: dict[str, Any], system: Any) -> list[str]:
    """The report in a few lines for a command's summary (indented by two spaces)."""
    lines = []
    for p in report["points"]:
        where, tol = point_text(system, p)
        mark = "  THIN" if p["thin"] else ""
        lines.append(f"  near {where} {tol}: {p['records']} records ({p['train']} train, "
                     f"{p['test']} test){mark}")
    cov = [f"{name} {e['covered_share']:.0%}"
           for group in ("states", "inputs") for name, e in report["box"][group].items()]
    lines.append(f"  box coverage  {', '.join(cov)} of {BOX_BINS} bins with >= "
                 f"{COVERED_BIN_RECORDS} records")
    return lines


def brief_line(report: dict[str, Any]) -> str:
    """One line: the points, how many are thin, the smallest box coverage."""
    thin = sum(p["thin"] for p in report["points"])
    cov = [(e["covered_share"], n) for g in ("states", "inputs")
           for n, e in report["box"][g].items()]
    low, name = min(cov) if cov else (1.0, "-")
    return (f"{len(report['points'])} reference point(s), {thin} thin (< {THIN_RECORDS} "
            f"records near); box bins covered >= {low:.0%} ({name} least)")


def write_coverage(ds: Any, directory: str | os.PathLike[str], *, plots: bool = True,
                   system: Any = None) -> tuple[dict[str, Any], list[Path]]:
    """Write the coverage report of ``ds`` (JSON, `COVERAGE_NAME`) and, with ``plots``, its
    figure (`COVERAGE_FIGURE`; without, an older figure is removed) into ``directory``,
    atomically; returns (report, paths written)."""
    from gemsmpc.fileio import atomic_write_text, jsonable

    d = Path(directory)
    report = coverage_report(ds, system)
    path = d / COVERAGE_NAME
    atomic_write_text(path, json.dumps(jsonable(report), indent=2, allow_nan=False) + "\n")
    written = [path]
    fig_path = d / COVERAGE_FIGURE
    if plots:
        from gemsmpc.report.data_figures import plot_coverage

        written.append(plot_coverage(ds, report, fig_path, system=system))
    else:
        fig_path.unlink(missing_ok=True)
    return report, written
