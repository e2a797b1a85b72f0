"""The package's error types, in one place.

Every error a user can cause (bad input, a damaged file, a study folder in use or holding
another study) is a `GemsmpcError`, a `ValueError` whose message names the problem; the CLI
prints it as one line. Anything else escaping is a bug.
"""

from __future__ import annotations


class GemsmpcError(ValueError):
    """Base of the package's errors (a ValueError: bad input or bad files)."""


class DatasetError(GemsmpcError):
    """A dataset directory is missing, incomplete, corrupt or inconsistent."""


class ModelFileError(GemsmpcError):
    """A model directory is missing, corrupt or inconsistent (the message names the problem)."""


class StudyMismatchError(GemsmpcError):
    """The study directory holds a study with other settings."""


class MissingExtraError(GemsmpcError, ImportError):
    """An optional extra of the package is not installed (the message names the extra and
    the command that installs it). Both an ImportError (what the Python API raises for a
    missing package) and a GemsmpcError (the CLI prints one line, exit code 2)."""


class SystemFileError(GemsmpcError):
    """A system file (or a `System` built in Python) is invalid, or its plant cannot be
    built; the message is one line, "FILE: KEY: problem"."""


class LogFileError(GemsmpcError):
    """A log file given to `gemsmpc import` cannot be turned into a dataset (unreadable,
    a missing or duplicate column, a bad value, too few records...); the message is one
    line, "FILE: problem", naming the row and the column where there is one."""
