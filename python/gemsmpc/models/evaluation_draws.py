"""The evaluation's random draws, taken now and in order; its computations, run later.

`evaluate_models` draws every random number of a conditional state from one generator, in a
fixed order: the truth's noise, each model's latents, the truth resample's noise, the
subsample and permutation indices, the lobe shares' draws. The numbers are decided by that
order alone. The work on them (the true law, the models' decoders, the pair sums, the
moments) uses no randomness, so it may run on another thread while the next numbers are
drawn, and give the same bits. Here: the draws, each returning the computation as a thunk,
and `Tasks`, which runs thunks inline or on a small thread pool.

Why threads: the work is numpy, scipy and Rust calls that release the GIL (the pair sums'
`cdist`, the kernels' `exp`, `gemsmpc._core.Mlp.forward`, the law's residual), and in
`gemsmpc train` the evaluation runs after the trainings, with the other cores idle.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np

from gemsmpc.models.networks import F64
from gemsmpc.models.normalisation import take_residual

#: Draws per decoder or law call: bounds the temporary arrays of a 10⁶-draw lobe share.
CHUNK = 200_000

#: The threads of an evaluation by default.
DEFAULT_WORKERS = 2


class Tasks:
    """Runs thunks: inline when `workers` is 1 (each `submit` computes at once, in the order
    of the calls), else on `workers` threads. A task may wait for the result of a task
    submitted before it: the pool takes tasks first in, first out, so that task has started
    on another thread (or finished) and cannot wait for this one."""

    def __init__(self, workers: int) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"evaluation workers: an integer >= 1, got {workers!r}")
        self._pool = ThreadPoolExecutor(workers, "gemsmpc-eval") if workers > 1 else None

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future[Any]:
        if self._pool is not None:
            return self._pool.submit(fn, *args)
        done: Future[Any] = Future()
        done.set_result(fn(*args))
        return done

    def close(self) -> None:
        """Waits for the running tasks and drops the queued ones (after an error)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> Tasks:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def truth_at(law: Any, xc: F64, w: F64) -> F64:
    """Draws (n, n_r) of the true r(xc, w) at one state: the state passed once as (1, n_r),
    broadcast by the law against w (n, noise_dim) (a law whose f costs per state, e.g. a
    quadrature, computes it once; a broadcasting law gives the bits of a broadcast (n, n_r)
    state); a law that does not broadcast gets the (n, n_r) state."""
    n = w.shape[0]
    r = np.asarray(law.residual(xc[None, :], w))
    if r.shape != (n, xc.shape[0]):
        r = np.asarray(law.residual(np.broadcast_to(xc, (n, xc.shape[0])), w))
    return r


def core_of(mdl: Any, cores: dict[int, Any]) -> Any:
    """The OCP decoder of an uncertainty model in Rust (``ocp_decoder().to_core()``, built
    once per model and kept in ``cores``), or None for a model without one."""
    if id(mdl) not in cores:
        try:
            cores[id(mdl)] = mdl.ocp_decoder().to_core()
        except (ImportError, AttributeError):
            cores[id(mdl)] = None
    return cores[id(mdl)]


def draw_model(mdl: Any, xc: F64, n: int, rng: np.random.Generator,
               cores: dict[int, Any]) -> Callable[[], F64]:
    """``mdl.sample(xc, n, rng)`` (n, n_r) physical, as a thunk: the latents are drawn now,
    as `sample` draws them (the generator is left where `sample` leaves it); the thunk
    decodes them through the model's OCP decoder in Rust. That equals numpy's decoder to
    rounding (1e-15 relative; the residual scaling is folded into the last layer) and is
    3–5× faster at 100,000 draws. A model without an OCP decoder is sampled now."""
    core = core_of(mdl, cores)
    if core is None:
        y = np.asarray(mdl.sample(xc, n, rng), dtype=np.float64)
        return lambda: y
    norm = mdl.normalisation
    xc = np.asarray(xc, dtype=np.float64)
    n_r = norm.n_r
    if xc.shape not in ((norm.n_x,), (n_r,)):
        raise ValueError(f"sample: x must be ({norm.n_x},) or ({n_r},), got {xc.shape}")
    xn = norm.x_to_n(xc if xc.shape == (n_r,) else take_residual(xc, norm.residual))
    nw = mdl.latent_dim
    latents = [rng.standard_normal((min(CHUNK, n - i), nw)) for i in range(0, n, CHUNK)]

    def decode() -> F64:
        out = np.empty((n, n_r))
        i = 0
        for w in latents:
            k = w.shape[0]
            inp = np.empty((k, nw + n_r))
            inp[:, :-n_r] = w
            inp[:, -n_r:] = xn
            out[i:i + k] = norm.residual_from_n(np.asarray(core.forward(inp)))
            i += k
        return out

    return decode


def draw_lobe_law(law: Any, xc: F64, n: int, rng: np.random.Generator, noise_dim: int,
                  threshold: float) -> Callable[[], float]:
    """The share of ``n`` draws of the true law at xc whose first component exceeds
    ``threshold``, as a thunk (the noise drawn now, in chunks)."""
    noise = [rng.standard_normal((min(CHUNK, n - i), noise_dim)) for i in range(0, n, CHUNK)]

    def share() -> float:
        hits = 0
        for w in noise:
            hits += int(np.count_nonzero(truth_at(law, xc, w)[:, 0] > threshold))
        return hits / n

    return share


def draw_lobe_model(mdl: Any, xc: F64, n: int, rng: np.random.Generator,
                    cores: dict[int, Any], threshold: float) -> Callable[[], float]:
    """The same share for ``n`` draws of an uncertainty model (`draw_model`, in chunks)."""
    parts = [draw_model(mdl, xc, min(CHUNK, n - i), rng, cores) for i in range(0, n, CHUNK)]

    def share() -> float:
        return sum(int(np.count_nonzero(p()[:, 0] > threshold)) for p in parts) / n

    return share
