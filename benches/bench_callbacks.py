"""CasADi callback glue: plain `eval` (DM in/out) against copy-free `eval_buffer`.

Solves the toy NLP of tests/toynlp.py (pure-Python derivatives, so the glue dominates) with
RustNlpSolver's callbacks, once as shipped (eval_buffer) and once with the callbacks switched
to plain eval, and prints the median wall time per IPOPT iteration outside the NLP's own
evaluations. Run: .venv/bin/python benches/bench_callbacks.py
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import casadi as ca
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import gemsmpc.nlp.ipopt as S  # noqa: E402
from toynlp import ToyNlp  # noqa: E402


def _plain(cls):
    class Plain(cls):
        def has_eval_buffer(self):
            return False

        def eval(self, arg):
            mv = [
                None if a is None else memoryview(np.asarray(a, float).ravel(order="F"))
                for a in arg
            ]
            outs = [np.zeros(sp.nnz()) for sp in self._sp_out]
            if not self._eval(mv, [memoryview(o) for o in outs]):
                raise RuntimeError(self.last_error)
            return [ca.DM(sp, o) for sp, o in zip(self._sp_out, outs, strict=True)]

    return Plain


def measure(horizon: int, reps: int = 40) -> float:
    nlp = ToyNlp(horizon=horizon)
    s = S.RustNlpSolver(nlp)
    per_iter = []
    for k in range(reps):
        r = s.solve(params={"x0": [0.3 + 0.005 * k, 0.0], "x_ref": 1.2})
        per_iter.append((r.wall_time - r.callback_time) / max(r.iterations, 1))
    return float(np.median(per_iter) * 1e6)


def main() -> None:
    orig = (S._FG, S._GradF, S._JacG, S._HessL)
    out = {}
    for horizon in (4, 40):
        out[f"buffer_us_per_iter_N{horizon}"] = measure(horizon)
        S._FG, S._GradF, S._JacG, S._HessL = (_plain(c) for c in orig)
        try:
            out[f"plain_us_per_iter_N{horizon}"] = measure(horizon)
        finally:
            S._FG, S._GradF, S._JacG, S._HessL = orig
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
