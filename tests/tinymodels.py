"""A small trained model set for controller tests (cached per test session).

A shorter excitation campaign and fewer epochs than the study: a smooth f̂ and a decoder
with the residual's spread, so that the OCPs are posed as in the study, in a few seconds.
"""

from __future__ import annotations

import functools
import types

from gemsmpc.models import PredictionConfig, TrainConfig, WaeConfig, train_models
from gemsmpc.plant.campaign import run_campaign


@functools.lru_cache(maxsize=1)
def tiny_models():
    c = run_campaign(n_cycles=12000, seed=0, progress=False)
    ds = types.SimpleNamespace(
        x=c.x, u=c.u, x_next=c.x_next, failed=c.failed, is_train=c.is_train, metadata={}
    )
    cfg = TrainConfig(
        seed=0,
        prediction=PredictionConfig(hidden=(32, 32), epochs=60, batch_size=256),
        wae=WaeConfig(epochs=8),
        uncertainty="wae-paper",
    )
    return train_models(ds, cfg)
