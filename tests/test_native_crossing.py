"""The native crossing: IPOPT reaches the Rust NLPs through CasADi external functions of
`gemsmpc._core` (`casadi_begin`), with no Python callback inside a solve.

Against the Python callbacks (the other crossing, the same NLP): the same solves bit for bit
and the same NLP evaluation counts; failures are evaluation errors IPOPT sees, never a crash;
several NLPs of different sizes, and threads, keep their own patterns and handles."""

from __future__ import annotations

import threading

import casadi as ca
import numpy as np
import pytest
from gemsmpc import _core
from gemsmpc.controllers import ControllerConfig, make_controller
from gemsmpc.nlp.ipopt import NATIVE_FUNCTIONS, RustNlpSolver
from tinymodels import STEPS, tiny_models
from toynlp import ToyNlp


@pytest.fixture(scope="module")
def models():
    return tiny_models()


def _controller(models, name, crossing, **changes):
    base = make_controller(name, models).config
    return make_controller(name, models, base.with_(crossing=crossing, **changes))


def _run(ctrl):
    return [ctrl.solve(x, ref, warm=warm) for x, ref, warm in STEPS]


def _bytes(a) -> bytes:
    return np.ascontiguousarray(np.asarray(a, dtype=np.float64)).tobytes()


@pytest.mark.parametrize("name", ["nmpc", "gaussian", "pc", "gem"])
def test_the_crossings_solve_the_same_bit_for_bit(models, name):
    native, python = _controller(models, name, "native"), _controller(models, name, "python")
    assert native.solver.crossing == "native" and python.solver.crossing == "python"
    for a, b in zip(_run(native), _run(python), strict=True):
        assert a.status == b.status and a.iterations == b.iterations and a.warm == b.warm
        for field in ("u0", "u_plan", "x_mean", "x_cov", "slacks"):
            assert _bytes(getattr(a, field)) == _bytes(getattr(b, field)), field
        assert _bytes(a.objective) == _bytes(b.objective)
    # the warm state IPOPT starts from next: primal and dual, the same bits
    la, lb = native.last_iterate(), python.last_iterate()
    assert la is not None and lb is not None
    for x, y in zip(la, lb, strict=True):
        assert _bytes(x) == _bytes(y)


def test_the_crossings_count_the_same_evaluations(models):
    """One eval_f_g per new point, one eval_grad_jac, one eval_hess per Hessian: the native
    side's cache keyed by the exact x does what the Python callbacks' did."""
    x0, ref = STEPS[0][0], STEPS[0][1]
    counts = {}
    for crossing in ("native", "python"):
        c = _controller(models, "gem", crossing)
        c.solve(x0, ref)
        res = c.solver.solve(None, warm=False)  # from zero, the same parameters
        counts[crossing] = (res.calls, res.iterations)
        assert res.calls["eval_hess"] >= 1 and res.callback_time > 0.0
    assert counts["native"] == counts["python"]


def test_a_failed_evaluation_is_an_ipopt_error_not_a_crash(models):
    c = _controller(models, "nmpc", "native")
    c.solve(*STEPS[0][:2])
    n = c.solver.n_vars
    res = c.solver.solve(np.full(n, np.nan), warm=False)
    assert not res.success and res.status != "Solve_Succeeded"
    assert res.error is not None and "NaN or infinity" in res.error  # the core's own words
    # the NLP and the solver are fine afterwards
    assert c.solve(*STEPS[1][:2]).success


def test_functions_loaded_by_hand_only_fail():
    """The exported functions loaded without a pending NLP: every input and output is
    empty (no handle can be passed), and an evaluation is an error, not a crash."""
    for name in NATIVE_FUNCTIONS:
        f = ca.external(name, _core.__file__)
        assert all(f.sparsity_in(i).nnz() == 0 for i in range(f.n_in()))
        with pytest.raises(RuntimeError, match="gemsmpc_nlp"):
            f(*([ca.DM(0, 1)] * f.n_in()))


def _fg_of(nlp):
    """The fg function constructed for `nlp`, as the native crossing does."""
    handle = nlp.casadi_begin()
    try:
        return handle, ca.external(NATIVE_FUNCTIONS[0], _core.__file__)
    finally:
        nlp.casadi_end()


def test_a_wrong_or_dead_handle_is_an_evaluation_error(models):
    c = _controller(models, "nmpc", "native")
    assert c.solve(*STEPS[0][:2]).success
    nlp = c.solver.nlp
    handle, fg = _fg_of(nlp)
    v = c.last_iterate()[0]
    f, g = fg(v, float(handle))
    f_ref, g_ref = nlp.eval_f_g(v)
    assert float(f) == f_ref and np.array_equal(np.asarray(g).ravel(), g_ref)
    for bad in (123456789.0, handle + 0.5, -1.0, np.nan):
        with pytest.raises(RuntimeError):
            fg(v, bad)
    del c, nlp
    import gc

    gc.collect()
    with pytest.raises(RuntimeError):  # the NLP is gone: its handle names nothing
        fg(v, float(handle))


def test_native_needs_a_rust_nlp_and_a_known_crossing():
    with pytest.raises(ValueError, match="native"):
        RustNlpSolver(ToyNlp(), crossing="native")
    with pytest.raises(ValueError, match="crossing"):
        RustNlpSolver(ToyNlp(), crossing="ctypes")
    assert RustNlpSolver(ToyNlp()).crossing == "python"  # any duck-typed NLP: Python
    with pytest.raises(ValueError, match="crossing"):
        ControllerConfig.for_system().with_(crossing="fast")


def test_nlps_of_different_sizes_keep_their_patterns(models):
    """CasADi reads a function's patterns once, at construction: solvers made one after the
    other (different horizons, so different sizes) solve as each does alone."""
    short = _controller(models, "nmpc", "native", horizon=4)
    long = _controller(models, "nmpc", "native", horizon=9)
    assert short.solver.n_vars != long.solver.n_vars
    alone = {h: _run(_controller(models, "nmpc", "native", horizon=h)) for h in (4, 9)}
    for k, (x, ref, warm) in enumerate(STEPS):  # interleaved
        for h, c in ((4, short), (9, long)):
            s = c.solve(x, ref, warm=warm)
            assert _bytes(s.u_plan) == _bytes(alone[h][k].u_plan)


def test_solvers_in_threads_solve_as_alone(models):
    alone = {name: _run(_controller(models, name, "native")) for name in ("nmpc", "pc")}
    out: dict[str, list] = {}
    errors: list[BaseException] = []

    def work(name):
        try:
            out[name] = _run(_controller(models, name, "native"))
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(n,)) for n in alone]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    # To rounding, not to the bit: numpy's OpenBLAS kernels in the controllers' Python steps
    # (the guess repair's products, the trim's SLSQP) split their sums by the BLAS threads
    # free at the moment (gemsmpc/blas.py), which two solving threads change.
    for name, sols in alone.items():
        for a, b in zip(sols, out[name], strict=True):
            assert a.iterations == b.iterations
            np.testing.assert_allclose(b.u_plan, a.u_plan, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("name", ["nmpc", "pc", "gem"])
def test_values_do_not_depend_on_the_derivatives_being_computed_along(models, name):
    """The native crossing's f and g come from `eval_f_g_ahead` (the values pass with the
    model Jacobians, core ocp/eval.rs): they are those of the plain values pass, and ∇f, J
    after it are those of an evaluation from nothing (here to 1e-13 relative; on the
    machines measured they were the same bits)."""
    c = _controller(models, name, "native")
    c.solve(*STEPS[0][:2])
    nlp = c.rust_nlp()
    handle, fg = _fg_of(nlp)
    v0 = c.last_iterate()[0]
    rng = np.random.default_rng(0)
    for _ in range(5):
        v = v0 + 0.01 * rng.standard_normal(v0.size)
        nlp.eval_grad_jac(v + 1.0)  # another point cached
        f1, g1 = nlp.eval_f_g(v)  # the plain values pass
        nlp.eval_grad_jac(v + 1.0)
        f2, g2 = fg(v, float(handle))  # values and model Jacobians
        d1 = nlp.eval_grad_jac(v)  # the first-order pass on them
        nlp.eval_grad_jac(v + 1.0)
        d2 = nlp.eval_grad_jac(v)  # from nothing
        np.testing.assert_allclose(float(f2), f1, rtol=1e-13, atol=0)
        np.testing.assert_allclose(np.asarray(g2).ravel(), g1, rtol=1e-13, atol=1e-15)
        for a, b in zip(d1, d2, strict=True):
            np.testing.assert_array_equal(a, b)  # the same passes in the same order


@pytest.mark.parametrize("name", ["pc", "gem"])
def test_stage_samples_are_those_of_all_stages(models, name):
    """`stage_samples(v, s)` (the guess repair's: one stage's propagation) gives the numbers
    `samples(v)[s]` gives, bit for bit (the same propagation of the same block of v), from a
    cold cache and from a cached other point, and leaves no stale cache behind."""
    c = _controller(models, name, "native")
    c.solve(*STEPS[0][:2])
    nlp = c.rust_nlp()
    v0 = c.last_iterate()[0]
    rng = np.random.default_rng(1)
    for _ in range(3):
        v = v0 + 0.01 * rng.standard_normal(v0.size)
        f_before, _ = nlp.eval_f_g(v0)  # v0 cached
        alone = [nlp.stage_samples(v, s) for s in range(c.horizon)]
        f_after, _ = nlp.eval_f_g(v0)  # recomputed: the stage buffers held v's numbers
        assert f_after == f_before
        every = nlp.samples(v)
        assert len(every) == c.horizon
        for a, b in zip(alone, every, strict=True):
            assert a.shape == b.shape and a.tobytes() == np.ascontiguousarray(b).tobytes()
        assert nlp.stage_samples(v, 1).tobytes() == np.ascontiguousarray(every[1]).tobytes()
    with pytest.raises(ValueError, match="stage"):
        nlp.stage_samples(v0, c.horizon)


def test_solvers_built_in_threads_at_once_read_their_own_patterns(models):
    """CasADi reads a function's patterns while it builds it: threads building solvers for
    NLPs of different sizes at the same moment each get their own NLP's (the pending
    handle is per thread; the solver checks the sizes it was given)."""
    horizons = (4, 5, 6, 7)
    alone = {h: _controller(models, "nmpc", "native", horizon=h).solve(*STEPS[0][:2])
             for h in horizons}
    barrier = threading.Barrier(len(horizons))
    errors: list[BaseException] = []
    plans: dict[int, list] = {h: [] for h in horizons}

    def work(h):
        try:
            for _ in range(4):
                barrier.wait()
                c = _controller(models, "nmpc", "native", horizon=h)
                assert c.solver.n_vars == c.rust_nlp().n_vars()
                plans[h].append(c.solve(*STEPS[0][:2]).u_plan)
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)
            barrier.abort()

    threads = [threading.Thread(target=work, args=(h,)) for h in horizons]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    for h in horizons:  # to rounding: see test_solvers_in_threads_solve_as_alone
        assert len(plans[h]) == 4
        for p in plans[h]:
            np.testing.assert_allclose(p, alone[h].u_plan, rtol=1e-9, atol=1e-12)
