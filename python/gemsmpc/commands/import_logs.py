"""`gemsmpc import`: a plant's own logs (CSV or Parquet) into a dataset `gemsmpc train` reads.

The checks and the records: `gemsmpc.plant.logs`; the files: the campaign's format
(`gemsmpc.plant.dataset.write_records`) plus the coverage report (`gemsmpc.plant.coverage`)
and the data figures. Nothing is half-written: everything is built in a temporary directory
next to --out and renamed to --out at the end; on any error it is removed (and with it
any parent directory this command created), so a refused log leaves no folder behind.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from gemsmpc.plant.logs import DEFAULT_MAX_OUTSIDE, DEFAULT_TEST_SHARE, LOG_FORMATS


def _share(text: str) -> Any:
    from gemsmpc.plant.logs import parse_share

    try:
        return parse_share(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).split(": ", 1)[-1]) from None


def _max_outside(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number in [0, 1], got {text!r}") from None
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text}")
    return v


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "import",
        help="turn a plant's own logs (CSV or Parquet) into a dataset for `gemsmpc train`",
        description=(
            "Read time-ordered logs (one row per cycle: the states and inputs of --system, "
            "by name or --map), build the records (x_k, u_k, x_{k+1}) of consecutive rows (a "
            "gap in --cycle breaks the pair), split them in time (the last --test-share "
            "test) and write DIR/campaign.parquet + DIR/metadata.json (the campaign's format, "
            "recording the source file and its SHA-256), the coverage report "
            "DIR/coverage.json + coverage.png and the data figures. A bad log is one error "
            "line (exit code 2) and leaves no folder. See docs/data.md, 'Importing your own "
            "logs'."
        ),
    )
    p.add_argument("--from", dest="source", type=Path, required=True, metavar="LOGS",
                   help=f"the log file ({', '.join(LOG_FORMATS)}; a CSV is comma-separated "
                        "with a header row)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="the dataset directory to create (must not exist or be empty)")
    p.add_argument("--map", action="extend", nargs="+", default=[], metavar="NAME=COLUMN",
                   help="the log's column of a state or input NAME (default: the column "
                        "named NAME); repeatable")
    p.add_argument("--cycle", default=None, metavar="COLUMN",
                   help="integer cycle numbers, strictly increasing; a missing cycle breaks "
                        "the pair (default: every row follows the one before)")
    p.add_argument("--failed", default=None, metavar="COLUMN",
                   help="failure flag of the row's state (true/false or 1/0; default: the "
                        "system's [failure] rule)")
    p.add_argument("--test-share", type=_share, default=_share(DEFAULT_TEST_SHARE),
                   metavar="SHARE",
                   help=f"share of the records, the last in time, for the test split "
                        f"(default {DEFAULT_TEST_SHARE})")
    p.add_argument("--drop-invalid", action="store_true",
                   help="drop rows with NaN, inf or empty values (counted in the metadata) "
                        "instead of refusing the log")
    p.add_argument("--max-outside", type=_max_outside, default=DEFAULT_MAX_OUTSIDE,
                   metavar="SHARE",
                   help="refuse a state or input column with more than this share of values "
                        f"outside the system's box (default {DEFAULT_MAX_OUTSIDE:g})")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    return p


def _check_out(out: Path) -> None:
    if out.exists() or out.is_symlink():
        if not out.is_dir():
            raise ValueError(f"--out {out} exists and is not a directory")
        if any(out.iterdir()):
            raise ValueError(f"--out {out} exists and is not empty: gemsmpc import writes a "
                             "new dataset directory; choose another --out or remove it")


def _make_parents(parent: Path) -> list[Path]:
    """Create ``parent`` and its missing ancestors; returns those created, deepest first."""
    created = []
    p = parent
    while not p.exists():
        created.append(p)
        p = p.parent
    parent.mkdir(parents=True, exist_ok=True)
    return created


def run(args: argparse.Namespace) -> int:
    from gemsmpc.fileio import fsync_dir
    from gemsmpc.plant.campaign import failure_count_key
    from gemsmpc.plant.coverage import summary_lines, write_coverage
    from gemsmpc.plant.dataset import load_dataset, update_generation, write_records
    from gemsmpc.plant.logs import ImportSpec, import_logs, parse_map

    t_start = time.perf_counter()
    system = args.system
    out: Path = args.out
    _check_out(out)
    spec = ImportSpec(mapping=parse_map(args.map, system), cycle=args.cycle,
                      failed=args.failed, test_share=args.test_share,
                      drop_invalid=args.drop_invalid, max_outside=args.max_outside)
    result = import_logs(args.source, system, spec)  # all checks, in memory
    t_read = time.perf_counter()

    parent = out.absolute().parent
    created = _make_parents(parent)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.import-", suffix=".tmp", dir=parent))
    try:
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700; the dataset gets the usual mode
        write_records(result.records, system, result.metadata, tmp,
                      generation={"command": "gemsmpc import"})
        ds = load_dataset(tmp, system=system)  # the written files read back, validated
        t_write = time.perf_counter()
        report, cov_files = write_coverage(ds, tmp, plots=not args.no_plots, system=system)
        pngs: list[Path] = []
        if not args.no_plots:
            from gemsmpc.report import data_figures as plots

            pngs = [plots.plot_timeseries(ds, tmp / plots.TIMESERIES_NAME),
                    plots.plot_histograms(ds, tmp / plots.HISTOGRAMS_NAME)]
        t_end = time.perf_counter()
        timing = {"read_s": round(t_read - t_start, 3), "write_s": round(t_write - t_read, 3),
                  "report_s": round(t_end - t_write, 3), "total_s": round(t_end - t_start, 3)}
        update_generation(tmp, timing=timing, plots=[p.name for p in pngs],
                          coverage=[p.name for p in cov_files])
        if out.exists():
            out.rmdir()  # an empty --out: replaced by the finished directory
        os.rename(tmp, out)
        fsync_dir(parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        for d in created:
            try:
                d.rmdir()
            except OSError:
                break
        raise

    meta = result.metadata
    c, sp, imp = meta["counts"], meta["split"], meta["imported"]
    fcount = failure_count_key(system)
    lines = [
        f"gemsmpc import: {imp['file_name']} ({imp['format']}, sha256 "
        f"{imp['file_sha256'][:12]}), system {system.name} {system.version}",
        f"  wall time     {timing['total_s']:.2f} s (read {timing['read_s']:.2f} s, write "
        f"{timing['write_s']:.2f} s, report {timing['report_s']:.2f} s)",
        f"  rows          {c['rows']} ({c['rows_dropped']} dropped as invalid), "
        f"{c['gaps']} gap(s)",
        f"  records       {c['records']}; {fcount} {c[fcount]}",
        f"  split         {sp['n_train']} train / {sp['n_test']} test (time-ordered)",
        *summary_lines(report, system),
        f"  wrote         {out / 'campaign.parquet'}, {out / 'metadata.json'}",
    ]
    lines += [f"                {out / p.name}" for p in (*cov_files, *pngs)]
    print("\n".join(lines), file=sys.stdout)
    for w in report["warnings"]:
        print(f"gemsmpc import: warning: {w}", file=sys.stderr)
    return 0


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask
