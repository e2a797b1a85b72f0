"""`gemsmpc bench`: solve times of the four controllers on both backends and of the do-mpc
multistage controller on its own (JSON + table)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gemsmpc.commands import check_output_file
from gemsmpc.controllers.table import BENCH
from gemsmpc.fileio import atomic_write_text


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "bench",
        help="time the controllers' solves (cold/warm, rust/casadi)",
        description=(
            "Solve-time benchmark: every controller on both backends (the do-mpc multistage "
            "controller on its own), cold and warm-started, over states recorded from a "
            "GEM-SMPC closed loop on the models' system (--system: the virtual engine by "
            "default; the models must have been trained for it)."
        ),
    )
    p.add_argument("--models", required=True, type=Path, help="directory of trained models")
    p.add_argument("--out", required=True, type=Path, help="JSON file to write")
    p.add_argument("--quick", action="store_true", help="10 states instead of 60 (tests)")
    p.add_argument("--states", type=int, default=None, help="number of states (default 60)")
    p.add_argument("--seed", type=int, default=0, help="plant noise seed of the closed loop")
    p.add_argument(
        "--controllers",
        default=",".join(BENCH),
        help=f"comma-separated subset of {','.join(BENCH)}",
    )
    p.add_argument("--backends", default="rust,casadi", help="comma-separated subset")
    p.add_argument(
        "--controller-config",
        type=Path,
        default=None,
        metavar="JSON",
        help="JSON file {controller or \"*\": {ControllerConfig field: value}} (as for study), "
        "e.g. the paper's estimator: {\"*\": {\"pce_estimator\": \"paper\", "
        "\"input_saturation\": 0, \"covariance_jitter\": 0}}",
    )
    p.add_argument(
        "--profile",
        action="store_true",
        help="split each controller's solves into Rust evaluation, callback crossing, IPOPT "
        "and per-solve Python work (the JSON's 'profile' and a second table); changes no "
        "result",
    )
    p.add_argument(
        "--no-ablation",
        action="store_true",
        help="skip the warm-start variants (always skipped with --quick)",
    )
    return p


def run(args: argparse.Namespace) -> int:
    from gemsmpc.commands import load_system_arg
    from gemsmpc.commands.study import read_controller_config
    from gemsmpc.experiments.benchmark import format_table, run_benchmark
    from gemsmpc.models import load_models

    names = [c.strip() for c in args.controllers.split(",") if c.strip()]
    bad = [c for c in names if c not in BENCH]
    if bad or not names:
        raise ValueError(f"--controllers: unknown {bad}; choose from {', '.join(BENCH)}")
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    if not backends or any(b not in ("rust", "casadi") for b in backends):
        raise ValueError(f"--backends: choose from rust, casadi; got {args.backends!r}")
    n = args.states if args.states is not None else (10 if args.quick else 60)
    if n < 1:
        raise ValueError(f"--states: must be >= 1, got {n}")
    if not args.models.is_dir():
        raise FileNotFoundError(f"--models: no such directory: {args.models}")
    per = read_controller_config(args.controller_config)
    load_system_arg(args)
    check_output_file(args.out, "--out")  # before the benchmark, not after it
    models = load_models(args.models)
    result = run_benchmark(
        models,
        n_states=n,
        seed=args.seed,
        controllers=names,
        backends=backends,
        progress=lambda s: print(s, file=sys.stderr),
        ablation=not (args.quick or args.no_ablation),
        controller_config=per,
        system=args.system if getattr(args, "system", None) is not None else None,
        profile=args.profile,
    )
    atomic_write_text(args.out, json.dumps(result, indent=2) + "\n")
    print(format_table(result))
    print(f"wrote {args.out}")
    return 0
