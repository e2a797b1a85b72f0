"""`gemsmpc paper --system FILE`: the main job's stages on another system (the tank of
tests/plants), forwarded --system, rows the plant cannot support dropped."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from gemsmpc.cli import main
from gemsmpc.commands import paper
from gemsmpc.commands.paper import FULL, QUICK, for_system
from gemsmpc.controllers.table import TABLE
from gemsmpc.experiments.ablation import CEILING_VARIANT, needs_plant_mean
from gemsmpc.system import load_system

TANK = Path(__file__).parent / "plants" / "tank.toml"


@pytest.fixture(scope="module")
def tank() -> Any:
    return load_system(str(TANK))


def test_job_for_a_system_keeps_what_the_plant_supports(tank: Any) -> None:
    import importlib.util

    spec = importlib.util.spec_from_file_location("tank_plant", TANK.parent / "tank.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)

    job = for_system(FULL, tank, mod.Tank())  # has mean, no residual law
    assert job.system == str(TANK.resolve()) and job.segment is None
    assert job.controllers == FULL.controllers  # the paper's four and the oracle
    assert "truth" not in job.variants and set(job.variants) == set(FULL.variants) - {"truth"}
    ceiling = [c for c in FULL.ablation_controllers
               if TABLE[c].variant == CEILING_VARIANT]
    assert ceiling and not set(ceiling) & set(job.ablation_controllers)
    assert set(job.ablation_controllers) == set(FULL.ablation_controllers) - set(ceiling)
    assert job.cycles == max(FULL.cycles, 20 + 30)
    assert job.to_json()["system"] == job.system and "system" not in FULL.to_json()
    assert job.system_argv() == ["--system", job.system] and FULL.system_argv() == []

    bare = for_system(QUICK, tank, mod.Bare())  # no mean: no oracle, no open loop
    assert "oracle" not in bare.controllers
    assert not any(needs_plant_mean(c) for c in (*bare.controllers, *bare.ablation_controllers))
    assert bare.cycles == max(QUICK.cycles, 20 + 10)


def test_paper_forwards_the_system_to_every_stage(
    tank: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen: list[tuple[str, list[str]]] = []

    def invoke(name: str, argv: list[str]) -> None:
        seen.append((name, argv))
        raise RuntimeError("stop after recording")

    monkeypatch.setattr(paper, "invoke", invoke)
    rc = main(["paper", "--quick", "--no-progress", "--system", str(TANK),
               "--out", str(tmp_path / "job")])
    assert rc == 1 and seen[0][0] == "data"
    argv = seen[0][1]
    assert argv[argv.index("--system") + 1] == str(TANK.resolve())
    # the job file records the system; the engine's job file is as before systems
    import json

    job = json.loads((tmp_path / "job" / "paper.json").read_text())
    assert job["settings"]["system"] == str(TANK.resolve())
    # another system's job into the same folder is refused
    assert main(["paper", "--quick", "--no-progress", "--out", str(tmp_path / "job")]) == 2
