"""The system's [campaign] table (the excitation campaign's design): defaults, the engine's
values, the round trip through files, and every bad value named."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest
from gemsmpc.cli import main
from gemsmpc.system import CampaignSpec, System, SystemFileError, TriggerSpec, load_system

TANK_FILE = Path(__file__).resolve().parent / "plants" / "tank.toml"
TANK = load_system(TANK_FILE)


def test_the_engine_design():
    cp = load_system(None).campaign
    assert cp == CampaignSpec(
        hold_min=5, hold_max=30, safety_cycles=5,
        triggers=(TriggerSpec(state="dpmax", above=8.0),),
        operating_states=("ca50", "imep"), operating_tolerance=(0.5, 0.1),
        operating_points=((7.0, 3.0), (2.0, 2.2)),
    )


def test_a_file_without_the_table_has_the_default_design_and_no_key():
    assert TANK.campaign == CampaignSpec()
    assert "campaign" not in TANK.to_dict()


@pytest.mark.parametrize("system", ["virtual-engine", "tank-with-design"])
def test_round_trip_through_a_file(system, tmp_path):
    if system == "virtual-engine":
        s = load_system(None)
    else:
        d = TANK.to_dict()
        d["campaign"] = {"safety_cycles": 2,
                         "triggers": [{"state": "T", "below": 300.0, "above": 355.0}],
                         "operating_states": ["T"], "operating_tolerance": [1.5],
                         "operating_points": [[340.0], [345.0]]}
        s = System.from_dict(d, source=TANK_FILE)
        assert s.campaign.hold_min == 5 and s.campaign.triggers[0].below == 300.0
    path = s.to_file(tmp_path / "s.toml")
    back = System.from_file(path)
    assert back == s and back.campaign == s.campaign and back.digest() == s.digest()
    assert tomllib.loads(path.read_text())["campaign"] == s.to_dict()["campaign"]


def _with_campaign(table) -> dict:
    d = TANK.to_dict()
    d["campaign"] = table
    return d


@pytest.mark.parametrize(
    ("table", "match"),
    [
        ({"holds": 3}, r"campaign.holds: unknown key"),
        ({"hold_min": 0}, r"campaign.hold_min: must be >= 1, got 0"),
        ({"hold_min": 2.5}, r"campaign.hold_min: expected an integer"),
        ({"hold_min": 10, "hold_max": 9}, r"campaign.hold_max: 9 is below hold_min 10"),
        ({"safety_cycles": 0}, r"campaign.safety_cycles: must be >= 1"),
        ({"triggers": {"state": "h"}}, r"campaign.triggers: expected a list"),
        ({"triggers": [{"state": "x", "above": 1.0}]},
         r"campaign.triggers\[0\].state: 'x' is not a state \(states: h, T\)"),
        ({"triggers": [{"state": "h"}]}, r"campaign.triggers\[0\]: give below or above"),
        ({"triggers": [{"state": "h", "above": 1.0, "limit": 2}]},
         r"campaign.triggers\[0\].limit: unknown key"),
        ({"triggers": [{"state": "h", "above": 1.0}, {"state": "h", "below": 0.1}]},
         r"campaign.triggers\[1\].state: a second trigger on 'h'"),
        ({"triggers": [{"state": "h", "below": 2.0, "above": 1.0}]},
         r"campaign.triggers\[0\].above: 1.0 is not above below 2.0"),
        ({"triggers": [{"state": "h", "above": float("inf")}]},
         r"campaign.triggers\[0\].above: must be finite"),
        ({"operating_states": ["h"], "operating_tolerance": [0.1, 0.2],
          "operating_points": [[1.0]]},
         r"campaign.operating_tolerance: expected 1 numbers"),
        ({"operating_states": ["h"], "operating_tolerance": [0.0],
          "operating_points": [[1.0]]},
         r"campaign.operating_tolerance\[0\]: must be positive"),
        ({"operating_states": ["h"], "operating_tolerance": [0.1]},
         r"campaign.operating_points: give operating_points together"),
        ({"operating_points": [[1.0]]}, r"campaign.operating_points: give operating_points"),
        ({"operating_states": ["h", "h"], "operating_tolerance": [0.1, 0.1],
          "operating_points": [[1.0, 1.0]]}, r"campaign.operating_states: a state is listed"),
        ({"operating_states": ["q"], "operating_tolerance": [0.1], "operating_points": [[1.0]]},
         r"campaign.operating_states\[0\]: 'q' is not a state"),
        ({"operating_states": ["h"], "operating_tolerance": [0.1],
          "operating_points": [[1.0, 2.0]]},
         r"campaign.operating_points\[0\]: expected 1 values \(h\)"),
        ({"operating_states": ["h"], "operating_tolerance": [0.1],
          "operating_points": [["a"]]},
         r"campaign.operating_points\[0\]\[0\]: expected a number"),
    ],
)
def test_bad_campaign_tables_are_named(table, match):
    with pytest.raises(SystemFileError, match=match) as exc:
        System.from_dict(_with_campaign(table), source=TANK_FILE)
    assert "\n" not in str(exc.value) and str(TANK_FILE) in str(exc.value)


def test_a_bad_campaign_table_in_a_file_through_the_cli(tmp_path, capsys):
    text = TANK_FILE.read_text() + "\n[campaign]\nhold_min = 0\n"
    f = tmp_path / "tank.toml"
    f.write_text(text)
    (tmp_path / "tank.py").write_text((TANK_FILE.parent / "tank.py").read_text())
    assert main(["data", "--system", str(f), "--cycles", "100", "--out",
                 str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith("campaign.hold_min: must be >= 1, got 0") and "\n" not in err
    assert not (tmp_path / "o").exists()


def test_python_api_validates_the_spec_objects():
    with pytest.raises(SystemFileError, match="campaign: expected a CampaignSpec"):
        System(**{**_fields(TANK), "campaign": {"hold_min": 3}})
    with pytest.raises(SystemFileError, match=r"campaign.triggers\[0\]: expected a TriggerSpec"):
        System(**{**_fields(TANK), "campaign": CampaignSpec(triggers=({"state": "h"},))})


def _fields(s: System) -> dict:
    import dataclasses

    return {f.name: getattr(s, f.name) for f in dataclasses.fields(s)}
