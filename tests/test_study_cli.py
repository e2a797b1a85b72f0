"""`gemsmpc study`, `gemsmpc report`, `gemsmpc paper`: argument errors, outputs, the report."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from gemsmpc.cli import main
from gemsmpc.platform import describe

# an end-to-end job of the command line: run once, not in the test command's second pass
# with other kernel sets (`-m "not pipeline"`: its exact assertions are same-path ones,
# resume and file round trips; the numerics it drives are tested across kernels elsewhere)
pytestmark = pytest.mark.pipeline


def _cli(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "gemsmpc.cli", *argv], capture_output=True, text=True, timeout=300
    )


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--runs", "0"], "--runs: must be >= 1, got 0"),
        (["--cycles", "x"], "--cycles: must be an integer, got 'x'"),
        (["--seed", "-1"], "--seed: must be >= 0, got -1"),
        (["--controllers", "nmpc,foo"], "unknown controller 'foo'"),
        (["--controllers", "gem,gem"], "duplicate controller"),
        (["--segment", "0"], "--segment: must be >= 1, got 0"),
        (["--workers", "0"], "--workers: must be >= 1, got 0"),
        (["--start", "cold"], "--start: invalid choice"),
    ],
)
def test_study_argument_errors(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["study", "--out", str(tmp_path / "s"), *argv])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


def test_study_needs_out_and_models(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["study"])
    assert "--out" in capsys.readouterr().err
    assert main(["study", "--out", str(tmp_path / "s"), "--controllers", "gem"]) == 2
    assert "--models is required" in capsys.readouterr().err
    missing = tmp_path / "nope"
    rc = main(
        ["study", "--out", str(tmp_path / "s"), "--controllers", "gem", "--models", str(missing)]
    )
    assert rc == 2
    assert "does not exist" in capsys.readouterr().err


def test_study_then_report_end_to_end(tmp_path: Path) -> None:
    study, rep = tmp_path / "study", tmp_path / "report"
    args = [
        "study",
        "--controllers",
        "oracle,openloop",
        "--runs",
        "3",
        "--cycles",
        "16",
        "--segment",
        "4",
        "--out",
        str(study),
        "--workers",
        "1",
        "--bootstrap",
        "200",
        "--no-progress",
    ]
    out = _cli(*args)
    assert out.returncode == 0, out.stderr
    assert "3 runs computed" not in out.stdout and "6 runs computed, 0 already" in out.stdout
    summary = json.loads((study / "summary.json").read_text())
    assert list(summary["controllers"]) == ["oracle", "openloop"]  # the order asked for
    manifest = json.loads((study / "manifest.json").read_text())
    assert manifest["settings"]["runs"] == 3 and manifest["x0"][1] == pytest.approx(2.8, abs=1e-4)
    # the machine beside the digest, not in the settings the digest covers
    assert manifest["platform"]["cpu"] and manifest["platform"]["isa"]
    assert "platform" not in manifest["settings"]

    again = _cli(*args)  # resume: nothing to do, same numbers
    assert again.returncode == 0 and "0 runs computed, 6 already finished" in again.stdout
    s2 = json.loads((study / "summary.json").read_text())
    for c in ("oracle", "openloop"):
        assert s2["controllers"][c]["ci95"] == summary["controllers"][c]["ci95"]

    bad = _cli(*[a if a != "3" else "4" for a in args])  # other settings, same directory
    assert bad.returncode == 2 and "different settings" in bad.stderr and "runs: 3" in bad.stderr

    # the report, with a models directory holding a figure to include
    models = tmp_path / "models"
    (models / "figures").mkdir(parents=True)
    png = rep.parent / "x.png"
    from matplotlib.figure import Figure

    Figure(figsize=(1, 1)).savefig(png)
    (models / "figures" / "uncertainty_scatter.png").write_bytes(png.read_bytes())
    r = _cli(
        "report",
        "--study",
        str(study),
        "--out",
        str(rep),
        "--models",
        str(models),
        "--bootstrap",
        "200",
    )
    assert r.returncode == 0, r.stderr
    md = (rep / "report.md").read_text()
    html = (rep / "report.html").read_text()
    for name in ("ca50_trajectories.png", "mean_trajectories.png", "solve_times.png",
                 "tradeoff.png"):
        assert (rep / name).stat().st_size > 5000
        assert f"]({name})" in md
    assert (rep / "models" / "figures" / "uncertainty_scatter.png").exists()
    assert "models/figures/uncertainty_scatter.png" in md
    assert "measured on the paper's engine" in md and "1.25 s" in md
    assert html.count("data:image/png;base64,") == 5 and 'src="ca50' not in html
    assert "ORACLE (knows f)" in md and "Paired differences" in md
    assert f"Computed on: {describe(manifest['platform'])}" in md


def test_report_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["report", "--study", str(tmp_path), "--out", str(tmp_path / "r")]) == 2
    assert "not a study directory" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["report", "--study", str(tmp_path)])
    assert "--out" in capsys.readouterr().err


def test_paper_refuses_another_job_in_the_same_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "paper.json").write_text(json.dumps({"quick": False, "settings": {}}))
    assert main(["paper", "--out", str(tmp_path), "--quick", "--no-progress"]) == 2
    assert "other settings" in capsys.readouterr().err
