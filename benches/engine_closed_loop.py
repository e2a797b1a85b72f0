"""Closed-loop sanity figure of the virtual engine (spec: var(CA50) ≈ 4.6–5.0 °CA²,
IMEP RMSE ≈ 0.13 bar).

A one-step controller that knows f exactly: every cycle it picks the input in the box that
brings f(x_k, u) to (7 °CA, IMEP reference) in least squares (IMEP weighted by 10, a tiny
pull towards the safe input to fix the one spare degree of freedom). 500 cycles per IMEP
step 2.8, 2.2, 3.2, 3.9 bar from the steady state at the safe input. About 15 s.

    .venv/bin/python benches/engine_closed_loop.py [seed ...]
"""

from __future__ import annotations

import sys
import time

import numpy as np
from gemsmpc.plant.engine import F64, VirtualEngine
from scipy.optimize import least_squares

ENG = VirtualEngine()
LO, SPAN = ENG.INPUT_LOW, ENG.INPUT_HIGH - ENG.INPUT_LOW
Z_SAFE = (ENG.SAFE_INPUT - LO) / SPAN


def one_step_input(x: F64, imep_ref: float, z0: F64, reg: float = 1e-3) -> F64:
    """Scaled input z in [0, 1]³ minimising the one-step tracking error of f."""

    def res(z: F64) -> F64:
        y = ENG.f(x, LO + z * SPAN)
        return np.r_[y[0] - ENG.CA50_SET_POINT, 10.0 * (y[1] - imep_ref), reg * (z - Z_SAFE)]

    return least_squares(res, z0, bounds=(0.0, 1.0), xtol=1e-10).x


def run(seed: int, cycles: int = 500) -> tuple[float, float, int]:
    """(var CA50 [°CA²], IMEP RMSE [bar], misfires) of one closed-loop run."""
    rng = np.random.default_rng(seed)
    x = ENG.steady_state(ENG.SAFE_INPUT)
    z = Z_SAFE.copy()
    xs, refs, misfires = [], [], 0
    for imep_ref in ENG.IMEP_REFERENCES:
        for _ in range(cycles):
            z = one_step_input(x, imep_ref, z)
            x, mf = ENG.step(x, LO + z * SPAN, rng.standard_normal(2))
            misfires += int(mf)
            xs.append(x)
            refs.append(imep_ref)
    xa, ra = np.array(xs), np.array(refs)
    return float(xa[:, 0].var()), float(np.sqrt(np.mean((xa[:, 1] - ra) ** 2))), misfires


def main() -> None:
    seeds = [int(s) for s in sys.argv[1:]] or [0, 1]
    for seed in seeds:
        t = time.perf_counter()
        var, rmse, mis = run(seed)
        dt = time.perf_counter() - t
        print(
            f"seed {seed}: var(CA50) {var:.2f} °CA², IMEP RMSE {rmse:.3f} bar, "
            f"misfires {mis}, {dt:.1f} s"
        )


if __name__ == "__main__":
    main()
