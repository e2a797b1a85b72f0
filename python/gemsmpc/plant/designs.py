"""Data-collection designs of the excitation campaign (`gemsmpc data --design NAME`).

A design decides the input u_k of every record the safety filter does not set. Everything
else is the campaign's and the same for every design (`gemsmpc.plant.campaign.run_campaign`):
the noise draw w, the plant, the safety filter (a trigger puts the plant at the safe input for
``safety_cycles`` records; the design is told when the filter releases), the records, the
split and the file format. `DESIGNS` is the one home of the designs: adding a design is one
entry there and one `Excitation` class.

aprbs (default)
    Each input j holds a level drawn uniformly (i.i.d.) from its box for a hold length drawn
    uniformly from hold_min..hold_max (the system's `[campaign]`); the inputs switch
    independently; after the filter every input draws a fresh level and hold. Bit-identical
    to the campaign before designs existed.
space-filling
    All inputs switch together; hold lengths as aprbs's (one per segment); the levels of
    successive segments are the successive points of one scrambled Sobol sequence over the
    input box (`scipy.stats.qmc.Sobol`), so every prefix of the campaign covers the box
    evenly. After the filter the next point starts a fresh segment.
space-filling-retreat
    space-filling, but the first segment after the filter releases is pulled halfway toward
    the safe input, u = u_safe + (q − u_safe) / 2 (q the Sobol point), so the plant leaves the
    safe input through the half of the box nearer to it instead of jumping straight back to
    where it may have triggered.
closed-loop
    The system's `nmpc` controller on a first model (`--models`) tracks held reference rows
    with dithered inputs (`gemsmpc.plant.closed_loop_design`).

Randomness: the campaign's ``numpy.random.default_rng(seed)`` draws the noise w first, then
the design draws from the same stream in its documented order (aprbs: levels (m, n_u), holds
(m, n_u)); the noise of cycle k is the same under every design.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from gemsmpc.plant.closed_loop_design import OPTIONS as CLOSED_LOOP_OPTIONS
from gemsmpc.plant.closed_loop_design import ClosedLoop
from gemsmpc.plant.excitation import DesignContext, Excitation, Option, number_at_least

F64 = npt.NDArray[np.float64]

__all__ = ["DEFAULT_DESIGN", "DESIGNS", "NAMES", "Aprbs", "Design", "DesignContext",
           "Excitation", "Option", "SpaceFilling", "check_request", "design_key",
           "design_text", "get_design", "number_at_least", "parse_option_args",
           "resolve_options", "sobol_points"]

#: The default design: the campaign as it was before designs existed.
DEFAULT_DESIGN = "aprbs"


class Aprbs(Excitation):
    """APRBS (module doc): draws levels (m, n_u) then holds (m, n_u) upfront."""

    def __init__(self, ctx: DesignContext) -> None:
        cp = ctx.system.campaign
        n_u = ctx.system.dims.n_u
        lo, hi = ctx.box
        m = ctx.segments
        # Plain Python lists: numpy call overhead per cycle would dominate the loop.
        self._lv = ctx.rng.uniform(lo, hi, size=(m, n_u)).tolist()
        self._hd = ctx.rng.integers(cp.hold_min, cp.hold_max + 1, size=(m, n_u)).tolist()
        self._inputs = range(n_u)
        self._seg = [-1] * n_u
        self._left = [0] * n_u
        self._cur = [0.0] * n_u

    def input(self, k: int, x: F64) -> list[float]:
        for j in self._inputs:
            if self._left[j] == 0:
                s = self._seg[j] + 1
                self._seg[j] = s
                self._cur[j] = self._lv[s][j]
                self._left[j] = self._hd[s][j]
            self._left[j] -= 1
        return self._cur

    def restart(self) -> None:
        # fresh segments for every input; the interrupted ones are discarded
        self._left = [0] * len(self._left)


def sobol_points(n_dim: int, m: int, rng: np.random.Generator) -> F64:
    """The first m points (m, n_dim) in [0, 1) of a scrambled Sobol sequence seeded from
    `rng` (one integer draw). Drawn as a power of two (the sequence's balanced size) and
    cut: a prefix of a Sobol sequence is itself low-discrepancy, which is why the design
    uses Sobol and not a Latin hypercube (the segments a campaign uses are known only after
    it ran, and a prefix of a Latin hypercube is not stratified)."""
    from scipy.stats import qmc

    seed = int(rng.integers(0, 2**63 - 1))
    try:
        gen = qmc.Sobol(n_dim, scramble=True, rng=seed)
    except TypeError:  # scipy < 1.15 names it seed
        gen = qmc.Sobol(n_dim, scramble=True, seed=seed)
    return gen.random_base2(max(int(np.ceil(np.log2(max(m, 2)))), 1))[:m]


class SpaceFilling(Excitation):
    """Sobol levels, joint switching (module doc): draws the holds (m,), then one integer
    that seeds the Sobol scrambling. ``retreat``: the first segment after the filter is
    pulled halfway toward the safe input."""

    def __init__(self, ctx: DesignContext, retreat: bool = False) -> None:
        cp = ctx.system.campaign
        lo, hi = ctx.box
        m = ctx.segments
        self._hd = ctx.rng.integers(cp.hold_min, cp.hold_max + 1, size=m).tolist()
        q = sobol_points(ctx.system.dims.n_u, m, ctx.rng)
        self._lv = (lo + q * (hi - lo)).tolist()
        self._safe = [float(v) for v in ctx.system.safe_input]
        self._retreat = retreat
        self._pull = False
        self._seg = -1
        self._left = 0
        self._cur: list[float] = []
        self._pulled = 0

    def input(self, k: int, x: F64) -> list[float]:
        if self._left == 0:
            self._seg += 1
            level = self._lv[self._seg]
            if self._pull:
                # a convex combination of two points of the box stays inside it
                level = [s + (v - s) / 2.0 for v, s in zip(level, self._safe, strict=True)]
                self._pull = False
                self._pulled += 1
            self._cur = level
            self._left = self._hd[self._seg]
        self._left -= 1
        return self._cur

    def restart(self) -> None:
        self._left = 0
        self._pull = self._retreat

    def record(self) -> dict[str, Any]:
        out: dict[str, Any] = {"sequence": "scrambled Sobol", "segments": self._seg + 1}
        if self._retreat:
            out["retreat_segments"] = self._pulled
        return out


# --- the registry ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Design:
    """One entry of `DESIGNS`: its `name`, `make(ctx)` -> Excitation, a one-line `help`,
    the `rule` recorded in the dataset's metadata, its `options` and whether it
    ``needs_models`` (a first model, `--models`)."""

    name: str
    make: Callable[[DesignContext], Excitation]
    help: str
    rule: str
    options: Mapping[str, Option] = field(default_factory=dict)
    needs_models: bool = False


DESIGNS: dict[str, Design] = {
    d.name: d
    for d in (
        Design("aprbs", Aprbs, "APRBS: i.i.d. uniform levels, each input on its own holds",
               "each input holds a level drawn uniformly from its box for a hold drawn "
               "uniformly from hold_min..hold_max, independently; fresh after the filter"),
        Design("space-filling", SpaceFilling,
               "scrambled Sobol levels over the input box, all inputs switching together",
               "all inputs hold the next point of a scrambled Sobol sequence over the input "
               "box for a hold drawn uniformly from hold_min..hold_max; a fresh segment "
               "after the filter"),
        Design("space-filling-retreat", lambda ctx: SpaceFilling(ctx, retreat=True),
               "space-filling; after the filter, the first point is pulled halfway to u_safe",
               "space-filling, the first segment after the filter at u_safe + (q - u_safe)/2 "
               "for the Sobol point q"),
        Design("closed-loop", ClosedLoop,
               "NMPC on a first model (--models) tracking held random references, input "
               "dither",
               "the nmpc controller on the first model tracks reference rows held for "
               "hold_min..hold_max cycles, drawn from a grid over the schedule's span widened "
               "by reference_margin (a row whose solve raises ends at once); its input plus "
               "Gaussian dither, clipped to the box",
               options=CLOSED_LOOP_OPTIONS, needs_models=True),
    )
}
#: Every design name, in table order.
NAMES: tuple[str, ...] = tuple(DESIGNS)


def get_design(name: str) -> Design:
    """The entry of `name`; ValueError (one line) naming the known designs otherwise."""
    try:
        return DESIGNS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown design {name!r} (known: {', '.join(NAMES)})") from None


def parse_option_args(items: list[str] | None) -> dict[str, str]:
    """`KEY=VALUE` texts (`--design-option`) as a dict; ValueError for a malformed one or a
    key given twice."""
    out: dict[str, str] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--design-option {item!r}: expected KEY=VALUE")
        if key in out:
            raise ValueError(f"--design-option {key}: given twice")
        out[key] = value.strip()
    return out


def resolve_options(design: Design, given: Mapping[str, Any] | None) -> dict[str, Any]:
    """Every option of `design`: the `given` ones (text or values) checked, the others at
    their defaults; ValueError (one line) for an unknown key or a bad value."""
    given = dict(given or {})
    unknown = sorted(set(given) - set(design.options))
    if unknown:
        have = ", ".join(design.options) or "none"
        raise ValueError(f"design {design.name!r} has no option {unknown[0]!r} (its options: "
                         f"{have})")
    out: dict[str, Any] = {}
    for key, opt in design.options.items():
        if key in given:
            try:
                out[key] = opt.parse(given[key])
            except ValueError as exc:
                raise ValueError(f"design {design.name!r}, option {key}: {exc}") from None
        else:
            out[key] = opt.default
    return out


def check_request(name: str, options: Mapping[str, Any] | None, has_models: bool
                  ) -> tuple[Design, dict[str, Any]]:
    """(design, options) for a request, checked before any work: a known design, its
    options, and models given exactly when the design uses them (ValueError, one line)."""
    d = get_design(name)
    opts = resolve_options(d, options)
    if d.needs_models and not has_models:
        raise ValueError(f"design {d.name!r} needs a first model: pass --models DIR (run "
                         "`gemsmpc data` and `gemsmpc train` first)")
    if has_models and not d.needs_models:
        users = ", ".join(n for n, e in DESIGNS.items() if e.needs_models)
        raise ValueError(f"design {d.name!r} does not use --models (only {users} does)")
    return d, opts


def design_key(meta: Mapping[str, Any]) -> str:
    """What identifies the design of a dataset's metadata, as text: the name, the options
    and the first model's models_sha256 (12 digits). A dataset from before designs existed
    is an aprbs one."""
    rec = meta.get("design")
    if not isinstance(rec, Mapping):
        return DEFAULT_DESIGN
    return design_text(rec.get("name"), rec.get("options") or {},
                       (rec.get("first_model") or {}).get("models_sha256"))


def design_text(name: Any, options: Mapping[str, Any], models_sha256: str | None) -> str:
    """"name (k=v, ...; models <sha[:12]>)": a design request in one line."""
    parts = [", ".join(f"{k}={options[k]}" for k in sorted(options))] if options else []
    if models_sha256:
        parts.append(f"models {str(models_sha256)[:12]}")
    return f"{name} ({'; '.join(parts)})" if parts else str(name)
