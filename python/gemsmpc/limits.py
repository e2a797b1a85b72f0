"""Up-front memory estimates: a job that cannot fit is refused before it allocates anything.

A count from the command line (`--cycles`, `--runs`, `--bootstrap`, `--eval-samples`,
`--states`) decides how much memory a job needs. Each stage estimates its need from its
counts (a documented number of bytes per cycle, run or sample, measured with some margin)
and `check_memory` compares the estimate with the machine's physical memory: a job that
needs more can never finish, and is refused with one line naming the counts
(`ResourceLimitError`) instead of a `MemoryError` traceback from deep inside numpy, or the
kernel's OOM killer, hours later. The estimates are deliberately simple upper bounds of
the dominant terms; a job that fits the check may still be too big for the memory that is
free at the time.

`GEMSMPC_MEMORY_LIMIT` (bytes, with an optional K/M/G/T suffix) replaces the physical
memory as the limit.
"""

from __future__ import annotations

import os

#: Environment variable that sets the memory limit (bytes; K, M, G, T suffixes: powers of 1024).
LIMIT_ENV = "GEMSMPC_MEMORY_LIMIT"


class ResourceLimitError(MemoryError):
    """A job would need more memory than the machine has (the message, one line, names the
    counts that decide it). A `MemoryError`, so `except MemoryError` catches it too."""


def format_bytes(n: float) -> str:
    """`n` bytes in binary units with three significant digits ("14.2 PiB")."""
    units = ("B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB")
    value = float(n)
    for unit in units:
        if abs(value) < 1024.0 or unit == units[-1]:
            return f"{value:.3g} {unit}" if unit != "B" else f"{int(value)} B"
        value /= 1024.0
    return f"{value:.3g} {units[-1]}"  # pragma: no cover


def _parse_size(text: str) -> int:
    t = text.strip().upper().removesuffix("B").removesuffix("I")
    factor = 1
    for i, suffix in enumerate("KMGTP", start=1):
        if t.endswith(suffix):
            t, factor = t[:-1], 1024**i
            break
    value = float(t) * factor
    if not value > 0:
        raise ValueError
    return int(value)


def memory_limit() -> int | None:
    """The limit in bytes: `GEMSMPC_MEMORY_LIMIT` if set, else the physical memory (None if
    unknown)."""
    env = os.environ.get(LIMIT_ENV)
    if env:
        try:
            return _parse_size(env)
        except ValueError:
            raise ValueError(
                f"{LIMIT_ENV}={env!r}: expected a positive number of bytes, e.g. 8G"
            ) from None
    try:
        pages, size = os.sysconf("SC_PHYS_PAGES"), os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):
        return None
    return int(pages) * int(size) if pages > 0 and size > 0 else None


def check_memory(need_bytes: float, what: str, hint: str = "") -> None:
    """Raise `ResourceLimitError` if `what` would need more than `memory_limit()` bytes.

    `what` names the job and its counts ("a campaign of 10^15 cycles (--cycles)"); `hint`
    says what to reduce.
    """
    limit = memory_limit()
    if limit is None or need_bytes <= limit:
        return
    source = f"the limit {LIMIT_ENV}" if os.environ.get(LIMIT_ENV) else "this machine's memory"
    raise ResourceLimitError(
        f"{what} would need about {format_bytes(need_bytes)} of memory, more than "
        f"{source} ({format_bytes(limit)}){'; ' + hint if hint else ''}"
    )
