"""The study of a system of other dimensions (tests/plants/tank.toml: 2 states, 1 input, one
tracked state, a failure rule and a declared metric): settings, start state, run columns,
metrics, summary and report labelled from the system, the deprecated engine options; and
the virtual engine's run columns, unchanged."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
from gemsmpc.cli import main
from gemsmpc.controllers import table
from gemsmpc.controllers.baselines import BaselineSolution
from gemsmpc.experiments.ablation import ablation_metrics, check_plant_rows, needs_plant_mean
from gemsmpc.experiments.closed_loop import COLUMNS, run_columns
from gemsmpc.experiments.metrics import failure_count_key, run_metric_functions
from gemsmpc.experiments.protocol import StudySettings, run_noise
from gemsmpc.experiments.start import is_shipped_engine, start_state, trim_steady_state
from gemsmpc.experiments.storage import manifest_settings, read_manifest
from gemsmpc.system import System, load_system

TANK = Path(__file__).resolve().parent / "plants" / "tank.toml"

#: The virtual engine's run-file columns as they were before systems existed.
ENGINE_COLUMNS = [
    "controller", "run", "cycle", "ca50_meas", "imep_meas", "dpmax_meas", "ref_ca50",
    "ref_imep", "nvo", "tf", "tw", "ca50", "imep", "dpmax", "misfire", "w1", "w2",
    "solve_time_s", "solver_time_s", "iterations", "status", "success", "fallback",
    "slack_max", "slack_active", "plan_objective", "plan_objective_mc", "plan_u_out",
    "plan_u_out_mc", "plan_min_weight",
]


@pytest.fixture(scope="module")
def tank() -> System:
    return load_system(str(TANK))


@pytest.fixture(scope="module")
def tank_module(tank: System) -> Any:
    """The tank plant's module (imported from its file by the system)."""
    import sys

    return sys.modules[type(tank.make_plant()).__module__]


# -- settings ---------------------------------------------------------------------------------


def test_tank_settings_take_the_system_its_schedule_and_start(tank: System) -> None:
    st = StudySettings(controllers=("oracle",), runs=2, cycles=30, system=tank)
    assert st.system is tank and st.plant == "tank" and st.system_digest == tank.digest()
    assert st.schedule == ((0, (340.0,)), (20, (345.0,))) and st.start == "safe"
    assert st.segment is None
    ref = st.reference()
    assert ref.shape == (30, 1)
    np.testing.assert_array_equal(ref[:, 0], [340.0] * 20 + [345.0] * 10)
    assert st.segments() == [(0, 19), (20, 29)]
    d = st.to_json()
    assert (d["system"], d["system_digest"], d["schedule"]) == (
        "tank", tank.digest(), [[0, 340.0], [20, 345.0]])
    assert StudySettings.from_json(d, system=tank) == st
    assert StudySettings.from_json(d, system=tank).digest() == st.digest()
    with pytest.raises(ValueError, match="'tank': not a shipped system; pass its System"):
        StudySettings.from_json(d)
    with pytest.raises(ValueError, match="made for system 'tank' with digest"):
        StudySettings.from_json({**d, "system_digest": "0" * 64}, system=tank)
    with pytest.raises(ValueError, match="settings of system 'tank', not of 'virtual-engine'"):
        StudySettings.from_json(d, system=load_system(None))
    # explicit schedule and start
    st2 = StudySettings(controllers=("oracle",), cycles=5, system=tank,
                        schedule=[[0, 330.0], [3, 335.0]], start=(1.0, 330.0))
    assert st2.start == (1.0, 330.0) and st2.to_json()["start"] == [1.0, 330.0]
    np.testing.assert_array_equal(st2.reference()[:, 0], [330, 330, 330, 335, 335])


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"schedule": [[0, 340.0, 2.0]]}, "reference row 0: 2 values for the 1 tracked state"),
        ({"schedule": [[1, 340.0]]}, "must start at cycle 0, got 1"),
        ({"schedule": [[0, 340.0], [0, 341.0]]}, "first cycles must increase strictly"),
        ({"schedule": [[0, 400.0]]}, "reference 400 of 'T' is outside its box [280, 360] K"),
        ({"schedule": [[0.5, 340.0]]}, "the first cycle must be an integer"),
        ({"start": "cold"}, "start: must be one of ('trim', 'safe') or 2 state values"),
        ({"start": (1.0,)}, "start: 1 values for the 2 states (h, T) of system 'tank'"),
        ({"start": (9.0, 300.0)}, "start: 9 of 'h' is outside its box"),
        ({"segment": 0}, "segment: must be a positive integer, got 0"),
        ({"segment": True}, "segment: must be a positive integer, got True"),
        ({"plant": "virtual-engine"}, "plant: 'virtual-engine' is not the name of the system"),
    ],
)
def test_bad_tank_settings_are_one_line_errors(tank: System, kw: dict, message: str) -> None:
    with pytest.raises(ValueError) as exc:
        StudySettings(controllers=("oracle",), system=tank, **kw)
    assert message in str(exc.value) and "\n" not in str(exc.value)


def test_segment_re_spaces_the_rows_of_any_schedule(tank: System) -> None:
    engine = load_system(None)
    assert is_shipped_engine(engine) and not is_shipped_engine(tank)
    short = StudySettings(controllers=("oracle",), segment=4)  # the system's schedule
    assert short.schedule == tuple((4 * i, v) for i, (_, v) in enumerate(
        engine.reference.schedule))
    same = StudySettings(controllers=("oracle",), schedule=[[c, *v] for c, v in short.schedule])
    assert same.schedule == short.schedule and same.digest() == short.digest()
    given = StudySettings(controllers=("oracle",), segment=3,
                          schedule=[[0, 7.0, 2.8], [50, 8.0, 3.0]])
    assert given.schedule == ((0, (7.0, 2.8)), (3, (8.0, 3.0)))
    t = StudySettings(controllers=("oracle",), system=tank, segment=5)
    assert t.schedule == ((0, (340.0,)), (5, (345.0,))) and t.segments()[0] == (0, 4)


def test_an_old_ablation_row_name_is_replaced_by_its_new_name_with_a_warning() -> None:
    with pytest.warns(FutureWarning, match="'gem-energy' is deprecated, use 'gem-energy-kernel'"):
        st = StudySettings(controllers=("nmpc", "gem-energy"),
                           controller_config={"gem-energy": {"horizon": 5}})
    assert st.controllers == ("nmpc", "gem-energy-kernel")
    assert st.controller_config == {"gem-energy-kernel": {"horizon": 5}}


# -- noise, start, columns, metrics ----------------------------------------------------------


def test_run_noise_has_the_systems_noise_dimension(tank: System) -> None:
    w = run_noise(3, 1, 25, tank.noise_dim)
    assert w.shape == (25, 1)
    np.testing.assert_array_equal(w[:10], run_noise(3, 1, 10, 1))
    np.testing.assert_array_equal(run_noise(3, 1, 25), run_noise(3, 1, 25, 2))  # the engine's


def test_start_states_of_the_tank(tank: System, tank_module: Any) -> None:
    plant = tank.make_plant()
    x_safe, u_safe = start_state(tank, plant, "safe", np.array([340.0]))
    np.testing.assert_array_equal(u_safe, tank.safe_input)
    np.testing.assert_allclose(plant.mean(x_safe, u_safe), x_safe, rtol=0, atol=1e-12)
    # the tank's steady temperatures span 341.7-347.7 K over its inflow box
    x0, u0 = start_state(tank, plant, "trim", np.array([345.0]))
    assert tank.u_low[0] <= u0[0] <= tank.u_high[0]
    assert x0[1] == pytest.approx(345.0, abs=1e-6)
    np.testing.assert_allclose(plant.mean(x0, u0), x0, atol=1e-8)
    # by hand: T* = (a T_in + K T_amb) / (a + K) with a = F / h*, h* = (F / C)^2
    m = tank_module
    f = u0[0]
    a = f / (f / m.C) ** 2
    assert (a * m.T_IN + m.K * m.T_AMB) / (a + m.K) == pytest.approx(345.0, abs=1e-6)
    assert f == pytest.approx(m.C**2 / (3.0 / 5.0 - m.K), rel=1e-6)  # a = 0.6 - K
    x_given, u_given = start_state(tank, plant, (1.5, 330.0), np.array([340.0]))
    assert x_given.tolist() == [1.5, 330.0] and u_given.tolist() == tank.safe_input.tolist()
    for t in (340.0, 359.0):  # below the coldest, above the hottest steady state
        with pytest.raises(ValueError, match=f"holds T = {t:g} in steady state"):
            trim_steady_state(tank, plant, np.array([t]))
    with pytest.raises(ValueError, match="holds T = 340 in steady state"):
        start_state(tank, plant, "trim", np.array([340.0]))
    with pytest.raises(ValueError, match=r"expected shape \(1,\) = \(n_tracked,\)"):
        trim_steady_state(tank, plant, np.array([340.0, 1.0]))


def test_start_needs_the_plant_methods_with_one_line(tank: System, tank_module: Any) -> None:
    Bare = tank_module.Bare  # noqa: N806

    with pytest.raises(ValueError, match="needs the plant's steady_state"):
        start_state(tank, Bare(), "safe", np.array([340.0]))
    with pytest.raises(ValueError, match="the trim start needs the plant's mean"):
        start_state(tank, Bare(), "trim", np.array([340.0]))
    x0, _ = start_state(tank, Bare(), (1.0, 320.0), np.array([340.0]))  # given: no method
    assert x0.tolist() == [1.0, 320.0]


def test_run_columns_come_from_the_system(tank: System) -> None:
    assert list(COLUMNS) == ENGINE_COLUMNS  # the engine's, exactly as before
    assert list(run_columns(None)) == ENGINE_COLUMNS
    cols = run_columns(tank)
    assert list(cols)[:10] == ["controller", "run", "cycle", "h_meas", "T_meas", "ref_T", "F",
                               "h", "T", "overflow"]
    assert list(cols)[10] == "w1" and list(cols)[11:] == ENGINE_COLUMNS[17:]
    assert cols["overflow"] == "bool" and cols["T"] == "float64"
    d = tank.to_dict()
    d["state"][1]["name"] = "status"
    d["reference"]["tracked"] = ["status"]
    d["metric"][0]["state"] = "status"
    bad = System.from_dict(d, source=TANK)
    with pytest.raises(ValueError, match="the run-file column 'status' occurs twice"):
        run_columns(bad)
    d = tank.to_dict()
    del d["failure"]
    assert "failed" in run_columns(System.from_dict(d, source=TANK))


def test_metrics_of_the_tank(tank: System) -> None:
    assert list(run_metric_functions(tank)) == [
        "T_variance", "T_variance_across_runs", "share_T_ge_350", "rmse_T", "violation_h",
        "violation_T"]
    assert failure_count_key(tank) == "overflows"
    assert ablation_metrics(tank) == ("T_variance", "share_T_ge_350")
    assert ablation_metrics(None) == ("ca50_variance", "share_ca50_ge_13")
    d = tank.to_dict()
    d["failure"]["count_metric"] = "fallbacks"
    with pytest.raises(ValueError, match="count_metric 'fallbacks' collides"):
        failure_count_key(System.from_dict(d, source=TANK))


def test_rows_that_need_the_plant_mean_are_refused_for_a_plant_without_it(
    tank: System, tank_module: Any
) -> None:
    Bare, Tank = tank_module.Bare, tank_module.Tank  # noqa: N806

    assert needs_plant_mean("oracle") and needs_plant_mean("openloop")
    assert needs_plant_mean("gem-truth") and not needs_plant_mean("gem")
    check_plant_rows(tank, Tank(), ["oracle", "openloop", "gem-truth"])  # it has mean
    check_plant_rows(tank, Bare(), ["nmpc", "gem"])
    with pytest.raises(ValueError) as exc:
        check_plant_rows(tank, Bare(), ["nmpc", "oracle", "pc-truth"])
    msg = str(exc.value)
    assert "oracle, pc-truth" in msg and "needs the plant's mean(x, u)" in msg
    assert "'tank'" in msg and "\n" not in msg


# -- a whole study of the tank ------------------------------------------------------------------


class _TankP:
    """A proportional controller of the tank's temperature through the inflow (the test's
    own controller: the labelled baselines and the model controllers are not needed)."""

    def __init__(self, gain: float) -> None:
        self.gain = gain

    def reset(self) -> None:
        pass

    def solve(self, x: np.ndarray, reference: np.ndarray) -> BaselineSolution:
        assert x.shape == (2,) and reference.shape == (1,)
        u = np.array([0.5 + self.gain * (reference[0] - x[1])])
        return BaselineSolution(u0=u, status="ok", success=True, iterations=1, wall_time=0.0)


@pytest.fixture()
def tank_controllers(monkeypatch: pytest.MonkeyPatch) -> tuple[str, ...]:
    # more inflow cools the tank in steady state (the level rises more than the heat input):
    # a negative gain
    for name, gain in (("tank-p", -0.05), ("tank-hold", 0.0)):
        entry = table.ControllerEntry(
            name, f"P control (gain {gain:g})", "#333333",
            lambda _s, _p, _m, _o, gain=gain: _TankP(gain), needs_models=False,
            help="the test's proportional controller of the tank")
        monkeypatch.setitem(table.TABLE, name, entry)
    return ("tank-p", "tank-hold")


def _grid(df: Any, controller: str, column: str) -> np.ndarray:
    d = df[df.controller == controller].sort_values(["run", "cycle"])
    return d[column].to_numpy().reshape(d.run.nunique(), -1)


def test_tank_study_and_report_through_the_cli(
    tank_controllers: tuple[str, ...], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    study, rep = tmp_path / "study", tmp_path / "report"
    args = ["study", "--system", str(TANK), "--controllers", ",".join(tank_controllers),
            "--runs", "3", "--cycles", "30", "--workers", "1", "--no-progress",
            "--bootstrap", "200", "--out", str(study)]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "6 runs computed" in out and "var T" in out and "RMSE T" in out and ">=350" in out

    manifest = read_manifest(study)
    assert manifest["system"]["name"] == "tank" and manifest["system"]["definition"]["name"]
    settings = manifest_settings(manifest)
    assert settings.system == load_system(str(TANK)) and settings.start == "safe"
    assert manifest["noise"].endswith("standard_normal((cycles, 1))")
    t = pq.read_table(study / "runs" / "tank-p" / "run_0000.parquet")
    assert t.column_names == list(run_columns(settings.system))

    from gemsmpc.experiments import load_study

    df = load_study(study)
    np.testing.assert_array_equal(df[df.controller == "tank-p"].w1.to_numpy()[:30],
                                  run_noise(0, 0, 30, 1)[:, 0])
    summary = json.loads((study / "summary.json").read_text())
    assert summary["study"]["system"] == {"name": "tank", "version": "1",
                                          "digest": settings.system_digest}
    for c in tank_controllers:
        e = summary["controllers"][c]
        T, h = _grid(df, c, "T"), _grid(df, c, "h")
        ref = _grid(df, c, "ref_T")[0]
        assert e["T_variance"] == pytest.approx(np.var(T, ddof=1), rel=1e-12)
        assert e["rmse_T"] == pytest.approx(np.sqrt(np.mean((T.mean(axis=0) - ref) ** 2)),
                                            rel=1e-12)
        assert e["share_T_ge_350"] == pytest.approx(np.mean(T >= 350.0))
        assert e["violation_h"] == pytest.approx(np.mean((h < 0.05) | (h > 3.0)))
        assert e["overflows"] == int(np.sum(h > 2.9)) == int(_grid(df, c, "overflow").sum())
        assert "misfires" not in e and "ca50_variance" not in e
        assert "share_within_cycle" not in e["solve_time_s"]  # no real-time budget known
        assert [s["ref_T"] for s in e["per_segment"]] == [340.0, 345.0]
        assert e["per_segment"][1]["cycles"] == [20, 29]
        assert set(e["ci95"]) >= {"T_variance", "rmse_T", "share_T_ge_350"}
    # the feedback controller tracks the steps better than holding the safe input (340 K is
    # below the tank's coldest steady state: neither reaches it)
    p, hold = summary["controllers"]["tank-p"], summary["controllers"]["tank-hold"]
    assert p["rmse_T"] < hold["rmse_T"]
    assert summary["study"]["paired_reference"] == "tank-p"  # the first listed
    assert hold["paired_difference_vs_tank-p"]["rmse_T"]["mean"] == pytest.approx(
        hold["rmse_T"] - p["rmse_T"])

    assert main(args) == 0  # resume: nothing to compute
    assert "0 runs computed, 6 already finished" in capsys.readouterr().out

    assert main(["report", "--study", str(study), "--out", str(rep), "--bootstrap", "200"]) == 0
    md = (rep / "report.md").read_text()
    for name in ("T_trajectories.png", "mean_trajectories.png", "solve_times.png",
                 "tradeoff.png"):
        assert (rep / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f"]({name})" in md
    for text in ("System: `tank` (version 1)", "T reference 340, 345 K, from cycles 0, 20",
                 "T variance [K²]", "RMSE T [K]", "share T ≥ 350", "| overflows |",
                 "## Per T step", "| T ref [K] |", "constraint box [280, 360] K",
                 "steady state under the safe input"):
        assert text in md, text
    for engine_word in ("CA50", "IMEP", "misfire", "°CA", "paper's engine", "80 ms"):
        assert engine_word not in md, engine_word
    html = (rep / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 4 and "<title>GEM-SMPC study: tank" in html


def test_reference_forms_of_the_cli(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = str(tmp_path / "s")
    base = ["study", "--controllers", "oracle", "--runs", "1", "--cycles", "3", "--out", out]
    assert main([*base, "--reference", "0:7,2.8", "--step", "3=7,2.2"]) == 2
    assert "--reference and --step: give the reference in one form" in capsys.readouterr().err
    assert main([*base, "--system", str(TANK), "--reference", "0:340;2:400"]) == 2
    assert "reference 400 of 'T' is outside its box" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()
    with pytest.raises(SystemExit):
        main([*base, "--reference", "0;7"])
    assert "expected CYCLE:V1,V2" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([*base, "--step", "x=1"])
    assert "the first cycle must be an integer" in capsys.readouterr().err

    from gemsmpc.cli import build_parser
    from gemsmpc.commands.study import settings_from_args

    def settings(*argv: str) -> StudySettings:
        args = build_parser().parse_args([*base, *argv])
        args.system = load_system(args.system)
        return settings_from_args(args)

    a = settings("--reference", "0:7,2.8;4:7,3.2")
    b = settings("--step", "4=7,3.2", "--step", "0=7,2.8")  # any order
    c = settings("--reference", "0:7,2.8;50:7,3.2", "--segment", "4")  # rows re-spaced
    assert a.digest() == b.digest() == c.digest() and a.start == "trim"
    assert settings("--system", str(TANK), "--segment", "3").schedule == (
        (0, (340.0,)), (3, (345.0,)))
    t = settings("--system", str(TANK), "--step", "0=330", "--start", "1.0,330")
    assert t.schedule == ((0, (330.0,)),) and t.start == (1.0, 330.0)
