"""`gemsmpc paper --system cstr --quick`: the main job end to end on the second shipped
system (do-mpc's CSTR, docs/cstr.md): data, models with the default uncertainty model and the
truth / wae-paper variants, the fidelity evaluation on the system's own states and grid, the
study of the paper's controllers, the plant variant (alpha, beta held per run) on the same
models, the reference-change protocol, the reports labelled with the CSTR's names and units,
the ablation with room and share realised."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import gemsmpc
import pytest
from gemsmpc.commands.paper import QUICK, for_system, studies
from gemsmpc.system import load_system

pytestmark = pytest.mark.pipeline


def test_quick_cstr_job_runs_every_stage(tmp_path: Path) -> None:
    out = tmp_path / "results-cstr"
    env = dict(os.environ, PYTHONPATH=str(Path(gemsmpc.__file__).resolve().parent.parent))
    run = subprocess.run(
        [sys.executable, "-m", "gemsmpc.cli", "paper", "--system", "cstr", "--quick",
         "--no-progress", "--out", str(out)],
        capture_output=True, text=True, timeout=1500, env=env,
    )
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    system = load_system("cstr")
    job = for_system(QUICK, system, system.make_plant())
    assert (out / "data" / "campaign.parquet").exists()
    assert set(job.variants) >= {"truth", "wae-paper"}
    for v in job.variants:
        assert (out / "models" / "variants" / v / "models.json").exists()
    # the truth ceiling trained on the law's fixed pool (capped by --truth-states)
    truth = json.loads((out / "models" / "variants" / "truth" / "models.json").read_text())
    assert "pool" in json.dumps(truth)
    ev = json.loads((out / "models" / "evaluation.json").read_text())
    # the CSTR's own conditional states (4 residual states) and grid, no engine targets
    assert ev["true_law"] and "fidelity" not in ev and ev["grid_fidelity"]["n_nodes"] > 0
    assert all(len(e["state"]) == 4 for e in ev["conditional"])
    plans = studies(job)
    assert [p.folder for p in plans] == ["study", "variants/cstr-constant/study",
                                         "protocols/steps/study", "ablation/study"]
    for plan in plans:
        summary = json.loads((out / plan.folder / "summary.json").read_text())
        assert summary["study"]["complete"], plan.folder
        assert list(summary["controllers"]) == list(plan.controllers), plan.folder
        for c, e in summary["controllers"].items():
            assert e["runs"] == plan.runs, (plan.folder, c)
        report = (out / plan.folder).parent / "report" / "report.md"
        if plan.folder == "study":
            report = out / "report" / "report.md"
        text = report.read_text()
        assert "C_b" in text and "T_R" in text and "mol/l" in text, plan.folder
        assert "CA50" not in text and "IMEP" not in text, plan.folder
    variant = json.loads((out / "variants/cstr-constant/study/summary.json").read_text())
    assert variant["study"]["settings"]["system"] == "cstr-constant"
    steps = json.loads((out / "protocols/steps/study/summary.json").read_text())
    assert steps["study"]["settings"]["schedule"] == [[0, 0.6], [4, 0.8], [8, 0.5]]
    abl = json.loads((out / "ablation" / "study" / "summary.json").read_text())
    assert abl["room"] and abl["gain_realised"]
    assert "mean_excess_tr_140" in abl["room"] and "cb_variance" in abl["room"]
    assert "room and share realised" in (out / "ablation" / "report" / "report.md").read_text()
