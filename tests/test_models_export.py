"""Export to the OCP: the folded Rust networks reproduce the torch models (physical units)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gemsmpc.models import load_models, save_models, train_models
from models_fixtures import fast_config, tiny_dataset


@pytest.fixture(scope="module", params=["tanh", "softplus", "silu"])
def setup(request, tmp_path_factory):
    base = tmp_path_factory.mktemp(f"export_{request.param}")
    ds = tiny_dataset(base / "data")
    m = train_models(ds, fast_config(seed=8, decoder_activation=request.param))
    # through the files, as the OCP would get them
    save_models(m, base / "m")
    return load_models(base / "m"), ds


def _torch_fhat_physical(m, x, u):
    n = m.normalisation
    net = m.prediction.net.to_torch()
    inp = np.concatenate([n.x_to_n(x), n.u_to_n(u)], 1)
    with torch.no_grad():
        out = net(torch.from_numpy(inp)).numpy()
    return n.x_from_n(out)


def _torch_decoder_physical(m, w, x):
    """The unfolded decoder as trained: residual z-score, then the explicit maps."""
    n, wae = m.normalisation, m.uncertainty
    net = wae.decoder.to_torch()
    inp = np.concatenate([w, n.x_to_n(x[:, :2])], 1)
    with torch.no_grad():
        yr = net(torch.from_numpy(inp)).numpy()
    return n.residual_from_n(yr * wae.residual_std + wae.residual_mean)


def _inputs(ds, k=300):
    rng = np.random.default_rng(0)
    idx = rng.choice(len(ds.x), k, replace=False)
    return ds.x[idx], ds.u[idx], rng.standard_normal((k, 2)) * 2.0


def test_numpy_specs_equal_torch(setup):
    m, ds = setup
    x, u, w = _inputs(ds)
    ocp_fhat = m.prediction.net
    n = m.normalisation
    got = n.x_from_n(ocp_fhat.forward(np.concatenate([n.x_to_n(x), n.u_to_n(u)], 1)))
    np.testing.assert_allclose(got, _torch_fhat_physical(m, x, u), rtol=0, atol=1e-10)
    folded = m.uncertainty.folded_decoder()
    got = n.residual_from_n(folded.forward(np.concatenate([w, n.x_to_n(x[:, :2])], 1)))
    np.testing.assert_allclose(got, _torch_decoder_physical(m, w, x), rtol=0, atol=1e-10)
    np.testing.assert_allclose(m.uncertainty.decode(w, x), got, rtol=0, atol=1e-12)


def test_rust_nets_equal_torch(setup):
    m, ds = setup
    x, u, w = _inputs(ds)
    ocp = m.ocp_networks()
    n = ocp.normalisation
    fhat_in = np.ascontiguousarray(np.concatenate([n.x_to_n(x), n.u_to_n(u)], 1))
    got = n.x_from_n(np.asarray(ocp.fhat.forward(fhat_in)))
    np.testing.assert_allclose(got, _torch_fhat_physical(m, x, u), rtol=0, atol=1e-10)
    dec_in = np.ascontiguousarray(np.concatenate([w, n.x_to_n(x[:, :2])], 1))
    got = n.residual_from_n(np.asarray(ocp.decoder.forward(dec_in)))
    np.testing.assert_allclose(got, _torch_decoder_physical(m, w, x), rtol=0, atol=1e-10)


def test_rust_derivatives_equal_torch_autograd(setup):
    m, ds = setup
    x, u, w = _inputs(ds, 20)
    ocp = m.ocp_networks()
    n = ocp.normalisation
    dec_in = np.ascontiguousarray(np.concatenate([w, n.x_to_n(x[:, :2])], 1))
    lam = np.random.default_rng(1).standard_normal((20, 2))
    net = ocp.decoder_spec.to_torch()
    jac = np.asarray(ocp.decoder.jacobian(dec_in))
    hess = np.asarray(ocp.decoder.hessian_contracted(dec_in, np.ascontiguousarray(lam)))
    assert jac.shape == (20, 2, 4) and hess.shape == (20, 4, 4)
    for j in range(20):
        z = torch.from_numpy(dec_in[j])
        jt = torch.autograd.functional.jacobian(net, z).numpy()
        ht = torch.autograd.functional.hessian(
            lambda v, j=j: (net(v) * torch.from_numpy(lam[j])).sum(), z).numpy()
        np.testing.assert_allclose(jac[j], jt, rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(hess[j], ht, rtol=1e-8, atol=1e-10)


def test_gaussian_export_units(setup):
    m, _ = setup
    g = m.gaussian.normalised()
    ocp = m.ocp_networks()
    np.testing.assert_array_equal(ocp.gaussian_a, g.a)
    np.testing.assert_array_equal(ocp.gaussian_c, g.C)
    n = m.normalisation
    x = np.array([[7.0, 3.0], [2.0, 2.2]])
    w = np.array([[0.3, -1.0], [1.2, 0.4]])
    yn = g.a + n.x_to_n(x) @ g.B.T + w @ g.C.T
    np.testing.assert_allclose(n.residual_from_n(yn), m.gaussian.decode(w, x), atol=1e-12)
    assert g.C[0, 1] == 0.0
