"""f̂ in normalised coordinates for the small Python-side problems (trim, linearisation).

`MlpSpec` networks are evaluated in numpy with their exact Jacobian (forward mode through the
layers); the OCPs themselves use the Rust networks.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def _act(name: str, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Activation value and derivative at pre-activation a."""
    if name == "identity":
        return a, np.ones_like(a)
    if name == "tanh":
        t = np.tanh(a)
        return t, 1.0 - t * t
    if name == "softplus":
        s = 1.0 / (1.0 + np.exp(-a))
        return np.logaddexp(a, 0.0), s
    if name == "silu":
        s = 1.0 / (1.0 + np.exp(-a))
        return a * s, s + a * s * (1.0 - s)
    if name == "relu":
        return np.maximum(a, 0.0), (a > 0).astype(np.float64)
    raise ValueError(f"unknown activation {name!r}")


def mlp_value_jacobian(spec: Any, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """y = net(z) (n_out,) and ∂y/∂z (n_out, n_in) for one input z (n_in,)."""
    z = np.asarray(z, dtype=np.float64).ravel()
    if z.shape != (spec.n_in,):
        raise ValueError(f"z: expected ({spec.n_in},), got {z.shape}")
    y = z
    jac = np.eye(spec.n_in)
    for w, b, name in zip(spec.weights, spec.biases, spec.activations, strict=True):
        y, d = _act(name, w @ y + b)
        jac = d[:, None] * (w @ jac)
    return y, jac


class FhatFns:
    """f̂ on z = [x_n, u_n] (6,) → x_n' (3,): `f(z)`, `jac(z)` (3, 6), `jac_x_u(x_n, u_n)`."""

    def __init__(self, spec: Any) -> None:
        if spec.n_in != 6 or spec.n_out != 3:
            raise ValueError(f"f̂ must map R^6 → R^3, got R^{spec.n_in} → R^{spec.n_out}")
        self.spec = spec

    def f(self, z: np.ndarray) -> np.ndarray:
        return mlp_value_jacobian(self.spec, z)[0]

    def jac(self, z: np.ndarray) -> np.ndarray:
        return mlp_value_jacobian(self.spec, z)[1]

    def step(self, x_n: np.ndarray, u_n: np.ndarray) -> np.ndarray:
        return self.f(np.concatenate([x_n, u_n]))

    def jac_x_u(self, x_n: np.ndarray, u_n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        j = self.jac(np.concatenate([x_n, u_n]))
        return j[:, :3], j[:, 3:]
