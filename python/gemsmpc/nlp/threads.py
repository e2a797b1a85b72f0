"""How many threads one evaluation of a sample NLP (PC- and GEM-SMPC) uses.

Given the decision vector, the stages of a sample NLP are independent: each propagates its
samples from its own decision block. The Rust core runs every pass (values, first and
second order) on the calling thread and `threads - 1` helper threads of the NLP, which take
stages from a shared counter (`rust_core/src/ocp/sample/lanes.rs`). Each stage writes
only its own outputs and every sum across stages is formed after the pass in stage order,
so the evaluations, the solves and the closed loops are bitwise the same for every thread
count: the count changes the wall time only.

`threads="auto"` (the controllers' default, `SolverOptions.threads`) resolves to

- `GEMSMPC_THREADS` if set (an integer >= 1);
- else 1 if `OMP_NUM_THREADS` is 1: the study's local process pool sets both (one process
  per core, so threads would only oversubscribe), and Dask's nannies set
  `OMP_NUM_THREADS=1` in their workers;
- else the CPUs this process may run on, at most `AUTO_MAX` (2: what was measured, on 2
  cores; the paper's horizon has one small and three equal stages, so a third thread has
  little left to take) and at most the horizon.
"""

from __future__ import annotations

import os
from typing import Any

#: Environment variable that sets the thread count of "auto".
THREADS_ENV = "GEMSMPC_THREADS"
#: The most threads "auto" picks.
AUTO_MAX = 2


def check_threads(value: Any, name: str = "threads") -> None:
    """ValueError unless `value` is "auto" or an integer >= 1."""
    if isinstance(value, str) and value == "auto":
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name}: 'auto' or an integer >= 1, got {value!r}")


def _cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def auto_threads() -> int:
    """What "auto" means in this process now (module doc); ValueError for a bad
    `GEMSMPC_THREADS`."""
    env = os.environ.get(THREADS_ENV)
    if env is not None and env.strip():
        try:
            n = int(env)
        except ValueError:
            n = 0
        if n < 1:
            raise ValueError(f"{THREADS_ENV}: an integer >= 1, got {env!r}")
        return n
    if os.environ.get("OMP_NUM_THREADS", "").strip() == "1":
        return 1
    return max(1, min(AUTO_MAX, _cpus()))


def resolve_threads(value: Any, horizon: int) -> int:
    """The thread count of a sample NLP of `horizon` stages for the option `value` ("auto" or
    an integer >= 1): "auto" capped at the horizon; an integer above the horizon is a
    ValueError (a lane needs a stage)."""
    check_threads(value)
    if value == "auto":
        return max(1, min(auto_threads(), horizon))
    if value > horizon:
        raise ValueError(f"threads: at most the horizon ({horizon} stages), got {value}")
    return int(value)
