"""Normalisation, networks, training determinism, the Gaussian fit and the model API."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gemsmpc.models import (
    GaussianResidualModel,
    MlpSpec,
    Normalisation,
    WaeConfig,
    train_models,
    usable_mask,
)
from gemsmpc.models.networks import build_mlp, deterministic_torch
from gemsmpc.models.wae import mmd2_gaussian
from models_fixtures import fast_config, tiny_dataset


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return tiny_dataset(tmp_path_factory.mktemp("models_core") / "data")


@pytest.fixture(scope="module")
def models(ds):
    return train_models(ds, fast_config(seed=3))


# --- normalisation ------------------------------------------------------------------------


def test_normalisation_fit_and_round_trip():
    rng = np.random.default_rng(0)
    x = rng.normal([7, 3, 2.5], [3, 0.6, 2], size=(500, 3))
    u = rng.normal([200, 0.7, 0.2], [15, 0.1, 0.1], size=(500, 3))
    n = Normalisation.fit(x, u)
    xn, un = n.x_to_n(x), n.u_to_n(u)
    np.testing.assert_allclose(xn.mean(0), 0, atol=1e-12)
    np.testing.assert_allclose(xn.std(0), 1, atol=1e-12)
    np.testing.assert_allclose(un.std(0), 1, atol=1e-12)
    np.testing.assert_allclose(n.x_from_n(xn), x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(n.u_from_n(un), u, rtol=0, atol=1e-12)
    # two-state (CA50, IMEP) inputs use the first two maps
    np.testing.assert_allclose(n.x_to_n(x[:, :2]), xn[:, :2])
    y = rng.normal(size=(7, 2))
    np.testing.assert_allclose(n.residual_from_n(n.residual_to_n(y)), y, atol=1e-14)
    np.testing.assert_allclose(n.residual_to_n(y), y / n.x_std[:2])
    # next state = f̂ + residual holds in normalised coordinates too
    np.testing.assert_allclose(n.x_to_n(x[:, :2] + y[:1]), xn[:, :2] + n.residual_to_n(y[:1]))
    assert Normalisation.from_dict(n.to_dict()) == n
    assert Normalisation.from_dict({**n.to_dict(), "x_mean": [0, 0, 0]}) != n


def test_normalisation_validation():
    with pytest.raises(ValueError, match="x_std"):
        Normalisation(np.zeros(3), np.array([1.0, 0.0, 1.0]), np.zeros(3), np.ones(3))
    with pytest.raises(ValueError, match="u_mean"):
        Normalisation(np.zeros(3), np.ones(3), np.zeros(2), np.ones(3))
    with pytest.raises(ValueError, match="non-finite"):
        Normalisation(np.array([0, np.nan, 0]), np.ones(3), np.zeros(3), np.ones(3))
    n = Normalisation(np.zeros(3), np.ones(3), np.zeros(3), np.ones(3))
    with pytest.raises(ValueError, match="last dimension"):
        n.x_to_n(np.zeros((4, 5)))
    with pytest.raises(ValueError, match="missing key"):
        Normalisation.from_dict({"x_mean": [0, 0, 0]})


def test_normalisation_uses_usable_training_records(ds, models):
    m = usable_mask(ds) & ds.is_train
    np.testing.assert_allclose(models.normalisation.x_mean, ds.x[m].mean(0))
    np.testing.assert_allclose(models.normalisation.u_std, ds.u[m].std(0))
    assert models.info["data"]["n_train_used"] == int(m.sum())
    # the data set's own definition of usable records agrees
    np.testing.assert_array_equal(usable_mask(ds), ds.valid_mask())


# --- networks -----------------------------------------------------------------------------


@pytest.mark.parametrize("act", ["tanh", "softplus", "silu", "relu", "identity"])
def test_mlpspec_torch_numpy_agree(act):
    with deterministic_torch(1):
        seq = build_mlp([4, 7, 5, 2], act)
    spec = MlpSpec.from_torch(seq)
    assert spec.sizes == [4, 7, 5, 2] and spec.activations == (act, act, "identity")
    x = np.random.default_rng(0).normal(scale=8.0, size=(50, 4))  # reaches softplus tails
    with torch.no_grad():
        ref = seq(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(spec.forward(x), ref, rtol=0, atol=1e-13)
    back = spec.to_torch()
    with torch.no_grad():
        np.testing.assert_allclose(back(torch.from_numpy(x)).numpy(), ref, rtol=0, atol=1e-13)


def test_fold_affine_equals_explicit_maps():
    with deterministic_torch(2):
        spec = MlpSpec.from_torch(build_mlp([3, 6, 2], "tanh"))
    rng = np.random.default_rng(1)
    s_in, t_in, s_out, t_out = rng.normal(size=3), rng.normal(size=3), rng.normal(size=2), \
        rng.normal(size=2)
    x = rng.normal(size=(20, 3))
    folded = spec.fold_affine(s_in, t_in, s_out, t_out)
    np.testing.assert_allclose(folded.forward(x), s_out * spec.forward(s_in * x + t_in) + t_out,
                               atol=1e-13)


def test_mlpspec_validation():
    w = np.ones((2, 3))
    with pytest.raises(ValueError, match="bias shape"):
        MlpSpec((w,), (np.ones(3),), ("tanh",))
    with pytest.raises(ValueError, match="activation"):
        MlpSpec((w,), (np.ones(2),), ("gelu",))
    with pytest.raises(ValueError, match="takes 4 inputs"):
        MlpSpec((w, np.ones((1, 4))), (np.ones(2), np.ones(1)), ("tanh", "identity"))
    with pytest.raises(ValueError, match="non-finite"):
        MlpSpec((w * np.nan,), (np.ones(2),), ("tanh",))
    # a transposed view is held in C order, as a loaded network's weights are
    wt = np.arange(6.0).reshape(3, 2).T
    spec = MlpSpec((wt,), (np.ones(2),), ("tanh",))
    assert spec.weights[0].flags.c_contiguous and np.array_equal(spec.weights[0], wt)


def test_mmd2_gaussian_torch_matches_definition():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(30, 2)), rng.normal(0.3, 1.0, size=(25, 2))
    s = 0.5

    def k(p, q):
        return np.exp(-((p[:, None] - q[None]) ** 2).sum(-1) / (2 * s * s))

    kaa, kbb, kab = k(a, a), k(b, b), k(a, b)
    ref = ((kaa.sum() - np.trace(kaa)) / (30 * 29) + (kbb.sum() - np.trace(kbb)) / (25 * 24)
           - 2 * kab.mean())
    got = float(mmd2_gaussian(torch.from_numpy(a), torch.from_numpy(b), s))
    assert got == pytest.approx(ref, abs=1e-12)


# --- training -----------------------------------------------------------------------------


def _all_weights(m):
    nets = (m.prediction.net, m.uncertainty.encoder, m.uncertainty.decoder)
    return [a for n in nets for a in (*n.weights, *n.biases)]


@pytest.mark.parametrize("latent_mmd", ["marginal", "joint"])
def test_training_is_deterministic(ds, latent_mmd):
    a = train_models(ds, fast_config(seed=5, latent_mmd=latent_mmd))
    b = train_models(ds, fast_config(seed=5, latent_mmd=latent_mmd))
    c = train_models(ds, fast_config(seed=6, latent_mmd=latent_mmd))
    for wa, wb in zip(_all_weights(a), _all_weights(b), strict=True):
        np.testing.assert_array_equal(wa, wb)
    np.testing.assert_array_equal(a.gaussian.params.C, b.gaussian.params.C)
    assert any(not np.array_equal(wa, wc)
               for wa, wc in zip(_all_weights(a), _all_weights(c), strict=True))
    # the caller's torch state is left alone
    assert not torch.are_deterministic_algorithms_enabled()


def test_training_outputs(models):
    m = models
    assert m.prediction.net.sizes == [6, 16, 16, 3]
    assert m.uncertainty.encoder.sizes == [2, 30, 30, 30, 4]  # Q(W|Y): mean, log-var
    assert m.uncertainty.decoder.sizes == [4, 30, 30, 30, 2]
    assert m.uncertainty.encoder.activations == ("relu",) * 3 + ("identity",)
    assert m.uncertainty.decoder.activations == ("silu",) * 3 + ("identity",)
    hist = m.info["training"]
    assert len(hist["prediction_history"]["epoch_loss"]) == 2
    assert len(hist["wae_history"]["epoch_mse"]) == 1
    for k in ("CA50", "IMEP", "DPmax"):
        assert m.info["metrics"]["prediction_test_rmse"][k] > 0


def test_encoder_with_and_without_state_input(ds):
    assert train_models(ds, fast_config(encoder_conditioning=True)).uncertainty.encoder.n_in == 4
    m = train_models(ds, fast_config(encoder_conditioning=False))
    assert m.uncertainty.encoder.n_in == 2
    mu, lv = m.uncertainty.encode(np.zeros((3, 2)), np.tile([7.0, 3.0], (3, 1)))
    assert mu.shape == lv.shape == (3, 2)


def test_config_validation():
    with pytest.raises(ValueError, match="latent_mmd"):
        WaeConfig(latent_mmd="both")
    with pytest.raises(ValueError, match="decoder_activation"):
        WaeConfig(decoder_activation="gelu")
    from gemsmpc.models import PredictionConfig

    with pytest.raises(ValueError, match="smooth"):
        PredictionConfig(activation="relu")


# --- model API ----------------------------------------------------------------------------


def test_prediction_api(models, ds):
    p = models.prediction
    y = p.predict(ds.x[:10], ds.u[:10])
    assert y.shape == (10, 3)
    assert p.predict(ds.x[0], ds.u[0]).shape == (3,)
    assert p.predict(ds.x[:4].reshape(2, 2, 3), ds.u[:4].reshape(2, 2, 3)).shape == (2, 2, 3)
    n = models.normalisation
    np.testing.assert_allclose(
        n.x_to_n(y), p.predict_n(n.x_to_n(ds.x[:10]), n.u_to_n(ds.u[:10])), atol=1e-12
    )
    with pytest.raises(ValueError):
        p.predict(ds.x[:3, :2], ds.u[:3])


@pytest.mark.parametrize("which", ["uncertainty", "gaussian"])
def test_sampling_api(models, which):
    mdl = getattr(models, which)
    s = mdl.sample(np.array([7.0, 3.0]), 50, seed=1)
    assert s.shape == (50, 2) and np.all(np.isfinite(s))
    np.testing.assert_array_equal(s, mdl.sample(np.array([7.0, 3.0, 2.5]), 50, seed=1))
    assert not np.array_equal(s, mdl.sample(np.array([7.0, 3.0]), 50, seed=2))
    g = mdl.generate(np.tile([7.0, 3.0, 2.0], (20, 1)), seed=0)
    assert g.shape == (20, 2)
    with pytest.raises(ValueError):
        mdl.sample(np.zeros(4), 10)
    with pytest.raises(ValueError):
        mdl.sample(np.zeros(2), 0)


def test_wae_decode_consistency(models):
    wae = models.uncertainty
    w = np.random.default_rng(0).standard_normal((5, 2))
    x = np.array([[7.0, 3.0]] * 5)
    s = wae.decode(w, x)
    n = models.normalisation
    np.testing.assert_allclose(n.residual_to_n(s), wae.folded_decoder().forward(
        np.concatenate([w, n.x_to_n(x)], 1)), atol=1e-13)
    # broadcasting one state over many w
    np.testing.assert_allclose(wae.decode(w, np.array([7.0, 3.0])), s)


def test_gaussian_fit_recovers_known_model():
    rng = np.random.default_rng(4)
    n = 200_000
    x = rng.normal([6, 3], [3, 0.5], size=(n, 2))
    a = np.array([0.3, -0.02])
    b = np.array([[0.1, -0.5], [0.01, 0.05]])
    c = np.array([[1.6, 0.0], [-0.04, 0.05]])
    y = a + x @ b.T + rng.standard_normal((n, 2)) @ c.T
    norm = Normalisation(np.array([6, 3, 2.0]), np.array([3, 0.5, 1.0]), np.zeros(3), np.ones(3))
    g = GaussianResidualModel.fit(x, y, norm)
    np.testing.assert_allclose(g.params.a, a, atol=0.02)
    np.testing.assert_allclose(g.params.B, b, atol=0.005)
    np.testing.assert_allclose(g.params.C, c, atol=0.01)
    assert g.params.C[0, 1] == 0.0
    # C order whatever the fit's layout (B comes from a transposed view), as a loaded model
    # holds it: both then take the same BLAS kernel (test_models_io::test_round_trip)
    assert all(getattr(g.params, k).flags.c_contiguous for k in "aBC")
    # the normalised parameters describe the same model
    gn = g.normalised()
    w = rng.standard_normal((10, 2))
    xs = x[:10]
    yn = gn.a + norm.x_to_n(xs) @ gn.B.T + w @ gn.C.T
    np.testing.assert_allclose(norm.residual_from_n(yn), g.decode(w, xs), atol=1e-12)
    with pytest.raises(ValueError, match="positive definite"):
        GaussianResidualModel.fit(x[:50], np.zeros((50, 2)), norm)
