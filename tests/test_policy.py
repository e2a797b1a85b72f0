"""The learned policy: Rust vs the numpy reference, saturation, guard, file checks, DAgger
resumption and the gem-policy controller in a study (docs/policy.md)."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from gemsmpc.controllers import table
from gemsmpc.controllers.policy import GUARD_PREFIX, PolicyController
from gemsmpc.errors import ModelFileError
from gemsmpc.experiments.summary import guard_statistics
from gemsmpc.models.networks import MlpSpec, build_mlp
from gemsmpc.plant.engine import VirtualEngine
from gemsmpc.policy.file import (
    JSON_NAME,
    WEIGHTS_NAME,
    PolicyFile,
    load_policy,
    logistic,
    reference_decide,
    save_policy,
)

X_MEAN = np.array([7.0, 2.8, 3.0, 7.0, 2.8])
X_SCALE = np.array([2.0, 0.5, 1.0, 1.0, 0.5])


def _box() -> tuple[np.ndarray, np.ndarray]:
    from gemsmpc.system import load_system

    s = load_system("virtual-engine")
    return s.u_low.copy(), s.u_high.copy()


def random_policy(k: int = 3, seed: int = 0, scale: float = 1.0,
                  max_distance: float = 2.0, max_disagreement: float = 0.2) -> PolicyFile:
    """A policy with random (torch default init, scaled) members; anchors from N(0, 1)."""
    torch.manual_seed(seed)
    members = []
    for _ in range(k):
        spec = MlpSpec.from_torch(build_mlp([5, 16, 16, 3], "tanh"))
        members.append(MlpSpec(tuple(scale * w for w in spec.weights), spec.biases,
                               spec.activations))
    rng = np.random.default_rng(seed)
    lo, hi = _box()
    return PolicyFile(tuple(members), X_MEAN, X_SCALE, lo, hi, rng.standard_normal((300, 5)),
                      max_distance, max_disagreement)


def test_rust_policy_equals_numpy_reference():
    p = random_policy(k=4, scale=3.0)
    rng = np.random.default_rng(1)
    f = X_MEAN + X_SCALE * rng.standard_normal((500, 5)) * np.array([1, 1, 1, 0, 1])
    f = np.vstack([f, X_MEAN + 50 * rng.standard_normal((50, 5))])
    u, d, a = p.to_core().decide_batch(f)
    ur, dr, ar = reference_decide(p, f)
    np.testing.assert_allclose(u, ur, rtol=0, atol=1e-12)
    np.testing.assert_allclose(d, dr, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(a, ar, rtol=0, atol=1e-12)
    # the single-decision path (the controller's) gives the batch's numbers
    out, g = np.empty(3), np.empty(2)
    core = p.to_core()
    for i in (0, 7, 520):
        inside = core.decide_into(np.ascontiguousarray(f[i]), out, g)
        np.testing.assert_allclose(out, u[i], rtol=0, atol=1e-12)
        assert inside == bool(d[i] <= p.max_distance and a[i] <= p.max_disagreement)


def test_saturation_holds_for_any_input():
    lo, hi = _box()
    p = random_policy(k=3, scale=50.0)  # large weights: outputs far into the tails
    rng = np.random.default_rng(2)
    f = np.vstack([
        rng.standard_normal((200, 5)) * 10.0 ** rng.integers(-3, 300, size=(200, 1)),
        np.full((1, 5), 1e308), np.full((1, 5), -1e308), np.zeros((1, 5)),
    ])
    u, d, _ = p.to_core().decide_batch(f)
    assert np.all(np.isfinite(u))
    assert np.all(u >= lo) and np.all(u <= hi)
    ur, _, _ = reference_decide(p, f)
    assert np.all(ur >= lo) and np.all(ur <= hi)
    assert logistic(np.array([-1e308]))[0] == 0.0 and logistic(np.array([1e308]))[0] == 1.0


def test_guard_triggers_far_outside_the_training_region_and_counts(tmp_path: Path):
    lo, hi = _box()
    p = random_policy(max_distance=1.5, max_disagreement=1.0)
    save_policy(p, tmp_path)
    ctrl = PolicyController(tmp_path, fallback="safe")
    near = X_MEAN + X_SCALE * p.anchors[0]  # exactly on an anchor
    sol = ctrl.solve(near[:3], near[3:].copy())
    assert sol.status == "policy" and sol.distance == pytest.approx(0.0, abs=1e-12)
    assert np.all(sol.u0 >= lo) and np.all(sol.u0 <= hi)
    far = X_MEAN + X_SCALE * 30.0  # 30 standard deviations in every feature
    sol = ctrl.solve(far[:3], far[3:].copy())
    assert sol.status.startswith(GUARD_PREFIX) and sol.distance > 1.5
    np.testing.assert_array_equal(sol.u0, VirtualEngine.SAFE_INPUT)
    assert ctrl.guard_count == 1
    # disagreement alone: identical anchors, a disagreement threshold of 0
    q = PolicyFile(p.members, p.feat_mean, p.feat_scale, lo, hi, p.anchors, np.inf, 0.0)
    _, _, a = q.to_core().decide_batch(near[None, :])
    assert a[0] > 0.0  # random members disagree: the guard would fire


def _corrupt(tmp: Path, name: str, fn) -> None:  # type: ignore[no-untyped-def]
    path = tmp / name
    path.write_bytes(fn(path.read_bytes()))


def test_corrupt_policy_files_fail_with_clear_errors(tmp_path: Path):
    p = random_policy()
    save_policy(p, tmp_path / "ok")
    q = load_policy(tmp_path / "ok")
    np.testing.assert_array_equal(q.anchors, p.anchors)
    for a, b in zip(q.members, p.members, strict=True):
        for wa, wb in zip(a.weights, b.weights, strict=True):
            np.testing.assert_array_equal(wa, wb)

    def fresh(name: str) -> Path:
        d = tmp_path / name
        save_policy(p, d)
        return d

    d = fresh("flipped")
    _corrupt(d, WEIGHTS_NAME, lambda b: b[:-40] + bytes(40))
    with pytest.raises(ModelFileError, match="SHA-256 differs"):
        load_policy(d)
    d = fresh("version")
    doc = json.loads((d / JSON_NAME).read_text())
    doc["format_version"] = 99
    (d / JSON_NAME).write_text(json.dumps(doc))
    with pytest.raises(ModelFileError, match="format_version 99"):
        load_policy(d)
    d = fresh("notjson")
    (d / JSON_NAME).write_text("{")
    with pytest.raises(ModelFileError, match="not valid JSON"):
        load_policy(d)
    # a consistent checksum but a header that claims a huge array: refused on the header
    d = fresh("shape")
    buf = io.BytesIO()
    with np.load(d / WEIGHTS_NAME) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["anchors"] = np.zeros((3, 5))
    np.savez(buf, **arrays)
    (d / WEIGHTS_NAME).write_bytes(buf.getvalue())
    from gemsmpc.fileio import sha256_bytes

    doc = json.loads((d / JSON_NAME).read_text())
    doc["weights"]["sha256"] = sha256_bytes(buf.getvalue())
    (d / JSON_NAME).write_text(json.dumps(doc))
    with pytest.raises(ModelFileError, match="anchors has shape"):
        load_policy(d)
    d = fresh("pickle")
    with zipfile.ZipFile(d / WEIGHTS_NAME, "a") as zf:
        zf.writestr("evil.pkl", b"\x80\x04N.")
    doc = json.loads((d / JSON_NAME).read_text())
    doc["weights"]["sha256"] = sha256_bytes((d / WEIGHTS_NAME).read_bytes())
    (d / JSON_NAME).write_text(json.dumps(doc))
    with pytest.raises(ModelFileError, match="not an array"):
        load_policy(d)
    with pytest.raises(ModelFileError, match="does not exist"):
        load_policy(tmp_path / "nothing")


def test_controller_table_entry_and_options(tmp_path: Path):
    save_policy(random_policy(), tmp_path)
    assert "gem-policy" in table.NAMES and "gem-policy" not in table.PAPER
    with pytest.raises(ValueError, match="needs the policy directory"):
        table.check_config({"gem-policy": {}}, ["gem-policy"])
    with pytest.raises(ValueError, match="policy_sha256 differs"):
        table.check_config({"gem-policy": {"policy": str(tmp_path), "policy_sha256": "0"}},
                           ["gem-policy"])
    with pytest.raises(ValueError, match="fallback"):
        table.check_config({"gem-policy": {"policy": str(tmp_path), "fallback": "x"}},
                           ["gem-policy"])
    table.check_config({"gem-policy": {"policy": str(tmp_path), "fallback": "safe"}},
                       ["gem-policy"])
    from gemsmpc.commands.study import with_policy

    with pytest.raises(ValueError, match="add gem-policy"):
        with_policy({}, ("gem",), tmp_path)


def test_guard_statistics_count_hand_overs_and_time_own_decisions():
    st = np.array(["policy", "guard: exact GEM-SMPC (Solve_Succeeded)", "policy"], dtype=object)
    t = np.array([1e-5, 0.1, 3e-5])
    g = guard_statistics(st, t)
    assert g["guard_fallbacks"] == 1
    assert g["solve_time_s_policy"]["decisions"] == 2
    assert g["solve_time_s_policy"]["median"] == pytest.approx(2e-5)
    assert guard_statistics(np.array(["Solve_Succeeded"], dtype=object), t[:1]) == {
        "guard_fallbacks": 0
    }


def test_dagger_resumes_and_gem_policy_runs_in_a_study(tmp_path: Path):
    """End to end on the tiny test models: DAgger (2 rounds × 2 rollouts × 3 cycles), a
    rerun that computes nothing and refits to the same policy, then a study of gem and
    gem-policy on the same runs."""
    from gemsmpc.experiments.dagger import PolicySettings, train_policy
    from gemsmpc.experiments.protocol import StudySettings
    from gemsmpc.experiments.runner import run_study
    from gemsmpc.experiments.summary import summarize
    from gemsmpc.models.io import save_models
    from gemsmpc.policy.file import policy_sha256
    from tinymodels import tiny_models

    models = tmp_path / "models"
    save_models(tiny_models(), models)
    s = PolicySettings(rounds=2, rollouts=2, cycles=3, members=2, steps=20, anchors=8)
    first = train_policy(models, tmp_path / "pol", s, workers=1, progress=False)
    assert first.computed == 4 and first.skipped == 0
    assert first.report["exact_solves"] == 12
    assert first.report["labelled_states"] + first.report["exact_solves_failed"] == 12
    again = train_policy(models, tmp_path / "pol", s, workers=1, progress=False)
    assert again.computed == 0 and again.skipped == 4
    for a, b in zip(first.policy.members, again.policy.members, strict=True):
        for wa, wb in zip(a.weights, b.weights, strict=True):
            np.testing.assert_array_equal(wa, wb)
    # an interrupted round: a lost rollout file is recomputed alone, to the same numbers
    lost = tmp_path / "pol" / "rollouts" / "round_01" / "rollout_001.npz"
    before = np.load(lost)["label"].copy()
    lost.unlink()
    third = train_policy(models, tmp_path / "pol", s, workers=1, progress=False)
    assert third.computed == 1 and third.skipped == 3
    np.testing.assert_array_equal(np.load(lost)["label"], before)
    with pytest.raises(ValueError, match="other settings"):
        train_policy(models, tmp_path / "pol", PolicySettings(rounds=3, rollouts=2, cycles=3),
                     workers=1, progress=False)
    pol = tmp_path / "pol"
    cfg = {"gem-policy": {"policy": str(pol), "policy_sha256": policy_sha256(pol)}}
    st = StudySettings(controllers=("gem", "gem-policy"), runs=2, cycles=4,
                       controller_config=cfg)
    run_study(st, tmp_path / "study", models_dir=models, workers=1, progress=False)
    summary = summarize(tmp_path / "study", n_boot=50)
    e = summary["controllers"]["gem-policy"]
    t = e["solve_time_s_policy"]
    assert e["guard_fallbacks"] + t["decisions"] == 8
    assert "paired_difference_vs_gem" in e


def test_map_tasks_runs_on_every_executor():
    """The executors `gemsmpc policy` shares with the study: in process, a spawn pool, Dask."""
    import math

    from gemsmpc.experiments.runner import map_tasks

    tasks = [1.0, 4.0, 9.0]
    assert sorted(map_tasks(math.sqrt, tasks, workers=1)) == [1.0, 2.0, 3.0]
    assert sorted(map_tasks(math.sqrt, tasks, workers=2)) == [1.0, 2.0, 3.0]
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        got = sorted(map_tasks(math.sqrt, tasks, scheduler=cluster.scheduler_address))
    assert got == [1.0, 2.0, 3.0]


def test_rollout_references_from_the_system() -> None:
    """DAgger's rollout references: the system's schedule (even rollouts), randomised steps
    of the varying tracked state inside its widened schedule range, the others held (odd)."""
    from gemsmpc.experiments.dagger import (
        PolicySettings,
        rollout_noise,
        rollout_reference,
        step_ranges,
    )
    from gemsmpc.experiments.protocol import StudySettings
    from gemsmpc.system import load_system

    engine = load_system(None)
    tank = load_system(str(Path(__file__).parent / "plants" / "tank.toml"))
    s = PolicySettings(cycles=90, segment_range=(5, 10))
    r = step_ranges(s, engine)
    assert list(r) == [1]  # IMEP varies, CA50 not
    # The package pads the schedule's range by 0.05 (hi - lo), written out here as 0.085: two
    # roundings of one number (the pads are an ulp apart; the bounds happen to round alike),
    # so the bounds to a few ulps of their magnitude.
    assert r[1] == pytest.approx((2.2 - 0.085, 3.9 + 0.085), rel=4 * np.finfo(float).eps, abs=0)
    even = rollout_reference(s, 0, 0, engine)
    np.testing.assert_array_equal(
        even, StudySettings(controllers=("gem",), cycles=90, system=engine).reference())
    odd = rollout_reference(s, 0, 1, engine)
    assert odd.shape == (90, 2) and np.all(odd[:, 0] == 7.0)
    assert np.all((odd[:, 1] >= 2.115) & (odd[:, 1] <= 3.985)) and np.unique(odd[:, 1]).size > 5
    np.testing.assert_array_equal(odd, rollout_reference(s, 0, 1, engine))  # seeded
    t = rollout_reference(s, 1, 3, tank)
    lo, hi = step_ranges(s, tank)[0]
    assert t.shape == (90, 1) and lo == pytest.approx(339.75) and hi == pytest.approx(345.25)
    assert np.all((t >= lo) & (t <= hi))
    assert rollout_noise(s, 0, 1, tank.noise_dim).shape == (90, 1)
    assert step_ranges(PolicySettings(step_range=(341.0, 346.0)), tank) == {0: (341.0, 346.0)}
    with pytest.raises(ValueError, match="step_range: need finite low < high"):
        PolicySettings(step_range=(3.0, 2.0))


def test_the_policy_of_another_system_is_named_from_it() -> None:
    """Features and outputs of a policy of the tank (2 states, T tracked, 1 input) are its
    names and units, as the engine's are its own. A fit at the
    tank's dimensions builds its policy file (with the engine's default names it was
    refused: 5 names for a network of 3 inputs)."""
    from gemsmpc.experiments.dagger import PolicySettings, fit_policy, policy_names
    from gemsmpc.system import load_system

    tank = load_system(Path(__file__).parent / "plants" / "tank.toml")
    assert policy_names(tank) == (("h [m]", "T [K]", "ref_T [K]"), ("F [m3/min]",))
    assert policy_names(None) == (
        ("ca50 [degCA]", "imep [bar]", "dpmax [bar/degCA]", "ref_ca50 [degCA]", "ref_imep [bar]"),
        ("nvo [degCA]", "tf [ms]", "tw [ms]"))
    rng = np.random.default_rng(0)
    feats = np.column_stack([rng.uniform(0.5, 2.0, 40), rng.uniform(340, 346, 40),
                             rng.uniform(340, 346, 40)])
    labels = rng.uniform(0.2, 0.8, (40, 1))
    s = PolicySettings(members=1, steps=2, hidden=(4,), anchors=8)
    p, _ = fit_policy(feats, labels, s, tank.u_low, tank.u_high, 0, system=tank)
    assert (p.n_in, p.n_u) == (3, 1) and p.features == policy_names(tank)[0]
    with pytest.raises(ValueError, match="features/outputs names do not match"):
        fit_policy(feats, labels, s, tank.u_low, tank.u_high, 0)  # the engine's names
