"""`gemsmpc import`: a plant's logs (CSV, Parquet) into a dataset: round trip, --map and
column order, cycle gaps, the time-ordered split, `gemsmpc train` on the result, and every
bad log refused in one line with exit code 2 and no folder left behind."""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from gemsmpc.cli import main
from gemsmpc.plant.dataset import load_dataset
from gemsmpc.system import load_system

# end-to-end jobs of the command line: run once, not in the test command's second pass
pytestmark = pytest.mark.pipeline

TANK_FILE = Path(__file__).resolve().parent / "plants" / "tank.toml"
TANK = load_system(TANK_FILE)
N_ROWS = 160


def _simulate(n: int = N_ROWS, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(x (n, 2), u (n, 1)): the tank's plant under held random inflows (x_i, then u_i is
    applied; x_{i+1} = plant.step(x_i, u_i, w_i))."""
    plant = TANK.make_plant()
    rng = np.random.default_rng(seed)
    levels = rng.uniform(TANK.u_low, TANK.u_high, size=(n // 8 + 1, 1))
    u = np.repeat(levels, 8, axis=0)[:n]
    x = np.empty((n, 2))
    x[0] = plant.steady_state(np.array([0.5]))
    for i in range(n - 1):
        x[i + 1] = plant.step(x[i], u[i], rng.standard_normal(1))
    return x, u


X, U = _simulate()


def _columns(x: np.ndarray = X, u: np.ndarray = U, **extra: list) -> dict[str, list]:
    cols: dict[str, list] = {"h": x[:, 0].tolist(), "T": x[:, 1].tolist(), "F": u[:, 0].tolist()}
    cols.update(extra)
    return cols


def write_csv(path: Path, cols: dict[str, list], delimiter: str = ",",
              above: list[str] = ()) -> Path:
    with open(path, "w", newline="") as fh:
        for line in above:
            fh.write(line + "\n")
        w = csv.writer(fh, delimiter=delimiter)
        names = list(cols)
        w.writerow(names)
        for i in range(len(cols[names[0]])):
            w.writerow([repr(cols[c][i]) if isinstance(cols[c][i], float) else cols[c][i]
                        for c in names])
    return path


def write_parquet(path: Path, cols: dict[str, list]) -> Path:
    pq.write_table(pa.table(cols), path)
    return path


def _run(argv: list[str]) -> tuple[int, str]:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(argv)
    return rc, buf.getvalue()


def _import(src: Path, out: Path, *extra: str) -> tuple[int, str]:
    return _run(["import", "--system", str(TANK_FILE), "--from", str(src), "--out", str(out),
                 "--no-plots", *extra])


def _expected(x: np.ndarray, u: np.ndarray, pairs: np.ndarray | None = None):
    """(x, u, x_next, failed) of consecutive rows (all pairs, or rows `pairs` -> +1)."""
    a = np.arange(len(x) - 1) if pairs is None else pairs
    return x[a], u[a], x[a + 1], TANK.failure_mask(x[a + 1])


def _same(ds, x, u, xn, failed) -> None:
    assert np.array_equal(ds.x, x) and np.array_equal(ds.u, u)
    assert np.array_equal(ds.x_next, xn) and np.array_equal(ds.failed, failed)
    assert not ds.safety.any()


# --- round trips --------------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_round_trip(tmp_path, fmt):
    src = tmp_path / f"logs.{fmt}"
    (write_csv if fmt == "csv" else write_parquet)(src, _columns())
    out = tmp_path / "data"
    rc, text = _import(src, out)
    assert rc == 0
    ds = load_dataset(out, system=TANK)
    _same(ds, *_expected(X, U))
    n = N_ROWS - 1
    assert len(ds) == n and np.array_equal(ds.cycle, np.arange(n))
    assert ds.is_train.sum() == (4 * n) // 5  # the campaign's 80/20 rule at 0.2
    meta = json.loads((out / "metadata.json").read_text())
    imp = meta["imported"]
    assert imp["file_sha256"] == hashlib.sha256(src.read_bytes()).hexdigest()
    assert imp["file"] == str(src.resolve()) and imp["format"] == fmt
    assert imp["failed_column"] is None and imp["cycle_column"] is None
    assert meta["counts"]["rows"] == N_ROWS and meta["counts"]["gaps"] == 0
    assert meta["counts"]["rows_dropped"] == 0
    assert meta["generation"]["command"] == "gemsmpc import"
    cov = json.loads((out / "coverage.json").read_text())
    assert cov["n_records"] == n and [p["values"] for p in cov["points"]] == [[340.0], [345.0]]
    assert f"split         {(4 * n) // 5} train / {n - (4 * n) // 5} test" in text
    assert sorted(p.name for p in out.iterdir()) == ["campaign.parquet", "coverage.json",
                                                       "metadata.json"]
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_map_other_names_order_and_extra_columns(tmp_path):
    cols = {"temp_K": X[:, 1].tolist(), "note": ["x"] * N_ROWS, "inflow": U[:, 0].tolist(),
            "level_m": X[:, 0].tolist()}
    src = write_csv(tmp_path / "logs.csv", cols)
    out = tmp_path / "data"
    rc, _ = _import(src, out, "--map", "h=level_m", "T=temp_K", "--map", "F=inflow")
    assert rc == 0
    ds = load_dataset(out, system=TANK)
    _same(ds, *_expected(X, U))
    assert ds.metadata["imported"]["columns"] == {"h": "level_m", "T": "temp_K", "F": "inflow"}


def test_cycle_gaps_break_pairs(tmp_path):
    cycles = np.arange(100, 100 + N_ROWS)
    keep = ~np.isin(cycles, [110, 111, 150])  # three missing cycles, two gaps
    x, u, c = X[keep], U[keep], cycles[keep]
    src = write_parquet(tmp_path / "logs.parquet", _columns(x, u, k=c.tolist()))
    out = tmp_path / "data"
    rc, _ = _import(src, out, "--cycle", "k")
    assert rc == 0
    ds = load_dataset(out, system=TANK)
    pairs = np.flatnonzero(np.diff(c) == 1)
    assert len(ds) == N_ROWS - 3 - 1 - 2 == pairs.size  # rows - 1, minus one per gap
    _same(ds, *_expected(x, u, pairs))
    assert np.array_equal(ds.cycle, c[pairs])
    assert 109 not in ds.cycle and 149 not in ds.cycle and 112 in ds.cycle
    assert ds.metadata["counts"]["gaps"] == 2


def test_time_ordered_split(tmp_path):
    src = write_csv(tmp_path / "logs.csv", _columns())
    out = tmp_path / "data"
    rc, text = _import(src, out, "--test-share", "0.25")
    assert rc == 0
    ds = load_dataset(out, system=TANK)
    n = N_ROWS - 1
    n_test = math.ceil(n / 4)
    assert (~ds.is_train).sum() == n_test
    assert ds.is_train[: n - n_test].all() and not ds.is_train[n - n_test:].any()
    assert ds.train().cycle.max() < ds.test().cycle.min()
    assert f"{n - n_test} train / {n_test} test" in text


def test_failed_column_flags_the_next_state(tmp_path):
    flag = np.zeros(N_ROWS, dtype=bool)
    flag[[20, 21, 90]] = True
    src = write_csv(tmp_path / "logs.csv",
                    _columns(bad=["true" if f else "false" for f in flag]))
    out = tmp_path / "data"
    assert _import(src, out, "--failed", "bad")[0] == 0
    ds = load_dataset(out, system=TANK)
    assert np.array_equal(ds.failed, flag[1:])  # record k carries the flag of x_{k+1}
    assert ds.metadata["counts"]["overflows"] == 3


def test_drop_invalid_counts_rows_and_breaks_pairs(tmp_path):
    cols = _columns()
    cols["T"][30] = float("nan")
    cols["F"][31] = float("inf")
    src = write_csv(tmp_path / "logs.csv", cols)
    out = tmp_path / "data"
    assert _import(src, out, "--drop-invalid")[0] == 0
    ds = load_dataset(out, system=TANK)
    keep = np.setdiff1d(np.arange(N_ROWS), [30, 31])
    pairs = keep[:-1][np.diff(keep) == 1]
    _same(ds, *_expected(X, U, pairs))
    c = ds.metadata["counts"]
    assert c["rows_dropped"] == 2 and c["gaps"] == 1 and c["records"] == N_ROWS - 4


def test_max_outside_can_be_raised(tmp_path):
    x = X.copy()
    x[:60, 1] = 365.0  # 37.5 % of T above its box [280, 360] K
    src = write_csv(tmp_path / "logs.csv", _columns(x))
    assert _import(src, tmp_path / "a", "--max-outside", "0.3")[0] == 2
    assert not (tmp_path / "a").exists()
    assert _import(src, tmp_path / "b", "--max-outside", "0.4")[0] == 0
    meta = load_dataset(tmp_path / "b").metadata
    assert meta["imported"]["share_outside_box"]["T"] == pytest.approx(60 / N_ROWS)


def test_an_empty_out_directory_is_used(tmp_path):
    src = write_csv(tmp_path / "logs.csv", _columns())
    out = tmp_path / "data"
    out.mkdir()
    assert _import(src, out)[0] == 0
    assert len(load_dataset(out)) == N_ROWS - 1


def test_train_runs_on_the_imported_data(tmp_path, capsys):
    src = write_parquet(tmp_path / "logs.parquet", _columns())
    data = tmp_path / "data"
    assert _import(src, data)[0] == 0
    capsys.readouterr()
    rc, text = _run(["train", "--system", str(TANK_FILE), "--data", str(data), "--out",
                     str(tmp_path / "models"), "--epochs-fhat", "2", "--epochs-uncertainty",
                     "1", "--decoder-hidden", "8,8", "--eval-samples", "200", "--no-plots",
                     "--no-progress"])
    assert rc == 0 and "wrote" in text
    assert (tmp_path / "models" / "models.json").is_file()
    err = capsys.readouterr().err
    # the coverage warnings of `gemsmpc train`: the tank's references, thin in 159 records
    assert err.count("gemsmpc train: warning:") == 2 and "fewer than 200" in err


# --- bad logs: one line, exit code 2, no folder -------------------------------------------------


def _bad_cases() -> dict[str, tuple]:
    """name -> (make(dir) -> path, extra args, expected text in the error line)."""
    def csv_of(cols, **kw):
        return lambda d: write_csv(d / "logs.csv", cols, **kw)

    def pq_of(cols):
        return lambda d: write_parquet(d / "logs.parquet", cols)

    def raw(name, data: bytes):
        def make(d):
            (d / name).write_bytes(data)
            return d / name
        return make

    def truncated(d):
        p = write_parquet(d / "logs.parquet", _columns())
        b = p.read_bytes()
        p.write_bytes(b[: len(b) // 2])
        return p

    def corrupt(d):
        p = write_parquet(d / "logs.parquet", _columns())
        b = bytearray(p.read_bytes())
        b[-8:-4] = b"\xff\xff\xff\x7f"  # the footer length
        p.write_bytes(bytes(b))
        return p

    no_t = {k: v for k, v in _columns().items() if k != "T"}
    text_value = _columns()
    text_value["T"] = [str(v) for v in text_value["T"]]
    text_value["T"][6] = "hot"
    nan_value = _columns()
    nan_value["h"][9] = float("nan")
    inf_value = _columns()
    inf_value["F"][4] = float("inf")
    empty_value = _columns()
    empty_value["T"] = [repr(v) for v in empty_value["T"]]
    empty_value["T"][3] = ""
    back = _columns(k=list(range(N_ROWS)))
    back["k"][50] = 48
    celsius = _columns(X * np.array([1.0, 0.0]) + np.array([0.0, 60.0]))  # T in °C
    tiny = _columns(X[:9], U[:9])
    header = b"h,T,F\n"
    return {
        "missing column": (csv_of(no_t), (), "no column 'T' (state T)"),
        "missing mapped column": (csv_of(_columns()), ("--map", "T=temp"),
                                  "no column 'temp' (state T)"),
        "missing cycle column": (csv_of(_columns()), ("--cycle", "k"),
                                 "no column 'k' (the cycle column, --cycle)"),
        "duplicate column": (lambda d: _dup(d), (), "column 'T' (state T) appears 2 times"),
        "non-numeric value": (csv_of(text_value), (),
                              "line 8 (row 7), column 'T' (state T): 'hot' is not a number"),
        "non-numeric parquet": (pq_of(text_value), (),
                                "row 7, column 'T' (state T): 'hot' is not a number"),
        "nan": (csv_of(nan_value), (), "line 11 (row 10): column 'h' is empty/NaN"),
        "inf parquet": (pq_of(inf_value), (), "row 5: column 'F' is inf"),
        "empty value": (csv_of(empty_value), (), "line 5 (row 4): column 'T' is empty/NaN"),
        "nan and too few after dropping": (csv_of(_columns(X[:12], U[:12]) | {
            "h": [float("nan")] * 3 + X[3:12, 0].tolist()}), ("--drop-invalid",),
            "too few records for training"),
        "cycle not increasing": (csv_of(back), ("--cycle", "k"),
                                 "the cycle column 'k' is not increasing: line 52 (row 51) "
                                 "has cycle 48 after 49"),
        "cycle not integer": (csv_of(_columns(k=[i + 0.5 for i in range(N_ROWS)])),
                              ("--cycle", "k"),
                              "column 'k' (the cycle column): 0.5 is not an integer cycle number"),
        "too few records": (csv_of(tiny), (), "8 records"),
        "outside the box": (csv_of(celsius), (), "column 'T' (state T) 100.0% outside "
                            "[280, 360] K"),
        "empty file": (raw("logs.csv", b""), (), "the file is empty (0 bytes)"),
        "empty parquet file": (raw("logs.parquet", b""), (), "the file is empty"),
        "header only": (raw("logs.csv", header), (), "no data rows"),
        "blank lines only": (raw("logs.csv", b"\n\n  \n"), (), "the file is empty"),
        "truncated parquet": (truncated, (), "a truncated or corrupt Parquet file"),
        "corrupt parquet": (corrupt, (), "a truncated or corrupt Parquet file"),
        "text as parquet": (raw("logs.parquet", header + b"1,2,3\n"), (),
                            "a truncated or corrupt Parquet file"),
        "semicolon delimiter": (csv_of(_columns(), delimiter=";"), (),
                                "a CSV with another delimiter"),
        "tab delimiter": (csv_of(_columns(), delimiter="\t"), (), "holding tabs"),
        "no header row": (raw("logs.csv", b"1.0,340.0,0.5\n1.1,341.0,0.5\n"), (),
                          "no header row"),
        "header row further down": (csv_of(_columns(), above=["# tank logs", "# 2026"]), (),
                                    "the header row is line 3, not line 1"),
        "broken row": (raw("logs.csv", header + b"1.0,340.0,0.5\n1.0,340.0\n"), (),
                       "line 3 has 2 fields, the header (line 1) has 3"),
        "binary csv": (raw("logs.csv", b"\xff\xfe\x00\x01garbage"), (), "not a UTF-8 text"),
        "unknown format": (raw("logs.xlsx", b"PK"), (), "unknown log format '.xlsx'"),
        "missing file": (lambda d: d / "nowhere.csv", (), "no such file"),
        "bad map name": (csv_of(_columns()), ("--map", "level=h"),
                         "'level' is not a state or input"),
        "failed flag": (csv_of(_columns(bad=["maybe"] * N_ROWS)), ("--failed", "bad"),
                        "'maybe' is not a failure flag"),
    }


def _dup(d: Path) -> Path:
    p = d / "logs.csv"
    with open(p, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["h", "T", "F", "T"])
        for i in range(N_ROWS):
            w.writerow([X[i, 0], X[i, 1], U[i, 0], X[i, 1]])
    return p


BAD = _bad_cases()


@pytest.mark.parametrize("case", list(BAD))
def test_bad_log_is_one_line_exit_2_and_no_folder(tmp_path, capsys, case):
    make, extra, expected = BAD[case]
    src = make(tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    out = tmp_path / "new" / "data"
    rc = main(["import", "--system", str(TANK_FILE), "--from", str(src), "--out", str(out),
               "--no-plots", *extra])
    err = capsys.readouterr().err
    assert rc == 2
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("gemsmpc import: error: ")
    assert expected in lines[0], lines[0]
    if "--map" not in extra:
        assert f"{src}: " in lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no folder, no temp dir


def test_a_non_empty_out_is_refused(tmp_path, capsys):
    src = write_csv(tmp_path / "logs.csv", _columns())
    out = tmp_path / "data"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert _import(src, out)[0] == 2
    assert "exists and is not empty" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["keep.txt"]


def test_a_failed_write_leaves_nothing(tmp_path, monkeypatch):
    """An error after the temporary directory exists (here: in the coverage report) removes
    it, and the parents this command created."""
    import gemsmpc.plant.coverage as coverage

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(coverage, "write_coverage", boom)
    src = write_csv(tmp_path / "logs.csv", _columns())
    assert _import(src, tmp_path / "a" / "b" / "data")[0] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["logs.csv"]


def test_the_engines_campaign_as_logs_imports_to_the_same_records(tmp_path):
    """A campaign of the virtual engine written out as a log (one row per cycle, inputs
    under other names, a misfire column) imports to the campaign's own records."""
    from gemsmpc.plant.campaign import operating_point_counts, run_campaign

    engine = load_system("virtual-engine")
    c = run_campaign(600, 3, progress=False, system=engine)
    x = np.vstack([c.x, c.x_next[-1:]])
    u = np.vstack([c.u, c.u[-1:]])
    misfire = np.concatenate([[False], c.failed])  # the flag of each row's own state
    cols = {"cycle": list(range(601)), "NVO_degCA": u[:, 0].tolist(), "tf": u[:, 1].tolist(),
            "tw": u[:, 2].tolist(), "imep": x[:, 1].tolist(), "ca50": x[:, 0].tolist(),
            "dpmax": x[:, 2].tolist(), "misfire": misfire.tolist()}
    src = write_parquet(tmp_path / "bench.parquet", cols)
    out = tmp_path / "data"
    rc, text = _run(["import", "--from", str(src), "--out", str(out), "--map", "nvo=NVO_degCA",
                     "--cycle", "cycle", "--failed", "misfire", "--no-plots"])
    assert rc == 0
    ds = load_dataset(out, system=engine)
    for name in ("x", "u", "x_next", "failed", "is_train", "cycle"):
        assert np.array_equal(getattr(ds, name), getattr(c, name)), name
    meta = ds.metadata
    assert meta["operating_point_counts"] == operating_point_counts(c.x, c.is_train, engine)
    assert meta["counts"]["misfires"] == int(c.failed.sum())
    assert "near (2 °CA, 2.2 bar) ±0.5 °CA/±0.1 bar" in text


def test_figures_with_plots(tmp_path, capsys):
    src = write_csv(tmp_path / "logs.csv", _columns())
    out = tmp_path / "data"
    rc, text = _run(["import", "--system", str(TANK_FILE), "--from", str(src), "--out",
                     str(out)])
    assert rc == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "campaign.parquet", "coverage.json", "coverage.png", "data_histograms.png",
        "data_timeseries.png", "metadata.json"]
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["generation"]["coverage"] == ["coverage.json", "coverage.png"]
    assert sorted(meta["generation"]["plots"]) == ["data_histograms.png", "data_timeseries.png"]
    from matplotlib.image import imread

    assert imread(out / "coverage.png").shape[1] >= 1000
    # the thin references of the protocol, one warning line each (159 records in all)
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and all(e.startswith("gemsmpc import: warning: a reference of the "
                                              "protocol, T = (34") for e in err)
    assert "near (340 K) ±4 K:" in text
