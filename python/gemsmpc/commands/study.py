"""`gemsmpc study`: the closed-loop Monte Carlo study (resumable, parallel, paired)."""

from __future__ import annotations

import argparse
import json
import os
import warnings
from pathlib import Path
from typing import Any

from gemsmpc.commands import int_at_least
from gemsmpc.controllers import table
from gemsmpc.experiments.protocol import START_POLICIES, StudySettings


def controller_list(text: str) -> tuple[str, ...]:
    """Controller names (a deprecated alias: its row's name, with a warning)."""
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if not names:
        raise argparse.ArgumentTypeError("give at least one controller")
    out = []
    for n in names:
        try:
            out.append(table.entry(n).name)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    if len(set(out)) != len(out):
        raise argparse.ArgumentTypeError(f"duplicate controller in {text!r}")
    return tuple(out)


def _values(text: str, what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{what}: expected comma-separated numbers, got {text!r}"
        ) from None
    if not values:
        raise argparse.ArgumentTypeError(f"{what}: give at least one value")
    return values


def _cycle(text: str, what: str) -> int:
    try:
        c = int(text.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: the first cycle must be an integer, got "
                                         f"{text.strip()!r}") from None
    if c < 0:
        raise argparse.ArgumentTypeError(f"{what}: the first cycle must be >= 0, got {c}")
    return c


def reference_rows(text: str) -> tuple[tuple[int, tuple[float, ...]], ...]:
    """`--reference "0:7,2.8;30:7,2.2"`: rows CYCLE:V1,V2,... (one value per tracked state)
    separated by semicolons."""
    rows = []
    for i, part in enumerate(p for p in text.split(";") if p.strip()):
        cycle, sep, values = part.partition(":")
        if not sep:
            raise argparse.ArgumentTypeError(
                f"row {i}: expected CYCLE:V1,V2,... (e.g. 0:7,2.8;30:7,2.2), got {part.strip()!r}"
            )
        rows.append((_cycle(cycle, f"row {i}"), _values(values, f"row {i}")))
    if not rows:
        raise argparse.ArgumentTypeError("give at least one row CYCLE:V1,V2,...")
    return tuple(rows)


def reference_step(text: str) -> tuple[int, tuple[float, ...]]:
    """`--step CYCLE=V1,V2`: one row of the reference schedule."""
    cycle, sep, values = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected CYCLE=V1,V2,... (e.g. 30=7,2.2), got {text!r}")
    return _cycle(cycle, "step"), _values(values, "step")


def start_value(text: str) -> str | tuple[float, ...]:
    """`--start`: trim, safe or comma-separated state values."""
    if text in START_POLICIES:
        return text
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"invalid choice: {text!r} (choose from {', '.join(START_POLICIES)}, or give the "
            "start state's values, comma-separated)"
        ) from None
    return values


def add_study_options(p: argparse.ArgumentParser) -> None:
    """The protocol options shared by `study` and `paper`."""
    d = StudySettings(controllers=table.PAPER)
    p.add_argument(
        "--reference",
        type=reference_rows,
        default=None,
        metavar="ROWS",
        help="reference schedule of the system's tracked states: rows CYCLE:V1,V2,... "
        "separated by ';', each held until the next (default: the system file's "
        "[reference] schedule; the virtual engine: "
        + ";".join(f"{c}:{','.join(f'{v:g}' for v in vals)}" for c, vals in d.schedule)
        + ")",
    )
    p.add_argument(
        "--step",
        type=reference_step,
        action="append",
        default=None,
        metavar="CYCLE=V1,V2",
        help="one row of the reference schedule (repeat the option; instead of --reference)",
    )
    p.add_argument(
        "--segment",
        type=int_at_least(1),
        default=None,
        help="cycles per row of the reference schedule: row i starts at cycle i*SEGMENT "
        "(default: the rows' own first cycles)",
    )
    p.add_argument(
        "--start",
        type=start_value,
        default=None,
        metavar="trim|safe|X1,X2,...",
        help="start state: trim = the plant's steady state holding the first reference; "
        "safe = its steady state under the safe input; or the state's values (default: the "
        "system file's [reference] start; the virtual engine: trim)",
    )
    p.add_argument(
        "--controller-config",
        type=Path,
        default=None,
        metavar="JSON",
        help="JSON file {controller or \"*\": {ControllerConfig field: value}}: changes to the "
        "controllers' defaults (\"*\" applies to all)",
    )
    p.add_argument(
        "--workers",
        type=int_at_least(1),
        default=os.cpu_count() or 1,
        help="local worker processes (default: CPU count); 1 runs in this process",
    )
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="run on a Dask cluster (e.g. tcp://host:8786) instead of local processes",
    )
    p.add_argument(
        "--plan-check-draws",
        type=int_at_least(0),
        default=d.plan_check_draws,
        help="Monte Carlo draws per step of the plan check of the sample controllers after "
        f"every solve (0: off; default {d.plan_check_draws})",
    )
    p.add_argument(
        "--plan-check-every",
        type=int_at_least(1),
        default=d.plan_check_every,
        metavar="K",
        help="check the plans of cycle k of run r only when (k + r) mod K = 0: a stratified "
        f"sample of the cycles, K times fewer checks (default {d.plan_check_every}: every cycle)",
    )
    p.add_argument("--bootstrap", type=int_at_least(1), default=2000, help="bootstrap resamples")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "study",
        help="closed-loop Monte Carlo study of the controllers",
        description="Closed-loop Monte Carlo study on the system (--system; default the "
        "virtual engine): R paired runs per controller (run r has the same plant noise for "
        "every controller), one Parquet file per (controller, run) written as it finishes; "
        "rerun the same command to resume.",
    )
    p.add_argument("--models", type=Path, default=None, help="trained models directory")
    p.add_argument(
        "--controllers",
        type=controller_list,
        default=table.PAPER,
        help="comma-separated, from: "
        + "; ".join(f"{e.name} = {e.help}" for e in table.TABLE.values())
        + f" (default {','.join(table.PAPER)})",
    )
    d = StudySettings(controllers=table.PAPER)
    p.add_argument(
        "--runs", type=int_at_least(1), default=d.runs, help=f"runs per controller ({d.runs})"
    )
    p.add_argument(
        "--cycles", type=int_at_least(1), default=d.cycles, help=f"cycles per run ({d.cycles})"
    )
    p.add_argument("--seed", type=int_at_least(0), default=0, help="study seed (0)")
    p.add_argument("--out", type=Path, required=True, help="study directory")
    p.add_argument(
        "--policy",
        type=Path,
        default=None,
        metavar="DIR",
        help="policy directory of gem-policy (a `gemsmpc policy` output); its file's "
        "SHA-256 enters the study settings",
    )
    add_study_options(p)
    return p


def read_controller_config(path: Path | None) -> dict[str, Any]:
    if path is None:
        return {}
    try:
        cfg = json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"--controller-config {path}: not valid JSON ({exc})") from exc
    if not isinstance(cfg, dict) or not all(isinstance(v, dict) for v in cfg.values()):
        raise ValueError(f"--controller-config {path}: expected {{controller: {{...}}}}")
    return cfg


def with_policy(config: dict[str, Any], controllers: tuple[str, ...],
                policy: Path | None, models: Path | None = None) -> dict[str, Any]:
    """`config` with gem-policy's `policy` (absolute path) and `policy_sha256` from `--policy`."""
    if policy is None:
        return config
    if "gem-policy" not in controllers:
        raise ValueError("--policy is the policy of gem-policy: add gem-policy to --controllers")
    from gemsmpc.models.io import models_hash
    from gemsmpc.policy.file import load_policy, policy_sha256

    pf = load_policy(policy)  # a clear error for a bad directory or file
    if models is not None and pf.info.get("models_sha256") not in (None, models_hash(models)):
        warnings.warn(f"--policy {policy} was trained on other models than --models {models} "
                      "(models_sha256 differs): its exact fallback and the paired GEM-SMPC "
                      "use --models", stacklevel=2)
    own = {**config.get("gem-policy", {}), "policy": str(Path(policy).resolve()),
           "policy_sha256": policy_sha256(policy)}
    return {**config, "gem-policy": own}


def reference_from_args(args: argparse.Namespace, system: Any) -> dict[str, Any]:
    """The reference keywords of `StudySettings` from --reference / --step and --segment.

    # Errors
    ValueError (one line) for --reference and --step at once.
    """
    rows, steps = getattr(args, "reference", None), getattr(args, "step", None)
    if rows and steps:
        raise ValueError("--reference and --step: give the reference in one form")
    out: dict[str, Any] = {}
    if steps:
        out["schedule"] = tuple(sorted(steps, key=lambda r: r[0]))
    elif rows:
        out["schedule"] = rows
    if getattr(args, "segment", None) is not None:
        out["segment"] = args.segment
    return out


def settings_from_args(args: argparse.Namespace) -> StudySettings:
    from gemsmpc.system import load_system

    system = load_system(getattr(args, "system", None))
    controllers = tuple(args.controllers)
    config = with_policy(read_controller_config(args.controller_config), controllers,
                         getattr(args, "policy", None), getattr(args, "models", None))
    return StudySettings(
        controllers=tuple(args.controllers),
        runs=args.runs,
        cycles=args.cycles,
        seed=args.seed,
        start=args.start,
        controller_config=config,
        plan_check_draws=args.plan_check_draws,
        plan_check_every=args.plan_check_every,
        system=system,
        **reference_from_args(args, system),
    )


def run(args: argparse.Namespace) -> int:
    from gemsmpc.experiments.protocol import check_study_memory
    from gemsmpc.experiments.runner import run_study
    from gemsmpc.experiments.summary import summarize

    settings = settings_from_args(args)
    check_study_memory(settings, args.bootstrap)  # the summary too, before anything runs
    res = run_study(
        settings,
        args.out,
        models_dir=args.models,
        workers=args.workers,
        scheduler=args.scheduler,
        progress=not args.no_progress,
    )
    verb = "resumed" if res.resumed else "created"
    print(
        f"study {verb} in {res.study_dir}: {len(res.computed)} runs computed, "
        f"{res.skipped} already finished"
    )
    summary = summarize(res.study_dir, n_boot=args.bootstrap)
    print(format_summary(summary, settings.system))
    return 0


def format_summary(summary: dict[str, Any], system: Any = None) -> str:
    """Short text table of a summary (one line per controller): the variance of the first
    tracked state, the declared share metrics, the RMSE of every tracked state (labels of
    `system`, default the virtual engine)."""
    from gemsmpc.system import load_system

    system = load_system(system)
    tracked = system.reference.tracked
    labels = dict(zip(system.state_names, system.state_labels, strict=True))
    cols: list[tuple[str, str, bool]] = [(f"var {labels[tracked[0]]}", f"{tracked[0]}_variance",
                                          False)]
    for m in system.metrics:
        if m.kind == "input_effort":
            cols.append(("effort", m.name, False))
            continue
        who = "" if m.state == tracked[0] else labels[m.state] + " "
        if m.kind in ("mean_excess", "max_excess"):
            what = "exc" if m.kind == "mean_excess" else "maxexc"
            cols.append((f"{who}{what}>{m.threshold:g}", m.name, False))
            continue
        op = ">=" if m.kind == "share_ge" else "<="
        cols.append((f"{who}{op}{m.threshold:g}", m.name, True))
    cols += [(f"RMSE {labels[t]}", f"rmse_{t}", False) for t in tracked]

    def cell(head: str, value: Any, share: bool) -> str:
        w = max(len(head), 7 if share else 9)
        if value is None:
            return f"{'—':>{w}}"
        return f"{100 * value:>{w - 1}.2f}%" if share else f"{value:>{w}.4f}"

    head = " ".join(f"{h:>{max(len(h), 7 if sh else 9)}}" for h, _, sh in cols)
    lines = [f"{'controller':<10} {'runs':>4} {head} {'t mean [ms]':>11} {'fail':>5}"]
    checks = []
    for name, m in summary["controllers"].items():
        row = " ".join(cell(h, m.get(k), sh) for h, k, sh in cols)
        lines.append(
            f"{name:<10} {m['runs']:>4} {row} "
            f"{1e3 * m['solve_time_s']['mean']:>11.2f} {m['failures']:>5}"
        )
        c = m.get("plan_check")
        if c:
            checks.append(
                f"{name:<10} {c['cycles']:>6} {c['rel_error']['median']:>9.3f} "
                f"{c['rel_error']['p95']:>9.3f} {100 * c['within_0.1_or_0.01']:>7.1f}% "
                f"{100 * c['u_out_share']['median']:>8.2f}% {c['min_weight']:>10.3g}"
            )
    if checks:
        lines.append(
            f"{'plan check':<10} {'cycles':>6} {'rel med':>9} {'rel p95':>9} "
            f"{'within':>8} {'u out':>9} {'min weight':>10}   (OCP objective vs Monte Carlo;"
            " within 10 % or 0.01; sample inputs outside the box)"
        )
        lines += checks
    return "\n".join(lines)
