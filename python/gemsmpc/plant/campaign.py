"""The excitation campaign: training data from any system's plant.

Imitates a bench campaign (docs/data.md; for the virtual engine docs/virtual-engine.md,
"Excitation experiment"): consecutive-cycle records (x_k, u_k, x_{k+1}) under APRBS excitation
with a bench-style safety filter. The design (hold lengths, safety cycles, triggers, the
operating points of the coverage counts) is the system's `[campaign]` table
(`gemsmpc.system.CampaignSpec`; defaults: holds 5..30, 5 safety cycles, no triggers).

Design
    How the inputs of the records the filter does not set are chosen is the data-collection
    design (`gemsmpc.plant.designs`, `run_campaign(design=...)`, `gemsmpc data --design`);
    the default, APRBS below, is the campaign as it was before designs existed. The filter,
    the noise, the records and the split are the same for every design.

APRBS
    Each input j holds a level drawn uniformly from its box [u_low_j, u_high_j] for a hold
    length drawn uniformly from the integers hold_min..hold_max (inclusive); the inputs
    switch independently.

Safety filter (the rule chosen here)
    A cycle *triggers* the filter when its outcome x_{k+1} has the failure flag
    (`gemsmpc.plant.interface.plant_failed`: the plant's own `failed`, else the system's
    `[failure]` rule; the engine's misfire, IMEP < 0.5 bar) or meets one of the system's
    triggers (the engine: DPmax > 8 bar/°CA). Then the next ``safety_cycles`` records apply
    exactly the system's safe input and carry ``safety=True``. A trigger during a safety
    period restarts the count, so the filter stays on until the plant has run
    ``safety_cycles`` cycles at the safe input without a new trigger. When the filter
    releases, the APRBS restarts: every input draws a fresh level and a fresh hold length
    (the interrupted segments are discarded). The triggering record itself keeps
    ``safety=False`` (its input was the APRBS input). One *intervention* is one such period.
    (The engine's five cycles: at the safe input it is back near its steady state two to
    three cycles after a misfire or a DPmax excursion, so five leave margin.)

Randomness
    One ``numpy.random.default_rng(seed)`` draws, in this order and all upfront: the plant
    noise w (n, noise_dim) ~ N(0, I), then the APRBS levels (m, n_u), then the hold lengths
    (m, n_u) (another design makes its own draws after the noise). The noise of cycle k is
    therefore independent of the filter's activity.

Split
    Time-ordered, no shuffling: the first floor(0.8 n) records are the training set, the rest
    the test set (40,000 / 10,000 for n = 50,000).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from gemsmpc.system import System, TriggerSpec

F64 = npt.NDArray[np.float64]
Bool = npt.NDArray[np.bool_]
I64 = npt.NDArray[np.int64]

#: Default inclusive bounds of the APRBS hold length [cycles] (a system without a
#: `[campaign]` table; `gemsmpc.system.CampaignSpec`).
HOLD_MIN = 5
HOLD_MAX = 30
#: Default number of records at the safe input after a trigger.
SAFETY_CYCLES = 5
#: Share of the (time-ordered) records used for training.
TRAIN_FRACTION = 0.8
#: Smallest campaign for which both splits are non-empty.
MIN_CYCLES = 5
#: Name of the failure column and count of a system without a `[failure]` rule.
FAILED_NAME = "failed"
FAILED_COUNT = "failures"


def split_sizes(n_cycles: int) -> tuple[int, int]:
    """(n_train, n_test) of the time-ordered 80/20 split: n_train = floor(0.8 n)."""
    n_train = (4 * n_cycles) // 5
    return n_train, n_cycles - n_train


def failure_name(system: System) -> str:
    """The failure flag's data column: the system's `[failure]` name, else "failed"."""
    return system.failure.name if system.failure is not None else FAILED_NAME


def failure_count_key(system: System) -> str:
    """The campaign count of failures: the failure's `count_metric`, else "failures"."""
    return system.failure.count_metric if system.failure is not None else FAILED_COUNT


@dataclass(frozen=True, eq=False)
class Records:
    """The record arrays of an excitation campaign (n records, time-ordered), as run
    (:class:`Campaign`) or as loaded (:class:`gemsmpc.plant.dataset.Dataset`).

    ``x``, ``x_next`` (n, n_x) and ``u`` (n, n_u) float64 in the system's physical units
    (u the input actually applied); ``failed``, ``safety``, ``is_train`` (n,) bool;
    ``cycle`` (n,) int64. ``failed[k]`` is the failure flag of x_{k+1} (the engine's
    misfire; `misfire` is its old name); ``safety[k]`` says the filter set u_k.
    """

    x: F64
    u: F64
    x_next: F64
    failed: Bool
    safety: Bool
    is_train: Bool
    cycle: I64

    @property
    def misfire(self) -> Bool:
        """The failure flag `failed` under its old name (the engine's misfire)."""
        return self.failed

    def __len__(self) -> int:
        return int(self.x.shape[0])


@dataclass(frozen=True)
class Campaign(Records):
    """The records of one excitation campaign (see :class:`Records`) with how they were made:
    the seed, the plant's version (`engine_version`, the system's version; the key keeps its
    old name), the settings and counts (as in metadata.json), the wall time and the system;
    `design` the data-collection design's record (name, rule, options and what the design
    adds, `gemsmpc.plant.designs`; empty: not recorded) and `budget_cycles_total` the plant
    cycles these records cost, the design's earlier ones (a first model's data) included
    (None: unknown)."""

    seed: int
    engine_version: str
    settings: dict[str, Any] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    wall_time_s: float = 0.0
    system: Any = None
    design: dict[str, Any] = field(default_factory=dict)
    budget_cycles_total: int | None = None

    @property
    def n_cycles(self) -> int:
        return int(self.cycle.shape[0])

    def __len__(self) -> int:
        return self.n_cycles


def operating_point_counts(x: F64, is_train: Bool, system: Any = None) -> list[dict[str, Any]]:
    """Records whose state x_k lies within the tolerances of each of the system's operating
    points (`[campaign]` operating_points; the engine: ±0.5 °CA and ±0.1 bar of (7 °CA,
    3 bar) and (2 °CA, 2.2 bar)).

    ``x`` (n, n_x), ``is_train`` (n,). Returns one dict per point: the value of each
    operating state under its name, the tolerance under "tol_" + name, and the counts
    (count, train, test). An empty list for a system without operating points.
    """
    from gemsmpc.plant.coverage import ReferencePoint, near_mask
    from gemsmpc.system import load_system

    sys_ = load_system(system)
    cp = sys_.campaign
    x = np.asarray(x)
    is_train = np.asarray(is_train, dtype=np.bool_)
    _check_shape("x", x, (x.shape[0], sys_.dims.n_x), "(n, n_x)", sys_)
    out = []
    for point in cp.operating_points:
        # the coverage report's rule (one home): x_k within every tolerance, inclusive
        near = near_mask(sys_, x, ReferencePoint(states=cp.operating_states, values=point,
                                                 half_width=cp.operating_tolerance,
                                                 sources=("operating_point",)))
        row: dict[str, Any] = {n: v for n, v in zip(cp.operating_states, point, strict=True)}
        row.update({f"tol_{n}": t for n, t in zip(cp.operating_states, cp.operating_tolerance,
                                                    strict=True)})
        row.update({"count": int(near.sum()), "train": int((near & is_train).sum()),
                    "test": int((near & ~is_train).sum())})
        out.append(row)
    return out


#: Peak memory per record of a campaign, its dataset file and figures [bytes]: measured
#: ~570 (`gemsmpc data` on the engine, 20k vs 220k cycles), with margin.
BYTES_PER_CYCLE = 640


def check_campaign_memory(n_cycles: int, safety_cycles: int = SAFETY_CYCLES) -> None:
    """`ResourceLimitError` (one line) if a campaign of `n_cycles` cannot fit in memory."""
    from gemsmpc.limits import check_memory

    check_memory(
        float(n_cycles) * BYTES_PER_CYCLE,
        f"a campaign of {n_cycles} cycles (--cycles)",
        "choose fewer cycles",
    )


def _check_shape(name: str, a: np.ndarray, shape: tuple[int, ...], form: str, system: Any
                 ) -> None:
    if a.shape != shape:
        raise ValueError(f"{name}: expected shape {shape} = {form} of system "
                         f"{system.name!r}, got {a.shape}")


def _triggers(system: System, triggers: Any, limits: dict[str, Any]) -> tuple[TriggerSpec, ...]:
    """The safety triggers: `triggers` (TriggerSpecs) or the system's, with the thresholds
    of `<state>_limit=value` keyword arguments (a one-sided trigger on that state)."""
    from gemsmpc.system import CampaignSpec, System, TriggerSpec

    if triggers is None:
        out = list(system.campaign.triggers)
    else:
        if not isinstance(triggers, list | tuple) or not all(
            isinstance(t, TriggerSpec) for t in triggers
        ):
            raise ValueError(f"triggers must be a list of TriggerSpec, got {triggers!r}")
        out = list(triggers)
    for key, value in limits.items():
        state = key[: -len("_limit")] if key.endswith("_limit") else ""
        pos = [i for i, t in enumerate(out) if t.state == state]
        if not pos:
            have = ", ".join(f"{t.state}_limit" for t in out) or "none"
            raise TypeError(f"run_campaign() got an unexpected keyword argument {key!r} "
                            f"(the trigger limits of system {system.name!r}: {have})")
        t = out[pos[0]]
        if (t.below is None) == (t.above is None):
            raise ValueError(f"{key}: the trigger on {state!r} has two bounds; pass triggers=")
        if isinstance(value, bool) or not isinstance(value, int | float | np.integer |
                                                     np.floating):
            raise ValueError(f"{key} must be a number, got {value!r}")
        v = float(value)
        if not np.isfinite(v):
            raise ValueError(f"{key} must be a finite number, got {v}")
        out[pos[0]] = TriggerSpec(state=state, below=v if t.below is not None else None,
                                  above=v if t.above is not None else None)
    # validated as the system validates its own (known states, one per state, below < above)
    spec = CampaignSpec(triggers=tuple(out))
    d = system.to_dict()
    d["campaign"] = {"triggers": [{k: v for k, v in
                                   (("state", t.state), ("below", t.below), ("above", t.above))
                                   if v is not None} for t in spec.triggers]}
    try:
        return System.from_dict(d).campaign.triggers
    except ValueError as exc:
        raise ValueError(f"triggers: {str(exc).split(': ', 1)[-1]}") from None


def _legacy_limit_check(limits: dict[str, Any]) -> None:
    # a limit must be positive: a non-positive one would trigger at (almost) every cycle
    for key, value in limits.items():
        if isinstance(value, int | float | np.integer | np.floating) and not isinstance(
            value, bool
        ):
            v = float(value)
            if not np.isfinite(v) or v <= 0.0:
                raise ValueError(f"{key} must be a positive finite number, got {v}")


def run_campaign(
    n_cycles: int = 50_000,
    seed: int = 0,
    progress: bool = True,
    *,
    system: Any = None,
    plant: Any = None,
    safety_cycles: int | None = None,
    triggers: Any = None,
    engine: Any = None,
    design: str = "aprbs",
    design_options: dict[str, Any] | None = None,
    models: Any = None,
    **limits: Any,
) -> Campaign:
    """Run the excitation campaign (module doc) on a system's plant.

    ``n_cycles`` records (≥ 5), reproducible from ``seed`` (≥ 0). ``system``: a
    `gemsmpc.System`, a shipped name or a system file (None: the virtual engine);
    ``plant`` defaults to ``system.make_plant()``. ``safety_cycles`` and ``triggers``
    (TriggerSpecs) default to the system's `[campaign]` table; ``<state>_limit=value``
    replaces the threshold of the system's one-sided trigger on that state (the engine's
    ``dpmax_limit``, positive). ``engine`` (old form): a `VirtualEngine`-like object whose
    ``step(x, u, w)`` returns (x_next, misfire), for the virtual-engine system. ``progress``
    shows a progress bar on stderr (`gemsmpc.progress`). ``design`` names the
    data-collection design (`gemsmpc.plant.designs`; default "aprbs", the module doc's),
    ``design_options`` its options, ``models`` the first model of a design that needs one
    (a `Models` or a models directory; closed-loop).

    Raises ValueError for bad arguments (a wrong shape names the system's dimension),
    ResourceLimitError (`gemsmpc.limits`) if the campaign cannot fit in memory, and
    RuntimeError if the plant returns non-finite values.
    """
    from gemsmpc.plant.designs import DesignContext, check_request
    from gemsmpc.plant.interface import plant_failed
    from gemsmpc.system import load_system

    the_design, options = check_request(design, design_options, models is not None)

    n_cycles = _check_int("n_cycles", n_cycles, MIN_CYCLES)
    seed = _check_int("seed", seed, 0)
    sys_ = load_system(system)
    cp = sys_.campaign
    safety_cycles = _check_int(
        "safety_cycles", cp.safety_cycles if safety_cycles is None else safety_cycles, 1
    )
    _legacy_limit_check(limits)
    trig = _triggers(sys_, triggers, limits)
    check_campaign_memory(n_cycles, safety_cycles)
    if engine is not None and plant is not None:
        raise ValueError("give plant or engine (its old name), not both")
    d = sys_.dims
    n_x, n_u = d.n_x, d.n_u

    lo = np.asarray(sys_.u_low, dtype=np.float64)
    hi = np.asarray(sys_.u_high, dtype=np.float64)
    u_safe = np.array(sys_.safe_input, dtype=np.float64)
    step, start, version, the_plant = _stepper(sys_, plant, engine, plant_failed)

    t0 = time.perf_counter()
    n = n_cycles
    rng = np.random.default_rng(seed)
    w = rng.standard_normal((n, d.noise_dim))
    # the design draws from the same stream after the noise (aprbs: levels, then holds)
    excitation = the_design.make(DesignContext(
        system=sys_, plant=the_plant, n_cycles=n, safety_cycles=safety_cycles, rng=rng,
        options=options, models=models))

    xs = np.empty((n + 1, n_x), dtype=np.float64)
    us = np.empty((n, n_u), dtype=np.float64)
    failed = np.zeros(n, dtype=np.bool_)
    safety = np.zeros(n, dtype=np.bool_)
    x0 = np.asarray(start(u_safe.copy()), dtype=np.float64)
    _check_shape("the start state", x0, (n_x,), "(n_x,)", sys_)
    xs[0] = x0

    # Plain Python scalars in the loop: numpy call overhead per cycle would dominate.
    next_input = excitation.input
    safe_row = u_safe.tolist()
    safe_left = 0
    interventions = failure_triggers = 0
    rules = [(sys_.state_index(t.state), t.below, t.above) for t in trig]
    trigger_counts = [0] * len(rules)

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
                    excitation.restart()  # the design starts afresh (aprbs: new segments)
            else:
                us[k] = next_input(k, xs[k])
            is_fail = step(xs, us, w, k)
            hit = False
            for i, (j, below, above) in enumerate(rules):
                v = float(xs[k + 1, j])
                if (below is not None and v < below) or (above is not None and v > above):
                    trigger_counts[i] += 1
                    hit = True
            if is_fail or hit:
                failed[k] = is_fail
                if safe_left == 0:
                    interventions += 1
                failure_triggers += is_fail
                safe_left = safety_cycles
            if (k + 1) % chunk == 0:
                bar.update(chunk)
        bar.update(n % chunk)
    wall = time.perf_counter() - t0

    if not np.all(np.isfinite(xs)):
        bad = int(np.argmin(np.all(np.isfinite(xs), axis=1)))
        raise RuntimeError(f"the plant of system {sys_.name!r} returned a non-finite state "
                           f"at cycle {bad}")

    n_train, n_test = split_sizes(n)
    is_train = np.zeros(n, dtype=np.bool_)
    is_train[:n_train] = True
    counts = {
        failure_count_key(sys_): int(failed.sum()),
        "safety_interventions": interventions,
        "safety_records": int(safety.sum()),
        f"{failure_name(sys_)}_triggers": int(failure_triggers),
    }
    counts.update({f"{t.state}_triggers": int(c) for t, c in zip(trig, trigger_counts,
                                                                   strict=True)})
    settings: dict[str, Any] = {
        "aprbs_hold_min": cp.hold_min,
        "aprbs_hold_max": cp.hold_max,
        "safety_cycles": safety_cycles,
        "triggers": [{k: v for k, v in (("state", t.state), ("below", t.below),
                                        ("above", t.above)) if v is not None} for t in trig],
    }
    # a one-sided trigger's threshold also as "<state>_limit" (the engine's dpmax_limit)
    settings.update({f"{t.state}_limit": t.above if t.below is None else t.below
                     for t in trig if (t.below is None) != (t.above is None)})
    settings.update({
        "safe_input": u_safe.tolist(),
        "input_low": lo.tolist(),
        "input_high": hi.tolist(),
        "state_low": [float(v) for v in sys_.x_low],
        "state_high": [float(v) for v in sys_.x_high],
        "state_names": list(sys_.state_names),
        "input_names": list(sys_.input_names),
    })
    return Campaign(
        cycle=np.arange(n, dtype=np.int64),
        x=xs[:-1].copy(),
        u=us,
        x_next=xs[1:].copy(),
        failed=failed,
        safety=safety,
        is_train=is_train,
        seed=seed,
        engine_version=version,
        settings=settings,
        counts=counts,
        wall_time_s=wall,
        system=sys_,
        design={"name": the_design.name, "rule": the_design.rule, "options": options,
                **excitation.record()},
        budget_cycles_total=(None if excitation.prior_cycles is None
                             else n + int(excitation.prior_cycles)),
    )


def _stepper(system: System, plant: Any, engine: Any, plant_failed: Any
             ) -> tuple[Any, Any, str, Any]:
    """(step, start, version, plant): `step(xs, us, w, k)` writes xs[k + 1] from xs[k],
    us[k], w[k] and returns the failure flag; `start(u_safe)` is the first state; `version`
    the plant's; `plant` the object stepped (the engine of the old form)."""
    n_x = system.dims.n_x
    if engine is not None:
        # the old form: an engine object whose step returns (x_next, misfire)
        fast = _fast_step(engine)
        if fast is None:
            def step(xs: F64, us: F64, w: F64, k: int) -> bool:
                x_next, mis = engine.step(xs[k], us[k], w[k])
                xs[k + 1] = x_next
                return bool(mis)
        else:
            step = _fast_rows(fast)
        return (step, engine.steady_state, str(getattr(engine, "VERSION", system.version)),
                engine)

    p = system.make_plant() if plant is None else plant
    if not callable(getattr(p, "step", None)):
        raise ValueError(f"plant: {type(p).__name__} has no step(x, u, w) method")
    fast = _fast_step(getattr(p, "_engine", None)) if _is_stock_engine_plant(p) else None
    if fast is not None:
        step = _fast_rows(fast)
    else:
        def step(xs: F64, us: F64, w: F64, k: int) -> bool:
            x_next = np.asarray(p.step(xs[k].copy(), us[k].copy(), w[k].copy()),
                                dtype=np.float64)
            if x_next.shape != (n_x,):
                _check_shape("plant.step(x, u, w)", x_next, (n_x,), "(n_x,)", system)
            xs[k + 1] = x_next
            return plant_failed(system, p, xs[k + 1])

    steady = getattr(p, "steady_state", None)
    if callable(steady):
        start = steady
    else:
        centre = (np.asarray(system.x_low) + np.asarray(system.x_high)) / 2.0

        def start(u: F64) -> F64:  # no steady state known: the centre of the state box
            return centre

    return step, start, system.version, p


def _fast_rows(fast: Any) -> Any:
    def step(xs: F64, us: F64, w: F64, k: int) -> bool:
        x_next, mis = fast(xs[k : k + 1], us[k : k + 1], w[k : k + 1])
        xs[k + 1] = x_next[0]
        return bool(mis)

    return step


def _is_stock_engine_plant(p: Any) -> bool:
    try:
        from gemsmpc.plant.engine_plant import VirtualEnginePlant
    except ImportError:
        return False
    return type(p) is VirtualEnginePlant


def _fast_step(eng: Any) -> Any:
    """The Rust batch step `_core.engine_step` for the stock engine, else None.

    `VirtualEngine.step` validates and broadcasts its arguments (~90 µs a call); the campaign
    passes (1, 3)/(1, 2) C-contiguous float64 rows that are valid by construction, so it
    calls the binding directly (~4 µs). Any other engine object (a subclass included) goes
    through its own `step`. The tests check that both paths give identical records. (The one
    plant-specific shortcut of this module: a speed-up, not a different computation.)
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
