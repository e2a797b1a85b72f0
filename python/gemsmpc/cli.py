"""The `gemsmpc` command line: one subcommand per stage of the study."""

from __future__ import annotations

import argparse
import importlib
import sys

# Each entry is a module in `gemsmpc.commands` with `add_parser(subparsers)` and `run(args)`.
COMMANDS: list[str] = ["data", "train", "bench", "study", "report", "paper"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gemsmpc",
        description="GEM-SMPC: generative stochastic MPC of a virtual HCCI engine.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        module = importlib.import_module(f"gemsmpc.commands.{name}")
        p = module.add_parser(sub)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print("gemsmpc: interrupted", file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError, OSError) as exc:
        print(f"gemsmpc {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
