"""The plan check on a stratified subset of the cycles (`StudySettings.plan_check_every`):
cycle k of run r is checked when (k + r) mod K = 0, with the draws it gets when every cycle
is checked, and the closed loop is the same."""

from __future__ import annotations

import numpy as np
import pytest
from gemsmpc.controllers import make_controller
from gemsmpc.experiments.closed_loop import TIMING_COLUMNS, simulate_run
from gemsmpc.experiments.protocol import StudySettings, plan_check_cycle
from gemsmpc.experiments.start import start_state
from gemsmpc.system import load_system
from tinymodels import tiny_models

CYCLES = 7


@pytest.fixture(scope="module")
def runs():
    """Runs 0 and 1 of PC-SMPC on the tiny models, the plans of every cycle and of every
    third checked (1,000 draws per step)."""
    system = load_system(None)
    ctrl = make_controller("pc", tiny_models())
    out = {}
    for every in (1, 3):
        st = StudySettings(("pc",), runs=2, cycles=CYCLES, segment=2, plan_check_draws=1000,
                           plan_check_every=every)
        plant = system.make_plant()
        x0, u0 = start_state(system, plant, st.start, st.reference()[0])
        for run in (0, 1):
            out[every, run] = simulate_run(ctrl, plant, st, run, x0, u0, "pc")
    return out


@pytest.mark.parametrize("run", [0, 1])
def test_every_third_cycle_is_checked_with_the_full_checks_draws(runs, run):
    full, third = runs[1, run], runs[3, run]
    assert full["success"].all()
    checked = np.isfinite(third["plan_objective_mc"])
    np.testing.assert_array_equal(checked, (np.arange(CYCLES) + run) % 3 == 0)
    assert np.isfinite(full["plan_objective_mc"]).all()
    for col in ("plan_objective", "plan_objective_mc", "plan_u_out", "plan_u_out_mc"):
        np.testing.assert_array_equal(third[col][checked], full[col][checked])
    for col, a in full.items():  # the closed loop does not see the check
        if col not in TIMING_COLUMNS and not col.startswith("plan_"):
            np.testing.assert_array_equal(third[col], a, err_msg=col)


def test_plan_check_every_is_validated_and_kept_out_of_old_digests():
    base = StudySettings(("pc",))
    assert "plan_check_every" not in base.to_json()  # digests of older studies stay valid
    st = StudySettings(("pc",), plan_check_every=3)
    assert st.to_json()["plan_check_every"] == 3 and st.digest() != base.digest()
    assert StudySettings.from_json(st.to_json()) == st
    assert [plan_check_cycle(st, 1, k) for k in range(4)] == [False, False, True, False]
    off = StudySettings(("pc",), plan_check_draws=0, plan_check_every=3)
    assert not any(plan_check_cycle(off, 0, k) for k in range(6))
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="plan_check_every: a positive integer"):
            StudySettings(("pc",), plan_check_every=bad)


def test_the_study_command_takes_plan_check_every(tmp_path, capsys):
    from gemsmpc.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["study", "--controllers", "nmpc", "--plan-check-every", "0",
              "--out", str(tmp_path / "s")])
    assert exc.value.code == 2
    assert "--plan-check-every: must be >= 1, got 0" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()
