"""gemsmpc._core.Mlp against torch (float64) and central finite differences."""

from __future__ import annotations

import pickle
import threading

import numpy as np
import pytest
import torch
from gemsmpc._core import Mlp
from gemsmpc.models import MlpSpec
from gemsmpc.models.networks import ExactSoftplus
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from torch import nn
from torch.func import hessian, jacrev, vmap

ACT_LAYERS = {
    "identity": nn.Identity,
    "relu": nn.ReLU,
    "tanh": nn.Tanh,
    # the kernels compute softplus(z) = log(1 + e^z) for every z; torch's nn.Softplus returns z
    # above its threshold 20 (off by log1p(e^-z) <= 2.1e-9 there), so the reference is the
    # package's exact form (nn.Softplus itself is accepted by from_torch: test_from_torch_*)
    "softplus": ExactSoftplus,
    "silu": nn.SiLU,
}


def from_torch(module: nn.Module) -> Mlp:
    """The Rust network with the parameters of a torch module (through `MlpSpec`)."""
    return MlpSpec.from_torch(module).to_core()  # type: ignore[arg-type]


def make_torch(dims: list[int], acts: list[str], seed: int) -> nn.Sequential:
    """float64 Sequential with weights scaled so that pre-activations are of order 1."""
    gen = torch.Generator().manual_seed(seed)
    layers: list[nn.Module] = []
    for i, (din, dout) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
        lin = nn.Linear(din, dout).double()
        with torch.no_grad():
            lin.weight.copy_(
                torch.randn(dout, din, generator=gen, dtype=torch.float64) * 1.5 / din**0.5
            )
            lin.bias.copy_(torch.randn(dout, generator=gen, dtype=torch.float64) * 0.5)
        layers.append(lin)
        if acts[i] != "identity":
            layers.append(ACT_LAYERS[acts[i]]())
    return nn.Sequential(*layers)


def torch_reference(model: nn.Sequential, x: np.ndarray, lam: np.ndarray):
    xt = torch.from_numpy(x)
    lt = torch.from_numpy(lam)

    def f(xi: torch.Tensor) -> torch.Tensor:
        return model(xi.unsqueeze(0)).squeeze(0)

    with torch.no_grad():
        y = model(xt).numpy()
    jac = vmap(jacrev(f))(xt).detach().numpy()
    hess = vmap(lambda xi, li: hessian(lambda z: (f(z) * li).sum())(xi))(xt, lt).detach().numpy()
    return y, jac, hess


def assert_close(got: np.ndarray, want: np.ndarray, rtol: float) -> None:
    """|got - want| <= rtol * max(1, |want|_max) elementwise."""
    scale = max(1.0, float(np.abs(want).max(initial=0.0)))
    err = float(np.abs(got - want).max(initial=0.0))
    assert err <= rtol * scale, f"max error {err:.3e} > {rtol:.1e} * {scale:.3g}"


def fd_jacobian(m: Mlp, x: np.ndarray, h: float = 1e-5) -> np.ndarray:
    n, ni = x.shape
    out = np.empty((n, m.n_out, ni))
    for i in range(ni):
        e = np.zeros_like(x)
        e[:, i] = h
        out[:, :, i] = (m.forward(x + e) - m.forward(x - e)) / (2 * h)
    return out


def fd_hessian(m: Mlp, x: np.ndarray, lam: np.ndarray, h: float = 1e-5) -> np.ndarray:
    """Central differences of lam^T J (J being checked against values separately)."""
    n, ni = x.shape
    out = np.empty((n, ni, ni))
    for i in range(ni):
        e = np.zeros_like(x)
        e[:, i] = h
        gp = np.einsum("no,noi->ni", lam, m.jacobian(x + e))
        gm = np.einsum("no,noi->ni", lam, m.jacobian(x - e))
        out[:, :, i] = (gp - gm) / (2 * h)
    return out


PAPER_DECODER = ([4, 30, 30, 30, 2], ["tanh", "tanh", "tanh", "identity"])


@pytest.mark.parametrize("act", list(ACT_LAYERS))
@pytest.mark.parametrize("shape", [[4, 30, 30, 30, 2], [6, 12, 12, 3], [3, 5, 1], [2, 7, 4]])
def test_matches_torch_and_fd(act: str, shape: list[int]) -> None:
    acts = [act] * (len(shape) - 2) + ["identity"]
    model = make_torch(shape, acts, seed=len(shape) * 7 + len(act))
    m = from_torch(model)
    assert m.dims == shape
    assert m.activations == acts
    rng = np.random.default_rng(0)
    n = 155 if shape[0] == 4 else 9
    x = rng.normal(size=(n, shape[0]))
    lam = rng.normal(size=(n, shape[-1]))
    y, jac, hess = torch_reference(model, x, lam)
    assert_close(m.forward(x), y, 1e-12)
    assert_close(m.jacobian(x), jac, 1e-12)
    assert_close(m.hessian_contracted(x, lam), hess, 1e-11)
    assert_close(m.jacobian(x), fd_jacobian(m, x), 1e-6)
    assert_close(m.hessian_contracted(x, lam), fd_hessian(m, x, lam), 1e-6)
    y2, jac2, hess2 = m.forward_jacobian_hessian(x, lam)
    np.testing.assert_array_equal(y2, m.forward(x))
    assert_close(jac2, jac, 1e-12)
    assert_close(hess2, hess, 1e-11)
    h = m.hessian_contracted(x, lam)
    np.testing.assert_array_equal(h, np.swapaxes(h, 1, 2))


def test_output_activation_and_large_batch() -> None:
    # Non-identity output, and a batch spanning several internal chunks.
    model = make_torch([4, 16, 3], ["silu", "softplus"], seed=3)
    m = from_torch(model)
    rng = np.random.default_rng(1)
    x = rng.normal(size=(1000, 4))
    lam = rng.normal(size=(1000, 3))
    y, jac, hess = torch_reference(model, x, lam)
    assert_close(m.forward(x), y, 1e-12)
    assert_close(m.jacobian(x), jac, 1e-12)
    assert_close(m.hessian_contracted(x, lam), hess, 1e-11)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    dims=st.lists(st.integers(1, 10), min_size=2, max_size=5),
    act_idx=st.lists(st.integers(0, 4), min_size=4, max_size=4),
    n=st.integers(1, 6),
    seed=st.integers(0, 2**31 - 1),
)
def test_property_random_shapes(dims: list[int], act_idx: list[int], n: int, seed: int) -> None:
    names = list(ACT_LAYERS)
    acts = [names[act_idx[i]] for i in range(len(dims) - 1)]
    model = make_torch(dims, acts, seed)
    m = from_torch(model)
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, dims[0]))
    lam = rng.normal(size=(n, dims[-1]))
    y, jac, hess = torch_reference(model, x, lam)
    assert_close(m.forward(x), y, 1e-12)
    assert_close(m.jacobian(x), jac, 1e-12)
    assert_close(m.hessian_contracted(x, lam), hess, 1e-11)
    assert_close(m.jacobian(x), fd_jacobian(m, x), 1e-6)


def test_empty_batch() -> None:
    m = from_torch(make_torch(*PAPER_DECODER, seed=0))
    x = np.zeros((0, 4))
    assert m.forward(x).shape == (0, 2)
    assert m.jacobian(x).shape == (0, 2, 4)
    assert m.hessian_contracted(x, np.zeros((0, 2))).shape == (0, 4, 4)


@pytest.fixture
def decoder() -> Mlp:
    return from_torch(make_torch(*PAPER_DECODER, seed=0))


GOOD_X = np.zeros((3, 4))


@pytest.mark.parametrize(
    ("bad", "needle"),
    [
        (np.zeros((3, 5)), "expected shape (n, 4)"),
        (np.zeros(4), "expected shape (n, 4)"),
        (np.zeros((3, 4, 1)), "expected shape (n, 4)"),
        (np.zeros((3, 4), dtype=np.float32), "float64"),
        (np.zeros((3, 4), dtype=np.int64), "float64"),
        (np.zeros((3, 4), dtype=">f8"), "float64"),
        (np.zeros((4, 3)).T, "C-contiguous"),
        (np.asfortranarray(np.zeros((3, 4))), "C-contiguous"),
        (np.zeros((6, 4))[::2], "C-contiguous"),
        (np.zeros((3, 8))[:, ::2], "C-contiguous"),
        ([[0.0] * 4] * 3, "numpy array"),
        (np.array([[0.0, np.nan, 0.0, 0.0]]), "NaN"),
        (np.array([[0.0, np.inf, 0.0, 0.0]]), "NaN"),
    ],
)
def test_bad_x_raises_value_error(decoder: Mlp, bad: object, needle: str) -> None:
    for call in (
        lambda: decoder.forward(bad),
        lambda: decoder.jacobian(bad),
        lambda: decoder.hessian_contracted(bad, np.zeros((np.shape(bad)[0], 2))),
        lambda: decoder.forward_jacobian_hessian(bad, np.zeros((np.shape(bad)[0], 2))),
    ):
        with pytest.raises(ValueError, match="x") as info:
            call()
        assert needle in str(info.value)


@pytest.mark.parametrize(
    ("lam", "needle"),
    [
        (np.zeros((2, 2)), "expected shape (3, 2)"),
        (np.zeros((3, 3)), "expected shape (3, 2)"),
        (np.zeros((3, 2), dtype=np.float32), "float64"),
        (np.zeros((2, 3)).T, "C-contiguous"),
        (np.full((3, 2), np.nan), "NaN"),
    ],
)
def test_bad_lambda_raises_value_error(decoder: Mlp, lam: np.ndarray, needle: str) -> None:
    with pytest.raises(ValueError, match="lam") as info:
        decoder.hessian_contracted(GOOD_X, lam)
    assert needle in str(info.value)


@settings(max_examples=80, deadline=None)
@given(
    shape=st.lists(st.integers(0, 6), min_size=0, max_size=3),
    dtype=st.sampled_from([np.float64, np.float32, np.int32, np.complex128, np.bool_]),
    order=st.sampled_from(["C", "F", "strided"]),
    poison=st.sampled_from([None, np.nan, np.inf, -np.inf]),
)
def test_fuzz_never_panics(shape: list[int], dtype: type, order: str, poison: float | None) -> None:
    """Any input either works or raises ValueError; never pyo3's PanicException."""
    m = from_torch(make_torch([4, 3, 2], ["tanh", "identity"], seed=1))
    a = np.ones(shape, dtype=dtype, order="F" if order == "F" else "C")
    if order == "strided" and a.ndim >= 1:
        a = np.repeat(a, 2, axis=-1)[..., ::2]
    if poison is not None and a.size and np.issubdtype(a.dtype, np.floating):
        a.flat[0] = poison
    lam = np.ones((shape[0] if shape else 0, 2))
    for call in (lambda: m.forward(a), lambda: m.jacobian(a), lambda: m.hessian_contracted(a, lam)):
        try:
            call()
        except BaseException as e:  # noqa: BLE001 - the point is the exception type
            assert type(e) is ValueError, f"{type(e).__name__}: {e}"


def test_constructor_errors() -> None:
    w0, w1 = np.ones((3, 2)), np.ones((1, 3))
    b0, b1 = np.zeros(3), np.zeros(1)
    Mlp([w0, w1], [b0, b1], ["tanh", "identity"])
    cases = [
        (([w0, w1], [b0, b1], ["tanh"]), "activations"),
        (([w0, w1], [b0], ["tanh", "identity"]), "biases"),
        (([], [], []), "at least one layer"),
        (
            ([w0, np.ones((1, 4))], [b0, b1], ["tanh", "identity"]),
            "weights[1]: expected shape (out, 3)",
        ),
        (([w0, w1], [b0, np.zeros(2)], ["tanh", "identity"]), "biases[1]: expected shape (1,)"),
        (([w0, w1], [b0, b1], ["tanh", "gelu"]), "activations[1]"),
        (
            ([w0.astype(np.float32), w1], [b0, b1], ["tanh", "identity"]),
            "weights[0]: expected dtype float64",
        ),
        (([w0 * np.nan, w1], [b0, b1], ["tanh", "identity"]), "weights[0]: contains NaN"),
        (([np.ones((0, 2)), np.ones((1, 0))], [np.zeros(0), b1], ["tanh", "identity"]), "positive"),
        (([np.ones(3), w1], [b0, b1], ["tanh", "identity"]), "weights[0]"),
    ]
    for args, needle in cases:
        with pytest.raises(ValueError) as info:
            Mlp(*args)
        assert needle in str(info.value), str(info.value)


def test_from_torch_errors() -> None:
    with pytest.raises(TypeError, match="Sequential"):
        from_torch(nn.Linear(2, 3))  # type: ignore[arg-type]
    bad = [
        (nn.Sequential(nn.Tanh(), nn.Linear(2, 3)), "must follow an nn.Linear"),
        (nn.Sequential(nn.Linear(2, 3), nn.Tanh(), nn.ReLU()), "another activation"),
        (nn.Sequential(nn.Linear(2, 3), nn.Sigmoid()), "unsupported layer Sigmoid"),
        (nn.Sequential(nn.Linear(2, 3), nn.Softplus(beta=2.0)), "beta=1"),
        (nn.Sequential(nn.Linear(2, 3), nn.Softplus(threshold=5.0)), "threshold"),
        (nn.Sequential(nn.Tanh()), "must follow"),
        (nn.Sequential(), "no nn.Linear"),
    ]
    for module, needle in bad:
        with pytest.raises(ValueError, match=needle):
            from_torch(module)


def test_from_torch_structure() -> None:
    # float32 module, nested Sequential, Linear without bias, consecutive Linears, no-ops.
    torch.manual_seed(0)
    model = nn.Sequential(
        nn.Linear(3, 5, bias=False),
        nn.Sequential(nn.SiLU(), nn.Dropout(0.1), nn.Linear(5, 4)),
        nn.Linear(4, 4),
        nn.Identity(),
        nn.Softplus(),
        nn.Linear(4, 2),
    ).eval()
    spec = MlpSpec.from_torch(model)
    weights, biases, acts = spec.weights, spec.biases, list(spec.activations)
    assert acts == ["silu", "identity", "softplus", "identity"]
    assert [w.shape for w in weights] == [(5, 3), (4, 5), (4, 4), (2, 4)]
    assert all(w.dtype == np.float64 and w.flags.c_contiguous for w in weights)
    np.testing.assert_array_equal(biases[0], 0.0)
    m = from_torch(model)
    x = np.random.default_rng(2).normal(size=(7, 3))
    with torch.no_grad():
        ref = model.double()(torch.from_numpy(x)).numpy()
    assert_close(m.forward(x), ref, 1e-12)
    for w, w2 in zip(m.weights(), weights, strict=True):
        np.testing.assert_array_equal(w, w2)


def test_pickle_and_threads(decoder: Mlp) -> None:
    x = np.random.default_rng(3).normal(size=(155, 4))
    lam = np.ones((155, 2))
    ref = decoder.hessian_contracted(x, lam)
    clone = pickle.loads(pickle.dumps(decoder))
    assert clone.dims == decoder.dims and clone.activations == decoder.activations
    np.testing.assert_array_equal(clone.hessian_contracted(x, lam), ref)
    results: list[np.ndarray] = []

    def work() -> None:
        for _ in range(20):
            results.append(decoder.hessian_contracted(x, lam))

    threads = [threading.Thread(target=work) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 60
    for r in results:
        np.testing.assert_array_equal(r, ref)


def test_inputs_are_not_modified_and_outputs_are_fresh(decoder: Mlp) -> None:
    x = np.random.default_rng(4).normal(size=(5, 4))
    x.setflags(write=False)  # read-only inputs are fine (zero-copy views)
    y1 = decoder.forward(x)
    y2 = decoder.forward(x)
    assert y1 is not y2 and not np.shares_memory(y1, y2)
    assert y1.flags.c_contiguous and y1.dtype == np.float64
