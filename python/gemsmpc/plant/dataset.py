"""On-disk format of the excitation campaign, its writer and its validating loader.

A dataset is a directory with two files:

``campaign.parquet``
    Apache Parquet (zstd), one row per record, time-ordered, columns (in this order), named
    from the system (`dataset_columns`)::

        cycle                       int64    cycle index k
        <state> per state           float64  x_k, the system's units
        <input> per input           float64  u_k, the input applied
        <state>_next per state      float64  x_{k+1}
        <failure name>              bool     the failure flag of x_{k+1} ("failed" for a
                                             system without a [failure] rule)
        safety                      bool     the safety filter set u_k
        split                       string   "train" | "test"

    The virtual engine's columns: cycle, ca50, imep, dpmax, nvo, tf, tw, ca50_next,
    imep_next, dpmax_next, misfire, safety, split (schema version 1 named the inputs
    nvo, fuel, eth; such a dataset is refused, to be regenerated). The schema metadata key
    ``gemsmpc`` holds the campaign metadata as JSON, including ``system`` (name, version,
    digest and the full `System.to_dict()` of the system the data was made for).

``metadata.json``
    The same metadata plus what cannot live inside the file it describes: ``file_sha256``
    and ``file_bytes`` of campaign.parquet, and ``generation`` (wall times, timestamp).

The metadata carries ``data_sha256``, a SHA-256 over the column values (canonical
little-endian bytes, see `data_digest`), so the parquet file also vouches for itself.
Both files are written atomically (temp file in the same directory, fsync, rename);
metadata.json is written last.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.parquet as pq

from gemsmpc.checks import is_int
from gemsmpc.errors import DatasetError
from gemsmpc.fileio import atomic_write, fsync_dir, sha256_file
from gemsmpc.plant.campaign import (
    Campaign,
    Records,
    failure_name,
    operating_point_counts,
)

F64 = npt.NDArray[np.float64]
Bool = npt.NDArray[np.bool_]
I64 = npt.NDArray[np.int64]

SCHEMA_VERSION = 2
FORMAT_NAME = "gemsmpc.campaign"
PARQUET_NAME = "campaign.parquet"
METADATA_NAME = "metadata.json"
METADATA_KEY = b"gemsmpc"

#: Columns of every dataset besides the system's (their names are reserved).
RESERVED_COLUMNS = ("cycle", "safety", "split")
# metadata.json-only keys: they describe the file, so the file cannot contain them.
_FILE_ONLY_KEYS = ("file_sha256", "file_bytes", "generation")


@dataclass(frozen=True)
class DatasetColumns:
    """The column names of a system's dataset: `states` (x_k), `inputs` (u_k), `next`
    (x_{k+1}), `failed` (the failure flag), and `all` (every column in file order)."""

    states: tuple[str, ...]
    inputs: tuple[str, ...]
    next: tuple[str, ...]
    failed: str

    @property
    def floats(self) -> tuple[str, ...]:
        return self.states + self.inputs + self.next

    @property
    def all(self) -> tuple[str, ...]:
        return ("cycle", *self.floats, self.failed, "safety", "split")


def dataset_columns(system: Any = None) -> DatasetColumns:
    """The dataset columns of `system` (None: the virtual engine); DatasetError (one line)
    if two of them would share a name (e.g. a state named "safety", or "a_next" beside a
    state "a")."""
    from gemsmpc.system import load_system

    sys_ = load_system(system)
    cols = DatasetColumns(
        states=tuple(sys_.state_names),
        inputs=tuple(sys_.input_names),
        next=tuple(f"{n}_next" for n in sys_.state_names),
        failed=failure_name(sys_),
    )
    seen: set[str] = set()
    for name in cols.all:
        if name in seen:
            raise DatasetError(f"system {sys_.name!r} cannot be stored: two dataset columns "
                               f"are named {name!r} (reserved: {', '.join(RESERVED_COLUMNS)}, "
                               "<state>_next and the failure name)")
        seen.add(name)
    return cols


def dataset_schema(system: Any = None) -> pa.Schema:
    """The parquet schema (no metadata) of `system`'s dataset (None: the virtual engine)."""
    cols = dataset_columns(system)
    return pa.schema(
        [pa.field("cycle", pa.int64(), nullable=False)]
        + [pa.field(c, pa.float64(), nullable=False) for c in cols.floats]
        + [
            pa.field(cols.failed, pa.bool_(), nullable=False),
            pa.field("safety", pa.bool_(), nullable=False),
            pa.field("split", pa.string(), nullable=False),
        ]
    )


def __getattr__(name: str) -> Any:
    """The old module constants, for the virtual engine (the default system): COLUMNS,
    SCHEMA, STATE_COLUMNS, INPUT_COLUMNS, NEXT_COLUMNS, FLOAT_COLUMNS."""
    if name in ("COLUMNS", "SCHEMA", "STATE_COLUMNS", "INPUT_COLUMNS", "NEXT_COLUMNS",
                "FLOAT_COLUMNS"):
        cols = dataset_columns(None)
        return {
            "COLUMNS": cols.all, "SCHEMA": dataset_schema(None), "STATE_COLUMNS": cols.states,
            "INPUT_COLUMNS": cols.inputs, "NEXT_COLUMNS": cols.next, "FLOAT_COLUMNS": cols.floats,
        }[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def failure_rule_mask(system: Any, x: F64) -> Bool:
    """(n,) bool: the system's `[failure]` rule on the states x (n, n_x)
    (`System.failure_mask`; `system` a System, a shipped name or a file)."""
    from gemsmpc.system import load_system

    return load_system(system).failure_mask(x)


@dataclass(frozen=True, eq=False)
class Dataset(Records):
    """A loaded campaign (n records, the arrays of :class:`Records`, read-only), its
    ``metadata`` as in metadata.json and the ``system`` it was made for (a subset from
    `train`/`test`/`subset` keeps the campaign's metadata and system)."""

    metadata: dict[str, Any]
    system: Any = None

    @property
    def n(self) -> int:
        return len(self)

    def subset(self, mask: Bool) -> Dataset:
        """Records where the (n,) bool ``mask`` is true, in time order."""
        mask = np.asarray(mask)
        if mask.dtype != np.bool_ or mask.shape != (len(self),):
            raise ValueError(f"mask must be a bool array of shape ({len(self)},)")
        return _make(
            self.x[mask],
            self.u[mask],
            self.x_next[mask],
            self.failed[mask],
            self.safety[mask],
            self.is_train[mask],
            self.cycle[mask],
            self.metadata,
            self.system,
        )

    def train(self) -> Dataset:
        """The training records (the first 80 % in time)."""
        return self.subset(self.is_train)

    def test(self) -> Dataset:
        """The test records (the last 20 % in time)."""
        return self.subset(~self.is_train)

    def valid_mask(self) -> Bool:
        """(n,) bool: records fit for model fitting: x_{k+1} is not flagged failed and x_k
        does not meet the system's failure rule (the engine: neither x_k nor x_{k+1} a
        misfire; a misfire state must not enter a regression, neither as target nor as
        conditioning state, docs/virtual-engine.md, "Pitfalls")."""
        return ~self.failed & ~failure_rule_mask(self.system, self.x)


def _make(
    x: F64,
    u: F64,
    x_next: F64,
    failed: Bool,
    safety: Bool,
    is_train: Bool,
    cycle: I64,
    metadata: dict[str, Any],
    system: Any = None,
) -> Dataset:
    arrays = [np.ascontiguousarray(a) for a in (x, u, x_next, failed, safety, is_train, cycle)]
    for a in arrays:
        a.setflags(write=False)
    return Dataset(*arrays, metadata=metadata, system=system)


# --- writing --------------------------------------------------------------------------------


def data_digest(
    cycle: I64, x: F64, u: F64, x_next: F64, failed: Bool, safety: Bool, is_train: Bool
) -> str:
    """SHA-256 (hex) over the column values in file column order, canonical bytes.

    int64/float64 as little-endian, column by column, bools and the split (train = 1) as
    one byte each.
    """
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(cycle, dtype="<i8").tobytes())
    for block in (x, u, x_next):
        for j in range(block.shape[1]):
            h.update(np.ascontiguousarray(block[:, j], dtype="<f8").tobytes())
    for flag in (failed, safety, is_train):
        h.update(np.ascontiguousarray(flag, dtype=np.uint8).tobytes())
    return h.hexdigest()


def system_record(system: Any) -> dict[str, Any]:
    """The metadata's record of a system: name, version, digest and `to_dict()`."""
    return {"name": system.name, "version": system.version, "digest": system.digest(),
            "to_dict": system.to_dict()}


def _campaign_system(campaign: Campaign) -> Any:
    from gemsmpc.system import load_system

    return load_system(getattr(campaign, "system", None))


def campaign_metadata(campaign: Campaign) -> dict[str, Any]:
    """The metadata stored inside campaign.parquet (deterministic: no times, no hashes of
    the file itself)."""
    from gemsmpc import __version__

    sys_ = _campaign_system(campaign)
    n_train = int(campaign.is_train.sum())
    # how the data was collected (a campaign made without a design record has none)
    design = getattr(campaign, "design", None)
    how = ({"design": dict(design),
            "budget_cycles_total": getattr(campaign, "budget_cycles_total", None)}
           if design else {})
    return {
        **how,
        "format": FORMAT_NAME,
        "schema_version": SCHEMA_VERSION,
        "system": system_record(sys_),
        "seed": int(campaign.seed),
        "n_cycles": campaign.n_cycles,
        "engine_version": campaign.engine_version,
        "gemsmpc_version": __version__,
        "settings": dict(campaign.settings),
        "counts": dict(campaign.counts),
        "split": {
            "rule": "time-ordered: first floor(0.8 n) records train, the rest test",
            "n_train": n_train,
            "n_test": campaign.n_cycles - n_train,
        },
        "operating_point_counts": operating_point_counts(campaign.x, campaign.is_train, sys_),
        "data_sha256": data_digest(
            campaign.cycle,
            campaign.x,
            campaign.u,
            campaign.x_next,
            campaign.failed,
            campaign.safety,
            campaign.is_train,
        ),
    }


def _table(campaign: Records, meta: Mapping[str, Any], system: Any) -> pa.Table:
    c = dataset_columns(system)
    cols: dict[str, Any] = {"cycle": pa.array(campaign.cycle, pa.int64())}
    for block, names in (
        (campaign.x, c.states),
        (campaign.u, c.inputs),
        (campaign.x_next, c.next),
    ):
        for j, name in enumerate(names):
            cols[name] = pa.array(np.ascontiguousarray(block[:, j]), pa.float64())
    cols[c.failed] = pa.array(campaign.failed, pa.bool_())
    cols["safety"] = pa.array(campaign.safety, pa.bool_())
    cols["split"] = pa.array(np.where(campaign.is_train, "train", "test"), pa.string())
    schema = dataset_schema(system).with_metadata(
        {METADATA_KEY: json.dumps(meta, sort_keys=True).encode()}
    )
    return pa.Table.from_pydict(cols, schema=schema)


def _check_campaign(campaign: Records, system: Any) -> None:
    n = len(campaign)
    d = system.dims
    shapes = {
        "x": (campaign.x, (n, d.n_x), "(n, n_x)"),
        "u": (campaign.u, (n, d.n_u), "(n, n_u)"),
        "x_next": (campaign.x_next, (n, d.n_x), "(n, n_x)"),
        "failed": (campaign.failed, (n,), "(n,)"),
        "safety": (campaign.safety, (n,), "(n,)"),
        "is_train": (campaign.is_train, (n,), "(n,)"),
    }
    for name, (arr, shape, form) in shapes.items():
        if arr.shape != shape:
            raise DatasetError(f"campaign.{name}: expected shape {shape} = {form} of system "
                               f"{system.name!r}, got {arr.shape}")
    for name in ("x", "u", "x_next"):
        bad = ~np.isfinite(getattr(campaign, name))
        if bad.any():
            raise DatasetError(f"campaign.{name} contains {int(bad.sum())} NaN/inf values")


def write_dataset(
    campaign: Campaign,
    directory: str | os.PathLike[str],
    *,
    generation: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Write ``campaign`` to ``directory`` (created if needed); returns the metadata.json dict.

    The columns are named from the campaign's system (`Campaign.system`; None: the virtual
    engine). ``generation`` (optional, JSON-serialisable) is stored under metadata.json
    "generation" with the campaign wall time and a UTC timestamp. Overwrites an existing
    dataset.
    """
    sys_ = _campaign_system(campaign)
    _check_campaign(campaign, sys_)
    dataset_columns(sys_)  # refuses a system whose column names clash, before writing
    gen = {"campaign_wall_time_s": round(float(campaign.wall_time_s), 4)}
    gen.update(dict(generation or {}))
    return write_records(campaign, sys_, campaign_metadata(campaign), directory, generation=gen)


def write_records(
    records: Records,
    system: Any,
    meta: Mapping[str, Any],
    directory: str | os.PathLike[str],
    *,
    generation: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Write ``records`` of ``system`` with the metadata ``meta`` (what the parquet file
    carries: at least format, schema_version, system, n_cycles, split and data_sha256, see
    `campaign_metadata`) to ``directory`` (created if needed); returns the metadata.json dict
    (``meta`` plus file_sha256, file_bytes and ``generation`` with a UTC timestamp).

    The one writer of the format: the campaign (`write_dataset`) and imported logs
    (`gemsmpc.plant.logs`) both go through it, so `load_dataset` reads either.
    """
    _check_campaign(records, system)
    dataset_columns(system)
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    table = _table(records, meta, system)
    parquet_path = out / PARQUET_NAME
    atomic_write(parquet_path, lambda fh: pq.write_table(table, fh, compression="zstd"))
    full = dict(meta)
    full["file_sha256"] = sha256_file(parquet_path)
    full["file_bytes"] = parquet_path.stat().st_size
    gen: dict[str, Any] = {}
    gen.update(dict(generation or {}))
    gen.setdefault("created_utc", _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"))
    full["generation"] = gen
    text = json.dumps(full, indent=2, sort_keys=True) + "\n"
    atomic_write(out / METADATA_NAME, lambda fh: fh.write(text.encode()))
    fsync_dir(out)
    return full


def update_generation(directory: str | os.PathLike[str], **entries: Any) -> dict[str, Any]:
    """Add entries to metadata.json "generation" (atomically); returns the new metadata."""
    path = Path(directory) / METADATA_NAME
    meta = read_metadata(directory)
    meta.setdefault("generation", {}).update(entries)
    text = json.dumps(meta, indent=2, sort_keys=True) + "\n"
    atomic_write(path, lambda fh: fh.write(text.encode()))
    return meta


# --- reading --------------------------------------------------------------------------------


def read_metadata(directory: str | os.PathLike[str]) -> dict[str, Any]:
    """metadata.json of a dataset directory, parsed (no check of the parquet file)."""
    d = _check_dir(directory)
    path = d / METADATA_NAME
    if not path.is_file():
        raise DatasetError(f"missing file {METADATA_NAME} in dataset directory {d}")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path} is not valid JSON: {exc}") from exc
    if not isinstance(meta, dict):
        raise DatasetError(f"{path} must hold a JSON object, got {type(meta).__name__}")
    return meta


def _check_dir(directory: str | os.PathLike[str]) -> Path:
    d = Path(directory)
    if not d.exists():
        raise DatasetError(f"dataset directory {d} does not exist")
    if not d.is_dir():
        raise DatasetError(f"dataset path {d} is not a directory")
    return d


def load_dataset(directory: str | os.PathLike[str], system: Any = None) -> Dataset:
    """Load and validate the dataset in ``directory``.

    ``system`` (a `gemsmpc.System`, a shipped name or a system file; None: the one recorded
    in the metadata): the system the data must have been made for. The dataset's `system`
    is that System (else the recorded one, rebuilt from its `to_dict()`, without a source).

    Checks, in order: the directory and both files exist; the metadata's format and schema
    version (an older version: regenerate the data); the recorded system (and that it is
    ``system``); the parquet file is readable (not truncated/corrupt); the schema (the
    system's columns, each with its type, nothing extra); the agreement of parquet and
    metadata.json metadata, the file's SHA-256; row and split counts; no nulls, NaN or inf;
    split values and order; the data digest. Every failure raises `DatasetError` (one line)
    naming the problem.
    """
    d = _check_dir(directory)
    ppath = d / PARQUET_NAME
    if not ppath.is_file():
        raise DatasetError(f"missing file {PARQUET_NAME} in dataset directory {d}")
    meta = read_metadata(d)
    _check_version(meta, METADATA_NAME, d)
    sys_ = _recorded_system(meta, d, system)
    cols = dataset_columns(sys_)

    try:
        table = pq.read_table(ppath)
    except (pa.ArrowException, OSError) as exc:
        raise DatasetError(f"{ppath} is truncated or corrupt and cannot be read: {exc}") from exc

    _check_schema(table.schema, ppath, dataset_schema(sys_))
    _check_metadata(table.schema, meta, ppath, d)

    digest = sha256_file(ppath)
    if digest != meta.get("file_sha256"):
        raise DatasetError(
            f"SHA-256 mismatch for {ppath}: file has {digest}, metadata.json records "
            f"{meta.get('file_sha256')!r} (file modified, replaced or damaged)"
        )
    n = table.num_rows
    if n != meta.get("n_cycles"):
        raise DatasetError(
            f"row count mismatch: {ppath} has {n} rows, metadata n_cycles = "
            f"{meta.get('n_cycles')!r}"
        )

    for name in cols.all:
        nulls = table.column(name).null_count
        if nulls:
            raise DatasetError(f"column {name!r} has {nulls} null values")
    data = {name: table.column(name).to_numpy() for name in cols.all}
    for name in cols.floats:
        bad = ~np.isfinite(data[name])
        if bad.any():
            first = int(np.argmax(bad))
            raise DatasetError(
                f"column {name!r} contains {int(bad.sum())} NaN/inf values "
                f"(first at row {first}, cycle {int(data['cycle'][first])})"
            )

    split = data["split"]
    is_train = split == "train"
    other = ~is_train & (split != "test")
    if other.any():
        raise DatasetError(
            f"column 'split' has values other than 'train'/'test', e.g. "
            f"{split[int(np.argmax(other))]!r}"
        )
    split_meta = meta.get("split", {})
    n_train = int(is_train.sum())
    if n_train != split_meta.get("n_train") or n - n_train != split_meta.get("n_test"):
        raise DatasetError(
            f"split size mismatch: file has {n_train} train / {n - n_train} test records, "
            f"metadata says {split_meta.get('n_train')!r} / {split_meta.get('n_test')!r}"
        )
    if not np.all(is_train[:n_train]):
        raise DatasetError("split is not time-ordered: a test record precedes a train record")
    cycle = data["cycle"].astype(np.int64, copy=False)
    if n > 1 and np.any(np.diff(cycle) <= 0):
        raise DatasetError("column 'cycle' is not strictly increasing")

    def block(names: tuple[str, ...]) -> F64:
        return np.column_stack([data[c] for c in names]).reshape(n, len(names)).astype(
            np.float64, copy=False
        )

    x, u, xn = block(cols.states), block(cols.inputs), block(cols.next)
    failed = data[cols.failed].astype(np.bool_, copy=False)
    safety = data["safety"].astype(np.bool_, copy=False)
    got = data_digest(cycle, x, u, xn, failed, safety, is_train)
    if got != meta.get("data_sha256"):
        raise DatasetError(
            f"data digest mismatch: the values in {ppath} hash to {got}, metadata records "
            f"{meta.get('data_sha256')!r}"
        )
    return _make(x, u, xn, failed, safety, is_train, cycle, meta, sys_)


def _check_version(m: Mapping[str, Any], source: str, d: Path) -> None:
    if m.get("format") != FORMAT_NAME:
        raise DatasetError(f"{source}: format is {m.get('format')!r}, expected {FORMAT_NAME!r}")
    v = m.get("schema_version")
    if is_int(v) and 1 <= v < SCHEMA_VERSION:
        raise DatasetError(
            f"{source}: schema_version is {v!r}, an older gemsmpc's format (this gemsmpc "
            f"reads version {SCHEMA_VERSION}); regenerate the dataset {d} with `gemsmpc data`"
        )
    if not is_int(v) or v != SCHEMA_VERSION:
        raise DatasetError(
            f"{source}: schema_version is {v!r}, this gemsmpc reads version {SCHEMA_VERSION}"
        )


def _recorded_system(meta: Mapping[str, Any], d: Path, wanted: Any) -> Any:
    """The system of the metadata (checked against its digest) or `wanted` if it is that
    system; DatasetError (one line) otherwise."""
    from gemsmpc.system import System, load_system

    rec = meta.get("system")
    if not isinstance(rec, Mapping) or not all(
        k in rec for k in ("name", "version", "digest", "to_dict")
    ):
        raise DatasetError(f"{METADATA_NAME}: 'system' must record name, version, digest and "
                           f"to_dict, got {_short(rec)}")
    try:
        recorded = System.from_dict(rec["to_dict"])
    except ValueError as exc:
        raise DatasetError(f"{METADATA_NAME}: the recorded system is invalid: {exc}") from None
    if recorded.digest() != rec["digest"] or recorded.name != rec["name"]:
        raise DatasetError(f"{METADATA_NAME}: the recorded system does not match its digest "
                           f"{str(rec['digest'])[:12]!r} (metadata modified or damaged)")
    if wanted is None:
        return recorded
    sys_ = load_system(wanted)
    if sys_.digest() != recorded.digest():
        raise DatasetError(
            f"{d} was made for system {recorded.name} (digest {recorded.digest()[:12]}), not "
            f"{sys_.name} (digest {sys_.digest()[:12]})"
        )
    return sys_


def _check_schema(schema: pa.Schema, path: Path, expected: pa.Schema) -> None:
    for fld in expected:
        idx = schema.get_field_index(fld.name)
        if idx < 0:
            raise DatasetError(f"wrong schema in {path}: missing column {fld.name!r}")
        got = schema.field(idx).type
        if got != fld.type:
            raise DatasetError(
                f"wrong schema in {path}: column {fld.name!r} has type {got}, expected {fld.type}"
            )
    extra = [name for name in schema.names if name not in expected.names]
    if extra:
        raise DatasetError(f"wrong schema in {path}: unexpected columns {extra}")


def _check_metadata(schema: pa.Schema, meta: dict[str, Any], path: Path, d: Path) -> None:
    raw = (schema.metadata or {}).get(METADATA_KEY)
    if raw is None:
        raise DatasetError(f"{path} carries no gemsmpc metadata in its parquet schema")
    try:
        inner = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"the parquet schema metadata of {path} is not valid JSON") from exc
    if not isinstance(inner, dict):
        raise DatasetError(f"the parquet schema metadata of {path} is not a JSON object")
    _check_version(inner, PARQUET_NAME, d)
    keys = sorted(set(inner) | (set(meta) - set(_FILE_ONLY_KEYS)))
    for key in keys:
        if inner.get(key) != meta.get(key):
            raise DatasetError(
                f"metadata mismatch for key {key!r}: {PARQUET_NAME} has "
                f"{_short(inner.get(key))}, metadata.json has {_short(meta.get(key))}"
            )


def _short(value: Any, limit: int = 80) -> str:
    text = json.dumps(value, sort_keys=True)
    return text if len(text) <= limit else text[: limit - 3] + "..."
