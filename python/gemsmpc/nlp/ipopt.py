"""IPOPT (through CasADi) on an NLP whose values and exact derivatives come from outside CasADi.

`RustNlpSolver` wraps any object with the duck-typed NLP interface of the Rust OCP objects
(`gemsmpc._core.SampleOcp`, `gemsmpc._core.MeanOcp`):

- `n_vars()`, `n_cons()`; `bounds() -> (lbx, ubx, lbg, ubg)`;
- `jac_sparsity() -> (rows, cols)` of ∂g/∂v; `hess_sparsity() -> (rows, cols)`, lower triangle
  (row >= col) of the Lagrangian Hessian;
- `set_parameters(...)`;
- `eval_f_g(v) -> (f, g)`; `eval_grad_jac(v) -> (grad, jac_values)`;
  `eval_hess(v, sigma, lam) -> hess_values` (values in the order of the sparsity triplets).

CasADi's IPOPT interface asks for f and g (`nlp_f`, `nlp_g`), (f, ∇f) (`nlp_grad_f`),
(g, ∂g/∂v) (`nlp_jac_g`) and the upper-triangular Lagrangian Hessian (`nlp_hess_l`) as separate
functions, often at the same point. Each is a `casadi.Callback` over one shared cache keyed by
the exact bytes of v, so an IPOPT iteration costs at most one `eval_f_g` per trial point, one
`eval_grad_jac` and one `eval_hess` (the tests count them). The callbacks use CasADi's
copy-free `eval_buffer` interface, which halves the glue cost against plain `eval` (DM in and
out): measured 0.39 vs 0.82 ms per IPOPT iteration outside the NLP evaluations on a 12-variable
toy, 0.54 vs 1.36 ms on 120 variables (`benches/bench_callbacks.py`, shared 2-core machine).
They report failures to IPOPT as evaluation errors (IPOPT then shortens the step) instead of
raising.

Two IPOPT instances share the callbacks: a cold one, and a warm one with
`warm_start_init_point` and tighter bound pushes for primal-dual warm starts.

Threads: CasADi/IPOPT must never run one solver's functions from two threads at once (it
crashes the process). `RustNlpSolver` and `SxNlpSolver` therefore hold a per-instance lock
around `solve` and `set_parameters`: concurrent calls on one solver run one after the other.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from dataclasses import fields as dataclass_fields
from typing import Any, Literal

import casadi as ca
import numpy as np

from gemsmpc.checks import positive_number

SUCCESS_STATUSES = frozenset({"Solve_Succeeded", "Solved_To_Acceptable_Level"})
#: The status of a solve stopped at its deadline (`solve(deadline=...)`): IPOPT's
#: User_Requested_Stop from the iteration callback, or no iteration at all when the deadline
#: had passed before the solve began.
DEADLINE_STATUS = "Deadline_Reached"

@dataclass(frozen=True)
class IpoptConfig:
    """IPOPT options. `cold` goes to every solve; `warm` is added on primal-dual warm starts."""

    tol: float = 1e-8
    acceptable_tol: float = 1e-6
    acceptable_iter: int = 5
    max_iter: int = 300
    print_level: int = 0
    # cold solves: measured on 20-30 closed-loop states (docs/controllers.md, "IPOPT options")
    mu_strategy: Literal["adaptive", "monotone"] = "adaptive"
    linear_solver: str = "mumps"
    # warm start (primal-dual), measured on closed loops (docs/controllers.md): a monotone
    # barrier from a small mu and small bound pushes keep the warm iterate where it was; the
    # adaptive barrier drove mu to 1e-11 at once and jammed at bounds in some solves; pushes
    # of 1e-9 (the earlier default) let GEM-SMPC's warm iterates stick to bounds (seed-0
    # chain: 853 -> 625 iterations with 1e-6, lower optima; PC, NMPC, Gaussian unchanged). A
    # warm solve is capped at `warm_max_iter`; the controller then retries cold (`retry_cold`).
    warm_mu_init: float = 1e-6
    warm_mu_strategy: Literal["adaptive", "monotone"] = "monotone"
    warm_bound_push: float = 1e-6
    warm_max_iter: int = 60
    warm_nlp_scaling: Literal["none", "gradient-based"] = "gradient-based"
    extra: tuple[tuple[str, Any], ...] = ()
    warm_extra: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        positive_number(self.tol, "ipopt.tol")
        positive_number(self.acceptable_tol, "ipopt.acceptable_tol")
        positive_number(self.warm_mu_init, "ipopt.warm_mu_init")
        positive_number(self.warm_bound_push, "ipopt.warm_bound_push")
        if not isinstance(self.max_iter, int) or self.max_iter < 1:
            raise ValueError(f"ipopt.max_iter: must be an integer >= 1, got {self.max_iter!r}")
        if not isinstance(self.warm_max_iter, int) or self.warm_max_iter < 1:
            raise ValueError(
                f"ipopt.warm_max_iter: must be an integer >= 1, got {self.warm_max_iter!r}"
            )
        if self.warm_mu_strategy not in ("adaptive", "monotone"):
            raise ValueError(
                f"ipopt.warm_mu_strategy: 'adaptive' or 'monotone', got {self.warm_mu_strategy!r}"
            )
        if not isinstance(self.acceptable_iter, int) or self.acceptable_iter < 0:
            raise ValueError("ipopt.acceptable_iter: must be an integer >= 0")
        if self.print_level not in range(13):
            raise ValueError(f"ipopt.print_level: must be in 0..12, got {self.print_level!r}")
        if self.mu_strategy not in ("adaptive", "monotone"):
            raise ValueError(
                f"ipopt.mu_strategy: 'adaptive' or 'monotone', got {self.mu_strategy!r}"
            )
        if self.warm_nlp_scaling not in ("none", "gradient-based"):
            raise ValueError(
                f"ipopt.warm_nlp_scaling: 'none' or 'gradient-based', got {self.warm_nlp_scaling!r}"
            )
        for name in ("extra", "warm_extra"):
            if isinstance(getattr(self, name), dict):
                object.__setattr__(self, name, tuple(getattr(self, name).items()))

    @classmethod
    def from_options(cls, options: Mapping[str, Any]) -> IpoptConfig:
        """The defaults with IPOPT options by name (a system file's `[solver]` table): an
        option that is a field of this class sets it (`max_iter`, `tol`, ...; validated),
        any other IPOPT option goes to `extra` (every solve) in the given order."""
        if not isinstance(options, Mapping):
            raise ValueError(f"solver options: expected a table of options, got {options!r}")
        names = {f.name for f in dataclass_fields(cls)} - {"extra", "warm_extra"}
        own = {k: v for k, v in options.items() if k in names}
        extra = tuple((str(k), v) for k, v in options.items() if k not in names)
        return cls(**own, extra=extra)

    def cold(self) -> dict[str, Any]:
        """Options of the cold-start IPOPT instance."""
        return {
            "tol": self.tol,
            "acceptable_tol": self.acceptable_tol,
            "acceptable_iter": self.acceptable_iter,
            "max_iter": self.max_iter,
            "print_level": self.print_level,
            "mu_strategy": self.mu_strategy,
            "linear_solver": self.linear_solver,
            "sb": "yes",
            "hessian_approximation": "exact",
            **dict(self.extra),
        }

    def warm(self) -> dict[str, Any]:
        """Additional options of the warm-start instance."""
        p = self.warm_bound_push
        return {
            "warm_start_init_point": "yes",
            "warm_start_bound_push": p,
            "warm_start_bound_frac": p,
            "warm_start_slack_bound_push": p,
            "warm_start_slack_bound_frac": p,
            "warm_start_mult_bound_push": p,
            "mu_init": self.warm_mu_init,
            "mu_strategy": self.warm_mu_strategy,
            "max_iter": min(self.warm_max_iter, self.max_iter),
            "nlp_scaling_method": self.warm_nlp_scaling,
            **dict(self.warm_extra),
        }


@dataclass
class SolveResult:
    """Outcome of one IPOPT solve. Never raised: failures are flagged in `success`/`status`.

    `x`, `lam_g`, `lam_x` are the last iterate (NaN-filled if IPOPT never produced one).
    Times in seconds; `callback_time` is spent in the NLP callbacks (the Rust core and the
    Python glue around it), the rest of `wall_time` is IPOPT and CasADi. `profile`: the
    solve's timing record when the solver profiles (`set_profile(True)`; keys in
    `gemsmpc.nlp.profile`), else None.
    """

    x: np.ndarray
    f: float
    g: np.ndarray
    lam_g: np.ndarray
    lam_x: np.ndarray
    success: bool
    status: str
    iterations: int
    wall_time: float
    callback_time: float
    calls: dict[str, int] = field(default_factory=dict)
    warm: bool = False
    error: str | None = None
    profile: dict[str, Any] | None = None

    @property
    def ipopt_time(self) -> float:
        """Wall time outside the NLP callbacks [s]."""
        return max(self.wall_time - self.callback_time, 0.0)


def _get(obj: Any, name: str) -> Any:
    attr = getattr(obj, name)
    return attr() if callable(attr) else attr


def _ccs_permutation(rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int], what: str):
    """Sparsity (CCS) of the triplets and the permutation `perm` with ccs_values = values[perm]."""
    rows = np.asarray(rows, dtype=np.int64).ravel()
    cols = np.asarray(cols, dtype=np.int64).ravel()
    if rows.shape != cols.shape:
        raise ValueError(f"{what}: rows and cols differ in length ({rows.size} vs {cols.size})")
    nr, nc = shape
    if rows.size and (rows.min() < 0 or rows.max() >= nr or cols.min() < 0 or cols.max() >= nc):
        raise ValueError(f"{what}: index out of range for shape {shape}")
    perm = np.lexsort((rows, cols))  # by column, then row: CasADi's nonzero order
    r, c = rows[perm], cols[perm]
    if r.size > 1 and np.any((np.diff(r) == 0) & (np.diff(c) == 0)):
        raise ValueError(f"{what}: duplicate entries in the sparsity pattern")
    sp = ca.Sparsity.triplet(nr, nc, r.tolist(), c.tolist())
    if sp.nnz() != r.size:
        raise ValueError(f"{what}: sparsity construction lost entries")
    return sp, perm


class _EvalCache:
    """The NLP object behind a cache keyed by the exact bytes of v, shared by the four
    CasADi callbacks (IPOPT asks for f, g, ∇f, ∂g/∂v separately, often at the same point:
    this spares those repeated crossings into the NLP); counts calls and time per method.
    Whether the cached values are finite is checked once per evaluation (`fg_finite`,
    `d_finite`: the flags of the entries `fg` and `derivs` returned last), not on every
    callback that reads them.
    The Rust NLPs keep their own per-point cache of values and first derivatives, which
    `eval_hess` reuses; this one only saves the binding crossings and array copies."""

    def __init__(self, nlp: Any) -> None:
        self.nlp = nlp
        self.nx = int(_get(nlp, "n_vars"))
        self.ng = int(_get(nlp, "n_cons"))
        jr, jc = nlp.jac_sparsity()
        self.jac_sp, self.jac_perm = _ccs_permutation(jr, jc, (self.ng, self.nx), "jac_sparsity")
        hr, hc = nlp.hess_sparsity()
        hr = np.asarray(hr, dtype=np.int64).ravel()
        hc = np.asarray(hc, dtype=np.int64).ravel()
        if np.any(hr < hc):
            raise ValueError("hess_sparsity: expected the lower triangle (row >= col)")
        # CasADi's IPOPT interface wants the upper triangle: transpose the lower one.
        self.hess_sp, self.hess_perm = _ccs_permutation(hc, hr, (self.nx, self.nx), "hess")
        self.reset_counters()
        self.invalidate()

    def reset_counters(self) -> None:
        self.calls = {"eval_f_g": 0, "eval_grad_jac": 0, "eval_hess": 0}
        self.time = 0.0
        # profiling (`set_profile`): ns per method, and in the callbacks' bodies
        self.ns = {"eval_f_g": 0, "eval_grad_jac": 0, "eval_hess": 0}
        self.py_ns = 0

    def set_profile(self, on: bool) -> None:
        """Time each NLP method separately (perf_counter_ns) when on; off, the plain timer
        (an instance attribute shadows the method: no test per call)."""
        if on:
            self._timed = self._timed_profiled  # type: ignore[method-assign]
        else:
            self.__dict__.pop("_timed", None)

    def invalidate(self) -> None:
        self._fg_key: bytes | None = None
        self._fg: tuple[float, np.ndarray] | None = None
        self._d_key: bytes | None = None
        self._d: tuple[np.ndarray, np.ndarray] | None = None

    def _timed(self, method: str, *args: Any) -> Any:
        """`nlp.<method>(*args)`, counted and timed (also when it raises)."""
        t = time.perf_counter()
        try:
            return getattr(self.nlp, method)(*args)
        finally:
            self.calls[method] += 1
            self.time += time.perf_counter() - t

    def _timed_profiled(self, method: str, *args: Any) -> Any:
        """`_timed` that also keeps the time per method in ns."""
        t = time.perf_counter_ns()
        try:
            return getattr(self.nlp, method)(*args)
        finally:
            dt = time.perf_counter_ns() - t
            self.calls[method] += 1
            self.ns[method] += dt
            self.time += dt * 1e-9

    def fg(self, v: np.ndarray) -> tuple[float, np.ndarray]:
        key = v.tobytes()
        if key != self._fg_key:
            f, g = self._timed("eval_f_g", v)
            f, g = float(f), np.asarray(g, dtype=np.float64).ravel()
            self._fg = (f, g)
            self.fg_finite = (math.isfinite(f), _finite(g))
            self._fg_key = key
        assert self._fg is not None
        return self._fg

    def derivs(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = v.tobytes()
        if key != self._d_key:
            grad, jac = self._timed("eval_grad_jac", v)
            self._d = (
                np.asarray(grad, dtype=np.float64).ravel(),
                np.asarray(jac, dtype=np.float64).ravel()[self.jac_perm],
            )
            self.d_finite = (_finite(self._d[0]), _finite(self._d[1]))
            self._d_key = key
        assert self._d is not None
        return self._d

    def hess(self, v: np.ndarray, sigma: float, lam: np.ndarray) -> np.ndarray:
        h = self._timed("eval_hess", v, sigma, lam)
        return np.asarray(h, dtype=np.float64).ravel()[self.hess_perm]


def _finite(a: np.ndarray) -> bool:
    """All of `a` finite (the ufunc's own `all`: no Python-level reduction wrapper)."""
    return bool(np.isfinite(a).all())


class _BufferCallback(ca.Callback):
    """Base of the four callbacks: copy-free buffers, exceptions become evaluation errors."""

    def __init__(
        self, name: str, oracle: _EvalCache, sp_in: list, sp_out: list, names_in, names_out
    ):
        ca.Callback.__init__(self)
        self.oracle = oracle
        self._sp_in = sp_in
        self._sp_out = sp_out
        self._names_in = names_in
        self._names_out = names_out
        self._writes_nothing = not any(sp.nnz() for sp in sp_out)
        self.last_error: str | None = None
        self.construct(name, {"enable_fd": False})

    def get_n_in(self) -> int:
        return len(self._sp_in)

    def get_n_out(self) -> int:
        return len(self._sp_out)

    def get_name_in(self, i: int) -> str:
        return self._names_in[i]

    def get_name_out(self, i: int) -> str:
        return self._names_out[i]

    def get_sparsity_in(self, i: int):
        return self._sp_in[i]

    def get_sparsity_out(self, i: int):
        return self._sp_out[i]

    def has_eval_buffer(self) -> bool:
        return True

    def set_profile(self, on: bool) -> None:
        """Add the time in `_eval` (perf_counter_ns) to the oracle's `py_ns` when on; off,
        `_eval` is the class's own again (no test per call)."""
        if on:
            inner = type(self)._eval
            oracle = self.oracle

            def timed(arg, res) -> bool:
                t = time.perf_counter_ns()
                try:
                    return inner(self, arg, res)
                finally:
                    oracle.py_ns += time.perf_counter_ns() - t

            self._eval = timed  # type: ignore[method-assign]
        else:
            self.__dict__.pop("_eval", None)

    def eval_buffer(self, arg, res) -> int:
        try:
            ok = self._eval(arg, res)
        except Exception as exc:  # reported to IPOPT as a failed evaluation
            self.last_error = f"{type(exc).__name__}: {exc}"
            return 1
        return 0 if ok else 1

    def _eval(self, arg, res) -> bool:  # pragma: no cover - overridden
        raise NotImplementedError


def _out(res, i: int, values) -> None:
    """Write into output buffer i; CasADi passes None for outputs it does not need."""
    buf = res[i]
    if buf is not None:
        np.frombuffer(buf, dtype=np.float64)[:] = values


def _x(arg) -> np.ndarray:
    # Copy: CasADi reuses the input buffer, and the cache key must not alias it.
    return np.frombuffer(arg[0], dtype=np.float64).copy()


class _FG(_BufferCallback):
    def _eval(self, arg, res) -> bool:
        o = self.oracle
        f, g = o.fg(_x(arg))
        if not (o.fg_finite[0] and o.fg_finite[1]):
            self.last_error = "non-finite f or g"
            return False
        _out(res, 0, f)
        if self.oracle.ng:
            _out(res, 1, g)
        return True


class _ValueAndDerivative(_BufferCallback):
    """Outputs (value, derivative) at x: (f, ∇f) for `part` 0, (g, ∂g/∂v) for `part` 1; the
    value only when CasADi asks for it."""

    part: int
    names: tuple[str, str]

    def _eval(self, arg, res) -> bool:
        if self._writes_nothing:  # g and ∂g/∂v of an NLP without constraints
            return True
        v = _x(arg)
        o = self.oracle
        if res[0] is not None:
            value = o.fg(v)[self.part]
            if not o.fg_finite[self.part]:
                self.last_error = f"non-finite {self.names[0]}"
                return False
            _out(res, 0, value)
        deriv = o.derivs(v)[self.part]
        if not o.d_finite[self.part]:
            self.last_error = f"non-finite {self.names[1]}"
            return False
        _out(res, 1, deriv)
        return True


class _GradF(_ValueAndDerivative):
    part = 0
    names = ("f", "gradient")


class _JacG(_ValueAndDerivative):
    part = 1
    names = ("g", "Jacobian")


class _HessL(_BufferCallback):
    def _eval(self, arg, res) -> bool:
        v = _x(arg)
        sigma = float(np.frombuffer(arg[2], dtype=np.float64)[0])
        lam = np.frombuffer(arg[3], dtype=np.float64).copy()
        h = self.oracle.hess(v, sigma, lam)
        if not _finite(h):
            self.last_error = "non-finite Hessian"
            return False
        _out(res, 0, h)
        return True


def _options(
    cold: Mapping[str, Any] | None, warm: Mapping[str, Any] | None
) -> tuple[dict[str, Any], dict[str, Any]]:
    """(cold, warm) IPOPT options of the two instances; the defaults are `IpoptConfig()`'s."""
    base = IpoptConfig()
    cold_opts = dict(base.cold() if cold is None else cold)
    warm_opts = {**cold_opts, **dict(base.warm() if warm is None else warm)}
    return cold_opts, warm_opts


def _prefixed(opts: Mapping[str, Any]) -> dict[str, Any]:
    return {k if k.startswith("ipopt.") else f"ipopt.{k}": v for k, v in opts.items()}


class _StopAt(ca.Callback):
    """IPOPT's iteration callback of the deadline instances: returns 1 (IPOPT stops with
    User_Requested_Stop) once `time.perf_counter()` has reached `deadline`. It sees the
    iterate only to satisfy CasADi's signature; it never changes it. IPOPT calls it once per
    iteration, so a solve overruns its deadline by at most the rest of one iteration."""

    def __init__(self, name: str, nx: int, ng: int) -> None:
        ca.Callback.__init__(self)
        self._nx, self._ng = nx, ng
        self.deadline: float | None = None
        self.construct(name, {})

    def get_n_in(self) -> int:
        return ca.nlpsol_n_out()

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:
        return "stop"

    def get_sparsity_in(self, i: int) -> Any:
        n = ca.nlpsol_out(i)
        if n == "f":
            return ca.Sparsity.scalar()
        if n in ("x", "lam_x"):
            return ca.Sparsity.dense(self._nx)
        if n in ("g", "lam_g"):
            return ca.Sparsity.dense(self._ng)
        return ca.Sparsity(0, 0)

    def eval(self, arg: Any) -> list[int]:
        d = self.deadline
        return [int(d is not None and time.perf_counter() >= d)]


class _BufferedNlpsol:
    """One `nlpsol` instance called through CasADi's `FunctionBuffer`: its inputs and outputs
    are arrays of this object that IPOPT's CasADi interface reads and writes in place.

    Why: the keyword call `solver(x0=..., ...)` converts every numpy argument into a DM and
    every result back, through CasADi's generic call path in Python. Measured, alternated
    on one machine (`benches/bench_nlpsol_call.py`): 0.2 ms of a 1.4 ms warm NMPC call on
    the main job's models and of a 3.5 ms GEM-SMPC one, 0.28 ms of a 0.95 ms
    zero-iteration call of a 120-variable toy; NMPC's Rust evaluations of a whole warm
    solve take 0.12 ms. The numbers are the same: both run the same `Nlpsol::eval` on the
    same values, and an error (an ill-posed bound, say) raises the same RuntimeError.

    `__call__(**args)` takes the keyword call's arguments (`x0`, `p`, `lbx`, ..., `lam_g0`;
    absent ones are CasADi's defaults) and returns its results as new float arrays
    (`x`, `f`, `g`, `lam_x`, `lam_g`, `lam_p`); `stats()` is the last call's `stats()`.
    The buffer's memory keeps its function counters (`n_call_*`, `t_wall_*`, `t_proc_*`)
    from call to call, where a keyword call starts them at zero: `stats()` gives the last
    call's share, as the keyword call's `stats()` does.
    """

    _COUNTERS = ("n_call_", "t_wall_", "t_proc_")

    def __init__(self, function: Any) -> None:
        self.function = f = function
        names = [f.name_in(i) for i in range(f.n_in())]
        self._default = {n: float(f.default_in(i)) for i, n in enumerate(names)}
        self._in = {n: np.full(f.nnz_in(i), self._default[n]) for i, n in enumerate(names)}
        self._out = {f.name_out(i): np.zeros(f.nnz_out(i)) for i in range(f.n_out())}
        # the buffer keeps raw pointers into these arrays: they are filled, never rebound
        self._buf, self._eval = f.buffer()
        for i, n in enumerate(names):
            self._buf.set_arg(i, memoryview(self._in[n]))
        for i, a in enumerate(self._out.values()):
            self._buf.set_res(i, memoryview(a))
        self._totals: dict[str, float] = {}
        self._stats: dict[str, Any] = {}

    def __call__(self, **args: Any) -> dict[str, np.ndarray]:
        unknown = sorted(set(args) - set(self._in))
        if unknown:
            raise ValueError(f"{self.function.name()}: unknown arguments {unknown}")
        for name, a in self._in.items():
            v = args.get(name)
            if v is None:
                a.fill(self._default[name])
                continue
            v = np.asarray(v, dtype=np.float64).ravel()
            if v.shape != a.shape:
                raise ValueError(f"{self.function.name()}: {name} needs {a.size} values, "
                                 f"got {v.size}")
            a[...] = v
        try:
            self._eval()
        finally:
            self._take_stats()
        if self._buf.ret():
            raise RuntimeError(f"{self.function.name()}: evaluation failed "
                               f"(return code {self._buf.ret()})")
        return {name: a.copy() for name, a in self._out.items()}

    def _take_stats(self) -> None:
        raw = self._buf.stats()
        last = dict(raw)
        for k, v in raw.items():
            if k.startswith(self._COUNTERS):
                last[k] = v - self._totals.get(k, 0)
                self._totals[k] = v
        self._stats = last

    def stats(self) -> dict[str, Any]:
        return self._stats


class _TwoInstanceSolver:
    """What both backends share: a cold and a warm IPOPT instance on one problem, and the
    `solve` around them. A backend sets `n_vars`, `n_cons`, `set_parameters` and `_bounds`;
    the hooks below say where its final f, g and its callback statistics come from."""

    n_vars: int
    n_cons: int
    _lock: threading.RLock  # set first by each backend's __init__: one solve at a time
    backend: str = ""
    _profiling: bool = False

    def set_profile(self, on: bool = True) -> None:
        """Record where each solve spends its time in `SolveResult.profile`
        (`gemsmpc.nlp.profile`); changes no number of the solve."""
        with self._lock:
            self._profiling = bool(on)
            self._profile_hooks(self._profiling)

    def _profile_hooks(self, on: bool) -> None:
        """Switch the backend's own timers (the callbacks') on or off."""

    def _profile_extra(self) -> dict[str, Any]:
        """The backend's own entries of a solve's profile record."""
        return {}

    def _profile_record(
        self, stats: Mapping[str, Any], call_ns: int, call_cpu_ns: int, extra: dict[str, Any]
    ) -> dict[str, Any]:
        """The solver's profile record of one `nlpsol` call (`gemsmpc.nlp.profile`); `extra`:
        `_profile_extra()` taken right after the call."""

        def by_fn(prefix: str, scale: float) -> dict[str, int]:
            n = len(prefix)
            return {k[n:]: int(round(float(v) * scale)) for k, v in stats.items()
                    if k.startswith(prefix) and k != f"{prefix}total"}

        return {
            "backend": self.backend,
            "nlpsol_calls": 1,
            "nlpsol_ns": int(call_ns),
            "nlpsol_cpu_ns": int(call_cpu_ns),
            "iterations": int(stats.get("iter_count", 0)),
            "cb_wall_ns": by_fn("t_wall_", 1e9),
            "cb_proc_ns": by_fn("t_proc_", 1e9),
            "cb_calls": by_fn("n_call_", 1),
            **extra,
        }

    def _instances(
        self,
        prefix: str,
        problem: Mapping[str, Any],
        nlpsol_options: Mapping[str, Any],
        ipopt_options: Mapping[str, Any] | None,
        warm_options: Mapping[str, Any] | None,
    ) -> None:
        self.ipopt_options, self.warm_options = _options(ipopt_options, warm_options)
        # the deadline instances (`solve(deadline=...)`) are made on first use: a solver that
        # never gets a deadline pays nothing for them
        self._spec = (prefix, dict(problem), dict(nlpsol_options))
        self._deadline_pair: tuple[Any, Any, _StopAt] | None = None
        self._cold = _BufferedNlpsol(ca.nlpsol(
            f"{prefix}_ipopt_cold",
            "ipopt",
            dict(problem),
            {**nlpsol_options, **_prefixed(self.ipopt_options)},
        ))
        self._warm = _BufferedNlpsol(ca.nlpsol(
            f"{prefix}_ipopt_warm",
            "ipopt",
            dict(problem),
            {**nlpsol_options, **_prefixed(self.warm_options)},
        ))

    def prepare_deadline(self) -> None:
        """Make the deadline instances now (else the first solve with a deadline makes
        them, on its own time)."""
        with self._lock:
            self._deadline_instances()

    def _deadline_instances(self) -> tuple[Any, Any, _StopAt]:
        """(cold, warm, stop): the two instances with the deadline's iteration callback."""
        if self._deadline_pair is None:
            prefix, problem, opts = self._spec
            stop = _StopAt(f"{prefix}_deadline", self.n_vars, self.n_cons)
            opts = {**opts, "iteration_callback": stop}
            cold = _BufferedNlpsol(ca.nlpsol(f"{prefix}_ipopt_cold_dl", "ipopt", problem,
                                             {**opts, **_prefixed(self.ipopt_options)}))
            warm = _BufferedNlpsol(ca.nlpsol(f"{prefix}_ipopt_warm_dl", "ipopt", problem,
                                             {**opts, **_prefixed(self.warm_options)}))
            self._deadline_pair = (cold, warm, stop)
        return self._deadline_pair

    def set_parameters(self, params: Any) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def _bounds(self) -> Any:  # pragma: no cover - overridden
        raise NotImplementedError

    def _begin(self) -> None:
        """Before a solve."""

    def _solver_args(self) -> dict[str, Any]:
        """Arguments of the IPOPT instance besides the start and the bounds."""
        return {}

    def _final_fg(self, out: Mapping[str, Any], x: np.ndarray) -> tuple[float, np.ndarray]:
        """f and g at the last iterate `x`."""
        return float(out["f"][0]), np.asarray(out["g"], dtype=np.float64).ravel()

    def _callback_stats(self, stats: Mapping[str, Any] | None) -> tuple[float, dict[str, int]]:
        """(callback_time, calls) of the solve (`stats` None: the solve raised)."""
        return 0.0, {}

    def _error(self, status: str) -> str | None:
        """The error of a failed solve that ended with `status`."""
        return status

    def solve(
        self,
        x0_guess: np.ndarray | None = None,
        lam_g0: np.ndarray | None = None,
        lam_x0: np.ndarray | None = None,
        params: Any = None,
        warm: bool | None = None,
        deadline: float | None = None,
    ) -> SolveResult:
        """Solve from `x0_guess` (default: zero clipped to the bounds).

        With both multipliers given (and `warm` not False) the warm instance runs a primal-dual
        warm start; otherwise the cold instance starts from `x0_guess` alone. `deadline`: a
        `time.perf_counter()` time; IPOPT stops at its first iteration end past it (status
        `DEADLINE_STATUS`, `x`/`lam_g`/`lam_x` the last iterate; iterates up to the stop are
        those of a solve without a deadline). Never raises. Thread-safe (calls on one
        solver are serialised).
        """
        with self._lock:
            return self._solve(x0_guess, lam_g0, lam_x0, params, warm, deadline)

    def _solve(
        self,
        x0_guess: np.ndarray | None,
        lam_g0: np.ndarray | None,
        lam_x0: np.ndarray | None,
        params: Any,
        warm: bool | None,
        deadline: float | None = None,
    ) -> SolveResult:
        nx, ng = self.n_vars, self.n_cons
        t0 = time.perf_counter()
        self._begin()
        use_warm = lam_g0 is not None and lam_x0 is not None if warm is None else bool(warm)
        try:
            self.set_parameters(params)
            lbx, ubx, lbg, ubg = (np.asarray(b, dtype=np.float64).ravel() for b in self._bounds())
            x0 = (
                np.clip(np.zeros(nx), lbx, ubx)
                if x0_guess is None
                else np.asarray(x0_guess, dtype=np.float64).ravel()
            )
            if x0.shape != (nx,):
                raise ValueError(f"x0_guess: expected {nx} values, got {x0.shape}")
            args: dict[str, Any] = dict(
                x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, **self._solver_args()
            )
            if use_warm:
                if lam_g0 is None or lam_x0 is None:
                    raise ValueError("warm start needs lam_g0 and lam_x0")
                args["lam_g0"] = np.asarray(lam_g0, dtype=np.float64).ravel()
                args["lam_x0"] = np.asarray(lam_x0, dtype=np.float64).ravel()
            if deadline is None:
                solver = self._warm if use_warm else self._cold
            else:
                cold, warm_i, stop = self._deadline_instances()
                solver = warm_i if use_warm else cold
                stop.deadline = deadline
            if deadline is not None and time.perf_counter() >= deadline:
                return self._too_late(x0, args, use_warm, t0)
            if self._profiling:
                c_call, t_call = time.process_time_ns(), time.perf_counter_ns()
                out = solver(**args)
                t_call = time.perf_counter_ns() - t_call
                c_call = time.process_time_ns() - c_call
                t_prof = time.perf_counter_ns()
                extra = self._profile_extra()  # the NLP calls of IPOPT's, not `_final_fg`'s
                t_prof = time.perf_counter_ns() - t_prof
            else:
                out = solver(**args)
            stats = solver.stats()
        except Exception as exc:  # anything from CasADi/IPOPT/the NLP: flagged, not raised
            wall = time.perf_counter() - t0
            callback_time, calls = self._callback_stats(None)
            return SolveResult(
                x=np.full(nx, np.nan),
                f=math.nan,
                g=np.full(ng, np.nan),
                lam_g=np.full(ng, np.nan),
                lam_x=np.full(nx, np.nan),
                success=False,
                status="Exception",
                iterations=0,
                wall_time=wall,
                callback_time=callback_time,
                calls=calls,
                warm=use_warm,
                error=f"{type(exc).__name__}: {exc}",
            )
        wall = time.perf_counter() - t0
        status = str(stats.get("return_status", "Unknown"))
        if deadline is not None and status == "User_Requested_Stop":
            status = DEADLINE_STATUS
        x = np.asarray(out["x"], dtype=np.float64).ravel()
        f, g = self._final_fg(out, x)
        callback_time, calls = self._callback_stats(stats)
        success = status in SUCCESS_STATUSES and bool(np.all(np.isfinite(x)))
        profile = None
        if self._profiling:
            t_rec = time.perf_counter_ns()
            profile = self._profile_record(stats, t_call, c_call, extra)
            # the profile's own bookkeeping, apart from the glue it would otherwise inflate
            profile["profiling_ns"] = t_prof + time.perf_counter_ns() - t_rec
        return SolveResult(
            x=x,
            f=float(f),
            g=np.asarray(g, dtype=np.float64).ravel(),
            lam_g=np.asarray(out["lam_g"], dtype=np.float64).ravel(),
            lam_x=np.asarray(out["lam_x"], dtype=np.float64).ravel(),
            success=success,
            status=status,
            iterations=int(stats.get("iter_count", 0)),
            wall_time=wall,
            callback_time=callback_time,
            calls=calls,
            warm=use_warm,
            error=None if success else self._error(status),
            profile=profile,
        )


    def _too_late(self, x0: np.ndarray, args: Mapping[str, Any], use_warm: bool,
                  t0: float) -> SolveResult:
        """The result of a solve whose deadline passed before IPOPT began: the start."""
        ng = self.n_cons
        return SolveResult(
            x=x0.copy(), f=math.nan, g=np.full(ng, np.nan),
            lam_g=np.asarray(args.get("lam_g0", np.zeros(ng)), dtype=np.float64).copy(),
            lam_x=np.asarray(args.get("lam_x0", np.zeros(self.n_vars)), dtype=np.float64).copy(),
            success=False, status=DEADLINE_STATUS, iterations=0,
            wall_time=time.perf_counter() - t0, callback_time=0.0, warm=use_warm,
            error="the deadline had passed before the solve began",
            profile={"backend": self.backend, "nlpsol_calls": 0} if self._profiling else None,
        )


#: The CasADi external functions `gemsmpc._core` exports (`casadi_begin()` of a Rust NLP).
NATIVE_FUNCTIONS = ("gemsmpc_nlp_fg", "gemsmpc_nlp_grad_f", "gemsmpc_nlp_jac_g",
                    "gemsmpc_nlp_hess_l")
#: The NLP's callbacks: "native" (CasADi calls the Rust core's C functions; no Python inside
#: the solve) or "python" (`casadi.Callback`s over `_EvalCache`).
CROSSINGS = ("native", "python")
#: The flags every Rust-backed `nlpsol` gets.
_RUST_NLPSOL = {
    # These would need CasADi derivatives of the callbacks, which do not exist.
    "no_nlp_grad": True,
    "calc_lam_p": False,
    "calc_lam_x": False,
    "calc_f": False,
    "calc_g": False,
    "bound_consistency": False,
    "error_on_fail": False,
    "print_time": False,
    "verbose_init": False,
}


class _PythonCrossing:
    """The callbacks as `casadi.Callback`s in Python (any NLP with the duck-typed interface)."""

    name = "python"

    def __init__(self, nlp: Any) -> None:
        self.nlp = nlp
        self.oracle = o = _EvalCache(nlp)
        self.nx, self.ng = nx, ng = o.nx, o.ng
        dx, d1, d0 = ca.Sparsity.dense(nx, 1), ca.Sparsity.dense(1, 1), ca.Sparsity(0, 1)
        dg = ca.Sparsity.dense(ng, 1)
        self.fg = _FG("rust_fg", o, [dx], [d1, dg], ["x"], ["f", "g"])
        self.grad_f = _GradF("rust_grad_f", o, [dx, d0], [d1, dx], ["x", "p"], ["f", "grad"])
        self.jac_g = _JacG("rust_jac_g", o, [dx, d0], [dg, o.jac_sp], ["x", "p"], ["g", "jac"])
        self.hess_l = _HessL("rust_hess_l", o, [dx, d0, d1, dg], [o.hess_sp],
                             ["x", "p", "lam_f", "lam_g"], ["hess"])
        x = ca.MX.sym("x", nx)
        fg = self.fg(x)
        self.problem = {"x": x, "f": fg[0], "g": fg[1]}
        self.options = {"grad_f": self.grad_f, "jac_g": self.jac_g, "hess_lag": self.hess_l}

    def callbacks(self) -> tuple[_BufferCallback, ...]:
        return (self.fg, self.grad_f, self.jac_g, self.hess_l)

    def solver_args(self) -> dict[str, Any]:
        return {}

    def invalidate(self) -> None:
        self.oracle.invalidate()

    def begin(self) -> None:
        self.oracle.reset_counters()
        for cb in self.callbacks():
            cb.last_error = None

    def profile_hooks(self, on: bool) -> None:
        self.oracle.set_profile(on)
        for cb in self.callbacks():
            cb.set_profile(on)

    def profile_extra(self) -> dict[str, Any]:
        o = self.oracle
        return {"rust_ns": dict(o.ns), "rust_calls": dict(o.calls), "py_callback_ns": o.py_ns}

    def final_fg(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        return self.oracle.fg(x)  # cached: IPOPT evaluated its last iterate

    def stats(self) -> tuple[float, dict[str, int]]:
        return self.oracle.time, dict(self.oracle.calls)

    def error(self) -> str | None:
        return next((cb.last_error for cb in self.callbacks() if cb.last_error), None)


class _NativeCrossing:
    """The callbacks as the Rust core's CasADi external functions (`gemsmpc._core`'s
    `casadi_begin`): IPOPT → CasADi → Rust, with no Python in between. The NLP's handle is
    the parameter p of every function; the Rust side keeps the last point's values and first
    derivatives (as `_EvalCache` does), counts and times its NLP calls, checks finiteness
    and reports failures to IPOPT as evaluation errors."""

    name = "native"

    def __init__(self, nlp: Any) -> None:
        from gemsmpc import _core

        self.nlp = nlp
        self.nx, self.ng = int(_get(nlp, "n_vars")), int(_get(nlp, "n_cons"))
        self.handle = int(nlp.casadi_begin())
        try:
            fg, grad_f, jac_g, hess_l = (ca.external(f, _core.__file__)
                                         for f in NATIVE_FUNCTIONS)
        finally:
            nlp.casadi_end()
        self._functions = (fg, grad_f, jac_g, hess_l)
        # the patterns CasADi read must be this NLP's (sizes and nonzero counts)
        jr, _ = nlp.jac_sparsity()
        hr, _ = nlp.hess_sparsity()
        got = (fg.sparsity_in(0).numel(), fg.sparsity_out(1).numel(),
               jac_g.sparsity_out(1).nnz(), hess_l.sparsity_out(0).nnz())
        want = (self.nx, self.ng, len(jr), len(hr))
        if got != want:
            raise RuntimeError(f"native crossing: CasADi read the patterns {got} (n_vars, "
                               f"n_cons, Jacobian and Hessian nonzeros), not this NLP's {want}")
        x, p = ca.MX.sym("x", self.nx), ca.MX.sym("p", 1)
        out = fg(x, p)
        self.problem = {"x": x, "p": p, "f": out[0], "g": out[1]}
        self.options = {"grad_f": grad_f, "jac_g": jac_g, "hess_lag": hess_l}
        self._p = np.array([float(self.handle)])

    def solver_args(self) -> dict[str, Any]:
        return {"p": self._p}

    def invalidate(self) -> None:
        """Nothing: the NLP's `set_parameters` drops the Rust side's cached point."""

    def begin(self) -> None:
        self.nlp.casadi_reset()

    def profile_hooks(self, on: bool) -> None:
        """Nothing: the Rust side always counts and times (two clock reads per call)."""

    def profile_extra(self) -> dict[str, Any]:
        st = self.nlp.casadi_stats()
        return {"rust_ns": dict(st["ns"]), "rust_calls": dict(st["calls"]),
                "py_callback_ns": 0}

    def final_fg(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        f, g = self.nlp.eval_f_g(x)  # the NLP's own cache: IPOPT evaluated its last iterate
        return float(f), np.asarray(g, dtype=np.float64).ravel()

    def stats(self) -> tuple[float, dict[str, int]]:
        st = self.nlp.casadi_stats()
        return sum(st["ns"].values()) * 1e-9, dict(st["calls"])

    def error(self) -> str | None:
        return self.nlp.casadi_stats()["last_error"]


class RustNlpSolver(_TwoInstanceSolver):
    """IPOPT on `nlp` (duck-typed interface above) with exact derivatives from `nlp`.

    `ipopt_options`: IPOPT options of the cold instance (default `IpoptConfig().cold()`);
    `warm_options`: extra options of the warm instance (default `IpoptConfig().warm()`).
    `crossing` (`CROSSINGS`): how IPOPT reaches the NLP; default "native" for the Rust NLPs
    (they have `casadi_begin`), "python" for any other object. Both give IPOPT the same
    numbers: the solves are the same bit for bit (tested); "native" spares the Python
    callbacks' cost per call (`docs/controllers.md`, "Where a solve spends its time").

    Raises ValueError at construction if the NLP's sparsity is malformed or `crossing`
    unknown or unavailable; `solve` never raises.
    """

    backend = "rust"

    def __init__(
        self,
        nlp: Any,
        ipopt_options: Mapping[str, Any] | None = None,
        warm_options: Mapping[str, Any] | None = None,
        crossing: str | None = None,
    ) -> None:
        self._lock = threading.RLock()  # one solve at a time (module doc, "Threads")
        self.nlp = nlp
        native = hasattr(nlp, "casadi_begin")
        if crossing is None:
            crossing = "native" if native else "python"
        if crossing not in CROSSINGS:
            raise ValueError(f"crossing: one of {', '.join(CROSSINGS)}, got {crossing!r}")
        if crossing == "native" and not native:
            raise ValueError("crossing 'native' needs a Rust NLP of gemsmpc._core "
                             f"(with casadi_begin); {type(nlp).__name__} has none")
        self._crossing = (_NativeCrossing if crossing == "native" else _PythonCrossing)(nlp)
        self.crossing = crossing
        c = self._crossing
        self._instances("rust", c.problem, {**c.options, **_RUST_NLPSOL}, ipopt_options,
                        warm_options)

    @property
    def oracle(self) -> _EvalCache:
        """The Python crossing's cache (AttributeError on the native crossing)."""
        return self._crossing.oracle  # type: ignore[union-attr]

    @property
    def n_vars(self) -> int:
        return self._crossing.nx

    @property
    def n_cons(self) -> int:
        return self._crossing.ng

    def set_parameters(self, params: Any) -> None:
        """Forward `params` (mapping → keywords, sequence → positional) and drop the cache."""
        if params is None:
            return
        with self._lock:
            if isinstance(params, Mapping):
                self.nlp.set_parameters(**params)
            elif isinstance(params, tuple | list):
                self.nlp.set_parameters(*params)
            else:
                self.nlp.set_parameters(params)
            self._crossing.invalidate()

    def _callbacks(self) -> tuple[_BufferCallback, ...]:
        c = self._crossing
        return c.callbacks() if isinstance(c, _PythonCrossing) else ()

    def _profile_hooks(self, on: bool) -> None:
        self._crossing.profile_hooks(on)

    def _profile_extra(self) -> dict[str, Any]:
        return self._crossing.profile_extra()

    def _bounds(self) -> Any:
        return self.nlp.bounds()

    def _begin(self) -> None:
        self._crossing.begin()

    def _solver_args(self) -> dict[str, Any]:
        return self._crossing.solver_args()

    def _final_fg(self, out: Mapping[str, Any], x: np.ndarray) -> tuple[float, np.ndarray]:
        try:
            return self._crossing.final_fg(x)
        except Exception:
            return math.nan, np.full(self.n_cons, np.nan)

    def _callback_stats(self, stats: Mapping[str, Any] | None) -> tuple[float, dict[str, int]]:
        return self._crossing.stats()

    def _error(self, status: str) -> str | None:
        return self._crossing.error()


class SxNlpSolver(_TwoInstanceSolver):
    """The same solve API on an NLP written in CasADi SX (the reference backend).

    `problem`: {"x", "f", "g", "p"} SX expressions; `bounds()` → (lbx, ubx, lbg, ubg);
    `param_vector(params)` → the numeric value of p for `solve(..., params=...)`.
    IPOPT gets CasADi's own exact Hessian. `callback_time` is CasADi's time in the NLP
    functions (its `t_wall_nlp_*` statistics).
    """

    backend = "casadi"

    def __init__(
        self,
        problem: Mapping[str, Any],
        bounds: Any,
        param_vector: Any,
        ipopt_options: Mapping[str, Any] | None = None,
        warm_options: Mapping[str, Any] | None = None,
    ) -> None:
        self._lock = threading.RLock()  # one solve at a time (module doc, "Threads")
        self._bounds_of = bounds
        self._param_vector = param_vector
        self.n_vars = int(problem["x"].numel())
        self.n_cons = int(problem["g"].numel())
        base = {"print_time": False, "error_on_fail": False, "verbose_init": False}
        self._instances("sx", problem, base, ipopt_options, warm_options)
        self._p = np.zeros(int(problem["p"].numel())) if "p" in problem else np.zeros(0)

    def set_parameters(self, params: Any) -> None:
        if params is not None:
            with self._lock:
                self._p = np.asarray(self._param_vector(params), dtype=np.float64).ravel()

    def _bounds(self) -> Any:
        return self._bounds_of()

    def _solver_args(self) -> dict[str, Any]:
        return {"p": self._p}

    def _callback_stats(self, stats: Mapping[str, Any] | None) -> tuple[float, dict[str, int]]:
        if stats is None:
            return 0.0, {}
        cb = sum(float(v) for k, v in stats.items() if k.startswith("t_wall_nlp_"))
        calls = {
            k[len("n_call_") :]: int(v) for k, v in stats.items() if k.startswith("n_call_nlp_")
        }
        return cb, calls
