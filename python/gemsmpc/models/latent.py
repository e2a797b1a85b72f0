"""Drawing from a residual model y = decode(w, x) with a standard normal latent w ~ N(0, I):
the sampling the WAE and the Gaussian model share."""

from __future__ import annotations

import numpy as np

from gemsmpc.models.networks import F64


class LatentSampling:
    """`generate` and `sample` for a model with `latent_dim` and `decode(w, x)` (physical
    states (..., 2|3) → physical residuals (..., 2), broadcasting w against x)."""

    latent_dim: int

    def decode(self, w: F64, x: F64) -> F64:  # pragma: no cover - provided by the model
        raise NotImplementedError

    def generate(self, x: F64, seed: int | np.random.Generator | None = None) -> F64:
        """One residual draw per state: x (m, 2|3) physical → (m, 2) physical."""
        x = np.asarray(x, dtype=np.float64)
        w = np.random.default_rng(seed).standard_normal(x.shape[:-1] + (self.latent_dim,))
        return self.decode(w, x)

    def sample(self, x: F64, n: int, seed: int | np.random.Generator | None = None) -> F64:
        """n residual draws at one state x ((2,) or (3,), physical) → (n, 2) physical."""
        x = np.asarray(x, dtype=np.float64)
        if x.shape not in ((2,), (3,)):
            raise ValueError(f"sample: x must be (2,) or (3,), got {x.shape}")
        if int(n) < 1:
            raise ValueError(f"sample: n must be >= 1, got {n}")
        w = np.random.default_rng(seed).standard_normal((int(n), self.latent_dim))
        return self.decode(w, x)
