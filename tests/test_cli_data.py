"""`gemsmpc data` end to end: files, figures, summary, overwrite protection, bad arguments."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from gemsmpc.cli import main
from gemsmpc.plant.dataset import load_dataset
from matplotlib.image import imread

# an end-to-end job of the command line: run once, not in the test command's second pass
# with other kernel sets (`-m "not pipeline"`: its exact assertions are same-path ones,
# resume and file round trips; the numerics it drives are tested across kernels elsewhere)
pytestmark = pytest.mark.pipeline

PNGS = ("data_timeseries.png", "data_histograms.png", "data_residuals.png")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("cli") / "data"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["data", "--cycles", "2000", "--seed", "5", "--out", str(out), "--no-progress"])
    assert rc == 0
    return out, buf.getvalue()


def test_writes_dataset_and_summary(run_dir):
    out, text = run_dir
    ds = load_dataset(out)
    assert len(ds) == 2000 and len(ds.train()) == 1600 and len(ds.test()) == 400
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["seed"] == 5
    ops = meta["operating_point_counts"]
    assert [(o["ca50"], o["imep"]) for o in ops] == [(7.0, 3.0), (2.0, 2.2)]
    assert meta["generation"]["timing"]["total_s"] > 0
    assert sorted(meta["generation"]["plots"]) == sorted(PNGS)
    assert "wall time" in text
    assert f"misfires      {meta['counts']['misfires']}" in text
    assert f"{meta['counts']['safety_interventions']} interventions" in text
    assert f"near (7 °CA, 3 bar) ±0.5/±0.1: {ops[0]['count']} records" in text
    assert f"near (2 °CA, 2.2 bar) ±0.5/±0.1: {ops[1]['count']} records" in text


def test_writes_the_coverage_report(run_dir):
    out, text = run_dir
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["generation"]["coverage"] == ["coverage.json", "coverage.png"]
    cov = json.loads((out / "coverage.json").read_text())
    assert cov["n_records"] == 2000 and cov["data_sha256"] == meta["data_sha256"]
    # the reference schedule's four points, then the campaign's two
    assert len(cov["points"]) == 6
    ops = {tuple(p["values"]): p["records"] for p in cov["points"]}
    for o in meta["operating_point_counts"]:  # the campaign's counts, the same rule
        assert ops[(o["ca50"], o["imep"])] == o["count"]
    thin = sum(p["thin"] for p in cov["points"])
    assert f"coverage      6 reference point(s), {thin} thin (< 200 records near)" in text
    assert imread(out / "coverage.png").shape[1] > 1000


@pytest.mark.parametrize("name", PNGS)
def test_pngs_are_real_figures(run_dir, name):
    out, _ = run_dir
    path = out / name
    assert path.stat().st_size > 20_000
    img = imread(path)
    assert img.ndim == 3 and img.shape[0] >= 400 and img.shape[1] >= 600
    # not a blank canvas: many distinct colours
    assert np.unique(img.reshape(-1, img.shape[2])[::7], axis=0).shape[0] > 50


def test_overwrite_protection(run_dir, capsys):
    out, _ = run_dir
    before = (out / "campaign.parquet").read_bytes()
    rc = main(
        [
            "data",
            "--cycles",
            "2000",
            "--seed",
            "6",
            "--out",
            str(out),
            "--no-progress",
            "--no-plots",
        ]
    )
    assert rc == 2
    err = capsys.readouterr().err
    assert "different settings" in err and "seed: 5 -> 6" in err and "--force" in err
    assert (out / "campaign.parquet").read_bytes() == before
    assert all((out / p).exists() for p in PNGS)


def test_same_settings_regenerate_identically(tmp_path, capsys):
    out = tmp_path / "d"
    args = [
        "data",
        "--cycles",
        "300",
        "--seed",
        "1",
        "--out",
        str(out),
        "--no-progress",
        "--no-plots",
    ]
    assert main(args) == 0
    first = (out / "campaign.parquet").read_bytes()
    assert main(args) == 0
    assert "identical settings" in capsys.readouterr().out
    assert (out / "campaign.parquet").read_bytes() == first  # deterministic file bytes
    assert not any((out / p).exists() for p in PNGS)
    assert (out / "coverage.json").is_file() and not (out / "coverage.png").exists()


def test_force_overwrites(tmp_path, capsys):
    out = tmp_path / "d"
    base = ["--out", str(out), "--no-progress", "--no-plots"]
    assert main(["data", "--cycles", "300", "--seed", "1", *base]) == 0
    assert main(["data", "--cycles", "400", "--seed", "1", *base]) == 2
    assert main(["data", "--cycles", "400", "--seed", "1", "--force", *base]) == 0
    assert "overwrote" in capsys.readouterr().out
    assert load_dataset(out).metadata["n_cycles"] == 400


def test_unreadable_existing_dataset_needs_force(tmp_path, capsys):
    out = tmp_path / "d"
    out.mkdir()
    (out / "metadata.json").write_text("{broken")
    base = ["data", "--cycles", "300", "--out", str(out), "--no-progress", "--no-plots"]
    assert main(base) == 2
    assert "cannot be read" in capsys.readouterr().err
    assert main([*base, "--force"]) == 0


def test_out_is_a_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["data", "--cycles", "300", "--out", str(f), "--no-progress"]) == 2
    assert "not a directory" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--cycles", "0"], "argument --cycles: must be >= 5, got 0"),
        (["--cycles", "-3"], "argument --cycles: must be >= 5, got -3"),
        (["--cycles", "ten"], "argument --cycles: must be an integer, got 'ten'"),
        (["--seed", "-1"], "argument --seed: must be >= 0, got -1"),
        (["--bogus"], "unrecognized arguments: --bogus"),
    ],
)
def test_bad_arguments_exit_2(argv, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        main(["data", *argv, "--out", str(tmp_path / "o")])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_real_process_exit_code(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "gemsmpc.cli", "data", "--cycles", "0", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert "--cycles" in proc.stderr
