"""The closed-loop Monte Carlo study (paper: Evaluation Protocol, Results).

- `protocol`: `StudySettings` (everything that decides the numbers), reference, run noise.
- `plant`: the plant protocol and its helpers, trim inputs and the start state.
- `oracle`: the labelled ORACLE baseline (one-step inversion of the plant's true f).
- `registry`: controllers by name, the models hash.
- `closed_loop`: one run (`simulate_run`), the per-cycle record (`COLUMNS`).
- `storage`: study directory, manifest, atomic per-run Parquet files, `load_study`.
- `runner`: `run_study` (in-process, process pool, Dask), resumption.
- `metrics`, `summary`: metric definitions, bootstrap CIs, `summary.json`.
"""

from gemsmpc.experiments.protocol import StudySettings, run_noise
from gemsmpc.experiments.runner import StudyResult, run_study
from gemsmpc.experiments.storage import StudyMismatchError, load_runs, load_study
from gemsmpc.experiments.summary import summarize

__all__ = [
    "StudyMismatchError",
    "StudyResult",
    "StudySettings",
    "load_runs",
    "load_study",
    "run_noise",
    "run_study",
    "summarize",
]
