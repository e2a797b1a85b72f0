"""The closed-loop protocol: settings of a study, the reference profile and the noise seeds.

Everything that decides a study's numbers lives in `StudySettings`; its canonical JSON is
the study manifest, and its hash tags every per-run file. Nothing else (executor, worker
count, order of completion) enters the numbers.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from gemsmpc.checks import is_int
from gemsmpc.controllers import table
from gemsmpc.controllers.base import SLACK_ACTIVE_TOL
from gemsmpc.plant.engine import VirtualEngine

F64 = npt.NDArray[np.float64]

#: Start policies (see `StudySettings.start`).
START_POLICIES: tuple[str, ...] = ("trim", "safe")

#: Version of the per-run file layout and of the manifest format.
FORMAT_VERSION = 1


@dataclass(frozen=True)
class StudySettings:
    """Every setting that decides the numbers of a closed-loop study.

    - `controllers`: names from the controller table (`gemsmpc.controllers.table`), in
      report order.
    - `runs`, `cycles`: Monte Carlo runs per controller, engine cycles per run.
    - `seed`: study seed; run r's plant noise depends on (seed, r) only (`run_noise`).
    - `ca50_ref` [°CA]; `imep_refs` [bar] held for `segment` cycles each, the last one held
      to the end (paper: 7; 2.8/2.2/3.2/3.9; 30).
    - `start`: "trim" = steady state of the true engine under the input that holds
      (ca50_ref, imep_refs[0]) in steady state (ethanol near its safe value); "safe" = steady
      state under the engine's safe input (195, 0.735, 0.10).
    - `plant`: the system's name or file (`gemsmpc.load_system`; its plant: `make_plant()`).
    - `models_hash`: sha256 of the models directory's content ("" if no model controller).
    - `controller_config`: JSON-able options of the controllers, `{name or "*": {...}}`
      (`gemsmpc.controllers.table`); every key must apply to a controller of the study and
      every option be valid for it (`table.check_config`), else ValueError naming it.
    - `slack_tol`: a slack counts as active above this value (its own units, normalised).
    - `plan_check_draws`: after every successful solve of a sample controller (PC-SMPC,
      GEM-SMPC) its plan is checked against a Monte Carlo evaluation of the same policy with
      this many fresh draws per step (`gemsmpc.controllers.plan_check`; seeded by
      `plan_check_entropy`); 0 turns the check off. It does not change the closed loop.
    """

    controllers: tuple[str, ...]
    runs: int = 50
    cycles: int = 120
    seed: int = 0
    ca50_ref: float = VirtualEngine.CA50_SET_POINT
    imep_refs: tuple[float, ...] = VirtualEngine.IMEP_REFERENCES
    segment: int = VirtualEngine.REFERENCE_SEGMENT
    start: str = "trim"
    plant: str = "virtual-engine"
    models_hash: str = ""
    controller_config: dict[str, Any] = field(default_factory=dict)
    slack_tol: float = SLACK_ACTIVE_TOL
    plan_check_draws: int = 10_000

    def __post_init__(self) -> None:
        if not self.controllers:
            raise ValueError("controllers: give at least one controller")
        for name in self.controllers:
            try:
                table.entry(name)
            except ValueError as exc:
                raise ValueError(f"controllers: {exc}") from None
        if len(set(self.controllers)) != len(self.controllers):
            raise ValueError(f"controllers: duplicate names in {list(self.controllers)}")
        pcd = self.plan_check_draws
        if not isinstance(pcd, int) or isinstance(pcd, bool) or pcd < 0 or pcd == 1:
            raise ValueError(f"plan_check_draws: 0 (off) or an integer >= 2, got {pcd!r}")
        for key in ("runs", "cycles", "segment"):
            value = getattr(self, key)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{key}: must be a positive integer, got {value!r}")
        if not is_int(self.seed) or self.seed < 0:
            raise ValueError(f"seed: must be a non-negative integer, got {self.seed!r}")
        if not self.imep_refs:
            raise ValueError("imep_refs: give at least one IMEP reference")
        values = (self.ca50_ref, *self.imep_refs, self.slack_tol)
        if not all(np.isfinite(v) for v in values):
            raise ValueError("ca50_ref, imep_refs and slack_tol must be finite")
        if self.start not in START_POLICIES:
            raise ValueError(f"start: must be one of {START_POLICIES}, got {self.start!r}")
        # every key applies to a controller of this study, every option is valid for it
        table.check_config(self.controller_config, self.controllers)

    # -- derived ------------------------------------------------------------------------------

    def reference(self) -> F64:
        """(cycles, 2) reference per cycle: column 0 CA50 [°CA], column 1 IMEP [bar]."""
        k = np.arange(self.cycles)
        seg = np.minimum(k // self.segment, len(self.imep_refs) - 1)
        ref = np.empty((self.cycles, 2))
        ref[:, 0] = self.ca50_ref
        ref[:, 1] = np.asarray(self.imep_refs, dtype=np.float64)[seg]
        return ref

    def to_json(self) -> dict[str, Any]:
        """JSON-able dict (the manifest's `settings`)."""
        d = dataclasses.asdict(self)
        d["controllers"] = list(self.controllers)
        d["imep_refs"] = list(self.imep_refs)
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> StudySettings:
        d = dict(d)
        d["controllers"] = tuple(d["controllers"])
        d["imep_refs"] = tuple(float(v) for v in d["imep_refs"])
        return cls(**d)

    def digest(self) -> str:
        """sha256 of the canonical JSON: equal digests mean equal numbers."""
        text = json.dumps(self.to_json(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


# Memory of a study, per unit (bytes; `check_study_memory`): a pending task (its settings
# travel with it), a loaded run row (pyarrow columns, concatenation, the summary's grids), a
# bootstrap resample per run (counts and indices) and per cycle (replicate arrays), and the
# jackknife's (R, R) weights.
_BYTES_PER_TASK = 2200
_BYTES_PER_ROW = 700
_BYTES_PER_RESAMPLE_RUN = 16
_BYTES_PER_RESAMPLE_CYCLE = 48
_BYTES_PER_RUN_PAIR = 16


def study_memory(settings: StudySettings, n_boot: int = 0) -> float:
    """Estimated peak memory [bytes] of running (and, with `n_boot` > 0, summarising) a
    study: the dominant terms of the driver (`gemsmpc.limits`)."""
    c, r, k = len(settings.controllers), settings.runs, settings.cycles
    need = float(_BYTES_PER_TASK) * c * r + float(_BYTES_PER_ROW) * c * r * k
    if n_boot > 0:
        need += float(n_boot) * (_BYTES_PER_RESAMPLE_RUN * r + _BYTES_PER_RESAMPLE_CYCLE * k)
        need += float(_BYTES_PER_RUN_PAIR) * r * r
    return need


def check_study_memory(settings: StudySettings, n_boot: int = 0) -> None:
    """`ResourceLimitError` (one line) if the study cannot fit in memory (`study_memory`)."""
    from gemsmpc.limits import check_memory

    what = (
        f"a study of {len(settings.controllers)} controller(s) × {settings.runs} runs × "
        f"{settings.cycles} cycles"
    )
    if n_boot > 0:
        what += f" with {n_boot} bootstrap resamples"
    check_memory(
        study_memory(settings, n_boot), what, "reduce --runs, --cycles or --bootstrap"
    )


def run_seed_entropy(seed: int, run: int) -> list[int]:
    """The SeedSequence entropy of run `run`: (study seed, run) and nothing else."""
    return [int(seed), int(run)]


def plan_check_entropy(seed: int, run: int, cycle: int) -> list[int]:
    """The SeedSequence entropy of the plan check of cycle `cycle` of run `run` (a stream of
    its own: the check never touches the plant noise)."""
    return [int(seed), int(run), int(cycle), 0x9C4EC]


def run_noise(seed: int, run: int, cycles: int) -> F64:
    """(cycles, 2) standard-normal plant noise w_k of run `run`.

    The same for every controller (common random numbers: paired comparisons) and a prefix
    of the sequence for a longer run, so cycle k's draw never depends on `cycles`.
    """
    rng = np.random.default_rng(np.random.SeedSequence(run_seed_entropy(seed, run)))
    return rng.standard_normal((cycles, 2))
