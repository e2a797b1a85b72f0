"""Evaluation statistics on known distributions, and the evaluation on a tiny model set."""

from __future__ import annotations

import math

import numpy as np
import pytest
from gemsmpc.models import train_models
from gemsmpc.models.evaluation import (
    EvaluationConfig,
    done_criterion,
    energy_distance,
    evaluate_models,
    format_table,
    kernel_and_energy,
    mmd2,
    mmd_permutation_test,
    moments,
)
from models_fixtures import fast_config, tiny_dataset
from scipy import stats


def test_moments_of_known_laws():
    rng = np.random.default_rng(0)
    n = 400_000
    z = rng.standard_normal((n, 2))
    s = np.column_stack([rng.exponential(2.0, n), 0.6 * z[:, 0] + 0.8 * z[:, 1]])
    s[:, 0] += 3.0
    m = moments(np.column_stack([s[:, 0], z[:, 0]]))
    assert m["mean"][0] == pytest.approx(5.0, abs=0.02)
    assert m["std"][0] == pytest.approx(2.0, abs=0.02)
    assert m["skewness"][0] == pytest.approx(2.0, abs=0.05)   # exponential: 2
    assert m["kurtosis"][0] == pytest.approx(6.0, abs=0.4)    # excess kurtosis: 6
    assert m["kurtosis"][1] == pytest.approx(0.0, abs=0.03)
    c = moments(np.column_stack([z[:, 0], s[:, 1]]))
    assert c["corr"] == pytest.approx(0.6, abs=0.01)
    ref = stats.describe(s)
    mm = moments(s)
    np.testing.assert_allclose(mm["skewness"], ref.skewness, rtol=1e-10)
    np.testing.assert_allclose(mm["kurtosis"], ref.kurtosis, rtol=1e-10)


def test_mmd_brute_force_and_identical_sets():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(300, 2)), rng.normal(0.2, 1.3, size=(250, 2))
    h = 0.8

    def k(p, q):
        return np.exp(-((p[:, None] - q[None]) ** 2).sum(-1) / (2 * h * h))

    ref = ((k(a, a).sum() - 300) / (300 * 299) + (k(b, b).sum() - 250) / (250 * 249)
           - 2 * k(a, b).mean())
    assert mmd2(a, b, h) == pytest.approx(ref, abs=1e-12)
    d = lambda p, q: np.sqrt(((p[:, None] - q[None]) ** 2).sum(-1))  # noqa: E731
    eref = 2 * d(a, b).mean() - d(a, a).sum() / (300 * 299) - d(b, b).sum() / (250 * 249)
    assert energy_distance(a, b) == pytest.approx(eref, abs=1e-10)
    # identical sets: the U-statistic is -2(mean off-diagonal kernel)/n ≈ 0
    assert abs(mmd2(a, a, h)) < 5e-3
    # two independent samples of one law: MMD² ≈ 0, not rejected
    x, y = rng.normal(size=(2000, 2)), rng.normal(size=(2000, 2))
    assert abs(mmd2(x, y, 1.0)) < 2e-3
    _, p = mmd_permutation_test(x[:500], y[:500], 1.0, 200, rng)
    assert p > 0.01


def test_shifted_normals_are_detected_and_energy_matches_closed_form():
    rng = np.random.default_rng(0)
    n, mu = 10_000, 0.7
    a = rng.standard_normal((n, 1))
    b = rng.standard_normal((n, 1)) + mu
    # 1-D closed form: X − Y ~ N(−μ, 2) and X − X' ~ N(0, 2)
    s = math.sqrt(2.0)
    e_xy = s * math.sqrt(2 / math.pi) * math.exp(-mu**2 / (2 * s * s)) + mu * (
        1 - 2 * stats.norm.cdf(-mu / s))
    e_xx = s * math.sqrt(2 / math.pi)
    expected = 2 * e_xy - 2 * e_xx
    mmd_h1, energy = kernel_and_energy(a, b, 1.0)
    assert energy == pytest.approx(expected, abs=0.015)  # ~2 sampling std at n = 10k
    # scipy's energy_distance is the square root of the V-statistic version
    assert math.sqrt(max(energy, 0)) == pytest.approx(
        stats.energy_distance(a[:, 0], b[:, 0]), rel=0.02)
    # closed-form Gaussian-kernel MMD² of N(0,1) vs N(μ,1), bandwidth h = 1, 1-D
    exx = 1.0 / math.sqrt(3.0)
    exy = exx * math.exp(-mu**2 / 6.0)
    assert mmd_h1 == pytest.approx(2 * exx - 2 * exy, abs=0.005)
    m, p = mmd_permutation_test(a[:800], b[:800], 1.0, 100, rng)
    assert m > 0.02 and p == pytest.approx(1 / 101)


def test_permutation_statistic_equals_direct_estimate():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(120, 2)), rng.normal(0.1, 1.0, size=(90, 2))
    m, p = mmd_permutation_test(a, b, 0.7, 50, 0)
    assert m == pytest.approx(mmd2(a, b, 0.7), abs=1e-12)
    assert 0 < p <= 1


def test_statistics_validate_input():
    with pytest.raises(ValueError, match="non-finite"):
        mmd2(np.array([[0.0, np.nan], [1, 1]]), np.zeros((3, 2)), 1.0)
    with pytest.raises(ValueError, match="different dimension"):
        mmd2(np.zeros((3, 2)), np.zeros((3, 1)), 1.0)
    with pytest.raises(ValueError, match="n >= 2"):
        moments(np.zeros((1, 2)))


class _GaussEngine:
    """An engine with a known Gaussian residual law, for evaluate_models."""

    def f(self, x, u):
        return np.asarray(x, dtype=float) * 0.9

    def residual(self, x, w):
        x = np.asarray(x, dtype=float)
        w = np.asarray(w, dtype=float)
        return np.stack([1.5 * w[..., 0], 0.05 * w[..., 1] - 0.02 * w[..., 0]], -1) + 0 * x[..., :2]

    def stress(self, x):
        return np.zeros(np.asarray(x).shape[:-1])


def test_evaluate_models_structure_and_determinism(tmp_path):
    ds = tiny_dataset(tmp_path / "data")
    m = train_models(ds, fast_config(seed=1))
    cfg = EvaluationConfig(n_samples=600, n_kernel=300, n_perm_subsample=150,
                           n_permutations=20, points=((7.0, 3.0), (2.0, 2.2), (5.0, 3.0)))
    ev = evaluate_models(m, ds, _GaussEngine(), cfg)
    s = ev.summary
    assert set(s["marginal"]["models"]) == {"wae-paper", "gaussian", "engine"}
    assert len(s["conditional"]) == 3
    c0 = s["conditional"][0]
    assert set(c0["models"]) == {"wae-paper", "gaussian", "truth_resample"}
    assert c0["truth"]["std"][0] == pytest.approx(1.5, rel=0.1)
    # a second draw of the truth is close to the truth in every statistic
    tr = c0["models"]["truth_resample"]
    assert abs(tr["mmd2"]) < 0.01 and tr["std_ratio"][0] == pytest.approx(1.0, abs=0.1)
    for key in ("mmd2", "mmd2_p_value", "energy_distance", "skewness", "kurtosis", "corr"):
        assert key in c0["models"]["wae-paper"]
    assert s["prediction"]["noise_floor_rmse"]["CA50"] > 0
    assert ev.samples["conditional"][0]["wae-paper"].shape == (600, 2)
    assert "done criterion" in format_table(s)
    again = evaluate_models(m, ds, _GaussEngine(), cfg).summary
    assert again == s


def test_done_criterion_logic():
    def entry(std_model, corr_model):
        return [{"state": [7.0, 3.0], "truth": {"std": [1.6, 0.07], "corr": -0.5},
                 "models": {"wae": {"std": [std_model, 0.1], "corr": corr_model},
                            "gaussian": {"std": [2.5, 0.1], "corr": -0.7}}}]

    d = done_criterion(entry(1.85, -0.4))
    assert d["wae"]["passed"] and not d["gaussian"]["passed"]
    assert not done_criterion(entry(1.95, -0.4))["wae"]["passed"]
    assert not done_criterion(entry(1.7, 0.1))["wae"]["passed"]
    assert done_criterion([])["available"] is False


def test_model_draws_are_sample_through_the_rust_decoder(tmp_path):
    """The evaluation's draws (`draw_model`, the OCP decoder in Rust) are `sample`'s to
    rounding, from the same latent draws: the generator is left where `sample` leaves it,
    in one chunk and across chunks (the lobe shares' 200,000-draw chunks)."""
    from gemsmpc.models import evaluation_draws as ev

    ds = tiny_dataset(tmp_path / "data")
    m = train_models(ds, fast_config(seed=1))
    for mdl in (m.uncertainty, m.gaussian):
        norm = mdl.normalisation
        assert (norm.n_r, norm.n_x) == (2, 3)
        # a residual state (n_r,) and a whole state (n_x,)
        for xc in (np.array([7.0, 3.0]), np.array([7.0, 3.0, 40.0])):
            r1, r2 = np.random.default_rng(3), np.random.default_rng(3)
            ref = mdl.sample(xc, 2_000, r1)
            got = ev.draw_model(mdl, xc, 2_000, r2, {})()
            assert got.shape == ref.shape == (2_000, mdl.normalisation.n_r)
            np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
            assert r1.standard_normal() == r2.standard_normal()
    cores: dict[int, object] = {}
    r1, r2 = np.random.default_rng(4), np.random.default_rng(4)
    xc = np.array([7.0, 3.0])
    old = ev.CHUNK
    try:
        ev.CHUNK = 700  # three chunks of draws
        got = ev.draw_model(m.uncertainty, xc, 2_000, r2, cores)()
    finally:
        ev.CHUNK = old
    ref = m.uncertainty.sample(xc, 2_000, r1)
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
    assert r1.standard_normal() == r2.standard_normal()
    with pytest.raises(ValueError, match="sample: x must be"):
        ev.draw_model(m.uncertainty, np.zeros(5), 10, r1, cores)


def test_threads_change_no_bit_of_the_evaluation(tmp_path, monkeypatch):
    """The conditional states' work on 2 or 3 threads (`evaluation_draws.Tasks`) gives the
    summary and the figure samples of the inline run, bit for bit: every draw is taken in the
    inline order. With the lobe shares on 1,500 draws in chunks of 700 and a p-value state."""
    from gemsmpc.models import evaluation_draws

    monkeypatch.setattr(evaluation_draws, "CHUNK", 700)
    ds = tiny_dataset(tmp_path / "data")
    m = train_models(ds, fast_config(seed=1))
    cfg = EvaluationConfig(n_samples=600, n_kernel=300, n_perm_subsample=150,
                           n_permutations=20, points=((7.0, 3.0), (2.0, 2.2), (5.0, 3.0)),
                           p_value_points=((7.0, 3.0),), n_lobe_samples=1_500,
                           lobe_min_share=0.0)
    one = evaluate_models(m, ds, _GaussEngine(), cfg, workers=1)
    cond = one.summary["conditional"]
    assert [e["n_lobe_samples"] for e in cond] == [1_500] * 3
    assert cond[0]["models"]["wae-paper"]["mmd2_p_value"] is not None
    assert cond[1]["models"]["wae-paper"]["mmd2_p_value"] is None
    for w in (2, 3):
        other = evaluate_models(m, ds, _GaussEngine(), cfg, workers=w)
        assert other.summary == one.summary
        for a, b in zip(one.samples["conditional"], other.samples["conditional"], strict=True):
            assert a.keys() == b.keys()
            assert all(np.array_equal(a[k], b[k]) for k in a)
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="evaluation workers"):
            evaluate_models(m, ds, _GaussEngine(), cfg, workers=bad)
