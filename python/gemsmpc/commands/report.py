"""`gemsmpc report`: figures, tables (with CIs, beside the paper's) and solve times of a study."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from gemsmpc.commands import int_at_least


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "report",
        help="report of a closed-loop study (report.md, report.html, PNG figures)",
        description="Write report.md, a self-contained report.html and the PNG figures of a "
        "study directory (finished runs; partial studies are labelled as such), labelled from "
        "the study's system (recorded in its manifest; --system is not used).",
    )
    p.add_argument("--study", type=Path, required=True, help="study directory")
    p.add_argument("--out", type=Path, required=True, help="report directory")
    p.add_argument(
        "--models",
        type=Path,
        default=None,
        help="models directory whose figures to include (default: the study's)",
    )
    p.add_argument("--bootstrap", type=int_at_least(1), default=2000, help="bootstrap resamples")
    return p


def run(args: argparse.Namespace) -> int:
    from gemsmpc.report.document import build_report

    path = build_report(args.study, args.out, models_dir=args.models, n_boot=args.bootstrap)
    print(f"report written: {path} and {path.with_suffix('.html')}")
    return 0
