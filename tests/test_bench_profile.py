"""`set_profile` / `gemsmpc bench --profile`: where a solve spends its time, on the tiny model
set (tests/tinymodels.py). Profiling reads clocks and counters only: a profiled solve is the
unprofiled one, bit for bit."""

from __future__ import annotations

import json

import numpy as np
import pytest
from gemsmpc.cli import main
from gemsmpc.controllers import make_controller
from gemsmpc.models import save_models
from gemsmpc.nlp.profile import PARTS, PYTHON_ITEMS, split, summarise
from tinymodels import STEPS, tiny_models

#: shares are ratios of integer-nanosecond sums that add up exactly: float rounding only
SHARE_TOL = 1e-9


@pytest.fixture(scope="module")
def models():
    return tiny_models()


def _run(ctrl):
    return [ctrl.solve(x, ref, warm=warm) for x, ref, warm in STEPS]


@pytest.fixture(scope="module")
def pairs(models):
    """{name: (unprofiled solutions, profiled solutions)} on the Rust backend."""
    out = {}
    for name in ("nmpc", "gem"):
        plain = make_controller(name, models)
        prof = make_controller(name, models)
        prof.set_profile(True)
        out[name] = (_run(plain), _run(prof))
    return out


@pytest.mark.parametrize("name", ["nmpc", "gem"])
def test_a_profiled_solve_is_the_unprofiled_one_bit_for_bit(pairs, name):
    plain, prof = pairs[name]
    for a, b in zip(plain, prof, strict=True):
        assert a.profile is None and b.profile is not None
        assert a.iterations == b.iterations and a.status == b.status and a.warm == b.warm
        assert a.u0.tobytes() == b.u0.tobytes()
        assert a.u_plan.tobytes() == b.u_plan.tobytes()
        assert a.x_mean.tobytes() == b.x_mean.tobytes()
        assert np.float64(a.objective).tobytes() == np.float64(b.objective).tobytes()
    assert any(s.warm for s in prof) and any(not s.warm for s in prof)


@pytest.mark.parametrize("name", ["nmpc", "gem"])
def test_the_parts_add_up_to_the_solve(pairs, name):
    _, prof = pairs[name]
    for sol in prof:
        sp = split(sol.profile)
        parts = sp["parts"]
        assert set(parts) == set(PARTS)
        assert sum(parts.values()) == sp["total"]  # integer ns: exactly
        assert parts["eval"] > 0 and parts["ipopt"] > 0 and parts["python"] > 0
        assert parts["crossing"] >= 0
        assert abs(sp["total"] * 1e-9 - sol.wall_time) < 1e-3  # the controller's own figure
        assert set(sp["python_items"]) == set(PYTHON_ITEMS)
        assert sum(sp["python_items"].values()) == parts["python"]
        glue = sp["crossing_items"]
        assert glue["py_glue"] + glue["dispatch"] == parts["crossing"]
        assert sp["iterations"] == sol.iterations
        assert sp["cb_calls"]["nlp_hess_l"] >= 1
        assert sp["rust_calls"]["eval_hess"] == sp["cb_calls"]["nlp_hess_l"]
    # the reference change solved a new trim, inside the `reference` item
    assert [split(s.profile)["trims_new"] for s in prof] == [1, 0, 1, 0, 0]
    summ = summarise(s.profile for s in prof)
    assert summ is not None and summ["n"] == len(STEPS)
    assert abs(sum(summ["shares"].values()) - 1.0) < SHARE_TOL
    assert all(v >= 0 for v in summ["shares"].values())
    assert summ["callbacks_per_iteration"]["total"] > summ["rust_calls_per_iteration"]["total"]
    assert summ["trims_new"] == 2


@pytest.mark.parametrize("crossing", ["native", "python"])
def test_profiling_switches_off_and_costs_no_state(models, crossing):
    base = make_controller("nmpc", models)
    c = make_controller("nmpc", models, base.config.with_(crossing=crossing))
    assert c.solver.crossing == crossing
    c.set_profile(True)
    sol = c.solve(*STEPS[0][:2])
    assert sol.profile is not None
    sp = split(sol.profile)
    assert sp["rust_calls"]["eval_hess"] == sp["cb_calls"]["nlp_hess_l"] >= 1
    c.set_profile(False)
    assert c.solve(*STEPS[1][:2]).profile is None
    if crossing == "python":
        # off: the plain methods again, no per-instance timers left behind
        assert "_timed" not in vars(c.solver.oracle)
        assert all("_eval" not in vars(cb) for cb in c.solver._callbacks())
    else:
        # no Python callbacks at all: the Rust side counts (always, two clock reads a call)
        assert c.solver._callbacks() == ()
        with pytest.raises(AttributeError):
            c.solver.oracle  # noqa: B018


def test_casadi_backend_profile(models):
    c = make_controller("nmpc", models, make_controller("nmpc", models).config.with_(
        backend="casadi"))
    c.set_profile(True)
    sols = _run(c)
    for sol in sols:
        sp = split(sol.profile)
        assert sp["parts"]["crossing"] == 0  # SX functions: no callbacks to cross
        assert sp["parts"]["eval"] > 0 and sum(sp["parts"].values()) == sp["total"]
    summ = summarise(s.profile for s in sols)
    assert abs(sum(summ["shares"].values()) - 1.0) < SHARE_TOL


def test_bench_profile_flag(models, tmp_path, capsys):
    d = tmp_path / "models"
    save_models(models, d)
    out = tmp_path / "bench.json"
    # one state: warm chains of two solves; the multistage controller is timed, not profiled
    rc = main(["bench", "--models", str(d), "--out", str(out), "--states", "1",
               "--controllers", "nmpc,gem,multistage", "--backends", "rust", "--no-ablation",
               "--profile"])
    assert rc == 0
    res = json.loads(out.read_text())
    assert set(res["profile"]) == {"nmpc", "gem"} and "multistage" in res["solve"]
    for name in ("nmpc", "gem"):
        for start in ("cold", "warm"):
            p = res["profile"][name]["rust"][start]
            assert p["n"] == res["n_states"] == 1
            assert abs(sum(p["shares"].values()) - 1.0) < SHARE_TOL
            assert set(p["ms_median"]) == set(PARTS)
            assert set(p["python_shares"]) == set(PYTHON_ITEMS)
            assert p["callbacks_per_iteration"]["total"] > 0
            assert p["iterations"] > 0
            assert p["trims_new"] == 0  # the trims were solved before the timing
        assert res["trim"][name]["references"] >= 1
    table = capsys.readouterr().out
    assert "where the solves spend their time" in table and "ipopt %" in table


def test_steady_shares_leave_out_the_new_trims(pairs):
    _, prof = pairs["nmpc"]
    summ = summarise(s.profile for s in prof)
    assert summ["steady_n"] == 3
    assert abs(sum(summ["steady_shares"].values()) - 1.0) < SHARE_TOL
    again = summarise(s.profile for s in prof if not split(s.profile)["trims_new"])
    assert again["shares"] == pytest.approx(summ["steady_shares"], rel=1e-12)
