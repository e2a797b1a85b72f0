"""Uncertainty models trained side by side, one process per model.

`gemsmpc train --variants truth,wae-paper` trains three uncertainty models on the same f̂
(the default one and the two variants). Each trains on one torch thread
(`networks.deterministic_torch`: these nets gain nothing from more, and a fixed count keeps
the reductions reproducible), so on a machine with k cores they can run k at a time: the
same calls of `training.train_uncertainty` with the same arguments in fresh processes, hence
bitwise the same models as one after the other (a test checks it), in the time of the
longest instead of the sum.

Each training also runs on one numpy BLAS thread (`gemsmpc.blas.one_blas_thread`), here and
in the workers. The residuals of f̂ it trains on are numpy matrix products, and some OpenBLAS
kernels round differently by thread count (measured: the Prescott kernels' dgemm of (n, 30)
by (30, 30) differs in a few last bits between 1 and 2 threads). A spawned worker takes its
thread count from the environment at spawn time, which is not always the parent's: a Dask
nanny started in this process sets OPENBLAS_NUM_THREADS=1 (and OMP_, MKL_) in `os.environ`
and leaves it there. CI caught a main model one bit apart that way.

The workers are spawned (a forked torch is not safe), so each pays one import of torch (a
few seconds); with one worker, or one model, everything runs in this process, with the
per-epoch progress bars.
"""

from __future__ import annotations

import multiprocessing
import os
import time
from collections.abc import Mapping
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

from gemsmpc.progress import progress_bar

__all__ = ["default_workers", "train_uncertainties"]


def default_workers() -> int:
    """One worker per core this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _train_one(ds: Any, prediction: Any, kind: str, config: Any, seed: int, law: Any,
               system: Any, progress: bool = False) -> tuple[Any, Any, float]:
    from gemsmpc.blas import one_blas_thread
    from gemsmpc.models.training import train_uncertainty

    t0 = time.perf_counter()
    with one_blas_thread():
        model, history = train_uncertainty(ds, prediction, kind, config, seed, progress, law,
                                           system)
    return model, history, time.perf_counter() - t0


def train_uncertainties(ds: Any, prediction: Any, jobs: Mapping[str, Any], seed: int,
                        system: Any, law: Any = None, progress: bool = False,
                        workers: int = 1) -> dict[str, tuple[Any, Any, float]]:
    """`training.train_uncertainty(ds, prediction, kind, config, seed, ...)` for every
    {kind: config} of `jobs` (configurations resolved and checked by the caller), on up to
    `workers` processes; returns {kind: (model, history, seconds)} in the order of `jobs`.
    `law`: the true residual law of the truth ceiling (None: each process takes the
    system's plant's). An error of one training is raised here (the others are cancelled)."""
    workers = max(1, min(int(workers), len(jobs)))
    if workers == 1:
        return {kind: _train_one(ds, prediction, kind, cfg, seed, law, system, progress)
                for kind, cfg in jobs.items()}
    done: dict[str, tuple[Any, Any, float]] = {}
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futures = {pool.submit(_train_one, ds, prediction, kind, cfg, seed, law, system):
                   kind for kind, cfg in jobs.items()}
        bar = progress_bar(total=len(futures), enabled=progress, leave=False, unit="model",
                           desc=f"uncertainty models ({workers} processes)")
        try:
            for fut in as_completed(futures):
                done[futures[fut]] = fut.result()
                bar.update(1)
                bar.set_postfix_str(", ".join(done))
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)  # the queued ones never start
            raise
        finally:
            bar.close()
    return {kind: done[kind] for kind in jobs}
