"""The excitation campaign: APRBS, safety filter, reproducibility, truthfulness of records."""

from __future__ import annotations

import numpy as np
import pytest
from gemsmpc.plant.campaign import (
    operating_point_counts,
    run_campaign,
    split_sizes,
)
from gemsmpc.plant.engine import VirtualEngine
from gemsmpc.system import load_system

N = 3000
# The engine's campaign design, from its system file ([campaign]).
_DESIGN = load_system(None).campaign
HOLD_MIN, HOLD_MAX, SAFETY_CYCLES = _DESIGN.hold_min, _DESIGN.hold_max, _DESIGN.safety_cycles
(_DPMAX_TRIGGER,) = _DESIGN.triggers
DPMAX_LIMIT = _DPMAX_TRIGGER.above


def test_engine_design_is_the_bench_rule():
    # the numbers of docs/virtual-engine.md, "Excitation experiment"
    assert (HOLD_MIN, HOLD_MAX, SAFETY_CYCLES) == (5, 30, 5)
    assert (_DPMAX_TRIGGER.state, _DPMAX_TRIGGER.below, DPMAX_LIMIT) == ("dpmax", None, 8.0)


@pytest.fixture(scope="module")
def engine() -> VirtualEngine:
    return VirtualEngine()


@pytest.fixture(scope="module")
def camp(engine):
    return run_campaign(N, seed=7, progress=False, engine=engine)


def _runs(mask):
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(m))
    return list(zip(edges[0::2], edges[1::2], strict=True))


def test_shapes_and_dtypes(camp):
    assert len(camp) == N
    assert camp.cycle.dtype == np.int64 and np.array_equal(camp.cycle, np.arange(N))
    for a in (camp.x, camp.u, camp.x_next):
        assert a.shape == (N, 3) and a.dtype == np.float64
        assert np.all(np.isfinite(a))
    for a in (camp.misfire, camp.safety, camp.is_train):
        assert a.shape == (N,) and a.dtype == np.bool_


def test_same_seed_same_data_other_seed_differs(camp, engine):
    again = run_campaign(N, seed=7, progress=False, engine=engine)
    for name in ("x", "u", "x_next", "misfire", "safety", "is_train"):
        assert np.array_equal(getattr(camp, name), getattr(again, name)), name
    assert camp.counts == again.counts
    other = run_campaign(N, seed=8, progress=False, engine=engine)
    assert not np.array_equal(camp.u, other.u)
    assert not np.array_equal(camp.x_next, other.x_next)


def test_default_engine_is_the_virtual_engine(engine):
    a = run_campaign(200, seed=3, progress=False)
    b = run_campaign(200, seed=3, progress=False, engine=engine)
    assert np.array_equal(a.x_next, b.x_next)
    assert a.engine_version == str(VirtualEngine.VERSION)


def test_fast_path_equals_public_step(camp):
    # A subclass goes through VirtualEngine.step instead of the direct binding call.
    class Wrapped(VirtualEngine):
        pass

    slow = run_campaign(N, seed=7, progress=False, engine=Wrapped())
    for name in ("x", "u", "x_next", "misfire", "safety"):
        assert np.array_equal(getattr(camp, name), getattr(slow, name)), name


def test_records_are_consecutive_and_start_at_steady_state(camp, engine):
    assert np.array_equal(camp.x[1:], camp.x_next[:-1])
    assert np.allclose(camp.x[0], engine.steady_state(np.array(engine.SAFE_INPUT)), atol=1e-9)


def test_records_are_the_plant_with_the_seeded_noise(camp, engine):
    # The noise is the first draw of default_rng(seed); replaying the recorded inputs
    # through the (vectorised) plant must reproduce every transition and misfire flag.
    w = np.random.default_rng(7).standard_normal((N, 2))
    x_next, mis = engine.step(camp.x, camp.u, w)
    assert np.allclose(x_next, camp.x_next, rtol=0, atol=1e-12)
    assert np.array_equal(np.asarray(mis, dtype=bool), camp.misfire)


def test_aprbs_levels_within_box_and_safety_inputs_are_u_safe(camp, engine):
    lo, hi = np.array(engine.INPUT_LOW), np.array(engine.INPUT_HIGH)
    free = ~camp.safety
    assert free.sum() > N // 2
    assert np.all(camp.u[free] >= lo) and np.all(camp.u[free] <= hi)
    assert np.all(camp.u[camp.safety] == np.array(engine.SAFE_INPUT))
    # levels spread over the box, not stuck at a corner
    for j in range(3):
        span = hi[j] - lo[j]
        assert camp.u[free, j].min() < lo[j] + 0.1 * span
        assert camp.u[free, j].max() > hi[j] - 0.1 * span


def test_aprbs_hold_lengths(camp):
    # Within an APRBS stretch (between safety periods) every segment except the last lasts
    # 5..30 cycles; the last may be cut short by the filter or the end of the data.
    n_full = 0
    for a, b in _runs(~camp.safety):
        for j in range(3):
            u = camp.u[a:b, j]
            change = np.flatnonzero(np.diff(u) != 0) + 1
            bounds = np.concatenate([[0], change, [b - a]])
            lengths = np.diff(bounds)
            assert np.all(lengths[:-1] >= HOLD_MIN), (a, j, lengths)
            assert np.all(lengths <= HOLD_MAX), (a, j, lengths)
            n_full += lengths.size - 1
    assert n_full > 100
    # The APRBS restarts after each safety period: all three inputs leave u_safe together.
    for _a, b in _runs(camp.safety):
        if b < N:
            assert np.all(camp.u[b] != camp.u[b - 1])


def test_safety_filter_rule(camp):
    trig = camp.misfire | (camp.x_next[:, 2] > DPMAX_LIMIT)
    assert camp.misfire.sum() > 0, "campaign too short to see a misfire"
    # after every trigger the next SAFETY_CYCLES records are at u_safe ...
    for k in np.flatnonzero(trig):
        stop = min(N, k + 1 + SAFETY_CYCLES)
        assert np.all(camp.safety[k + 1 : stop]), k
    # ... and every safety period is caused by a trigger and ends SAFETY_CYCLES records after
    # its last trigger.
    runs = _runs(camp.safety)
    for a, b in runs:
        assert trig[a - 1], a
        last = a - 1 + int(np.flatnonzero(trig[a - 1 : b])[-1])
        assert b == min(N, last + 1 + SAFETY_CYCLES), (a, b, last)
    assert camp.counts["safety_interventions"] == len(runs)
    assert camp.counts["safety_records"] == int(camp.safety.sum())
    assert camp.counts["misfires"] == int(camp.misfire.sum())
    assert camp.counts["misfire_triggers"] == int(camp.misfire.sum())
    assert camp.counts["dpmax_triggers"] == int((camp.x_next[:, 2] > DPMAX_LIMIT).sum())


def test_safety_settings_are_honoured(engine):
    c = run_campaign(1500, seed=2, progress=False, engine=engine, safety_cycles=3, dpmax_limit=12)
    assert c.settings["safety_cycles"] == 3 and c.settings["dpmax_limit"] == 12.0
    trig = c.misfire | (c.x_next[:, 2] > 12)
    for a, b in _runs(c.safety):
        last = a - 1 + int(np.flatnonzero(trig[a - 1 : b])[-1])
        assert b == min(len(c), last + 4)


def test_split(camp):
    assert split_sizes(50_000) == (40_000, 10_000)
    assert split_sizes(2000) == (1600, 400)
    assert split_sizes(7) == (5, 2)
    n_train, n_test = split_sizes(N)
    assert camp.is_train.sum() == n_train and (~camp.is_train).sum() == n_test
    assert np.all(camp.is_train[:n_train]) and not np.any(camp.is_train[n_train:])


def test_operating_point_counts(camp):
    ops = operating_point_counts(camp.x, camp.is_train)
    assert [(o["ca50"], o["imep"]) for o in ops] == [(7.0, 3.0), (2.0, 2.2)]
    near = (np.abs(camp.x[:, 0] - 7) <= 0.5) & (np.abs(camp.x[:, 1] - 3) <= 0.1)
    assert ops[0]["count"] == near.sum() > 0
    assert ops[0]["train"] + ops[0]["test"] == ops[0]["count"]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_cycles": 0}, "n_cycles"),
        ({"n_cycles": 4}, "n_cycles"),
        ({"n_cycles": 10.5}, "n_cycles"),
        ({"seed": -1}, "seed"),
        ({"safety_cycles": 0}, "safety_cycles"),
        ({"dpmax_limit": float("nan")}, "dpmax_limit"),
    ],
)
def test_bad_arguments(kwargs, match, engine):
    args = {"n_cycles": 100, "seed": 0, "progress": False, "engine": engine} | kwargs
    with pytest.raises(ValueError, match=match):
        run_campaign(**args)
