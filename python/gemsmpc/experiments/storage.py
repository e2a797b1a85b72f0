"""The study directory: manifest, per-run Parquet files written atomically, loading.

Layout of a study directory:

    manifest.json                       settings, their digest, seeds, the system (its whole
                                        definition), model hash, the
                                        machine that created it (`platform`)
    runs/<controller>/run_<r>.parquet   one file per (controller, run), the system's columns
                                        (`closed_loop.run_columns`)
    summary.json                        the metrics (written after the last run)

A run file appears by `os.replace` of a fsync'ed temporary file in the same directory, so a
file that exists is complete: a kill at any moment leaves finished runs intact and at most
a temporary file, which the next start removes.

A study directory belongs to one process at a time: `study_lock` (an exclusive
`fcntl.flock` on `.gemsmpc.lock`, which records the holder's pid; released by the operating
system if the holder dies) is held for a study's whole run (`run_study`). A second process
is refused with `StudyLockedError` naming the holder's pid. Temporary files are removed
only while holding the lock (so never a live one of a running study), and the manifest is
created exclusively (`gemsmpc.fileio.atomic_create`).
"""

from __future__ import annotations

import json
import time
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.parquet as pq

from gemsmpc.checks import check_format_version
from gemsmpc.errors import StudyMismatchError
from gemsmpc.experiments.closed_loop import run_columns
from gemsmpc.experiments.protocol import FORMAT_VERSION, StudySettings, run_seed_entropy
from gemsmpc.fileio import (
    LOCK_NAME,
    TMP_SUFFIX,
    DirectoryLock,
    DirectoryLockedError,
    atomic_create,
    atomic_write,
)
from gemsmpc.platform import platform_info

MANIFEST = "manifest.json"
SUMMARY = "summary.json"
_META_KEY = b"gemsmpc.study"

_ARROW_TYPES: dict[str, pa.DataType] = {
    "str": pa.string(),
    "int32": pa.int32(),
    "float64": pa.float64(),
    "bool": pa.bool_(),
}


def run_schema(system: Any = None) -> pa.Schema:
    """The Arrow schema of a run file of `system` (default: the virtual engine)."""
    return pa.schema([(name, _ARROW_TYPES[t]) for name, t in run_columns(system).items()])


def __getattr__(name: str) -> Any:
    # `SCHEMA`: the default system's run-file schema, for callers from before systems existed
    if name == "SCHEMA":
        return run_schema(None)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


#: Another process holds the study directory (`.pid`, `.host`: the holder).
StudyLockedError = DirectoryLockedError


def study_lock(study_dir: Path) -> DirectoryLock:
    """The lock that makes `study_dir` (which must exist) belong to one process at a time
    (module doc). Re-entrant in the thread holding it."""
    return DirectoryLock(study_dir, "study directory")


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
    """The manifest of a study (`compared` keys decide whether a restart may resume). It
    holds the system's whole definition (`system`: name, version, digest, `definition` =
    `System.to_dict()`, `source` = the file it was read from), so that the study can be read
    without the system file."""
    from gemsmpc import __version__

    system = settings.system
    return {
        "format_version": FORMAT_VERSION,
        "settings": settings.to_json(),
        "settings_digest": settings.digest(),
        "plant_version": plant_version,
        "system": {
            "name": system.name,
            "version": system.version,
            "digest": system.digest(),
            "definition": system.to_dict(),
            "source": None if system.source is None else str(system.source),
        },
        "noise": "run r: numpy default_rng(SeedSequence([seed, r])).standard_normal((cycles, "
        f"{system.noise_dim}))",
        "run_seed_entropy": {str(r): run_seed_entropy(settings.seed, r) for r in range(3)},
        "x0": [float(v) for v in x0],
        "u_start": [float(v) for v in u_start],
        "models_dir": None if models_dir is None else str(Path(models_dir).resolve()),
        "package_version": __version__,
        # beside the digest, not in the settings: the same settings give the same numbers
        # only on the same packages and instruction set (gemsmpc.platform)
        "platform": platform_info(),
        "created_unix": time.time(),
    }


_COMPARED = ("format_version", "settings", "plant_version")


def manifest_system(manifest: dict[str, Any], where: str = "manifest") -> Any:
    """The `System` a study manifest records (its definition; `source` kept so that a
    plant file relative to the system file is found).

    # Errors
    StudyMismatchError (one line) if the record is missing or invalid, or its digest does
    not match the definition.
    """
    from gemsmpc.system import System, SystemFileError

    rec = manifest.get("system")
    if not isinstance(rec, dict) or not isinstance(rec.get("definition"), dict):
        raise StudyMismatchError(f"{where}: no system definition")
    src = rec.get("source")
    try:
        system = System.from_dict(rec["definition"], source=src if isinstance(src, str) else None)
    except SystemFileError as exc:
        raise StudyMismatchError(f"{where}: invalid system definition ({exc})") from None
    if rec.get("digest") != system.digest():
        raise StudyMismatchError(f"{where}: the system's digest does not match its definition")
    return system


def manifest_settings(manifest: dict[str, Any], where: str = "manifest") -> StudySettings:
    """The `StudySettings` of a study manifest, with the system it records.

    # Errors
    StudyMismatchError (one line) for an invalid system record or settings.
    """
    system = manifest_system(manifest, where)
    try:
        return StudySettings.from_json(manifest["settings"], system=system)
    except (TypeError, ValueError, KeyError) as exc:
        raise StudyMismatchError(f"{where}: invalid settings ({exc})") from exc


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


def _leftover(p: Path) -> bool:
    """Files a directory may hold and still count as empty (no study in it yet)."""
    name = p.name
    return name in (".gitkeep", LOCK_NAME) or (
        name.startswith(f".{MANIFEST}.") and name.endswith(TMP_SUFFIX)
    )


def check_study_dir(study_dir: Path, manifest: dict[str, Any]) -> bool:
    """Whether `study_dir` can take the study of `manifest`, without writing anything.

    Returns True if it holds this study (resume), False if it does not exist or is empty.

    # Errors
    StudyMismatchError (a ValueError) if it holds a study with other settings, naming every
    differing setting, or an unreadable manifest; ValueError if it is a file, or a non-empty
    directory without a manifest.
    """
    if not study_dir.exists():
        return False
    if not study_dir.is_dir():
        raise ValueError(f"{study_dir} exists and is not a directory; choose another --out")
    mpath = study_dir / MANIFEST
    if mpath.exists():
        try:
            old = json.loads(mpath.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise StudyMismatchError(f"{mpath} is not a valid study manifest ({exc})") from exc
        if not isinstance(old, dict):
            raise StudyMismatchError(f"{mpath} is not a valid study manifest (not an object)")
        check_format_version(
            old.get("format_version"), FORMAT_VERSION, str(mpath), StudyMismatchError
        )
        diffs = _settings_diff(
            {k: old.get(k) for k in _COMPARED}, {k: manifest.get(k) for k in _COMPARED}
        )
        if diffs:
            raise StudyMismatchError(
                f"{study_dir} holds a study with different settings; resume it with its own "
                "settings, or choose another --out:\n  " + "\n  ".join(diffs)
            )
        return True
    if any(not _leftover(p) for p in study_dir.iterdir()):
        raise ValueError(
            f"{study_dir} is not empty and holds no study manifest; choose another --out"
        )
    return False


def open_study_dir(study_dir: Path, manifest: dict[str, Any]) -> bool:
    """Create the study directory with `manifest`, or check the one that is there.

    Returns True if an existing study is resumed. Checks first (`check_study_dir`: a refused
    start writes nothing, and does not create the directory), then holds the study lock
    (`study_lock`; re-entrant, so a caller may hold it already) while it checks again,
    removes leftover temporary files and creates the manifest exclusively.

    # Errors
    As `check_study_dir`; StudyLockedError if another process holds the directory.
    """
    check_study_dir(study_dir, manifest)
    created = not study_dir.exists()
    study_dir.mkdir(parents=True, exist_ok=True)
    try:
        with study_lock(study_dir):
            resumed = check_study_dir(study_dir, manifest)
            # A kill while the manifest was being written leaves its temporary file.
            for tmp in study_dir.glob(f".{MANIFEST}.*{TMP_SUFFIX}"):
                tmp.unlink(missing_ok=True)
            if resumed:
                for tmp in (study_dir / "runs").rglob(f"*{TMP_SUFFIX}"):
                    tmp.unlink(missing_ok=True)
                return True
            text = json.dumps(manifest, indent=2, sort_keys=True) + "\n"
            atomic_create(study_dir / MANIFEST, text.encode())
            return False
    except BaseException:
        if created:  # leave the folder as it was: not there
            try:
                study_dir.rmdir()
            except OSError:
                pass
        raise


def read_manifest(study_dir: Path) -> dict[str, Any]:
    """The manifest of a study directory, checked to be a manifest of this format version.

    # Errors
    FileNotFoundError if there is none; StudyMismatchError if it is unreadable or of
    another format version.
    """
    mpath = Path(study_dir) / MANIFEST
    if not mpath.exists():
        raise FileNotFoundError(f"{study_dir} is not a study directory (no {MANIFEST})")
    try:
        doc = json.loads(mpath.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise StudyMismatchError(f"{mpath} is not a valid study manifest ({exc})") from exc
    if not isinstance(doc, dict) or not isinstance(doc.get("settings"), dict):
        raise StudyMismatchError(f"{mpath} is not a valid study manifest (no settings)")
    check_format_version(doc.get("format_version"), FORMAT_VERSION, str(mpath), StudyMismatchError)
    return doc


# -- run files ----------------------------------------------------------------------------------


def write_run(
    study_dir: Path, settings: StudySettings, controller: str, run: int, columns: dict[str, Any],
    reused_from: dict[str, Any] | None = None,
) -> Path:
    """Write one run's record (the columns of `run_columns(settings.system)`) atomically;
    returns its path. `reused_from`: the study the run was copied from (`reuse`), kept in
    the file's metadata."""
    kinds = run_columns(settings.system)
    schema = run_schema(settings.system)
    missing = [n for n in schema.names if n not in columns]
    if missing:
        raise ValueError(f"run record of {controller!r} run {run}: missing column(s) "
                         f"{', '.join(missing)} of system {settings.system.name!r}")
    arrays = [
        pa.array(list(columns[n]) if kinds[n] == "str" else columns[n], type=f.type)
        for n, f in zip(schema.names, schema, strict=True)
    ]
    meta = {
        "settings_digest": settings.digest(),
        "controller": controller,
        "run": run,
        "noise_seed_entropy": run_seed_entropy(settings.seed, run),
        **({} if reused_from is None else {"reused_from": reused_from}),
    }
    table = pa.Table.from_arrays(arrays, schema=schema.with_metadata({_META_KEY: json.dumps(meta)}))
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


class StrayFileWarning(UserWarning):
    """Files in a study's runs/ folder that are no runs of the study (ignored)."""


def stray_files(study_dir: Path, settings: StudySettings) -> list[Path]:
    """What `runs/` holds besides the study's run files: folders of controllers not in the
    study, files whose run index is >= `runs`, files of other names. Temporary files (a
    write in progress, or a kill's leftover) are not listed."""
    runs_dir = Path(study_dir) / "runs"
    if not runs_dir.is_dir():
        return []
    expected = {
        run_path(study_dir, c, r) for c in settings.controllers for r in range(settings.runs)
    }
    out: list[Path] = []
    for entry in sorted(runs_dir.iterdir()):
        if entry.is_dir() and entry.name in settings.controllers:
            out.extend(
                p
                for p in sorted(entry.iterdir())
                if p not in expected and not p.name.endswith(TMP_SUFFIX)
            )
        elif not entry.name.endswith(TMP_SUFFIX):
            out.append(entry)
    return out


def load_runs(study_dir: Path, controllers: Iterable[str] | None = None) -> dict[str, pa.Table]:
    """Per controller, the concatenated run records (ordered by run), as pyarrow Tables.

    Reads the study's run files that are present (a study in progress gives its finished
    runs): `runs/<controller>/run_<r>.parquet` for the study's controllers and r < runs,
    each checked to belong to this study and run (`check_run_file`: ValueError naming a
    file that does not). Anything else in `runs/` (a stray `run_0007.parquet` of a study
    with 3 runs, a folder of a controller not in the study) is no part of the study: it is
    ignored, with a `StrayFileWarning` naming it (`stray_files`).
    """
    study_dir = Path(study_dir)
    manifest = read_manifest(study_dir)
    settings = manifest_settings(manifest, f"{study_dir}/{MANIFEST}")
    names = list(settings.controllers) if controllers is None else list(controllers)
    strays = stray_files(study_dir, settings)
    if strays:
        shown = ", ".join(str(p.relative_to(study_dir)) for p in strays[:5])
        more = f" and {len(strays) - 5} more" if len(strays) > 5 else ""
        warnings.warn(
            f"{study_dir}: ignoring {len(strays)} file(s) in runs/ that are no runs of this "
            f"study ({settings.runs} runs of {', '.join(settings.controllers)}): {shown}{more}",
            StrayFileWarning,
            stacklevel=2,
        )
    out = {}
    for c in names:
        files = []
        for r in range(settings.runs):
            f = run_path(study_dir, c, r)
            if f.exists():
                check_run_file(f, settings, c, r)
                files.append(f)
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
