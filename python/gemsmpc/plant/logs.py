"""A plant's own logs as a dataset: what `gemsmpc import` reads, checks and builds.

A log is a time-ordered table, CSV (comma-separated, a header row of column names) or
Apache Parquet, one row per cycle (or sample): the system's states x_i and the inputs u_i
applied in that cycle, under the system's names or others (`mapping`), in any column
order, other columns ignored. Optionally a cycle column (integers, strictly increasing) and
a failure column (bool, 0/1 or true/false: the row's state is a failure).

Records
    (x_k, u_k, x_{k+1}) from two consecutive rows; with a cycle column only rows whose cycles
    differ by exactly 1 pair up, so a missing cycle (a gap) breaks the pair (without one,
    every row follows the one before it, and a row dropped for an invalid value is a gap
    too). A record's cycle is its first row's; its failure flag that of x_{k+1}: the failure
    column's value there, else the system's `[failure]` rule on x_{k+1}. No safety filter
    ran: `safety` is false throughout.

Split
    Time-ordered, like the campaign's: the last ceil(test_share · n) records test, the ones
    before train (test_share 0.2: floor(0.8 n) train, the campaign's rule).

Checks (each a `LogFileError`, one line, "FILE: problem", naming the line or row and the
column): an empty file or one without data rows; a truncated or corrupt Parquet file; a CSV
with another delimiter, without a header row or with the header row further down; a missing
or duplicate column; a value that is not a number; NaN, inf or an empty value (refused, or
its rows dropped with `drop_invalid`, and counted); a cycle column that is not strictly
increasing or not integer; a column (state or input) with more than `max_outside` of its
values outside the system's box (a unit or mapping error, most likely); fewer usable
records than `gemsmpc train` needs (`MIN_TRAIN_RECORDS` training, `MIN_TEST_RECORDS` test).
Rows are numbered from 1 without the header; in a CSV the line of the file is named too.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from gemsmpc.errors import LogFileError
from gemsmpc.plant.campaign import Records, failure_count_key, operating_point_counts

F64 = npt.NDArray[np.float64]
Bool = npt.NDArray[np.bool_]

#: File name endings read, and their format.
LOG_FORMATS = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet"}
#: Default share of the records (the last ones) in the test split.
DEFAULT_TEST_SHARE = "0.2"
#: Default largest share of a column's values outside the system's box. A constraint box is
#: not a data range (the engine's own 50,000-cycle campaign has 17 % of its CA50 values
#: outside [2, 13] °CA), so only a column mostly outside is refused: a unit or mapping error.
DEFAULT_MAX_OUTSIDE = 0.5
#: Lines searched for a header row that is not the first line.
HEADER_SEARCH_LINES = 20
_DELIMITERS = {";": "semicolon", "\t": "tab", "|": "pipe"}
_TRUE = {"1", "true", "yes", "t", "y"}
_FALSE = {"0", "false", "no", "f", "n"}


@dataclass(frozen=True)
class ImportSpec:
    """How to read a log: ``mapping`` state or input name -> column (unnamed ones: their
    own name), the ``cycle`` and ``failed`` columns (None: none), the ``test_share`` (exact
    fraction in (0, 1)), ``drop_invalid`` (drop rows with NaN/inf/empty values instead of
    refusing them) and ``max_outside`` (largest share in [0, 1] of a column's values outside
    the system's box)."""

    mapping: Mapping[str, str] = field(default_factory=dict)
    cycle: str | None = None
    failed: str | None = None
    test_share: Fraction = Fraction(DEFAULT_TEST_SHARE)
    drop_invalid: bool = False
    max_outside: float = DEFAULT_MAX_OUTSIDE


@dataclass(frozen=True)
class ImportResult:
    """The records built from a log and the dataset metadata describing the import."""

    records: Records
    metadata: dict[str, Any]


def parse_map(items: list[str] | None, system: Any) -> dict[str, str]:
    """`--map name=column ...` as {name: column}; ValueError (one line) for an item without
    "=", a name that is neither a state nor an input of ``system`` or one given twice."""
    names = (*system.state_names, *system.input_names)
    out: dict[str, str] = {}
    for item in items or []:
        name, sep, column = item.partition("=")
        name, column = name.strip(), column.strip()
        if not sep or not name or not column:
            raise ValueError(f"--map {item!r}: expected NAME=COLUMN (a state or input of "
                             f"system {system.name!r} and the log's column)")
        if name not in names:
            raise ValueError(f"--map {item!r}: {name!r} is not a state or input of system "
                             f"{system.name!r} (states: {', '.join(system.state_names)}; "
                             f"inputs: {', '.join(system.input_names)})")
        if name in out:
            raise ValueError(f"--map: {name!r} is mapped twice ({out[name]!r}, {column!r})")
        out[name] = column
    return out


def parse_share(text: str, option: str = "--test-share") -> Fraction:
    """A share in (0, 1) given as a decimal or a fraction ("0.2", "1/5"), exactly."""
    try:
        share = Fraction(text.strip())
    except (ValueError, ZeroDivisionError):
        raise ValueError(f"{option}: expected a number in (0, 1), got {text!r}") from None
    if not 0 < share < 1:
        raise ValueError(f"{option}: must be in (0, 1), got {text}")
    return share


def split_sizes(n: int, test_share: Fraction) -> tuple[int, int]:
    """(n_train, n_test): the last ceil(test_share · n) records test (exact arithmetic)."""
    n_test = math.ceil(n * test_share)
    return n - n_test, n_test


# --- reading the table ------------------------------------------------------------------------


@dataclass
class _Table:
    """A log as read: column names, the raw values of the used columns (a float array or
    an object array of str/None/bool) and how a row is named in messages."""

    path: Path
    kind: str
    names: list[str]
    n_rows: int
    values: dict[str, np.ndarray]
    where: Callable[[int], str]


def _fail(path: Path, problem: str) -> LogFileError:
    return LogFileError(f"{path}: {' '.join(problem.split())}")


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _wanted(system: Any, spec: ImportSpec) -> dict[str, str]:
    """{column: what it is} of every column the import reads, in the system's order."""
    out: dict[str, str] = {}
    what: list[tuple[str, str]] = [(n, f"state {n}") for n in system.state_names]
    what += [(n, f"input {n}") for n in system.input_names]
    for name, desc in what:
        col = spec.mapping.get(name, name)
        if col in out:
            raise ValueError(f"column {col!r} is given for both {out[col]} and {desc}")
        out[col] = desc
    for col, desc in ((spec.cycle, "the cycle column, --cycle"),
                      (spec.failed, "the failure column, --failed")):
        if col is None:
            continue
        if col in out:
            raise ValueError(f"column {col!r} is given for both {out[col]} and {desc}")
        out[col] = desc
    return out


def _missing(path: Path, names: list[str], wanted: dict[str, str]) -> LogFileError | None:
    for col, desc in wanted.items():
        if col not in names:
            shown = ", ".join(repr(n) for n in names[:12]) + (", ..." if len(names) > 12 else "")
            hint = ("" if "column" in desc else
                    f"; --map {desc.split()[-1]}=COLUMN names the log's column")
            return _fail(path, f"no column {col!r} ({desc}); the columns are {shown}{hint}")
    return None


def _duplicates(path: Path, names: list[str], wanted: dict[str, str], base: int) -> None:
    for col, desc in wanted.items():
        at = [i + base for i, n in enumerate(names) if n == col]
        if len(at) > 1:
            raise _fail(path, f"column {col!r} ({desc}) appears {len(at)} times (columns "
                              f"{', '.join(map(str, at))}): which one is meant is unclear")


def _read_csv(path: Path, wanted: dict[str, str]) -> _Table:
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise _fail(path, f"not a UTF-8 text file (byte {exc.start}): not a CSV file") from None
    rows: list[tuple[int, list[str]]] = []
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        for row in reader:
            if any(cell.strip() for cell in row):
                rows.append((reader.line_num, row))
    except csv.Error as exc:
        raise _fail(path, f"line {reader.line_num}: not a readable CSV file ({exc})") from None
    if not rows:
        raise _fail(path, "the file is empty (no header row, no data rows)")
    line0, header = rows[0]
    names = [h.strip() for h in header]
    if len(names) == 1:
        for sep, word in _DELIMITERS.items():
            if sep in names[0]:
                raise _fail(path, f"the header (line {line0}) is one column holding {word}s "
                                  f"({sep!r}): a CSV with another delimiter; gemsmpc import "
                                  "reads comma-separated values")
    if all(_is_number(n) for n in names if n) and any(names):
        raise _fail(path, f"line {line0} holds numbers, not column names: the file has no "
                          "header row (its first line must name the columns)")
    miss = _missing(path, names, wanted)
    if miss is not None:
        for line, row in rows[1:HEADER_SEARCH_LINES]:
            if all(c in [r.strip() for r in row] for c in wanted):
                raise _fail(path, f"the header row is line {line}, not line {line0}: remove "
                                  f"the {line - 1} line(s) above it")
        raise miss
    _duplicates(path, names, wanted, 1)
    index = {col: names.index(col) for col in wanted}
    data = rows[1:]
    width = len(names)
    for line, row in data:
        if len(row) != width:
            raise _fail(path, f"line {line} has {len(row)} fields, the header (line {line0}) "
                              f"has {width}: a broken row or another delimiter")
    values = {col: np.array([row[j] for _, row in data], dtype=object)
              for col, j in index.items()}
    lines = [line for line, _ in data]
    return _Table(path, "csv", names, len(data), values,
                  lambda i: f"line {lines[i]} (row {i + 1})")


def _read_parquet(path: Path, wanted: dict[str, str]) -> _Table:
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        pf = pq.ParquetFile(path)
        names = list(pf.schema_arrow.names)
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise _fail(path, f"a truncated or corrupt Parquet file that cannot be read ({exc})"
                    ) from None
    miss = _missing(path, names, wanted)
    if miss is not None:
        raise miss
    _duplicates(path, names, wanted, 1)
    try:
        table = pf.read(columns=list(wanted))
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise _fail(path, f"a truncated or corrupt Parquet file that cannot be read ({exc})"
                    ) from None
    values: dict[str, np.ndarray] = {}
    for col in wanted:
        arr = table.column(col)
        t = arr.type
        if pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_decimal(t):
            values[col] = np.array(arr.cast(pa.float64()).to_pylist(), dtype=object) \
                if arr.null_count else arr.cast(pa.float64()).to_numpy()
        elif pa.types.is_boolean(t) or pa.types.is_string(t) or pa.types.is_large_string(t):
            values[col] = np.array(arr.to_pylist(), dtype=object)
        else:
            raise _fail(path, f"column {col!r} ({wanted[col]}) holds {t} values, not numbers")
    return _Table(path, "parquet", names, table.num_rows, values, lambda i: f"row {i + 1}")


def read_log(path: str | Path, system: Any, spec: ImportSpec) -> _Table:
    """Read the used columns of the log at ``path`` (format from its ending, `LOG_FORMATS`)."""
    p = Path(path)
    kind = LOG_FORMATS.get(p.suffix.lower())
    if kind is None:
        raise _fail(p, f"unknown log format {p.suffix or '(no ending)'!r}: give a "
                       f"{' or '.join(LOG_FORMATS)} file")
    if not p.exists():
        raise _fail(p, "no such file")
    if not p.is_file():
        raise _fail(p, "not a file")
    if p.stat().st_size == 0:
        raise _fail(p, "the file is empty (0 bytes)")
    wanted = _wanted(system, spec)
    table = _read_csv(p, wanted) if kind == "csv" else _read_parquet(p, wanted)
    if table.n_rows == 0:
        raise _fail(p, "the file holds no data rows (the header only)")
    return table


# --- values -----------------------------------------------------------------------------------


def _floats(t: _Table, col: str, desc: str) -> F64:
    """The column as float64 (NaN for an empty or null value); a non-number: LogFileError."""
    raw = t.values[col]
    if raw.dtype != object:
        return np.asarray(raw, dtype=np.float64)
    out = np.empty(raw.shape[0], dtype=np.float64)
    for i, v in enumerate(raw):
        if v is None:
            out[i] = np.nan
        elif isinstance(v, bool):
            raise _fail(t.path, f"{t.where(i)}, column {col!r} ({desc}): {v} is not a number")
        elif isinstance(v, float | int):
            out[i] = v
        else:
            s = v.strip()
            try:
                out[i] = float(s) if s else np.nan
            except ValueError:
                raise _fail(t.path, f"{t.where(i)}, column {col!r} ({desc}): {s!r} is not a "
                                    "number") from None
    return out


def _flags(t: _Table, col: str, desc: str) -> tuple[Bool, Bool]:
    """(flag, missing) of a failure column: bool, 0/1 or true/false (any case)."""
    raw = t.values[col]
    n = raw.shape[0]
    flag = np.zeros(n, dtype=np.bool_)
    missing = np.zeros(n, dtype=np.bool_)
    for i, v in enumerate(raw.tolist()):
        if v is None or (isinstance(v, float) and math.isnan(v)):
            missing[i] = True
            continue
        s = str(v).strip().lower() if not isinstance(v, bool) else ("1" if v else "0")
        if isinstance(v, float) and v in (0.0, 1.0):
            s = str(int(v))
        if s == "":
            missing[i] = True
        elif s in _TRUE:
            flag[i] = True
        elif s not in _FALSE:
            raise _fail(t.path, f"{t.where(i)}, column {col!r} ({desc}): {v!r} is not a "
                                "failure flag (true/false or 1/0)")
    return flag, missing


def _first(mask: Bool) -> int:
    return int(np.argmax(mask))


def import_logs(path: str | Path, system: Any, spec: ImportSpec | None = None) -> ImportResult:
    """Read and check the log at ``path`` for ``system`` (a `gemsmpc.System`) and build its
    records and dataset metadata (module doc); nothing is written. LogFileError (one line)
    for a bad log, ValueError for a bad ``spec``."""
    from gemsmpc import __version__
    from gemsmpc.fileio import sha256_file
    from gemsmpc.models.training import MIN_TEST_RECORDS, MIN_TRAIN_RECORDS
    from gemsmpc.plant.dataset import FORMAT_NAME, SCHEMA_VERSION, data_digest, system_record

    spec = spec or ImportSpec()
    if not 0 < spec.test_share < 1:
        raise ValueError(f"test_share must be in (0, 1), got {spec.test_share}")
    if not 0.0 <= spec.max_outside <= 1.0:
        raise ValueError(f"max_outside must be in [0, 1], got {spec.max_outside}")
    p = Path(path)
    t = read_log(p, system, spec)
    col_of = {n: spec.mapping.get(n, n) for n in (*system.state_names, *system.input_names)}
    n_rows = t.n_rows

    def block(names: tuple[str, ...], kind: str) -> F64:
        return np.column_stack([_floats(t, col_of[n], f"{kind} {n}") for n in names]
                               ).reshape(n_rows, len(names))

    xs = block(system.state_names, "state")
    us = block(system.input_names, "input")
    invalid = ~np.isfinite(xs).all(axis=1)
    invalid |= ~np.isfinite(us).all(axis=1)
    if spec.cycle is not None:
        cyc_f = _floats(t, spec.cycle, "the cycle column")
        bad_cyc = ~np.isfinite(cyc_f)
        invalid |= bad_cyc
        frac = np.isfinite(cyc_f) & (np.abs(cyc_f) < 2.0 ** 53) & (cyc_f != np.round(cyc_f))
        big = np.isfinite(cyc_f) & (np.abs(cyc_f) >= 2.0 ** 53)
        if (frac | big).any():
            i = _first(frac | big)
            raise _fail(p, f"{t.where(i)}, column {spec.cycle!r} (the cycle column): "
                           f"{float(cyc_f[i])!r} is not an integer cycle number")
        cycle = np.where(bad_cyc, 0, cyc_f).astype(np.int64)
    else:
        cycle = np.arange(n_rows, dtype=np.int64)  # a dropped row leaves a gap
    flag = None
    if spec.failed is not None:
        flag, flag_missing = _flags(t, spec.failed, "the failure column")
        invalid |= flag_missing

    n_invalid = int(invalid.sum())
    if n_invalid and not spec.drop_invalid:
        i = _first(invalid)
        cols = [(col_of[n], xs[i, j]) for j, n in enumerate(system.state_names)]
        cols += [(col_of[n], us[i, j]) for j, n in enumerate(system.input_names)]
        bad = [f"column {c!r} is {float(v)!r}" if not np.isnan(v) else
               f"column {c!r} is empty/NaN" for c, v in cols if not np.isfinite(v)]
        if not bad:
            bad = [f"column {spec.cycle or spec.failed!r} is empty/NaN"]
        raise _fail(p, f"{t.where(i)}: {bad[0]} ({n_invalid} row(s) with NaN, inf or an "
                       "empty value): fix the log or pass --drop-invalid to drop such rows")
    keep = np.flatnonzero(~invalid)
    if keep.size >= 2 and spec.cycle is not None:
        step = np.diff(cycle[keep])
        if (step <= 0).any():
            k = _first(step <= 0)
            a, b = int(keep[k]), int(keep[k + 1])
            raise _fail(p, f"the cycle column {spec.cycle!r} is not increasing: "
                           f"{t.where(b)} has cycle {cycle[b]} after {cycle[a]} at "
                           f"{t.where(a)} (the log must be time-ordered, one row per cycle)")

    outside: dict[str, float] = {}
    refused = []
    for names, block_, low, high, units, kind in (
        (system.state_names, xs, system.x_low, system.x_high, system.state_units, "state"),
        (system.input_names, us, system.u_low, system.u_high, system.input_units, "input"),
    ):
        for j, n in enumerate(names):
            v = block_[keep, j]
            share = float(((v < low[j]) | (v > high[j])).mean()) if v.size else 0.0
            outside[n] = share
            if share > spec.max_outside:
                refused.append(f"column {col_of[n]!r} ({kind} {n}) {share:.1%} outside "
                               f"[{low[j]:g}, {high[j]:g}] {units[j]}".rstrip())
    if refused:
        raise _fail(p, f"values outside the system's box: {'; '.join(refused)}, above "
                       f"--max-outside {spec.max_outside:g} (a unit or mapping error? raise "
                       "--max-outside to import them anyway)")

    # pairs of consecutive kept rows one cycle apart
    a_idx, b_idx = keep[:-1], keep[1:]
    consecutive = cycle[b_idx] == cycle[a_idx] + 1
    gaps = int((~consecutive).sum())
    a_idx, b_idx = a_idx[consecutive], b_idx[consecutive]
    n = int(a_idx.size)
    x, u, x_next = xs[a_idx], us[a_idx], xs[b_idx]
    failed = flag[b_idx] if flag is not None else system.failure_mask(x_next)
    n_train, n_test = split_sizes(n, spec.test_share)
    is_train = np.zeros(n, dtype=np.bool_)
    is_train[:n_train] = True
    usable = ~failed & ~system.failure_mask(x)
    u_train, u_test = int((usable & is_train).sum()), int((usable & ~is_train).sum())
    if u_train < MIN_TRAIN_RECORDS or u_test < MIN_TEST_RECORDS:
        raise _fail(p, f"too few records for training: {n_rows} rows give {n} records "
                       f"({gaps} gap(s), {n_invalid} invalid row(s) dropped), {u_train} usable "
                       f"for training and {u_test} for testing; `gemsmpc train` needs at "
                       f"least {MIN_TRAIN_RECORDS} and {MIN_TEST_RECORDS}")
    safety = np.zeros(n, dtype=np.bool_)
    cyc = cycle[a_idx].copy()
    records = Records(x=x, u=u, x_next=x_next, failed=failed, safety=safety,
                      is_train=is_train, cycle=cyc)
    share_text = str(spec.test_share) if spec.test_share.denominator != 1 else "1"
    meta: dict[str, Any] = {
        "format": FORMAT_NAME,
        "schema_version": SCHEMA_VERSION,
        "system": system_record(system),
        "seed": None,
        "n_cycles": n,
        "engine_version": None,
        "gemsmpc_version": __version__,
        "imported": {
            "file": str(p.resolve()),
            "file_name": p.name,
            "file_sha256": sha256_file(p),
            "file_bytes": p.stat().st_size,
            "format": t.kind,
            "columns": col_of,
            "cycle_column": spec.cycle,
            "failed_column": spec.failed,
            "failure_flag": ("the failure column at x_{k+1}" if spec.failed is not None else
                             "the system's failure rule on x_{k+1}"),
            "drop_invalid": spec.drop_invalid,
            "max_outside": spec.max_outside,
            "share_outside_box": outside,
        },
        "settings": {
            "state_names": list(system.state_names),
            "input_names": list(system.input_names),
            "state_low": [float(v) for v in system.x_low],
            "state_high": [float(v) for v in system.x_high],
            "input_low": [float(v) for v in system.u_low],
            "input_high": [float(v) for v in system.u_high],
            "safe_input": [float(v) for v in system.safe_input],
        },
        "counts": {
            "rows": n_rows,
            "rows_invalid": n_invalid,
            "rows_dropped": n_invalid,
            "gaps": gaps,
            "records": n,
            failure_count_key(system): int(failed.sum()),
            "safety_interventions": 0,
            "safety_records": 0,
        },
        "split": {
            "rule": f"time-ordered: the last ceil({share_text} n) records test, the ones "
                    "before train",
            "test_share": share_text,
            "n_train": n_train,
            "n_test": n_test,
        },
        "operating_point_counts": operating_point_counts(x, is_train, system),
        "data_sha256": data_digest(cyc, x, u, x_next, failed, safety, is_train),
    }
    return ImportResult(records=records, metadata=meta)
