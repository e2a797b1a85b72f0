"""The sample NLPs' evaluation threads (`gemsmpc.nlp.threads`, `SolverOptions.threads`):
every thread count solves the same bit for bit, "auto" follows the environment of the
study's workers, and bad counts are errors that name the option."""

from __future__ import annotations

import numpy as np
import pytest
from gemsmpc.controllers import ControllerConfig, make_controller
from gemsmpc.experiments import runner
from gemsmpc.nlp import threads as th
from tinymodels import STEPS, tiny_models


@pytest.fixture(scope="module")
def models():
    return tiny_models()


def _bytes(a) -> bytes:
    return np.ascontiguousarray(np.asarray(a, dtype=np.float64)).tobytes()


def _controller(models, name, threads):
    base = make_controller(name, models).config
    return make_controller(name, models, base.with_(threads=threads))


@pytest.mark.parametrize("name", ["pc", "gem"])
def test_every_thread_count_solves_the_same_bit_for_bit(models, name):
    one = _controller(models, name, 1)
    assert one.rust_nlp().threads == 1
    want = [one.solve(x, ref, warm=warm) for x, ref, warm in STEPS]
    for n in (2, 3):
        ctrl = _controller(models, name, n)
        assert ctrl.rust_nlp().threads == n
        got = [ctrl.solve(x, ref, warm=warm) for x, ref, warm in STEPS]
        for a, b in zip(want, got, strict=True):
            assert a.status == b.status and a.iterations == b.iterations
            for field in ("u0", "u_plan", "x_mean", "x_cov", "slacks"):
                assert _bytes(getattr(a, field)) == _bytes(getattr(b, field)), (n, field)
            assert _bytes(a.objective) == _bytes(b.objective)


def test_the_evaluations_are_the_same_bits_on_two_threads(models):
    one, two = _controller(models, "gem", 1), _controller(models, "gem", 2)
    x, ref, _ = STEPS[0]
    one.solve(x, ref, warm=False)
    v, lam = one.last_iterate()
    a, b = one.rust_nlp(), two.rust_nlp()
    b.set_parameters(*a.parameters())
    for w in (v, v + 1e-3):
        ea, eb = a.eval_all(w, 0.9, lam), b.eval_all(w, 0.9, lam)
        assert len(ea) == len(eb)
        for x1, x2 in zip(ea, eb, strict=True):
            assert _bytes(x1) == _bytes(x2)


def test_auto_follows_the_environment(monkeypatch):
    monkeypatch.delenv(th.THREADS_ENV, raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(th, "_cpus", lambda: 8)
    assert th.auto_threads() == th.AUTO_MAX == 2
    assert th.resolve_threads("auto", 4) == 2
    assert th.resolve_threads("auto", 1) == 1  # a lane needs a stage
    monkeypatch.setattr(th, "_cpus", lambda: 1)
    assert th.resolve_threads("auto", 4) == 1
    monkeypatch.setattr(th, "_cpus", lambda: 8)
    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # a Dask worker, the study's pool
    assert th.resolve_threads("auto", 4) == 1
    monkeypatch.setenv(th.THREADS_ENV, "3")  # the explicit variable wins
    assert th.resolve_threads("auto", 4) == 3
    assert th.resolve_threads(2, 4) == 2  # an explicit option wins over everything
    for bad in ("0", "-2", "two", "1.5"):
        monkeypatch.setenv(th.THREADS_ENV, bad)
        with pytest.raises(ValueError, match=th.THREADS_ENV):
            th.auto_threads()


def test_the_study_pool_runs_its_workers_on_one_thread(monkeypatch):
    monkeypatch.delenv(th.THREADS_ENV, raising=False)
    with runner._single_threaded_children():
        assert th.auto_threads() == 1
    assert th.THREADS_ENV not in __import__("os").environ


@pytest.mark.parametrize("bad", [0, -1, True, 1.5, "2", None])
def test_bad_thread_options_name_the_option(bad):
    with pytest.raises(ValueError, match="threads"):
        ControllerConfig(threads=bad)


def test_bad_thread_counts_are_errors_at_every_boundary(models):
    with pytest.raises(ValueError, match="at most the horizon"):
        th.resolve_threads(99, 4)
    nlp = _controller(models, "gem", 1).rust_nlp()
    for bad in (0, -3, nlp.horizon + 1):
        with pytest.raises(ValueError, match="threads"):
            nlp.set_threads(bad)
    assert nlp.threads == 1
    with pytest.raises(ValueError, match="at most the horizon"):
        make_controller("gem", models, make_controller("gem", models).config.with_(threads=99))
