"""The system file's `[paper]` table (docs/systems.md, "The main job"): the full job's sizes
and rows, plant variants served by the same models (`System.model_key`, `Models.for_system`),
further protocols; and the CSTR's own table."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from gemsmpc.commands.paper import FULL, QUICK, QUICK_SEGMENT, for_system, studies
from gemsmpc.system import System, load_system

TANK = Path(__file__).parent / "plants" / "tank.toml"

PAPER = '''
[paper]
data_cycles = 3000
runs = 6
cycles = 44
ablation_runs = 3
controllers = ["nmpc", "pc"]
variants = ["held.toml"]

[[paper.protocol]]
name = "steps"
cycles = 30
runs = 4
schedule = [[0, 340.0], [10, 345.0]]
'''


def _files(tmp_path: Path, variant_edit: Any = None) -> Path:
    """A copy of the tank with a [paper] table, and its variant held.toml (another name, the
    same plant; `variant_edit` changes its text)."""
    text = TANK.read_text().replace('"tank.py:Tank"', f'"{TANK.parent / "tank.py"}:Tank"')
    (tmp_path / "tank.toml").write_text(text + PAPER)
    held = text.replace('name = "tank"', 'name = "tank-held"').replace(
        "q = [1.0, 5.0]", "q = [1.0, 9.0]")
    if variant_edit is not None:
        held = variant_edit(held)
    (tmp_path / "held.toml").write_text(held)
    return tmp_path / "tank.toml"


def test_full_job_takes_the_tables_sizes_rows_variants_and_protocols(tmp_path: Path) -> None:
    system = load_system(_files(tmp_path))
    job = for_system(FULL, system, system.make_plant())
    assert (job.data_cycles, job.runs, job.cycles, job.ablation_runs) == (3000, 6, 44, 3)
    assert job.controllers == ("nmpc", "pc")
    assert job.plant_variants == (("tank-held", str(tmp_path / "held.toml")),)
    assert job.protocols == (("steps", 4, 30, None, ((0, (340.0,)), (10, (345.0,)))),)
    plans = studies(job)
    assert [p.folder for p in plans] == ["study", "variants/tank-held/study",
                                         "protocols/steps/study", "ablation/study"]
    main, variant, protocol, abl = plans
    assert variant.system == str(tmp_path / "held.toml") and variant.runs == 6
    assert protocol.schedule == ((0, (340.0,)), (10, (345.0,))) and protocol.runs == 4
    assert protocol.cycles == 30 and main.plan_check_draws > 0 and abl.plan_check_draws == 0
    assert abl.runs == 3 and abl.controllers == job.ablation_controllers
    # the job file holds the new keys; the engine's stays as before
    d = job.to_json()
    assert d["plant_variants"] == [["tank-held", str(tmp_path / "held.toml")]]
    assert d["protocols"][0][:3] == ["steps", 4, 30]
    assert "plant_variants" not in FULL.to_json() and "protocols" not in FULL.to_json()


def test_quick_job_keeps_variants_and_protocols_small(tmp_path: Path) -> None:
    system = load_system(_files(tmp_path))
    job = for_system(QUICK, system, system.make_plant())
    assert job.runs == QUICK.runs and job.data_cycles == QUICK.data_cycles
    assert job.controllers == tuple(c for c in QUICK.controllers if c != "oracle")
    (name, runs, cycles, segment, rows), = job.protocols
    assert (runs, segment, cycles) == (QUICK.runs, QUICK_SEGMENT, QUICK_SEGMENT * 3)
    assert len(studies(job)) == 4


def test_variant_with_other_model_inputs_is_refused(tmp_path: Path) -> None:
    f = _files(tmp_path, lambda t: t.replace("high = 0.8", "high = 0.9"))
    system = load_system(f)
    with pytest.raises(ValueError, match=r"\[paper\] variants: 'held.toml' .*differs in what "
                                         r"the models depend on"):
        for_system(FULL, system, system.make_plant())


def test_unknown_or_unsupported_rows_are_refused(tmp_path: Path) -> None:
    f = _files(tmp_path)
    f.write_text(f.read_text().replace('["nmpc", "pc"]', '["nmpc", "pcc"]'))
    system = load_system(f)
    with pytest.raises(ValueError, match="pcc not in the controller table"):
        for_system(FULL, system, system.make_plant())
    f.write_text(f.read_text().replace('["nmpc", "pcc"]', '["nmpc", "dompc-ms-ode"]'))
    system = load_system(f)
    with pytest.raises(ValueError, match="dompc-ms-ode"):
        for_system(FULL, system, system.make_plant())


def test_model_key_ignores_what_models_do_not_depend_on(tmp_path: Path) -> None:
    f = _files(tmp_path)
    a, b = load_system(f), load_system(tmp_path / "held.toml")
    assert a != b and a.model_key() == b.model_key()
    d = a.to_dict()
    d["state"][0]["high"] = 2.5
    assert System.from_dict(d).model_key() != a.model_key()
    d = a.to_dict()
    d["latent_dim"] = 2
    assert System.from_dict(d).model_key() != a.model_key()


def test_cstr_paper_table() -> None:
    cstr, held = load_system("cstr"), load_system("cstr-constant")
    job = for_system(FULL, cstr, cstr.make_plant())
    assert job.runs == 50 and job.cycles == 50  # do-mpc's 50 steps, 50 paired runs
    assert {"dompc-ms-ode", "dompc-nominal-ode", "multistage"} <= set(job.controllers)
    assert {"nmpc", "gaussian", "pc", "gem"} <= set(job.controllers)
    assert job.plant_variants[0][0] == "cstr-constant" and held.model_key() == cstr.model_key()
    (name, _runs, cycles, _seg, rows), = job.protocols
    assert name == "steps" and cycles == 75 and [r[0] for r in rows] == [0, 25, 50]


def test_models_serve_a_system_with_the_same_model_key(tmp_path: Path) -> None:
    """`Models.for_system`: the same arrays under the other system (its weights); refused
    for a system whose model key differs."""
    import dataclasses

    from gemsmpc.models.bundle import Models

    f = _files(tmp_path)
    a, b = load_system(f), load_system(tmp_path / "held.toml")

    class _U:
        latent_dim, kind = 1, "energy"

    class _N:
        n_x, n_u, residual = 2, 1, (0,)

    m = Models(_N(), None, _U(), None, system=a)  # type: ignore[arg-type]
    served = m.for_system(b)
    assert served.system == b and served.normalisation is m.normalisation
    assert served.uncertainty is m.uncertainty and m.for_system(a) is m
    other = dataclasses.replace(b, latent_dim=2)
    with pytest.raises(ValueError, match="the models are of system 'tank', not of 'tank-held'"):
        m.for_system(other)
