"""Subcommands of the `gemsmpc` CLI, one module each, and their shared argument types."""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable
from pathlib import Path


def int_at_least(minimum: int) -> Callable[[str], int]:
    """argparse type: an integer >= `minimum`, with a message naming the problem."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    return parse


def distinct_ints(minimum: int) -> Callable[[str], tuple[int, ...]]:
    """argparse type: comma-separated distinct integers >= `minimum` ("5000,15000"), in the
    order given, with a message naming the bad entry."""
    check = int_at_least(minimum)

    def parse(text: str) -> tuple[int, ...]:
        parts = [p.strip() for p in text.split(",")]
        if not text.strip() or any(not p for p in parts):
            raise argparse.ArgumentTypeError(
                f"must be comma-separated integers, got {text!r}")
        values = []
        for p in parts:
            try:
                values.append(check(p))
            except argparse.ArgumentTypeError as exc:
                raise argparse.ArgumentTypeError(f"{p!r} in {text!r}: {exc}") from None
        dup = sorted({v for v in values if values.count(v) > 1})
        if dup:
            raise argparse.ArgumentTypeError(
                f"duplicate value{'s' if len(dup) > 1 else ''} "
                f"{', '.join(map(str, dup))} in {text!r}")
        return tuple(values)

    return parse


def check_output_file(path: Path, option: str) -> None:
    """ValueError unless a file can be written at `path`: it is not a directory, and its
    nearest existing ancestor is a writable directory (nothing is created). Commands call it
    before their work, so a bad output path fails at once, not after the work."""
    if path.is_dir():
        raise ValueError(f"{option} {path} is a directory; give the path of the file to write")
    if path.exists() and not os.access(path, os.W_OK):
        raise ValueError(f"{option} {path}: the file is not writable")
    parent = path.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"{option} {path}: {parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{option} {path}: the directory {parent} is not writable")


#: The `--system` of every subcommand when none is given.
DEFAULT_SYSTEM = "virtual-engine"


def add_system_option(parser: argparse.ArgumentParser) -> None:
    """Add `--system NAME|FILE` (a shipped system's name or a TOML system file). argparse
    keeps the text; `load_system_arg` replaces it with the loaded System after parsing, so a
    bad file is one error line (exit code 2) rather than argparse's usage block."""
    parser.add_argument(
        "--system",
        default=DEFAULT_SYSTEM,
        metavar="NAME|FILE",
        help=f"the controlled system: a shipped name or a system file (default {DEFAULT_SYSTEM})",
    )


def load_system_arg(args: argparse.Namespace) -> None:
    """Replace `args.system` (text) by the loaded `gemsmpc.System`, and check that its plant
    can be built (`System.make_plant`), so a bad system fails before any work.
    SystemFileError (a ValueError naming the file and the key: exit code 2) for a bad one."""
    from gemsmpc.system import System, load_system

    spec = getattr(args, "system", DEFAULT_SYSTEM)
    if not isinstance(spec, System):
        system = load_system(spec)
        system.make_plant()
        args.system = system
