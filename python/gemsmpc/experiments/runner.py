"""Run a study: tasks (controller, run), three executors, atomic results, resumption.

Workers compute, the driver writes: every executor returns a run's columns to the calling
process, which writes the run file atomically as soon as it arrives. So a study on a Dask
cluster needs no shared filesystem for results, only the models directory on each worker.

Executors (the numbers do not depend on the choice, only the wall time does):
- in-process (`workers=1`, no scheduler);
- a local process pool (`workers>1`): `ProcessPoolExecutor` with the spawn context (CasADi/
  IPOPT is not thread-safe; fork after threads is unsafe), BLAS/OpenMP threads set to 1;
- Dask distributed (`scheduler="tcp://..."`): one task per run. Run the workers with
  `--nthreads 1` (a process-wide lock serialises runs inside a worker process anyway).

Each worker process builds a controller once and reuses it for every run it gets (`reset()`
between runs), because construction (model loading, CasADi graphs) is the slow part.

A start is checked completely before anything is written (`prepare_study`), and the study
directory is held by `run_study` from start to end (`storage.study_lock`): a second process
into the same folder is refused with the holder's pid, and never removes its files.
"""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gemsmpc.controllers.base import Controller
from gemsmpc.controllers.table import build_controller, entry
from gemsmpc.experiments.ablation import check_plant_rows
from gemsmpc.experiments.closed_loop import simulate_run
from gemsmpc.experiments.protocol import StudySettings, check_study_memory, json_digest
from gemsmpc.experiments.reuse import copy_reusable_runs
from gemsmpc.experiments.start import start_state
from gemsmpc.experiments.storage import (
    check_study_dir,
    finished_runs,
    make_manifest,
    open_study_dir,
    study_lock,
    write_run,
)
from gemsmpc.fileio import DirectoryLock
from gemsmpc.models.io import models_hash
from gemsmpc.plant.interface import Plant
from gemsmpc.progress import progress_bar
from gemsmpc.system import System


@dataclass(frozen=True)
class RunTask:
    """One unit of work: run `run` of `controller` (picklable, sent to workers)."""

    settings: dict[str, Any]  # StudySettings.to_json()
    controller: str
    run: int
    models_dir: str | None
    x0: tuple[float, ...]  # (n_x,)
    u_start: tuple[float, ...]  # (n_u,)
    #: the study's system (pickled as its definition and source file); None: the one the
    #: settings name (a shipped system)
    system: System | None = None


#: The message when `--scheduler` is used without Dask installed.
DASK_MISSING = (
    "--scheduler needs Dask (dask.distributed), which is an optional extra: "
    "pip install 'gemsmpc[dask]' (from a source tree: pip install '.[dask]')"
)

# Per-process cache: (settings digest, controller) -> (plant, controller).
_CACHE: dict[tuple[str, str], tuple[Plant, Controller]] = {}
_LOCK = threading.Lock()


def compute_run(task: RunTask) -> dict[str, Any]:
    """Worker side: simulate one run with this process's (cached) controller."""
    settings = StudySettings.from_json(task.settings, system=task.system)
    key = (settings.digest(), task.controller)
    with _LOCK:
        if key not in _CACHE:
            plant = settings.system.make_plant()
            ctrl = build_controller(
                task.controller, plant, task.models_dir, settings.controller_config,
                system=settings.system,
            )
            _CACHE[key] = (plant, ctrl)
        plant, ctrl = _CACHE[key]
        cols = simulate_run(
            ctrl,
            plant,
            settings,
            task.run,
            np.asarray(task.x0),
            np.asarray(task.u_start),
            task.controller,
        )
    return {"controller": task.controller, "run": task.run, "columns": cols, "pid": os.getpid()}


def _init_worker() -> None:
    # Threads would only oversubscribe: one worker per core, runs are sequential in it. The
    # environment (OMP_NUM_THREADS=1, ...) covers BLAS, OpenMP and torch; torch is not
    # imported here (it costs seconds and hundreds of MB) but capped if a controller did.
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


# GEMSMPC_THREADS: the sample NLPs' evaluation threads (`gemsmpc.nlp.threads`).
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "GEMSMPC_THREADS")


@contextmanager
def _single_threaded_children() -> Iterator[None]:
    """Spawned children inherit the environment: one BLAS/OpenMP thread each."""
    old = {k: os.environ.get(k) for k in _THREAD_VARS}
    for k in _THREAD_VARS:
        os.environ[k] = "1"
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@dataclass
class StudyResult:
    """What `run_study` did: the directory, whether it resumed, runs computed and skipped."""

    study_dir: Path
    resumed: bool
    computed: list[tuple[str, int]]
    skipped: int
    #: runs copied from `reuse_from` (`gemsmpc.experiments.reuse`), counted in `skipped` too
    reused: list[tuple[str, int]] = field(default_factory=list)


@dataclass
class PreparedStudy:
    """An opened study directory, held by this process (`lock`) until `close()`: final
    settings (with the models hash), pending tasks."""

    settings: StudySettings
    tasks: list[RunTask]
    n_done: int
    resumed: bool
    study_dir: Path
    lock: DirectoryLock | None = None
    reused: list[tuple[str, int]] = field(default_factory=list)

    def close(self) -> None:
        """Release the study directory (another process may open it then)."""
        if self.lock is not None:
            self.lock.release()
            self.lock = None

    def __enter__(self) -> PreparedStudy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _check_scheduler(scheduler: str | None) -> None:
    if not scheduler:
        return
    try:
        import distributed  # noqa: F401
    except ImportError as exc:
        raise ValueError(DASK_MISSING) from exc


def prepare_study(
    settings: StudySettings,
    out_dir: str | Path,
    models_dir: str | Path | None,
    keep_controllers: bool = True,
    reuse_from: str | Path | None = None,
) -> PreparedStudy:
    """Check everything, then open (create or check) the study directory, hold it, and list
    the runs still to compute. The caller must `close()` the result (or use it in `with`).

    Everything is checked before anything is written, so a refused start leaves the folder
    as it was (not even created): the settings (`StudySettings` checks itself, including the
    controller options), the models (loaded, for any model controller), the plant of the
    settings' system and the rows that need its true mean (`ablation.check_plant_rows`),
    every controller (built once here with its options; with `keep_controllers` the
    in-process executor reuses them), the start state (`start.start_state`), the study
    directory (`check_study_dir`). Then the directory is created
    and locked (`study_lock`, held until `close()`), leftover temporary files are removed,
    the manifest is created and the finished runs are checked. With `reuse_from` (another
    study's directory), the runs still to compute that it has finished with the same closed
    loop are copied from it (`gemsmpc.experiments.reuse`) and count as finished.

    # Errors
    ValueError for a model controller without models, unloadable models
    (`ModelFileError`), bad controller options, a settings mismatch with an existing study
    (StudyMismatchError), an invalid run file; StudyLockedError if another process holds
    the directory; ResourceLimitError if the study cannot fit in memory.
    """
    out = Path(out_dir)
    check_study_memory(settings)
    model_ctrls = [c for c in settings.controllers if entry(c).needs_models]
    needs_models = bool(model_ctrls)
    if needs_models and models_dir is None:
        raise ValueError(f"--models is required for the controllers {', '.join(model_ctrls)}")
    models = None
    mhash = ""
    if needs_models:
        assert models_dir is not None
        mhash = models_hash(models_dir)  # FileNotFoundError names a missing directory
        from gemsmpc.models import load_models

        models = load_models(Path(models_dir), system=settings.system)
    if settings.models_hash and settings.models_hash != mhash:
        raise ValueError("settings.models_hash does not match the models directory")
    if settings.models_hash != mhash:
        settings = StudySettings.from_json({**settings.to_json(), "models_hash": mhash},
                                          system=settings.system)
    system = settings.system
    plant = system.make_plant()
    check_plant_rows(system, plant, settings.controllers)
    digest = settings.digest()
    built: dict[tuple[str, str], tuple[Plant, Controller]] = {}
    for c in settings.controllers:
        p = system.make_plant()
        try:
            ctrl = build_controller(c, p, models, settings.controller_config, system=system)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"controller {c!r} cannot be built: {exc}") from exc
        built[(digest, c)] = (p, ctrl)
    x0, u_start = start_state(system, plant, settings.start, settings.reference()[0])
    mdir = None if models_dir is None or not needs_models else str(Path(models_dir).resolve())
    manifest = make_manifest(settings, system.version, x0, u_start, mdir)
    check_study_dir(out, manifest)  # read-only: a refused start writes nothing

    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    lock = study_lock(out)
    try:
        lock.acquire()
        resumed = open_study_dir(out, manifest)
        done = finished_runs(out, settings)
        reused: list[tuple[str, int]] = []
        if reuse_from is not None:
            pending = [(c, r) for r in range(settings.runs) for c in settings.controllers
                       if (c, r) not in done]
            reused = copy_reusable_runs(reuse_from, out, settings, manifest, pending)
            done |= set(reused)
    except BaseException:
        lock.release()
        if created:
            try:
                out.rmdir()
            except OSError:
                pass
        raise
    if keep_controllers:
        with _LOCK:
            for key, value in built.items():
                _CACHE.setdefault(key, value)
    # Run-major order: an interrupted study holds complete, paired runs of every controller.
    tasks = [
        RunTask(settings.to_json(), c, r, mdir, tuple(x0), tuple(u_start), system)
        for r in range(settings.runs)
        for c in settings.controllers
        if (c, r) not in done
    ]
    return PreparedStudy(settings, tasks, len(done), resumed, out, lock, reused)


def run_study(
    settings: StudySettings,
    out_dir: str | Path,
    models_dir: str | Path | None = None,
    workers: int = 1,
    scheduler: str | None = None,
    progress: bool = True,
    on_run: Callable[[str, int, Path], None] | None = None,
    reuse_from: str | Path | None = None,
) -> StudyResult:
    """Run (or resume) a study into `out_dir`; finished runs are skipped, never recomputed.
    `reuse_from`: a study directory whose finished runs with the same closed loop are copied
    instead of computed (`gemsmpc.experiments.reuse`; `StudyResult.reused`).

    `workers=1` runs in this process; `workers>1` in a spawn process pool; `scheduler` (an
    address) on a Dask cluster. `on_run(controller, run, path)` is called after each file.
    The study directory belongs to this call from start to end (`prepare_study`): a second
    process (or thread) that opens it meanwhile gets StudyLockedError naming this pid.
    """
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise ValueError(f"workers: must be a positive integer, got {workers!r}")
    _check_scheduler(scheduler)
    in_process = not scheduler and workers == 1
    with prepare_study(settings, out_dir, models_dir, keep_controllers=in_process,
                       reuse_from=reuse_from) as prep:
        settings, tasks, n_done, out = prep.settings, prep.tasks, prep.n_done, prep.study_dir
        computed: list[tuple[str, int]] = []
        if tasks:
            results = map_tasks(compute_run, tasks, workers, scheduler, key=_dask_key)
            total = n_done + len(tasks)
            with progress_bar(
                total=total, initial=n_done, unit="run", desc="study", enabled=progress
            ) as bar:
                for res in results:
                    path = write_run(out, settings, res["controller"], res["run"], res["columns"])
                    computed.append((res["controller"], res["run"]))
                    bar.update(1)
                    if on_run is not None:
                        on_run(res["controller"], res["run"], path)
        return StudyResult(out, prep.resumed, computed, n_done, prep.reused)


def _dask_key(t: RunTask) -> str:
    """A run's Dask key: readable in the dashboard, unique per settings."""
    return f"gemsmpc-run-{t.controller}-{t.run}-{json_digest(t.settings)[:12]}"


def map_tasks(
    fn: Callable[[Any], Any],
    tasks: list[Any],
    workers: int = 1,
    scheduler: str | None = None,
    key: Callable[[Any], str] | None = None,
) -> Iterator[Any]:
    """`fn(task)` for every task on the study's executors, results in order of completion:
    in this process (`workers=1`, no scheduler, or a single task), a local spawn pool of
    `workers` processes with one BLAS/OpenMP thread each, or a Dask cluster (`scheduler`;
    `key(task)` names its future). `fn` must be a module-level function and the tasks
    picklable (the study's runs; other commands' work: `gemsmpc policy`)."""
    if not tasks:
        return
    if scheduler:
        _check_scheduler(scheduler)
        try:
            from distributed import Client, as_completed
        except ImportError as exc:
            raise ValueError(DASK_MISSING) from exc
        client = Client(scheduler, set_as_default=False, timeout="30s")
        try:
            futures = [client.submit(fn, t, pure=False, **({} if key is None else {"key": key(t)}))
                       for t in tasks]
            try:
                for fut in as_completed(futures, loop=client.loop):
                    yield fut.result()
            finally:
                client.cancel(futures)
        finally:
            client.close()
        return
    if workers <= 1 or len(tasks) == 1:
        for t in tasks:
            yield fn(t)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures import as_completed as done

    pool = ProcessPoolExecutor(
        max_workers=min(workers, len(tasks)), mp_context=mp.get_context("spawn"),
        initializer=_init_worker,
    )
    try:
        # The spawn pool starts its workers at submit, not at construction: the environment
        # must hold until every task is submitted, or the workers get one thread per core.
        with _single_threaded_children():
            futs = [pool.submit(fn, t) for t in tasks]
        for fut in done(futs):
            yield fut.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
