"""Typed constructors of the Rust NLPs (:class:`gemsmpc._core.SampleOcp`,
:class:`gemsmpc._core.MeanOcp`), the Cantelli factor and the lower-triangle packing of L.

Everything is in normalised units; the dimensions come from the networks: f̂ maps
``n_x + n_u → n_x`` and the decoder ``n_w + n_r → n_r`` (the residual acts on the ``n_r``
states ``residual``). Boxes are ``(n_x, 2)`` and ``(n_u, 2)`` arrays of (low, high) rows (±inf
allowed); weight matrices are ``(n, n)`` symmetric or their diagonal ``(n,)``. The Cantelli
factor is ``kappa = sqrt((1 - eps) / eps)`` (paper default eps = 0.95, kappa ≈ 0.229).
Every option of both NLPs and both backends (this module and :mod:`gemsmpc.nlp.casadi_ref`)
is one :class:`OcpOptions`; the constructors take it, or its fields as keywords.

Layouts (see the stubs of ``gemsmpc._core`` for the constraint order):

- ``SampleOcp``: ``v = [u_0; (xbar_i, L_i, K_i, u_i) for i = 1..N-1; s]``, L_i as the row-major
  lower triangle (L00, L10, L11, L20, ...; :func:`tri_index`), K_i row-major n_u × n_x,
  s (n_x + n_u).
- ``MeanOcp``: ``v = [u_0; (x_i, u_i) for i = 1..N-1; x_N; s]``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from typing import Any, Literal, Protocol

import numpy as np
import numpy.typing as npt

from gemsmpc import _core
from gemsmpc._core import MeanOcp, Mlp, SampleOcp

__all__ = [
    "DEFAULT_KERNEL_SMOOTHING",
    "MMD_KERNELS",
    "MeanOcp",
    "OcpDims",
    "OcpOptions",
    "SampleOcp",
    "kappa",
    "mmd_kernel_values",
    "mean_ocp",
    "pair_term_of",
    "sample_ocp",
    "tri_index",
    "tri_to_mat",
    "mat_to_tri",
]

F64 = npt.NDArray[np.float64]
#: The lower triangle of a 3 × 3 matrix in storage order (the engine's; `tri_index(n)`).
TRI = ((0, 0), (1, 0), (1, 1), (2, 0), (2, 1), (2, 2))

#: The MMD kernels of the GEM objective, by name (the Rust core's `ocp::kernel`, their one
#: home; formulas in :func:`mmd_kernel_values` and docs/method.md, "The MMD kernel").
MMD_KERNELS: tuple[str, ...] = tuple(_core.MMD_KERNELS)
#: Default smoothing ε = δ/h of the energy and Laplacian kernels (δ = ε h).
DEFAULT_KERNEL_SMOOTHING: float = float(_core.DEFAULT_KERNEL_SMOOTHING)
MmdKernelName = Literal["gaussian", "energy", "laplacian"]


class SampleSetsLike(Protocol):
    """What :func:`sample_ocp` reads from a sample-set object (e.g.
    ``gemsmpc.nlp.pce.build_sample_sets``): ``z0 (n0, n_w)``, ``A0 (P0, n0)``,
    ``z[i] (n, n_x + n_w)``, ``A[i] (P, n)`` for steps i = 1..N-1."""

    @property
    def z0(self) -> F64: ...
    @property
    def A0(self) -> F64: ...
    @property
    def z(self) -> Sequence[F64]: ...
    @property
    def A(self) -> Sequence[F64]: ...


def kappa(eps: float) -> float:
    """Cantelli factor sqrt((1 - eps)/eps) for a chance level eps in (0, 1] (the Rust core's
    `cantelli_kappa`, the one home of the formula; ValueError otherwise)."""
    return float(_core.cantelli_kappa(float(eps)))


@dataclass(frozen=True)
class OcpOptions:
    """Every option of the OCP NLPs, shared by both NLPs and both backends (Rust:
    :func:`sample_ocp`, :func:`mean_ocp`; CasADi: ``casadi_ref.sample_nlp``,
    ``casadi_ref.mean_nlp``), normalised units.

    ``x_box (n_x, 2)``, ``u_box (n_u, 2)``: (low, high) rows. Sample OCP only: ``eps_x``,
    ``eps_u`` the Cantelli levels of the state and input rows; ``bandwidth``, ``kernel``,
    ``kernel_smoothing`` the MMD kernel (:data:`MMD_KERNELS`; :func:`mmd_kernel_values`);
    ``covariance`` "equality" or "frobenius" (with ``frobenius_weight``);
    ``sigma_smoothing`` the smoothing of the chance rows' standard deviations; ``pair_term``
    the MMD's pair term (None: the sample sets', :func:`pair_term_of`); ``saturation`` None
    or the half-widths δ (n_u,) of the smooth saturation of the sample inputs; ``jitter``
    ε ≥ 0 added to the diagonal of the matched covariance. Both: ``rho`` the slack penalty;
    ``q (n_x, n_x)``, ``r (n_u, n_u)``, ``q_t (n_x, n_x)`` the weights or their diagonals
    (None: the core's defaults); ``residual`` the state indices of the residual (None: the
    first n_r states). Mean OCP only: ``residual_a (n_r,)``, ``residual_b (n_r, n_r)``, the
    linear-Gaussian residual's mean a + B x[residual] (Gaussian SMPC; None: no residual).
    """

    x_box: Any
    u_box: Any
    eps_x: float = 0.95
    eps_u: float = 0.95
    rho: float = 1e3
    bandwidth: float = 2.5
    kernel: MmdKernelName = "gaussian"
    kernel_smoothing: float = DEFAULT_KERNEL_SMOOTHING
    covariance: Literal["equality", "frobenius"] = "equality"
    frobenius_weight: float = 1e2
    q: Any = None
    r: Any = None
    q_t: Any = None
    sigma_smoothing: float = 1e-6
    pair_term: Literal["paper", "product"] | None = None
    saturation: Any = None
    jitter: float = 0.0
    residual: Sequence[int] | None = None
    residual_a: Any = None
    residual_b: Any = None


#: The option names (the keywords of every constructor).
OPTION_NAMES: tuple[str, ...] = tuple(f.name for f in fields(OcpOptions))


def ocp_options(options: OcpOptions | None, keywords: dict[str, Any]) -> OcpOptions:
    """`options` with `keywords` over them (or the keywords alone); ValueError naming an
    unknown keyword or a missing box."""
    bad = sorted(set(keywords) - set(OPTION_NAMES))
    if bad:
        raise ValueError(f"unknown OCP option(s) {', '.join(bad)} (known: "
                         f"{', '.join(OPTION_NAMES)})")
    if options is None:
        missing = [k for k in ("x_box", "u_box") if k not in keywords]
        if missing:
            raise ValueError(f"OCP options: give {' and '.join(missing)}")
        return OcpOptions(**keywords)
    if not isinstance(options, OcpOptions):
        raise ValueError(f"options: expected an OcpOptions, got {type(options).__name__}")
    return replace(options, **keywords) if keywords else options


@dataclass(frozen=True)
class OcpDims:
    """The dimensions of an OCP from its networks: n_x states, n_u inputs, the residual's
    state indices (n_r of them) and the decoder's latent dimension n_w (0: no decoder)."""

    n_x: int
    n_u: int
    residual: tuple[int, ...]
    n_w: int = 0

    @property
    def n_r(self) -> int:
        return len(self.residual)

    @property
    def n_tri(self) -> int:
        """Entries of the lower triangle of an n_x × n_x matrix."""
        return self.n_x * (self.n_x + 1) // 2


def fhat_dims(fhat: Any) -> tuple[int, int]:
    """(n_x, n_u) of the prediction model f̂: R^{n_x + n_u} → R^{n_x}."""
    n_in, n_out = int(fhat.n_in), int(fhat.n_out)
    if n_out < 1 or n_in <= n_out:
        raise ValueError(f"fhat: expected (n_in, n_out) = (n_x + n_u, n_x) with n_u >= 1, "
                         f"got ({n_in}, {n_out}) (not a prediction model)")
    return n_out, n_in - n_out


def _residual(residual: Sequence[int] | None, n_r: int, n_x: int) -> tuple[int, ...]:
    res = tuple(range(n_r)) if residual is None else tuple(int(k) for k in residual)
    if not res or list(res) != sorted(set(res)) or res[-1] >= n_x or res[0] < 0:
        raise ValueError(f"residual: expected sorted unique state indices < n_x = {n_x}, "
                         f"got {list(res)}")
    if len(res) != n_r:
        raise ValueError(f"residual: {len(res)} states {list(res)}, but the residual model "
                         f"has n_r = {n_r} outputs")
    return res


def sample_dims(fhat: Any, decoder: Any, residual: Sequence[int] | None = None) -> OcpDims:
    """The dimensions of a sample OCP on f̂ and the decoder ([w (n_w), x[residual] (n_r)]
    → n_r); ValueError naming the dimension that does not fit."""
    n_x, n_u = fhat_dims(fhat)
    n_r = int(decoder.n_out)
    res = _residual(residual, n_r, n_x)
    n_w = int(decoder.n_in) - n_r
    if n_w < 1:
        raise ValueError(f"decoder: expected (n_in, n_out) = (n_w + n_r, n_r) = (n_w + {n_r}, "
                         f"{n_r}) with n_w >= 1, got ({int(decoder.n_in)}, {n_r})")
    return OcpDims(n_x, n_u, res, n_w)


def mean_dims(fhat: Any, options: OcpOptions) -> OcpDims:
    """The dimensions of a mean OCP: the residual's n_r from `residual_a` (or `residual_b`,
    or `residual`; none: no residual, every state nominally)."""
    n_x, n_u = fhat_dims(fhat)
    src = options.residual_a if options.residual_a is not None else options.residual_b
    if src is not None:
        n_r = int(np.shape(src)[0]) if np.ndim(src) >= 1 else 0
    elif options.residual is not None:
        n_r = len(options.residual)
    else:
        return OcpDims(n_x, n_u, tuple(range(n_x)))
    return OcpDims(n_x, n_u, _residual(options.residual, n_r, n_x))


def _f64(name: str, a: npt.ArrayLike, shape: tuple[int, ...] | None = None,
         dims: str = "") -> F64:
    arr = np.ascontiguousarray(a, dtype=np.float64)
    if shape is not None and arr.shape != shape:
        what = f" = {dims}" if dims else ""
        raise ValueError(f"{name}: expected shape {shape}{what}, got {arr.shape}")
    return arr


def _matrix(name: str, m: npt.ArrayLike | None, n: int = 3, dim: str = "n") -> F64 | None:
    if m is None:
        return None
    a = np.asarray(m, dtype=np.float64)
    if a.shape == (n,):
        a = np.diag(a)
    if a.shape != (n, n):
        raise ValueError(f"{name}: expected shape ({n}, {n}) = ({dim}, {dim}) or ({n},), "
                         f"got {a.shape}")
    return np.ascontiguousarray(a)


def _box(name: str, box: npt.ArrayLike, n: int = 3, dim: str = "n") -> tuple[F64, F64]:
    b = np.asarray(box, dtype=np.float64)
    if b.shape != (n, 2):
        raise ValueError(f"{name}: expected shape ({n}, 2) = ({dim}, 2) of (low, high) rows, "
                         f"got {b.shape}")
    return np.ascontiguousarray(b[:, 0]), np.ascontiguousarray(b[:, 1])


def checked_arrays(o: OcpOptions, d: OcpDims) -> dict[str, Any]:
    """The options' arrays checked against the dimensions: boxes (x_lo, x_hi, u_lo, u_hi),
    the weights q, r, q_t (None where not given) and the saturation widths (or None)."""
    try:
        x_lo, x_hi = _box("x_box", o.x_box, d.n_x, "n_x")
        u_lo, u_hi = _box("u_box", o.u_box, d.n_u, "n_u")
        sat = o.saturation
        return {
            "x_lo": x_lo, "x_hi": x_hi, "u_lo": u_lo, "u_hi": u_hi,
            "q": _matrix("q", o.q, d.n_x, "n_x"),
            "r": _matrix("r", o.r, d.n_u, "n_u"),
            "q_t": _matrix("q_t", o.q_t, d.n_x, "n_x"),
            "saturation": None if sat is None else _f64("saturation", sat, (d.n_u,), "(n_u,)"),
        }
    except ValueError as exc:
        raise ValueError(f"{exc} (n_x = {d.n_x}, n_u = {d.n_u} from the prediction model "
                         "f̂)") from None


def _residual_keyword(d: OcpDims, default: tuple[int, ...]) -> dict[str, Any]:
    """The binding's `residual` keyword, given only when it is not the binding's default
    (the residual on the first n_r states)."""
    return {} if d.residual == default else {"residual": list(d.residual)}


def sample_ocp(
    kind: Literal["gem", "pc"],
    fhat: Mlp,
    decoder: Mlp,
    sample_sets: SampleSetsLike,
    options: OcpOptions | None = None,
    **keywords: Any,
) -> SampleOcp:
    """The GEM-SMPC / PC-SMPC NLP for models ``fhat`` (n_x + n_u → n_x) and ``decoder``
    (n_w + n_r → n_r), with ``options`` (:class:`OcpOptions`) or its fields as keywords
    (over ``options`` if both).

    The horizon is ``len(sample_sets.z) + 1``. Parameters start at zero: call
    ``set_parameters(x0, x_ref, u_trim)`` before evaluating. ``pair_term``: the MMD's pair
    term, by default the one of the sets' estimator (:func:`pair_term_of`).
    """
    o = ocp_options(options, keywords)
    d = sample_dims(fhat, decoder, o.residual)
    a = checked_arrays(o, d)
    z = [_f64(f"z[{i}]", zi) for i, zi in enumerate(sample_sets.z)]
    pa = [_f64(f"A[{i}]", ai) for i, ai in enumerate(sample_sets.A)]
    return SampleOcp(
        kind,
        fhat,
        decoder,
        _f64("z0", sample_sets.z0),
        _f64("A0", sample_sets.A0),
        z,
        pa,
        a["x_lo"],
        a["x_hi"],
        a["u_lo"],
        a["u_hi"],
        kappa_x=kappa(o.eps_x),
        kappa_u=kappa(o.eps_u),
        rho=float(o.rho),
        bandwidth=float(o.bandwidth),
        kernel=o.kernel,
        kernel_smoothing=float(o.kernel_smoothing),
        sigma_smoothing=float(o.sigma_smoothing),
        covariance=o.covariance,
        frobenius_weight=float(o.frobenius_weight),
        q=a["q"],
        r=a["r"],
        q_t=a["q_t"],
        pair_term=pair_term_of(sample_sets) if o.pair_term is None else o.pair_term,
        saturation=a["saturation"],
        jitter=float(o.jitter),
        **_residual_keyword(d, tuple(range(d.n_r))),
    )


def mmd_kernel_values(
    kernel: str, s: npt.ArrayLike, h: float, smoothing: float = DEFAULT_KERNEL_SMOOTHING
) -> F64:
    """φ(s) of the MMD kernel ``kernel`` (one of :data:`MMD_KERNELS`) at squared distances
    ``s = ‖x − y‖²`` (any shape, normalised units²), bandwidth ``h`` and smoothing
    ``δ = smoothing · h``, with ``r = sqrt(s + δ²)``: "gaussian" ``exp(−s/(2h²))``, "energy"
    ``(δ − r)/h``, "laplacian" ``exp(−(r − δ)/h)`` (numpy twin of the Rust core's
    ``ocp::kernel``; ValueError for an unknown name)."""
    s = np.asarray(s, dtype=np.float64)
    if kernel == "gaussian":
        return np.exp(s * (-0.5 / (h * h)))
    d = smoothing * h
    r = np.sqrt(s + d * d)
    if kernel == "energy":
        return (d - r) / h
    if kernel == "laplacian":
        return np.exp((d - r) / h)
    raise ValueError(f"kernel: expected one of {', '.join(map(repr, MMD_KERNELS))}, got {kernel!r}")


def pair_term_of(sample_sets: SampleSetsLike) -> str:
    """The MMD pair term of a sample-set object: its ``pair_term`` attribute (the estimator's,
    `gemsmpc.nlp.pce.SampleSets`), "paper" for objects without one."""
    return str(getattr(sample_sets, "pair_term", "paper"))


def mean_ocp(
    fhat: Mlp,
    horizon: int,
    options: OcpOptions | None = None,
    **keywords: Any,
) -> MeanOcp:
    """The mean-only NLP (NMPC: no residual; Gaussian SMPC: ``residual_a (n_r,)``,
    ``residual_b (n_r, n_r)`` on the states ``residual``), with ``options``
    (:class:`OcpOptions`; the sample-only options are not used) or its fields as keywords."""
    o = ocp_options(options, keywords)
    d = mean_dims(fhat, o)
    a = checked_arrays(o, d)
    dim = f"({d.n_r},) = (n_r,)"
    ra = None if o.residual_a is None else _f64("residual_a", o.residual_a, (d.n_r,), dim)
    rb = None if o.residual_b is None else _f64(
        "residual_b", o.residual_b, (d.n_r, d.n_r), f"({d.n_r}, {d.n_r}) = (n_r, n_r)"
    )
    default = tuple(range(d.n_r)) if (ra is not None or rb is not None) else d.residual
    return MeanOcp(
        fhat,
        int(horizon),
        a["x_lo"],
        a["x_hi"],
        a["u_lo"],
        a["u_hi"],
        rho=float(o.rho),
        q=a["q"],
        r=a["r"],
        q_t=a["q_t"],
        residual_a=ra,
        residual_b=rb,
        **_residual_keyword(d, default),
    )


def tri_index(n: int) -> tuple[tuple[int, int], ...]:
    """The lower triangle (a, b), a >= b, of an n × n matrix in storage order: row by row
    ((0, 0), (1, 0), (1, 1), (2, 0), ...), n (n + 1) / 2 entries (`TRI` for n = 3)."""
    if n == 3:
        return TRI
    return tuple((a, b) for a in range(n) for b in range(a + 1))


def tri_side(entries: int) -> int:
    """n of a lower triangle with `entries` = n (n + 1) / 2 entries; ValueError otherwise."""
    n = int(round((np.sqrt(8.0 * entries + 1.0) - 1.0) / 2.0))
    if n < 1 or n * (n + 1) // 2 != entries:
        raise ValueError(f"a lower triangle has n (n + 1)/2 entries, got {entries}")
    return n


def tri_to_mat(lt: npt.ArrayLike) -> F64:
    """Row-major lower triangle (n (n + 1)/2,) → (n, n)."""
    v = np.asarray(lt, dtype=np.float64)
    n = tri_side(v.size)
    m = np.zeros((n, n))
    for k, (i, j) in enumerate(tri_index(n)):
        m[i, j] = v[k]
    return m


def mat_to_tri(m: npt.ArrayLike) -> F64:
    """(n, n) → row-major lower triangle (n (n + 1)/2,)."""
    a = np.asarray(m, dtype=np.float64)
    return np.array([a[i, j] for i, j in tri_index(a.shape[0])])
