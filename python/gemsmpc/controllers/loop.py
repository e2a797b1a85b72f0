"""The controller in the user's own loop: `load_controller` and its `Decision`.

A test bench calls the controller once per cycle with the measured state and the reference,
under a hard deadline (80 ms per cycle of an engine at 1,500 rpm). `LoopController.solve`
returns within the deadline plus `DEADLINE_MARGIN_S` while its process has a core
(measured: docs/controllers.md, "In your own loop"): IPOPT stops at the end of its first
iteration past the deadline (`gemsmpc.nlp.ipopt.DEADLINE_STATUS`), and the input is then
the fallback chain

1. the learned policy (`policy=`, a `gemsmpc policy` directory), if its guard accepts the
   state (inside the region of its training data, its members agree);
2. else the next input of the last successful plan (while it has one);
3. else the system's safe input;

and the `Decision` says which (`fallback`). The next solve warm-starts from the iterate the
solver had reached. Any other solver failure takes the same chain. The deadline covers the
solver; a reference met for the first time also costs its trim (`LoopController.prepare`
solves the trims in advance; `load_controller` does so for the system's schedule).

Usage::

    ctrl = gemsmpc.load_controller("gem", "my_tank/models")
    for k in range(cycles):
        d = ctrl.solve(x, reference, deadline_s=0.02)
        x = bench.apply(d.u)
"""

from __future__ import annotations

import inspect
import time
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gemsmpc.controllers.base import ReferenceParser, check_deadline, check_state
from gemsmpc.nlp.ipopt import DEADLINE_STATUS

#: What a solve with a deadline may take beyond it [s] while its process runs: the end of
#: IPOPT's iteration in progress at the deadline (a GEM-SMPC iteration on the shipped
#: engine: ~1.8 ms quiet, 2-6 ms under load), the decoding of the plan and the fallback.
#: A process stopped from outside is late by the time it is stopped: on this project's
#: shared 2-core VM 0.3-1.3 % of 10,080 decisions overran it (`benches/deadline_loop.py`,
#: docs/controllers.md, "In your own loop").
DEADLINE_MARGIN_S = 0.010
#: Of the margin, what the fallback chain may take after the wait for the solver [s].
_RESERVE_S = 0.002


@dataclass(frozen=True)
class Decision:
    """One decision of a `LoopController`.

    `u` (n_u,): the input to apply, physical units, inside the input box; `status`: the
    solver's status (`DEADLINE_STATUS` when it was stopped at the deadline); `wall_time_s`:
    the time the call took [s]; `iterations`: IPOPT iterations; `fallback`: None when `u`
    is the solver's optimum, else the rule that gave it ("learned policy", "previous plan,
    input i", "safe input"); `solution`: the controller's own result (its plan and
    predictions; `gemsmpc.controllers.base.Solution` for the OCP controllers), None when
    the solver had not returned by the deadline plus the margin (`LoopController.solve`)."""

    u: np.ndarray
    status: str
    wall_time_s: float
    iterations: int
    fallback: str | None
    solution: Any = None

    @property
    def deadline_hit(self) -> bool:
        """The solver was stopped at the deadline."""
        return self.status == DEADLINE_STATUS


class LoopController:
    """A controller of the table for a user's loop (module doc); made by `load_controller`."""

    def __init__(self, name: str, controller: Any, system: Any, policy: Any = None) -> None:
        self.name = name
        self.controller = controller
        self.system = system
        self._policy = policy
        self._reference = ReferenceParser(system)
        self._safe = np.asarray(system.safe_input, dtype=np.float64)
        self._u_lo = np.asarray(system.u_low, dtype=np.float64)
        self._u_hi = np.asarray(system.u_high, dtype=np.float64)
        params = inspect.signature(controller.solve).parameters
        self.supports_deadline = "deadline_s" in params
        self._plan: list[Any] | None = None  # [u_plan (N, n_u) physical, next input index]
        self._pending: Future | None = None  # a solve that came after its decision
        self._executor: ThreadPoolExecutor | None = None
        solver = getattr(controller, "solver", None)
        if self.supports_deadline and hasattr(solver, "prepare_deadline"):
            solver.prepare_deadline()  # not on the first decision's time
        self.prepare([v for _, v in system.reference.schedule])

    def prepare(self, references: Any) -> None:
        """Solve and cache the trims of `references` (each: the tracked states' values, or
        one number as in `solve`) now: the first decision for a reference otherwise solves
        its trim (10-30 ms for the shipped engine's models) on that decision's time, before
        the deadline can act. `load_controller` prepares the system's schedule."""
        trim = getattr(self.controller, "trim", None)
        if trim is None:
            return
        for r in references:
            trim(*self._reference(r))

    def reset(self) -> None:
        """A new run: forget the warm start and the last plan (after a solve still running
        from the last call has finished)."""
        self._finish_pending()
        self.controller.reset()
        self._plan = None

    def close(self) -> None:
        """Stop the solver thread (after its solve, if one runs). The controller stays
        usable: the next solve with a deadline starts a new thread."""
        self._finish_pending()
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None

    def solve(self, x: Any, reference: Any, deadline_s: float | None = None) -> Decision:
        """The input for the measured state x (n_x,, physical) and the reference of the
        tracked states (n_tracked,, or one number when one tracked state varies), within
        `deadline_s` [s] plus `DEADLINE_MARGIN_S` when given (module doc).

        With a deadline the solve runs on the controller's solver thread and this call waits
        for it until the deadline plus the margin at most: if IPOPT has not returned by then
        (a solver iteration in progress, or the thread stopped by the machine), the decision
        is the fallback chain with `solution` None, and the solve finishes in the
        background (the next call waits for it within its own deadline, and its plan and
        warm start count for the next decisions). Without a deadline the solve runs in the
        calling thread.

        # Errors
        ValueError (one line) for a malformed state, reference or deadline, or a deadline
        for a controller that cannot be stopped (the baselines, the multistage controller).
        """
        t0 = time.perf_counter()
        x = check_state(x, self.system)
        ref = self._reference(reference)
        if deadline_s is None:
            self._finish_pending()
            return self._decide(x, ref, self.controller.solve(x, ref), t0)
        deadline_s = check_deadline(deadline_s)
        if not self.supports_deadline:
            raise ValueError(f"controller {self.name!r} takes no deadline (only the OCP "
                             "controllers can be stopped); call it without deadline_s")
        # the decision is due by `due`; the fallback chain takes well under _RESERVE_S
        due = t0 + deadline_s + DEADLINE_MARGIN_S - _RESERVE_S
        if self._pending is not None:
            if not _wait(self._pending, due):
                return self._late(x, ref, t0)
            self._harvest()
        left = max(t0 + deadline_s - time.perf_counter(), 1e-9)
        if self._executor is None:
            self._executor = ThreadPoolExecutor(1, thread_name_prefix="gemsmpc-solve")
        future = self._executor.submit(self.controller.solve, x, ref, deadline_s=left)
        if not _wait(future, due):
            self._pending = future
            return self._late(x, ref, t0)
        return self._decide(x, ref, future.result(), t0)

    # -- internals ------------------------------------------------------------------------
    def _decide(self, x: np.ndarray, ref: tuple[float, ...], sol: Any, t0: float) -> Decision:
        fallback = None
        if sol.success:
            u = np.asarray(sol.u0, dtype=np.float64)
            self._keep_plan(sol, 1)
        else:
            u, fallback = self._fallback(x, ref)
        return Decision(u=np.clip(u, self._u_lo, self._u_hi), status=str(sol.status),
                        wall_time_s=time.perf_counter() - t0,
                        iterations=int(sol.iterations), fallback=fallback, solution=sol)

    def _late(self, x: np.ndarray, ref: tuple[float, ...], t0: float) -> Decision:
        """The decision when the solver has not returned by the deadline plus the margin."""
        u, fallback = self._fallback(x, ref)
        return Decision(u=np.clip(u, self._u_lo, self._u_hi), status=DEADLINE_STATUS,
                        wall_time_s=time.perf_counter() - t0, iterations=0,
                        fallback=fallback, solution=None)

    def _keep_plan(self, sol: Any, next_input: int) -> None:
        plan = getattr(sol, "u_plan", None)
        self._plan = None if plan is None else [np.asarray(plan, dtype=np.float64), next_input]

    def _harvest(self) -> None:
        """The result of the solve that came after its decision: its plan is the newest
        (its input 1 is for the cycle after the one it was solved for)."""
        future, self._pending = self._pending, None
        assert future is not None
        try:
            sol = future.result()
        except Exception:  # the solve raised: nothing to keep (the controller flags, never raises)
            return
        if sol.success:
            self._keep_plan(sol, 2)

    def _finish_pending(self) -> None:
        if self._pending is not None:
            self._pending.exception()  # wait
            self._harvest()

    def _fallback(self, x: np.ndarray, ref: tuple[float, ...]) -> tuple[Any, str]:
        """The fallback chain (module doc): (input, the rule that gave it)."""
        if self._policy is not None:
            feats = np.concatenate([x, np.asarray(ref, dtype=np.float64)])
            u = np.empty(len(self._safe))
            inside, _distance, _disagreement = self._policy.decide(feats, u)
            if inside:
                return u, "learned policy"
        if self._plan is not None:
            plan, i = self._plan
            if i < len(plan):
                self._plan[1] = i + 1
                return plan[i].copy(), f"previous plan, input {i}"
            self._plan = None
        return self._safe.copy(), "safe input"


def _wait(future: Future, until: float) -> bool:
    """Wait for `future` until the `time.perf_counter()` time `until`; True if it is done."""
    try:
        future.exception(timeout=max(until - time.perf_counter(), 0.0))
    except FutureTimeout:
        return False
    return True


class _Policy:
    """The learned policy's Rust evaluation with its guard (`gemsmpc.policy.file`)."""

    def __init__(self, policy_dir: str | Path, system: Any) -> None:
        from gemsmpc.controllers.policy import load_system_policy

        _file, self._core = load_system_policy(policy_dir, system)
        self._g = np.empty(2)

    def decide(self, features: np.ndarray, u: np.ndarray) -> tuple[bool, float, float]:
        """(inside the guard, distance, disagreement); `u` (n_u,) receives the input."""
        inside = self._core.decide_into(np.ascontiguousarray(features), u, self._g)
        return bool(inside), float(self._g[0]), float(self._g[1])


def load_controller(
    name: str,
    models_dir: str | Path | None,
    system: Any = None,
    options: dict[str, Any] | None = None,
    *,
    policy: str | Path | None = None,
) -> LoopController:
    """Controller `name` of the table (`gemsmpc.controllers.table`: "gem", "pc", "nmpc",
    ...) on the models of `models_dir`, for the user's loop (module doc).

    `system`: the controlled system (a `System`, a shipped name or a system file; None: the
    models' system); `options`: the controller's options (`ControllerConfig` fields and
    the table's options, as in a study's controller config); `policy`: a `gemsmpc policy`
    directory, the first fallback past the deadline.

    # Errors
    ValueError (one line) for an unknown controller, bad options, models of another system,
    a controller that needs the plant's true law (the oracle: not for a real plant), a
    policy of other dimensions; `ModelFileError` (a ValueError) for a bad models directory.
    """
    from gemsmpc.controllers.table import build_controller, entry
    from gemsmpc.experiments.ablation import needs_plant_mean
    from gemsmpc.system import load_system

    e = entry(name)
    if needs_plant_mean(e.name):
        raise ValueError(f"controller {e.name!r} needs the plant's true mean (a benchmark "
                         "baseline): it cannot run on a real plant")
    models = None
    if e.needs_models:
        if models_dir is None:
            raise ValueError(f"controller {e.name!r} needs the trained models (models_dir)")
        from gemsmpc.models import load_models

        models = load_models(Path(models_dir))
    if options is not None and not isinstance(options, dict):
        raise ValueError(f"options: expected a dict of controller options, got "
                         f"{type(options).__name__}")
    ctrl = build_controller(e.name, None, models, {e.name: dict(options or {})}, system=system)
    sysm = ctrl.system if getattr(ctrl, "system", None) is not None else load_system(system)
    pol = None if policy is None else _Policy(policy, sysm)
    return LoopController(e.name, ctrl, sysm, pol)
