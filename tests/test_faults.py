"""Fault injection: what a user can do wrong, or what can go wrong around a job, ends in a
clear message and leaves everything intact.

Threads on one controller, two studies on one folder, a failed start and its fixed rerun,
jobs too big for memory, crafted model files, malformed version fields, unknown controller
options, a bad bench output path, stray run files, `--version`, progress bars in logs.
The study cases run on the ORACLE baseline (fast); the controller cases on tiny models.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
import zipfile
from pathlib import Path

import gemsmpc
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from gemsmpc.cli import main
from gemsmpc.experiments import StudyMismatchError, StudySettings, run_study, summarize
from gemsmpc.experiments.closed_loop import TIMING_COLUMNS
from gemsmpc.experiments.storage import (
    MANIFEST,
    StrayFileWarning,
    StudyLockedError,
    load_runs,
    run_path,
    study_lock,
)
from gemsmpc.experiments.summary import SUMMARY_VERSION
from gemsmpc.fileio import LOCK_NAME, DirectoryLock, DirectoryLockedError, atomic_create
from gemsmpc.limits import ResourceLimitError

# an end-to-end job of the command line: run once, not in the test command's second pass
# with other kernel sets (`-m "not pipeline"`: its exact assertions are same-path ones,
# resume and file round trips; the numerics it drives are tested across kernels elsewhere)
pytestmark = pytest.mark.pipeline

#: Where the gemsmpc under test was imported from (site-packages after `pip install`, or a
#: source tree on PYTHONPATH): subprocesses must import the same one.
PACKAGE_PARENT = Path(gemsmpc.__file__).resolve().parents[1]


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(PACKAGE_PARENT), *filter(None, [env.get("PYTHONPATH")])]
    )
    env.pop("GEMSMPC_DEBUG", None)
    env.update(extra)
    return env


def _cli(*argv: str, **env: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "gemsmpc.cli", *argv],
        capture_output=True,
        text=True,
        timeout=300,
        env=_env(**env),
    )


def _oracle(runs: int = 2, cycles: int = 6, **kw) -> StudySettings:  # type: ignore[no-untyped-def]
    return StudySettings(
        controllers=kw.pop("controllers", ("oracle",)),
        runs=runs,
        cycles=cycles,
        segment=3,
        seed=kw.pop("seed", 5),
        **kw,
    )


def _contents(study: Path) -> dict[str, pd.DataFrame]:
    return {
        str(p.relative_to(study)): pq.read_table(p).to_pandas().drop(columns=list(TIMING_COLUMNS))
        for p in sorted((study / "runs").rglob("*.parquet"))
    }


def _assert_same_runs(a: Path, b: Path) -> None:
    ca, cb = _contents(a), _contents(b)
    assert ca.keys() == cb.keys() and ca
    for k in ca:
        pd.testing.assert_frame_equal(ca[k], cb[k], check_exact=True)


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny models directory (3000 cycles of data, a few epochs), made by the CLI."""
    root = tmp_path_factory.mktemp("faults")
    common = ["--no-plots", "--no-progress"]
    data = ["data", "--cycles", "3000", "--seed", "1", "--out", str(root / "data")]
    assert main([*data, *common]) == 0
    assert (
        main(
            [
                "train", "--data", str(root / "data"), "--out", str(root / "models"),
                "--epochs-fhat", "3", "--epochs-wae", "2", "--eval-samples", "100", *common,
            ]
        )
        == 0
    )
    return root / "models"


# -- 1. threads on one controller -------------------------------------------------------------

_THREADS_SCRIPT = textwrap.dedent(
    """
    import json, sys, threading
    import numpy as np
    from gemsmpc.controllers.table import build_controller
    from gemsmpc.models import load_models
    from gemsmpc.plant.interface import make_plant

    models = load_models(sys.argv[1])
    name, options = sys.argv[2], json.loads(sys.argv[3])
    ctrl = build_controller(name, make_plant("virtual-engine"), models, {name: options})
    # mid-range states and references the tiny models hold in steady state
    jobs = [
        (np.array([7.0 + 0.3 * (i % 4), 2.8 + 0.05 * (i % 3), 2.0]), (7.0, 2.8 if i % 2 else 3.2))
        for i in range(12)
    ]
    def answer(sol):
        return [float(v) for v in sol.u0] + [bool(sol.success)]
    sequential = [answer(ctrl.solve(x, r, warm=False)) for x, r in jobs]

    threaded = [None] * len(jobs)
    errors = []
    def worker(k):
        try:
            for i in range(k, len(jobs), 3):
                threaded[i] = answer(ctrl.solve(jobs[i][0], jobs[i][1], warm=False))
        except BaseException as exc:
            errors.append(repr(exc))
    def poker():  # the warm-state API, concurrently with the solves
        try:
            for _ in range(200):
                ctrl.warm_state(); ctrl.last_iterate(); ctrl.trim(7.0, 2.8)
        except BaseException as exc:
            errors.append(repr(exc))
    threads = [threading.Thread(target=worker, args=(k,)) for k in range(3)]
    threads.append(threading.Thread(target=poker))
    for t in threads: t.start()
    for t in threads: t.join()

    # warm-started closed loops from two threads: no crash, finite inputs
    warm = []
    def loop():
        try:
            for x, r in jobs:
                sol = ctrl.solve(x, r)
                warm.append(bool(np.all(np.isfinite(sol.u0))))
            ctrl.reset()
        except BaseException as exc:
            errors.append(repr(exc))
    threads = [threading.Thread(target=loop) for _ in range(2)]
    for t in threads: t.start()
    for t in threads: t.join()
    print(json.dumps({"sequential": sequential, "threaded": threaded, "errors": errors,
                      "warm_finite": all(warm) and len(warm) == 2 * len(jobs)}))
    """
)


@pytest.mark.parametrize(
    ("name", "options"), [("gem", {}), ("nmpc", {"backend": "casadi"})], ids=["gem", "nmpc-casadi"]
)
def test_two_threads_on_one_controller_no_crash_same_answers(
    tiny_models: Path, name: str, options: dict
) -> None:
    # In a subprocess: without the lock the process died inside CasADi (SIGSEGV/SIGABRT).
    proc = subprocess.run(
        [sys.executable, "-c", _THREADS_SCRIPT, str(tiny_models), name, json.dumps(options)],
        capture_output=True,
        text=True,
        timeout=600,
        env=_env(),
    )
    assert proc.returncode == 0, f"exit {proc.returncode}: {proc.stderr[-2000:]}"
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["errors"] == []
    assert out["threaded"] == out["sequential"]  # bitwise: the same solves, serialised
    assert all(a[-1] for a in out["sequential"]), "the solves should succeed"
    assert out["warm_finite"]


def test_controller_methods_hold_one_lock(tiny_models: Path) -> None:
    from gemsmpc.controllers.table import build_controller
    from gemsmpc.models import load_models
    from gemsmpc.plant.interface import make_plant

    ctrl = build_controller("nmpc", make_plant("virtual-engine"), load_models(tiny_models), {})
    entered = threading.Event()
    done: list[str] = []

    def other() -> None:
        entered.set()
        ctrl.reset()  # must wait for the lock held below
        done.append("reset")

    with ctrl._lock:  # what `solve` holds
        t = threading.Thread(target=other)
        t.start()
        entered.wait(5)
        time.sleep(0.2)
        assert done == []  # blocked while a "solve" is in progress
    t.join(5)
    assert done == ["reset"]


# -- 2. two studies on one folder --------------------------------------------------------------


def test_second_study_is_refused_with_the_holders_pid_and_the_first_completes(
    tmp_path: Path,
) -> None:
    runs, cycles = 30, 12
    study = tmp_path / "study"
    first = subprocess.Popen(
        [
            sys.executable, "-m", "gemsmpc.cli", "study", "--controllers", "oracle",
            "--runs", str(runs), "--cycles", str(cycles), "--segment", "3", "--seed", "5",
            "--workers", "1", "--no-progress", "--bootstrap", "100", "--out", str(study),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(),
    )
    try:
        deadline = time.monotonic() + 120
        while not list((study / "runs").rglob("*.parquet")) if (study / "runs").exists() else True:
            assert first.poll() is None, first.communicate()[1]
            assert time.monotonic() < deadline, "the first study never wrote a run"
            time.sleep(0.02)
        assert (study / LOCK_NAME).read_text().startswith(f"pid {first.pid}\n")
        # a temporary file of the first study: the second must not remove it
        live_tmp = study / "runs" / "oracle" / f".run_0029.parquet.{first.pid}.abc.tmp"
        live_tmp.write_bytes(b"in progress")

        settings = _oracle(runs=runs, cycles=cycles)
        with pytest.raises(StudyLockedError, match=rf"in use by another process \(pid {first.pid}"):
            run_study(settings, study, workers=1, progress=False)
        assert first.poll() is None, "the refusal must come while the first study runs"
        assert live_tmp.exists()
        # the command line: one line, exit code 1, the holder's pid
        second = _cli(
            "study", "--controllers", "oracle", "--runs", str(runs), "--cycles", str(cycles),
            "--segment", "3", "--seed", "5", "--workers", "1", "--no-progress", "--out", str(study),
        )
        if first.poll() is None:
            assert second.returncode == 1, second.stderr
            assert f"pid {first.pid}" in second.stderr and "Traceback" not in second.stderr
            assert len(second.stderr.strip().splitlines()) == 1
        out, err = first.communicate(timeout=300)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    assert first.returncode == 0, err
    assert f"{runs} runs computed, 0 already finished" in out
    assert not (study / LOCK_NAME).exists()  # released (and removed) at the end

    reference = tmp_path / "undisturbed"
    run_study(_oracle(runs=runs, cycles=cycles), reference, workers=1, progress=False)
    _assert_same_runs(study, reference)
    # the next start holds the lock, so it removes leftover temporary files
    again = run_study(_oracle(runs=runs, cycles=cycles), study, workers=1, progress=False)
    assert again.computed == [] and not live_tmp.exists()


def test_directory_lock_is_released_when_the_holder_is_killed(tmp_path: Path) -> None:
    script = (
        "import sys, time\n"
        "from gemsmpc.fileio import DirectoryLock\n"
        "DirectoryLock(sys.argv[1]).acquire()\n"
        "print('locked', flush=True)\n"
        "time.sleep(600)\n"
    )
    holder = subprocess.Popen(
        [sys.executable, "-c", script, str(tmp_path)], stdout=subprocess.PIPE, text=True, env=_env()
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "locked"
        with pytest.raises(DirectoryLockedError, match=f"pid {holder.pid}") as info:
            DirectoryLock(tmp_path).acquire()
        assert info.value.pid == holder.pid
        holder.send_signal(signal.SIGKILL)
        holder.wait(30)
    finally:
        if holder.poll() is None:
            holder.kill()
    # kill -9: the operating system released the lock; the stale file names a dead pid
    assert (tmp_path / LOCK_NAME).exists()
    with DirectoryLock(tmp_path):
        assert (tmp_path / LOCK_NAME).read_text().startswith(f"pid {os.getpid()}\n")
    assert not (tmp_path / LOCK_NAME).exists()


def test_directory_lock_reentrant_in_its_thread_refused_to_others(tmp_path: Path) -> None:
    lock = study_lock(tmp_path)
    errors: list[BaseException] = []
    with lock, study_lock(tmp_path):  # nested in one thread: fine

        def other() -> None:
            try:
                study_lock(tmp_path).acquire()
            except DirectoryLockedError as exc:
                errors.append(exc)

        t = threading.Thread(target=other)
        t.start()
        t.join()
        assert (tmp_path / LOCK_NAME).exists()
    assert len(errors) == 1 and "another thread of this process" in str(errors[0])
    assert not (tmp_path / LOCK_NAME).exists()


def test_manifest_is_created_exclusively(tmp_path: Path) -> None:
    atomic_create(tmp_path / MANIFEST, b"{}")
    with pytest.raises(FileExistsError):
        atomic_create(tmp_path / MANIFEST, b'{"other": 1}')
    assert (tmp_path / MANIFEST).read_bytes() == b"{}"
    assert [p.name for p in tmp_path.iterdir()] == [MANIFEST]  # no temporary file left


# -- 3. a failed start, then the fixed rerun ---------------------------------------------------


def test_failed_start_writes_nothing_and_the_fixed_rerun_runs(
    tmp_path: Path, tiny_models: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "new" / "study"
    cfg = tmp_path / "cfg.json"
    base = ["study", "--runs", "1", "--cycles", "4", "--segment", "2", "--workers", "1",
            "--no-progress", "--bootstrap", "50", "--out", str(out)]

    cfg.write_text(json.dumps({"oracle": {"weight_u": "heavy"}}))  # a bad option
    assert main([*base, "--controllers", "oracle", "--controller-config", str(cfg)]) == 2
    assert "weight_u" in capsys.readouterr().err
    assert not out.exists() and not out.parent.exists()

    broken = tmp_path / "broken_models"
    shutil.copytree(tiny_models, broken)
    (broken / "weights.npz").write_bytes(b"not a zip file")
    assert main([*base, "--controllers", "oracle,nmpc", "--models", str(broken)]) == 2
    assert "weights.npz" in capsys.readouterr().err
    assert not out.exists()

    cfg.write_text(json.dumps({"nmpc": {"horizon": 0}}))  # a bad ControllerConfig value
    rc = main([*base, "--controllers", "oracle,nmpc", "--models", str(tiny_models),
               "--controller-config", str(cfg)])
    assert rc == 2 and "horizon" in capsys.readouterr().err
    assert not out.exists()

    # an existing empty folder stays as it was
    out.mkdir(parents=True)
    assert main([*base, "--controllers", "oracle", "--controller-config", str(cfg)]) == 2
    capsys.readouterr()
    assert list(out.iterdir()) == []

    cfg.write_text(json.dumps({"oracle": {"weight_u": 0.05}, "nmpc": {"horizon": 3}}))
    rc = main([*base, "--controllers", "oracle,nmpc", "--models", str(tiny_models),
               "--controller-config", str(cfg)])
    assert rc == 0, capsys.readouterr().err
    assert "2 runs computed" in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "runs", "summary.json"]


def test_scheduler_without_dask_is_refused_before_writing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import builtins

    real_import = builtins.__import__

    def no_dask(name, *args, **kwargs):  # type: ignore[no-untyped-def]
        if name.split(".")[0] in ("distributed", "dask"):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_dask)
    with pytest.raises(ValueError, match=r"pip install 'gemsmpc\[dask\]'.*'\.\[dask\]'"):
        run_study(_oracle(), tmp_path / "s", scheduler="tcp://127.0.0.1:1", progress=False)
    assert not (tmp_path / "s").exists()


# -- 4. jobs too big for memory ------------------------------------------------------------------


def test_memory_limits_are_one_line_errors_with_exit_code_1(tmp_path: Path) -> None:
    r = _cli("data", "--cycles", "999999999999999", "--out", str(tmp_path / "d"))
    assert r.returncode == 1
    assert r.stderr.startswith("gemsmpc data: error: a campaign of 999999999999999 cycles")
    assert "PiB of memory" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "d").exists()

    r = _cli("study", "--controllers", "oracle", "--runs", "1000000000000", "--out",
             str(tmp_path / "s"))
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert r.stderr.startswith("gemsmpc study: error: a study of 1 controller(s) × 1000000000000")
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["study", "--controllers", "oracle", "--runs", "2", "--cycles", "4",
          "--bootstrap", "100000000000"], "with 100000000000 bootstrap resamples"),
        (["study", "--controllers", "oracle", "--cycles", "1000000000000000"],
         "× 1000000000000000 cycles"),
        (["train", "--data", "nowhere", "--eval-samples", "100000000000"],
         "--eval-samples"),
    ],
)
def test_more_memory_limits(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([*argv, "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert message in err and "would need about" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_memory_limit_from_the_environment(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from gemsmpc.plant.campaign import run_campaign

    monkeypatch.setenv("GEMSMPC_MEMORY_LIMIT", "1M")
    with pytest.raises(ResourceLimitError, match=r"the limit GEMSMPC_MEMORY_LIMIT \(1 MiB\)"):
        run_campaign(5000, progress=False)
    with pytest.raises(MemoryError):  # a ResourceLimitError is a MemoryError
        run_campaign(5000, progress=False)
    monkeypatch.setenv("GEMSMPC_MEMORY_LIMIT", "lots")
    with pytest.raises(ValueError, match="GEMSMPC_MEMORY_LIMIT"):
        run_campaign(5000, progress=False)


def test_unexpected_errors_are_one_line_exit_1_traceback_on_request(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import gemsmpc.commands.data as data_cmd

    def boom(args):  # type: ignore[no-untyped-def]
        raise RuntimeError("solver exploded\nwith a second line")

    monkeypatch.setattr(data_cmd, "run", boom)
    monkeypatch.delenv("GEMSMPC_DEBUG", raising=False)
    assert main(["data", "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("gemsmpc data: error: RuntimeError: solver exploded with a second line")
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    for argv in (["--debug", "data", "--out", str(tmp_path)],
                 ["data", "--debug", "--out", str(tmp_path)]):
        assert main(argv) == 1
        assert "Traceback" in capsys.readouterr().err
    monkeypatch.setenv("GEMSMPC_DEBUG", "1")
    assert main(["data", "--out", str(tmp_path)]) == 1
    assert "Traceback" in capsys.readouterr().err

    def oom(args):  # type: ignore[no-untyped-def]
        raise MemoryError  # a bare MemoryError, as numpy or torch raise it

    monkeypatch.delenv("GEMSMPC_DEBUG")
    monkeypatch.setattr(data_cmd, "run", oom)
    assert main(["data", "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("gemsmpc data: error: out of memory (MemoryError)")
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    # argparse errors keep exit code 2
    with pytest.raises(SystemExit) as exc:
        main(["data", "--cycles", "x"])
    assert exc.value.code == 2


# -- 5. crafted model files ------------------------------------------------------------------------


def _rewrite_weights(models: Path, member: str, header: dict, payload: bytes) -> None:
    """Replace one .npy member of weights.npz and re-sign models.json (a crafted file that
    passes the SHA-256 check)."""
    wpath = models / "weights.npz"
    src = zipfile.ZipFile(io.BytesIO(wpath.read_bytes()))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as dst:
        for info in src.infolist():
            data = src.read(info)
            if info.filename == member:
                h = io.BytesIO()
                np.lib.format.write_array_header_1_0(h, header)
                data = h.getvalue() + payload
            dst.writestr(info.filename, data)
    wpath.write_bytes(buf.getvalue())
    doc = json.loads((models / "models.json").read_text())
    doc["weights"]["sha256"] = hashlib.sha256(buf.getvalue()).hexdigest()
    (models / "models.json").write_text(json.dumps(doc))


def test_crafted_npz_header_is_refused_before_allocating(tmp_path: Path, tiny_models: Path) -> None:
    from gemsmpc.models import load_models
    from gemsmpc.models.io import ModelFileError

    bad = tmp_path / "m"
    shutil.copytree(tiny_models, bad)
    header = {"descr": "<f8", "fortran_order": False, "shape": (100_000_000_000,)}
    _rewrite_weights(bad, "prediction.0.weight.npy", header, b"\0" * 64)
    with pytest.raises(ModelFileError, match=r"prediction.0.weight has shape \(100000000000,\)"):
        load_models(bad)

    # models.json and the header agree on a huge layer: the file does not hold the data
    doc = json.loads((bad / "models.json").read_text())
    sizes = doc["networks"]["prediction"]["sizes"]
    doc["networks"]["prediction"]["sizes"] = [sizes[0], 10**10, *sizes[2:]]
    (bad / "models.json").write_text(json.dumps(doc))
    header["shape"] = (10**10, sizes[0])
    _rewrite_weights(bad, "prediction.0.weight.npy", header, b"\0" * 64)
    with pytest.raises(ModelFileError, match="truncated or corrupt|has shape"):
        load_models(bad)

    # a pickle (object array) is refused by its header
    shutil.rmtree(bad)
    shutil.copytree(tiny_models, bad)
    _rewrite_weights(
        bad, "gaussian.a.npy", {"descr": "|O", "fortran_order": False, "shape": (2,)}, b"\x80"
    )
    with pytest.raises(ModelFileError, match="gaussian.a has dtype object"):
        load_models(bad)
    # and the command line says so in one line
    r = _cli("study", "--controllers", "nmpc", "--models", str(bad), "--out", str(tmp_path / "s"))
    assert r.returncode == 2 and "gaussian.a has dtype object" in r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "s").exists()


# -- 6. version fields that are not integers -------------------------------------------------------


@pytest.mark.parametrize("bad", [True, 1.0])
def test_format_version_must_be_an_int(bad: object, tmp_path: Path, tiny_models: Path) -> None:
    from gemsmpc.models import load_models
    from gemsmpc.models.io import ModelFileError
    from gemsmpc.plant.dataset import DatasetError, load_dataset
    from gemsmpc.report.document import _load_or_summarize

    # model files
    m = tmp_path / "models"
    shutil.copytree(tiny_models, m)
    doc = json.loads((m / "models.json").read_text())
    (m / "models.json").write_text(json.dumps({**doc, "format_version": bad}))
    with pytest.raises(ModelFileError, match=f"format_version {bad!r}"):
        load_models(m)

    # dataset metadata
    d = tmp_path / "data"
    shutil.copytree(tiny_models.parent / "data", d)
    meta = json.loads((d / "metadata.json").read_text())
    (d / "metadata.json").write_text(json.dumps({**meta, "schema_version": bad}))
    with pytest.raises(DatasetError, match=f"schema_version is {bad!r}"):
        load_dataset(d)

    # study manifest: neither resumed nor read
    s = tmp_path / "study"
    run_study(_oracle(), s, progress=False)
    summary = summarize(s, n_boot=50)
    man = json.loads((s / MANIFEST).read_text())
    (s / MANIFEST).write_text(json.dumps({**man, "format_version": bad}))
    with pytest.raises(StudyMismatchError, match=f"format_version {bad!r}"):
        run_study(_oracle(), s, progress=False)
    with pytest.raises(StudyMismatchError, match="format_version"):
        load_runs(s)
    (s / MANIFEST).write_text(json.dumps(man))

    # summary: a summary_version that is not the integer is recomputed, not trusted
    summary["study"]["summary_version"] = float(SUMMARY_VERSION) if bad == 1.0 else True
    summary["controllers"]["oracle"]["ca50_variance"] = -1.0  # a marker
    (s / "summary.json").write_text(json.dumps(summary))
    fresh = _load_or_summarize(s, 50)
    assert fresh["controllers"]["oracle"]["ca50_variance"] > 0
    stored = json.loads((s / "summary.json").read_text())
    assert stored["study"]["summary_version"] == SUMMARY_VERSION


# -- 7. controller options -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("config", "message"),
    [
        ({"gme": {"horizon": 3}}, "key 'gme' names no controller"),
        ({"nmpc": {"horizon": 3}}, "key 'nmpc' names no controller of this study"),
        ({"*": {"horizon": 3}}, 'key "*" applies to the model controllers'),
        ({"oracle": {"weigth_u": 1.0}}, "unknown option(s) weigth_u"),
        ({"openloop": {"x": 1}}, "takes no options"),
    ],
)
def test_controller_config_keys_and_options_are_checked(
    config: dict, message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")
                       .replace("*", r"\*")):
        StudySettings(controllers=("oracle", "openloop"), controller_config=config)
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps(config))
    rc = main(["study", "--controllers", "oracle,openloop", "--controller-config", str(cfg),
               "--out", str(tmp_path / "s")])
    assert rc == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


def test_controller_config_of_a_model_controller_checked_without_models() -> None:
    with pytest.raises(ValueError, match="unknown configuration field.*ipopt.max_itr"):
        StudySettings(controllers=("gem",), controller_config={"*": {"ipopt": {"max_itr": 5}}})
    st = StudySettings(controllers=("gem", "oracle"),
                       controller_config={"*": {"ipopt": {"max_iter": 5}}, "oracle": {}})
    assert st.controller_config["*"] == {"ipopt": {"max_iter": 5}}


# -- 8. bench --out is a directory -----------------------------------------------------------------


def test_bench_out_directory_fails_before_the_benchmark(
    tmp_path: Path, tiny_models: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    import gemsmpc.experiments.benchmark as bench

    def never(*a, **k):  # type: ignore[no-untyped-def]
        raise AssertionError("the benchmark ran before --out was checked")

    monkeypatch.setattr(bench, "run_benchmark", never)
    assert main(["bench", "--models", str(tiny_models), "--out", str(tmp_path)]) == 2
    assert "is a directory" in capsys.readouterr().err
    (tmp_path / "file").write_text("x")
    assert main(["bench", "--models", str(tiny_models), "--out",
                 str(tmp_path / "file" / "b.json")]) == 2
    assert "is not a directory" in capsys.readouterr().err


# -- 9. stray run files ----------------------------------------------------------------------------


def test_stray_run_files_are_ignored_with_a_warning(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    st = _oracle(runs=2, cycles=6, controllers=("oracle", "openloop"))
    study = tmp_path / "s"
    run_study(st, study, progress=False)
    before = summarize(study, n_boot=100, write=False)
    other = tmp_path / "other"
    run_study(_oracle(runs=8, cycles=12), other, progress=False)
    shutil.copy(run_path(other, "oracle", 7), run_path(study, "oracle", 7))  # index >= runs
    (study / "runs" / "nmpc").mkdir()  # a controller not in the study
    shutil.copy(run_path(other, "oracle", 1), study / "runs" / "nmpc" / "run_0001.parquet")

    with pytest.warns(StrayFileWarning, match=r"runs/nmpc, runs/oracle/run_0007.parquet"):
        after = summarize(study, n_boot=100, write=False)
    assert after["controllers"] == before["controllers"]

    args = ["study", "--controllers", "oracle,openloop", "--runs", "2", "--cycles", "6",
            "--segment", "3", "--seed", "5", "--workers", "1", "--no-progress",
            "--bootstrap", "100", "--out", str(study)]
    assert main(args) == 0
    captured = capsys.readouterr()
    assert "study resumed" in captured.out and "0 runs computed" in captured.out
    assert "gemsmpc study: warning: " in captured.err and "run_0007.parquet" in captured.err

    # a file at a run's own path that belongs to another study: an error naming it
    shutil.copy(run_path(other, "oracle", 1), run_path(study, "oracle", 1))
    with pytest.raises(ValueError, match="run_0001.parquet belongs to another study"):
        summarize(study, n_boot=100, write=False)


# -- 10. --version, 11. progress bars in logs ------------------------------------------------------


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    import gemsmpc

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"gemsmpc {gemsmpc.__version__}"


def test_progress_output_when_stderr_is_not_a_terminal(tmp_path: Path) -> None:
    r = _cli("data", "--cycles", "3000", "--no-plots", "--out", str(tmp_path / "d"))
    assert r.returncode == 0, r.stderr
    assert "\r" not in r.stderr and "\x1b[" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if "campaign" in ln]
    assert 1 <= len(lines) <= 3, r.stderr  # 30 s between lines: the first and the last
    assert "3000/3000" in lines[-1]


def test_progress_bar_helper(monkeypatch: pytest.MonkeyPatch) -> None:
    from gemsmpc.progress import progress_bar

    buf = io.StringIO()  # not a terminal
    with progress_bar(total=3, desc="x", file=buf) as bar:
        for _ in range(3):
            bar.update(1)
    text = buf.getvalue()
    assert "\r" not in text and text.strip().splitlines()[-1].startswith("x: 100%")
    assert bar.mininterval >= 30
    # GEMSMPC_PROGRESS_INTERVAL=0: every update is a plain line of its own
    monkeypatch.setenv("GEMSMPC_PROGRESS_INTERVAL", "0")
    buf = io.StringIO()
    with progress_bar(total=5, desc="y", file=buf, mininterval=0, miniters=1) as bar:
        for _ in range(5):
            bar.update(1)
    lines = buf.getvalue().splitlines()
    assert len(lines) >= 6 and all(ln.startswith("y: ") for ln in lines)
    assert "\r" not in buf.getvalue()
    # postfix and description updates (a training loop's loss per epoch) wait for the
    # interval too: tqdm would refresh at once on each
    monkeypatch.delenv("GEMSMPC_PROGRESS_INTERVAL")
    buf = io.StringIO()
    with progress_bar(range(200), desc="z", file=buf) as bar:
        for i in bar:
            bar.set_postfix(mse=f"{1 / (i + 1):.4g}")
            bar.set_postfix_str(f"step {i}")
            bar.set_description(f"z{i % 2}")
    lines = buf.getvalue().splitlines()
    assert 1 <= len(lines) <= 3, lines
    assert "200/200" in lines[-1]
    silent = io.StringIO()
    with progress_bar(total=3, file=silent, enabled=False) as bar:
        bar.update(3)
    assert silent.getvalue() == ""
