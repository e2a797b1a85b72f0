"""A controlled system: everything specific to one plant, in one validated, frozen object.

`System` holds the plant's states and inputs (names, units, boxes, labels), the residual and
tracked states, the reference schedule, the cost weights, the horizon, the uncertainty
model's latent dimension, the chance-constraint levels, an optional failure rule and extra
metrics, and the import path of the plant class. It is read from a TOML file
(`System.from_file`, format in docs/systems.md) and written back (`to_file`); `load_system`
also knows the shipped systems (`python/gemsmpc/systems/*.toml`, e.g. "virtual-engine").

Every problem of a file is a `SystemFileError` whose message is one line,
"FILE: KEY: problem" (the CLI prints it and exits with code 2).
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import json
import math
import re
import sys
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import numpy.typing as npt

from gemsmpc.errors import SystemFileError
from gemsmpc.plant.interface import Plant

F64 = npt.NDArray[np.float64]

__all__ = [
    "CampaignSpec",
    "Dims",
    "FailureSpec",
    "InputSpec",
    "MetricSpec",
    "PaperSpec",
    "Plant",
    "ProtocolSpec",
    "ReferenceSpec",
    "StateSpec",
    "System",
    "SystemFileError",
    "TriggerSpec",
    "load_system",
    "shipped_systems",
]

#: Folder of the shipped system files (inside the package, so in the wheel).
SYSTEMS_DIR = Path(__file__).resolve().parent / "systems"
#: Kinds of declared metrics (`MetricSpec`): the share of outcomes of a state >= / <= a
#: threshold, the mean and the per-run largest excess of a state over a threshold, and the
#: input effort (the only kind without a state and a threshold).
METRIC_KINDS: tuple[str, ...] = ("share_ge", "share_le", "mean_excess", "max_excess",
                                 "input_effort")
#: The declared metric kinds that read a state and a threshold.
STATE_METRIC_KINDS: tuple[str, ...] = ("share_ge", "share_le", "mean_excess", "max_excess")
#: Normalisations of the learned models' signals.
NORMALISATIONS: tuple[str, ...] = ("zscore",)
#: Start policies of the reference (besides explicit state values).
START_POLICIES: tuple[str, ...] = ("trim", "safe")
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


# --- specs ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StateSpec:
    """One state: `name` (identifier and data column), `unit`, constraint box [low, high],
    whether a learned residual acts on it, a `label` for figures (default: the name) and its
    Cantelli level `chance_eps` in (0, 1] (None: the system's `chance_eps`)."""

    name: str
    unit: str
    low: float
    high: float
    residual: bool = False
    label: str = ""
    chance_eps: float | None = None


@dataclass(frozen=True)
class InputSpec:
    """One input: `name`, `unit`, the actuator box [low, high], the `safe` input value (in the
    box) and a `label` (default: the name)."""

    name: str
    unit: str
    low: float
    high: float
    safe: float
    label: str = ""


@dataclass(frozen=True)
class ReferenceSpec:
    """The reference of the tracked states: `schedule` rows (first cycle, one value per
    tracked state), first cycle 0 and strictly increasing, each value held until the next
    row (the last to the end); `start`: "trim", "safe" or explicit state values (n_x)."""

    tracked: tuple[str, ...]
    schedule: tuple[tuple[int, tuple[float, ...]], ...]
    start: str | tuple[float, ...] = "trim"

    def profile(self, cycles: int) -> F64:
        """The reference per cycle, (cycles, n_tracked), in the tracked states' units."""
        if isinstance(cycles, bool) or not isinstance(cycles, int) or cycles < 0:
            raise ValueError(f"cycles: must be a non-negative integer, got {cycles!r}")
        firsts = np.array([c for c, _ in self.schedule], dtype=np.int64)
        values = np.array([v for _, v in self.schedule], dtype=np.float64).reshape(
            len(self.schedule), len(self.tracked)
        )
        row = np.searchsorted(firsts, np.arange(cycles), side="right") - 1
        return values[row].copy()


@dataclass(frozen=True)
class FailureSpec:
    """A failure flag of the outcome x_{k+1}: `name` (its bool data column) is set when
    state `state` is below `below` or above `above` (strict; at least one given).
    `count_metric` names the count in summaries (default: name + "s")."""

    name: str
    state: str
    below: float | None = None
    above: float | None = None
    count_metric: str = ""


@dataclass(frozen=True)
class MetricSpec:
    """A declared metric (docs/systems.md; computed in `gemsmpc.experiments.metrics`):
    `share_ge` / `share_le` the share of outcomes of `state` >= / <= `threshold`;
    `mean_excess` the mean over all outcomes of max(0, state − threshold); `max_excess` the
    largest such excess of a run, averaged over runs; `input_effort` the mean over steps
    of Σ_j ((u_j,k − u_j,k−1) / span_j)² (no `state`, no `threshold`)."""

    name: str
    kind: str
    state: str = ""
    threshold: float | None = None


# --- the excitation campaign's design (the [campaign] table) -----------------------------------


@dataclass(frozen=True)
class TriggerSpec:
    """A safety-filter trigger of the excitation campaign: the outcome x_{k+1} has state
    `state` below `below` or above `above` (strict; at least one given; below < above)."""

    state: str
    below: float | None = None
    above: float | None = None


@dataclass(frozen=True)
class CampaignSpec:
    """The design of the excitation campaign (`gemsmpc data`, docs/data.md).

    APRBS hold lengths drawn from the integers `hold_min`..`hold_max` (inclusive) [cycles];
    `safety_cycles` records at the safe input after a trigger (the failure flag or one of
    `triggers`); the coverage counts of the records whose x_k lies within
    `operating_tolerance` (one half-width per state of `operating_states`, in its unit) of
    each row of `operating_points` (one value per state of `operating_states`)."""

    hold_min: int = 5
    hold_max: int = 30
    safety_cycles: int = 5
    triggers: tuple[TriggerSpec, ...] = ()
    operating_states: tuple[str, ...] = ()
    operating_tolerance: tuple[float, ...] = ()
    operating_points: tuple[tuple[float, ...], ...] = ()


# --- the main job on this system (the [paper] table) ---------------------------------------------


@dataclass(frozen=True)
class ProtocolSpec:
    """A further study protocol of the main job: its `name` (the study folder's suffix),
    `cycles` per run and reference `schedule` (rows as `ReferenceSpec.schedule`); the start
    is the system's; `runs` None: the main study's."""

    name: str
    cycles: int
    schedule: tuple[tuple[int, tuple[float, ...]], ...]
    runs: int | None = None


@dataclass(frozen=True)
class PaperSpec:
    """What `gemsmpc paper --system FILE` runs on this system (docs/systems.md, "The main
    job"); every None keeps the job's default. `controllers`: the main study's rows (table
    names, checked by the job); `variants`: further system files (relative to this file) or
    shipped names whose plants the main study also runs, on this system's models (they must
    agree with it on everything the models depend on: `System.model_key`); `protocols`:
    further studies on this system with other reference schedules."""

    data_cycles: int | None = None
    runs: int | None = None
    cycles: int | None = None
    ablation_runs: int | None = None
    controllers: tuple[str, ...] | None = None
    variants: tuple[str, ...] = ()
    protocols: tuple[ProtocolSpec, ...] = ()


@dataclass(frozen=True)
class Dims:
    """Dimensions of a system: states n_x, inputs n_u, residual state indices (sorted) and
    their count n_r, the uncertainty model's latent dimension n_w, the plant's noise
    dimension, the tracked state indices (in the reference's order)."""

    n_x: int
    n_u: int
    residual: tuple[int, ...]
    n_r: int
    n_w: int
    noise_dim: int
    tracked: tuple[int, ...]


# --- validation helpers -------------------------------------------------------------------------


class _Checker:
    """Raises SystemFileError "WHERE: KEY: problem"."""

    def __init__(self, source: Path | None) -> None:
        self.where = str(source) if source is not None else "<system>"

    def fail(self, key: str, problem: str) -> SystemFileError:
        return SystemFileError(_one_line(f"{self.where}: {key}: {problem}"))

    def string(self, value: Any, key: str, empty: bool = False) -> str:
        if not isinstance(value, str):
            raise self.fail(key, f"expected a string, got {_show(value)}")
        if not empty and not value.strip():
            raise self.fail(key, "must not be empty")
        return value

    def name(self, value: Any, key: str) -> str:
        s = self.string(value, key)
        if not _NAME.match(s):
            raise self.fail(key, f"{s!r} is not a name (letters, digits, _; not a digit first)")
        return s

    def number(self, value: Any, key: str) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
            raise self.fail(key, f"expected a number, got {_show(value)}")
        v = float(value)
        if not math.isfinite(v):
            raise self.fail(key, f"must be finite, got {v}")
        return v

    def integer(self, value: Any, key: str, minimum: int) -> int:
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise self.fail(key, f"expected an integer, got {_show(value)}")
        if value < minimum:
            raise self.fail(key, f"must be >= {minimum}, got {value}")
        return int(value)

    def boolean(self, value: Any, key: str) -> bool:
        if not isinstance(value, bool | np.bool_):
            raise self.fail(key, f"expected true or false, got {_show(value)}")
        return bool(value)

    def eps(self, value: Any, key: str) -> float:
        v = self.number(value, key)
        if not 0.0 < v <= 1.0:
            raise self.fail(key, f"must be in (0, 1], got {v}")
        return v

    def matrix(self, value: Any, n: int, key: str, definite: bool) -> F64:
        """(n, n) symmetric PSD (PD with `definite`) from a diagonal list or a full matrix."""
        rows = value
        if isinstance(value, np.ndarray):
            rows = value.tolist()
        if not isinstance(rows, list | tuple) or not rows:
            raise self.fail(key, f"expected a list of {n} numbers or a {n}x{n} matrix")
        if all(isinstance(r, list | tuple) for r in rows):
            if len(rows) != n or any(len(r) != n for r in rows):
                shape = f"{len(rows)} rows of lengths {[len(r) for r in rows]}"
                raise self.fail(key, f"expected {n} numbers or a {n}x{n} matrix, got {shape}")
            a = np.array(
                [[self.number(v, f"{key}[{i}][{j}]") for j, v in enumerate(r)]
                 for i, r in enumerate(rows)]
            )
        else:
            if len(rows) != n:
                raise self.fail(key, f"expected {n} numbers (one per entry) or a {n}x{n} "
                                f"matrix, got {len(rows)} numbers")
            a = np.diag([self.number(v, f"{key}[{i}]") for i, v in enumerate(rows)])
        scale = max(1.0, float(np.abs(a).max()))
        if not np.allclose(a, a.T, rtol=0.0, atol=1e-12 * scale):
            raise self.fail(key, "not symmetric")
        ev = np.linalg.eigvalsh(a)
        tol = 1e-12 * max(1.0, float(np.abs(ev).max()))
        if definite and ev.min() <= tol:
            raise self.fail(key, f"must be positive definite (smallest eigenvalue {ev.min():.3g})")
        if ev.min() < -tol:
            raise self.fail(
                key, f"must be positive semidefinite (smallest eigenvalue {ev.min():.3g})"
            )
        return _frozen(a)


def _show(value: Any) -> str:
    text = repr(value)
    if len(text) > 60:
        text = text[:57] + "..."
    return f"{type(value).__name__} {text}"


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _frozen(a: Any) -> F64:
    arr = np.array(a, dtype=np.float64)
    arr.flags.writeable = False
    return arr


# --- the system -------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class System:
    """A controlled system (see the module doc and docs/systems.md).

    Validated at construction (SystemFileError naming the key and `source`). `q`, `q_t`
    (n_x, n_x) and `r` (n_u, n_u) are cost weights in normalised units, symmetric, q and q_t
    PSD, r positive definite; they may be given as diagonals (stored as full read-only
    float64 matrices); `q_t` None means q. Two systems are equal when their `to_dict()` are
    (the `source` is not part of a system's identity).
    """

    name: str
    version: str
    plant: str
    noise_dim: int
    states: tuple[StateSpec, ...]
    inputs: tuple[InputSpec, ...]
    reference: ReferenceSpec
    q: Any
    r: Any
    q_t: Any = None
    horizon: int = 4
    latent_dim: int = 2
    chance_eps: float = 0.95
    normalisation: str = "zscore"
    solver: Mapping[str, Any] = field(default_factory=dict)
    failure: FailureSpec | None = None
    metrics: tuple[MetricSpec, ...] = ()
    campaign: CampaignSpec = field(default_factory=CampaignSpec)
    paper: PaperSpec = field(default_factory=PaperSpec)
    source: Path | None = None

    # -- validation --------------------------------------------------------------------------

    def __post_init__(self) -> None:
        # absolute, so that a relative plant path does not depend on the working folder later
        src = None if self.source is None else Path(self.source).absolute()
        c = _Checker(src)
        put = object.__setattr__
        put(self, "source", src)
        put(self, "name", c.string(self.name, "name"))
        put(self, "version", c.string(self.version, "version"))
        plant = c.string(self.plant, "plant")
        target, sep, cls = plant.rpartition(":")
        if not sep or not target.strip() or not cls.strip():
            raise c.fail("plant", f"{plant!r}: expected 'package.module:Class' or "
                         "'path/to/file.py:Class'")
        put(self, "plant", plant)
        put(self, "noise_dim", c.integer(self.noise_dim, "noise_dim", 1))
        put(self, "horizon", c.integer(self.horizon, "horizon", 2))
        put(self, "latent_dim", c.integer(self.latent_dim, "latent_dim", 1))
        put(self, "chance_eps", c.eps(self.chance_eps, "chance_eps"))
        norm = c.string(self.normalisation, "normalisation")
        if norm not in NORMALISATIONS:
            raise c.fail("normalisation", f"must be one of {', '.join(NORMALISATIONS)}, "
                         f"got {norm!r}")

        states = self._states(c)
        inputs = self._inputs(c)
        put(self, "states", states)
        put(self, "inputs", inputs)
        seen: dict[str, str] = {}
        for kind, specs in (("state", states), ("input", inputs)):
            for i, s in enumerate(specs):
                if s.name in seen:
                    raise c.fail(f"{kind}[{i}].name", f"duplicate name {s.name!r} "
                                 f"(already a {seen[s.name]})")
                seen[s.name] = kind
        if not any(s.residual for s in states):
            raise c.fail("state.residual", "no state has residual = true (the learned "
                         "residual must act on at least one state)")
        by_name = {s.name: s for s in states}
        put(self, "reference", self._reference(c, by_name))

        n_x, n_u = len(states), len(inputs)
        put(self, "q", c.matrix(self.q, n_x, "weights.q", definite=False))
        put(self, "r", c.matrix(self.r, n_u, "weights.r", definite=True))
        q_t = self.q if self.q_t is None else self.q_t
        put(self, "q_t", c.matrix(q_t, n_x, "weights.q_t", definite=False))

        if not isinstance(self.solver, Mapping):
            raise c.fail("solver", f"expected a table of options, got {_show(self.solver)}")
        solver: dict[str, Any] = {}
        for k, v in self.solver.items():
            if not isinstance(k, str) or not k:
                raise c.fail("solver", f"option names must be non-empty strings, got {k!r}")
            if isinstance(v, float) and not math.isfinite(v):
                raise c.fail(f"solver.{k}", f"must be finite, got {v}")
            if not isinstance(v, str | bool | int | float):
                raise c.fail(f"solver.{k}", f"expected a string, number or boolean, got "
                             f"{_show(v)}")
            solver[k] = v
        put(self, "solver", MappingProxyType(dict(sorted(solver.items()))))

        put(self, "failure", self._failure(c, by_name, seen))
        put(self, "metrics", self._metrics(c, by_name, seen))
        put(self, "campaign", self._campaign(c, by_name))
        put(self, "paper", self._paper(c, by_name))

        # the arrays of the properties, made once (read-only)
        put(self, "_x_low", _frozen([s.low for s in states]))
        put(self, "_x_high", _frozen([s.high for s in states]))
        put(self, "_u_low", _frozen([s.low for s in inputs]))
        put(self, "_u_high", _frozen([s.high for s in inputs]))
        put(self, "_safe", _frozen([s.safe for s in inputs]))

    def _states(self, c: _Checker) -> tuple[StateSpec, ...]:
        if not isinstance(self.states, list | tuple) or not self.states:
            raise c.fail("state", "give at least one [[state]]")
        out = []
        for i, s in enumerate(self.states):
            k = f"state[{i}]"
            if not isinstance(s, StateSpec):
                raise c.fail(k, f"expected a StateSpec, got {_show(s)}")
            low, high = c.number(s.low, f"{k}.low"), c.number(s.high, f"{k}.high")
            if not low < high:
                raise c.fail(f"{k}.high", f"empty box: low {low} is not below high {high}")
            eps = None if s.chance_eps is None else c.eps(s.chance_eps, f"{k}.chance_eps")
            out.append(StateSpec(
                name=c.name(s.name, f"{k}.name"), unit=c.string(s.unit, f"{k}.unit", empty=True),
                low=low, high=high, residual=c.boolean(s.residual, f"{k}.residual"),
                label=c.string(s.label, f"{k}.label", empty=True), chance_eps=eps,
            ))
        return tuple(out)

    def _inputs(self, c: _Checker) -> tuple[InputSpec, ...]:
        if not isinstance(self.inputs, list | tuple) or not self.inputs:
            raise c.fail("input", "give at least one [[input]]")
        out = []
        for i, s in enumerate(self.inputs):
            k = f"input[{i}]"
            if not isinstance(s, InputSpec):
                raise c.fail(k, f"expected an InputSpec, got {_show(s)}")
            low, high = c.number(s.low, f"{k}.low"), c.number(s.high, f"{k}.high")
            if not low < high:
                raise c.fail(f"{k}.high", f"empty box: low {low} is not below high {high}")
            safe = c.number(s.safe, f"{k}.safe")
            if not low <= safe <= high:
                raise c.fail(f"{k}.safe", f"{safe} is outside the input's box [{low}, {high}]")
            out.append(InputSpec(
                name=c.name(s.name, f"{k}.name"), unit=c.string(s.unit, f"{k}.unit", empty=True),
                low=low, high=high, safe=safe, label=c.string(s.label, f"{k}.label", empty=True),
            ))
        return tuple(out)

    def _reference(self, c: _Checker, by_name: dict[str, StateSpec]) -> ReferenceSpec:
        ref = self.reference
        if not isinstance(ref, ReferenceSpec):
            raise c.fail("reference", f"expected a ReferenceSpec, got {_show(ref)}")
        if not isinstance(ref.tracked, list | tuple) or not ref.tracked:
            raise c.fail("reference.tracked", "give at least one tracked state")
        tracked = tuple(c.string(t, f"reference.tracked[{i}]") for i, t in enumerate(ref.tracked))
        for i, t in enumerate(tracked):
            if t not in by_name:
                raise c.fail(f"reference.tracked[{i}]", f"{t!r} is not a state (states: "
                             f"{', '.join(by_name)})")
        if len(set(tracked)) != len(tracked):
            raise c.fail("reference.tracked", f"a state is listed twice in {list(tracked)}")
        rows = self._schedule(c, ref.schedule, "reference.schedule", tracked, by_name)
        start = ref.start
        if isinstance(start, str):
            if start not in START_POLICIES:
                raise c.fail("reference.start", f"expected 'trim', 'safe' or {len(by_name)} "
                             f"state values, got {start!r}")
        elif isinstance(start, list | tuple | np.ndarray):
            start = tuple(c.number(v, f"reference.start[{i}]") for i, v in enumerate(start))
            if len(start) != len(by_name):
                raise c.fail("reference.start", f"{len(start)} values for {len(by_name)} states")
            for v, s in zip(start, by_name.values(), strict=True):
                if not s.low <= v <= s.high:
                    raise c.fail("reference.start", f"start {v} of {s.name!r} is outside its "
                                 f"box [{s.low}, {s.high}]")
        else:
            raise c.fail("reference.start", f"expected 'trim', 'safe' or state values, got "
                         f"{_show(start)}")
        return ReferenceSpec(tracked=tracked, schedule=rows, start=start)

    @staticmethod
    def _schedule(c: _Checker, schedule: Any, key: str, tracked: tuple[str, ...],
                  by_name: dict[str, StateSpec]) -> tuple[tuple[int, tuple[float, ...]], ...]:
        """Validated schedule rows (first cycle, one value per tracked state)."""
        if not isinstance(schedule, list | tuple) or not schedule:
            raise c.fail(key, "give at least one row [first cycle, values...]")
        rows: list[tuple[int, tuple[float, ...]]] = []
        for i, row in enumerate(schedule):
            k = f"{key}[{i}]"
            if not isinstance(row, list | tuple) or len(row) != 2:
                raise c.fail(k, f"expected (first cycle, values), got {_show(row)}")
            first, values = row
            first = c.integer(first, f"{k}[0]", 0)
            if not isinstance(values, list | tuple) or len(values) != len(tracked):
                n = len(values) if isinstance(values, list | tuple) else 1
                raise c.fail(k, f"{n} values for {len(tracked)} tracked states "
                             f"({', '.join(tracked)})")
            vals = []
            for j, (t, v) in enumerate(zip(tracked, values, strict=True)):
                v = c.number(v, f"{k}[{j + 1}]")
                s = by_name[t]
                if not s.low <= v <= s.high:
                    raise c.fail(f"{k}[{j + 1}]", f"reference {v} of {t!r} is outside its "
                                 f"box [{s.low}, {s.high}]")
                vals.append(v)
            if i == 0 and first != 0:
                raise c.fail(f"{k}[0]", f"the schedule must start at cycle 0, got {first}")
            if i > 0 and first <= rows[-1][0]:
                raise c.fail(f"{k}[0]", f"first cycles must increase strictly ({first} after "
                             f"{rows[-1][0]})")
            rows.append((first, tuple(vals)))
        return tuple(rows)

    def _paper(self, c: _Checker, by_name: dict[str, StateSpec]) -> PaperSpec:
        pp = self.paper
        if not isinstance(pp, PaperSpec):
            raise c.fail("paper", f"expected a PaperSpec, got {_show(pp)}")

        def opt_int(v: Any, key: str, minimum: int) -> int | None:
            return None if v is None else c.integer(v, f"paper.{key}", minimum)

        def strings(v: Any, key: str) -> tuple[str, ...]:
            if not isinstance(v, list | tuple):
                raise c.fail(f"paper.{key}", f"expected a list of strings, got {_show(v)}")
            out = tuple(c.string(x, f"paper.{key}[{i}]") for i, x in enumerate(v))
            if len(set(out)) != len(out):
                raise c.fail(f"paper.{key}", f"an entry is listed twice in {list(out)}")
            return out

        protocols: list[ProtocolSpec] = []
        if not isinstance(pp.protocols, list | tuple):
            raise c.fail("paper.protocol", f"expected [[paper.protocol]] tables, got "
                         f"{_show(pp.protocols)}")
        for i, pr in enumerate(pp.protocols):
            k = f"paper.protocol[{i}]"
            if not isinstance(pr, ProtocolSpec):
                raise c.fail(k, f"expected a ProtocolSpec, got {_show(pr)}")
            name = c.name(pr.name, f"{k}.name")
            if any(o.name == name for o in protocols):
                raise c.fail(f"{k}.name", f"a second protocol named {name!r}")
            cycles = c.integer(pr.cycles, f"{k}.cycles", 2)
            rows = self._schedule(c, pr.schedule, f"{k}.schedule", self.reference.tracked,
                                  by_name)
            if rows[-1][0] >= cycles:
                raise c.fail(f"{k}.schedule", f"row at cycle {rows[-1][0]} is past the "
                             f"protocol's {cycles} cycles")
            runs = None if pr.runs is None else c.integer(pr.runs, f"{k}.runs", 1)
            protocols.append(ProtocolSpec(name=name, cycles=cycles, schedule=rows, runs=runs))
        return PaperSpec(
            data_cycles=opt_int(pp.data_cycles, "data_cycles", 100),
            runs=opt_int(pp.runs, "runs", 1),
            cycles=opt_int(pp.cycles, "cycles", 2),
            ablation_runs=opt_int(pp.ablation_runs, "ablation_runs", 1),
            controllers=None if pp.controllers is None else strings(pp.controllers,
                                                                    "controllers"),
            variants=strings(pp.variants, "variants"),
            protocols=tuple(protocols),
        )

    def _failure(
        self, c: _Checker, by_name: dict[str, StateSpec], seen: dict[str, str]
    ) -> FailureSpec | None:
        f = self.failure
        if f is None:
            return None
        if not isinstance(f, FailureSpec):
            raise c.fail("failure", f"expected a FailureSpec, got {_show(f)}")
        name = c.name(f.name, "failure.name")
        if name in seen:
            raise c.fail("failure.name", f"{name!r} is already a {seen[name]}")
        state = c.string(f.state, "failure.state")
        if state not in by_name:
            raise c.fail("failure.state", f"{state!r} is not a state (states: "
                         f"{', '.join(by_name)})")
        below = None if f.below is None else c.number(f.below, "failure.below")
        above = None if f.above is None else c.number(f.above, "failure.above")
        if below is None and above is None:
            raise c.fail("failure", "give below or above (the rule on the next state)")
        count = c.string(f.count_metric, "failure.count_metric", empty=True) or name + "s"
        return FailureSpec(name=name, state=state, below=below, above=above, count_metric=count)

    def _metrics(
        self, c: _Checker, by_name: dict[str, StateSpec], seen: dict[str, str]
    ) -> tuple[MetricSpec, ...]:
        if not isinstance(self.metrics, list | tuple):
            raise c.fail("metric", f"expected a list of metrics, got {_show(self.metrics)}")
        out: list[MetricSpec] = []
        names = {self.failure.count_metric} if isinstance(self.failure, FailureSpec) else set()
        names.discard("")
        for i, m in enumerate(self.metrics):
            k = f"metric[{i}]"
            if not isinstance(m, MetricSpec):
                raise c.fail(k, f"expected a MetricSpec, got {_show(m)}")
            name = c.name(m.name, f"{k}.name")
            if name in names:
                raise c.fail(f"{k}.name", f"duplicate metric name {name!r}")
            names.add(name)
            kind = c.string(m.kind, f"{k}.kind")
            if kind not in METRIC_KINDS:
                raise c.fail(f"{k}.kind", f"must be one of {', '.join(METRIC_KINDS)}, got "
                             f"{kind!r}")
            if kind not in STATE_METRIC_KINDS:
                given_keys = (("state", m.state != ""), ("threshold", m.threshold is not None))
                for key, given in given_keys:
                    if given:
                        raise c.fail(f"{k}.{key}", f"a metric of kind {kind!r} takes no {key}")
                out.append(MetricSpec(name=name, kind=kind))
                continue
            if m.state == "":
                raise c.fail(f"{k}.state", f"missing key (a {kind} metric needs a state)")
            if m.threshold is None:
                raise c.fail(f"{k}.threshold", f"missing key (a {kind} metric needs a "
                             "threshold)")
            state = c.string(m.state, f"{k}.state")
            if state not in by_name:
                raise c.fail(f"{k}.state", f"{state!r} is not a state (states: "
                             f"{', '.join(by_name)})")
            out.append(MetricSpec(name=name, kind=kind, state=state,
                                  threshold=c.number(m.threshold, f"{k}.threshold")))
        return tuple(out)

    def _campaign(self, c: _Checker, by_name: dict[str, StateSpec]) -> CampaignSpec:
        cp = self.campaign
        if not isinstance(cp, CampaignSpec):
            raise c.fail("campaign", f"expected a CampaignSpec, got {_show(cp)}")
        hold_min = c.integer(cp.hold_min, "campaign.hold_min", 1)
        hold_max = c.integer(cp.hold_max, "campaign.hold_max", 1)
        if hold_max < hold_min:
            raise c.fail("campaign.hold_max", f"{hold_max} is below hold_min {hold_min}")
        safety = c.integer(cp.safety_cycles, "campaign.safety_cycles", 1)

        def names(value: Any, key: str) -> tuple[str, ...]:
            if not isinstance(value, list | tuple):
                raise c.fail(key, f"expected a list of state names, got {_show(value)}")
            out = tuple(c.string(v, f"{key}[{i}]") for i, v in enumerate(value))
            for i, v in enumerate(out):
                if v not in by_name:
                    raise c.fail(f"{key}[{i}]", f"{v!r} is not a state (states: "
                                 f"{', '.join(by_name)})")
            return out

        if not isinstance(cp.triggers, list | tuple):
            raise c.fail("campaign.triggers", f"expected a list of triggers, got "
                         f"{_show(cp.triggers)}")
        triggers: list[TriggerSpec] = []
        for i, t in enumerate(cp.triggers):
            k = f"campaign.triggers[{i}]"
            if not isinstance(t, TriggerSpec):
                raise c.fail(k, f"expected a TriggerSpec, got {_show(t)}")
            state = c.string(t.state, f"{k}.state")
            if state not in by_name:
                raise c.fail(f"{k}.state", f"{state!r} is not a state (states: "
                             f"{', '.join(by_name)})")
            if any(o.state == state for o in triggers):
                raise c.fail(f"{k}.state", f"a second trigger on {state!r} (give below and "
                             "above in one trigger)")
            below = None if t.below is None else c.number(t.below, f"{k}.below")
            above = None if t.above is None else c.number(t.above, f"{k}.above")
            if below is None and above is None:
                raise c.fail(k, "give below or above (the rule on the next state)")
            if below is not None and above is not None and not below < above:
                raise c.fail(f"{k}.above", f"{above} is not above below {below}")
            triggers.append(TriggerSpec(state=state, below=below, above=above))

        states = names(cp.operating_states, "campaign.operating_states")
        if len(set(states)) != len(states):
            raise c.fail("campaign.operating_states", f"a state is listed twice in "
                         f"{list(states)}")
        tol = cp.operating_tolerance
        if not isinstance(tol, list | tuple) or len(tol) != len(states):
            n = len(tol) if isinstance(tol, list | tuple) else _show(tol)
            raise c.fail("campaign.operating_tolerance", f"expected {len(states)} numbers "
                         f"(one per operating state), got {n}")
        tols = tuple(c.number(v, f"campaign.operating_tolerance[{i}]") for i, v in enumerate(tol))
        for i, v in enumerate(tols):
            if v <= 0.0:
                raise c.fail(f"campaign.operating_tolerance[{i}]", f"must be positive, got {v}")
        pts = cp.operating_points
        if not isinstance(pts, list | tuple):
            raise c.fail("campaign.operating_points", f"expected a list of points, got "
                         f"{_show(pts)}")
        if bool(states) != bool(pts):
            raise c.fail("campaign.operating_points", "give operating_points together with "
                         "operating_states and operating_tolerance")
        points = []
        for i, row in enumerate(pts):
            k = f"campaign.operating_points[{i}]"
            if not isinstance(row, list | tuple) or len(row) != len(states):
                raise c.fail(k, f"expected {len(states)} values ({', '.join(states)}), got "
                             f"{_show(row)}")
            points.append(tuple(c.number(v, f"{k}[{j}]") for j, v in enumerate(row)))
        return CampaignSpec(hold_min=hold_min, hold_max=hold_max, safety_cycles=safety,
                            triggers=tuple(triggers), operating_states=states,
                            operating_tolerance=tols, operating_points=tuple(points))

    # -- derived -----------------------------------------------------------------------------

    @property
    def dims(self) -> Dims:
        names = self.state_names
        residual = tuple(i for i, s in enumerate(self.states) if s.residual)
        return Dims(
            n_x=len(self.states), n_u=len(self.inputs), residual=residual, n_r=len(residual),
            n_w=self.latent_dim, noise_dim=self.noise_dim,
            tracked=tuple(names.index(t) for t in self.reference.tracked),
        )

    @property
    def state_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.states)

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.inputs)

    @property
    def state_units(self) -> tuple[str, ...]:
        return tuple(s.unit for s in self.states)

    @property
    def input_units(self) -> tuple[str, ...]:
        return tuple(s.unit for s in self.inputs)

    @property
    def state_labels(self) -> tuple[str, ...]:
        return tuple(s.label or s.name for s in self.states)

    @property
    def input_labels(self) -> tuple[str, ...]:
        return tuple(s.label or s.name for s in self.inputs)

    @property
    def x_low(self) -> F64:
        """State box lower bounds (n_x,), read-only."""
        return self._x_low  # type: ignore[attr-defined,no-any-return]

    @property
    def x_high(self) -> F64:
        return self._x_high  # type: ignore[attr-defined,no-any-return]

    @property
    def u_low(self) -> F64:
        """Input box lower bounds (n_u,), read-only."""
        return self._u_low  # type: ignore[attr-defined,no-any-return]

    @property
    def u_high(self) -> F64:
        return self._u_high  # type: ignore[attr-defined,no-any-return]

    @property
    def safe_input(self) -> F64:
        """The safe input (n_u,), read-only."""
        return self._safe  # type: ignore[attr-defined,no-any-return]

    @property
    def state_eps(self) -> tuple[float, ...]:
        """Cantelli level of every state (its own or the system's `chance_eps`)."""
        return tuple(self.chance_eps if s.chance_eps is None else s.chance_eps
                     for s in self.states)

    def state_index(self, name: str) -> int:
        """Index of the state `name`; ValueError naming the states if there is none."""
        try:
            return self.state_names.index(name)
        except ValueError:
            raise ValueError(f"{name!r} is not a state of {self.name} (states: "
                             f"{', '.join(self.state_names)})") from None

    def input_index(self, name: str) -> int:
        """Index of the input `name`; ValueError naming the inputs if there is none."""
        try:
            return self.input_names.index(name)
        except ValueError:
            raise ValueError(f"{name!r} is not an input of {self.name} (inputs: "
                             f"{', '.join(self.input_names)})") from None

    def failure_of(self, x_next: Any) -> bool:
        """The `[failure]` rule on one next state (n_x,) (False without a rule)."""
        f = self.failure
        if f is None:
            return False
        v = float(np.asarray(x_next, dtype=np.float64).reshape(-1)[self.state_index(f.state)])
        return bool((f.below is not None and v < f.below) or (f.above is not None and v > f.above))

    def failure_mask(self, x: Any) -> np.ndarray:
        """(n,) bool: the `[failure]` rule on the states x (n, n_x) (all False without a
        rule); the vectorised `failure_of`, the same strict comparisons."""
        x = np.asarray(x, dtype=np.float64)
        out = np.zeros(x.shape[0], dtype=np.bool_)
        f = self.failure
        if f is None:
            return out
        v = x[:, self.state_index(f.state)]
        if f.below is not None:
            out |= v < f.below
        if f.above is not None:
            out |= v > f.above
        return out

    # -- identity ----------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """The system as plain data in the file's layout (lists, floats, strings; no None);
        `from_dict(to_dict())` equals the system."""
        d: dict[str, Any] = {
            "name": self.name, "version": self.version, "plant": self.plant,
            "noise_dim": self.noise_dim, "horizon": self.horizon,
            "latent_dim": self.latent_dim, "chance_eps": self.chance_eps,
            "normalisation": self.normalisation,
            "state": [_drop_none({
                "name": s.name, "unit": s.unit, "low": s.low, "high": s.high,
                "residual": s.residual, "label": s.label, "chance_eps": s.chance_eps,
            }) for s in self.states],
            "input": [{"name": s.name, "unit": s.unit, "low": s.low, "high": s.high,
                       "safe": s.safe, "label": s.label} for s in self.inputs],
            "reference": {
                "tracked": list(self.reference.tracked),
                "schedule": [[c, *v] for c, v in self.reference.schedule],
                "start": (self.reference.start if isinstance(self.reference.start, str)
                          else list(self.reference.start)),
            },
            "weights": {"q": _weight(self.q), "r": _weight(self.r), "q_t": _weight(self.q_t)},
        }
        if self.failure is not None:
            f = self.failure
            d["failure"] = _drop_none({"name": f.name, "state": f.state, "below": f.below,
                                       "above": f.above, "count_metric": f.count_metric})
        if self.metrics:
            d["metric"] = [_drop_none({"name": m.name, "kind": m.kind, "state": m.state or None,
                                       "threshold": m.threshold}) for m in self.metrics]
        if self.solver:
            d["solver"] = dict(self.solver)
        cp = self.campaign
        if cp != CampaignSpec():  # absent from a file that has no [campaign] table
            d["campaign"] = {
                "hold_min": cp.hold_min, "hold_max": cp.hold_max,
                "safety_cycles": cp.safety_cycles,
                "triggers": [_drop_none({"state": t.state, "below": t.below, "above": t.above})
                             for t in cp.triggers],
                "operating_states": list(cp.operating_states),
                "operating_tolerance": list(cp.operating_tolerance),
                "operating_points": [list(p) for p in cp.operating_points],
            }
        pp = self.paper
        if pp != PaperSpec():  # absent from a file that has no [paper] table
            d["paper"] = _drop_none({
                "data_cycles": pp.data_cycles, "runs": pp.runs, "cycles": pp.cycles,
                "ablation_runs": pp.ablation_runs,
                "controllers": None if pp.controllers is None else list(pp.controllers),
                "variants": list(pp.variants) or None,
                "protocol": [_drop_none({"name": r.name, "cycles": r.cycles, "runs": r.runs,
                                         "schedule": [[f, *v] for f, v in r.schedule]})
                             for r in pp.protocols] or None,
            })
        return d

    def model_key(self) -> dict[str, Any]:
        """What trained models depend on: the states and inputs (names, units, boxes,
        residual flags), the noise and latent dimensions, the normalisation. Models of one
        system serve another with the same key (e.g. the same plant with its noise held per
        run, or other weights or horizon)."""
        d = self.to_dict()
        return {"state": [{k: v for k, v in s.items() if k in ("name", "unit", "low", "high",
                                                                "residual")}
                          for s in d["state"]],
                "input": [{k: v for k, v in s.items() if k in ("name", "unit", "low", "high")}
                          for s in d["input"]],
                "noise_dim": self.noise_dim, "latent_dim": self.latent_dim,
                "normalisation": self.normalisation}

    def digest(self) -> str:
        """sha256 of the canonical JSON of `to_dict()` (the source file is not part of it)."""
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, System):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    def __hash__(self) -> int:
        return hash(self.digest())

    def __reduce__(self) -> tuple[Any, ...]:
        # pickles as its data (the solver options are a read-only mapping proxy, which does
        # not pickle); unpickling validates again
        return (_from_dict_at, (self.to_dict(), self.source))

    def __repr__(self) -> str:
        d = self.dims
        where = f", source={str(self.source)!r}" if self.source is not None else ""
        return (f"System(name={self.name!r}, version={self.version!r}, n_x={d.n_x}, "
                f"n_u={d.n_u}, plant={self.plant!r}{where})")

    # -- files -------------------------------------------------------------------------------

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str | Path | None = None) -> System:
        """A system from the file's layout (the parsed TOML); SystemFileError naming the key
        for an unknown, missing or ill-typed key or a bad value."""
        src = None if source is None else Path(source)
        c = _Checker(src)
        top = _table(c, d, "", _TOP_REQUIRED, _TOP_OPTIONAL)
        states = [StateSpec(**_table(c, s, f"state[{i}]", _STATE_REQUIRED, _STATE_OPTIONAL))
                  for i, s in enumerate(_array_of_tables(c, top["state"], "state"))]
        inputs = [InputSpec(**_table(c, s, f"input[{i}]", _INPUT_REQUIRED, _INPUT_OPTIONAL))
                  for i, s in enumerate(_array_of_tables(c, top["input"], "input"))]
        ref = _table(c, top["reference"], "reference", ("tracked", "schedule"), ("start",))
        tracked = ref["tracked"]
        if not isinstance(tracked, list):
            raise c.fail("reference.tracked", f"expected a list of state names, got "
                         f"{_show(tracked)}")
        sched = ref["schedule"]
        if not isinstance(sched, list):
            raise c.fail("reference.schedule", f"expected a list of rows, got {_show(sched)}")
        rows = []
        for i, row in enumerate(sched):
            if not isinstance(row, list) or not row:
                raise c.fail(f"reference.schedule[{i}]", f"expected [first cycle, "
                             f"{', '.join(map(str, tracked))}], got {_show(row)}")
            rows.append((row[0], tuple(row[1:])))
        reference = ReferenceSpec(tracked=tuple(tracked), schedule=tuple(rows),
                                  start=ref.get("start", "trim"))
        w = _table(c, top["weights"], "weights", ("q", "r"), ("q_t",))
        failure = None
        if "failure" in top:
            failure = FailureSpec(**_table(c, top["failure"], "failure", ("name", "state"),
                                            ("below", "above", "count_metric")))
        metrics = tuple(
            MetricSpec(**_table(c, m, f"metric[{i}]", ("name", "kind"), ("state", "threshold")))
            for i, m in enumerate(_array_of_tables(c, top.get("metric", []), "metric"))
        )
        campaign = CampaignSpec()
        if "campaign" in top:
            cp = _table(c, top["campaign"], "campaign", (), _CAMPAIGN_KEYS)
            trig = cp.get("triggers", [])
            if not isinstance(trig, list):
                raise c.fail("campaign.triggers", f"expected a list of {{state, below|above}} "
                             f"tables, got {_show(trig)}")
            cp["triggers"] = tuple(
                TriggerSpec(**_table(c, t, f"campaign.triggers[{i}]", ("state",),
                                     ("below", "above")))
                for i, t in enumerate(trig)
            )
            campaign = CampaignSpec(**cp)
        paper = PaperSpec()
        if "paper" in top:
            pp = _table(c, top["paper"], "paper", (), _PAPER_KEYS)
            prot = pp.pop("protocol", [])
            rows_of = []
            for i, pr in enumerate(_array_of_tables(c, prot, "paper.protocol")):
                t = _table(c, pr, f"paper.protocol[{i}]", ("name", "cycles", "schedule"),
                           ("runs",))
                sch = t["schedule"]
                if not isinstance(sch, list) or not all(isinstance(r, list) and r for r in sch):
                    raise c.fail(f"paper.protocol[{i}].schedule", f"expected rows [first "
                                 f"cycle, values...], got {_show(sch)}")
                rows_of.append(ProtocolSpec(name=t["name"], cycles=t["cycles"],
                                            schedule=tuple((r[0], tuple(r[1:])) for r in sch),
                                            runs=t.get("runs")))
            paper = PaperSpec(**pp, protocols=tuple(rows_of))
        solver = top.get("solver", {})
        if not isinstance(solver, Mapping):
            raise c.fail("solver", f"expected a table of options, got {_show(solver)}")
        scalars = {k: top[k] for k in ("name", "version", "plant", "noise_dim", "horizon",
                                       "latent_dim", "chance_eps", "normalisation") if k in top}
        return cls(
            **scalars, states=tuple(states), inputs=tuple(inputs), reference=reference,
            q=w["q"], r=w["r"], q_t=w.get("q_t"), solver=dict(solver), failure=failure,
            metrics=metrics, campaign=campaign, paper=paper, source=src,
        )

    @classmethod
    def from_file(cls, path: str | Path) -> System:
        """Read a system file (TOML); SystemFileError naming the file (and the key or the
        line) for a missing or unreadable file, a syntax error or any bad key."""
        p = Path(path).absolute()
        try:
            data = p.read_bytes()
        except FileNotFoundError:
            raise SystemFileError(f"{p}: no such system file") from None
        except OSError as exc:
            raise SystemFileError(_one_line(f"{p}: cannot read the system file ({exc})")) from None
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise SystemFileError(f"{p}: not a UTF-8 text file ({exc.reason} at byte "
                                  f"{exc.start})") from None
        try:
            d = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise SystemFileError(_one_line(f"{p}: TOML syntax error: {exc}")) from None
        return cls.from_dict(d, source=p)

    def to_file(self, path: str | Path) -> Path:
        """Write the system as TOML to `path` (the parent folder must exist); returns it.
        `System.from_file(path)` equals this system."""
        p = Path(path)
        p.write_text(to_toml(self.to_dict()), encoding="utf-8")
        return p

    # -- the plant ---------------------------------------------------------------------------

    def plant_path(self) -> tuple[str, str, Path | None]:
        """(module or file, class name, resolved file or None) of `plant`. A target ending in
        ".py" or holding a path separator is a file, relative to the system file's folder."""
        target, _, cls_name = self.plant.rpartition(":")
        if target.endswith(".py") or "/" in target or "\\" in target:
            f = Path(target)
            if not f.is_absolute():
                base = self.source.parent if self.source is not None else Path.cwd()
                f = base / f
            return target, cls_name, f
        return target, cls_name, None

    def make_plant(self) -> Plant:
        """Import the plant class, instantiate it with no arguments and check it: it has
        `step`, and a probe step at the box centre with the safe input and zero noise (and
        `mean` there, `steady_state` of the safe input, if it has them) returns finite
        (n_x,) values. SystemFileError naming the plant string and the file otherwise."""
        c = _Checker(self.source)
        target, cls_name, file = self.plant_path()

        def bad(problem: str) -> SystemFileError:
            return c.fail("plant", f"{self.plant!r}: {problem}")

        if file is not None:
            module = _import_file(file, bad)
        else:
            try:
                module = importlib.import_module(target)
            except ModuleNotFoundError as exc:
                raise bad(f"module not found ({exc})") from None
            except Exception as exc:
                raise bad(f"importing {target} raised {type(exc).__name__}: {exc}") from None
        cls = getattr(module, cls_name, None)
        if cls is None:
            raise bad(f"no class {cls_name} in {target}")
        if not callable(cls):
            raise bad(f"{cls_name} is not a class (a {type(cls).__name__})")
        try:
            plant = cls()
        except Exception as exc:
            raise bad(f"{cls_name}() cannot be instantiated with no arguments "
                      f"({type(exc).__name__}: {exc})") from None
        if not callable(getattr(plant, "step", None)):
            raise bad(f"{cls_name} has no step(x, u, w) method")
        n_x = len(self.states)
        x = (self.x_low + self.x_high) / 2.0
        u = np.array(self.safe_input)
        probes: list[tuple[str, Any]] = [
            ("step(x, u, w)", lambda: plant.step(x.copy(), u.copy(), np.zeros(self.noise_dim)))
        ]
        if callable(getattr(plant, "mean", None)):
            probes.append(("mean(x, u)", lambda: plant.mean(x.copy(), u.copy())))
        if callable(getattr(plant, "steady_state", None)):
            probes.append(("steady_state(u)", lambda: plant.steady_state(u.copy())))
        for what, call in probes:
            try:
                out = np.asarray(call(), dtype=np.float64)
            except Exception as exc:
                raise bad(f"the probe {what} at the box centre and the safe input raised "
                          f"{type(exc).__name__}: {exc}") from None
            if out.shape != (n_x,):
                raise bad(f"the probe {what} returned shape {out.shape}, expected ({n_x},)")
            if not np.all(np.isfinite(out)):
                raise bad(f"the probe {what} returned non-finite values {out.tolist()}")
        return plant  # type: ignore[no-any-return]


def _from_dict_at(d: Mapping[str, Any], source: Path | None) -> System:
    return System.from_dict(d, source=source)


def _import_file(file: Path, bad: Any) -> Any:
    """Import a plant module from a file, once per resolved path (kept in sys.modules so
    that its classes pickle and a second import returns the same module)."""
    try:
        resolved = file.resolve(strict=True)
    except (OSError, RuntimeError):
        raise bad(f"no such file {file}") from None
    if not resolved.is_file():
        raise bad(f"{file} is not a file")
    mod_name = "gemsmpc_user_plant_" + hashlib.sha256(str(resolved).encode()).hexdigest()[:16]
    if mod_name in sys.modules:
        return sys.modules[mod_name]
    spec = importlib.util.spec_from_file_location(mod_name, resolved)
    if spec is None or spec.loader is None:
        raise bad(f"{file} cannot be imported as a Python module")
    module = importlib.util.module_from_spec(spec)
    sys.modules[mod_name] = module
    try:
        spec.loader.exec_module(module)
    except Exception as exc:
        del sys.modules[mod_name]
        raise bad(f"importing {file} raised {type(exc).__name__}: {exc}") from None
    return module


# --- the file layout --------------------------------------------------------------------------

_TOP_REQUIRED = ("name", "version", "plant", "noise_dim", "state", "input", "reference",
                 "weights")
_TOP_OPTIONAL = ("horizon", "latent_dim", "chance_eps", "normalisation", "failure", "metric",
                 "solver", "campaign", "paper")
_PAPER_KEYS = ("data_cycles", "runs", "cycles", "ablation_runs", "controllers", "variants",
               "protocol")
_CAMPAIGN_KEYS = ("hold_min", "hold_max", "safety_cycles", "triggers", "operating_states",
                  "operating_tolerance", "operating_points")
_STATE_REQUIRED = ("name", "unit", "low", "high")
_STATE_OPTIONAL = ("residual", "label", "chance_eps")
_INPUT_REQUIRED = ("name", "unit", "low", "high", "safe")
_INPUT_OPTIONAL = ("label",)


def _table(
    c: _Checker, d: Any, where: str, required: tuple[str, ...], optional: tuple[str, ...]
) -> dict[str, Any]:
    """`d` as a table with exactly these keys (the required ones present, no others)."""
    if not isinstance(d, Mapping):
        raise c.fail(where or "file", f"expected a table, got {_show(d)}")
    prefix = f"{where}." if where else ""
    for k in d:
        if k not in required and k not in optional:
            allowed = ", ".join((*required, *optional))
            raise c.fail(f"{prefix}{k}", f"unknown key (allowed: {allowed})")
    for k in required:
        if k not in d:
            raise c.fail(f"{prefix}{k}", "missing key")
    return dict(d)


def _array_of_tables(c: _Checker, value: Any, key: str) -> list[Any]:
    if not isinstance(value, list):
        raise c.fail(key, f"expected [[{key}]] tables, got {_show(value)}")
    return value


def _drop_none(d: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in d.items() if v is not None}


def _weight(a: F64) -> list[Any]:
    """A weight matrix as its diagonal when it is diagonal, else as rows."""
    if np.array_equal(a, np.diag(np.diag(a))):
        return [float(v) for v in np.diag(a)]
    return [[float(v) for v in row] for row in a]


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"TOML: cannot write the non-finite number {v}")
        return repr(v)
    if isinstance(v, str):
        # JSON's escapes are TOML's; DEL must be escaped in TOML, not in JSON
        return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, Mapping):  # an inline table (the campaign's triggers)
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise ValueError(f"TOML: cannot write a {type(v).__name__}")


def _toml_key(k: str) -> str:
    return k if _BARE_KEY.match(k) else _toml_value(k)


def to_toml(d: Mapping[str, Any]) -> str:
    """TOML text of a system's `to_dict()`: scalars and arrays at the top, then one table or
    array of tables per mapping or list of mappings (this schema's two levels only)."""
    head: list[str] = []
    body: list[str] = []
    for k, v in d.items():
        if isinstance(v, Mapping):
            body.append(f"\n[{_toml_key(k)}]")
            body.extend(f"{_toml_key(kk)} = {_toml_value(vv)}" for kk, vv in v.items())
        elif isinstance(v, list) and v and all(isinstance(x, Mapping) for x in v):
            for item in v:
                body.append(f"\n[[{_toml_key(k)}]]")
                body.extend(f"{_toml_key(kk)} = {_toml_value(vv)}" for kk, vv in item.items())
        else:
            head.append(f"{_toml_key(k)} = {_toml_value(v)}")
    return "\n".join(head + body) + "\n"


# --- loading ----------------------------------------------------------------------------------

_SHIPPED: dict[str, System] = {}


def shipped_systems() -> tuple[str, ...]:
    """Names of the shipped systems (the files `systems/NAME.toml` of the package)."""
    return tuple(sorted(p.stem for p in SYSTEMS_DIR.glob("*.toml")))


def load_system(spec: str | Path | System | None = None) -> System:
    """The system `spec`: a System as is; None or "virtual-engine" the shipped engine; the
    name of another shipped system; else the path of a TOML system file. Shipped systems are
    read once per process (a System is immutable).

    # Errors
    SystemFileError (one line naming the file and the key) for a missing or bad file.
    """
    if isinstance(spec, System):
        return spec
    if spec is None:
        spec = "virtual-engine"
    if not isinstance(spec, str | Path):
        raise SystemFileError(f"<system>: expected a system name or file, got {_show(spec)}")
    text = str(spec)
    if isinstance(spec, str) and text in shipped_systems():
        if text not in _SHIPPED:
            _SHIPPED[text] = System.from_file(SYSTEMS_DIR / f"{text}.toml")
        return _SHIPPED[text]
    p = Path(spec)
    if not p.exists() and isinstance(spec, str) and p.suffix == "" and "/" not in text:
        raise SystemFileError(
            f"{text}: neither a shipped system ({', '.join(shipped_systems())}) nor a file"
        )
    return System.from_file(p)

