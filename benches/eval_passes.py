"""Cost of the Rust NLP's evaluation passes, as IPOPT's callbacks ask for them.

At points near a controller's optimum (the last iterate of a short closed loop, perturbed by
1e-3 in normalised units, 8 points in turn so that no call hits the per-point cache), times
in a loop:

- `fg`: `eval_f_g` alone (a trial point IPOPT rejects);
- `gj`: `eval_grad_jac` alone (from nothing);
- `seq`: `eval_f_g`, `eval_grad_jac`, `eval_hess` at one point (an accepted iterate);
- `seq-ahead`: the same with f and g from the native crossing's CasADi function, as IPOPT
  gets them (`Nlp::eval_f_g_ahead`: the values pass computes the model Jacobians along; a
  build without the native crossing skips it).

    .venv/bin/python benches/eval_passes.py --models results/models --controller gem

Prints µs per loop (median of `--repeats` loops of `--calls` calls each).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from gemsmpc.controllers import ControllerConfig, make_controller
from gemsmpc.experiments.benchmark import closed_loop, system_of
from gemsmpc.models import load_models


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", required=True)
    ap.add_argument("--controller", default="gem", help="nmpc, gaussian, pc or gem")
    ap.add_argument("--calls", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    models = load_models(a.models)
    c = make_controller(a.controller, models, ControllerConfig.for_system(system_of(models)))
    closed_loop(c, seed=0, cycles=5)
    last = c.last_iterate()
    if last is None:
        raise SystemExit("the short closed loop ended without a successful solve")
    v, lam = last
    nlp = c.rust_nlp()
    rng = np.random.default_rng(0)
    points = [v + 1e-3 * rng.standard_normal(v.size) for _ in range(8)]

    def fg(x):
        nlp.eval_f_g(x)

    def gj(x):
        nlp.eval_grad_jac(x)

    def seq(x):
        nlp.eval_f_g(x)
        nlp.eval_grad_jac(x)
        nlp.eval_hess(x, 1.0, lam)

    passes = [("fg", fg), ("gj", gj), ("seq", seq)]
    if hasattr(nlp, "casadi_begin"):
        import casadi as ca
        from gemsmpc import _core
        from gemsmpc.nlp.ipopt import NATIVE_FUNCTIONS

        handle = float(nlp.casadi_begin())
        try:
            fg_ext = ca.external(NATIVE_FUNCTIONS[0], _core.__file__)
        finally:
            nlp.casadi_end()

        def seq_ahead(x):
            fg_ext(x, handle)
            nlp.eval_grad_jac(x)
            nlp.eval_hess(x, 1.0, lam)

        passes.append(("seq-ahead", seq_ahead))
    for name, f in passes:
        per = []
        for _ in range(a.repeats):
            t = time.perf_counter()
            for k in range(a.calls):
                f(points[k % len(points)])
            per.append((time.perf_counter() - t) / a.calls)
        print(f"{a.controller} {name}: {1e6 * float(np.median(per)):.1f} µs per call "
              f"(median of {a.repeats} × {a.calls})")


if __name__ == "__main__":
    main()
