"""Typed constructors of the Rust NLPs (:class:`gemsmpc._core.SampleOcp`,
:class:`gemsmpc._core.MeanOcp`), the Cantelli factor and the lower-triangle packing of L.

Everything is in normalised units. Boxes are ``(3, 2)`` arrays of (low, high) rows (±inf
allowed); weight matrices are ``(3, 3)`` symmetric or their diagonal ``(3,)``. The Cantelli
factor is ``kappa = sqrt((1 - eps) / eps)`` (paper default eps = 0.95, kappa ≈ 0.229).

Layouts (see the stubs of ``gemsmpc._core`` for the constraint order):

- ``SampleOcp``: ``v = [u_0; (xbar_i, L_i, K_i, u_i) for i = 1..N-1; s]``, L_i as the row-major
  lower triangle (L00, L10, L11, L20, L21, L22), K_i row-major 3×3.
- ``MeanOcp``: ``v = [u_0; (x_i, u_i) for i = 1..N-1; x_N; s]``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, Protocol

import numpy as np
import numpy.typing as npt

from gemsmpc import _core
from gemsmpc._core import MeanOcp, Mlp, SampleOcp

__all__ = [
    "DEFAULT_KERNEL_SMOOTHING",
    "MMD_KERNELS",
    "MeanOcp",
    "SampleOcp",
    "kappa",
    "mmd_kernel_values",
    "mean_ocp",
    "pair_term_of",
    "sample_ocp",
    "tri_to_mat",
    "mat_to_tri",
]

F64 = npt.NDArray[np.float64]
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
    ``z[i] (n, 3 + n_w)``, ``A[i] (P, n)`` for steps i = 1..N-1."""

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


def _f64(name: str, a: npt.ArrayLike, shape: tuple[int, ...] | None = None) -> F64:
    arr = np.ascontiguousarray(a, dtype=np.float64)
    if shape is not None and arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    return arr


def _matrix(name: str, m: npt.ArrayLike | None) -> F64 | None:
    if m is None:
        return None
    a = np.asarray(m, dtype=np.float64)
    if a.shape == (3,):
        a = np.diag(a)
    if a.shape != (3, 3):
        raise ValueError(f"{name}: expected shape (3, 3) or (3,), got {a.shape}")
    return np.ascontiguousarray(a)


def _box(name: str, box: npt.ArrayLike) -> tuple[F64, F64]:
    b = np.asarray(box, dtype=np.float64)
    if b.shape != (3, 2):
        raise ValueError(f"{name}: expected shape (3, 2) of (low, high) rows, got {b.shape}")
    return np.ascontiguousarray(b[:, 0]), np.ascontiguousarray(b[:, 1])


def sample_ocp(
    kind: Literal["gem", "pc"],
    fhat: Mlp,
    decoder: Mlp,
    sample_sets: SampleSetsLike,
    *,
    x_box: npt.ArrayLike,
    u_box: npt.ArrayLike,
    eps_x: float = 0.95,
    eps_u: float = 0.95,
    rho: float = 1e3,
    bandwidth: float = 2.5,
    kernel: MmdKernelName = "gaussian",
    kernel_smoothing: float = DEFAULT_KERNEL_SMOOTHING,
    covariance: Literal["equality", "frobenius"] = "equality",
    frobenius_weight: float = 1e2,
    q: npt.ArrayLike | None = None,
    r: npt.ArrayLike | None = None,
    q_t: npt.ArrayLike | None = None,
    sigma_smoothing: float = 1e-6,
    pair_term: Literal["paper", "product"] | None = None,
    saturation: npt.ArrayLike | None = None,
    jitter: float = 0.0,
) -> SampleOcp:
    """The GEM-SMPC / PC-SMPC NLP for models ``fhat`` (6 → 3) and ``decoder`` (n_w + 2 → 2).

    The horizon is ``len(sample_sets.z) + 1``. Parameters start at zero: call
    ``set_parameters(x0, x_ref, u_trim)`` before evaluating. ``pair_term``: the MMD's pair
    term, by default the one of the sets' estimator (:func:`pair_term_of`). ``kernel``: the
    MMD kernel (:data:`MMD_KERNELS`; :func:`mmd_kernel_values`), ``bandwidth`` its h and
    ``kernel_smoothing`` the ε of δ = ε h (energy, laplacian).
    ``saturation``: None (unsaturated sample inputs) or the half-widths δ (3,) of the smooth
    saturation of the sample inputs to ``u_box`` (normalised units; see the ``_core`` stub).
    ``jitter``: ε ≥ 0 added to the diagonal of the matched covariance (normalised variance).
    """
    x_lo, x_hi = _box("x_box", x_box)
    u_lo, u_hi = _box("u_box", u_box)
    z = [_f64(f"z[{i}]", zi) for i, zi in enumerate(sample_sets.z)]
    a = [_f64(f"A[{i}]", ai) for i, ai in enumerate(sample_sets.A)]
    return SampleOcp(
        kind,
        fhat,
        decoder,
        _f64("z0", sample_sets.z0),
        _f64("A0", sample_sets.A0),
        z,
        a,
        x_lo,
        x_hi,
        u_lo,
        u_hi,
        kappa_x=kappa(eps_x),
        kappa_u=kappa(eps_u),
        rho=float(rho),
        bandwidth=float(bandwidth),
        kernel=kernel,
        kernel_smoothing=float(kernel_smoothing),
        sigma_smoothing=float(sigma_smoothing),
        covariance=covariance,
        frobenius_weight=float(frobenius_weight),
        q=_matrix("q", q),
        r=_matrix("r", r),
        q_t=_matrix("q_t", q_t),
        pair_term=pair_term_of(sample_sets) if pair_term is None else pair_term,
        saturation=None if saturation is None else _f64("saturation", saturation, (3,)),
        jitter=float(jitter),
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
    *,
    x_box: npt.ArrayLike,
    u_box: npt.ArrayLike,
    rho: float = 1e3,
    q: npt.ArrayLike | None = None,
    r: npt.ArrayLike | None = None,
    q_t: npt.ArrayLike | None = None,
    residual_a: npt.ArrayLike | None = None,
    residual_b: npt.ArrayLike | None = None,
) -> MeanOcp:
    """The mean-only NLP (NMPC: no residual; Gaussian SMPC: ``a (2,)``, ``B (2, 2)``)."""
    x_lo, x_hi = _box("x_box", x_box)
    u_lo, u_hi = _box("u_box", u_box)
    return MeanOcp(
        fhat,
        int(horizon),
        x_lo,
        x_hi,
        u_lo,
        u_hi,
        rho=float(rho),
        q=_matrix("q", q),
        r=_matrix("r", r),
        q_t=_matrix("q_t", q_t),
        residual_a=None if residual_a is None else _f64("residual_a", residual_a, (2,)),
        residual_b=None if residual_b is None else _f64("residual_b", residual_b, (2, 2)),
    )


def tri_to_mat(l6: npt.ArrayLike) -> F64:
    """Row-major lower triangle (6,) → (3, 3)."""
    v = np.asarray(l6, dtype=np.float64)
    m = np.zeros((3, 3))
    for k, (i, j) in enumerate(TRI):
        m[i, j] = v[k]
    return m


def mat_to_tri(m: npt.ArrayLike) -> F64:
    """(3, 3) → row-major lower triangle (6,)."""
    a = np.asarray(m, dtype=np.float64)
    return np.array([a[i, j] for i, j in TRI])
