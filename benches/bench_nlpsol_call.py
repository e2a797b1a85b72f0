"""What calling an IPOPT `nlpsol` costs outside IPOPT: the keyword call against CasADi's
FunctionBuffer (`gemsmpc.nlp.ipopt._BufferedNlpsol`), alternated, on a toy NLP whose SX
evaluation is negligible (n variables, n/2 linear constraints, bounds and warm multipliers
given as the controllers give them).

    python benches/bench_nlpsol_call.py [--n 120] [--calls 2000] [--rounds 4]
        [--models DIR [--controllers nmpc,gem]]

Prints the median µs per call of each way, per round and overall, for zero iterations
(`max_iter` 0: IPOPT's fixed cost plus the call) and for a converged solve; the two ways'
results are checked to be equal bit for bit. With `--models`, the same for each
controller's own warm IPOPT instance on trained models: one warm call from a solved plan
(x0, multipliers and bounds of the controller's last solve), repeated.
"""

from __future__ import annotations

import argparse
import time

import casadi as ca
import numpy as np
from gemsmpc.nlp.ipopt import _BufferedNlpsol


def _solver(n: int, max_iter: int) -> ca.Function:
    x = ca.MX.sym("x", n)
    ng = n // 2
    return ca.nlpsol("toy", "ipopt", {"x": x, "f": ca.sumsqr(x - 1) + ca.sumsqr(ca.sin(x)),
                                      "g": x[:ng] + x[ng:2 * ng]},
                     {"ipopt": {"print_level": 0, "sb": "yes", "max_iter": max_iter},
                      "print_time": False, "error_on_fail": False})


def _alternate(ways: dict, calls: int, rounds: int) -> dict[str, np.ndarray]:
    """Median µs per call of each way, per round (the order reversed every other round)."""
    per: dict[str, list[float]] = {k: [] for k in ways}
    items = list(ways.items())
    for r in range(rounds):
        for name, fn in items[:: 1 if r % 2 == 0 else -1]:
            t = time.perf_counter()
            for _ in range(calls):
                fn()
            per[name].append((time.perf_counter() - t) / calls * 1e6)
    return {k: np.array(v) for k, v in per.items()}


def _controllers(a: argparse.Namespace) -> None:
    from gemsmpc.controllers import make_controller
    from gemsmpc.experiments.protocol import StudySettings
    from gemsmpc.experiments.start import start_state
    from gemsmpc.models.io import load_models

    models = load_models(a.models)
    system = models.system
    settings = StudySettings(controllers=("nmpc",), runs=1, cycles=1, system=system)
    ref = settings.reference()[0]
    x0, _ = start_state(system, system.make_plant(), settings.start, ref)
    for name in a.controllers.split(","):
        c = make_controller(name, models)
        c.solve(x0, ref)
        c.solve(x0, ref)  # a warm solve: its plan and multipliers are the call's start
        s, w = c.solver, c._warm
        if w is None:
            raise SystemExit(f"{name}: the warm solve failed; nothing to time")
        lbx, ubx, lbg, ubg = (np.asarray(b, dtype=np.float64).ravel() for b in s._bounds())
        args = dict(x0=w.v, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, lam_g0=w.lam_g,
                    lam_x0=w.lam_x, **s._solver_args())
        buf = s._warm

        def keyword(s=s, f=buf.function, args=args):
            s._begin()
            out = f(**args)
            return [np.asarray(out[k], dtype=np.float64).ravel() for k in ("x", "lam_g")]

        def buffered(s=s, b=buf, args=args):
            s._begin()
            out = b(**args)
            return [out["x"], out["lam_g"]]

        for u, v in zip(keyword(), buffered(), strict=True):
            assert u.tobytes() == v.tobytes(), f"{name}: the two calls differ"
        per = _alternate({"keyword": keyword, "buffer": buffered}, max(a.calls // 10, 20),
                         a.rounds)
        kw, bf = per["keyword"], per["buffer"]
        print(f"{name} warm call ({buf.stats()['iter_count']} iterations): keyword "
              f"{np.median(kw):.0f} µs, buffer {np.median(bf):.0f} µs, difference "
              f"{np.median(kw - bf):.0f} µs, ratio {np.median(bf / kw):.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=120)
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--models", default=None, help="trained models directory")
    ap.add_argument("--controllers", default="nmpc,gem")
    a = ap.parse_args()
    if a.models:
        _controllers(a)
    n, ng = a.n, a.n // 2
    args = dict(x0=np.zeros(n), lbx=-5 * np.ones(n), ubx=5 * np.ones(n), lbg=-np.ones(ng),
                ubg=np.ones(ng), lam_x0=np.zeros(n), lam_g0=np.zeros(ng))
    for max_iter in (0, 100):
        s = _solver(n, max_iter)
        b = _BufferedNlpsol(s)

        def keyword(s=s):
            out = s(**args)
            return [np.asarray(out[k], dtype=np.float64).ravel() for k in ("x", "lam_g", "lam_x")]

        def buffered(b=b):
            out = b(**args)
            return [out[k] for k in ("x", "lam_g", "lam_x")]

        for u, v in zip(keyword(), buffered(), strict=True):
            assert u.tobytes() == v.tobytes(), "the two calls differ"
        per = _alternate({"keyword": keyword, "buffer": buffered}, a.calls, a.rounds)
        iters = s.stats()["iter_count"]
        kw, bf = per["keyword"], per["buffer"]
        print(f"max_iter {max_iter} ({iters} iterations), n = {n}: keyword "
              f"{np.median(kw):.0f} µs, buffer {np.median(bf):.0f} µs per call, ratio "
              f"{np.median(bf / kw):.2f} (rounds: {', '.join(f'{x:.2f}' for x in bf / kw)})")


if __name__ == "__main__":
    main()
