"""The System (gemsmpc.system): file format, validation, round trip, the shipped engine file,
the Plant protocol and its helpers, a user's plant, and --system on the command line."""

from __future__ import annotations

import argparse
import copy
import os
import pickle
import re
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from gemsmpc import Plant, System, SystemFileError, load_system
from gemsmpc.plant.interface import has_mean, mean_refusal, plant_failed, require_mean
from gemsmpc.system import SYSTEMS_DIR, shipped_systems, to_toml

ROOT = Path(__file__).resolve().parents[1]
PLANTS = Path(__file__).resolve().parent / "plants"
TANK = PLANTS / "tank.toml"
TANK_PY = PLANTS / "tank.py"


def _fields_equal(a: System, b: System) -> None:
    """Every field of two systems equal (arrays exactly), the source aside."""
    from dataclasses import fields

    for f in fields(System):
        if f.name == "source":
            continue
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype == np.float64 and np.array_equal(x, y), f.name
        elif f.name == "solver":
            assert dict(x) == dict(y), f.name
        else:
            assert x == y, f.name


def _rich() -> System:
    """A system with every optional part: full matrices, explicit start, solver options,
    per-state levels, a failure rule with both bounds, odd characters in strings."""
    d = tomllib.loads(TANK.read_text())
    d["plant"] = f"{TANK_PY}:Tank"
    d["weights"] = {"q": [[2.0, 0.5], [0.5, 1.0]], "r": [[0.3]], "q_t": [4.0, 0.0]}
    d["reference"]["start"] = [1.0, 330.0]
    d["solver"] = {"max_iter": 50, "tol": 1e-09, "mu_strategy": "adaptive", "warm": True,
                   "odd key": 1}
    d["failure"] = {"name": "bad", "state": "T", "below": 281.0, "above": 359.5}
    d["state"][0]["label"] = 'level "h" \\ tab\t ü \x7f'
    d["metric"].append({"name": "share_h_le_1", "kind": "share_le", "state": "h",
                        "threshold": 1.0})
    d["paper"] = {"data_cycles": 2000, "runs": 7, "cycles": 40, "ablation_runs": 3,
                  "controllers": ["nmpc", "pc"], "variants": ["other.toml"],
                  "protocol": [{"name": "steps", "cycles": 30, "runs": 4,
                                "schedule": [[0, 340.0], [10, 345.0]]},
                               {"name": "hold", "cycles": 5, "schedule": [[0, 341.0]]}]}
    return System.from_dict(d)


@pytest.mark.parametrize("make", [lambda: load_system(), lambda: load_system(TANK), _rich])
def test_round_trip_field_by_field(make: Any, tmp_path: Path) -> None:
    s = make()
    back = System.from_file(s.to_file(tmp_path / "s.toml"))
    _fields_equal(s, back)
    assert back == s and back.to_dict() == s.to_dict() and back.digest() == s.digest()
    assert System.from_dict(s.to_dict()) == s
    assert hash(back) == hash(s)
    assert back.source == tmp_path / "s.toml"
    assert pickle.loads(pickle.dumps(s)) == s
    # read-only arrays
    for a in (s.q, s.r, s.q_t, s.x_low, s.x_high, s.u_low, s.u_high, s.safe_input):
        with pytest.raises(ValueError):
            a[0] = 0.0


def test_rich_system_values() -> None:
    s = _rich()
    np.testing.assert_array_equal(s.q, [[2.0, 0.5], [0.5, 1.0]])
    np.testing.assert_array_equal(s.q_t, [[4.0, 0.0], [0.0, 0.0]])
    assert s.reference.start == (1.0, 330.0)
    assert dict(s.solver)["odd key"] == 1 and s.state_eps == (0.95, 0.9)
    assert s.failure_of([1.0, 280.5]) and s.failure_of([1.0, 359.9])
    assert not s.failure_of([1.0, 300.0])


def test_tank_system_dims_and_helpers() -> None:
    s = load_system(TANK)
    d = s.dims
    assert (d.n_x, d.n_u, d.residual, d.n_r, d.n_w, d.noise_dim, d.tracked) == (
        2, 1, (0,), 1, 1, 1, (1,))
    assert s.state_names == ("h", "T") and s.state_labels == ("level", "T")
    assert s.input_names == ("F",) and s.input_units == ("m3/min",)
    assert s.state_index("T") == 1 and s.input_index("F") == 0
    with pytest.raises(ValueError, match="'X' is not a state of tank"):
        s.state_index("X")
    np.testing.assert_array_equal(s.q, np.diag([1.0, 5.0]))
    np.testing.assert_array_equal(s.q_t, s.q)  # q_t defaults to q
    assert s.failure is not None and s.failure.count_metric == "overflows"
    prof = s.reference.profile(25)
    assert prof.shape == (25, 1)
    assert np.all(prof[:20] == 340.0) and np.all(prof[20:] == 345.0)
    assert s.reference.profile(0).shape == (0, 1)


def test_user_plant_by_relative_path(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    # the system file is named relative to the working folder, its plant relative to the file
    monkeypatch.chdir(PLANTS.parent)
    s = load_system("plants/tank.toml")
    monkeypatch.chdir(tmp_path)
    plant = s.make_plant()
    assert isinstance(plant, Plant) and has_mean(plant)
    assert "gemsmpc" not in TANK_PY.read_text().split('"""')[2]  # imports nothing of ours
    x = plant.steady_state(s.safe_input)
    np.testing.assert_allclose(plant.mean(x, s.safe_input), x, atol=1e-12)
    rng = np.random.default_rng(0)
    for _ in range(50):
        x_next = plant.step(x, s.safe_input, rng.standard_normal(s.noise_dim))
        assert x_next.shape == (2,) and x_next[1] == plant.mean(x, s.safe_input)[1]
        assert plant_failed(s, plant, x_next) is False  # far from the overflow level
        x = x_next
    assert plant_failed(s, plant, np.array([2.95, 300.0])) is True  # the system's rule


def test_plant_failed_prefers_the_plants_own_flag() -> None:
    s = load_system(TANK)

    class Flagging:
        def step(self, x, u, w):  # type: ignore[no-untyped-def]
            return x

        def failed(self, x_next):  # type: ignore[no-untyped-def]
            return x_next[0] < 1.0

    assert plant_failed(s, Flagging(), np.array([0.5, 300.0])) is True
    assert plant_failed(s, Flagging(), np.array([2.95, 300.0])) is False  # not the rule's
    d = s.to_dict()
    del d["failure"]
    d["plant"] = f"{TANK_PY}:Tank"
    bare = System.from_dict(d)
    assert plant_failed(bare, bare.make_plant(), np.array([2.95, 300.0])) is False


def test_refusals_without_mean() -> None:
    from gemsmpc.controllers.baselines import OpenLoopController, OracleController

    d = load_system(TANK).to_dict()
    d["plant"] = f"{TANK_PY}:Bare"
    s = System.from_dict(d)
    plant = s.make_plant()
    assert isinstance(plant, Plant) and not has_mean(plant)
    msg = mean_refusal(s.plant)
    assert msg == f"the oracle/truth ceiling needs the plant's mean(x, u); {s.plant} has none"
    with pytest.raises(ValueError, match=re.escape(msg)):
        require_mean(plant, s.plant)
    with pytest.raises(ValueError, match=r"^the oracle needs the plant's mean\(x, u\); .*Bare"):
        OracleController(plant, system=s)
    with pytest.raises(ValueError, match=r"^the open loop needs the plant's mean"):
        OpenLoopController(plant, system=s)
    assert require_mean(load_system(TANK).make_plant()) is not None


# --- the shipped engine -----------------------------------------------------------------------


def test_engine_file_agrees_with_the_engine_and_the_defaults() -> None:
    from gemsmpc.controllers.config import INPUT_BOX, SAFE_INPUT, STATE_BOX, ControllerConfig
    from gemsmpc.experiments.closed_loop import COLUMNS
    from gemsmpc.experiments.protocol import StudySettings
    from gemsmpc.plant.engine import VirtualEngine

    s = load_system("virtual-engine")
    assert s is load_system(None) and s == System.from_file(SYSTEMS_DIR / "virtual-engine.toml")
    assert "virtual-engine" in shipped_systems()
    assert s.version == VirtualEngine.VERSION
    np.testing.assert_array_equal(s.x_low, VirtualEngine.STATE_LOW)
    np.testing.assert_array_equal(s.x_high, VirtualEngine.STATE_HIGH)
    np.testing.assert_array_equal(s.u_low, VirtualEngine.INPUT_LOW)
    np.testing.assert_array_equal(s.u_high, VirtualEngine.INPUT_HIGH)
    np.testing.assert_array_equal(s.safe_input, VirtualEngine.SAFE_INPUT)
    assert s.state_names == VirtualEngine.STATE_NAMES
    assert s.state_labels == ("CA50", "IMEP", "DPmax")
    assert s.state_units == ("degCA", "bar", "bar/degCA")
    assert s.input_names == ("nvo", "tf", "tw")
    assert s.input_labels == ("NVO", "t_gasoline", "t_ethanol")
    assert s.input_units == ("degCA", "ms", "ms")
    assert set(s.state_names + s.input_names) <= set(COLUMNS)
    assert s.dims.residual == (0, 1) and s.dims.tracked == (0, 1) and s.noise_dim == 2
    assert s.dims.n_w == 2 and s.horizon == 4
    # one home: the controllers' defaults come from this file
    assert STATE_BOX == tuple(zip(s.x_low.tolist(), s.x_high.tolist(), strict=True))
    assert INPUT_BOX == tuple(zip(s.u_low.tolist(), s.u_high.tolist(), strict=True))
    assert SAFE_INPUT == tuple(s.safe_input.tolist())
    cfg = ControllerConfig()
    np.testing.assert_array_equal(s.q, cfg.q())
    np.testing.assert_array_equal(s.r, cfg.r())
    assert s.horizon == cfg.horizon and s.chance_eps == cfg.eps_x == cfg.eps_u
    # the core's DEFAULT_Q / DEFAULT_R (not exported by the binding: read from its source)
    src = (ROOT / "rust_core" / "src" / "ocp.rs").read_text()
    for const, mat in (("DEFAULT_Q", s.q), ("DEFAULT_R", s.r)):
        m = re.search(rf"pub const {const}: &\[f64\] = &\[([^\]]*)\];", src)
        assert m is not None, const
        core = np.array([float(v) for v in m.group(1).split(",")]).reshape(3, 3)
        np.testing.assert_array_equal(mat, core)
    # the study protocol: 7 degCA; 2.8/2.2/3.2/3.9 bar, 30 cycles each
    st = StudySettings(controllers=("oracle",), cycles=150)
    assert st.schedule == ((0, (7.0, 2.8)), (30, (7.0, 2.2)), (60, (7.0, 3.2)), (90, (7.0, 3.9)))
    np.testing.assert_array_equal(s.reference.profile(st.cycles), st.reference())
    assert s.reference.start == st.start == "trim"
    # the failure flag and the declared metrics
    assert s.failure is not None
    assert (s.failure.name, s.failure.state, s.failure.below, s.failure.above) == (
        "misfire", "imep", VirtualEngine.MISFIRE_IMEP, None)
    assert s.failure.count_metric == "misfires" and "misfire" in COLUMNS
    got = {(m.name, m.kind, m.state, m.threshold) for m in s.metrics}
    assert got == {("share_ca50_ge_13", "share_ge", "ca50", float(VirtualEngine.STATE_HIGH[0])),
                   ("share_ca50_le_2", "share_le", "ca50", float(VirtualEngine.STATE_LOW[0]))}


def test_engine_plant_and_failure_rule_match_the_engine() -> None:
    from gemsmpc.plant.engine import VirtualEngine

    s = load_system()
    plant = s.make_plant()
    eng = VirtualEngine()
    assert isinstance(plant, Plant) and has_mean(plant) and not hasattr(plant, "failed")
    rng = np.random.default_rng(3)
    x0 = eng.steady_state(eng.SAFE_INPUT)
    # inputs across the box, the misfiring corner included
    us = np.vstack([s.u_low + rng.random((300, 3)) * (s.u_high - s.u_low),
                    np.tile([172.0, 0.5, 0.4], (20, 1))])
    xs = np.vstack([x0 + rng.normal(0, [2.0, 0.5, 0.5], (300, 3)), np.tile(x0, (20, 1))])
    ws = rng.standard_normal((320, 2))
    xn, flag = eng.step(xs, us, ws)
    assert flag.any() and not flag.all()
    for i in range(len(us)):
        got = plant.step(xs[i], us[i], ws[i])
        np.testing.assert_array_equal(got, xn[i])
        assert plant_failed(s, plant, got) == bool(flag[i])
        np.testing.assert_array_equal(plant.mean(xs[i], us[i]), eng.f(xs[i], us[i]))


def test_engine_file_is_in_the_package_data() -> None:
    import gemsmpc

    assert (Path(gemsmpc.__file__).parent / "systems" / "virtual-engine.toml").is_file()


# --- bad system files -----------------------------------------------------------------------


def _base() -> dict[str, Any]:
    d = tomllib.loads(TANK.read_text())
    d["plant"] = f"{TANK_PY}:Tank"  # the bad files live elsewhere
    return d


def _set(path: str, value: Any) -> Any:
    def mutate(d: dict[str, Any]) -> None:
        *head, last = path.split(".")
        node: Any = d
        for k in head:
            node = node[int(k)] if k.isdigit() else node[k]
        if value is _DELETE:
            del node[last]
        else:
            node[int(last) if last.isdigit() else last] = value

    return mutate


_DELETE = object()

# (case, mutation of the tank file, the key the message must name)
BAD: list[tuple[str, Any, str]] = [
    ("unknown top key", _set("colour", "red"), "colour: unknown key"),
    ("unknown state key", _set("state.0.lo", 1.0), "state[0].lo: unknown key"),
    ("unknown reference key", _set("reference.steps", 1), "reference.steps: unknown key"),
    ("unknown weights key", _set("weights.s", [1.0]), "weights.s: unknown key"),
    ("missing noise_dim", _set("noise_dim", _DELETE), "noise_dim: missing key"),
    ("missing state unit", _set("state.1.unit", _DELETE), "state[1].unit: missing key"),
    ("missing input safe", _set("input.0.safe", _DELETE), "input[0].safe: missing key"),
    ("missing weights", _set("weights", _DELETE), "weights: missing key"),
    ("missing schedule", _set("reference.schedule", _DELETE), "reference.schedule: missing"),
    ("duplicate state name", _set("state.1.name", "h"), "state[1].name: duplicate name 'h'"),
    ("input named like a state", _set("input.0.name", "T"), "input[0].name: duplicate name"),
    ("bad name", _set("state.0.name", "a b"), "state[0].name"),
    ("empty state box", _set("state.0.high", 0.05), "state[0].high: empty box"),
    ("inverted input box", _set("input.0.low", 0.9), "input[0].high: empty box"),
    ("safe outside its box", _set("input.0.safe", 0.9), "input[0].safe: 0.9 is outside"),
    ("reference outside box", _set("reference.schedule", [[0, 400.0]]),
     "reference.schedule[0][1]: reference 400.0 of 'T' is outside"),
    ("start outside box", _set("reference.start", [1.0, 500.0]), "reference.start"),
    ("bad start", _set("reference.start", "warm"), "reference.start"),
    ("tracked not a state", _set("reference.tracked", ["X"]), "reference.tracked[0]: 'X'"),
    ("schedule not at 0", _set("reference.schedule", [[5, 340.0]]),
     "reference.schedule[0][0]: the schedule must start at cycle 0"),
    ("schedule not increasing", _set("reference.schedule", [[0, 340.0], [0, 341.0]]),
     "reference.schedule[1][0]: first cycles must increase"),
    ("schedule row too long", _set("reference.schedule", [[0, 340.0, 1.0]]),
     "reference.schedule[0]: 2 values for 1 tracked"),
    ("schedule row empty", _set("reference.schedule", [[]]), "reference.schedule[0]"),
    ("no residual state", _set("state.0.residual", False), "state.residual"),
    ("q wrong size", _set("weights.q", [1.0, 2.0, 3.0]), "weights.q: expected 2 numbers"),
    ("r wrong size", _set("weights.r", [1.0, 2.0]), "weights.r: expected 1 numbers"),
    ("q_t wrong shape", _set("weights.q_t", [[1.0, 0.0], [0.0]]), "weights.q_t"),
    ("q not symmetric", _set("weights.q", [[1.0, 0.5], [0.0, 1.0]]), "weights.q: not symmetric"),
    ("q not PSD", _set("weights.q", [-1.0, 1.0]), "weights.q: must be positive semidefinite"),
    ("q_t not PSD", _set("weights.q_t", [[1.0, 2.0], [2.0, 1.0]]), "weights.q_t: must be"),
    ("r not PD", _set("weights.r", [0.0]), "weights.r: must be positive definite"),
    ("horizon 1", _set("horizon", 1), "horizon: must be >= 2"),
    ("latent_dim 0", _set("latent_dim", 0), "latent_dim: must be >= 1"),
    ("noise_dim 0", _set("noise_dim", 0), "noise_dim: must be >= 1"),
    ("chance_eps > 1", _set("chance_eps", 1.5), "chance_eps: must be in (0, 1]"),
    ("state chance_eps 0", _set("state.1.chance_eps", 0.0), "state[1].chance_eps"),
    ("failure on unknown state", _set("failure.state", "X"), "failure.state: 'X'"),
    ("failure without bound", _set("failure.above", _DELETE), "failure: give below or above"),
    ("metric on unknown state", _set("metric.0.state", "X"), "metric[0].state: 'X'"),
    ("metric bad kind", _set("metric.0.kind", "mean"), "metric[0].kind"),
    ("metric named like the count", _set("metric.0.name", "overflows"), "metric[0].name"),
    ("string for a number", _set("state.0.low", "low"), "state[0].low: expected a number"),
    ("float for an integer", _set("noise_dim", 1.5), "noise_dim: expected an integer"),
    ("bool for an integer", _set("horizon", True), "horizon: expected an integer"),
    ("number for a bool", _set("state.0.residual", 1), "state[0].residual: expected true"),
    ("number for a string", _set("name", 3), "name: expected a string"),
    ("state not a table", _set("state", 3), "state: expected [[state]]"),
    ("tracked not a list", _set("reference.tracked", "T"), "reference.tracked: expected a list"),
    ("plant without class", _set("plant", "tank.py"), "plant: 'tank.py': expected"),
    ("normalisation unknown", _set("normalisation", "minmax"), "normalisation"),
    ("unknown paper key", _set("paper", {"rums": 5}), "paper.rums: unknown key"),
    ("paper runs 0", _set("paper", {"runs": 0}), "paper.runs: must be >= 1"),
    ("paper controllers not a list", _set("paper", {"controllers": "nmpc"}),
     "paper.controllers: expected a list"),
    ("paper variant twice", _set("paper", {"variants": ["a.toml", "a.toml"]}),
     "paper.variants: an entry is listed twice"),
    ("protocol without cycles",
     _set("paper", {"protocol": [{"name": "p", "schedule": [[0, 340.0]]}]}),
     "paper.protocol[0].cycles: missing key"),
    ("protocol row past its cycles", _set("paper", {"protocol": [
        {"name": "p", "cycles": 10, "schedule": [[0, 340.0], [10, 341.0]]}]}),
     "paper.protocol[0].schedule: row at cycle 10 is past"),
    ("protocol reference outside box", _set("paper", {"protocol": [
        {"name": "p", "cycles": 10, "schedule": [[0, 400.0]]}]}),
     "paper.protocol[0].schedule[0][1]: reference 400.0 of 'T' is outside"),
    ("protocol named twice", _set("paper", {"protocol": [
        {"name": "p", "cycles": 10, "schedule": [[0, 340.0]]},
        {"name": "p", "cycles": 12, "schedule": [[0, 341.0]]}]}),
     "paper.protocol[1].name: a second protocol named 'p'"),
    ("protocol runs 0", _set("paper", {"protocol": [
        {"name": "p", "cycles": 10, "runs": 0, "schedule": [[0, 340.0]]}]}),
     "paper.protocol[0].runs: must be >= 1"),
]


def _write_bad(tmp_path: Path, mutate: Any) -> Path:
    d = _base()
    mutate(d)
    f = tmp_path / "bad.toml"
    f.write_text(to_toml(d))
    return f


RAW: list[tuple[str, str, str]] = [
    ("TOML syntax error", 'name = "tank"\nversion = \n', "TOML syntax error: .*line 2"),
    ("duplicate TOML key", 'name = "a"\nname = "b"\n', "TOML syntax error: .*line 2"),
    ("not UTF-8", "name = '\udcff'", "not a UTF-8 text file"),
    ("solver nested table",
     TANK.read_text().replace('"tank.py:Tank"', f'"{TANK_PY}:Tank"') + "\n[solver.a]\nb = 1\n",
     r"solver\.a: expected a string, number or boolean"),
]


def _raw_file(tmp_path: Path, text: str) -> Path:
    f = tmp_path / "raw.toml"
    f.write_bytes(text.encode("utf-8", "surrogateescape"))
    return f


@pytest.mark.parametrize(("case", "mutate", "key"), BAD, ids=[c for c, _, _ in BAD])
def test_bad_file_python_api(case: str, mutate: Any, key: str, tmp_path: Path) -> None:
    f = _write_bad(tmp_path, mutate)
    with pytest.raises(SystemFileError) as info:
        System.from_file(f)
    msg = str(info.value)
    assert msg.startswith(f"{f}: ") and key in msg and "\n" not in msg, msg
    with pytest.raises(SystemFileError):
        load_system(str(f))


@pytest.mark.parametrize(("case", "text", "pattern"), RAW, ids=[c for c, _, _ in RAW])
def test_bad_raw_file_python_api(case: str, text: str, pattern: str, tmp_path: Path) -> None:
    f = _raw_file(tmp_path, text)
    with pytest.raises(SystemFileError, match=f"^{re.escape(str(f))}: {pattern}"):
        System.from_file(f)


def test_missing_file_and_unknown_name(tmp_path: Path) -> None:
    with pytest.raises(SystemFileError, match=f"^{re.escape(str(tmp_path))}/none.toml: no such"):
        load_system(tmp_path / "none.toml")
    with pytest.raises(SystemFileError, match="^no-such-system: neither a shipped system"):
        load_system("no-such-system")
    with pytest.raises(SystemFileError, match="expected a system name or file"):
        load_system(3)  # type: ignore[arg-type]


def test_python_construction_is_validated() -> None:
    s = load_system(TANK)
    from dataclasses import replace

    with pytest.raises(SystemFileError, match=r"^<system>: horizon: must be >= 2"):
        replace(s, horizon=1, source=None)
    with pytest.raises(SystemFileError, match=r"tank.toml: weights.r: expected 1 numbers"):
        replace(s, r=np.eye(2))
    assert replace(s, horizon=6).horizon == 6


def _cli(capsys: pytest.CaptureFixture[str], argv: list[str]) -> tuple[int, str]:
    from gemsmpc.cli import main

    rc = main(argv)
    return rc, capsys.readouterr().err


@pytest.mark.parametrize(("case", "mutate", "key"), BAD, ids=[c for c, _, _ in BAD])
def test_bad_file_cli(
    case: str, mutate: Any, key: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # in-process: the same `main` as `python -m gemsmpc.cli` (a subprocess per case would
    # cost seconds of imports each; two real subprocesses are below)
    f = _write_bad(tmp_path, mutate)
    out = tmp_path / "out"
    rc, err = _cli(capsys, ["data", "--system", str(f), "--out", str(out)])
    assert rc == 2
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"gemsmpc data: error: {f}: "), err
    assert key in lines[0] and "Traceback" not in err
    assert not out.exists()


@pytest.mark.parametrize(("case", "text", "pattern"), RAW, ids=[c for c, _, _ in RAW])
def test_bad_raw_file_cli(
    case: str, text: str, pattern: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = _raw_file(tmp_path, text)
    out = tmp_path / "out"
    rc, err = _cli(capsys, ["study", "--system", str(f), "--out", str(out)])
    assert rc == 2 and len(err.splitlines()) == 1 and not out.exists()
    assert re.match(f"gemsmpc study: error: {re.escape(str(f))}: {pattern}", err), err


def test_missing_file_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f, out = tmp_path / "missing.toml", tmp_path / "out"
    rc, err = _cli(capsys, ["data", "--system", str(f), "--out", str(out)])
    assert rc == 2 and err == f"gemsmpc data: error: {f}: no such system file\n"
    assert not out.exists()


def test_bad_system_subprocess(tmp_path: Path) -> None:
    # the real entry point once (its imports cost seconds; the cases above run `main`)
    # the interpreter's own gemsmpc (the installed package; the source tree holds no
    # compiled core on a fresh clone)
    env = dict(os.environ)
    syntax = _raw_file(tmp_path, 'name = "x"\n[state\n')
    for f, want in ((syntax, "TOML syntax error: .*line 2"),):
        out = tmp_path / "out"
        p = subprocess.run(
            [sys.executable, "-m", "gemsmpc.cli", "data", "--system", str(f), "--out", str(out)],
            capture_output=True, text=True, env=env, timeout=300,
        )
        assert p.returncode == 2, p.stderr
        lines = p.stderr.splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"gemsmpc data: error: {f}: "), p.stderr
        assert re.search(want, lines[0]) and "Traceback" not in p.stderr
        assert not out.exists() and p.stdout == ""


# --- bad plants -------------------------------------------------------------------------------

BAD_PLANTS: list[tuple[str, str]] = [
    ("no_such_module_xyz:Plant", "module not found"),
    ("os.path:NoSuchClass", "no class NoSuchClass in os.path"),
    ("plants/none.py:Tank", "no such file"),
    ("tank.py:Nope", "no class Nope in tank.py"),
    ("tank.py:NOT_A_CLASS", "NOT_A_CLASS is not a class"),
    ("tank.py:NoArgs", "cannot be instantiated with no arguments"),
    ("tank.py:NoStep", r"has no step\(x, u, w\) method"),
    ("tank.py:WrongShape", r"returned shape \(3,\), expected \(2,\)"),
    ("tank.py:NonFinite", "returned non-finite values"),
]


@pytest.mark.parametrize(("plant", "problem"), BAD_PLANTS, ids=[p for p, _ in BAD_PLANTS])
def test_bad_plant(
    plant: str, problem: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    d = copy.deepcopy(tomllib.loads(TANK.read_text()))
    d["plant"] = plant
    f = PLANTS / f"_bad_{os.getpid()}.toml"  # beside tank.py: relative plant paths resolve
    try:
        f.write_text(to_toml(d))
        s = System.from_file(f)  # the file itself is valid
        with pytest.raises(SystemFileError) as info:
            s.make_plant()
        msg = str(info.value)
        assert msg.startswith(f"{f}: plant: {plant!r}: ") and "\n" not in msg, msg
        assert re.search(problem, msg), msg
        out = tmp_path / "out"
        rc, err = _cli(capsys, ["data", "--system", str(f), "--out", str(out)])
        assert rc == 2 and len(err.splitlines()) == 1 and msg in err and not out.exists()
    finally:
        f.unlink(missing_ok=True)


# --- the CLI option ---------------------------------------------------------------------------


def test_every_subcommand_has_system_option() -> None:
    from gemsmpc.cli import COMMANDS, build_parser
    from gemsmpc.commands import load_system_arg

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert set(sub.choices) == set(COMMANDS)
    for name, p in sub.choices.items():
        opt = next((a for a in p._actions if "--system" in a.option_strings), None)
        assert opt is not None and opt.default == "virtual-engine", name
    args = argparse.Namespace(system="virtual-engine")
    load_system_arg(args)
    assert args.system is load_system()
    args = argparse.Namespace(system=str(TANK))
    load_system_arg(args)
    assert isinstance(args.system, System) and args.system.name == "tank"
