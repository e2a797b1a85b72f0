"""The controller in the user's loop (`gemsmpc.load_controller`, `Decision`, deadlines)."""

from __future__ import annotations

import math
import time
from pathlib import Path

import gemsmpc
import numpy as np
import pytest
from gemsmpc.controllers.loop import Decision, LoopController
from gemsmpc.controllers.table import make_controller
from gemsmpc.models import save_models
from gemsmpc.nlp.ipopt import DEADLINE_STATUS
from gemsmpc.policy.file import save_policy
from gemsmpc.system import load_system
from test_policy import random_policy
from tinymodels import tiny_models

ENGINE = load_system(None)
X0 = np.array([7.0, 2.8, 2.5])


@pytest.fixture(scope="module")
def models_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("loop") / "models"
    save_models(tiny_models(), d)
    return d


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # a wide guard: the policy takes over for every state of these tests
    d = tmp_path_factory.mktemp("loop") / "policy"
    save_policy(random_policy(max_distance=1e9, max_disagreement=1.0), d)
    return d


def test_without_a_deadline_the_decision_is_the_controllers_solution(models_dir: Path) -> None:
    loop = gemsmpc.load_controller("gem", models_dir)
    raw = make_controller("gem", tiny_models())
    assert isinstance(loop, LoopController) and loop.supports_deadline
    x = X0.copy()
    plant = ENGINE.make_plant()
    rng = np.random.default_rng(0)
    for k in range(6):
        ref = 2.8 if k < 3 else 3.2
        d = loop.solve(x, ref)
        s = raw.solve(x, ref)
        assert isinstance(d, Decision) and d.fallback is None and s.success
        np.testing.assert_array_equal(d.u, s.u0)
        assert d.status == s.status and d.iterations == s.iterations and d.wall_time_s > 0
        x = plant.step(x, d.u, rng.standard_normal(2))


def test_a_generous_deadline_changes_nothing(models_dir: Path) -> None:
    """The deadline instances iterate exactly as the ones without (the callback only reads)."""
    a = gemsmpc.load_controller("gem", models_dir)
    b = gemsmpc.load_controller("gem", models_dir)
    x = X0.copy()
    for ref in (2.8, 2.8, 3.2):
        da, db = a.solve(x, ref), b.solve(x, ref, deadline_s=60.0)
        np.testing.assert_array_equal(da.u, db.u)
        np.testing.assert_array_equal(da.solution.u_plan, db.solution.u_plan)
        assert da.iterations == db.iterations and db.status == "Solve_Succeeded"
        x = x + 0.1


def test_past_the_deadline_the_fallback_chain_and_a_warm_start_from_the_iterate(
    models_dir: Path, policy_dir: Path
) -> None:
    loop = gemsmpc.load_controller("gem", models_dir)
    # first decision: no plan yet, no policy -> the safe input, stopped at the deadline
    d = loop.solve(X0, 2.8, deadline_s=1e-6)
    assert d.status == DEADLINE_STATUS and d.deadline_hit and d.fallback == "safe input"
    np.testing.assert_array_equal(d.u, ENGINE.safe_input)
    assert d.iterations == 0  # the deadline had passed before IPOPT's first iteration ended
    # a successful solve, then a deadline: the previous plan's next input
    ok = loop.solve(X0, 2.8)
    assert ok.fallback is None
    d = loop.solve(X0, 2.8, deadline_s=1e-6)
    assert d.deadline_hit and d.fallback == "previous plan, input 1"
    np.testing.assert_array_equal(d.u, np.clip(ok.solution.u_plan[1], ENGINE.u_low,
                                               ENGINE.u_high))
    # a deadline that lets IPOPT iterate (cold solves, deadlines from 1 ms up by 1.3x): the
    # next solve starts from the iterate it reached
    for i in range(30):
        loop.reset()
        d = loop.solve(X0 + 0.3, 3.5, deadline_s=1e-3 * 1.3**i)
        if d.deadline_hit and d.iterations > 0:
            break
    assert d.deadline_hit and d.iterations > 0, "no deadline stopped a cold solve mid-way"
    nxt = loop.solve(X0 + 0.3, 3.5)
    assert nxt.solution.warm
    # with a learned policy whose guard accepts: the policy
    with_policy = gemsmpc.load_controller("gem", models_dir, policy=policy_dir)
    d = with_policy.solve(X0, 2.8, deadline_s=1e-6)
    assert d.deadline_hit and d.fallback == "learned policy"
    assert np.all(d.u >= ENGINE.u_low) and np.all(d.u <= ENGINE.u_high)


def test_in_a_closed_loop_every_decision_says_whether_it_is_the_optimum(models_dir: Path) -> None:
    """Deadlines of 1 to 10 ms on a closed loop: a decision has no fallback exactly when the
    solver succeeded, one past the deadline names its rule, every input is in the box (the
    return times are a benchmark's: benches/deadline_loop.py)."""
    loop = gemsmpc.load_controller("gem", models_dir)
    plant = ENGINE.make_plant()
    rng = np.random.default_rng(3)
    x, hits = X0.copy(), 0
    for k in range(40):
        d = loop.solve(x, 2.8 if k < 20 else 3.2, deadline_s=(1e-3, 3e-3, 1e-2)[k % 3])
        assert (d.fallback is None) == (d.status in ("Solve_Succeeded",
                                                     "Solved_To_Acceptable_Level"))
        if d.deadline_hit:
            hits += 1
            assert d.fallback in ("safe input", "learned policy") or d.fallback.startswith(
                "previous plan, input ")
        assert np.all(d.u >= ENGINE.u_low) and np.all(d.u <= ENGINE.u_high)
        x = plant.step(x, d.u, rng.standard_normal(2))
    assert hits > 0


@pytest.mark.parametrize(
    ("deadline", "message"),
    [(0.0, "must be a positive finite number"), (-1.0, "must be a positive finite number"),
     (math.nan, "must be a positive finite number"), (math.inf, "positive finite"),
     ("20ms", "expected a number of seconds"), (True, "expected a number of seconds")],
)
def test_bad_deadlines_are_one_line_errors(models_dir: Path, deadline, message: str) -> None:
    loop = gemsmpc.load_controller("nmpc", models_dir)
    with pytest.raises(ValueError, match=message) as exc:
        loop.solve(X0, 2.8, deadline_s=deadline)
    assert "\n" not in str(exc.value)


def test_bad_load_controller_calls_are_one_line_errors(models_dir: Path, tmp_path: Path) -> None:
    cases = [
        (("foo", models_dir), {}, "unknown controller 'foo'"),
        (("oracle", None), {}, "needs the plant's true mean"),
        (("gem", None), {}, "needs the trained models"),
        (("gem", models_dir), {"options": ["eps_x"]}, "options: expected a dict"),
        (("gem", models_dir), {"options": {"no_such_option": 1}}, "no_such_option"),
        (("gem", models_dir), {"system": str(Path(__file__).parent / "plants" / "tank.toml")},
         "the models are of system 'virtual-engine'"),
    ]
    for args, kw, message in cases:
        with pytest.raises(ValueError, match=message) as exc:
            gemsmpc.load_controller(*args, **kw)
        assert "\n" not in str(exc.value), str(exc.value)
    with pytest.raises(ValueError, match="does not exist"):
        gemsmpc.load_controller("gem", tmp_path / "none")
    # a policy of other dimensions than the system's
    import torch
    from test_policy import MlpSpec, PolicyFile, build_mlp

    torch.manual_seed(0)
    spec = MlpSpec.from_torch(build_mlp([3, 4, 1], "tanh"))
    p = PolicyFile((spec,), np.zeros(3), np.ones(3), np.zeros(1), np.ones(1),
                   np.zeros((2, 3)), 1.0, 0.1)
    save_policy(p, tmp_path / "small")
    with pytest.raises(ValueError, match=r"maps 3 -> 1 values, expected \(x \(3\)"):
        gemsmpc.load_controller("gem", models_dir, policy=tmp_path / "small")
    # a malformed state or reference
    loop = gemsmpc.load_controller("gem", models_dir)
    with pytest.raises(ValueError):
        loop.solve(np.zeros(2), 2.8)
    with pytest.raises(ValueError):
        loop.solve(X0, (1.0, 2.0, 3.0))


def test_a_controller_that_cannot_be_stopped_refuses_a_deadline(
    models_dir: Path, policy_dir: Path
) -> None:
    loop = gemsmpc.load_controller("gem-policy", models_dir,
                                   options={"policy": str(policy_dir), "fallback": "safe"})
    assert not loop.supports_deadline
    d = loop.solve(X0, 2.8)
    assert d.u.shape == (3,)
    with pytest.raises(ValueError, match="takes no deadline"):
        loop.solve(X0, 2.8, deadline_s=0.02)


def test_a_solver_that_has_not_returned_by_the_deadline_does_not_hold_the_decision(
    models_dir: Path,
) -> None:
    """The solve runs on the solver thread: when it has not returned by the deadline plus
    the margin (here IPOPT is made to start 0.3 s late), the call returns the fallback
    chain without it; the late solve's plan counts once it has finished."""
    loop = gemsmpc.load_controller("gem", models_dir)
    solver = loop.controller.solver
    real = solver.solve

    def late_start(*args, **kwargs):
        time.sleep(0.3)
        return real(*args, **kwargs)

    solver.solve = late_start
    d = loop.solve(X0, 2.8, deadline_s=0.01)
    assert d.solution is None and d.status == DEADLINE_STATUS and d.fallback == "safe input"
    assert d.wall_time_s < 0.3  # it did not wait for the solver
    solver.solve = real
    time.sleep(0.6)  # the late solve (its own deadline long past) has finished
    ok = loop.solve(X0, 2.8)  # harvests it, then solves
    assert ok.fallback is None and ok.solution.success
    d = loop.solve(X0, 2.8, deadline_s=1e-6)
    assert d.fallback == "previous plan, input 1"
    np.testing.assert_array_equal(d.u, np.clip(ok.solution.u_plan[1], ENGINE.u_low,
                                               ENGINE.u_high))
    loop.close()
