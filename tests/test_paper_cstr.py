"""`gemsmpc paper --system cstr --quick`: the main job end to end on the second shipped
system (do-mpc's CSTR, docs/cstr.md): data, models with the default uncertainty model and the
truth / wae-paper variants, the fidelity evaluation on the system's own states and grid, the
study of the paper's controllers, the report labelled with the CSTR's names and units, the
ablation with room and share realised."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from gemsmpc.commands.paper import QUICK, for_system
from gemsmpc.system import load_system

pytestmark = pytest.mark.pipeline


def test_quick_cstr_job_runs_every_stage(tmp_path: Path) -> None:
    out = tmp_path / "results-cstr"
    run = subprocess.run(
        [sys.executable, "-m", "gemsmpc.cli", "paper", "--system", "cstr", "--quick",
         "--no-progress", "--out", str(out)],
        capture_output=True, text=True, timeout=900,
    )
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    system = load_system("cstr")
    job = for_system(QUICK, system, system.make_plant())
    assert (out / "data" / "campaign.parquet").exists()
    for v in job.variants:
        assert (out / "models" / "variants" / v / "models.json").exists()
    assert set(job.variants) >= {"truth", "wae-paper"}
    ev = json.loads((out / "models" / "evaluation.json").read_text())
    # the CSTR's own conditional states (4 residual states) and grid, no engine targets
    assert ev["true_law"] and "fidelity" not in ev and ev["grid_fidelity"]["n_nodes"] > 0
    assert all(len(e["state"]) == 4 for e in ev["conditional"])
    assert list(ev["config"]["points"][3]) == list(system.reference.start)
    summary = json.loads((out / "study" / "summary.json").read_text())
    assert summary["study"]["complete"]
    assert list(summary["controllers"]) == list(job.controllers)
    assert {"nmpc", "gaussian", "pc", "gem"} <= set(summary["controllers"])
    report = (out / "report" / "report.md").read_text()
    assert "C_b" in report and "T_R" in report and "mol/l" in report
    assert "CA50" not in report and "IMEP" not in report
    abl = json.loads((out / "ablation" / "study" / "summary.json").read_text())
    assert list(abl["controllers"]) == list(job.ablation_controllers)
    assert abl["room"] and abl["gain_realised"]
    assert "room and share realised" in (out / "ablation" / "report" / "report.md").read_text()
