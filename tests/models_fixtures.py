"""Shared tiny data set and fast training configuration of the model tests."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from gemsmpc.models import PredictionConfig, TrainConfig, WaeConfig

N_CYCLES = 3000


def fast_config(seed: int = 0, **wae: object) -> TrainConfig:
    """Small f̂ and the paper-sized WAE (3 × 30), very few epochs (type ``wae-paper``, or
    ``wae`` with ``latent_mmd="joint"``)."""
    return TrainConfig(
        seed=seed,
        prediction=PredictionConfig(hidden=(16, 16), epochs=2, batch_size=256),
        wae=WaeConfig(epochs=1, **wae),  # type: ignore[arg-type]
        uncertainty="wae" if wae.get("latent_mmd") == "joint" else "wae-paper",
    )


def fast_type_config(kind: str, seed: int = 0) -> TrainConfig:
    """Small f̂ and a few epochs of the uncertainty type ``kind`` (paper-sized decoder)."""
    from dataclasses import replace

    from gemsmpc.models.uncertainty import get_type

    t = get_type(kind)
    d = t.default_config()
    small = {"epochs": 1}
    if hasattr(d, "states_per_epoch"):
        small["states_per_epoch"] = 4000
    return TrainConfig(
        seed=seed,
        prediction=PredictionConfig(hidden=(16, 16), epochs=2, batch_size=256),
        uncertainty=kind,
        uncertainty_config=replace(d, **small),
    )


@lru_cache(maxsize=1)
def _campaign():
    from gemsmpc.plant.campaign import run_campaign

    return run_campaign(N_CYCLES, seed=11, progress=False)


def write_tiny_dataset(directory: Path) -> Path:
    from gemsmpc.plant.dataset import write_dataset

    write_dataset(_campaign(), directory)
    return directory


def tiny_dataset(directory: Path):
    from gemsmpc.plant.dataset import load_dataset

    return load_dataset(write_tiny_dataset(directory))
