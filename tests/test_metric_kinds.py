"""The declared metric kinds mean_excess, max_excess and input_effort: exact values on small
arrays, bootstrap replicates and BCa intervals, paired differences in a summary, and the
system file's validation of a metric."""

from __future__ import annotations

import re

import numpy as np
import pytest
from gemsmpc.errors import SystemFileError
from gemsmpc.experiments.metrics import (
    Trajectories,
    bootstrap_counts,
    bootstrap_replicates,
    input_effort,
    max_excess,
    mean_excess,
    run_metrics,
)
from gemsmpc.system import System, load_system

Y = np.array([[139.0, 141.0, 142.5], [138.0, 139.0, 140.0]])


def test_excess_by_hand() -> None:
    # excesses over 140: run 0: 0, 1, 2.5; run 1: 0, 0, 0
    assert mean_excess(Y, 140.0)[0] == pytest.approx(3.5 / 6)
    assert max_excess(Y, 140.0)[0] == pytest.approx(2.5 / 2)
    # run 0 counted three times, run 1 once
    assert mean_excess(Y, 140.0, [3.0, 1.0])[0] == pytest.approx(3 * 3.5 / 12)
    assert max_excess(Y, 140.0, [3.0, 1.0])[0] == pytest.approx(3 * 2.5 / 4)
    assert mean_excess(Y, 150.0)[0] == 0.0 and max_excess(Y, 150.0)[0] == 0.0


def test_input_effort_by_hand() -> None:
    f = np.array([[5.0, 15.0, 15.0], [10.0, 10.0, 10.0]])  # span 20
    q = np.array([[0.0, -100.0, 0.0], [-50.0, 0.0, 0.0]])  # span 200
    # run 0: (0.5² + 0.5²) + (0 + 0.5²) = 0.75; run 1: (0 + 0.25²) + 0 = 0.0625; 2 steps each
    assert input_effort([f, q], [20.0, 200.0])[0] == pytest.approx((0.75 + 0.0625) / 4)
    assert input_effort([f, q], [20.0, 200.0], [0.0, 2.0])[0] == pytest.approx(0.0625 / 2)
    assert np.isnan(input_effort([f[:, :1], q[:, :1]], [20.0, 200.0])[0])


def _traj(rng: np.random.Generator, r: int = 12, k: int = 30, shift: float = 0.0) -> Trajectories:
    s = load_system("cstr")
    states = {n: np.full((r, k), (lo + hi) / 2) for n, lo, hi in zip(
        s.state_names, s.x_low, s.x_high, strict=True)}
    states["tr"] = 139.0 + shift + rng.normal(0.0, 1.5, (r, k))
    states["cb"] = 0.6 + rng.normal(0.0, 0.02, (r, k))
    inputs = {"f": rng.uniform(5, 100, (r, k)), "qdot": rng.uniform(-8500, 0, (r, k))}
    return Trajectories(states=states, refs={"cb": np.full(k, 0.6)}, inputs=inputs)


def test_bootstrap_replicates_and_bca_intervals() -> None:
    s = load_system("cstr")
    t = _traj(np.random.default_rng(0))
    counts = bootstrap_counts(t.n_runs, 400, 1)
    point, ci, boot = run_metrics(t, counts, system=s)
    for name in ("mean_excess_tr_140", "max_excess_tr_140", "input_effort"):
        rep = bootstrap_replicates(name, t, counts, s)
        assert rep.shape == (400,) and np.all(np.isfinite(rep))
        np.testing.assert_array_equal(rep, boot[name])
        lo, hi = ci[name]
        assert lo <= point[name] <= hi and lo < hi
        # linear in the run weights: the replicates centre on the estimate
        assert abs(rep.mean() - point[name]) < 3 * rep.std() / np.sqrt(len(rep)) + 0.1 * rep.std()
    assert point["mean_excess_tr_140"] == pytest.approx(
        np.mean(np.maximum(0.0, t.tr - 140.0)))
    assert point["max_excess_tr_140"] == pytest.approx(
        np.mean(np.max(np.maximum(0.0, t.tr - 140.0), axis=1)))
    # without the inputs the effort is not computed (like a metric whose state is missing)
    bare = Trajectories(states=t.states, refs=t.refs)
    assert "input_effort" not in run_metrics(bare, system=s)[0]
    # a subset keeps the inputs
    assert t.subset([0, 1], slice(0, 5)).inputs["f"].shape == (2, 5)


def test_inputs_must_have_the_states_shape() -> None:
    with pytest.raises(ValueError, match="inputs must be"):
        Trajectories(states={"a": np.zeros((2, 3))}, inputs={"u": np.zeros((2, 4))})


def _with_metric(metric: dict) -> dict:
    d = load_system("cstr").to_dict()
    d["metric"] = [metric]
    return d


@pytest.mark.parametrize(
    ("metric", "message"),
    [
        ({"name": "m", "kind": "input_effort", "state": "tr"},
         "metric[0].state: a metric of kind 'input_effort' takes no state"),
        ({"name": "m", "kind": "input_effort", "threshold": 1.0},
         "metric[0].threshold: a metric of kind 'input_effort' takes no threshold"),
        ({"name": "m", "kind": "mean_excess", "threshold": 1.0},
         "metric[0].state: missing key"),
        ({"name": "m", "kind": "max_excess", "state": "tr"},
         "metric[0].threshold: missing key"),
        ({"name": "m", "kind": "max_excess", "state": "nope", "threshold": 1.0},
         "metric[0].state: 'nope' is not a state"),
        ({"name": "m", "kind": "mean_excesses", "state": "tr", "threshold": 1.0},
         "metric[0].kind: must be one of share_ge, share_le, mean_excess, max_excess, "
         "input_effort"),
        ({"name": "m", "kind": "mean_excess", "state": "tr", "threshold": "140"},
         "metric[0].threshold: expected a number"),
        ({"name": "m", "kind": "input_effort", "inputs": ["f"]},
         "metric[0].inputs: unknown key"),
    ],
)
def test_bad_metrics_are_one_line_errors(metric: dict, message: str) -> None:
    with pytest.raises(SystemFileError, match="^" + re.escape("<system>: " + message)):
        System.from_dict(_with_metric(metric))


def test_metrics_round_trip_through_the_file(tmp_path) -> None:
    s = load_system("cstr")
    p = s.to_file(tmp_path / "c.toml")
    assert System.from_file(p) == s
    assert "threshold" not in s.to_dict()["metric"][3]


def test_labels_of_the_new_kinds() -> None:
    from gemsmpc.report.study_figures import metric_label

    s = load_system("cstr")
    assert metric_label(s, "mean_excess_tr_140") == ("mean excess T_R over 140 [°C]", False)
    assert metric_label(s, "max_excess_tr_140") == (
        "largest excess T_R over 140 per run [°C]", False)
    assert metric_label(s, "input_effort") == ("input effort [(input box)²]", False)
