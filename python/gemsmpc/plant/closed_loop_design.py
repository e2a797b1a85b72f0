"""The `closed-loop` data-collection design: data as a lab logs it, under its own controller.

The system's `nmpc` controller (the controller table's, `ControllerConfig.for_system`
defaults) on a first model (`--models`: trained on earlier data, `gemsmpc data` + `gemsmpc
train`) closes the loop on the plant. Rule, for each record the safety filter does not set:

Reference
    Held rows: a row holds for a length drawn uniformly from hold_min..hold_max (the system's
    `[campaign]`); each tracked state's value is drawn uniformly from `reference_levels`
    equally spaced levels over its range, [min − m·width, max + m·width] ∩ its box, where
    min/max are the state's values over the system's reference schedule rows, width its box
    width and m = `reference_margin` (m >= 1 gives the whole box). The levels are a grid so
    that an unreachable reference costs the controller one failed trim search (cached per
    reference) rather than one per row. A row whose solve raises (e.g. a reference the
    model cannot hold: no trim) ends after that record: the next record starts a fresh row.
    After the filter releases, a fresh row starts.
Input
    u_k = clip(u_c + d_k, box), u_c the controller's input for (x_k, r_k) and d_k ~ N(0,
    diag((`dither` · input box width)²)) i.i.d. per cycle. A solve that raises or returns
    a non-finite input keeps the previous u_c (the safe input after the filter, which also
    resets the controller's warm start); a solve the controller flags (failure or its own
    fallback) applies the input it returns, as a study does
    (`gemsmpc.experiments.closed_loop.simulate_run`).
Randomness
    After the campaign's noise: the reference holds (n + 1,), the level indices
    (n + 1, n_tracked), the dither (n, n_u) ~ N(0, I), from the campaign's stream.
Budget
    The first model's data cycles count: `prior_cycles` is its dataset's
    `budget_cycles_total` (its own first model's cycles included), else its `n_cycles`.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from gemsmpc.plant.excitation import DesignContext, Excitation, Option, number_at_least

F64 = npt.NDArray[np.float64]

#: The controller of the design (a row of `gemsmpc.controllers.table`).
CONTROLLER = "nmpc"

OPTIONS: dict[str, Option] = {
    "dither": Option(0.05, number_at_least(0.0),
                     "input dither standard deviation, a share of each input's box width"),
    "reference_margin": Option(0.05, number_at_least(0.0),
                               "widening of the schedule's span on each side, a share of the "
                               "tracked state's box width (>= 1: the whole box)"),
    "reference_levels": Option(9, number_at_least(2, integer=True),
                               "levels of the reference grid per tracked state"),
}


def reference_grid(system: Any, margin: float, levels: int) -> F64:
    """(levels, n_tracked) reference levels, one column per tracked state in the system's
    order and units (module doc, "Reference")."""
    rs = system.reference
    rows = np.array([v for _, v in rs.schedule], dtype=np.float64).reshape(
        len(rs.schedule), len(rs.tracked))
    idx = [system.state_index(t) for t in rs.tracked]
    x_lo = np.asarray(system.x_low, dtype=np.float64)[idx]
    x_hi = np.asarray(system.x_high, dtype=np.float64)[idx]
    width = x_hi - x_lo
    lo = np.maximum(x_lo, rows.min(axis=0) - margin * width)
    hi = np.minimum(x_hi, rows.max(axis=0) + margin * width)
    share = np.linspace(0.0, 1.0, levels)[:, None]
    return lo + share * (hi - lo)


def first_model(models: Any, system: Any) -> tuple[Any, dict[str, Any], int | None]:
    """(Models, provenance, prior cycles) of the design's first model: `models` a models
    directory (loaded for `system`: another system's models are refused, one line) or a
    `Models`. The provenance names the directory, its models_sha256 and the data it was
    trained on; the prior cycles are that data's budget (module doc, "Budget"; None with a
    warning if the models record no data cycles)."""
    from gemsmpc.models import load_models
    from gemsmpc.models.io import models_hash

    if isinstance(models, str | Path):
        d = Path(models)
        loaded = load_models(d, system=system, variants=False)
        prov: dict[str, Any] = {"models_dir": str(d.resolve()), "models_sha256": models_hash(d)}
    else:
        loaded = models
        prov = {"models_dir": None, "models_sha256": None}
    data = loaded.info.get("data") if isinstance(loaded.info, dict) else None
    meta = data.get("metadata") if isinstance(data, dict) else None
    meta = meta if isinstance(meta, dict) else {}
    cycles = meta.get("n_cycles")
    budget = meta.get("budget_cycles_total", cycles)
    rec = meta.get("design")
    prov.update({
        "data_sha256": meta.get("data_sha256"),
        "data_cycles": cycles,
        "data_budget_cycles_total": budget,
        # imported logs record no design; data from before designs existed is aprbs
        "data_design": rec.get("name") if isinstance(rec, dict) else
        ("imported" if "imported" in meta else "aprbs"),
    })
    prior = budget if isinstance(budget, int) and not isinstance(budget, bool) else None
    if prior is None:
        warnings.warn("the first model records no data cycles (models.json data.metadata."
                      "n_cycles): budget_cycles_total is recorded as null", stacklevel=2)
    return loaded, prov, prior


class ClosedLoop(Excitation):
    """The closed-loop design (module doc) on `ctx.models`."""

    def __init__(self, ctx: DesignContext) -> None:
        from gemsmpc.controllers.table import build_controller

        sys_ = ctx.system
        cp = sys_.campaign
        opts = ctx.options
        if ctx.models is None:
            raise ValueError("design 'closed-loop' needs a first model (models=, --models)")
        models, self._prov, self.prior_cycles = first_model(ctx.models, sys_)
        self._ctrl = build_controller(CONTROLLER, ctx.plant, models, {}, system=sys_)
        self._lo, self._hi = ctx.box
        self._grid = reference_grid(sys_, opts["reference_margin"], opts["reference_levels"])
        # a row may end after one record (its solve raised), so as many rows as records
        m = ctx.n_cycles + 1
        n_t = self._grid.shape[1]
        self._holds = ctx.rng.integers(cp.hold_min, cp.hold_max + 1, size=m).tolist()
        pick = ctx.rng.integers(0, self._grid.shape[0], size=(m, n_t))
        self._refs = self._grid[pick, np.arange(n_t)]
        self._dither = ctx.rng.standard_normal((ctx.n_cycles, sys_.dims.n_u)) * (
            opts["dither"] * (self._hi - self._lo))
        self._safe = np.asarray(sys_.safe_input, dtype=np.float64)
        self._u_c = self._safe.copy()
        self._seg = -1
        self._left = 0
        self._n_u = sys_.dims.n_u
        self._tracked = tuple(sys_.reference.tracked)
        self._first_exception: str | None = None
        self._counts = {"solves": 0, "solve_exceptions": 0, "solve_flagged": 0}

    def input(self, k: int, x: F64) -> list[float]:
        if self._left == 0:
            self._seg += 1
            self._left = self._holds[self._seg]
        self._left -= 1
        self._counts["solves"] += 1
        try:
            sol = self._ctrl.solve(np.array(x, dtype=np.float64), self._refs[self._seg].copy())
        except Exception as exc:  # e.g. no trim for this reference: counted, the loop goes on
            sol = None
            self._counts["solve_exceptions"] += 1
            if self._first_exception is None:
                self._first_exception = f"{type(exc).__name__}: {exc}"
            # a lab does not hold a set-point its controller cannot serve: the next record
            # starts a fresh row (an unreachable level's trim failure is cached, so a
            # redraw of it costs no second search)
            self._left = 0
        if sol is not None:
            u0 = np.asarray(sol.u0, dtype=np.float64).reshape(-1)
            if not (sol.success and sol.fallback is None):
                self._counts["solve_flagged"] += 1
            if u0.shape == (self._n_u,) and np.all(np.isfinite(u0)):
                self._u_c = np.clip(u0, self._lo, self._hi)
            else:
                self._counts["solve_exceptions"] += 1
        return np.clip(self._u_c + self._dither[k], self._lo, self._hi).tolist()

    def restart(self) -> None:
        # the plant sat at the safe input: the old plan and reference row are stale
        self._left = 0
        self._u_c = self._safe.copy()
        self._ctrl.reset()

    def record(self) -> dict[str, Any]:
        grid = self._grid
        return {
            "controller": CONTROLLER,
            "first_model": dict(self._prov),
            "reference_levels_per_state": {
                t: [float(v) for v in grid[:, j]]
                for j, t in enumerate(self._tracked)
            },
            "reference_rows": self._seg + 1,
            "counts": dict(self._counts),
            "first_exception": self._first_exception,
        }
