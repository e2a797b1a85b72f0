"""On-disk format of the excitation campaign, its writer and its validating loader.

A dataset is a directory with two files:

``campaign.parquet``
    Apache Parquet (zstd), one row per record, time-ordered, columns (in this order)::

        cycle                       int64    cycle index k
        ca50, imep, dpmax           float64  x_k      (°CA, bar, bar/°CA)
        nvo, fuel, eth              float64  u_k      (°CA, ms, ms), the input applied
        ca50_next, imep_next,
        dpmax_next                  float64  x_{k+1}
        misfire                     bool     x_{k+1} is a misfire (IMEP < 0.5 bar)
        safety                      bool     the safety filter set u_k
        split                       string   "train" | "test"

    The schema metadata key ``gemsmpc`` holds the campaign metadata as JSON.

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
from gemsmpc.plant.campaign import Campaign, Records, operating_point_counts

F64 = npt.NDArray[np.float64]
Bool = npt.NDArray[np.bool_]
I64 = npt.NDArray[np.int64]

SCHEMA_VERSION = 1
FORMAT_NAME = "gemsmpc.campaign"
PARQUET_NAME = "campaign.parquet"
METADATA_NAME = "metadata.json"
METADATA_KEY = b"gemsmpc"

STATE_COLUMNS = ("ca50", "imep", "dpmax")
INPUT_COLUMNS = ("nvo", "fuel", "eth")
NEXT_COLUMNS = ("ca50_next", "imep_next", "dpmax_next")
FLOAT_COLUMNS = STATE_COLUMNS + INPUT_COLUMNS + NEXT_COLUMNS
SCHEMA = pa.schema(
    [pa.field("cycle", pa.int64(), nullable=False)]
    + [pa.field(c, pa.float64(), nullable=False) for c in FLOAT_COLUMNS]
    + [
        pa.field("misfire", pa.bool_(), nullable=False),
        pa.field("safety", pa.bool_(), nullable=False),
        pa.field("split", pa.string(), nullable=False),
    ]
)
COLUMNS = tuple(SCHEMA.names)
# metadata.json-only keys: they describe the file, so the file cannot contain them.
_FILE_ONLY_KEYS = ("file_sha256", "file_bytes", "generation")


@dataclass(frozen=True, eq=False)
class Dataset(Records):
    """A loaded campaign (n records, the arrays of :class:`Records`, read-only) and its
    ``metadata`` as in metadata.json (a subset from `train`/`test`/`subset` keeps the
    campaign's metadata)."""

    metadata: dict[str, Any]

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
            self.misfire[mask],
            self.safety[mask],
            self.is_train[mask],
            self.cycle[mask],
            self.metadata,
        )

    def train(self) -> Dataset:
        """The training records (the first 80 % in time)."""
        return self.subset(self.is_train)

    def test(self) -> Dataset:
        """The test records (the last 20 % in time)."""
        return self.subset(~self.is_train)

    def valid_mask(self) -> Bool:
        """(n,) bool: records fit for model fitting, i.e. neither x_k nor x_{k+1} misfired.

        A misfire state (IMEP < 0.5 bar, CA50 meaningless) must not enter a regression, neither
        as target nor as conditioning state (docs/virtual-engine.md, "Pitfalls").
        """
        return ~self.misfire & (self.x[:, 1] >= 0.5)


def _make(
    x: F64,
    u: F64,
    x_next: F64,
    misfire: Bool,
    safety: Bool,
    is_train: Bool,
    cycle: I64,
    metadata: dict[str, Any],
) -> Dataset:
    arrays = [np.ascontiguousarray(a) for a in (x, u, x_next, misfire, safety, is_train, cycle)]
    for a in arrays:
        a.setflags(write=False)
    return Dataset(*arrays, metadata=metadata)


# --- writing --------------------------------------------------------------------------------


def data_digest(
    cycle: I64, x: F64, u: F64, x_next: F64, misfire: Bool, safety: Bool, is_train: Bool
) -> str:
    """SHA-256 (hex) over the column values in `COLUMNS` order, canonical bytes.

    int64/float64 as little-endian, bools and the split (train = 1) as one byte each.
    """
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(cycle, dtype="<i8").tobytes())
    for block in (x, u, x_next):
        for j in range(3):
            h.update(np.ascontiguousarray(block[:, j], dtype="<f8").tobytes())
    for flag in (misfire, safety, is_train):
        h.update(np.ascontiguousarray(flag, dtype=np.uint8).tobytes())
    return h.hexdigest()


def campaign_metadata(campaign: Campaign) -> dict[str, Any]:
    """The metadata stored inside campaign.parquet (deterministic: no times, no hashes of
    the file itself)."""
    from gemsmpc import __version__

    n_train = int(campaign.is_train.sum())
    return {
        "format": FORMAT_NAME,
        "schema_version": SCHEMA_VERSION,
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
        "operating_point_counts": operating_point_counts(campaign.x, campaign.is_train),
        "data_sha256": data_digest(
            campaign.cycle,
            campaign.x,
            campaign.u,
            campaign.x_next,
            campaign.misfire,
            campaign.safety,
            campaign.is_train,
        ),
    }


def _table(campaign: Campaign, meta: Mapping[str, Any]) -> pa.Table:
    cols: dict[str, Any] = {"cycle": pa.array(campaign.cycle, pa.int64())}
    for block, names in (
        (campaign.x, STATE_COLUMNS),
        (campaign.u, INPUT_COLUMNS),
        (campaign.x_next, NEXT_COLUMNS),
    ):
        for j, name in enumerate(names):
            cols[name] = pa.array(np.ascontiguousarray(block[:, j]), pa.float64())
    cols["misfire"] = pa.array(campaign.misfire, pa.bool_())
    cols["safety"] = pa.array(campaign.safety, pa.bool_())
    cols["split"] = pa.array(np.where(campaign.is_train, "train", "test"), pa.string())
    schema = SCHEMA.with_metadata({METADATA_KEY: json.dumps(meta, sort_keys=True).encode()})
    return pa.Table.from_pydict(cols, schema=schema)


def _check_campaign(campaign: Campaign) -> None:
    n = campaign.n_cycles
    shapes = {
        "x": (campaign.x, (n, 3)),
        "u": (campaign.u, (n, 3)),
        "x_next": (campaign.x_next, (n, 3)),
        "misfire": (campaign.misfire, (n,)),
        "safety": (campaign.safety, (n,)),
        "is_train": (campaign.is_train, (n,)),
    }
    for name, (arr, shape) in shapes.items():
        if arr.shape != shape:
            raise DatasetError(f"campaign.{name} has shape {arr.shape}, expected {shape}")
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

    ``generation`` (optional, JSON-serialisable) is stored under metadata.json "generation"
    with the campaign wall time and a UTC timestamp. Overwrites an existing dataset.
    """
    _check_campaign(campaign)
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    meta = campaign_metadata(campaign)
    table = _table(campaign, meta)
    parquet_path = out / PARQUET_NAME
    atomic_write(parquet_path, lambda fh: pq.write_table(table, fh, compression="zstd"))
    full = dict(meta)
    full["file_sha256"] = sha256_file(parquet_path)
    full["file_bytes"] = parquet_path.stat().st_size
    gen = {
        "campaign_wall_time_s": round(float(campaign.wall_time_s), 4),
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }
    gen.update(dict(generation or {}))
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


def load_dataset(directory: str | os.PathLike[str]) -> Dataset:
    """Load and validate the dataset in ``directory``.

    Checks, in order: the directory and both files exist; the parquet file is readable
    (not truncated/corrupt); the schema (every column present, with its type, nothing
    extra); the metadata (schema version, agreement of parquet and metadata.json, the
    file's SHA-256); row and split counts; no nulls, NaN or inf; split values and order;
    the data digest. Every failure raises `DatasetError` naming the problem.
    """
    d = _check_dir(directory)
    ppath = d / PARQUET_NAME
    if not ppath.is_file():
        raise DatasetError(f"missing file {PARQUET_NAME} in dataset directory {d}")
    meta = read_metadata(d)

    try:
        table = pq.read_table(ppath)
    except (pa.ArrowException, OSError) as exc:
        raise DatasetError(f"{ppath} is truncated or corrupt and cannot be read: {exc}") from exc

    _check_schema(table.schema, ppath)
    _check_metadata(table.schema, meta, ppath)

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

    for name in COLUMNS:
        nulls = table.column(name).null_count
        if nulls:
            raise DatasetError(f"column {name!r} has {nulls} null values")
    cols = {name: table.column(name).to_numpy() for name in COLUMNS}
    for name in FLOAT_COLUMNS:
        bad = ~np.isfinite(cols[name])
        if bad.any():
            first = int(np.argmax(bad))
            raise DatasetError(
                f"column {name!r} contains {int(bad.sum())} NaN/inf values "
                f"(first at row {first}, cycle {int(cols['cycle'][first])})"
            )

    split = cols["split"]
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
    cycle = cols["cycle"].astype(np.int64, copy=False)
    if n > 1 and np.any(np.diff(cycle) <= 0):
        raise DatasetError("column 'cycle' is not strictly increasing")

    x = np.column_stack([cols[c] for c in STATE_COLUMNS]).astype(np.float64, copy=False)
    u = np.column_stack([cols[c] for c in INPUT_COLUMNS]).astype(np.float64, copy=False)
    xn = np.column_stack([cols[c] for c in NEXT_COLUMNS]).astype(np.float64, copy=False)
    misfire = cols["misfire"].astype(np.bool_, copy=False)
    safety = cols["safety"].astype(np.bool_, copy=False)
    got = data_digest(cycle, x, u, xn, misfire, safety, is_train)
    if got != meta.get("data_sha256"):
        raise DatasetError(
            f"data digest mismatch: the values in {ppath} hash to {got}, metadata records "
            f"{meta.get('data_sha256')!r}"
        )
    return _make(x, u, xn, misfire, safety, is_train, cycle, meta)


def _check_schema(schema: pa.Schema, path: Path) -> None:
    for fld in SCHEMA:
        idx = schema.get_field_index(fld.name)
        if idx < 0:
            raise DatasetError(f"wrong schema in {path}: missing column {fld.name!r}")
        got = schema.field(idx).type
        if got != fld.type:
            raise DatasetError(
                f"wrong schema in {path}: column {fld.name!r} has type {got}, expected {fld.type}"
            )
    extra = [name for name in schema.names if name not in COLUMNS]
    if extra:
        raise DatasetError(f"wrong schema in {path}: unexpected columns {extra}")


def _check_metadata(schema: pa.Schema, meta: dict[str, Any], path: Path) -> None:
    raw = (schema.metadata or {}).get(METADATA_KEY)
    if raw is None:
        raise DatasetError(f"{path} carries no gemsmpc metadata in its parquet schema")
    try:
        inner = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"the parquet schema metadata of {path} is not valid JSON") from exc
    for source, m in (("metadata.json", meta), (PARQUET_NAME, inner)):
        if m.get("format") != FORMAT_NAME:
            raise DatasetError(f"{source}: format is {m.get('format')!r}, expected {FORMAT_NAME!r}")
        if not is_int(m.get("schema_version")) or m.get("schema_version") != SCHEMA_VERSION:
            raise DatasetError(
                f"{source}: schema_version is {m.get('schema_version')!r}, this gemsmpc "
                f"reads version {SCHEMA_VERSION}"
            )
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
