"""A small trained model set for controller tests (cached per test session).

A short excitation campaign and a few epochs: enough for a smooth f̂ and decoder that make
the OCPs well posed, fast enough for the test suite (a few seconds).
"""

from __future__ import annotations

import functools
import types

from gemsmpc.campaign import run_campaign
from gemsmpc.models import PredictionConfig, TrainConfig, WaeConfig, train_models


@functools.lru_cache(maxsize=1)
def tiny_models():
    c = run_campaign(n_cycles=4000, seed=0, progress=False)
    ds = types.SimpleNamespace(
        x=c.x, u=c.u, x_next=c.x_next, misfire=c.misfire, is_train=c.is_train, metadata={}
    )
    cfg = TrainConfig(
        seed=0,
        prediction=PredictionConfig(hidden=(24, 24), epochs=40, batch_size=256),
        wae=WaeConfig(encoder_hidden=(16, 16), decoder_hidden=(16, 16), epochs=4),
    )
    return train_models(ds, cfg)
