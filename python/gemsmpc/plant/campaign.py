"""The excitation campaign: training data from the virtual HCCI engine.

Imitates a bench campaign (docs/virtual-engine.md, "Excitation experiment"): consecutive-cycle
records (x_k, u_k, x_{k+1}) under APRBS excitation with a bench-style safety filter.

APRBS
    Each input j holds a level drawn uniformly from its box [INPUT_LOW_j, INPUT_HIGH_j] for a
    hold length drawn uniformly from the integers 5..30 (inclusive); the three inputs switch
    independently.

Safety filter (the rule chosen here)
    A cycle *triggers* the filter when its outcome x_{k+1} is a misfire (IMEP < 0.5 bar, the
    engine's flag) or has DPmax > ``dpmax_limit`` (8 bar/°CA). Then the next ``safety_cycles``
    (5) records apply exactly u_safe = SAFE_INPUT = (195, 0.735, 0.1) and carry
    ``safety=True``. A trigger during a safety period restarts the count, so the filter stays
    on until the engine has run ``safety_cycles`` cycles at u_safe without a new trigger.
    When the filter releases, the APRBS restarts: every input draws a fresh level and a fresh
    hold length (the interrupted segments are discarded). The triggering record itself keeps
    ``safety=False`` (its input was the APRBS input). One *intervention* is one such period.
    Five cycles: at u_safe the engine is back near its steady state two to three cycles after
    a misfire or a DPmax excursion, so five leaves margin without wasting bench time.

Randomness
    One ``numpy.random.default_rng(seed)`` draws, in this order and all upfront: the plant
    noise w (n, 2) ~ N(0, I_2), then the APRBS levels (m, 3), then the hold lengths (m, 3).
    The noise of cycle k is therefore independent of the filter's activity.

Split
    Time-ordered, no shuffling: the first floor(0.8 n) records are the training set, the rest
    the test set (40,000 / 10,000 for n = 50,000).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
Bool = npt.NDArray[np.bool_]
I64 = npt.NDArray[np.int64]

#: Inclusive bounds of the APRBS hold length [cycles].
HOLD_MIN = 5
HOLD_MAX = 30
#: Default safety-filter settings (see module docstring).
SAFETY_CYCLES = 5
DPMAX_LIMIT = 8.0
#: Share of the (time-ordered) records used for training.
TRAIN_FRACTION = 0.8
#: The paper's operating points (CA50 [°CA], IMEP [bar]) and the half-widths of the box
#: counted around them.
OPERATING_POINTS: tuple[tuple[float, float], ...] = ((7.0, 3.0), (2.0, 2.2))
OPERATING_POINT_TOL: tuple[float, float] = (0.5, 0.1)
#: Smallest campaign for which both splits are non-empty.
MIN_CYCLES = 5


def split_sizes(n_cycles: int) -> tuple[int, int]:
    """(n_train, n_test) of the time-ordered 80/20 split: n_train = floor(0.8 n)."""
    n_train = (4 * n_cycles) // 5
    return n_train, n_cycles - n_train


@dataclass(frozen=True, eq=False)
class Records:
    """The record arrays of an excitation campaign (n records, time-ordered), as run
    (:class:`Campaign`) or as loaded (:class:`gemsmpc.plant.dataset.Dataset`).

    ``x``, ``u``, ``x_next`` (n, 3) float64 in physical units (x = (CA50 °CA, IMEP bar,
    DPmax bar/°CA), u = (NVO °CA, fuel ms, ethanol ms), u the input actually applied);
    ``misfire``, ``safety``, ``is_train`` (n,) bool; ``cycle`` (n,) int64. ``misfire[k]`` flags
    x_{k+1}; ``safety[k]`` says the filter set u_k.
    """

    x: F64
    u: F64
    x_next: F64
    misfire: Bool
    safety: Bool
    is_train: Bool
    cycle: I64

    def __len__(self) -> int:
        return int(self.x.shape[0])


@dataclass(frozen=True)
class Campaign(Records):
    """The records of one excitation campaign (see :class:`Records`) with how they were made."""

    seed: int
    engine_version: str
    settings: dict[str, Any] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    wall_time_s: float = 0.0

    @property
    def n_cycles(self) -> int:
        return int(self.cycle.shape[0])

    def __len__(self) -> int:
        return self.n_cycles


def operating_point_counts(x: F64, is_train: Bool) -> list[dict[str, Any]]:
    """Records whose state x_k lies within ±0.5 °CA and ±0.1 bar of each paper operating point.

    ``x`` (n, 3), ``is_train`` (n,). Returns one dict per point with the point, the
    tolerances and the counts (all, train, test).
    """
    out = []
    for ca50, imep in OPERATING_POINTS:
        near = (np.abs(x[:, 0] - ca50) <= OPERATING_POINT_TOL[0]) & (
            np.abs(x[:, 1] - imep) <= OPERATING_POINT_TOL[1]
        )
        out.append(
            {
                "ca50": ca50,
                "imep": imep,
                "tol_ca50": OPERATING_POINT_TOL[0],
                "tol_imep": OPERATING_POINT_TOL[1],
                "count": int(near.sum()),
                "train": int((near & is_train).sum()),
                "test": int((near & ~is_train).sum()),
            }
        )
    return out


#: Peak memory per record of a campaign, its dataset file and figures [bytes]: measured
#: ~570 (`gemsmpc data`, 20k vs 220k cycles), with margin.
BYTES_PER_CYCLE = 640


def check_campaign_memory(n_cycles: int, safety_cycles: int = SAFETY_CYCLES) -> None:
    """`ResourceLimitError` (one line) if a campaign of `n_cycles` cannot fit in memory."""
    from gemsmpc.limits import check_memory

    check_memory(
        float(n_cycles) * BYTES_PER_CYCLE,
        f"a campaign of {n_cycles} cycles (--cycles)",
        "choose fewer cycles",
    )


def _default_engine() -> Any:
    from gemsmpc.plant.engine import VirtualEngine

    return VirtualEngine()


def run_campaign(
    n_cycles: int = 50_000,
    seed: int = 0,
    progress: bool = True,
    *,
    safety_cycles: int = SAFETY_CYCLES,
    dpmax_limit: float = DPMAX_LIMIT,
    engine: Any = None,
) -> Campaign:
    """Run the excitation campaign on the virtual engine.

    ``n_cycles`` records (≥ 5), reproducible from ``seed`` (≥ 0). ``engine`` defaults to
    ``gemsmpc.plant.engine.VirtualEngine()``. ``progress`` shows a progress bar on stderr
    (`gemsmpc.progress`).

    Raises ValueError for bad arguments, ResourceLimitError (`gemsmpc.limits`) if the
    campaign cannot fit in memory, and RuntimeError if the engine returns non-finite
    values.
    """
    n_cycles = _check_int("n_cycles", n_cycles, MIN_CYCLES)
    seed = _check_int("seed", seed, 0)
    safety_cycles = _check_int("safety_cycles", safety_cycles, 1)
    check_campaign_memory(n_cycles, safety_cycles)
    dpmax_limit = float(dpmax_limit)
    if not np.isfinite(dpmax_limit) or dpmax_limit <= 0.0:
        raise ValueError(f"dpmax_limit must be a positive finite number, got {dpmax_limit}")
    eng = _default_engine() if engine is None else engine

    lo = np.asarray(eng.INPUT_LOW, dtype=np.float64)
    hi = np.asarray(eng.INPUT_HIGH, dtype=np.float64)
    u_safe = np.asarray(eng.SAFE_INPUT, dtype=np.float64)

    t0 = time.perf_counter()
    n = n_cycles
    rng = np.random.default_rng(seed)
    w = rng.standard_normal((n, 2))
    # Upper bound on the segments any input can need: full segments last >= HOLD_MIN cycles,
    # and each intervention (>= safety_cycles records, then >= 1 APRBS record) truncates one.
    m = n // HOLD_MIN + n // (safety_cycles + 1) + 3
    levels = rng.uniform(lo, hi, size=(m, 3))
    holds = rng.integers(HOLD_MIN, HOLD_MAX + 1, size=(m, 3))

    xs = np.empty((n + 1, 3), dtype=np.float64)
    us = np.empty((n, 3), dtype=np.float64)
    misfire = np.zeros(n, dtype=np.bool_)
    safety = np.zeros(n, dtype=np.bool_)
    xs[0] = np.asarray(eng.steady_state(u_safe), dtype=np.float64)

    # Plain Python scalars in the loop: numpy call overhead per cycle would dominate.
    lv = levels.tolist()
    hd = holds.tolist()
    seg = [-1, -1, -1]
    left = [0, 0, 0]
    cur = [0.0, 0.0, 0.0]
    safe_row = u_safe.tolist()
    safe_left = 0
    interventions = misfire_triggers = dpmax_triggers = 0
    step = _fast_step(eng)

    from gemsmpc.progress import progress_bar

    chunk = 1000
    with progress_bar(
        total=n, enabled=progress, unit="cycle", desc="campaign", mininterval=0.25
    ) as bar:
        for k in range(n):
            if safe_left > 0:
                us[k] = safe_row
                safety[k] = True
                safe_left -= 1
                if safe_left == 0:
                    left = [0, 0, 0]  # APRBS restarts with fresh segments
            else:
                for j in range(3):
                    if left[j] == 0:
                        s = seg[j] + 1
                        seg[j] = s
                        cur[j] = lv[s][j]
                        left[j] = hd[s][j]
                    left[j] -= 1
                us[k] = cur
            if step is None:
                x_next, mis = eng.step(xs[k], us[k], w[k])
                xs[k + 1] = x_next
            else:
                x_next, mis = step(xs[k : k + 1], us[k : k + 1], w[k : k + 1])
                xs[k + 1] = x_next[0]
            is_mis = bool(mis)
            too_hard = float(xs[k + 1, 2]) > dpmax_limit
            if is_mis or too_hard:
                misfire[k] = is_mis
                if safe_left == 0:
                    interventions += 1
                misfire_triggers += is_mis
                dpmax_triggers += too_hard
                safe_left = safety_cycles
            if (k + 1) % chunk == 0:
                bar.update(chunk)
        bar.update(n % chunk)
    wall = time.perf_counter() - t0

    if not np.all(np.isfinite(xs)):
        bad = int(np.argmin(np.all(np.isfinite(xs), axis=1)))
        raise RuntimeError(f"engine returned a non-finite state at cycle {bad}")

    n_train, n_test = split_sizes(n)
    is_train = np.zeros(n, dtype=np.bool_)
    is_train[:n_train] = True
    counts = {
        "misfires": int(misfire.sum()),
        "safety_interventions": interventions,
        "safety_records": int(safety.sum()),
        "misfire_triggers": int(misfire_triggers),
        "dpmax_triggers": int(dpmax_triggers),
    }
    settings = {
        "aprbs_hold_min": HOLD_MIN,
        "aprbs_hold_max": HOLD_MAX,
        "safety_cycles": safety_cycles,
        "dpmax_limit": dpmax_limit,
        "safe_input": u_safe.tolist(),
        "input_low": lo.tolist(),
        "input_high": hi.tolist(),
        "state_low": [float(v) for v in eng.STATE_LOW],
        "state_high": [float(v) for v in eng.STATE_HIGH],
        "state_names": list(eng.STATE_NAMES),
        "input_names": list(eng.INPUT_NAMES),
    }
    return Campaign(
        cycle=np.arange(n, dtype=np.int64),
        x=xs[:-1].copy(),
        u=us,
        x_next=xs[1:].copy(),
        misfire=misfire,
        safety=safety,
        is_train=is_train,
        seed=seed,
        engine_version=str(eng.VERSION),
        settings=settings,
        counts=counts,
        wall_time_s=wall,
    )


def _fast_step(eng: Any) -> Any:
    """The Rust batch step `_core.engine_step` for the stock engine, else None.

    `VirtualEngine.step` validates and broadcasts its arguments (~90 µs a call); the campaign
    passes (1, 3)/(1, 2) C-contiguous float64 rows that are valid by construction, so it
    calls the binding directly (~4 µs). Any other engine object (a subclass included) goes
    through its own `step`. The tests check that both paths give identical records.
    """
    try:
        from gemsmpc import _core
        from gemsmpc.plant.engine import VirtualEngine
    except ImportError:
        return None
    if type(eng) is VirtualEngine and hasattr(_core, "engine_step"):
        return _core.engine_step
    return None


def _check_int(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)
