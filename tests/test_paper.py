"""`gemsmpc paper --quick`: the main job end to end, stage skipping and resumption."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from gemsmpc.commands.paper import QUICK
from gemsmpc.experiments.protocol import StudySettings

# an end-to-end job of the command line: run once, not in the test command's second pass
# with other kernel sets (`-m "not pipeline"`: its exact assertions are same-path ones,
# resume and file round trips; the numerics it drives are tested across kernels elsewhere)
pytestmark = pytest.mark.pipeline


def _paper(out: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "gemsmpc.cli",
            "paper",
            "--out",
            str(out),
            "--quick",
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )


def _mtimes(folder: Path) -> dict[str, int]:
    return {
        str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()
    }


def test_quick_job_runs_every_stage_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "results"
    first = _paper(out)
    assert first.returncode == 0, first.stderr
    assert json.loads((out / "paper.json").read_text())["quick"] is True
    assert (out / "data" / "campaign.parquet").exists()
    # the closed-loop design: a first model's APRBS campaign and training, then NMPC on it
    assert QUICK.data_design == "closed-loop"
    meta = json.loads((out / "data" / "metadata.json").read_text())
    assert meta["design"]["name"] == "closed-loop" and meta["n_cycles"] == 3_000
    assert meta["budget_cycles_total"] == QUICK.data_cycles == 5_000
    first = json.loads((out / "first" / "data" / "metadata.json").read_text())
    assert first["n_cycles"] == QUICK.first_cycles and first["seed"] == QUICK.data_seed + 1
    assert meta["design"]["first_model"]["data_sha256"] == first["data_sha256"]
    assert (out / "first" / "models" / "models.json").exists()
    summary = json.loads((out / "study" / "summary.json").read_text())
    assert summary["study"]["complete"]
    assert list(summary["controllers"]) == list(QUICK.controllers)
    assert (out / "report" / "report.html").exists()
    # the ablation: every ablation row of the table, paired with NMPC, PC and GEM on the
    # models' variants (trained by the job), room and share realised, its own report
    assert set(QUICK.variants) >= {"truth", "wae-paper"}
    for v in QUICK.variants:
        assert (out / "models" / "variants" / v / "models.json").exists()
    abl = json.loads((out / "ablation" / "study" / "summary.json").read_text())
    assert list(abl["controllers"]) == list(QUICK.ablation_controllers)
    assert {"pc-paper", "gem-paper", "pc-truth", "gem-truth"} <= set(abl["controllers"])
    assert set(abl["room"]) >= {"ca50_variance", "share_ca50_ge_13"}
    assert "gem-paper" in abl["gain_realised"]
    assert "What each part buys" in (out / "ablation" / "report" / "report.md").read_text()
    # the plan check runs in the main study only
    settings = {s: json.loads((out / s / "manifest.json").read_text())["settings"]
                for s in ("study", "ablation/study")}
    assert settings["study"]["plan_check_draws"] == StudySettings(("nmpc",)).plan_check_draws > 0
    assert settings["ablation/study"]["plan_check_draws"] == 0
    assert "plan_check" in summary["controllers"]["gem"]
    # ... on the stratified third of the cycles: (cycle + run) mod 3 = 0
    assert settings["study"]["plan_check_every"] == QUICK.plan_check_every == 3
    import pyarrow.parquet as pq

    gem_runs = [pq.read_table(f).to_pydict() for f in sorted((out / "study" / "runs" /
                                                               "gem").glob("run_*.parquet"))]
    solved_third = sum(ok and not fb and (k + r) % 3 == 0 for t in gem_runs
                       for r, k, ok, fb in zip(t["run"], t["cycle"], t["success"],
                                               t["fallback"], strict=True))
    assert summary["controllers"]["gem"]["plan_check"]["cycles"] == solved_third > 0

    before = _mtimes(out)
    second = _paper(out)  # everything complete: every stage skipped, nothing rewritten
    assert second.returncode == 0, second.stderr
    for stage in ("first data", "first model", "data", "models"):
        assert f"[{stage}] complete, skipped" in second.stderr, stage
    after = _mtimes(out)
    for name, stamp in before.items():
        if not any(name.startswith(p) for p in
                   ("study/summary", "report/", "ablation/study/summary", "ablation/report/")):
            assert after[name] == stamp, name

    # a damaged stage output is detected and that stage runs again
    (out / "data" / "campaign.parquet").unlink()
    third = _paper(out)
    assert third.returncode == 0, third.stderr
    assert "[data] closed-loop campaign on the first model" in third.stderr
    assert "[first model] complete, skipped" in third.stderr
    assert (out / "data" / "campaign.parquet").exists()
