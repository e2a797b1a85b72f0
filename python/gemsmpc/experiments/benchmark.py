"""Solve-time benchmark of the four controllers on both backends, and of do-mpc's multistage
controller on its own (CasADi SX) backend, "do-mpc" (`gemsmpc bench`).

States: run 0 of a study of GEM-SMPC (Rust backend) under the protocol (the study's
simulator, start state, references and noise of `seed`) on the models' system (its state
names give the recorded columns, its reference the references). From its recorded states,
`n_states` indices are taken evenly spaced (index ≥ 1); every controller and backend solves
the same set:

- cold: `reset()`, then one solve from the cold guess;
- warm: each controller (Rust backend) solves along the whole recorded trajectory with its
  warm starts, as in closed loop (the states are the recording's, the inputs are not applied);
  the solves at the chosen states are the Rust warm timings, and the warm state each of them
  started from is handed to the CasADi backend (the same NLP and layout) for its warm timing.

`warm_variants` (with `ablation`): the same warm chain for shift / reuse of the previous plan,
with and without its multipliers (Rust backend).

Reported per (controller, backend, cold|warm): median / p95 / max wall time of
`Controller.solve`, median IPOPT iterations, median time in the NLP callbacks and outside them
(IPOPT + CasADi), failures. `cold_agreement` (both backends timed): per controller, the share
of the states at which the two backends' cold solves (from the same guess) reach the same
optimum, objective within 1e-6 relative (`AGREEMENT_RTOL`), and the largest relative
difference. `ocp_eval_us` is the median wall time of one full evaluation
(`eval_all`: f, g, ∇f, Jacobian, Hessian) of the Rust NLP at the paper's sizes.
`construct_s` is each controller's construction time, which for GEM-SMPC includes the
one-off template solve behind its cold guesses when `cold_gains="template"` (`gain_template`:
its time and iterations) and for the multistage controller do-mpc's setup (building the SX NLP
and its derivatives).
The multistage controller has no callbacks (`cb` is 0: its whole solve is IPOPT + CasADi),
no Rust NLP (`ocp_eval_us`) and no warm-start variants (its warm start is do-mpc's).
`platform`: the machine and the kernels the timings were taken on
(`gemsmpc.platform.platform_info`).

Trims: every controller solves the trims of the references its timed solves will meet before
any timing (`prime_trims`; `trim`: per controller, the number of references and the time),
so no timed solve includes a trim search. Without it a solve at a reference new to its
controller object includes that search (SLSQP, tens of ms): in the Rust backend's warm chain
but not its cold solves (cached by then), in the CasADi backend's cold solves but not its
warm ones.

`profile` (with `profile=True`, `gemsmpc bench --profile`): per controller, backend and
cold|warm, where the timed solves spent their time (`gemsmpc.nlp.profile.summarise`): the
shares of the Rust evaluations, the callback crossings, IPOPT and the per-solve Python work in
their summed wall time, each part's median per solve, the Python items, calls per IPOPT
iteration. The profiled solves are the timed ones (profiling changes none of their numbers);
the multistage controller is not profiled (do-mpc's solve has no such seams).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from gemsmpc.controllers import ControllerConfig, make_controller, table
from gemsmpc.controllers.base import OcpController, Solution, system_of
from gemsmpc.controllers.table import BENCH
from gemsmpc.controllers.trim import prime_trims as trim_all
from gemsmpc.experiments.closed_loop import simulate_run
from gemsmpc.experiments.protocol import StudySettings
from gemsmpc.experiments.start import start_state
from gemsmpc.nlp.profile import PARTS, PYTHON_ITEMS, summarise
from gemsmpc.platform import describe, platform_info
from gemsmpc.system import System, load_system

# Warm-start variants of the ablation (Rust backend, on the same warm chain).
WARM_VARIANTS: dict[str, dict[str, Any]] = {
    "shift_primal_dual": {"warm_start": "shift"},
    "reuse_primal_dual": {"warm_start": "reuse"},
    "shift_primal_only": {"warm_start": "shift", "warm_dual": False},
    "reuse_primal_only": {"warm_start": "reuse", "warm_dual": False},
}

#: Relative objective difference under which two cold optima count as the same.
AGREEMENT_RTOL = 1e-6


def cold_agreement(a: Sequence[Solution], b: Sequence[Solution]) -> dict[str, Any]:
    """Share of paired cold solves whose objectives agree within `AGREEMENT_RTOL` (relative
    to the larger magnitude; both must succeed), and the largest relative difference."""
    rel = []
    for x, y in zip(a, b, strict=True):
        if not (x.success and y.success):
            rel.append(float("inf"))
            continue
        scale = max(abs(x.objective), abs(y.objective), 1e-300)
        rel.append(abs(x.objective - y.objective) / scale)
    r = np.array(rel)
    return {
        "states": int(r.size),
        "share_within": float(np.mean(r <= AGREEMENT_RTOL)),
        "rtol": AGREEMENT_RTOL,
        "max_rel_diff": float(r.max()) if r.size else float("nan"),
        "median_rel_diff": float(np.median(r)) if r.size else float("nan"),
    }


def closed_loop(
    controller: OcpController, seed: int = 0, cycles: int = 120, system: System | None = None
) -> tuple[StudySettings, np.ndarray, list[Solution]]:
    """Run 0 of a study of `controller` under the protocol (the study's simulator, start
    state and noise for `seed`) on `system` (default: the controller's); returns the
    settings, the measured states x_k (cycles, n_x) and the solutions."""
    if system is None:
        system = getattr(controller, "system", None) or load_system(None)
    # Plan checks off: the loop only records states (and its solve times). The system's
    # reference schedule and start (the engine's start is its own trim, `start_state`).
    settings = StudySettings(
        controllers=("gem",), runs=1, cycles=cycles, seed=seed, plan_check_draws=0,
        system=system,
    )
    plant = system.make_plant()
    x0, u0 = start_state(system, plant, settings.start, settings.reference()[0])
    sols: list[Solution] = []
    cols = simulate_run(
        controller,
        plant,
        settings,
        0,
        x0,
        u0,
        "bench",
        on_solve=lambda _k, s: sols.append(s),
        system=system,
    )
    states = np.column_stack([cols[f"{name}_meas"] for name in system.state_names])
    return settings, states.astype(np.float64), sols


def solve_stats(sols: list[Solution]) -> dict[str, Any]:
    t = np.array([s.wall_time for s in sols])
    return {
        "n": len(sols),
        "median_s": float(np.median(t)),
        "p95_s": float(np.percentile(t, 95)),
        "max_s": float(t.max()),
        "mean_s": float(t.mean()),
        "iterations_median": float(np.median([s.iterations for s in sols])),
        "iterations_max": int(max(s.iterations for s in sols)),
        "callback_s_median": float(np.median([s.callback_time for s in sols])),
        "ipopt_s_median": float(np.median([s.solver_time - s.callback_time for s in sols])),
        "failures": int(sum(not s.success for s in sols)),
        "slack_active": int(sum(s.slack_active for s in sols)),
    }


def prime_trims(controller: Any, refs: np.ndarray) -> dict[str, Any]:
    """Solve (and cache) the controller's trims of the distinct references among the rows of
    `refs` (cycles, n_tracked); returns their number and the time [s]."""
    t = time.perf_counter()
    n = trim_all(controller, refs)
    return {"references": n, "s": time.perf_counter() - t}


def warm_chain(
    controller: OcpController, states: np.ndarray, refs: np.ndarray, idx: Sequence[int]
) -> tuple[dict[int, Any], list[Solution]]:
    """Solve along the recorded trajectory with warm starts (the closed-loop situation, on
    the recorded states); returns, for each j in idx, a copy of the warm state the solve at j
    started from, and the solutions at idx."""
    want = set(int(j) for j in idx)
    snaps: dict[int, Any] = {}
    sols: list[Solution] = []
    controller.reset()
    for j in range(int(max(want)) + 1):
        if j in want:
            snaps[j] = controller.warm_state()
        sol = controller.solve(states[j], refs[j])
        if j in want:
            sols.append(sol)
    return snaps, sols


def time_cold(
    controller: OcpController, states: np.ndarray, refs: np.ndarray, idx: Sequence[int]
) -> list[Solution]:
    """Cold solves (`reset()` first) at states[idx]."""
    out = []
    for j in idx:
        controller.reset()
        out.append(controller.solve(states[j], refs[j], warm=False))
    return out


def time_warm_from(
    controller: OcpController,
    snaps: dict[int, Any],
    states: np.ndarray,
    refs: np.ndarray,
    idx: Sequence[int],
) -> list[Solution]:
    """Warm solves at states[idx], each from the given warm state (same NLP layout)."""
    out = []
    for j in idx:
        controller.reset()
        controller.restore_warm_state(snaps[j])
        out.append(controller.solve(states[j], refs[j]))
    return out


def ocp_eval_us(
    controller: OcpController, v: np.ndarray, lam: np.ndarray, reps: int = 200
) -> float:
    """Median wall time [µs] of one `eval_all` of the controller's Rust NLP at (v, λ).

    The NLP caches values and first derivatives per point, so every call gets its own point
    (v with its first entry moved by ≤ 7e-9), as at a new IPOPT iterate."""
    nlp = controller.rust_nlp()
    points = [v.copy() for _ in range(7)]
    for k, w in enumerate(points):
        w[0] += 1e-9 * (k + 1)
    nlp.eval_all(v, 1.0, lam)
    t = np.empty(reps)
    for k in range(reps):
        w = points[k % 7]
        t0 = time.perf_counter()
        nlp.eval_all(w, 1.0, lam)
        t[k] = time.perf_counter() - t0
    return float(np.median(t) * 1e6)


def run_benchmark(
    models: Any,
    n_states: int = 60,
    seed: int = 0,
    controllers: Sequence[str] = BENCH,
    backends: Sequence[str] = ("rust", "casadi"),
    config: ControllerConfig | None = None,
    progress: Callable[[str], None] | None = None,
    ablation: bool = False,
    controller_config: Mapping[str, Any] | None = None,
    system: System | str | None = None,
    profile: bool = False,
) -> dict[str, Any]:
    """The whole benchmark; returns the JSON-ready dict (keys in the module doc).

    `config`: the controllers' configuration (default: the system's,
    `ControllerConfig.for_system`); `controller_config`: changes to it per controller,
    `{name or "*": {field: value}}` (the study's `--controller-config` format), e.g.
    `{"*": {"pce_estimator": "paper"}}`. `system`: the controlled system (default: the
    models'); ValueError if the models were trained for another one. `profile`: profile the
    timed solves (the `profile` key)."""
    say = progress or (lambda s: None)
    sysm = system_of(models)
    if system is not None and load_system(system) != sysm:
        raise ValueError(f"the models were trained for system {sysm.name!r}, not "
                         f"{load_system(system).name!r}")
    base = config or ControllerConfig.for_system(sysm)
    per = dict(controller_config or {})
    if per:  # the recording loop is GEM-SMPC's, so its options apply too
        table.check_config(per, list(dict.fromkeys([*controllers, "gem"])), sysm)

    def cfg_for(name: str) -> ControllerConfig:
        if table.entry(name).ocp_class is None:  # do-mpc's multistage: its own defaults
            if per.get(name):
                raise ValueError(f"controller config: the benchmark runs {name} with its "
                                 f"defaults; remove the key {name!r}")
            return base
        opts = table.options_for(name, per)
        return base.with_(**opts) if opts else base

    say("recording the closed loop (GEM-SMPC, rust) ...")
    gem = make_controller("gem", models, cfg_for("gem").with_(backend="rust"))
    settings, states, sols = closed_loop(gem, seed=seed, system=sysm)
    refs_all = settings.reference()
    n_states = max(1, min(n_states, len(states) - 1))
    idx = np.unique(np.linspace(1, len(states) - 1, n_states).round().astype(int))
    out: dict[str, Any] = {
        "n_states": int(idx.size),
        "seed": seed,
        "closed_loop": {
            "cycles": len(sols),
            "failures": int(sum(not s.success for s in sols)),
            **{k: v for t in sysm.dims.tracked for k, v in (
                (f"{sysm.state_names[t]}_mean", float(states[:, t].mean())),
                (f"{sysm.state_names[t]}_var", float(states[:, t].var())),
            )},
        },
        "solve": {},
        "speedup_casadi_over_rust": {},
        "ocp_eval_us": {},
        "warm_variants": {},
        "cold_agreement": {},
        "controller_config": per,
        "platform": platform_info(),
    }
    if profile:
        out["profile"] = {}

    def profiled(ctrl: Any) -> Any:
        if profile and hasattr(ctrl, "set_profile"):
            ctrl.set_profile(True)
        return ctrl

    for name in controllers:
        cfg = cfg_for(name)
        out["solve"][name] = {}
        say(f"{name}: warm chain over the recorded trajectory ...")
        t_build = time.perf_counter()
        rust = make_controller(name, models, cfg.with_(backend="rust"))
        out.setdefault("construct_s", {})[name] = time.perf_counter() - t_build
        profiled(rust)
        # the references of the warm chain (every recorded state up to the last timed one)
        out.setdefault("trim", {})[name] = prime_trims(rust, refs_all[: int(idx.max()) + 1])
        tmpl = getattr(rust, "template_solution", None)
        if tmpl is not None:
            out.setdefault("gain_template", {})[name] = {
                "wall_s": tmpl.wall_time,
                "iterations": tmpl.iterations,
                "success": tmpl.success,
            }
        snaps, warm_rust = warm_chain(rust, states, refs_all, idx)
        colds: dict[str, list[Solution]] = {}
        # a controller with its own backend (do-mpc's multistage) is timed on it alone
        own = getattr(rust, "backends", None)
        for backend in own if own is not None else backends:
            say(f"{name}: timing {backend} ...")
            first = backend == "rust" or own is not None
            ctrl = rust if first else profiled(
                make_controller(name, models, cfg.with_(backend=backend)))
            if not first:
                prime_trims(ctrl, refs_all[idx])
            cold = time_cold(ctrl, states, refs_all, idx)
            colds[backend] = cold
            warm = warm_rust if first else time_warm_from(ctrl, snaps, states, refs_all, idx)
            out["solve"][name][backend] = {"cold": solve_stats(cold), "warm": solve_stats(warm)}
            if profile and hasattr(ctrl, "set_profile"):
                out["profile"].setdefault(name, {})[backend] = {
                    "cold": summarise(s.profile for s in cold),
                    "warm": summarise(s.profile for s in warm),
                }
        if profile and hasattr(rust, "set_profile"):
            rust.set_profile(False)  # the evaluation timing and the variants below: as before
        if own is not None:
            continue  # no Rust NLP to evaluate, no warm-start variants (do-mpc's own rule)
        rust.reset()
        sol = rust.solve(states[idx[0]], refs_all[idx[0]], warm=False)
        last = rust.last_iterate()
        if sol.success and last is not None:
            out["ocp_eval_us"][name] = ocp_eval_us(rust, *last)
        if "rust" in colds and "casadi" in colds:
            out["cold_agreement"][name] = cold_agreement(colds["rust"], colds["casadi"])
        s = out["solve"][name]
        if "rust" in s and "casadi" in s:
            out["speedup_casadi_over_rust"][name] = (
                s["casadi"]["warm"]["median_s"] / s["rust"]["warm"]["median_s"]
            )
        if ablation:
            out["warm_variants"][name] = {}
            for label, changes in WARM_VARIANTS.items():
                say(f"{name}: warm variant {label} ...")
                c = make_controller(name, models, cfg.with_(backend="rust", **changes))
                _, sols_v = warm_chain(c, states, refs_all, idx)
                out["warm_variants"][name][label] = solve_stats(sols_v)
    return out


def format_table(result: dict[str, Any]) -> str:
    """A plain-text table of the benchmark result."""
    head = (
        f"{'controller':<10} {'backend':<7} {'start':<5} {'median ms':>9} {'p95 ms':>8} "
        f"{'max ms':>8} {'iter':>5} {'cb ms':>7} {'ipopt ms':>8} {'fail':>4}"
    )
    lines = [head, "-" * len(head)]
    for name, per_backend in result["solve"].items():
        for backend, per_start in per_backend.items():
            for start, s in per_start.items():
                lines.append(
                    f"{name:<10} {backend:<7} {start:<5} {1e3 * s['median_s']:>9.2f} "
                    f"{1e3 * s['p95_s']:>8.2f} {1e3 * s['max_s']:>8.2f} "
                    f"{s['iterations_median']:>5.0f} {1e3 * s['callback_s_median']:>7.2f} "
                    f"{1e3 * s['ipopt_s_median']:>8.2f} {s['failures']:>4d}"
                )
    if result.get("profile"):
        lines.append(format_profile(result["profile"]))
    for name, x in result["speedup_casadi_over_rust"].items():
        lines.append(f"speedup casadi/rust (warm median) {name}: {x:.1f}x")
    for name, x in result["ocp_eval_us"].items():
        lines.append(f"one eval_all {name}: {x:.1f} us")
    for name, a in result.get("cold_agreement", {}).items():
        lines.append(
            f"cold rust vs casadi {name}: same optimum (rel. {a['rtol']:g}) at "
            f"{100 * a['share_within']:.0f} % of {a['states']} states, max rel. diff "
            f"{a['max_rel_diff']:.2g}"
        )
    for name, t in result.get("trim", {}).items():
        lines.append(f"trims {name} (before the timing): {t['references']} references in "
                     f"{1e3 * t['s']:.1f} ms")
    for name, t in result.get("gain_template", {}).items():
        lines.append(
            f"gain template {name} (once, at construction): {1e3 * t['wall_s']:.1f} ms, "
            f"{t['iterations']} iterations"
        )
    for name, per in result.get("warm_variants", {}).items():
        for label, st in per.items():
            lines.append(
                f"warm variant {name:<8} {label:<18} median {1e3 * st['median_s']:7.2f} ms "
                f"p95 {1e3 * st['p95_s']:7.2f} ms iterations {st['iterations_median']:.0f} "
                f"(max {st['iterations_max']}) failures {st['failures']}"
            )
    lines.append(f"platform: {describe(result.get('platform'))}")
    return "\n".join(lines)


#: Short column names of the profile table's parts and Python items.
_PART_LABEL = {"eval": "eval", "crossing": "cross", "ipopt": "ipopt", "python": "python"}
_ITEM_LABEL = {"reference": "ref", "before_solve": "before", "parameters": "params",
               "guess": "guess", "solver_glue": "glue", "finish": "finish", "profiling": "prof"}


def format_profile(profile: dict[str, Any]) -> str:
    """The profile section as text: per controller, backend and start, the four parts' shares
    of the summed wall time (%), the median solve, callbacks and Rust calls per IPOPT
    iteration, CPU / wall; then the Python items' shares (%)."""
    head = (f"{'controller':<10} {'backend':<7} {'start':<5} {'solve ms':>8} "
            + " ".join(f"{_PART_LABEL[k] + ' %':>8}" for k in PARTS)
            + f" {'cb/it':>6} {'rust/it':>7} {'cpu/wall':>8}")
    lines = ["where the solves spend their time (shares of the wall time; eval = Rust calls "
             "on rust, CasADi's SX functions on casadi)", head, "-" * len(head)]
    items = []
    for name, per_backend in profile.items():
        for backend, per_start in per_backend.items():
            for start, p in per_start.items():
                if not p:
                    continue
                sh = p["shares"]
                lines.append(
                    f"{name:<10} {backend:<7} {start:<5} {p['total_ms_median']:>8.2f} "
                    + " ".join(f"{100 * sh[k]:>8.1f}" for k in PARTS)
                    + f" {p['callbacks_per_iteration'].get('total', 0.0):>6.2f}"
                    f" {p['rust_calls_per_iteration'].get('total', 0.0):>7.2f}"
                    f" {p['cpu_over_wall']:>8.2f}"
                )
                if p["trims_new"] and p["steady_n"]:
                    lines.append(
                        f"{'':<10} {'':<7} {start + '*':<5} {'':>8} "
                        + " ".join(f"{100 * p['steady_shares'][k]:>8.1f}" for k in PARTS)
                        + f"   (* the {p['steady_n']} of {p['n']} solves without a new trim)"
                    )
                items.append(
                    f"{name:<10} {backend:<7} {start:<5} "
                    + " ".join(f"{100 * p['python_shares'][k]:>6.1f}" for k in PYTHON_ITEMS)
                    + f" {100 * p['crossing_shares']['py_glue']:>7.1f}"
                    f" {100 * p['crossing_shares']['dispatch']:>8.1f} {p['trims_new']:>5d}"
                )
    ihead = (f"{'controller':<10} {'backend':<7} {'start':<5} "
             + " ".join(f"{_ITEM_LABEL[k]:>6}" for k in PYTHON_ITEMS)
             + f" {'pyglue':>7} {'dispatch':>8} {'trims':>5}")
    title = ("the python part's items and the crossing's (% of the wall time; trims: solves "
             "with a new trim)")
    return "\n".join([*lines, title, ihead, "-" * len(ihead), *items])
