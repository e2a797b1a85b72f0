"""The do-mpc multistage row (`multistage`, on the learned models) at other dimensions: the
CSTR's physics (tests/plants/reactor.toml: 4 states, all residual, 2 inputs, one tracked
state): the do-mpc model is f̂ plus the scenario residual on all four states, it solves, and
it runs through the controller table."""

from __future__ import annotations

import types
from dataclasses import replace
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
from gemsmpc.controllers.config import ControllerConfig
from gemsmpc.controllers.multistage import MultistageController
from gemsmpc.controllers.table import build_controller
from gemsmpc.models import PredictionConfig, TrainConfig, train_models
from gemsmpc.models.uncertainty import get_type
from gemsmpc.plant.campaign import run_campaign
from gemsmpc.system import load_system

pytest.importorskip("do_mpc")

REACTOR = Path(__file__).resolve().parent / "plants" / "reactor.toml"
X0 = np.array([0.8, 0.5, 134.14, 130.0])


@lru_cache(maxsize=1)
def reactor():
    return load_system(REACTOR)


@pytest.fixture(scope="module")
def models():
    s = reactor()
    c = run_campaign(n_cycles=5000, seed=0, progress=False, system=s)
    ds = types.SimpleNamespace(x=c.x, u=c.u, x_next=c.x_next, failed=c.failed,
                               is_train=c.is_train, metadata={})
    unc = replace(get_type("energy").default_config(), epochs=3, decoder_hidden=(8, 8),
                  latent_dim=s.dims.n_w)
    cfg = TrainConfig(seed=0, prediction=PredictionConfig(hidden=(32, 32), epochs=40,
                                                          batch_size=256),
                      uncertainty="energy", uncertainty_config=unc)
    return train_models(ds, cfg, system=s)


@pytest.fixture(scope="module")
def ctrl(models):
    config = ControllerConfig.for_system(reactor()).with_(horizon=4)
    return MultistageController(models, config)


def test_model_is_fhat_plus_the_residual_on_every_state(ctrl) -> None:
    assert ctrl.system.dims.n_r == 4 and ctrl.n_x == 4 and ctrl.n_u == 2
    x_n = ctrl.norm.x_to_n(X0)
    trim = ctrl.trim(0.6)
    r = ctrl.set_scenarios(x_n, trim)
    assert r.shape == (ctrl.n_scenarios, 4) and ctrl.n_scenarios == 5  # axes, n_w = 2
    fhat = ctrl.networks.fhat
    rng = np.random.default_rng(0)
    for j in range(ctrl.n_scenarios):
        u_n = trim.u_trim + 0.2 * rng.standard_normal(2)
        want = np.asarray(fhat.forward(np.concatenate([x_n, u_n])[None]))[0] + r[j]
        for stage in (0, 2):
            np.testing.assert_allclose(ctrl.predict(x_n, u_n, j, stage), want, rtol=0,
                                       atol=1e-10)


def test_solves_and_runs_through_the_table(ctrl, models) -> None:
    ctrl.reset()
    sol = ctrl.solve(X0, [0.6])
    s = reactor()
    assert sol.u0.shape == (2,) and np.all((s.u_low <= sol.u0) & (sol.u0 <= s.u_high))
    assert sol.slacks.shape == (4 + 2,) and sol.x_mean.shape == (5, 4)
    assert sol.success, sol.status
    row = build_controller("multistage", s.make_plant(), models,
                           {"multistage": {"horizon": 3, "scenarios": "nominal"}}, system=s)
    out = row.solve(X0, np.array([0.6]))
    assert out.success and np.all(np.isfinite(out.u0))
