"""A small trained model set for controller tests (cached per test session).

A shorter excitation campaign and fewer epochs than the study: a smooth f̂ and a decoder
with the residual's spread, so that the OCPs are posed as in the study, in a few seconds.
"""

from __future__ import annotations

import functools
import types

import numpy as np
from gemsmpc.models import PredictionConfig, TrainConfig, WaeConfig, train_models
from gemsmpc.plant.campaign import run_campaign

# a short closed-loop-like sequence on these models: cold, warm steps, a reference change
# (retarget, a new trim), a forced cold solve; (state, IMEP reference, warm)
STEPS = [
    (np.array([7.0, 2.8, 2.4]), 2.8, None),
    (np.array([7.2, 2.75, 2.35]), 2.8, None),
    (np.array([7.4, 2.9, 2.3]), 3.2, None),
    (np.array([7.5, 3.1, 2.2]), 3.2, None),
    (np.array([9.5, 2.5, 1.8]), 3.2, False),
]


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
