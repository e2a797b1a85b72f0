"""Drawing from a residual model y = decode(w, x) with a standard normal latent w ~ N(0, I):
the sampling the uncertainty models and the Gaussian model share."""

from __future__ import annotations

import numpy as np

from gemsmpc.models.networks import F64


class LatentSampling:
    """`generate` and `sample` for a model with `latent_dim`, `normalisation` and
    `decode(w, x)` (physical states (..., n_x|n_r) → physical residuals (..., n_r),
    broadcasting w against x)."""

    latent_dim: int

    def decode(self, w: F64, x: F64) -> F64:  # pragma: no cover - provided by the model
        raise NotImplementedError

    def generate(self, x: F64, seed: int | np.random.Generator | None = None) -> F64:
        """One residual draw per state: x (m, n_x|n_r) physical → (m, n_r) physical."""
        x = np.asarray(x, dtype=np.float64)
        w = np.random.default_rng(seed).standard_normal(x.shape[:-1] + (self.latent_dim,))
        return self.decode(w, x)

    def sample(self, x: F64, n: int, seed: int | np.random.Generator | None = None) -> F64:
        """n residual draws at one state x ((n_x,) or (n_r,), physical) → (n, n_r)."""
        x = np.asarray(x, dtype=np.float64)
        norm = getattr(self, "normalisation", None)
        shapes = ((norm.n_x,), (norm.n_r,)) if norm is not None else ()
        if x.ndim != 1 or (shapes and x.shape not in shapes):
            want = " or ".join(str(s) for s in dict.fromkeys(shapes)) or "(n,)"
            raise ValueError(f"sample: x must be {want}, got {x.shape}")
        if int(n) < 1:
            raise ValueError(f"sample: n must be >= 1, got {n}")
        w = np.random.default_rng(seed).standard_normal((int(n), self.latent_dim))
        return self.decode(w, x)
