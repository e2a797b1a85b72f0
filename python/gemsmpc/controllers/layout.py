"""Named slices of the OCP vectors (the NLP objects' `var_layout` / `con_layout`) and the
receding-horizon shift built from them.

A layout is a list of (name, start, length); names are `<kind>_<step>` (e.g. "u_0", "x_2",
"L_1", "mean_3", "x_hi_1") or plain (e.g. "s"). Shifting by one step moves every `<kind>_<i>`
entry to `<kind>_<i−1>`; the last step of each kind keeps its value (there is nothing beyond
the horizon to shift in), plain entries are kept. So v' = v[shift_index(layout, n)].
"""

from __future__ import annotations

import re
from collections.abc import Iterable

import numpy as np

_STEP = re.compile(r"^(.*)_(\d+)$")

Layout = list[tuple[str, int, int]]


def as_layout(raw: Iterable) -> Layout:
    """A layout from the binding's list of (name, start, length) tuples, typed."""
    return [(str(name), int(start), int(length)) for name, start, length in raw]


def slices(layout: Layout) -> dict[str, slice]:
    """name → slice into the vector."""
    return {name: slice(s, s + n) for name, s, n in layout}


def step_index(layout: Layout, kinds: Iterable[str], min_step: int = 0) -> np.ndarray:
    """Indices (entries, length) into the vector: one row per `<kind>_<i>` entry with kind in
    `kinds` and i >= `min_step`, in layout order; ValueError if their lengths differ."""
    want = set(kinds)
    rows = []
    for name, start, length in layout:
        m = _STEP.match(name)
        if m and m.group(1) in want and int(m.group(2)) >= min_step:
            rows.append(np.arange(start, start + length))
    if len({r.size for r in rows}) > 1:
        raise ValueError(f"layout: the entries of {sorted(want)} differ in length")
    return np.array(rows, dtype=int) if rows else np.zeros((0, 0), dtype=int)


def shift_index(layout: Layout, size: int) -> np.ndarray:
    """Index array `src` (size,) with shifted[k] = original[src[k]] (see module doc)."""
    src = np.arange(size)
    by_key: dict[tuple[str, int], tuple[int, int]] = {}
    for name, start, length in layout:
        m = _STEP.match(name)
        if m:
            by_key[(m.group(1), int(m.group(2)))] = (start, length)
    covered = np.zeros(size, dtype=bool)
    for name, start, length in layout:
        if start < 0 or start + length > size:
            raise ValueError(f"layout entry {name!r} [{start}, {start + length}) outside 0..{size}")
        covered[start : start + length] = True
        m = _STEP.match(name)
        if not m:
            continue
        nxt = by_key.get((m.group(1), int(m.group(2)) + 1))
        if nxt is not None:
            if nxt[1] != length:
                raise ValueError(f"layout: {name!r} and its successor differ in length")
            src[start : start + length] = np.arange(nxt[0], nxt[0] + length)
    if not covered.all():
        raise ValueError("layout does not cover the vector")
    return src
