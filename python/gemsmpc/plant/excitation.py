"""The interface between the excitation campaign and its data-collection designs
(`gemsmpc.plant.designs`): what a design is built from, what it returns, its options."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class DesignContext:
    """What a design is built from: the `system`, the `plant` the campaign steps,
    ``n_cycles`` records, ``safety_cycles``, the campaign's `rng` (after the noise draw),
    the design's checked ``options`` and the first ``models`` (a `Models`, or None)."""

    system: Any
    plant: Any
    n_cycles: int
    safety_cycles: int
    rng: np.random.Generator
    options: Mapping[str, Any] = field(default_factory=dict)
    models: Any = None

    @property
    def segments(self) -> int:
        """Upper bound on the held segments any stream can need: full segments last
        >= hold_min cycles, and each intervention (>= safety_cycles records, then >= 1
        design record) truncates one."""
        n = self.n_cycles
        return n // self.system.campaign.hold_min + n // (self.safety_cycles + 1) + 3

    @property
    def box(self) -> tuple[F64, F64]:
        """(u_low, u_high) (n_u,) float64, the input box in the system's units."""
        return (np.asarray(self.system.u_low, dtype=np.float64),
                np.asarray(self.system.u_high, dtype=np.float64))


class Excitation:
    """The inputs of one campaign under a design.

    `input(k, x)` returns u_k (n_u floats, inside the box) for a record the filter does not
    set, given the state x_k (n_x,); it is called for k in increasing order. `restart()` is
    called when the filter releases. `prior_cycles`: plant cycles spent before this campaign
    that it builds on (a first model's data; None: unknown), counted in the budget.
    `record()`: extra metadata of the design (JSON-able), stored under metadata "design".
    """

    prior_cycles: int | None = 0

    def input(self, k: int, x: F64) -> list[float]:
        raise NotImplementedError

    def restart(self) -> None:
        """The filter released the plant: the next `input` starts afresh."""

    def record(self) -> dict[str, Any]:
        return {}



@dataclass(frozen=True)
class Option:
    """A design option: its `default`, `parse` (text or value -> the checked value;
    ValueError naming the problem) and `help` (with its unit)."""

    default: Any
    parse: Callable[[Any], Any]
    help: str


def number_at_least(minimum: float, integer: bool = False) -> Callable[[Any], Any]:
    """Option parser: a finite number (an integer if `integer`) >= `minimum`."""

    def parse(value: Any) -> Any:
        if isinstance(value, bool):
            raise ValueError(f"must be a number, got {value!r}")
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"must be a number, got {value!r}") from None
        if not np.isfinite(v) or v < minimum:
            raise ValueError(f"must be a finite number >= {minimum:g}, got {value!r}")
        if integer:
            if v != int(v):
                raise ValueError(f"must be an integer, got {value!r}")
            return int(v)
        return v

    return parse
