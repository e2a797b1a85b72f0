"""The virtual HCCI engine against the spec (docs/virtual-engine.md)."""

from __future__ import annotations

import numpy as np
import pytest
from gemsmpc import _core
from gemsmpc.plant.engine import VirtualEngine
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy import integrate, stats

ENG = VirtualEngine()

F_CHECKS = [
    ((7, 3, 2.5), (195, 0.735, 0.1), (7.307733, 3.128098, 2.429892)),
    ((2, 2.2, 2.0), (230, 0.58, 0.0), (2.120630, 2.221741, 3.276988)),
    ((12, 3.9, 1.0), (180, 0.9, 0.3), (11.525764, 3.814727, 1.703975)),
    ((5, 2.5, 3.0), (210, 0.6, 0.2), (7.237524, 2.469961, 1.764145)),
]

# x, b, std (CA50, IMEP), skewness (CA50, IMEP), corr
RESIDUAL_CHECKS = [
    ((7.0, 3.0), 0.0078, (1.61, 0.066), (0.20, -0.21), -0.52),
    ((2.0, 2.2), 0.6656, (3.18, 0.229), (1.24, -1.48), -0.89),
]


# --- an independent numpy transcription of the spec -------------------------------------


def _eta_c(t):
    return 1.0 / (1.0 + np.exp((t - 16.0) / 1.6))


def _dpmax(t, i):
    return 2.4 * (np.maximum(i, 1e-3) / 3.0) ** 1.4 * np.exp(-0.15 * (t - 7.0))


def _f_reference(x, u):
    th, imep = x[..., 0], x[..., 1]
    n, tf, tw = np.moveaxis(np.clip(u, ENG.INPUT_LOW, ENG.INPUT_HIGH), -1, 0)
    xr = 0.40 + 0.12 * (n - 202) / 30
    ep = _eta_c(th)
    tr = 700 + 3.5 * (th - 7) * ep + 20 * (imep - 3) + 110 * (1 - ep)
    c = 1 + xr * (1 - ep)
    mf = 14 * (tf - 0.12) * c
    phi = 14.7 * 14 * (tf - 0.12) / (400 * (1 - xr)) * c
    tivc = (1 - xr) * 330 + xr * tr - 10 * (tf - 0.735) - 50 * tw
    ttdc = tivc * 11**0.32
    ell = np.minimum(8000 / ttdc - 0.3 * np.log(phi) + 2.0 * xr - 9.470290722, np.log(0.9995))
    soc = 6.0 * (ell - np.log(1 - np.exp(ell)))
    th1 = soc + 4.0 * np.exp(0.04 * soc) * np.sqrt(0.55 / phi)
    eta = 0.43 * (1 - 0.04 * (n - 172) / 60) * (1 - 0.0012 * (th1 - 6) ** 2) * _eta_c(th1)
    q = 42.5 * mf + 10 * tw * 0.2 * 26.8
    i1 = eta * q / 0.5e-3 * 1e-5
    return np.stack([th1, i1, _dpmax(th1, i1)], axis=-1)


def _stress_reference(th, imep):
    wt = np.where(th > 6.5, 4.0, 7.0)
    return 1 - np.exp(-0.5 * (((th - 6.5) / wt) ** 2 + (np.maximum(0, 3 - imep) / 0.6) ** 2))


def _shape(b):
    p = np.clip(0.16 * b * b, 1e-9, 0.5)
    return dict(
        sigma=1.6 * (1 + 0.9 * b),
        eps=0.12 + 0.6 * b,
        delta=1 - 0.25 * b,
        kappa=0.015 + 0.03 * b,
        sigma_i=0.055 * (1 + 1.2 * b),
        q=np.log((1 - p) / p) / 1.702,
    )


def _centring_scipy(b):
    """(m_S, s_S, m_h, m_v, m_w) by scipy.integrate.quad (an independent quadrature)."""
    s = _shape(b)
    phi = stats.norm.pdf

    def S(w):
        return np.sinh((np.arcsinh(w) + s["eps"]) / s["delta"])

    def h(w):
        return 1 / (1 + np.exp(-(w - s["q"]) / 0.2))

    kw = dict(epsabs=1e-13, epsrel=1e-13, limit=400)
    m_s = integrate.quad(lambda w: S(w) * phi(w), -14, 14, **kw)[0]
    s_s = np.sqrt(integrate.quad(lambda w: (S(w) - m_s) ** 2 * phi(w), -14, 14, **kw)[0])
    pts = [s["q"]] if abs(s["q"]) < 14 else None
    m_h = integrate.quad(lambda w: h(w) * phi(w), -14, 14, points=pts, **kw)[0]
    m_w = integrate.quad(lambda w: w * (1 - h(w)) * phi(w), -14, 14, points=pts, **kw)[0]
    kink = np.sinh(s["delta"] * np.arcsinh(m_s) - s["eps"])
    scale = s["sigma"] / s_s
    m_v = integrate.quad(lambda w: (scale * (S(w) - m_s)) ** 2 * phi(w), kink, 14, **kw)[0]
    return np.array([m_s, s_s, m_h, m_v, m_w])


def _residual_reference(x, w):
    b = _stress_reference(x[..., 0], x[..., 1])
    s = _shape(b)
    m_s, s_s, m_h, m_v, m_w = np.moveaxis(ENG.centring(b), -1, 0)
    w1, w2 = w[..., 0], w[..., 1]
    v = s["sigma"] * (np.sinh((np.arcsinh(w1) + s["eps"]) / s["delta"]) - m_s) / s_s
    h = 1 / (1 + np.exp(-(w2 - s["q"]) / 0.2))
    r0 = v + 9 * (h - m_h)
    r1 = (
        -s["kappa"] * v
        - 0.004 * (np.maximum(v, 0) ** 2 - m_v)
        - s["sigma_i"] * (w2 * (1 - h) - m_w)
        - 0.7 * (h - m_h)
    )
    return np.stack([r0, r1], axis=-1)


# --- deterministic part ----------------------------------------------------------------


@pytest.mark.parametrize(("x", "u", "want"), F_CHECKS)
def test_f_check_table(x, u, want):
    np.testing.assert_allclose(ENG.f(x, u), want, rtol=0, atol=1e-5)


def test_f_matches_numpy_transcription():
    rng = np.random.default_rng(3)
    n = 2000
    x = np.column_stack([rng.uniform(0, 20, n), rng.uniform(0.5, 5, n), rng.uniform(0, 5, n)])
    u = rng.uniform(ENG.INPUT_LOW - 5, ENG.INPUT_HIGH + 0.1, (n, 3))
    np.testing.assert_allclose(ENG.f(x, u), _f_reference(x, u), rtol=1e-12, atol=1e-12)


def test_constants():
    assert ENG.VERSION == "1.0.0" == _core.ENGINE_VERSION
    np.testing.assert_array_equal(ENG.INPUT_LOW, [172, 0.5, 0])
    np.testing.assert_array_equal(ENG.INPUT_HIGH, [232, 0.97, 0.4])
    np.testing.assert_array_equal(ENG.STATE_LOW, [2, 2, 0])
    np.testing.assert_array_equal(ENG.STATE_HIGH, [13, 4.5, 5])
    np.testing.assert_array_equal(ENG.SAFE_INPUT, [195, 0.735, 0.1])
    assert ENG.STATE_NAMES == ("ca50", "imep", "dpmax")
    assert ENG.INPUT_NAMES == ("nvo", "fuel", "eth")
    assert not ENG.INPUT_LOW.flags.writeable


def test_steady_state():
    x = ENG.steady_state(ENG.SAFE_INPUT)
    assert x.shape == (3,)
    np.testing.assert_allclose(x, [7.0, 3.1332, 2.5504], atol=1e-4)
    np.testing.assert_allclose(ENG.f(x, ENG.SAFE_INPUT), x, atol=1e-11)
    # The undamped map attracts.
    y = x + [1.0, -0.2, 0.0]
    for _ in range(200):
        y = ENG.f(y, ENG.SAFE_INPUT)
    np.testing.assert_allclose(y, x, atol=1e-9)


def test_steady_state_unstable_and_misfire():
    # Low NVO, lean: CA50* > 13.8, beyond the period-doubling boundary.
    with pytest.raises(ArithmeticError, match="not attracting"):
        ENG.steady_state([172, 0.5, 0.0])
    x = ENG.steady_state([172, 0.5, 0.0], require_stable=False)
    np.testing.assert_allclose(ENG.f(x, [172, 0.5, 0.0]), x, atol=1e-10)
    assert x[0] > 13.8
    # Low NVO with much ethanol: the attracting state is a misfire.
    x = ENG.steady_state([172, 0.5, 0.4])
    assert x[1] < ENG.MISFIRE_IMEP and x[0] > 50


def test_clipping():
    x = np.array([[7, 3, 2.5], [4, 2.5, 1.0]])
    u_out = np.array([[100.0, 2.0, -1.0], [300.0, 0.1, 0.45]])
    u_clip = ENG.clip_inputs(u_out)
    np.testing.assert_array_equal(u_clip, [[172, 0.97, 0.0], [232, 0.5, 0.4]])
    np.testing.assert_array_equal(ENG.f(x, u_out), ENG.f(x, u_clip))
    w = np.array([[0.3, -1.0], [2.0, 0.5]])
    for a, b in zip(ENG.step(x, u_out, w), ENG.step(x, u_clip, w), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ENG.clip_inputs(ENG.SAFE_INPUT), ENG.SAFE_INPUT)


def test_f_ignores_dpmax_input():
    u = ENG.SAFE_INPUT
    np.testing.assert_array_equal(ENG.f([7, 3, 0.0], u), ENG.f([7, 3, 99.0], u))


# --- residual ----------------------------------------------------------------------------


def test_stress_check_values():
    b = ENG.stress([[7, 3], [2, 2.2], [6.5, 3.5]])
    np.testing.assert_allclose(b, [0.0078, 0.6656, 0.0], atol=1e-4)
    x3 = np.array([[7, 3, 1.0], [2, 2.2, 5.0]])
    np.testing.assert_array_equal(ENG.stress(x3), b[:2])
    rng = np.random.default_rng(0)
    x = rng.uniform([-10, 0], [25, 5], (1000, 2))
    np.testing.assert_allclose(ENG.stress(x), _stress_reference(x[:, 0], x[:, 1]), atol=1e-14)


@pytest.mark.parametrize("b", [0.0, 0.0078, 0.05, 0.3, 0.6656, 0.95, 1.0])
def test_centring_matches_scipy_quad(b):
    np.testing.assert_allclose(ENG.centring(b), _centring_scipy(b), rtol=0, atol=1e-9)


@pytest.mark.parametrize("b", [0.0078, 0.4, 0.6656, 1.0])
def test_centring_matches_monte_carlo(b):
    rng = np.random.default_rng(7)
    w1, w2 = rng.standard_normal((2, 1_000_000))
    sh = _shape(b)
    S = np.sinh((np.arcsinh(w1) + sh["eps"]) / sh["delta"])
    h = 1 / (1 + np.exp(-(w2 - sh["q"]) / 0.2))
    m_s, s_s, m_h, m_v, m_w = ENG.centring(b)
    vp2 = np.maximum(sh["sigma"] * (S - m_s) / s_s, 0) ** 2
    for est, val, sample in [
        (S.mean(), m_s, S),
        (h.mean(), m_h, h),
        (vp2.mean(), m_v, vp2),
        ((w2 * (1 - h)).mean(), m_w, w2 * (1 - h)),
    ]:
        assert abs(est - val) < 4 * sample.std() / np.sqrt(S.size) + 1e-12
    assert S.std() == pytest.approx(s_s, rel=5e-3)


def test_centring_shapes():
    assert ENG.centring(0.2).shape == (5,)
    assert ENG.centring([[0.1, 0.2, 0.3]]).shape == (1, 3, 5)


def test_residual_matches_numpy_transcription():
    rng = np.random.default_rng(5)
    x = rng.uniform([-5, 0.5], [20, 5], (3000, 2))
    w = rng.standard_normal((3000, 2)) * 2
    np.testing.assert_allclose(ENG.residual(x, w), _residual_reference(x, w), atol=1e-11)


def _skew(a):
    return stats.skew(a, axis=0)


@pytest.mark.parametrize(("x", "b", "std", "skew", "corr"), RESIDUAL_CHECKS)
def test_residual_check_table_monte_carlo(x, b, std, skew, corr):
    rng = np.random.default_rng(20240601)
    w = rng.standard_normal((1_000_000, 2))
    r = ENG.residual(x, w)
    assert ENG.stress(x) == pytest.approx(b, abs=1e-4)
    s = r.std(axis=0)
    assert s[0] == pytest.approx(std[0], abs=0.02)
    assert s[1] == pytest.approx(std[1], abs=0.003)
    k = _skew(r)
    assert k[0] == pytest.approx(skew[0], abs=0.05)
    assert k[1] == pytest.approx(skew[1], abs=0.05)
    assert np.corrcoef(r.T)[0, 1] == pytest.approx(corr, abs=0.05)


@pytest.mark.parametrize(
    "x", [(7.0, 3.0), (2.0, 2.2), (13.0, 2.0), (10.0, 4.5), (4.0, 2.5), (-10.0, 0.8)]
)
def test_residual_zero_mean_monte_carlo(x):
    rng = np.random.default_rng(11)
    n = 400_000
    r = ENG.residual(x, rng.standard_normal((n, 2)))
    se = r.std(axis=0) / np.sqrt(n)
    assert np.all(np.abs(r.mean(axis=0)) < 4 * se), (r.mean(axis=0), se)


def test_residual_at_zero_noise_low_load():
    np.testing.assert_allclose(ENG.residual([2, 2.2], [0, 0]), [-1.24, 0.08], atol=0.01)


# --- plant step ----------------------------------------------------------------------------


def test_step_is_f_plus_residual_with_recomputed_dpmax():
    rng = np.random.default_rng(2)
    x = rng.uniform([3, 2, 0], [12, 4.5, 5], (500, 3))
    u = rng.uniform(ENG.INPUT_LOW, ENG.INPUT_HIGH, (500, 3))
    w = rng.standard_normal((500, 2))
    xn, mf = ENG.step(x, u, w)
    ca_imep = ENG.f(x, u)[:, :2] + ENG.residual(x, w)
    np.testing.assert_allclose(xn[:, :2], ca_imep, atol=1e-12)
    np.testing.assert_allclose(xn[:, 2], _dpmax(xn[:, 0], xn[:, 1]), rtol=1e-13)
    np.testing.assert_array_equal(mf, xn[:, 1] < 0.5)
    assert mf.dtype == np.bool_


def test_misfire_flag():
    # Low NVO with much ethanol misfires at once from the nominal steady state.
    x0 = ENG.steady_state(ENG.SAFE_INPUT)
    xn, mf = ENG.step(x0, [172, 0.5, 0.4], [0.0, 0.0])
    assert mf and xn[1] < 0.5 and xn[0] > 50
    _, ok = ENG.step(x0, ENG.SAFE_INPUT, np.random.default_rng(0).standard_normal((1000, 2)))
    assert not ok.any()


# --- shapes, broadcasting, validation ---------------------------------------------------


def test_broadcast_shapes():
    x = np.tile([7.0, 3.0, 2.5], (2, 1, 1))  # (2, 1, 3)
    u = np.tile(ENG.SAFE_INPUT, (4, 1))  # (4, 3)
    assert ENG.f(x, u).shape == (2, 4, 3)
    assert ENG.f([7, 3, 2.5], ENG.SAFE_INPUT).shape == (3,)
    w = np.zeros((5, 2, 4, 2))
    xn, mf = ENG.step(x, u, w)
    assert xn.shape == (5, 2, 4, 3) and mf.shape == (5, 2, 4)
    assert ENG.residual(x, np.zeros((3, 1, 1, 2))).shape == (3, 2, 1, 2)
    assert ENG.stress(x).shape == (2, 1)
    assert ENG.f(np.zeros((0, 3)), ENG.SAFE_INPUT).shape == (0, 3)
    # Broadcast rows equal the unbroadcast computation.
    np.testing.assert_array_equal(ENG.f(x, u)[1, 2], ENG.f(x[1, 0], u[2]))


def test_lists_and_non_contiguous_inputs():
    x = np.asfortranarray(np.tile([7.0, 3.0, 2.5], (4, 1)))
    y = ENG.f(x[::2], [[195, 0.735, 0.1]])
    np.testing.assert_allclose(y[0], F_CHECKS[0][2], atol=1e-5)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: ENG.f([7, 3], ENG.SAFE_INPUT), r"x: expected shape \(\.\.\., 3\)"),
        (lambda: ENG.f([7, 3, 2.5], [1, 2]), r"u: expected shape"),
        (lambda: ENG.f(np.zeros((2, 3)), np.zeros((3, 3))), "x, u: leading dimensions"),
        (lambda: ENG.f([7, np.nan, 2.5], ENG.SAFE_INPUT), "x: contains NaN"),
        (lambda: ENG.f([7, 3, 2.5], [195, np.inf, 0.1]), "u: contains NaN"),
        (lambda: ENG.residual([7, 3, 2, 1], [0, 0]), r"x: expected shape \(\.\.\., 2\) or"),
        (lambda: ENG.residual([7, 3], [0, 0, 0]), "w: expected shape"),
        (lambda: ENG.step([7, 3, 2], ENG.SAFE_INPUT, [np.nan, 0]), "w: contains NaN"),
        (lambda: ENG.step(np.zeros((2, 3)), ENG.SAFE_INPUT, np.zeros((3, 2))), "x, u, w:"),
        (lambda: ENG.steady_state(np.zeros((2, 3))), r"u: expected shape \(3,\)"),
        (lambda: ENG.steady_state([195, np.nan, 0.1]), "u: contains NaN"),
        (lambda: ENG.clip_inputs([1, 2]), "u: expected shape"),
        (lambda: ENG.stress(7.0), "x: expected shape"),
        (lambda: ENG.f("abc", ENG.SAFE_INPUT), "x: cannot convert"),
        (lambda: ENG.centring([0.1, np.nan]), "b: contains NaN"),
    ],
)
def test_bad_inputs(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_binding_validates_on_its_own():
    x = np.zeros((2, 3))
    with pytest.raises(ValueError, match=r"x: expected shape \(n, 3\)"):
        _core.engine_f(np.zeros((2, 2)), x)
    with pytest.raises(ValueError, match="u: expected shape"):
        _core.engine_f(x, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="C-contiguous"):
        _core.engine_f(np.zeros((3, 4))[:, :3], x[:1].repeat(3, 0))
    with pytest.raises(ValueError, match="x: contains NaN"):
        _core.engine_f(np.full((2, 3), np.nan), x)
    with pytest.raises(ValueError, match="w: contains NaN"):
        _core.engine_step(x, x, np.full((2, 2), np.inf))
    with pytest.raises(ValueError, match=r"u: expected shape \(3,\)"):
        _core.engine_steady_state(np.zeros(4))


# --- no NaN/inf for any finite input -------------------------------------------------------

_EXTREME = np.array([0.0, -1.0, 3.0, -400.0, 1e4, -1e4, 1e150, -1e150, 1e307, 1.7e308, -1.7e308])


def test_extreme_finite_inputs_give_finite_outputs():
    g = np.stack(np.meshgrid(_EXTREME, _EXTREME, _EXTREME, indexing="ij"), -1).reshape(-1, 3)
    for u in (g, ENG.SAFE_INPUT, [172, 0.5, 0.4]):
        assert np.isfinite(ENG.f(g, u)).all()
        for w in ([0.0, 0.0], [1.7e308, -1.7e308], g[:, :2]):
            xn, _ = ENG.step(g, u, w)
            assert np.isfinite(xn).all()
    assert np.isfinite(ENG.residual(g[:, :2], g[:, 1:])).all()
    assert np.isfinite(ENG.stress(g[:, :2])).all()


_finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


@settings(max_examples=300, deadline=None)
@given(
    x=arrays(np.float64, 3, elements=_finite),
    u=arrays(np.float64, 3, elements=_finite),
    w=arrays(np.float64, 2, elements=_finite),
)
def test_property_finite(x, u, w):
    assert np.isfinite(ENG.f(x, u)).all()
    xn, _ = ENG.step(x, u, w)
    assert np.isfinite(xn).all()
    assert np.isfinite(ENG.residual(x, w)).all()


# --- closed-loop sanity figure (benches/engine_closed_loop.py) ---------------------------


def test_closed_loop_sanity_figure():
    """One-step controller knowing f: var(CA50) ≈ 4.6–5.0 °CA², IMEP RMSE ≈ 0.13 bar."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[1] / "benches" / "engine_closed_loop.py"
    spec = importlib.util.spec_from_file_location("engine_closed_loop", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    var, rmse, misfires = mod.run(seed=0)
    assert 4.0 < var < 5.6
    assert 0.11 < rmse < 0.15
    assert misfires == 0


def test_raw_binding_rejects_fortran_order() -> None:
    """Fortran-order data would be read transposed: the binding must refuse it."""
    x = np.asfortranarray(np.array([[7.0, 3.0, 2.5], [2.0, 2.2, 2.0]]))
    u = np.ascontiguousarray(np.array([[195.0, 0.735, 0.1], [230.0, 0.58, 0.0]]))
    with pytest.raises(ValueError, match="x: array must be C-contiguous"):
        _core.engine_f(x, u)
