"""The models layer at other dimensions: the tank of tests/plants (n_x = 2, n_u = 1, a
residual on one state, latent dimension 1) — normalisation, f̂, every uncertainty type, the
Gaussian model, the files with their system record, the evaluation, the figures and
`gemsmpc train --system` — and the refusals (truth ceiling, another system's models, wrong
shapes), each one line."""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import shutil
import types
from dataclasses import replace
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
from gemsmpc.cli import build_parser, main
from gemsmpc.commands import load_system_arg
from gemsmpc.commands.train import train_dataset
from gemsmpc.models import (
    ModelFileError,
    Normalisation,
    PredictionConfig,
    TrainConfig,
    load_models,
    save_models,
    train_models,
    usable_mask,
)
from gemsmpc.models.energy import EnergyConfig
from gemsmpc.models.evaluation import EvaluationConfig, evaluate_models, format_table
from gemsmpc.models.training import residuals
from gemsmpc.models.uncertainty import get_type
from gemsmpc.models.variants import train_variants
from gemsmpc.report.model_figures import (
    HISTORY_NAME,
    MARGINAL_HIST_NAME,
    MARGINAL_SCATTER_NAME,
    residual_axis_labels,
)
from gemsmpc.system import load_system
from matplotlib.image import imread

TANK = Path(__file__).resolve().parent / "plants" / "tank.toml"
N = 1500


@lru_cache(maxsize=1)
def tank():
    return load_system(TANK)


def tank_records(n: int = N, seed: int = 0):
    """(x, u, x_next, failed) of the tank plant under random inputs, each held 1-8 steps,
    from its steady state under the safe input; restarted there after an overflow."""
    s = tank()
    plant = s.make_plant()
    rng = np.random.default_rng(seed)
    x0 = np.asarray(plant.steady_state(s.safe_input.copy()), dtype=np.float64)
    xs, us, xns, failed = [], [], [], []
    x, u, hold = x0.copy(), s.safe_input.copy(), 0
    for _ in range(n):
        if hold == 0:
            u = rng.uniform(s.u_low, s.u_high)
            hold = int(rng.integers(1, 9))
        hold -= 1
        xn = np.asarray(plant.step(x.copy(), u.copy(), rng.standard_normal(s.noise_dim)))
        xs.append(x)
        us.append(u.copy())
        xns.append(xn)
        failed.append(s.failure_of(xn))
        x = x0.copy() if failed[-1] else xn
    return np.array(xs), np.array(us), np.array(xns), np.array(failed)


@lru_cache(maxsize=1)
def tank_data():
    """An in-memory data set of the tank (the fields of the data contract: x, u, x_next,
    failed, is_train, metadata), 80 % training records."""
    x, u, xn, failed = tank_records()
    is_train = np.arange(len(x)) < int(0.8 * len(x))
    return types.SimpleNamespace(x=x, u=u, x_next=xn, failed=failed, is_train=is_train,
                                 metadata={})


def small(kind: str, seed: int = 0) -> TrainConfig:
    """Tiny f̂ and a tiny uncertainty model of type ``kind`` (the tank's latent dimension)."""
    cfg = replace(get_type(kind).default_config(), epochs=2, decoder_hidden=(8, 8),
                  latent_dim=tank().dims.n_w)
    if hasattr(cfg, "encoder_hidden"):
        cfg = replace(cfg, encoder_hidden=(8, 8), batch_size=128)
    return TrainConfig(seed=seed, prediction=PredictionConfig(hidden=(8,), epochs=3,
                                                              batch_size=256),
                       uncertainty=kind, uncertainty_config=cfg)


@pytest.fixture(scope="module", params=("energy", "wae", "wae-paper"))
def trained(request):
    return request.param, train_models(tank_data(), small(request.param, seed=1),
                                       system=tank())


# --- normalisation and the data seam ---------------------------------------------------------


def test_normalisation_at_the_tanks_dims():
    s = tank()
    x, u, _, _ = tank_records(300)
    n = Normalisation.fit(x, u, s.dims.residual)
    assert (n.n_x, n.n_u, n.residual, n.n_r) == (2, 1, (0,), 1)
    xn = n.x_to_n(x)
    np.testing.assert_allclose(xn.mean(0), 0.0, atol=1e-12)
    np.testing.assert_allclose(n.x_from_n(xn), x, atol=1e-12)
    # the residual-state form (..., n_r) uses the residual state's map
    np.testing.assert_array_equal(n.x_to_n(x[:, :1]), xn[:, :1])
    y = np.random.default_rng(1).normal(size=(5, 1))
    np.testing.assert_array_equal(n.residual_to_n(y), y / n.x_std[0])
    assert Normalisation.from_dict(n.to_dict(s)) == n
    d = n.to_dict(s)
    assert d["states"] == ["level", "T"] and d["inputs"] == ["F"] and d["residual"] == [0]
    with pytest.raises(ValueError, match="last dimension"):
        n.u_to_n(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="give the residual state indices"):
        Normalisation(x.mean(0), x.std(0), u.mean(0), u.std(0))
    with pytest.raises(ValueError, match="residual: expected sorted unique state indices"):
        Normalisation(x.mean(0), x.std(0), u.mean(0), u.std(0), residual=(2,))
    with pytest.raises(ValueError, match="does not belong to system 'virtual-engine'"):
        n.to_dict()


def test_usable_mask_applies_the_systems_failure_rule():
    s = tank()
    ds = tank_data()
    m = usable_mask(ds, s)
    assert m.shape == (N,) and m.sum() > 0.5 * N
    # x_k above the overflow level (the failure rule on x_k) and failed steps are excluded
    x = ds.x.copy()
    x[:5, 0] = 2.95
    failed = ds.failed.copy()
    failed[10:13] = True
    ds2 = types.SimpleNamespace(x=x, u=ds.u, x_next=ds.x_next, failed=failed,
                                is_train=ds.is_train, metadata={})
    m2 = usable_mask(ds2, s)
    assert not m2[:5].any() and not m2[10:13].any()
    np.testing.assert_array_equal(m2[13:], m[13:])
    # a data set without the failure flag: one clear error
    old = types.SimpleNamespace(x=x, u=ds.u, x_next=ds.x_next, misfire=failed,
                                is_train=ds.is_train)
    with pytest.raises(ValueError, match="data set has no failure flag 'failed'"):
        usable_mask(old, s)
    # a data set of another system's dimensions: one clear error naming the system
    eng = types.SimpleNamespace(x=np.zeros((4, 3)), u=np.zeros((4, 3)),
                                x_next=np.zeros((4, 3)), failed=np.zeros(4, bool),
                                is_train=np.ones(4, bool))
    with pytest.raises(ValueError, match=r"x: expected shape \(n, 2\) = \(n, n_x\) of "
                                         r"system 'tank', got \(4, 3\)"):
        usable_mask(eng, s)


def test_data_of_another_system_is_refused():
    ds = tank_data()
    other = types.SimpleNamespace(**{**vars(ds), "metadata": {
        "system": {"name": "virtual-engine", "digest": load_system(None).digest()}}})
    with pytest.raises(ValueError, match="made for system 'virtual-engine'.*not 'tank'"):
        train_models(other, small("energy"), system=tank())


# --- every uncertainty type at the tank's dims -----------------------------------------------


def test_trained_models_have_the_tanks_dims(trained):
    kind, m = trained
    s = tank()
    assert m.system == s and m.uncertainty.kind == kind
    assert (m.prediction.net.n_in, m.prediction.net.n_out) == (3, 2)
    assert m.uncertainty.latent_dim == s.dims.n_w == 1
    dec = m.uncertainty.ocp_decoder()
    assert (dec.n_in, dec.n_out) == (2, 1)
    net = m.ocp_networks()
    assert net.residual == (0,) and net.n_w == 1
    assert net.gaussian_a.shape == (1,) and net.gaussian_b.shape == (1, 1)
    assert net.gaussian_c.shape == (1, 1)
    ds = tank_data()
    p = m.prediction.predict(ds.x[:7], ds.u[:7])
    assert p.shape == (7, 2)
    with pytest.raises(ValueError, match=r"need x \(\.\.\., 2\) = \(\.\.\., n_x\), u \(\.\.\., "
                                         r"1\) = \(\.\.\., n_u\)"):
        m.prediction.predict(ds.x[:7], np.zeros((7, 3)))
    x0 = ds.x[100]
    for mdl in (m.uncertainty, m.gaussian):
        draws = mdl.sample(x0, 200, seed=3)
        assert draws.shape == (200, 1) and np.all(np.isfinite(draws))
        # the same draws from the state or from its residual states alone
        np.testing.assert_array_equal(draws, mdl.sample(x0[:1], 200, seed=3))
        assert mdl.generate(ds.x[:9], seed=0).shape == (9, 1)
        with pytest.raises(ValueError, match="sample: x must be"):
            mdl.sample(np.zeros(3), 5)
    # the OCP's decoder is the sampler: y_n = dec([w, x_n[residual]])
    w = np.random.default_rng(5).standard_normal((50, 1))
    norm = m.normalisation
    got = norm.residual_from_n(dec.forward(np.concatenate(
        [w, np.broadcast_to(norm.x_to_n(x0)[:1], (50, 1))], 1)))
    np.testing.assert_allclose(got, m.uncertainty.decode(w, x0), atol=1e-12, rtol=0)
    # the Rust network equals the numpy one
    xin = np.random.default_rng(6).standard_normal((20, 2))
    np.testing.assert_allclose(np.asarray(net.decoder.forward(xin)), dec.forward(xin),
                               atol=1e-12, rtol=0)
    # the residual is on the level only, and the Gaussian fit's mean explains it linearly
    y = residuals(m.prediction, ds.x, ds.u, ds.x_next)
    assert y.shape == (N, 1)


def test_gaussian_model_recovers_a_known_one_dimensional_law():
    from gemsmpc.models import GaussianResidualModel

    rng = np.random.default_rng(2)
    n = 100_000
    s = tank()
    x = np.column_stack([rng.uniform(0.5, 2.0, n), rng.uniform(300, 350, n)])
    y = (0.1 - 0.05 * x[:, :1]) + 0.02 * rng.standard_normal((n, 1))
    norm = Normalisation(np.array([1.2, 320.0]), np.array([0.4, 10.0]), np.array([0.5]),
                         np.array([0.1]), residual=s.dims.residual)
    g = GaussianResidualModel.fit(x[:, :1], y, norm)
    np.testing.assert_allclose(g.params.a, [0.1], atol=2e-3)
    np.testing.assert_allclose(g.params.B, [[-0.05]], atol=2e-3)
    np.testing.assert_allclose(g.params.C, [[0.02]], rtol=0.02)
    gn = g.normalised()
    w = rng.standard_normal((10, 1))
    yn = gn.a + norm.x_to_n(x[:10, :1]) @ gn.B.T + w @ gn.C.T
    np.testing.assert_allclose(norm.residual_from_n(yn), g.decode(w, x[:10]), atol=1e-12)


def test_the_latent_dimension_is_the_systems():
    cfg = replace(small("energy"), uncertainty_config=EnergyConfig(epochs=1, latent_dim=2))
    with pytest.raises(ValueError, match="latent_dim 2; system 'tank' has n_w = 1"):
        train_models(tank_data(), cfg, system=tank())
    # the default configuration takes the system's latent dimension
    d = TrainConfig(uncertainty="wae").resolved_uncertainty_config(tank())
    assert d.latent_dim == 1


def test_truth_ceiling_is_refused_for_a_plant_without_a_true_law(tmp_path, capsys):
    cfg = TrainConfig(uncertainty="truth")
    with pytest.raises(ValueError) as e:
        train_models(tank_data(), cfg, system=tank())
    msg = str(e.value)
    assert "\n" not in msg and "truth" in msg and "'tank'" in msg and "residual law" in msg
    rc = main(["train", "--system", str(TANK), "--data", str(tmp_path / "missing"),
               "--out", str(tmp_path / "o"), "--uncertainty", "truth", "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "residual law" in err
    rc = main(["train", "--system", str(TANK), "--data", str(tmp_path / "missing"),
               "--out", str(tmp_path / "o"), "--variants", "truth", "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "residual law" in err and "missing" not in err
    assert not (tmp_path / "o").exists()


# --- files ------------------------------------------------------------------------------------


def test_files_record_the_system_and_refuse_another_systems(trained, tmp_path):
    kind, m = trained
    d = tmp_path / "m"
    save_models(m, d)
    doc = json.loads((d / "models.json").read_text())
    s = tank()
    assert doc["system"]["name"] == "tank" and doc["system"]["digest"] == s.digest()
    assert doc["system"]["definition"] == s.to_dict()
    assert doc["normalisation"]["residual"] == [0]
    assert doc["uncertainty"]["ocp_decoder_input"] == "[w (n_w), x_n[0:1] (1)]"
    assert doc["prediction"]["input"] == "[x_n (2), u_n (1)]"
    m2 = load_models(d)
    assert m2.system == s and m2.system.source == s.source
    x0 = tank_data().x[3]
    np.testing.assert_array_equal(m2.uncertainty.sample(x0, 30, seed=1),
                                  m.uncertainty.sample(x0, 30, seed=1))
    np.testing.assert_array_equal(m2.prediction.predict(tank_data().x, tank_data().u),
                                  m.prediction.predict(tank_data().x, tank_data().u))
    assert load_models(d, system=TANK).system == s
    with pytest.raises(ModelFileError) as e:
        load_models(d, system="virtual-engine")
    msg = str(e.value)
    assert "\n" not in msg and "system 'tank'" in msg and "not of 'virtual-engine'" in msg
    # an edited system record is detected
    bad = tmp_path / "bad"
    shutil.copytree(d, bad)
    doc["system"]["definition"]["horizon"] = 7
    (bad / "models.json").write_text(json.dumps(doc))
    with pytest.raises(ModelFileError, match="system.digest does not match"):
        load_models(bad)


def test_models_without_a_system_record_are_the_engines(tmp_path):
    """An engine model file written before the systems (no `system` section) loads as the
    virtual engine's, and is refused for the tank."""
    from models_fixtures import fast_type_config, tiny_dataset

    ds = tiny_dataset(tmp_path / "data")
    cfg = fast_type_config("energy", seed=0)
    m = train_models(ds, replace(cfg, uncertainty_config=replace(
        cfg.uncertainty_config, decoder_hidden=(8,))))
    d = tmp_path / "engine"
    save_models(m, d)
    doc = json.loads((d / "models.json").read_text())
    assert doc["system"]["name"] == "virtual-engine"
    del doc["system"]
    del doc["normalisation"]["residual"]
    (d / "models.json").write_text(json.dumps(doc))
    old = load_models(d)
    assert old.system == load_system(None) and old.normalisation.residual == (0, 1)
    with pytest.raises(ModelFileError, match="holds models of system 'virtual-engine'"):
        load_models(d, system=TANK)


def test_variants_at_the_tanks_dims(tmp_path):
    m = train_models(tank_data(), small("energy", seed=2), system=tank())
    other = "wae"
    cfg = small(other).uncertainty_config
    v = train_variants(tank_data(), m, {other: cfg}, seed=1)
    m = replace(m, variants=v)
    assert v[other].system == tank() and v[other].uncertainty.latent_dim == 1
    d = tmp_path / "m"
    save_models(m, d)
    back = load_models(d)
    assert set(back.variants) == {other} and back.variants[other].system == tank()
    with pytest.raises(ValueError, match="residual law"):
        train_variants(tank_data(), m, ["truth"], seed=1)


# --- evaluation, figures and the command ------------------------------------------------------


def test_evaluation_is_labelled_and_indexed_from_the_system(trained):
    kind, m = trained
    cfg = EvaluationConfig(n_samples=300, n_kernel=200, n_perm_subsample=100,
                           n_permutations=10)
    ev = evaluate_models(m, tank_data(), config=cfg)
    s = ev.summary
    assert set(s["prediction"]["test_rmse"]) == {"level", "T"}
    # the tank has a mean(x, u): f̂'s noise floor against it
    assert set(s["prediction"]["noise_floor_rmse"]) == {"level", "T"}
    assert s["prediction"]["noise_floor_rmse"]["T"] == pytest.approx(0.0, abs=1e-9)
    assert s["scale"].keys() == {"level"} and s["residual_states"] == ["h"]
    assert set(s["marginal"]["models"]) == {kind, "gaussian"}  # no true law: no engine row
    row = s["marginal"]["models"][kind]
    assert len(row["std"]) == 1 and "corr" not in row and "p_ca50_gt_5" not in row
    assert s["conditional"] == [] and "fidelity" not in s and "done_criterion" not in s
    assert s["system"]["name"] == "tank" and s["true_law"] is False
    assert s["units"] == "moments in physical units (m); MMD2 / energy in scaled units"
    text = format_table(s)
    assert "mean level" in text and "corr" not in text and "level  f̂" in text
    assert ev.samples["marginal"][kind].shape[1] == 1
    assert evaluate_models(m, tank_data(), config=cfg).summary == s  # deterministic


def _args(argv: list[str]) -> argparse.Namespace:
    args = build_parser().parse_args(argv)
    load_system_arg(args)
    return args


def test_train_command_for_the_tank(tmp_path):
    """`gemsmpc train --system tank.toml` end to end on an in-memory data set of the tank
    (the command's own flags, parser and system loading; the data set reader is the data
    layer's)."""
    out = tmp_path / "models"
    args = _args(["train", "--system", str(TANK), "--data", str(tmp_path / "unused"),
                  "--out", str(out), "--seed", "3", "--epochs-fhat", "2",
                  "--epochs-uncertainty", "2", "--decoder-hidden", "8,8",
                  "--eval-samples", "200", "--variants", "wae", "--no-progress"])
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert train_dataset(tank_data(), args) == 0
    text = buf.getvalue()
    m = load_models(out, system=TANK)
    assert m.uncertainty.kind == "energy" and m.uncertainty.latent_dim == 1
    assert m.uncertainty.decoder.sizes == [2, 8, 8, 1] and m.info["seed"] == 3
    assert set(m.variants) == {"wae"}
    ev = json.loads((out / "evaluation.json").read_text())
    assert ev["system"]["name"] == "tank" and ev["conditional"] == []
    assert set(ev["uncertainty_models"]) == {"energy", "wae"}
    doc = json.loads((out / "models.json").read_text())
    assert doc["data"]["selection"] == "no overflow flag, level_k <= 2.9 m, finite"
    assert "done_criterion" not in doc["metrics"]["evaluation"]
    for name in (MARGINAL_SCATTER_NAME, MARGINAL_HIST_NAME, HISTORY_NAME):
        img = imread(out / name)
        assert img.ndim == 3 and img.shape[0] > 200
    assert "mean level" in text and "wrote" in text
    assert residual_axis_labels(tank()) == ("level residual [m]",)
    assert residual_axis_labels(None) == ("CA50 residual [°CA]", "IMEP residual [bar]")
