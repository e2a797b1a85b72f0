"""Positive cubature rules for the standard normal law N(0, I_dim): nodes and weights ≥ 0
summing to 1, exact for every polynomial up to a stated total degree.

- :func:`simplex_degree5` — the degree-5 rule on the regular simplex (Mysovskikh's
  construction, Stroud's family E_n^{r²} 5): the centre, the 2(n+1) points ±r v_k on the
  simplex vertices v_k and the n(n+1) points ±r m_kl on the normalised edge midpoints
  m_kl ∝ v_k + v_l, with r² = n + 2; n² + 3n + 3 points (43 in 5-D). Its weights are positive
  for 2 ≤ n ≤ 6 (centre 2/(n+2); at n = 7 the vertex weight is 0, beyond it negative), unlike
  the classic fully symmetric degree-5 rule with 2n² + 1 points, whose axis weight
  (4 − n)/(2(n+2)²) is negative for n ≥ 5.
- :func:`axis_degree3` — the 2n points ±√n e_i with weights 1/(2n): degree 3 (the smallest
  positive rule of that degree on the axes; the unscented transform's sigma points without a
  centre).
- :func:`gauss_hermite` — the tensor probabilists' Gauss–Hermite rule, q nodes per axis,
  exact to degree 2q − 1 in each variable (q^dim points).

Both are exact for total degree d under any rotation of the nodes (the law is rotation
invariant), which is how independent rules per prediction step are made
(:func:`random_rotation`). The weights are solved from the moment equations and every rule is
checked against the Gaussian moments before it is returned (ValueError otherwise), so a rule
that is not what it claims never reaches the OCP.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import numpy.typing as npt
from numpy.polynomial import hermite_e

__all__ = [
    "axis_degree3",
    "check_exactness",
    "gauss_hermite",
    "random_rotation",
    "simplex_degree5",
]

F64 = npt.NDArray[np.float64]

#: Dimensions in which the simplex degree-5 rule has strictly positive weights.
SIMPLEX_DIMS = range(2, 7)


def _gaussian_moment(exponents: tuple[int, ...]) -> float:
    """E Π z_i^{k_i} under N(0, I): Π (k_i − 1)!! for even k_i, 0 if any k_i is odd."""
    out = 1.0
    for k in exponents:
        if k % 2:
            return 0.0
        out *= math.prod(range(k - 1, 0, -2))
    return out


def _monomials(dim: int, degree: int) -> list[tuple[int, ...]]:
    return [e for e in itertools.product(range(degree + 1), repeat=dim) if sum(e) <= degree]


def check_exactness(nodes: F64, weights: F64, degree: int, tol: float = 1e-10) -> float:
    """Largest error of the rule over all monomials of total degree ≤ `degree` (scaled by
    the moment's size); ValueError if it exceeds `tol` or a weight is negative."""
    if np.any(weights < 0):
        raise ValueError(f"cubature rule has a negative weight ({weights.min():.3g})")
    err = 0.0
    for e in _monomials(nodes.shape[1], degree):
        approx = float(weights @ np.prod(nodes ** np.array(e), axis=1))
        exact = _gaussian_moment(e)
        err = max(err, abs(approx - exact) / max(1.0, abs(exact)))
    if err > tol:
        raise ValueError(f"cubature rule is not exact to degree {degree} (error {err:.3g})")
    return err


def _regular_simplex(n: int) -> F64:
    """The n + 1 unit vertices of a regular simplex centred at 0 in R^n, (n + 1, n)."""
    e = np.eye(n + 1) - 1.0 / (n + 1)
    q, _ = np.linalg.qr(e[:, :n])
    v = e @ q
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def simplex_degree5(dim: int) -> tuple[F64, F64]:
    """The degree-5 simplex rule in `dim` dimensions (module doc): nodes (n² + 3n + 3, dim),
    weights (same length) > 0 summing to 1. ValueError for dim outside 2..6."""
    if dim not in SIMPLEX_DIMS:
        raise ValueError(
            f"the degree-5 simplex rule has positive weights in 2..6 dimensions, not {dim}"
        )
    n = dim
    v = _regular_simplex(n)
    mid = np.array([v[i] + v[j] for i, j in itertools.combinations(range(n + 1), 2)])
    mid /= np.linalg.norm(mid, axis=1, keepdims=True)
    r = math.sqrt(n + 2.0)
    orbits = [np.zeros((1, n)), r * np.vstack([v, -v]), r * np.vstack([mid, -mid])]
    # One weight per orbit from the moment equations up to degree 5 (a consistent system).
    mons = _monomials(n, 5)
    m = np.array([[np.prod(o ** np.array(e), axis=1).sum() for o in orbits] for e in mons])
    rhs = np.array([_gaussian_moment(e) for e in mons])
    w_orbit = np.linalg.lstsq(m, rhs, rcond=None)[0]
    nodes = np.vstack(orbits)
    weights = np.concatenate([np.full(len(o), w) for o, w in zip(orbits, w_orbit, strict=True)])
    if np.any(weights <= 0):
        raise ValueError(f"simplex rule in {dim}-D has a non-positive weight")
    check_exactness(nodes, weights, 5)
    return nodes, weights


def axis_degree3(dim: int) -> tuple[F64, F64]:
    """The degree-3 rule ±√dim e_i, weights 1/(2 dim): nodes (2 dim, dim), weights (2 dim,)."""
    if dim < 1:
        raise ValueError(f"axis_degree3: need dim >= 1, got {dim}")
    e = math.sqrt(dim) * np.eye(dim)
    nodes = np.vstack([e, -e])
    weights = np.full(2 * dim, 1.0 / (2 * dim))
    check_exactness(nodes, weights, 3)
    return nodes, weights


def gauss_hermite(dim: int, q: int) -> tuple[F64, F64]:
    """Tensor Gauss–Hermite rule (probabilists'), q nodes per axis: nodes (q^dim, dim),
    weights > 0 summing to 1, exact to total degree 2q − 1."""
    if dim < 1 or q < 1:
        raise ValueError(f"gauss_hermite: need dim >= 1 and q >= 1, got {dim}, {q}")
    x, w = hermite_e.hermegauss(q)
    w = w / w.sum()
    nodes = np.array(list(itertools.product(x, repeat=dim)), dtype=np.float64)
    weights = np.array([math.prod(c) for c in itertools.product(w, repeat=dim)])
    check_exactness(nodes, weights, 2 * q - 1)
    return nodes, weights


def random_rotation(dim: int, rng: np.random.Generator) -> F64:
    """A Haar-random orthogonal (dim, dim) matrix (QR of a Gaussian matrix, signs fixed)."""
    a = rng.standard_normal((dim, dim))
    q, r = np.linalg.qr(a)
    return q * np.sign(np.diag(r))
