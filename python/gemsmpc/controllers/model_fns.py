"""f̂ in normalised coordinates for the small Python-side problems (trim, linearisation).

The numpy reference of the network (`MlpSpec.value_jacobian`) with its exact Jacobian; the
OCPs themselves use the Rust networks.
"""

from __future__ import annotations

from typing import Any

import numpy as np


class FhatFns:
    """f̂ on z = [x_n, u_n] (n_x + n_u,) → x_n' (n_x,): `f(z)`, `jac(z)` (n_x, n_x + n_u),
    `jac_x_u(x_n, u_n)`."""

    def __init__(self, spec: Any, n_x: int = 3, n_u: int = 3) -> None:
        if spec.n_in != n_x + n_u or spec.n_out != n_x:
            raise ValueError(f"f̂ must map R^{n_x + n_u} → R^{n_x} (n_x + n_u → n_x), got "
                             f"R^{spec.n_in} → R^{spec.n_out}")
        self.spec = spec
        self.n_x = n_x

    def f(self, z: np.ndarray) -> np.ndarray:
        return self.spec.value_jacobian(z)[0]

    def jac(self, z: np.ndarray) -> np.ndarray:
        return self.spec.value_jacobian(z)[1]

    def step(self, x_n: np.ndarray, u_n: np.ndarray) -> np.ndarray:
        return self.f(np.concatenate([x_n, u_n]))

    def jac_x_u(self, x_n: np.ndarray, u_n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        j = self.jac(np.concatenate([x_n, u_n]))
        return j[:, : self.n_x], j[:, self.n_x :]
