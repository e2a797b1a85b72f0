"""The affine normalisation shared by the learned models and the OCP.

One z-score map per signal, fitted on the *usable training records* (training split, no
misfire, see :func:`gemsmpc.models.training.usable_mask`):

    x_n = (x - x_mean) / x_std        states  (CA50 °CA, IMEP bar, DPmax bar/°CA)
    u_n = (u - u_mean) / u_std        inputs  (NVO °CA, gasoline ms, ethanol ms)

The means and standard deviations (population std, ddof = 0) are those of the conditioning
states x_k and inputs u_k of those records. Residuals (differences of states) are normalised
without the offset: y_n = y / x_std[:2] ("normalised state units"), so that
x_{k+1,n} = f̂_n(x_n, u_n) + y_n holds exactly in normalised coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]

STATE_NAMES = ("CA50", "IMEP", "DPmax")
STATE_UNITS = ("degCA", "bar", "bar/degCA")
INPUT_NAMES = ("NVO", "t_gasoline", "t_ethanol")
INPUT_UNITS = ("degCA", "ms", "ms")


def _vec3(name: str, value: Any, positive: bool = False) -> F64:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,):
        raise ValueError(f"normalisation {name}: expected shape (3,), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"normalisation {name}: non-finite values {arr.tolist()}")
    if positive and not np.all(arr > 0.0):
        raise ValueError(f"normalisation {name}: standard deviations must be > 0, got {arr}")
    arr = arr.copy()
    arr.setflags(write=False)
    return arr


def _last_dim(name: str, a: Any, dims: tuple[int, ...]) -> F64:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] not in dims:
        raise ValueError(f"{name}: expected last dimension in {dims}, got shape {arr.shape}")
    return arr


@dataclass(frozen=True, eq=False)
class Normalisation:
    """z-score maps of states and inputs (all arrays (3,), physical units)."""

    x_mean: F64
    x_std: F64
    u_mean: F64
    u_std: F64

    def __post_init__(self) -> None:
        object.__setattr__(self, "x_mean", _vec3("x_mean", self.x_mean))
        object.__setattr__(self, "x_std", _vec3("x_std", self.x_std, positive=True))
        object.__setattr__(self, "u_mean", _vec3("u_mean", self.u_mean))
        object.__setattr__(self, "u_std", _vec3("u_std", self.u_std, positive=True))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Normalisation):
            return NotImplemented
        return all(np.array_equal(getattr(self, k), getattr(other, k))
                   for k in ("x_mean", "x_std", "u_mean", "u_std"))

    __hash__ = None  # type: ignore[assignment]

    @classmethod
    def fit(cls, x: F64, u: F64) -> Normalisation:
        """Fit on states x (n, 3) and inputs u (n, 3) of the usable training records."""
        x = np.asarray(x, dtype=np.float64)
        u = np.asarray(u, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != 3 or u.shape != x.shape:
            raise ValueError(f"Normalisation.fit: need x, u (n, 3), got {x.shape}, {u.shape}")
        if x.shape[0] < 2:
            raise ValueError("Normalisation.fit: need at least 2 records")
        return cls(x.mean(0), x.std(0), u.mean(0), u.std(0))

    def x_to_n(self, x: F64) -> F64:
        """Physical states (..., k), k ∈ {2, 3} → normalised (the first k states)."""
        x = _last_dim("x", x, (2, 3))
        k = x.shape[-1]
        return (x - self.x_mean[:k]) / self.x_std[:k]

    def x_from_n(self, xn: F64) -> F64:
        """Normalised states (..., k), k ∈ {2, 3} → physical."""
        xn = _last_dim("x_n", xn, (2, 3))
        k = xn.shape[-1]
        return xn * self.x_std[:k] + self.x_mean[:k]

    def u_to_n(self, u: F64) -> F64:
        """Physical inputs (..., 3) → normalised."""
        return (_last_dim("u", u, (3,)) - self.u_mean) / self.u_std

    def u_from_n(self, un: F64) -> F64:
        """Normalised inputs (..., 3) → physical."""
        return _last_dim("u_n", un, (3,)) * self.u_std + self.u_mean

    def residual_to_n(self, y: F64) -> F64:
        """Residual on (CA50, IMEP) (..., 2) physical → normalised state units (no offset)."""
        return _last_dim("residual", y, (2,)) / self.x_std[:2]

    def residual_from_n(self, yn: F64) -> F64:
        """Residual (..., 2) in normalised state units → physical (°CA, bar)."""
        return _last_dim("residual_n", yn, (2,)) * self.x_std[:2]

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": "zscore",
            "states": list(STATE_NAMES),
            "state_units": list(STATE_UNITS),
            "inputs": list(INPUT_NAMES),
            "input_units": list(INPUT_UNITS),
            "x_mean": self.x_mean.tolist(),
            "x_std": self.x_std.tolist(),
            "u_mean": self.u_mean.tolist(),
            "u_std": self.u_std.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normalisation:
        try:
            return cls(d["x_mean"], d["x_std"], d["u_mean"], d["u_std"])
        except KeyError as exc:
            raise ValueError(f"normalisation: missing key {exc.args[0]!r}") from None
