"""The closed-loop Monte Carlo study of any system (paper: Evaluation Protocol, Results).

- `protocol`: `StudySettings` (everything that decides the numbers: the system, its
  reference schedule, the start), `run_noise`, `run_draw` (a run's own draw for a plant's
  `begin_run`), the memory estimate.
- `start`: the start state of a study (trim, safe or given) for any system.
- `closed_loop`: one run (`simulate_run`), the per-cycle record of a system (`run_columns`).
- `storage`: study directory, manifest (with the system's definition), atomic per-run
  Parquet files, `load_runs`, `load_study`.
- `runner`: `run_study` (in-process, process pool, Dask), resumption.
- `metrics`, `summary`: metric definitions per tracked state and declared metric, bootstrap
  CIs, `summary.json`.
- `ablation`: the room a perfect uncertainty model gives and the share each controller
  realises; the rows that need the plant's true mean.
- `benchmark`: the controllers' bench (`gemsmpc bench`).

The plant protocol and the plant helpers live in `gemsmpc.plant.interface`, the controllers
(the labelled baselines that know the plant among them) in `gemsmpc.controllers`.
"""

from gemsmpc.experiments.protocol import StudySettings, run_draw, run_noise
from gemsmpc.experiments.runner import StudyResult, run_study
from gemsmpc.experiments.storage import StudyMismatchError, load_runs, load_study
from gemsmpc.experiments.summary import summarize

__all__ = [
    "StudyMismatchError",
    "StudyResult",
    "StudySettings",
    "load_runs",
    "load_study",
    "run_draw",
    "run_noise",
    "run_study",
    "summarize",
]
