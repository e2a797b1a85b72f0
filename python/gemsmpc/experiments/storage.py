"""The study directory: manifest, per-run Parquet files written atomically, loading.

Layout of a study directory:

    manifest.json                       settings, their digest, seeds, plant and model hash
    runs/<controller>/run_<r>.parquet   one file per (controller, run), COLUMNS of closed_loop
    summary.json                        the metrics (written after the last run)

A run file appears by `os.replace` of a fsync'ed temporary file in the same directory, so a
file that exists is complete: a kill at any moment leaves finished runs intact and at most
a temporary file, which the next start removes.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.parquet as pq

from gemsmpc.errors import StudyMismatchError
from gemsmpc.experiments.closed_loop import COLUMNS
from gemsmpc.experiments.protocol import FORMAT_VERSION, StudySettings, run_seed_entropy
from gemsmpc.fileio import TMP_SUFFIX, atomic_write, atomic_write_json

MANIFEST = "manifest.json"
SUMMARY = "summary.json"
_META_KEY = b"gemsmpc.study"

_ARROW_TYPES: dict[str, pa.DataType] = {
    "str": pa.string(),
    "int32": pa.int32(),
    "float64": pa.float64(),
    "bool": pa.bool_(),
}
SCHEMA = pa.schema([(name, _ARROW_TYPES[t]) for name, t in COLUMNS.items()])


def run_path(study_dir: Path, controller: str, run: int) -> Path:
    return study_dir / "runs" / controller / f"run_{run:04d}.parquet"


# -- manifest -----------------------------------------------------------------------------------


def make_manifest(
    settings: StudySettings,
    plant_version: str,
    x0: npt.NDArray[np.float64],
    u_start: npt.NDArray[np.float64],
    models_dir: str | None,
) -> dict[str, Any]:
    """The manifest of a study (`compared` keys decide whether a restart may resume)."""
    from gemsmpc import __version__

    return {
        "format_version": FORMAT_VERSION,
        "settings": settings.to_json(),
        "settings_digest": settings.digest(),
        "plant_version": plant_version,
        "noise": "run r: numpy default_rng(SeedSequence([seed, r])).standard_normal((cycles, 2))",
        "run_seed_entropy": {str(r): run_seed_entropy(settings.seed, r) for r in range(3)},
        "x0": [float(v) for v in x0],
        "u_start": [float(v) for v in u_start],
        "models_dir": None if models_dir is None else str(Path(models_dir).resolve()),
        "package_version": __version__,
        "created_unix": time.time(),
    }


_COMPARED = ("format_version", "settings", "plant_version")


def _settings_diff(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    diffs = []
    for key in sorted(set(old) | set(new)):
        if key == "settings":
            for k in sorted(set(old.get(key, {})) | set(new.get(key, {}))):
                a, b = old.get(key, {}).get(k), new.get(key, {}).get(k)
                if a != b:
                    diffs.append(f"{k}: {a!r} in the directory, {b!r} now")
        elif key in _COMPARED and old.get(key) != new.get(key):
            diffs.append(f"{key}: {old.get(key)!r} in the directory, {new.get(key)!r} now")
    return diffs


def open_study_dir(study_dir: Path, manifest: dict[str, Any]) -> bool:
    """Create the study directory with `manifest`, or check the one that is there.

    Returns True if an existing study is resumed. Removes leftover temporary files.

    # Errors
    StudyMismatchError (a ValueError) if the directory holds a study with other settings,
    naming every differing setting; ValueError if it is not a study directory but not empty.
    """
    study_dir.mkdir(parents=True, exist_ok=True)
    mpath = study_dir / MANIFEST
    if mpath.exists():
        try:
            old = json.loads(mpath.read_text())
        except json.JSONDecodeError as exc:
            raise StudyMismatchError(f"{mpath} is not a valid study manifest ({exc})") from exc
        diffs = _settings_diff(
            {k: old.get(k) for k in _COMPARED}, {k: manifest.get(k) for k in _COMPARED}
        )
        if diffs:
            raise StudyMismatchError(
                f"{study_dir} holds a study with different settings; resume it with its own "
                "settings, or choose another --out:\n  " + "\n  ".join(diffs)
            )
        for tmp in (study_dir / "runs").rglob(f"*{TMP_SUFFIX}"):
            tmp.unlink(missing_ok=True)
        return True
    # A kill while the manifest was being written leaves only its temporary file.
    for tmp in study_dir.glob(f".{MANIFEST}.*{TMP_SUFFIX}"):
        tmp.unlink(missing_ok=True)
    if any(p.name != ".gitkeep" for p in study_dir.iterdir()):
        raise ValueError(
            f"{study_dir} is not empty and holds no study manifest; choose another --out"
        )
    atomic_write_json(mpath, manifest)
    return False


def read_manifest(study_dir: Path) -> dict[str, Any]:
    mpath = Path(study_dir) / MANIFEST
    if not mpath.exists():
        raise FileNotFoundError(f"{study_dir} is not a study directory (no {MANIFEST})")
    return json.loads(mpath.read_text())  # type: ignore[no-any-return]


# -- run files ----------------------------------------------------------------------------------


def write_run(
    study_dir: Path, settings: StudySettings, controller: str, run: int, columns: dict[str, Any]
) -> Path:
    """Write one run's record atomically; returns its path."""
    arrays = [
        pa.array(list(columns[n]) if COLUMNS[n] == "str" else columns[n], type=f.type)
        for n, f in zip(SCHEMA.names, SCHEMA, strict=True)
    ]
    meta = {
        "settings_digest": settings.digest(),
        "controller": controller,
        "run": run,
        "noise_seed_entropy": run_seed_entropy(settings.seed, run),
    }
    table = pa.Table.from_arrays(arrays, schema=SCHEMA.with_metadata({_META_KEY: json.dumps(meta)}))
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="zstd")
    path = run_path(study_dir, controller, run)
    atomic_write(path, sink.getvalue().to_pybytes())
    return path


def check_run_file(path: Path, settings: StudySettings, controller: str, run: int) -> None:
    """Raise ValueError unless `path` is a complete record of (controller, run) of this study."""
    try:
        pf = pq.ParquetFile(path)
        meta = json.loads(pf.schema_arrow.metadata[_META_KEY])
    except Exception as exc:
        raise ValueError(
            f"{path} is not a readable run file ({exc}); delete it to recompute"
        ) from exc
    expected = {"settings_digest": settings.digest(), "controller": controller, "run": run}
    got = {k: meta.get(k) for k in expected}
    if got != expected or pf.metadata.num_rows != settings.cycles:
        raise ValueError(
            f"{path} belongs to another study or run ({got}, {pf.metadata.num_rows} rows; "
            f"expected {expected}, {settings.cycles} rows); delete it to recompute"
        )


def finished_runs(study_dir: Path, settings: StudySettings) -> set[tuple[str, int]]:
    """(controller, run) pairs whose files exist and are valid."""
    done = set()
    for c in settings.controllers:
        for r in range(settings.runs):
            p = run_path(study_dir, c, r)
            if p.exists():
                check_run_file(p, settings, c, r)
                done.add((c, r))
    return done


def load_runs(study_dir: Path, controllers: Iterable[str] | None = None) -> dict[str, pa.Table]:
    """Per controller, the concatenated run records (ordered by run), as pyarrow Tables.

    Reads every run file present (a study in progress gives its finished runs).
    """
    study_dir = Path(study_dir)
    manifest = read_manifest(study_dir)
    names = manifest["settings"]["controllers"] if controllers is None else list(controllers)
    out = {}
    for c in names:
        files = sorted((study_dir / "runs" / c).glob("run_*.parquet"))
        if files:
            out[c] = pa.concat_tables([pq.read_table(f) for f in files]).replace_schema_metadata(
                None
            )
    return out


def load_study(study_dir: str | Path) -> Any:
    """All run records of a study as one pandas DataFrame (needs pandas)."""
    tables = load_runs(Path(study_dir))
    if not tables:
        raise ValueError(f"{study_dir} holds no finished runs")
    return pa.concat_tables(list(tables.values())).to_pandas()
