"""The plant: the virtual HCCI engine, its excitation campaign and the data set it writes.

- `engine`: `VirtualEngine` (the equations run in the Rust core) and the signal boxes.
- `engine_plant`: `VirtualEnginePlant`, the engine as a `Plant`.
- `interface`: the `Plant` protocol a closed-loop study drives, its helpers (`plant_failed`,
  `has_mean`, `require_mean`), the trim inputs and the start state.
- `campaign`: the APRBS excitation campaign; `dataset`: its Parquet file and metadata.
"""

from gemsmpc.plant.engine import VirtualEngine
from gemsmpc.plant.interface import (
    Plant,
    has_mean,
    initial_state,
    make_plant,
    plant_failed,
    require_mean,
    trim_input,
)

__all__ = [
    "Plant",
    "VirtualEngine",
    "has_mean",
    "initial_state",
    "make_plant",
    "plant_failed",
    "require_mean",
    "trim_input",
]
