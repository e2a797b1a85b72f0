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
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if not names:
        raise argparse.ArgumentTypeError("give at least one controller")
    for n in names:
        try:
            table.entry(n)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    if len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"duplicate controller in {text!r}")
    return names


def float_list(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}"
        ) from None
    if not values:
        raise argparse.ArgumentTypeError("give at least one value")
    return values


def add_study_options(p: argparse.ArgumentParser) -> None:
    """The protocol options shared by `study` and `paper`."""
    d = StudySettings(controllers=table.PAPER)
    p.add_argument(
        "--ca50-ref", type=float, default=d.ca50_ref, help=f"CA50 reference [°CA] ({d.ca50_ref})"
    )
    p.add_argument(
        "--imep-ref",
        type=float_list,
        default=d.imep_refs,
        help="IMEP references [bar], each held for --segment cycles "
        f"({','.join(map(str, d.imep_refs))})",
    )
    p.add_argument(
        "--segment",
        type=int_at_least(1),
        default=d.segment,
        help=f"cycles per IMEP step ({d.segment})",
    )
    p.add_argument(
        "--start",
        choices=START_POLICIES,
        default="trim",
        help="start state: trim = engine steady state holding the first reference; "
        "safe = steady state under the safe input (trim)",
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
    p.add_argument("--bootstrap", type=int_at_least(1), default=2000, help="bootstrap resamples")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "study",
        help="closed-loop Monte Carlo study of the controllers",
        description="Closed-loop Monte Carlo study on the virtual engine: R paired runs per "
        "controller (run r has the same plant noise for every controller), one Parquet file "
        "per (controller, run) written as it finishes; rerun the same command to resume.",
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


def settings_from_args(args: argparse.Namespace) -> StudySettings:
    controllers = tuple(args.controllers)
    config = with_policy(read_controller_config(args.controller_config), controllers,
                         getattr(args, "policy", None), getattr(args, "models", None))
    return StudySettings(
        controllers=tuple(args.controllers),
        runs=args.runs,
        cycles=args.cycles,
        seed=args.seed,
        ca50_ref=args.ca50_ref,
        imep_refs=tuple(args.imep_ref),
        segment=args.segment,
        start=args.start,
        controller_config=config,
        plan_check_draws=args.plan_check_draws,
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
    print(format_summary(summary))
    return 0


def format_summary(summary: dict[str, Any]) -> str:
    """Short text table of a summary (one line per controller)."""
    lines = [
        f"{'controller':<10} {'runs':>4} {'var CA50':>9} {'>=13':>7} {'<=2':>7} "
        f"{'RMSE CA50':>9} {'RMSE IMEP':>9} {'t mean [ms]':>11} {'fail':>5}"
    ]
    checks = []
    for name, m in summary["controllers"].items():
        lines.append(
            f"{name:<10} {m['runs']:>4} {m['ca50_variance']:>9.4f} "
            f"{100 * m['share_ca50_ge_13']:>6.2f}% {100 * m['share_ca50_le_2']:>6.2f}% "
            f"{m['rmse_ca50']:>9.4f} {m['rmse_imep']:>9.4f} "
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
