"""The installed package: extension module present and the CLI wired."""

import subprocess
import sys

import gemsmpc
import pytest
from gemsmpc import _core
from gemsmpc.cli import build_parser

# an end-to-end job of the command line: run once, not in the test command's second pass
# with other kernel sets (`-m "not pipeline"`: its exact assertions are same-path ones,
# resume and file round trips; the numerics it drives are tested across kernels elsewhere)
pytestmark = pytest.mark.pipeline


def test_extension_version_matches_package() -> None:
    assert _core.__version__ == gemsmpc.__version__
    assert gemsmpc.__version__.count(".") == 2


def test_cli_help_lists_every_command() -> None:
    parser = build_parser()
    text = parser.format_help()
    from gemsmpc.cli import COMMANDS

    for name in COMMANDS:
        assert name in text


def test_console_entry_point_runs() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "gemsmpc.cli", "--help"], capture_output=True, text=True
    )
    assert out.returncode == 0
    assert "gemsmpc" in out.stdout
