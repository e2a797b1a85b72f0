"""The plant: the virtual HCCI engine, its excitation campaign and the data set it writes.

- `engine`: `VirtualEngine` (the equations run in the Rust core) and the signal boxes.
- `interface`: the `Plant` a closed-loop study drives, its trim inputs and start state.
- `campaign`: the APRBS excitation campaign; `dataset`: its Parquet file and metadata.
"""

from gemsmpc.plant.engine import VirtualEngine
from gemsmpc.plant.interface import Plant, initial_state, make_plant, trim_input

__all__ = ["Plant", "VirtualEngine", "initial_state", "make_plant", "trim_input"]
