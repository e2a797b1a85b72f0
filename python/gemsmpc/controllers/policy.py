"""`gem-policy`: the learned approximate GEM-SMPC policy as a study controller.

Each decision is one call into the Rust policy (`gemsmpc._core.Policy.decide_into`, with
arrays preallocated at construction): features (x_k (n_x), reference_k (n_tracked)) → u_k
(n_u) in the input box
(saturating output) and the guard's measurements. Inside the trained region the policy's
input is applied (status ``"policy"``, 0 iterations). Outside (guard: distance to the
nearest training state or ensemble disagreement above the file's thresholds) the decision
is handed to the fallback, status ``"guard: ..."``:

- ``fallback="exact"`` (default): exact GEM-SMPC, solved **cold** (`reset()` first: its warm
  start would be the solution of some earlier, distant state), with the study's
  `ControllerConfig`; its Solution's iterations, slacks and fallback are reported;
- ``fallback="safe"``: the system's safe input (its file's `safe` values), no
  models needed.

`guard_count` counts the hand-overs since construction; in a study they are the rows whose
`status` starts with ``"guard:"`` (the summary's `guard_fallbacks`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gemsmpc.controllers.base import ReferenceParser, system_of
from gemsmpc.controllers.config import ControllerConfig
from gemsmpc.policy.file import PolicyFile, load_policy
from gemsmpc.system import System, load_system

FALLBACKS = ("exact", "safe")
GUARD_PREFIX = "guard:"
_EMPTY = np.zeros(0)
_EMPTY.setflags(write=False)


@dataclass
class PolicyDecision:
    """One decision of the policy controller (a `gemsmpc.controllers.base.Decision`)."""

    u0: np.ndarray  # (n_u,) physical input
    status: str
    success: bool
    iterations: int
    wall_time: float  # [s]
    slacks: np.ndarray = field(default_factory=lambda: _EMPTY)
    slack_active: bool = False
    fallback: str | None = None
    distance: float = float("nan")
    disagreement: float = float("nan")


def load_system_policy(policy_dir: str | Path, system: System) -> tuple[PolicyFile, Any]:
    """(the policy of `policy_dir`, its Rust evaluation `gemsmpc._core.Policy`) for
    `system`. ValueError (one line) unless it maps (x (n_x), reference (n_tracked)) to u
    (n_u) of the system; `ModelFileError` for a bad policy file."""
    p = load_policy(policy_dir)
    d = system.dims
    n_t = len(d.tracked)
    if p.n_in != d.n_x + n_t or p.n_u != d.n_u:
        raise ValueError(
            f"policy {policy_dir}: maps {p.n_in} -> {p.n_u} values, expected (x ({d.n_x}), "
            f"reference ({n_t})) -> u ({d.n_u}) of system {system.name!r}"
        )
    return p, p.to_core()


class PolicyController:
    """The policy of `policy_dir` (a `gemsmpc policy` output) with its guard (module doc).

    `models`: the trained models (`gemsmpc.models.Models`), needed for ``fallback="exact"``;
    `config`: the exact controller's `ControllerConfig` (None: the system's defaults);
    `system`: the controlled system (default: the models' system, else the virtual engine).
    """

    def __init__(
        self,
        policy_dir: str | Path,
        models: Any = None,
        config: ControllerConfig | None = None,
        fallback: str = "exact",
        *,
        system: System | None = None,
    ) -> None:
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback: must be one of {FALLBACKS}, got {fallback!r}")
        sysm = system_of(models) if system is None and models is not None else load_system(system)
        self.system = sysm
        d = sysm.dims
        n_t = len(d.tracked)
        self.policy, self._core = load_system_policy(policy_dir, sysm)
        self.fallback = fallback
        self._exact: Any = None
        if fallback == "exact":
            if models is None:
                raise ValueError("gem-policy with fallback 'exact' needs the trained models")
            from gemsmpc.controllers.sample import GEMSMPC

            self._exact = GEMSMPC(models, config)
        self._safe = np.array(sysm.safe_input, dtype=np.float64)
        self._n_x, self._n_t = d.n_x, n_t
        self._reference = ReferenceParser(sysm)
        self._f = np.empty(d.n_x + n_t)
        self._u = np.empty(d.n_u)
        self._g = np.empty(2)
        self.guard_count = 0

    def reset(self) -> None:
        """A new run (the exact fallback forgets its warm start; the counter is kept)."""
        if self._exact is not None:
            self._exact.reset()

    def solve(self, x: np.ndarray, reference: Any) -> PolicyDecision:
        """u_k for the measured state x (n_x,) and the reference (n_tracked,) (or one number,
        `ReferenceParser`)."""
        t0 = time.perf_counter()
        f = self._f
        nx = self._n_x
        f[:nx] = x
        if isinstance(reference, np.ndarray) and reference.shape == (self._n_t,):
            f[nx:] = reference
        else:
            f[nx:] = self._reference(reference)
        inside = self._core.decide_into(f, self._u, self._g)
        if inside:
            return PolicyDecision(self._u.copy(), "policy", True, 0,
                                  time.perf_counter() - t0, distance=float(self._g[0]),
                                  disagreement=float(self._g[1]))
        self.guard_count += 1
        dist, dis = float(self._g[0]), float(self._g[1])
        if self._exact is None:
            return PolicyDecision(self._safe.copy(), f"{GUARD_PREFIX} safe input", True, 0,
                                  time.perf_counter() - t0, distance=dist, disagreement=dis)
        self._exact.reset()
        sol = self._exact.solve(np.asarray(x, dtype=np.float64), f[nx:].copy())
        return PolicyDecision(
            sol.u0, f"{GUARD_PREFIX} exact GEM-SMPC ({sol.status})", sol.success,
            sol.iterations, time.perf_counter() - t0, sol.slacks, sol.slack_active,
            sol.fallback, dist, dis,
        )


#: Options of `gem-policy` besides the exact controller's `ControllerConfig` fields.
POLICY_OPTIONS = ("policy", "policy_sha256", "fallback")


def split_options(options: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(policy options, ControllerConfig options) of a `gem-policy` option dict."""
    own = {k: v for k, v in options.items() if k in POLICY_OPTIONS}
    rest = {k: v for k, v in options.items() if k not in POLICY_OPTIONS}
    return own, rest


def check_options(options: dict[str, Any], system: Any = None) -> None:
    """ValueError naming the problem: `policy` (a directory with a valid policy file) is
    required, `policy_sha256` must match it, `fallback` in FALLBACKS; the rest are
    `ControllerConfig` fields of the exact fallback."""
    from gemsmpc.policy.file import policy_sha256

    own, rest = split_options(options)
    if "policy" not in own:
        raise ValueError("needs the policy directory (gemsmpc study --policy DIR, or the "
                         "option 'policy')")
    load_policy(own["policy"])
    if "policy_sha256" in own and own["policy_sha256"] != policy_sha256(own["policy"]):
        raise ValueError(f"policy {own['policy']}: its file is not the one the study was "
                         "started with (policy_sha256 differs)")
    if own.get("fallback", "exact") not in FALLBACKS:
        raise ValueError(f"fallback: must be one of {FALLBACKS}, got {own['fallback']!r}")
    ControllerConfig.for_system(system).with_(**rest)


def build(models: Any, options: dict[str, Any]) -> PolicyController:
    own, rest = split_options(options)
    config = ControllerConfig.for_system(system_of(models)).with_(**rest) if rest else None
    return PolicyController(own["policy"], models, config, own.get("fallback", "exact"))
