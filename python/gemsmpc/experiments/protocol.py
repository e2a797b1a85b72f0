"""The closed-loop protocol: settings of a study, the reference profile and the noise seeds.

Everything that decides a study's numbers lives in `StudySettings`; its canonical JSON is
the study manifest, and its hash tags every per-run file. Nothing else (executor, worker
count, order of completion) enters the numbers.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from gemsmpc.checks import is_int
from gemsmpc.controllers import table
from gemsmpc.controllers.base import SLACK_ACTIVE_TOL
from gemsmpc.system import ReferenceSpec, System, load_system

F64 = npt.NDArray[np.float64]

#: Start policies (see `StudySettings.start`; besides explicit state values).
START_POLICIES: tuple[str, ...] = ("trim", "safe")

#: Version of the per-run file layout and of the manifest format (2: the settings carry the
#: system and its reference schedule; the manifest the system's definition).
FORMAT_VERSION = 2

#: A reference schedule: rows (first cycle, one value per tracked state).
Schedule = tuple[tuple[int, tuple[float, ...]], ...]

@dataclass(frozen=True)
class StudySettings:
    """Every setting that decides the numbers of a closed-loop study.

    - `controllers`: names from the controller table (`gemsmpc.controllers.table`), in
      report order (a deprecated alias of a row is replaced by its name, with a warning).
    - `runs`, `cycles`: Monte Carlo runs per controller, cycles (plant steps) per run.
    - `seed`: study seed; run r's plant noise depends on (seed, r) only (`run_noise`).
    - `system`: the controlled system (`gemsmpc.system.System`, or a shipped system's name
      or a system file; None: the virtual engine). After construction it is the `System`;
      the settings' JSON records its name and `system_digest` (given: it must match).
    - `schedule`: the schedule of the tracked states' reference, rows (first cycle, one
      value per tracked state in the system's units), first cycle 0, strictly increasing,
      each value in its state's box, each row held until the next (the last to the end).
      None: the system's `reference.schedule`.
    - `start`: "trim" = the plant's steady state under the input that holds the first
      reference in steady state; "safe" = the steady state under the system's safe input;
      or explicit state values (n_x). None: the system's `reference.start`
      (`gemsmpc.experiments.start`).
    - `segment`: cycles per row of the schedule (given or the system's): given, row i
      starts at cycle i·segment (a short study runs every row of a long schedule, e.g. the
      main job's 4 cycles per row). None: the rows keep their first cycles. `reference()` is
      the profile per cycle.
    - `plant`: deprecated alias of the system's name.
    - `models_hash`: sha256 of the models directory's content ("" if no model controller).
    - `controller_config`: JSON-able options of the controllers, `{name or "*": {...}}`
      (`gemsmpc.controllers.table`); every key must apply to a controller of the study and
      every option be valid for it (`table.check_config`), else ValueError naming it.
    - `slack_tol`: a slack counts as active above this value (its own units, normalised).
    - `plan_check_draws`: after every successful solve of a sample controller (PC-SMPC,
      GEM-SMPC) its plan is checked against a Monte Carlo evaluation of the same policy with
      this many fresh draws per step (`gemsmpc.controllers.plan_check`; seeded by
      `plan_check_entropy`); 0 turns the check off. It does not change the closed loop.
    - `plan_check_every`: check the plans of the cycles k of run r with
      (k + r) mod plan_check_every = 0 only (1: every cycle). Staggered across runs, so every
      cycle index of the protocol is checked equally often: the checked cycles are a
      stratified sample of the study's (`plan_check_cycle`). Recorded in the JSON only when
      not 1 (the digests of studies from before it stay valid).
    """

    controllers: tuple[str, ...]
    runs: int = 50
    cycles: int = 120
    seed: int = 0
    segment: int | None = None
    start: str | tuple[float, ...] | None = None
    plant: str | None = None
    models_hash: str = ""
    controller_config: dict[str, Any] = field(default_factory=dict)
    slack_tol: float = SLACK_ACTIVE_TOL
    plan_check_draws: int = 10_000
    plan_check_every: int = 1
    system: Any = None
    system_digest: str = ""
    schedule: Any = None

    def __post_init__(self) -> None:
        put = object.__setattr__
        system = self._resolve_system()
        put(self, "system", system)
        put(self, "plant", system.name)
        digest = system.digest()
        if self.system_digest and self.system_digest != digest:
            raise ValueError(
                f"system_digest: the settings were made for system {system.name!r} with "
                f"digest {self.system_digest[:12]}..., the system given has {digest[:12]}..."
            )
        put(self, "system_digest", digest)
        if not self.controllers:
            raise ValueError("controllers: give at least one controller")
        names = []
        for name in self.controllers:
            try:
                names.append(table.entry(name).name)  # an alias: its row's name
            except ValueError as exc:
                raise ValueError(f"controllers: {exc}") from None
        if len(set(names)) != len(names):
            raise ValueError(f"controllers: duplicate names in {list(self.controllers)}")
        put(self, "controllers", tuple(names))
        config = self.controller_config
        if isinstance(config, dict):
            config = {k if k == "*" or k not in table.ALIASES else table.entry(k).name: v
                      for k, v in config.items()}
            put(self, "controller_config", config)
        pcd = self.plan_check_draws
        if not isinstance(pcd, int) or isinstance(pcd, bool) or pcd < 0 or pcd == 1:
            raise ValueError(f"plan_check_draws: 0 (off) or an integer >= 2, got {pcd!r}")
        pce = self.plan_check_every
        if not isinstance(pce, int) or isinstance(pce, bool) or pce < 1:
            raise ValueError(f"plan_check_every: a positive integer (1: every cycle), got "
                             f"{pce!r}")
        for key in ("runs", "cycles"):
            value = getattr(self, key)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{key}: must be a positive integer, got {value!r}")
        if not is_int(self.seed) or self.seed < 0:
            raise ValueError(f"seed: must be a non-negative integer, got {self.seed!r}")
        if not np.isfinite(self.slack_tol):
            raise ValueError(f"slack_tol: must be finite, got {self.slack_tol!r}")
        put(self, "schedule", self._schedule(system))
        put(self, "start", _check_start(system, system.reference.start
                                        if self.start is None else self.start))
        # every key applies to a controller of this study, every option is valid for it
        table.check_config(self.controller_config, self.controllers)

    def _resolve_system(self) -> System:
        spec = self.system
        if spec is None:
            spec = self.plant
        system = load_system(spec)
        if self.plant is not None and self.plant != system.name:
            raise ValueError(f"plant: {self.plant!r} is not the name of the system "
                             f"{system.name!r} (plant is a deprecated alias of it)")
        return system

    def _schedule(self, system: System) -> Schedule:
        rows = system.reference.schedule if self.schedule is None else \
            parse_schedule(self.schedule, system)
        seg = self.segment
        if seg is None:
            return rows
        if not is_int(seg) or seg < 1:
            raise ValueError(f"segment: must be a positive integer, got {seg!r}")
        return tuple((i * int(seg), values) for i, (_, values) in enumerate(rows))

    # -- derived ------------------------------------------------------------------------------

    def reference_spec(self) -> ReferenceSpec:
        """The study's reference as a `ReferenceSpec` (its tracked states, schedule, start)."""
        return ReferenceSpec(tracked=self.system.reference.tracked, schedule=self.schedule,
                             start=self.start)

    def reference(self) -> F64:
        """(cycles, n_tracked) reference per cycle, one column per tracked state in the
        system's order and units."""
        return self.reference_spec().profile(self.cycles)

    def segments(self) -> list[tuple[int, int]]:
        """[first, last] cycles of each reference segment of the study (rows of the schedule
        that start before `cycles`; the last one to the end)."""
        firsts = [c for c, _ in self.schedule if c < self.cycles]
        return [(a, b - 1) for a, b in zip(firsts, [*firsts[1:], self.cycles], strict=True)]

    def to_json(self) -> dict[str, Any]:
        """JSON-able dict (the manifest's `settings`)."""
        return {
            "controllers": list(self.controllers),
            "runs": self.runs,
            "cycles": self.cycles,
            "seed": self.seed,
            "system": self.system.name,
            "system_digest": self.system_digest,
            "schedule": [[c, *v] for c, v in self.schedule],
            "start": self.start if isinstance(self.start, str) else list(self.start),
            "models_hash": self.models_hash,
            "controller_config": self.controller_config,
            "slack_tol": self.slack_tol,
            "plan_check_draws": self.plan_check_draws,
            **({} if self.plan_check_every == 1 else
               {"plan_check_every": self.plan_check_every}),
        }

    @classmethod
    def from_json(cls, d: dict[str, Any], system: System | None = None) -> StudySettings:
        """The settings of `to_json()`. `system`: the System they were made for (needed
        when it is not a shipped system; its name and digest must match).

        # Errors
        ValueError for unknown keys, another system, a bad value.
        """
        d = dict(d)
        unknown = sorted(set(d) - _JSON_KEYS)
        if unknown:
            raise ValueError(f"settings: unknown key(s) {', '.join(unknown)}")
        name = d.pop("system", None)
        if system is None:
            from gemsmpc.system import shipped_systems

            if name is not None and name not in shipped_systems():
                raise ValueError(f"settings of system {name!r}: not a shipped system; pass "
                                 "its System (e.g. from the study manifest)")
            system = load_system(name)
        elif name is not None and name != system.name:
            raise ValueError(f"settings of system {name!r}, not of {system.name!r}")
        if "controllers" in d:
            d["controllers"] = tuple(d["controllers"])
        if isinstance(d.get("start"), list):
            d["start"] = tuple(d["start"])
        return cls(**d, system=system)

    def digest(self) -> str:
        """sha256 of the canonical JSON: equal digests mean equal numbers."""
        return json_digest(self.to_json())


_JSON_KEYS = frozenset(("controllers", "runs", "cycles", "seed", "system", "system_digest",
                        "schedule", "start", "models_hash", "controller_config", "slack_tol",
                        "plan_check_draws", "plan_check_every"))


def json_digest(settings_json: dict[str, Any]) -> str:
    """sha256 of the canonical JSON of a settings dict (`StudySettings.digest`)."""
    text = json.dumps(settings_json, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def parse_schedule(rows: Any, system: System) -> Schedule:
    """A reference schedule for `system` from rows (first cycle, values) or [first cycle,
    value, ...]; ValueError (one line, naming the row) unless the first cycles are integers
    starting at 0 and strictly increasing and every row has one finite value per tracked
    state inside its box."""
    tracked = system.reference.tracked
    n = len(tracked)
    if not isinstance(rows, list | tuple) or not rows:
        raise ValueError(f"reference: give at least one row (first cycle, "
                         f"{', '.join(tracked)})")
    out: list[tuple[int, tuple[float, ...]]] = []
    for i, row in enumerate(rows):
        where = f"reference row {i}"
        if not isinstance(row, list | tuple) or not row:
            raise ValueError(f"{where}: expected (first cycle, {', '.join(tracked)}), got "
                             f"{row!r}")
        if len(row) == 2 and isinstance(row[1], list | tuple):
            first, values = row[0], tuple(row[1])
        else:
            first, values = row[0], tuple(row[1:])
        if not is_int(first) and not (isinstance(first, np.integer)):
            raise ValueError(f"{where}: the first cycle must be an integer, got {first!r}")
        first = int(first)
        if i == 0 and first != 0:
            raise ValueError(f"{where}: the schedule must start at cycle 0, got {first}")
        if i > 0 and first <= out[-1][0]:
            raise ValueError(f"{where}: first cycles must increase strictly ({first} after "
                             f"{out[-1][0]})")
        if len(values) != n:
            raise ValueError(f"{where}: {len(values)} values for the {n} tracked state(s) "
                             f"({', '.join(tracked)}) of system {system.name!r}")
        vals = []
        for t, v in zip(tracked, values, strict=True):
            if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating):
                raise ValueError(f"{where}: {t}: expected a number, got {v!r}")
            v = float(v)
            spec = system.states[system.state_index(t)]
            if not np.isfinite(v) or not spec.low <= v <= spec.high:
                raise ValueError(f"{where}: reference {v:g} of {t!r} is outside its box "
                                 f"[{spec.low:g}, {spec.high:g}] {spec.unit}".rstrip())
            vals.append(v)
        out.append((first, tuple(vals)))
    return tuple(out)


def _show_schedule(rows: Schedule) -> str:
    return ";".join(f"{c}:{','.join(f'{v:g}' for v in vals)}" for c, vals in rows)


def _check_start(system: System, start: Any) -> str | tuple[float, ...]:
    if isinstance(start, str):
        if start not in START_POLICIES:
            raise ValueError(f"start: must be one of {START_POLICIES} or {system.dims.n_x} "
                             f"state values, got {start!r}")
        return start
    if not isinstance(start, list | tuple | np.ndarray):
        raise ValueError(f"start: expected 'trim', 'safe' or state values, got {start!r}")
    values = tuple(float(v) for v in start)
    if len(values) != system.dims.n_x:
        raise ValueError(f"start: {len(values)} values for the {system.dims.n_x} states "
                         f"({', '.join(system.state_names)}) of system {system.name!r}")
    for v, s in zip(values, system.states, strict=True):
        if not np.isfinite(v) or not s.low <= v <= s.high:
            raise ValueError(f"start: {v:g} of {s.name!r} is outside its box "
                             f"[{s.low:g}, {s.high:g}]")
    return values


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


def plan_check_cycle(settings: StudySettings, run: int, cycle: int) -> bool:
    """Whether the plan of `cycle` of `run` is checked (`StudySettings.plan_check_every`)."""
    return settings.plan_check_draws > 0 and (cycle + run) % settings.plan_check_every == 0


def plan_check_entropy(seed: int, run: int, cycle: int) -> list[int]:
    """The SeedSequence entropy of the plan check of cycle `cycle` of run `run` (a stream of
    its own: the check never touches the plant noise)."""
    return [int(seed), int(run), int(cycle), 0x9C4EC]


def run_draw(seed: int, run: int, noise_dim: int) -> F64:
    """(noise_dim,) standard-normal draw of run `run` held through the run: what a plant's
    optional `begin_run(w)` receives at the start of each closed-loop run (a stream of its
    own, never touching `run_noise`; the same for every controller)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(run), 0xC0257]))
    return rng.standard_normal(int(noise_dim))


def run_noise(seed: int, run: int, cycles: int, noise_dim: int | None = None) -> F64:
    """(cycles, noise_dim) standard-normal plant noise w_k of run `run` (`noise_dim`
    default: the virtual engine's, 2).

    The same for every controller (common random numbers: paired comparisons) and a prefix
    of the sequence for a longer run, so cycle k's draw never depends on `cycles`.
    """
    if noise_dim is None:
        noise_dim = load_system(None).noise_dim
    rng = np.random.default_rng(np.random.SeedSequence(run_seed_entropy(seed, run)))
    return rng.standard_normal((cycles, noise_dim))
