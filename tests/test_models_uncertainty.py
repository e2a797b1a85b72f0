"""The uncertainty-model interface: every registered type round-trips through the files,
gives the OCP the decoder it samples with, and fails clearly; the energy score and the
truth ceiling checked against independent computations."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from gemsmpc.cli import main
from gemsmpc.models import (
    ModelFileError,
    TrainConfig,
    WaeConfig,
    load_models,
    save_models,
    train_models,
)
from gemsmpc.models import engine_fidelity as fidelity
from gemsmpc.models.energy import (
    EnergyConfig,
    energy_score,
    mean_square_estimate,
    state_weights,
)
from gemsmpc.models.io import JSON_NAME
from gemsmpc.models.truth import TruthConfig, train_truth
from gemsmpc.models.uncertainty import (
    REGISTRY,
    TrainingData,
    UncertaintyModel,
    get_type,
    kinds,
)
from gemsmpc.plant.engine import VirtualEngine
from models_fixtures import fast_type_config, tiny_dataset, write_tiny_dataset

KINDS = ("energy", "wae", "wae-paper", "truth")


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return tiny_dataset(tmp_path_factory.mktemp("unc") / "data")


@pytest.fixture(scope="module", params=KINDS)
def saved(request, ds, tmp_path_factory):
    m = train_models(ds, fast_type_config(request.param, seed=1))
    d = tmp_path_factory.mktemp(f"unc_{request.param}") / "m"
    save_models(m, d)
    return request.param, m, d


def test_registry():
    assert kinds() == KINDS == tuple(REGISTRY)
    for k in KINDS:
        t = get_type(k)
        assert t.name == k
        t.check_config(t.default_config())
    assert get_type("truth").bench_only and "simulated plants only" in get_type("truth").label
    with pytest.raises(ValueError, match="unknown uncertainty type 'vae'.*energy"):
        get_type("vae")
    with pytest.raises(ValueError, match="latent_mmd='joint'.*'wae-paper'"):
        get_type("wae").check_config(WaeConfig())
    with pytest.raises(ValueError, match="needs an EnergyConfig"):
        get_type("energy").check_config(WaeConfig())


def test_train_config_validation():
    assert TrainConfig().uncertainty == "energy"
    assert TrainConfig(uncertainty="wae").resolved_uncertainty_config().latent_mmd == "joint"
    with pytest.raises(ValueError, match="TrainConfig.wae is set"):
        TrainConfig(wae=WaeConfig(epochs=3))  # energy by default
    with pytest.raises(ValueError, match="latent_mmd"):
        TrainConfig(uncertainty="wae", wae=WaeConfig(epochs=3))
    with pytest.raises(ValueError, match="unknown uncertainty type"):
        TrainConfig(uncertainty="nope")


def test_round_trip_same_samples(saved):
    kind, m, d = saved
    doc = json.loads((d / JSON_NAME).read_text())
    assert doc["format_version"] == 2 and doc["uncertainty"]["type"] == kind
    m2 = load_models(d)
    assert m2.uncertainty.kind == m.uncertainty.kind == kind
    assert isinstance(m2.uncertainty, UncertaintyModel)
    assert type(m2.uncertainty) is type(m.uncertainty)
    assert m2.uncertainty.config == m.uncertainty.config
    for xs in (np.array([7.0, 3.0]), np.array([2.0, 2.2, 1.0])):
        np.testing.assert_array_equal(m2.uncertainty.sample(xs, 200, seed=5),
                                      m.uncertainty.sample(xs, 200, seed=5))
    states = np.tile([[6.0, 2.8], [10.0, 3.5]], (30, 1))
    np.testing.assert_array_equal(m2.uncertainty.generate(states, 3),
                                  m.uncertainty.generate(states, 3))
    # saving a loaded set gives the same weights file
    save_models(m2, d.parent / "again")
    assert (d.parent / "again" / "weights.npz").read_bytes() == (d / "weights.npz").read_bytes()


def test_ocp_decoder_equals_sampler(saved):
    """The Rust decoder the OCP gets reproduces the Python sampler (normalised units)."""
    _, m, _ = saved
    ocp = m.ocp_networks()
    n = m.normalisation
    rng = np.random.default_rng(0)
    w = rng.standard_normal((400, m.uncertainty.latent_dim)) * 1.5
    x = np.column_stack([rng.uniform(1, 13, 400), rng.uniform(2.0, 4.2, 400)])
    inp = np.ascontiguousarray(np.concatenate([w, n.x_to_n(x)], 1))
    rust = np.asarray(ocp.decoder.forward(inp))
    ref = n.residual_to_n(m.uncertainty.decode(w, x))
    np.testing.assert_allclose(rust, ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ocp.decoder_spec.forward(inp), ref, rtol=0, atol=1e-12)
    # and sample() is decode() of standard-normal draws with the same generator
    s = m.uncertainty.sample(np.array([7.0, 3.0]), 50, seed=9)
    w9 = np.random.default_rng(9).standard_normal((50, m.uncertainty.latent_dim))
    np.testing.assert_array_equal(s, m.uncertainty.decode(w9, np.array([7.0, 3.0])))


def test_gaussian_fits_the_protocol(saved):
    _, m, _ = saved
    g = m.gaussian
    assert isinstance(g, UncertaintyModel) and g.kind == "gaussian"
    n = m.normalisation
    w = np.random.default_rng(1).standard_normal((20, 2))
    x = np.tile([5.0, 2.7], (20, 1))
    dec = g.ocp_decoder()
    np.testing.assert_allclose(n.residual_from_n(dec.forward(np.concatenate([w, n.x_to_n(x)], 1))),
                               g.decode(w, x), atol=1e-12)


def test_version_1_file_loads_as_wae(saved, tmp_path):
    """A version-1 file (no `uncertainty` section) is a WAE: it loads as wae / wae-paper from
    its WAE config; written from another type it is refused (it has no WAE section)."""
    kind, m, d = saved
    v1 = tmp_path / "v1"
    shutil.copytree(d, v1)
    doc = json.loads((v1 / JSON_NAME).read_text())
    del doc["uncertainty"]
    doc["format_version"] = 1
    (v1 / JSON_NAME).write_text(json.dumps(doc))
    if kind not in ("wae", "wae-paper"):
        with pytest.raises(ModelFileError, match="version 1 files hold a WAE"):
            load_models(v1)
        return
    m1 = load_models(v1)
    assert m1.uncertainty.kind == kind and m1.info["loaded_from_format_version"] == 1
    np.testing.assert_array_equal(m1.uncertainty.sample(np.array([7.0, 3.0]), 30, seed=1),
                                  m.uncertainty.sample(np.array([7.0, 3.0]), 30, seed=1))


def test_old_and_unknown_versions_fail_naming_the_version(saved, tmp_path):
    kind, _, d = saved
    bad = tmp_path / "bad"
    shutil.copytree(d, bad)
    doc = json.loads((bad / JSON_NAME).read_text())
    (bad / JSON_NAME).write_text(json.dumps({**doc, "format_version": 0}))
    with pytest.raises(ModelFileError, match="format_version 0 not supported"):
        load_models(bad)
    v1 = {k: v for k, v in doc.items() if k != "uncertainty"}
    (bad / JSON_NAME).write_text(json.dumps({**v1, "format_version": 1}))
    if kind in ("energy", "truth"):  # no WAE section: not a version-1 file
        with pytest.raises(ModelFileError, match="format_version 1 file: missing 'wae'"):
            load_models(bad)
    (bad / JSON_NAME).write_text(json.dumps({**doc, "format_version": 1}))
    with pytest.raises(ModelFileError, match="format_version 1 file with an 'uncertainty'"):
        load_models(bad)
    doc2 = json.loads(json.dumps(doc))
    doc2["uncertainty"]["type"] = "vae"
    (bad / JSON_NAME).write_text(json.dumps(doc2))
    with pytest.raises(ModelFileError, match="uncertainty.type 'vae' unknown"):
        load_models(bad)


def test_type_and_config_must_agree(saved, tmp_path):
    kind, _, d = saved
    bad = tmp_path / "bad"
    shutil.copytree(d, bad)
    doc = json.loads((bad / JSON_NAME).read_text())
    other = {"energy": "truth", "truth": "energy", "wae": "wae-paper", "wae-paper": "wae"}[kind]
    doc["uncertainty"]["type"] = other
    (bad / JSON_NAME).write_text(json.dumps(doc))
    with pytest.raises(ModelFileError):
        load_models(bad)


# --- energy score -----------------------------------------------------------------------------


def _es_numpy(y, g, wt=None):
    m, n, _ = g.shape
    per = np.empty(n)
    for i in range(n):
        fit = np.mean([np.linalg.norm(g[j, i] - y[i]) for j in range(m)])
        spread = np.mean([np.linalg.norm(g[j, i] - g[k, i])
                          for j in range(m) for k in range(m) if j != k])
        per[i] = fit - 0.5 * spread
    return per.mean() if wt is None else (per * wt).sum() / wt.sum()


@pytest.mark.parametrize("m", [2, 3, 5])
def test_energy_score_against_numpy(m):
    rng = np.random.default_rng(m)
    y = rng.normal(size=(17, 2))
    g = rng.normal(size=(m, 17, 2)) * 1.3 + 0.2
    wt = rng.uniform(0.2, 3, 17)
    got = float(energy_score(torch.from_numpy(y), torch.from_numpy(g)))
    assert got == pytest.approx(_es_numpy(y, g), abs=1e-12)
    got_w = float(energy_score(torch.from_numpy(y), torch.from_numpy(g), torch.from_numpy(wt)))
    assert got_w == pytest.approx(_es_numpy(y, g, wt), abs=1e-12)
    # unbiased ‖E g‖² from the same draws: Σ_{j≠k} g_j·g_k / (m(m−1))
    ref = np.array([np.mean([g[j, i] @ g[k, i] for j in range(m) for k in range(m) if j != k])
                    for i in range(17)])
    np.testing.assert_allclose(mean_square_estimate(torch.from_numpy(g)).numpy(), ref,
                               atol=1e-12)
    with pytest.raises(ValueError, match="m >= 2"):
        energy_score(torch.from_numpy(y), torch.from_numpy(g[:1]))


def test_energy_score_is_proper_for_a_known_law():
    """At a fixed x the expected score is lowest for the true law (N(0, 1) here)."""
    rng = np.random.default_rng(0)
    y = torch.from_numpy(rng.standard_normal((200_000, 1)))

    def score(scale, shift):
        g = torch.from_numpy(rng.standard_normal((2, 200_000, 1)) * scale + shift)
        return float(energy_score(y, g))

    best = score(1.0, 0.0)
    assert best < score(0.8, 0.0) and best < score(1.25, 0.0) and best < score(1.0, 0.15)


def test_state_weights():
    x = np.concatenate([np.zeros((90, 2)), np.ones((10, 2))])
    w = state_weights(x, 0.5, 1.0, 100.0)
    assert w.mean() == pytest.approx(1.0)
    assert w[-1] / w[0] == pytest.approx(9.0)  # inverse cell counts
    capped = state_weights(x, 0.5, 1.0, 2.0)
    assert capped.max() / capped.min() == pytest.approx(2.0) and capped.mean() == pytest.approx(1)


def test_energy_config_validation():
    with pytest.raises(ValueError, match="samples_per_state"):
        EnergyConfig(samples_per_state=1)
    with pytest.raises(ValueError, match="dtype"):
        EnergyConfig(dtype="float16")
    assert EnergyConfig.from_dict(EnergyConfig().to_dict()) == EnergyConfig()
    assert TruthConfig.from_dict(TruthConfig().to_dict()) == TruthConfig()


# --- truth ceiling ---------------------------------------------------------------------------


def test_truth_ceiling_is_near_the_engine(ds):
    """A briefly distilled truth decoder is near the engine's r(x, w) for the same w on a
    small grid (the evaluation measures the full one against the targets)."""
    from gemsmpc.models import Normalisation
    from gemsmpc.models.training import usable_mask

    eng = VirtualEngine()
    us = usable_mask(ds) & ds.is_train
    norm = Normalisation.fit(ds.x[us], ds.u[us])
    xc = norm.x_to_n(ds.x[us, :2])
    data = TrainingData(np.zeros_like(xc), xc, norm, eng)
    cfg = TruthConfig(epochs=40, states_per_epoch=8000, batch_size=512, learning_rate=5e-3)
    model, hist = train_truth(data, cfg, seed=0)
    assert hist["epoch_mse"][-1] < hist["epoch_mse"][0]
    rng = np.random.default_rng(3)
    w = rng.standard_normal((2000, 2))
    for x in ((7.0, 3.0), (4.0, 2.6), (10.0, 3.4)):
        xs = np.tile(x, (2000, 1))
        err = model.decode(w, xs) - eng.residual(xs, w)
        rms = np.sqrt((err**2).mean(0))
        truth_std = eng.residual(xs, w).std(0)
        assert np.all(rms < 0.35 * truth_std), (x, rms, truth_std)


def test_truth_pool_evaluates_the_law_once_on_a_fixed_set(ds):
    """A law that declares TRUTH_POOL = (states, draws) is evaluated once, on (P, 1, n)
    states against (P, draws, n_w) noise, and the decoder trained on that set is near the
    law as with fresh draws; (0, 0) turns the pool off, bad pools are refused."""
    from gemsmpc.models import Normalisation
    from gemsmpc.models.training import usable_mask

    eng = VirtualEngine()

    class PooledLaw:
        TRUTH_POOL = (3000, 4)

        def __init__(self):
            self.shapes = []

        def residual(self, x, w):
            self.shapes.append((np.shape(x), np.shape(w)))
            return eng.residual(x, w)

    us = usable_mask(ds) & ds.is_train
    norm = Normalisation.fit(ds.x[us], ds.u[us])
    xc = norm.x_to_n(ds.x[us, :2])
    law = PooledLaw()
    cfg = TruthConfig(epochs=40, states_per_epoch=8000, batch_size=512, learning_rate=5e-3)
    model, hist = train_truth(TrainingData(np.zeros_like(xc), xc, norm, law), cfg, seed=0)
    assert law.shapes == [((3000, 1, 2), (3000, 4, 2))]
    assert model.config.pool == (3000, 4) and hist["epoch_mse"][-1] < hist["epoch_mse"][0]
    w = np.random.default_rng(3).standard_normal((2000, 2))
    xs = np.tile((7.0, 3.0), (2000, 1))
    err = model.decode(w, xs) - eng.residual(xs, w)
    assert np.all(np.sqrt((err**2).mean(0)) < 0.35 * eng.residual(xs, w).std(0))
    # the pool is capped at scale_states; (0, 0): fresh draws every epoch
    law2 = PooledLaw()
    train_truth(TrainingData(np.zeros_like(xc), xc, norm, law2),
                TruthConfig(epochs=1, states_per_epoch=500, scale_states=700), seed=0)
    assert law2.shapes == [((700, 1, 2), (700, 4, 2))]
    law3 = PooledLaw()
    train_truth(TrainingData(np.zeros_like(xc), xc, norm, law3),
                TruthConfig(epochs=2, states_per_epoch=500, scale_states=600, pool=(0, 0)),
                seed=0)
    assert [a for a, _ in law3.shapes] == [(600, 2), (500, 2), (500, 2)]
    for bad in ((1, 4), (10, 0), (3,)):
        with pytest.raises(ValueError, match="TruthConfig.pool"):
            TruthConfig(pool=bad)
    assert TruthConfig.from_dict(TruthConfig(pool=(10, 2)).to_dict()) == TruthConfig(pool=(10, 2))


# --- fidelity targets ------------------------------------------------------------------------


def test_fidelity_check_logic():
    def row(std0, std1, skew, lobe, mean):
        return {"std": [std0, std1], "skewness": [skew, 0.0], "p_ca50_gt_5": lobe,
                "mean": [mean, 0.0]}

    truth = row(2.0, 0.1, 1.0, 0.05, 0.0)
    entries = [{"state": [7.0, 3.0], "truth": truth, "models": {"m": row(2.1, 0.11, 1.2, 0.06,
                                                                         0.05)}},
               {"state": [2.0, 2.2], "truth": truth, "models": {"m": row(2.18, 0.1, 1.0, 0.05,
                                                                         0.0)}},
               {"state": [5.0, 2.9], "truth": truth, "models": {"m": row(9.0, 9.0, 9.0, 0.9,
                                                                         9.0)}}]  # off grid
    f = fidelity.check(entries, "m")
    assert f["n_grid_states"] == 2 and f["passed"]
    assert f["ca50_std_core"]["worst"] == pytest.approx(0.05)
    assert f["ca50_std_other"]["worst"] == pytest.approx(0.09)
    entries[0]["models"]["m"] = row(2.13, 0.1, 1.0, 0.05, 0.0)  # 6.5 % at a core state
    f = fidelity.check(entries, "m")
    assert not f["passed"] and not f["ca50_std_core"]["passed"]
    assert f["ca50_std_core"]["state"] == [7.0, 3.0]
    entries[0]["models"]["m"] = row(2.0, 0.1, 1.0, 0.07, 0.0)  # lobe × 1.4
    assert fidelity.check(entries, "m")["lobe_factor"]["worst"] == pytest.approx(1.4)
    c = fidelity.check(entries, "m", ceiling=True)
    assert not c["lobe"]["passed"] and c["std"]["worst"] == pytest.approx(0.09)
    assert len(fidelity.grid_points()) == 35
    counts = fidelity.nearest_grid_counts(np.array([[7.1, 3.05], [6.9, 2.95], [2.0, 2.0]]))
    assert counts.sum() == 3 and counts[fidelity.grid_points().index((7.0, 3.0))] == 2


# --- command line ----------------------------------------------------------------------------


@pytest.mark.parametrize("argv, message", [
    (["--uncertainty", "energy", "--latent-mmd", "joint"],
     "--latent-mmd only apply to --uncertainty wae|wae-paper, not energy"),
    (["--uncertainty", "truth", "--encoder-input", "yx"], "--encoder-input only apply"),
    (["--uncertainty", "wae-paper", "--latent-mmd", "joint"],
     "--latent-mmd joint is --uncertainty wae"),
    (["--uncertainty", "wae", "--latent-mmd", "marginal"],
     "--latent-mmd marginal is --uncertainty wae-paper"),
])
def test_cli_flag_conflicts_are_clear(tmp_path, capsys, argv, message):
    rc = main(["train", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "o"),
               "--no-progress", *argv])
    assert rc == 2
    assert message in capsys.readouterr().err  # before the data is even read


@pytest.mark.parametrize("argv", [["--uncertainty", "vae"], ["--decoder-hidden", "30,x"],
                                  ["--decoder-hidden", "0"], ["--epochs-uncertainty", "0"]])
def test_cli_bad_values_exit(tmp_path, capsys, argv):
    with pytest.raises(SystemExit):
        main(["train", "--data", str(tmp_path), *argv])
    err = capsys.readouterr().err
    assert "--uncertainty" in err or "--decoder-hidden" in err or "--epochs-uncertainty" in err


def test_cli_trains_each_type(tmp_path):
    data = write_tiny_dataset(tmp_path / "data")
    for kind in ("truth", "wae"):
        out = tmp_path / kind
        rc = main(["train", "--data", str(data), "--out", str(out), "--uncertainty", kind,
                   "--epochs-fhat", "1", "--epochs-uncertainty", "1", "--eval-samples", "200",
                   "--decoder-hidden", "8,8", "--no-plots", "--no-progress"])
        assert rc == 0
        m = load_models(out)
        assert m.uncertainty.kind == kind and m.uncertainty.decoder.sizes[1:-1] == [8, 8]
        ev = json.loads((out / "evaluation.json").read_text())
        row = "truth-ceiling" if kind == "truth" else kind
        assert ev["uncertainty_models"] == [row]
        assert ev["labels"][row].startswith("truth ceiling (simulated plants only)"
                                            if kind == "truth" else "WAE")
        assert row in ev["fidelity"] and row in ev["visit_weighted_energy"]["models"]
        grid = [e for e in ev["conditional"] if e["on_grid"]]
        assert len(grid) == 35
        assert {"p_ca50_gt_5", "energy_distance", "skewness", "corr", "mean"} <= set(
            grid[0]["models"][row])


def test_lobe_share_through_the_ocp_decoder_equals_the_sampler(saved):
    from gemsmpc.models.evaluation_draws import draw_lobe_model

    _, m, _ = saved
    xc = np.array([2.0, 2.2])
    n = 250_000  # two chunks
    got = draw_lobe_model(m.uncertainty, xc, n, np.random.default_rng(4), {},
                          fidelity.LOBE_THRESHOLD)()
    rng = np.random.default_rng(4)
    w = np.concatenate([rng.standard_normal((200_000, m.uncertainty.latent_dim)),
                        rng.standard_normal((50_000, m.uncertainty.latent_dim))])
    y = m.uncertainty.decode(w, np.broadcast_to(xc, (n, 2)))
    ref = fidelity.lobe_share(y)
    # Two computations (the Rust decoder, numpy's decode) agreeing to 1e-12: the counts can
    # differ only by draws that close to the threshold (almost surely none): exact otherwise.
    near = np.count_nonzero(np.abs(y[:, 0] - fidelity.LOBE_THRESHOLD) <= 1e-9)
    assert abs(got - ref) * n <= near, (got, ref, near)
