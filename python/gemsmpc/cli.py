"""The `gemsmpc` command line: one subcommand per stage of the study.

Exit codes: 0 success; 2 bad arguments or input (argparse errors, and ValueError/OSError
from a command: a bad setting, a missing or corrupt file, a refused directory); 1 any other
failure (out of memory, a study directory held by another process, an unexpected error);
130 interrupted. Every error is one line on stderr, `gemsmpc <command>: error: ...`; the
traceback is printed too with `--debug` or the environment variable `GEMSMPC_DEBUG=1`.
Warnings are one line each as well, `gemsmpc <command>: warning: ...`.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import traceback
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

# Each entry is a subcommand, a module in `gemsmpc.commands` with `add_parser(subparsers)` and
# `run(args)`, of the same name unless `_MODULES` names it (`import` is a Python keyword, and
# a module name has no hyphen).
COMMANDS: list[str] = ["data", "import", "train", "learning-curve", "bench", "policy", "export",
                       "study", "report", "paper"]
_MODULES = {"import": "import_logs", "learning-curve": "learning_curve"}
#: Environment variable that turns on tracebacks (any value but "", "0", "false", "no").
DEBUG_ENV = "GEMSMPC_DEBUG"
_MAX_MESSAGE = 600


def _version() -> str:
    from gemsmpc import __version__

    return f"gemsmpc {__version__}"


def build_parser() -> argparse.ArgumentParser:
    from gemsmpc.commands import add_system_option

    parser = argparse.ArgumentParser(
        prog="gemsmpc",
        description="GEM-SMPC: generative stochastic MPC of a virtual HCCI engine.",
        epilog=f"Errors are one line; --debug or {DEBUG_ENV}=1 adds the traceback.",
    )
    parser.add_argument("--version", action="version", version=_version())
    parser.add_argument(
        "--debug", action="store_true", help=f"print tracebacks of errors (or {DEBUG_ENV}=1)"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        module = importlib.import_module(f"gemsmpc.commands.{_MODULES.get(name, name)}")
        p = module.add_parser(sub)
        add_system_option(p)
        # also accepted after the subcommand; SUPPRESS keeps the top-level value otherwise
        p.add_argument(
            "--debug", action="store_true", default=argparse.SUPPRESS, help="print tracebacks"
        )
        p.set_defaults(_run=module.run)
    return parser


def debug_enabled(args: argparse.Namespace | None = None) -> bool:
    """`--debug` given, or `GEMSMPC_DEBUG` set to a true value."""
    if args is not None and getattr(args, "debug", False):
        return True
    return os.environ.get(DEBUG_ENV, "").strip().lower() not in ("", "0", "false", "no")


def one_line(text: str, limit: int = _MAX_MESSAGE) -> str:
    """`text` with its whitespace runs (newlines included) collapsed, at most `limit` chars."""
    line = " ".join(str(text).split())
    return line if len(line) <= limit else line[: limit - 3] + "..."


def describe(exc: BaseException) -> str:
    """One line for an exception that is not one of the package's own messages."""
    from gemsmpc.fileio import DirectoryLockedError
    from gemsmpc.limits import ResourceLimitError

    if isinstance(exc, ResourceLimitError | DirectoryLockedError):
        return one_line(str(exc))
    text = one_line(str(exc))
    if isinstance(exc, MemoryError):
        return f"out of memory ({type(exc).__name__}{': ' + text if text else ''})"
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


@contextmanager
def _one_line_warnings(command: str, debug: bool) -> Iterator[None]:
    if debug:
        yield
        return
    previous = warnings.showwarning

    def show(message: Any, category: Any, filename: Any, lineno: Any, file=None, line=None):  # type: ignore[no-untyped-def]
        print(f"gemsmpc {command}: warning: {one_line(str(message))}", file=sys.stderr)

    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = previous


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)  # argparse errors: exit code 2
    debug = debug_enabled(args)
    cmd = args.command
    try:
        with _one_line_warnings(cmd, debug):
            from gemsmpc.commands import load_system_arg

            load_system_arg(args)  # before any work: a bad --system leaves nothing behind
            return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print("gemsmpc: interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError) as exc:  # bad input: the message names the problem
        if debug:
            traceback.print_exc()
        print(f"gemsmpc {cmd}: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # anything else: one line, exit code 1
        if debug:
            traceback.print_exc()
        hint = "" if debug else f" (--debug or {DEBUG_ENV}=1 shows the traceback)"
        from gemsmpc.fileio import DirectoryLockedError
        from gemsmpc.limits import ResourceLimitError

        if isinstance(exc, ResourceLimitError | DirectoryLockedError):
            hint = ""
        print(f"gemsmpc {cmd}: error: {describe(exc)}{hint}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
