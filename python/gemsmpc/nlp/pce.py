"""Hermite polynomial chaos (paper: eqs. ls_problem, ls_solution, PCE_mean, PCE_variance) and
the sample sets of the OCP with their estimators (the one home of the estimator choice).

Basis: tensorised orthonormal probabilists' Hermite polynomials
``Phi_alpha(z) = prod_i He_{alpha_i}(z_i) / sqrt(alpha_i!)``, orthonormal under N(0, I).
Multi-indices are graded by total degree and, within a degree, in descending lexicographic
order; for dim 2, degree 2: (0,0), (1,0), (0,1), (2,0), (1,1), (0,2). Row 0 is the
constant, so row 0 of a coefficient matrix is the mean.

Projection (ridge least squares, eq. ls_solution)::

    A = (lam Phi^T G^2 Phi + W^2)^-1 lam Phi^T G^2,   G = diag(exp(-|z_j|^2 / 2)),

with ``W = diag(degree_weights[|alpha|])``. ``G`` is the standard normal density divided
by its peak value (docs/method.md, "PCE sample sets"), not the raw density. Coefficients of outputs
``nu (n, m)`` sampled at the draws are ``A @ nu (P, m)``; building ``A`` is offline work.

Estimators of the sample sets (``PceSettings.estimator``; docs/method.md, "Expectations must
be averages"): every expectation the OCP takes is row 0 of a set's ``A`` applied to its
samples, and the covariance is ``Σ_{p≥1} c_p c_pᵀ`` of the other rows.

- ``"cubature"`` (default): a positive cubature rule per step (:mod:`gemsmpc.nlp.cubature`;
  step 0: tensor Gauss–Hermite with ``degree0 + 1`` nodes per axis, 16 points; steps ≥ 1:
  the degree-5 simplex rule, 43 points in 5-D, for degree 2, the 2n-point degree-3 axis rule
  for degree 1 (each rule exact to twice the basis degree)), each rotated by its own seeded random
  rotation, and the *complete* spectral projection on it (:func:`spectral_projection`):
  row 0 is the rule's weights (≥ 0, sum 1), rows 1..P−1 the Hermite coefficients
  ``w_j Φ_p(z_j)``, the remaining rows an orthonormal completion, so that the covariance is
  the weighted sample covariance ``Σ_j w_j (x_j − m)(x_j − m)ᵀ``. The MMD uses the
  product-rule pair term (``pair_term == "product"``). ``n_draws``, ``lam`` and the ridge
  weights do not apply.
- ``"paper"``: the paper's fixed random draws and ridge regression (the rows of A have
  negative entries: row 0 is no average); the MMD uses the paper's singleton pair term.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from gemsmpc import _core
from gemsmpc.nlp import cubature

__all__ = [
    "ESTIMATORS",
    "PceSettings",
    "SampleSets",
    "basis",
    "build_sample_sets",
    "covariance",
    "mean",
    "multi_indices",
    "projection_matrix",
    "spectral_projection",
]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
Method = Literal["auto", "direct", "woodbury"]
Estimator = Literal["cubature", "paper"]
#: The estimators of the sample sets (module doc), the default first.
ESTIMATORS: tuple[str, ...] = ("cubature", "paper")


def _as_f64(name: str, a: npt.ArrayLike, ndim: int) -> F64:
    try:
        arr = np.ascontiguousarray(a, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: cannot convert to a float64 array ({e})") from e
    if arr.ndim != ndim:
        raise ValueError(f"{name}: expected a {ndim}-D array, got shape {arr.shape}")
    return arr


def _as_indices(indices: npt.ArrayLike) -> I64:
    arr = np.asarray(indices)
    if arr.ndim != 2:
        raise ValueError(f"indices: expected a (P, dim) array, got shape {arr.shape}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"indices: expected an integer array, got dtype {arr.dtype}")
    return np.ascontiguousarray(arr, dtype=np.int64)


def multi_indices(dim: int, degree: int) -> I64:
    """All multi-indices with total degree <= ``degree``: ``(P, dim)`` int64,
    ``P = C(dim + degree, degree)``, in the module's graded order."""
    if int(dim) != dim or dim < 1:
        raise ValueError(f"dim must be an integer >= 1, got {dim!r}")
    if int(degree) != degree or degree < 0:
        raise ValueError(f"degree must be an integer >= 0, got {degree!r}")
    return _core.pce_multi_indices(int(dim), int(degree))


def basis(z: npt.ArrayLike, indices: npt.ArrayLike) -> F64:
    """Orthonormal Hermite basis at the draws: ``z (n, dim)``, ``indices (P, dim)`` ->
    ``Phi (n, P)``."""
    return _core.pce_basis(_as_f64("z", z, 2), _as_indices(indices))


def projection_matrix(
    z: npt.ArrayLike,
    indices: npt.ArrayLike,
    lam: float,
    degree_weights: Sequence[float] | npt.ArrayLike,
    method: Method = "auto",
) -> F64:
    """Ridge projection matrix ``A (P, n)`` for draws ``z (n, dim)``.

    ``degree_weights`` has ``max |alpha| + 1`` positive entries (weight per total degree);
    ``lam > 0``. ``method``: "direct" factorises a P x P system, "woodbury" an n x n one,
    "auto" picks woodbury iff P > n. Raises ValueError on bad input, ArithmeticError if
    the system cannot be solved.
    """
    if method not in ("auto", "direct", "woodbury"):
        raise ValueError(f"method must be 'auto', 'direct' or 'woodbury', got {method!r}")
    try:
        lam_f = float(lam)
    except (TypeError, ValueError) as e:
        raise ValueError(f"lam must be a number, got {lam!r}") from e
    return _core.pce_projection_matrix(
        _as_f64("z", z, 2),
        _as_indices(indices),
        lam_f,
        _as_f64("degree_weights", degree_weights, 1),
        method,
    )


def spectral_projection(z: npt.ArrayLike, weights: npt.ArrayLike, indices: npt.ArrayLike) -> F64:
    """The complete spectral projection ``A (n, n)`` on a cubature rule: nodes ``z (n, dim)``,
    weights ``(n,)`` > 0 summing to 1, basis ``indices (P, dim)`` with P ≤ n.

    Rows ``0..P-1`` are ``w_j Φ_p(z_j)`` (row 0 = the weights, the expectation), rows
    ``P..n-1`` complete them to a basis orthonormal under the rule, so that
    ``AᵀA = diag(w)``: with ``c = A x``, ``c_0 = Σ_j w_j x_j`` and
    ``Σ_{p≥1} c_p c_pᵀ = Σ_j w_j (x_j − c_0)(x_j − c_0)ᵀ``, the rule's own mean and
    covariance. ValueError unless the basis is orthonormal under the rule (the rule must be
    exact to twice the basis degree) or the inputs are malformed.
    """
    zz = _as_f64("z", z, 2)
    w = _as_f64("weights", weights, 1)
    idx = _as_indices(indices)
    n = zz.shape[0]
    if w.shape != (n,) or np.any(~np.isfinite(w)) or np.any(w <= 0):
        raise ValueError(f"weights: expected {n} finite positive values, got shape {w.shape}")
    if abs(w.sum() - 1.0) > 1e-12:
        raise ValueError(f"weights: must sum to 1, got {w.sum()!r}")
    phi = basis(zz, idx)
    p = phi.shape[1]
    if p > n:
        raise ValueError(f"spectral projection: {p} basis functions but only {n} nodes")
    gram = phi.T @ (w[:, None] * phi)
    err = float(np.abs(gram - np.eye(p)).max())
    if err > 1e-9:
        raise ValueError(
            f"spectral projection: the basis is not orthonormal under the rule (error {err:.3g});"
            " the rule must be exact to twice the basis degree"
        )
    sw = np.sqrt(w)
    q, _ = np.linalg.qr(sw[:, None] * phi, mode="complete")
    rest = q[:, p:].T * sw[None, :]
    return np.ascontiguousarray(np.vstack([(w[:, None] * phi).T, rest]))


def _as_coeffs(coeffs: npt.ArrayLike) -> F64:
    c = np.asarray(coeffs, dtype=np.float64)
    if c.ndim == 1:
        c = c[:, None]
    if c.ndim != 2 or c.shape[0] < 1:
        raise ValueError(f"coeffs: expected shape (P, m) with P >= 1, got {c.shape}")
    if not np.all(np.isfinite(c)):
        raise ValueError("coeffs: contains NaN or infinity")
    return c


def mean(coeffs: npt.ArrayLike) -> F64:
    """Mean of a PCE (eq. PCE_mean): ``coeffs (P, m)`` -> row 0, shape ``(m,)``."""
    return _as_coeffs(coeffs)[0].copy()


def covariance(coeffs: npt.ArrayLike) -> F64:
    """Covariance of a PCE (eq. PCE_variance): ``coeffs (P, m)`` -> ``Xt^T Xt (m, m)``
    with ``Xt = coeffs[1:]`` (orthonormal basis)."""
    xt = _as_coeffs(coeffs)[1:]
    return xt.T @ xt


def _check_weights(name: str, weights: tuple[float, ...], degree: int) -> None:
    if len(weights) != degree + 1:
        raise ValueError(
            f"{name}: need one weight per total degree 0..{degree} "
            f"({degree + 1} entries), got {len(weights)}"
        )
    for w in weights:
        if not (np.isfinite(w) and w > 0):
            raise ValueError(f"{name}: weights must be finite and > 0, got {weights}")


def _check_int(name: str, value: int, minimum: int) -> None:
    if isinstance(value, bool) or int(value) != value or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")


@dataclass(frozen=True)
class PceSettings:
    """PCE settings of the OCP (paper, Setup section; docs/method.md, "PCE sample sets").

    Step 0 expands in the latent ``w`` (``n_w`` variables) only; steps >= 1 in the lifted
    ``(xi, w)`` with ``xi`` in R^n_xi first, then ``w`` (columns ``[:n_xi]`` and
    ``[n_xi:]`` of the draws). ``estimator`` (module doc): "cubature" (default) or "paper";
    ``n_draws*``, ``lam*``, ``weights*`` and ``method`` are the paper's regression settings
    and apply to "paper" only; "cubature" needs ``degree`` 1 or 2, and for degree 2
    ``2 <= n_xi + n_w <= 6``.
    """

    n_w: int = 2
    n_xi: int = 3
    n_draws0: int = 20
    degree0: int = 3
    lam0: float = 200.0
    weights0: tuple[float, ...] = (1.0, 0.3, 0.1, 0.03)
    n_draws: int = 45
    degree: int = 2
    lam: float = 2000.0
    weights: tuple[float, ...] = (1.0, 0.3, 0.1)
    method: Method = "auto"
    estimator: Estimator = "cubature"

    def __post_init__(self) -> None:
        _check_int("n_w", self.n_w, 1)
        _check_int("n_xi", self.n_xi, 0)
        _check_int("n_draws0", self.n_draws0, 1)
        _check_int("n_draws", self.n_draws, 1)
        _check_int("degree0", self.degree0, 0)
        _check_int("degree", self.degree, 0)
        for name in ("lam0", "lam"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        object.__setattr__(self, "weights0", tuple(float(w) for w in self.weights0))
        object.__setattr__(self, "weights", tuple(float(w) for w in self.weights))
        _check_weights("weights0", self.weights0, self.degree0)
        _check_weights("weights", self.weights, self.degree)
        if self.method not in ("auto", "direct", "woodbury"):
            raise ValueError(f"method must be 'auto', 'direct' or 'woodbury', got {self.method!r}")
        if self.estimator not in ESTIMATORS:
            raise ValueError(
                f"estimator must be one of {', '.join(map(repr, ESTIMATORS))}, "
                f"got {self.estimator!r}"
            )
        if self.estimator == "cubature":
            if self.degree > 2 or self.degree < 1:
                raise ValueError(
                    "estimator 'cubature': degree (steps >= 1) must be 1 or 2 (the rules "
                    f"make the basis orthonormal up to degree 2), got {self.degree}"
                )
            if self.degree == 2 and self.dim not in cubature.SIMPLEX_DIMS:
                raise ValueError(
                    "estimator 'cubature': the degree-5 rule has positive weights for "
                    f"2 <= n_xi + n_w <= 6, got n_xi + n_w = {self.dim}"
                )

    @property
    def pair_term(self) -> str:
        """The MMD's pair term for this estimator: "product" (cubature) or "paper"."""
        return "product" if self.estimator == "cubature" else "paper"

    @property
    def dim0(self) -> int:
        """Number of variables at step 0 (``n_w``)."""
        return self.n_w

    @property
    def dim(self) -> int:
        """Number of variables at steps >= 1 (``n_xi + n_w``)."""
        return self.n_xi + self.n_w


def _frozen(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class SampleSets:
    """Fixed draws and projection matrices of one OCP, built offline (arrays read-only).

    - ``z0 (n0, n_w)``, ``A0 (P0', n0)``, ``indices0 (P0, n_w)``: step 0.
    - ``z[i-1] (n, n_xi + n_w)``, ``A[i-1] (P', n)``, for steps ``i = 1..horizon-1``,
      one independent set per step; ``indices (P, n_xi + n_w)`` is shared.

    "paper": n0 = n_draws0, n = n_draws, P0' = P0, P' = P. "cubature": the rules' sizes
    (16 and 43 at the defaults) and the complete projection, P0' = n0, P' = n. Row 0 of every
    A is the set's expectation weights (:attr:`expectation_weights`).
    """

    settings: PceSettings
    seed: int
    horizon: int
    z0: F64
    A0: F64
    indices0: I64
    z: tuple[F64, ...]
    A: tuple[F64, ...]
    indices: I64

    @property
    def estimator(self) -> str:
        return self.settings.estimator

    @property
    def pair_term(self) -> str:
        """The MMD pair term that belongs to the estimator ("product" or "paper")."""
        return self.settings.pair_term

    @property
    def expectation_weights(self) -> tuple[F64, ...]:
        """Row 0 of A0, A[0], ...: the weights of every expectation at steps 1..horizon."""
        return (self.A0[0], *(a[0] for a in self.A))


def _cubature_sets(s: PceSettings, horizon: int, seed: int) -> SampleSets:
    """The "cubature" estimator's sets (module doc): rotations drawn from
    ``default_rng(seed)``, step 0 first, then steps 1..horizon-1 in order."""
    rng = np.random.default_rng(int(seed))
    idx0 = multi_indices(s.dim0, s.degree0)
    idx = multi_indices(s.dim, s.degree)
    nodes0, w0 = cubature.gauss_hermite(s.dim0, s.degree0 + 1)
    z0 = nodes0 @ cubature.random_rotation(s.dim0, rng).T
    a0 = spectral_projection(z0, w0, idx0)
    if s.degree <= 1:
        nodes, w = cubature.axis_degree3(s.dim)
    else:
        nodes, w = cubature.simplex_degree5(s.dim)
    zs: list[F64] = []
    As: list[F64] = []
    for _ in range(1, int(horizon)):
        zi = nodes @ cubature.random_rotation(s.dim, rng).T
        zs.append(_frozen(np.ascontiguousarray(zi)))
        As.append(_frozen(spectral_projection(zi, w, idx)))
    return SampleSets(
        settings=s,
        seed=int(seed),
        horizon=int(horizon),
        z0=_frozen(np.ascontiguousarray(z0)),
        A0=_frozen(a0),
        indices0=_frozen(idx0),
        z=tuple(zs),
        A=tuple(As),
        indices=_frozen(idx),
    )


def build_sample_sets(
    settings: PceSettings | None = None, horizon: int = 4, seed: int = 20250101
) -> SampleSets:
    """The fixed sample sets and their projection matrices of ``settings.estimator``.

    Deterministic in ``seed`` via ``numpy.random.default_rng(seed)``. "paper": ``z0`` is drawn
    first, then ``z[0], z[1], ...`` for steps 1..horizon-1 in order, each an independent
    standard-normal draw (no draws are shared between steps). "cubature": the same stream
    draws one random rotation of the rule per set, in the same order.
    """
    s = PceSettings() if settings is None else settings
    if not isinstance(s, PceSettings):
        raise ValueError(f"settings must be a PceSettings, got {type(s).__name__}")
    _check_int("horizon", horizon, 1)
    _check_int("seed", seed, 0)
    if s.estimator == "cubature":
        return _cubature_sets(s, int(horizon), int(seed))
    rng = np.random.default_rng(int(seed))
    idx0 = multi_indices(s.dim0, s.degree0)
    idx = multi_indices(s.dim, s.degree)
    z0 = rng.standard_normal((s.n_draws0, s.dim0))
    a0 = projection_matrix(z0, idx0, s.lam0, s.weights0, s.method)
    zs: list[F64] = []
    As: list[F64] = []
    for _ in range(1, int(horizon)):
        zi = rng.standard_normal((s.n_draws, s.dim))
        zs.append(_frozen(zi))
        As.append(_frozen(projection_matrix(zi, idx, s.lam, s.weights, s.method)))
    return SampleSets(
        settings=s,
        seed=int(seed),
        horizon=int(horizon),
        z0=_frozen(z0),
        A0=_frozen(a0),
        indices0=_frozen(idx0),
        z=tuple(zs),
        A=tuple(As),
        indices=_frozen(idx),
    )
