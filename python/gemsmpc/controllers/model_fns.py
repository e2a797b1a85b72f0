"""f̂ in normalised coordinates for the small Python-side problems (trim, linearisation).

The numpy reference of the network (`MlpSpec.value_jacobian`) with its exact Jacobian; the
OCPs themselves use the Rust networks.
"""

from __future__ import annotations

from typing import Any

import numpy as np


class FhatFns:
    """f̂ on z = [x_n, u_n] (6,) → x_n' (3,): `f(z)`, `jac(z)` (3, 6), `jac_x_u(x_n, u_n)`."""

    def __init__(self, spec: Any) -> None:
        if spec.n_in != 6 or spec.n_out != 3:
            raise ValueError(f"f̂ must map R^6 → R^3, got R^{spec.n_in} → R^{spec.n_out}")
        self.spec = spec

    def f(self, z: np.ndarray) -> np.ndarray:
        return self.spec.value_jacobian(z)[0]

    def jac(self, z: np.ndarray) -> np.ndarray:
        return self.spec.value_jacobian(z)[1]

    def step(self, x_n: np.ndarray, u_n: np.ndarray) -> np.ndarray:
        return self.f(np.concatenate([x_n, u_n]))

    def jac_x_u(self, x_n: np.ndarray, u_n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        j = self.jac(np.concatenate([x_n, u_n]))
        return j[:, :3], j[:, 3:]
