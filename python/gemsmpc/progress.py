"""The one progress-bar helper of the package: live bars on a terminal, sparse lines in logs.

`progress_bar(...)` takes tqdm's arguments and returns a tqdm bar on stderr:

- on a terminal (or in a notebook), tqdm's usual live bar;
- otherwise (stderr redirected to a file or a pipe: CI logs, `nohup`, a cluster job),
  at most one update every `LOG_INTERVAL_S` seconds (30; `GEMSMPC_PROGRESS_INTERVAL`
  overrides it), each written as a line of its own: no carriage returns or terminal escape
  codes in the log, and no hundreds of lines per minute.

`enabled=False` (the commands' `--no-progress`) turns the bar off.
"""

from __future__ import annotations

import os
import re
import sys
from typing import IO, Any

#: Seconds between two progress lines when stderr is not a terminal.
LOG_INTERVAL_S = 30.0
#: Environment variable overriding `LOG_INTERVAL_S` (seconds).
INTERVAL_ENV = "GEMSMPC_PROGRESS_INTERVAL"

_ESCAPES = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def _isatty(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):
        return False


def _in_notebook() -> bool:
    shell = sys.modules.get("IPython")
    if shell is None:
        return False
    try:
        ip = shell.get_ipython()  # type: ignore[attr-defined]
    except Exception:
        return False
    return ip is not None and "IPKernelApp" in getattr(ip, "config", {})


def log_interval() -> float:
    """Seconds between progress lines in a log (`GEMSMPC_PROGRESS_INTERVAL` or 30)."""
    text = os.environ.get(INTERVAL_ENV)
    if text:
        try:
            value = float(text)
        except ValueError:
            raise ValueError(f"{INTERVAL_ENV}={text!r}: expected a number of seconds") from None
        if value >= 0:
            return value
    return LOG_INTERVAL_S


class _LineStream:
    """A file for tqdm that writes each bar update as one plain line."""

    def __init__(self, stream: IO[str]) -> None:
        self._stream = stream

    def write(self, text: str) -> int:
        line = _ESCAPES.sub("", text).replace("\r", "").strip()
        if line:
            self._stream.write(line + "\n")
        return len(text)

    def flush(self) -> None:
        try:
            self._stream.flush()
        except (AttributeError, ValueError, OSError):
            pass

    def isatty(self) -> bool:
        return False


def progress_bar(iterable: Any = None, *, enabled: bool = True, **kwargs: Any) -> Any:
    """A tqdm bar (tqdm's keyword arguments) for a terminal or a log (module doc)."""
    stream = kwargs.pop("file", None) or sys.stderr
    if not enabled:
        from tqdm import tqdm

        return tqdm(iterable, disable=True, **kwargs)
    if _isatty(stream) or _in_notebook():
        from tqdm.auto import tqdm as auto_tqdm

        return auto_tqdm(iterable, file=stream, **kwargs)
    from tqdm import tqdm

    interval = log_interval()
    kwargs["mininterval"] = max(float(kwargs.get("mininterval", 0.0)), interval)
    kwargs.setdefault("maxinterval", max(interval, 10.0))
    kwargs.setdefault("ncols", 80)
    kwargs.setdefault("ascii", True)
    kwargs["dynamic_ncols"] = False
    kwargs["leave"] = True  # a log keeps its last line
    return _log_bar_class()(iterable, file=_LineStream(stream), **kwargs)


def _log_bar_class() -> type:
    """tqdm whose postfix and description updates wait for the next interval: tqdm's
    `set_postfix` / `set_postfix_str` / `set_description` refresh at once by default, which
    would write a log line per training epoch whatever `mininterval` says."""
    from tqdm import tqdm

    class _LogBar(tqdm):  # type: ignore[misc]
        def set_postfix(self, ordered_dict: Any = None, refresh: bool = False,
                        **kwargs: Any) -> None:
            super().set_postfix(ordered_dict, refresh=False, **kwargs)

        def set_postfix_str(self, s: str = "", refresh: bool = False) -> None:
            super().set_postfix_str(s, refresh=False)

        def set_description(self, desc: str | None = None, refresh: bool = False) -> None:
            super().set_description(desc, refresh=False)

        def set_description_str(self, desc: str | None = None, refresh: bool = False) -> None:
            super().set_description_str(desc, refresh=False)

    return _LogBar
