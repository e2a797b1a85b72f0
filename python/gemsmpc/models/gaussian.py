"""The Gaussian (linear) residual model of the Gaussian SMPC baseline.

    y ≈ a + B x_c + C w,   w ~ N(0, I₂),   x_c = (CA50_k, IMEP_k)

fitted on the same training residuals as the WAE: (a, B) by ordinary least squares of y on
[1, x_c]; C is the lower Cholesky factor of the covariance of the least-squares residuals
(denominator n − 3, the unbiased estimate for 3 fitted coefficients per component), so
C Cᵀ = Cov(y − a − B x_c) and the model is homoscedastic: only the mean moves with the state.
Stored in physical units (a °CA / bar, B per unit of x_c, C °CA / bar);
:meth:`GaussianResidualModel.normalised` gives the OCP's normalised-unit version.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gemsmpc.models.latent import LatentSampling
from gemsmpc.models.networks import F64, MlpSpec
from gemsmpc.models.normalisation import Normalisation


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
    """(a (2,), B (2, 2), C (2, 2) lower triangular) of y = a + B x + C w."""

    a: F64
    B: F64
    C: F64

    def __post_init__(self) -> None:
        object.__setattr__(self, "a", _arr("a", self.a, (2,)))
        object.__setattr__(self, "B", _arr("B", self.B, (2, 2)))
        object.__setattr__(self, "C", _arr("C", self.C, (2, 2)))
        if self.C[0, 1] != 0.0:
            raise ValueError("Gaussian model C must be lower triangular")


@dataclass(frozen=True, eq=False)
class GaussianResidualModel(LatentSampling):
    """Linear-Gaussian residual model in physical units (see module docstring)."""

    params: GaussianParameters
    normalisation: Normalisation
    latent_dim = 2  # w ~ N(0, I₂) (a class constant, not a field)

    @classmethod
    def fit(cls, x_cond: F64, y: F64, normalisation: Normalisation) -> GaussianResidualModel:
        """Least squares on physical x_cond (n, 2) and residuals y (n, 2)."""
        x_cond = np.asarray(x_cond, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        n = x_cond.shape[0]
        if x_cond.shape != (n, 2) or y.shape != (n, 2) or n < 4:
            raise ValueError(f"Gaussian fit: need x (n, 2), y (n, 2), n >= 4; got "
                             f"{x_cond.shape}, {y.shape}")
        design = np.column_stack([np.ones(n), x_cond])
        coef, *_ = np.linalg.lstsq(design, y, rcond=None)
        resid = y - design @ coef
        cov = resid.T @ resid / (n - 3)
        try:
            chol = np.linalg.cholesky(cov)
        except np.linalg.LinAlgError as exc:
            raise ValueError(f"Gaussian fit: residual covariance not positive definite: "
                             f"{cov.tolist()}") from exc
        chol = np.tril(chol)
        return cls(GaussianParameters(coef[0], coef[1:].T, chol), normalisation)

    def mean(self, x: F64) -> F64:
        """Conditional mean a + B x_c at physical states (..., 2|3) → (..., 2)."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim == 0 or x.shape[-1] not in (2, 3):
            raise ValueError(f"state must be (..., 2) or (..., 3), got {x.shape}")
        return self.params.a + x[..., :2] @ self.params.B.T

    def decode(self, w: F64, x: F64) -> F64:
        """a + B x_c + C w for w (..., 2) and physical states (..., 2|3) → (..., 2)."""
        w = np.asarray(w, dtype=np.float64)
        if w.shape[-1:] != (2,):
            raise ValueError(f"w must be (..., 2), got {w.shape}")
        return self.mean(x) + w @ self.params.C.T

    # --- the UncertaintyModel protocol (gemsmpc.models.uncertainty), where it is natural ---

    kind = "gaussian"
    latent_dim = 2

    def decode_n(self, w: F64, xn2: F64) -> F64:
        """a_n + B_n x_n[:2] + C_n w in normalised state units (..., 2)."""
        g = self.normalised()
        w = np.asarray(w, dtype=np.float64)
        xn2 = np.asarray(xn2, dtype=np.float64)
        if w.shape[-1:] != (2,) or xn2.shape[-1:] != (2,):
            raise ValueError(f"decode_n: need w (..., 2), x (..., 2), got {w.shape}, {xn2.shape}")
        return g.a + xn2 @ g.B.T + w @ g.C.T

    def ocp_decoder(self) -> MlpSpec:
        """The model as a one-layer (affine) network with the OCP's decoder layout
        [w (2), x_n[0:2] (2)] → y_n (2). (The Gaussian SMPC consumes (a, B, C) directly.)"""
        g = self.normalised()
        return MlpSpec((np.concatenate([g.C, g.B], axis=1),), (g.a,), ("identity",))

    def normalised(self) -> GaussianParameters:
        """(a_n, B_n, C_n) with y_n = a_n + B_n x_n[:2] + C_n w in normalised state units
        (y_n = y / x_std[:2], x_n = (x − x_mean) / x_std)."""
        s = self.normalisation.x_std[:2]
        m = self.normalisation.x_mean[:2]
        p = self.params
        return GaussianParameters(
            (p.a + p.B @ m) / s,
            p.B * s[None, :] / s[:, None],
            p.C / s[:, None],
        )
