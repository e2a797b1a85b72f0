"""The Gaussian (linear) residual model of the Gaussian SMPC baseline.

    y ≈ a + B x_c + C w,   w ~ N(0, I_{n_r}),   x_c = x_k[residual]

on the system's n_r residual states, fitted on the
same training residuals as the uncertainty model: (a, B) by ordinary least squares of y on
[1, x_c]; C is the lower Cholesky factor of the covariance of the least-squares residuals
(denominator n − (1 + n_r), the unbiased estimate for 1 + n_r fitted coefficients per
component), so C Cᵀ = Cov(y − a − B x_c) and the model is homoscedastic: only the mean moves
with the state. Its latent w has the dimension n_r of the residual (C is square), whatever
the system's latent dimension of the learned uncertainty model. Stored in physical units;
:meth:`GaussianResidualModel.normalised` gives the OCP's normalised-unit version.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gemsmpc.models.latent import LatentSampling
from gemsmpc.models.networks import F64, MlpSpec
from gemsmpc.models.normalisation import Normalisation, residual_index


def _arr(name: str, v: F64, shape: tuple[int, ...]) -> F64:
    # C order whatever the source (the fit's B is a transposed view): numpy's products then
    # take the same BLAS kernel for a trained and a loaded model, whose results can differ
    # in the last bit between the two layouts (measured: one ulp of the mean on AVX2).
    a = np.array(v, dtype=np.float64, order="C")
    if a.shape != shape:
        raise ValueError(f"Gaussian model {name}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"Gaussian model {name}: non-finite values")
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class GaussianParameters:
    """(a (n_r,), B (n_r, n_r), C (n_r, n_r) lower triangular) of y = a + B x + C w."""

    a: F64
    B: F64
    C: F64

    def __post_init__(self) -> None:
        a = np.asarray(self.a)
        n_r = a.shape[0] if a.ndim == 1 and a.shape[0] >= 1 else 0
        if n_r == 0:
            raise ValueError(f"Gaussian model a: expected shape (n_r,), got {a.shape}")
        object.__setattr__(self, "a", _arr("a", self.a, (n_r,)))
        object.__setattr__(self, "B", _arr("B", self.B, (n_r, n_r)))
        object.__setattr__(self, "C", _arr("C", self.C, (n_r, n_r)))
        if np.any(np.triu(self.C, 1) != 0.0):
            raise ValueError("Gaussian model C must be lower triangular")

    @property
    def n_r(self) -> int:
        return int(self.a.shape[0])


@dataclass(frozen=True, eq=False)
class GaussianResidualModel(LatentSampling):
    """Linear-Gaussian residual model in physical units (see module docstring)."""

    params: GaussianParameters
    normalisation: Normalisation

    def __post_init__(self) -> None:
        if self.params.n_r != self.normalisation.n_r:
            raise ValueError(f"Gaussian model of {self.params.n_r} residual states, the "
                             f"normalisation has n_r = {self.normalisation.n_r}")

    @classmethod
    def fit(cls, x_cond: F64, y: F64, normalisation: Normalisation) -> GaussianResidualModel:
        """Least squares on physical x_cond (n, n_r) and residuals y (n, n_r)."""
        x_cond = np.asarray(x_cond, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        n = x_cond.shape[0]
        n_r = normalisation.n_r
        if x_cond.shape != (n, n_r) or y.shape != (n, n_r) or n < n_r + 2:
            raise ValueError(f"Gaussian fit: need x (n, {n_r}), y (n, {n_r}) (n_r = {n_r}), "
                             f"n >= {n_r + 2}; got {x_cond.shape}, {y.shape}")
        design = np.column_stack([np.ones(n), x_cond])
        coef, *_ = np.linalg.lstsq(design, y, rcond=None)
        resid = y - design @ coef
        cov = resid.T @ resid / (n - (1 + n_r))
        try:
            chol = np.linalg.cholesky(cov)
        except np.linalg.LinAlgError as exc:
            raise ValueError(f"Gaussian fit: residual covariance not positive definite: "
                             f"{cov.tolist()}") from exc
        chol = np.tril(chol)
        return cls(GaussianParameters(coef[0], coef[1:].T, chol), normalisation)

    def _cond(self, x: F64) -> F64:
        """The residual states (..., n_r) of physical states (..., n_x) or (..., n_r)."""
        norm = self.normalisation
        x = np.asarray(x, dtype=np.float64)
        dims = tuple(dict.fromkeys((norm.n_x, norm.n_r)))
        if x.ndim == 0 or x.shape[-1] not in dims:
            raise ValueError(f"state must be (..., {norm.n_x}) = (..., n_x) or "
                             f"(..., {norm.n_r}) = (..., n_r), got {x.shape}")
        if x.shape[-1] == norm.n_x and norm.n_x != norm.n_r:
            return x[..., residual_index(norm.residual)]  # type: ignore[arg-type]
        return x

    def mean(self, x: F64) -> F64:
        """Conditional mean a + B x_c at physical states (..., n_x|n_r) → (..., n_r)."""
        return self.params.a + self._cond(x) @ self.params.B.T

    def decode(self, w: F64, x: F64) -> F64:
        """a + B x_c + C w for w (..., n_r) and physical states (..., n_x|n_r) → (..., n_r)."""
        w = np.asarray(w, dtype=np.float64)
        if w.shape[-1:] != (self.latent_dim,):
            raise ValueError(f"w must be (..., {self.latent_dim}), got {w.shape}")
        return self.mean(x) + w @ self.params.C.T

    # --- the UncertaintyModel protocol (gemsmpc.models.uncertainty), where it is natural ---

    kind = "gaussian"

    @property
    def latent_dim(self) -> int:
        """w ~ N(0, I_{n_r}): the latent dimension is the residual's."""
        return self.params.n_r

    def decode_n(self, w: F64, xr_n: F64) -> F64:
        """a_n + B_n x_n[residual] + C_n w in normalised state units (..., n_r)."""
        g = self.normalised()
        n_r = self.params.n_r
        w = np.asarray(w, dtype=np.float64)
        xr_n = np.asarray(xr_n, dtype=np.float64)
        if w.shape[-1:] != (n_r,) or xr_n.shape[-1:] != (n_r,):
            raise ValueError(f"decode_n: need w (..., {n_r}), x (..., {n_r}), got {w.shape}, "
                             f"{xr_n.shape}")
        return g.a + xr_n @ g.B.T + w @ g.C.T

    def ocp_decoder(self) -> MlpSpec:
        """The model as a one-layer (affine) network with the OCP's decoder layout
        [w (n_r), x_n[residual] (n_r)] → y_n (n_r). (The Gaussian SMPC consumes (a, B, C)
        directly.)"""
        g = self.normalised()
        return MlpSpec((np.concatenate([g.C, g.B], axis=1),), (g.a,), ("identity",))

    def normalised(self) -> GaussianParameters:
        """(a_n, B_n, C_n) with y_n = a_n + B_n x_n[residual] + C_n w in normalised state units
        (y_n = y / x_std[residual], x_n = (x − x_mean) / x_std)."""
        idx = residual_index(self.normalisation.residual)  # type: ignore[arg-type]
        s = self.normalisation.x_std[idx]
        m = self.normalisation.x_mean[idx]
        p = self.params
        return GaussianParameters(
            (p.a + p.B @ m) / s,
            p.B * s[None, :] / s[:, None],
            p.C / s[:, None],
        )
