"""The affine normalisation shared by the learned models and the OCP.

One z-score map per signal, fitted on the *usable training records* (training split, no
failure flag, see :func:`gemsmpc.models.training.usable_mask`):

    x_n = (x - x_mean) / x_std        states  (n_x,), the system's state units
    u_n = (u - u_mean) / u_std        inputs  (n_u,), the system's input units

The means and standard deviations (population std, ddof = 0) are those of the conditioning
states x_k and inputs u_k of those records. Residuals (differences of the residual states,
``residual`` = the system's ``dims.residual`` indices, n_r of them) are normalised without
the offset: y_n = y / x_std[residual] ("normalised state units"), so that
x_{k+1,n}[residual] = f̂_n(x_n, u_n)[residual] + y_n holds exactly in normalised coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from gemsmpc.system import System

F64 = npt.NDArray[np.float64]


def engine_system() -> System:
    """The shipped virtual engine (what ``system=None`` means everywhere)."""
    from gemsmpc.system import load_system

    return load_system(None)


def resolve_system(system: Any) -> System:
    """``system`` as a System (None: the virtual engine; a name or file: loaded)."""
    from gemsmpc.system import load_system

    return load_system(system)


def residual_index(residual: tuple[int, ...]) -> slice | list[int]:
    """An index of the residual states: a slice when they are contiguous (so that the
    engine's arrays are taken exactly as before, as views), else the list of indices."""
    r = tuple(residual)
    if r == tuple(range(r[0], r[-1] + 1)):
        return slice(r[0], r[-1] + 1)
    return list(r)


def index_text(residual: tuple[int, ...], start: bool = True) -> str:
    """The residual indices as text for the files: "0:2" (":2" without ``start``) for a
    contiguous range, else "[0, 2]"."""
    idx = residual_index(residual)
    if isinstance(idx, slice):
        lo = f"{idx.start}" if (start or idx.start) else ""
        return f"{lo}:{idx.stop}"
    return str(list(idx))


def take_residual(x: Any, residual: tuple[int, ...]) -> F64:
    """x[..., residual] (a view for contiguous indices)."""
    return np.asarray(x)[..., residual_index(residual)]


def _vec(name: str, value: Any, n: int | None, positive: bool = False) -> F64:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 1 or arr.shape[0] < 1 or (n is not None and arr.shape != (n,)):
        want = f"({n},)" if n is not None else "(n,)"
        raise ValueError(f"normalisation {name}: expected shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"normalisation {name}: non-finite values {arr.tolist()}")
    if positive and not np.all(arr > 0.0):
        raise ValueError(f"normalisation {name}: standard deviations must be > 0, got {arr}")
    arr = arr.copy()
    arr.setflags(write=False)
    return arr


def _residual(value: Any, n_x: int) -> tuple[int, ...]:
    if value is None:
        eng = engine_system().dims
        if n_x != eng.n_x:
            raise ValueError(f"normalisation residual: give the residual state indices "
                             f"(n_x = {n_x} is not the virtual engine's {eng.n_x})")
        return eng.residual
    try:
        r = tuple(int(i) for i in value)
    except (TypeError, ValueError):
        raise ValueError(f"normalisation residual: expected state indices, got "
                         f"{value!r}") from None
    if (not r or list(r) != sorted(set(r)) or r[0] < 0 or r[-1] >= n_x
            or any(isinstance(i, bool) for i in value)):
        raise ValueError(f"normalisation residual: expected sorted unique state indices in "
                         f"[0, {n_x}), got {list(value)}")
    return r


def _last_dim(name: str, a: Any, dims: tuple[int, ...]) -> F64:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] not in dims:
        want = dims[0] if len(dims) == 1 else f"one of {dims}"
        raise ValueError(f"{name}: expected last dimension {want}, got shape {arr.shape}")
    return arr


@dataclass(frozen=True, eq=False)
class Normalisation:
    """z-score maps of states (arrays (n_x,)) and inputs ((n_u,)), physical units, and the
    residual state indices ``residual`` (sorted; None: the virtual engine's, for arrays of
    the engine's n_x)."""

    x_mean: F64
    x_std: F64
    u_mean: F64
    u_std: F64
    residual: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        put = object.__setattr__
        for sig in ("x", "u"):
            mean, std = (np.shape(getattr(self, f"{sig}_{k}")) for k in ("mean", "std"))
            if mean != std:
                raise ValueError(f"normalisation {sig}_mean, {sig}_std: shapes {mean} and "
                                 f"{std} differ")
        put(self, "x_mean", _vec("x_mean", self.x_mean, None))
        n_x = self.x_mean.shape[0]
        put(self, "x_std", _vec("x_std", self.x_std, n_x, positive=True))
        put(self, "u_mean", _vec("u_mean", self.u_mean, None))
        put(self, "u_std", _vec("u_std", self.u_std, self.u_mean.shape[0], positive=True))
        put(self, "residual", _residual(self.residual, n_x))
        idx = residual_index(self.residual)
        put(self, "_r_idx", idx)
        put(self, "_r_mean", self.x_mean[idx])
        put(self, "_r_std", self.x_std[idx])

    @property
    def n_x(self) -> int:
        return int(self.x_mean.shape[0])

    @property
    def n_u(self) -> int:
        return int(self.u_mean.shape[0])

    @property
    def n_r(self) -> int:
        return len(self.residual)  # type: ignore[arg-type]

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Normalisation):
            return NotImplemented
        return self.residual == other.residual and all(
            np.array_equal(getattr(self, k), getattr(other, k))
            for k in ("x_mean", "x_std", "u_mean", "u_std"))

    __hash__ = None  # type: ignore[assignment]

    @classmethod
    def fit(cls, x: F64, u: F64, residual: tuple[int, ...] | None = None) -> Normalisation:
        """Fit on states x (n, n_x) and inputs u (n, n_u) of the usable training records."""
        x = np.asarray(x, dtype=np.float64)
        u = np.asarray(u, dtype=np.float64)
        if x.ndim != 2 or u.ndim != 2 or u.shape[0] != x.shape[0]:
            raise ValueError(f"Normalisation.fit: need x (n, n_x), u (n, n_u), got {x.shape}, "
                             f"{u.shape}")
        if x.shape[0] < 2:
            raise ValueError("Normalisation.fit: need at least 2 records")
        return cls(x.mean(0), x.std(0), u.mean(0), u.std(0), residual)

    def _states(self, name: str, x: Any) -> tuple[F64, Any]:
        """(x, index into the state arrays): all n_x states, or the n_r residual states."""
        x = _last_dim(name, x, tuple(dict.fromkeys((self.n_x, self.n_r))))
        return x, (slice(None) if x.shape[-1] == self.n_x else self._r_idx)  # type: ignore[attr-defined]

    def x_to_n(self, x: F64) -> F64:
        """Physical states → normalised: (..., n_x) all states, or (..., n_r) the residual
        states x[..., residual] (the conditioning of the uncertainty models)."""
        x, i = self._states("x", x)
        if isinstance(i, slice) and i == slice(None):
            return (x - self.x_mean) / self.x_std
        return (x - self.x_mean[i]) / self.x_std[i]

    def x_from_n(self, xn: F64) -> F64:
        """Normalised states (..., n_x) or (..., n_r) (residual states) → physical."""
        xn, i = self._states("x_n", xn)
        if isinstance(i, slice) and i == slice(None):
            return xn * self.x_std + self.x_mean
        return xn * self.x_std[i] + self.x_mean[i]

    def u_to_n(self, u: F64) -> F64:
        """Physical inputs (..., n_u) → normalised."""
        return (_last_dim("u", u, (self.n_u,)) - self.u_mean) / self.u_std

    def u_from_n(self, un: F64) -> F64:
        """Normalised inputs (..., n_u) → physical."""
        return _last_dim("u_n", un, (self.n_u,)) * self.u_std + self.u_mean

    def residual_to_n(self, y: F64) -> F64:
        """Residual on the residual states (..., n_r) physical → normalised state units (no
        offset)."""
        return _last_dim("residual", y, (self.n_r,)) / self._r_std  # type: ignore[attr-defined]

    def residual_from_n(self, yn: F64) -> F64:
        """Residual (..., n_r) in normalised state units → physical."""
        return _last_dim("residual_n", yn, (self.n_r,)) * self._r_std  # type: ignore[attr-defined]

    def to_dict(self, system: System | None = None) -> dict[str, Any]:
        """The file form; names and units from ``system`` (None: the virtual engine)."""
        s = resolve_system(system)
        if (s.dims.n_x, s.dims.n_u) != (self.n_x, self.n_u):
            raise ValueError(f"normalisation of n_x = {self.n_x}, n_u = {self.n_u} does not "
                             f"belong to system {s.name!r} (n_x = {s.dims.n_x}, n_u = "
                             f"{s.dims.n_u})")
        return {
            "kind": "zscore",
            "states": list(s.state_labels),
            "state_units": list(s.state_units),
            "inputs": list(s.input_labels),
            "input_units": list(s.input_units),
            "x_mean": self.x_mean.tolist(),
            "x_std": self.x_std.tolist(),
            "u_mean": self.u_mean.tolist(),
            "u_std": self.u_std.tolist(),
            "residual": list(self.residual),  # type: ignore[arg-type]
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normalisation:
        """From :meth:`to_dict`; a file without ``residual`` (before the systems) is the
        virtual engine's."""
        try:
            return cls(d["x_mean"], d["x_std"], d["u_mean"], d["u_std"], d.get("residual"))
        except KeyError as exc:
            raise ValueError(f"normalisation: missing key {exc.args[0]!r}") from None
