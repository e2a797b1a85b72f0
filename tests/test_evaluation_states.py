"""The evaluation's conditional states and fidelity grid come from the system
(`gemsmpc.models.evaluation.evaluation_states`): the engine keeps its fixed numbers, the CSTR
and the tank get the generic rule (docs/models.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from gemsmpc.models import engine_fidelity as ef
from gemsmpc.models.evaluation import (
    GRID_MIN_NEAR,
    NEAR_SHARE,
    evaluation_states,
)
from gemsmpc.models.evaluation_draws import truth_at
from gemsmpc.system import load_system

TANK = Path(__file__).parent / "plants" / "tank.toml"


def test_engine_keeps_its_fixed_states_and_grid():
    est = evaluation_states(load_system(None), np.zeros((0, 2)))
    assert est.engine
    assert est.points == ef.ALL_POINTS
    assert est.p_value_points == ef.PAPER_POINTS + ef.GRID_POINTS
    assert est.figure_points == ef.PAPER_POINTS
    assert est.grid == ef.grid_points()
    assert est.near_tolerance == (0.5, 0.1)


def _cstr_states(n: int = 3000, seed: int = 0) -> np.ndarray:
    """Residual states (n, 4) scattered around the three C_b operating points."""
    rng = np.random.default_rng(seed)
    cb = rng.choice([0.5, 0.6, 0.8], n) + 0.03 * rng.standard_normal(n)
    ca = 0.7 + 0.6 * (cb - 0.6) + 0.05 * rng.standard_normal(n)
    tr = 125 + 10 * rng.standard_normal(n)
    tk = tr - 4 + rng.standard_normal(n)
    return np.column_stack([ca, cb, tr, tk])


def test_cstr_states_from_operating_points_start_and_data_grid():
    s = load_system("cstr")
    xr = _cstr_states()
    est = evaluation_states(s, xr)
    assert not est.engine
    # one median per campaign operating point (C_b 0.5, 0.6, 0.8), then the explicit start
    assert len(est.p_value_points) == 4 and all(len(p) == 4 for p in est.points)
    for p, cb in zip(est.p_value_points[:3], (0.5, 0.6, 0.8), strict=True):
        assert p[1] == pytest.approx(cb, abs=0.01)
        band = np.abs(xr[:, 1] - cb) <= 0.05
        assert np.allclose(p, np.median(xr[band], axis=0))
    assert est.p_value_points[3] == s.reference.start
    assert est.figure_points == est.p_value_points
    span = (s.x_high - s.x_low)
    assert np.allclose(est.near_tolerance, NEAR_SHARE * span)
    # the grid: quantile nodes with enough data near them, no more than 3^4
    assert 0 < len(est.grid) <= 81
    q = np.quantile(xr, (0.1, 0.5, 0.9), axis=0)
    for node in est.grid:
        assert all(np.any(np.isclose(v, q[:, j])) for j, v in enumerate(node))
        near = np.all(np.abs(xr - node) <= np.asarray(est.near_tolerance), axis=1)
        assert near.sum() >= GRID_MIN_NEAR
    assert est.points == est.p_value_points + est.grid
    assert "operating point" in est.rule


def test_tank_states_without_operating_points():
    s = load_system(TANK)
    xr = np.random.default_rng(1).uniform(0.5, 2.0, (500, 1))
    est = evaluation_states(s, xr)
    assert est.p_value_points == ((float(np.median(xr)),),)  # start "safe": no explicit state
    assert len(est.grid) == 3 and all(len(g) == 1 for g in est.grid)


def test_truth_at_one_state_equals_the_broadcast_state():
    rng = np.random.default_rng(2)
    for name, xc in ((None, [7.0, 3.0]), ("cstr", [0.8, 0.5, 134.14, 130.0])):
        law = load_system(name).make_plant().residual_law()
        xc = np.asarray(xc)
        w = rng.standard_normal((50, 2))
        once = truth_at(law, xc, w)
        full = np.asarray(law.residual(np.broadcast_to(xc, (50, xc.size)), w))
        assert once.shape == (50, xc.size) and np.array_equal(once, full)
