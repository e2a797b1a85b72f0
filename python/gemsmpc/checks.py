"""Validation helpers shared by the configuration dataclasses (errors name the field)."""

from __future__ import annotations

import math
from typing import Any


def positive_number(value: Any, name: str, allow_zero: bool = False) -> float:
    """`value` as a finite float > 0 (>= 0 with `allow_zero`); ValueError naming `name`."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ValueError(f"{name}: must be {'>= 0' if allow_zero else '> 0'} and finite, got {v}")
    return v


def is_int(value: Any) -> bool:
    """True for an integer that is not a bool (JSON `true` and `1.0` are not integers)."""
    return isinstance(value, int) and not isinstance(value, bool)


def check_format_version(
    value: Any,
    expected: int,
    where: str,
    error: type[Exception] = ValueError,
    key: str = "format_version",
) -> None:
    """Raise `error` unless `value` is the integer `expected` (not a bool, not a float:
    `true == 1` and `1.0 == 1` in Python, but they are not this file format's version)."""
    if not is_int(value) or value != expected:
        kind = "" if is_int(value) else f" (a {type(value).__name__}, not an integer)"
        raise error(f"{where}: {key} {value!r}{kind} not supported (expected {expected})")
