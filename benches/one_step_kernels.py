"""One-step check of the objectives against the room (issue 13, "why the MMD rows do or do
not use the room"): the next state is (CA50 7 °CA, planned IMEP I) plus the virtual engine's
true residual r(x, w), the reference (7 °CA, 2.2 bar); for each I, in the OCP's normalised
units (the models' state std), the pooled CA50 variance, PC-SMPC's expected quadratic cost
(Q = 10 on CA50 and IMEP) and the squared MMD to the Dirac at the reference of every kernel
of `gemsmpc.nlp.ocp.MMD_KERNELS` at the controllers' defaults (bandwidth 2.5, smoothing
0.2·h) and at bandwidth 0.5. Exact V-statistic over `--draws` draws (all pairs).

    python benches/one_step_kernels.py --models results/models [--draws 3000]
"""

from __future__ import annotations

import argparse

import numpy as np
from gemsmpc.controllers.config import ControllerConfig
from gemsmpc.models import load_models
from gemsmpc.nlp.ocp import MMD_KERNELS, mmd_kernel_values
from gemsmpc.plant.engine import VirtualEngine


def mmd2(z: np.ndarray, ref: np.ndarray, kernel: str, h: float, smoothing: float) -> float:
    """V-statistic MMD² of the draws `z (n, 2)` to the Dirac at `ref (2,)`."""
    d2 = ((z[:, None, :] - z[None, :, :]) ** 2).sum(-1)
    kxx = mmd_kernel_values(kernel, d2, h, smoothing).mean()
    kxr = mmd_kernel_values(kernel, ((z - ref) ** 2).sum(-1), h, smoothing).mean()
    k00 = float(mmd_kernel_values(kernel, np.zeros(1), h, smoothing)[0])
    return float(k00 + kxx - 2.0 * kxr)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", required=True)
    ap.add_argument("--draws", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    norm = load_models(args.models).normalisation
    sd = norm.x_std[:2]
    cfg = ControllerConfig()
    h, eps = cfg.mmd_bandwidth, cfg.mmd_smoothing
    eng = VirtualEngine()
    w = np.random.default_rng(args.seed).standard_normal((args.draws, 2))
    ref = np.array([7.0, 2.2])
    cols = [(k, h) for k in MMD_KERNELS] + [(k, 0.5) for k in MMD_KERNELS]
    head = ["I [bar]", "CA50 var", "PC cost"] + [f"{k} h={b:g}" for k, b in cols]
    print(" | ".join(head))
    for imep in (2.2, 2.3, 2.4, 2.5):
        x = np.array([7.0, imep])
        nxt = x + eng.residual(np.broadcast_to(x, (args.draws, 2)), w)
        z, zr = nxt / sd, ref / sd
        cost = float((10.0 * (z - zr) ** 2).sum(-1).mean())
        vals = [mmd2(z, zr, k, b, eps) for k, b in cols]
        print(" | ".join([f"{imep:.1f}", f"{nxt[:, 0].var():.3f}", f"{cost:.3f}"]
                         + [f"{v:.4f}" for v in vals]))


if __name__ == "__main__":
    main()
