"""WAE variant study: conditional fidelity per variant and seed, and decoder Hessian cost.

    python benches/models_wae_study.py --data /tmp/gem_data --seeds 0 1 2
    python benches/models_wae_study.py --data /tmp/gem_data --hessian-only

Trains f̂ once (default config), then the WAE per (variant, seed) on the same residuals,
and reports at the paper's two states and a few grid states the generated CA50 / IMEP std,
CA50 skewness and corr(CA50, IMEP) against 10,000 draws of the engine's true residual.
With ``gemsmpc._core.Mlp`` available it also times ``hessian_contracted`` of a 4-30-30-30-2
decoder per activation (45 samples, the OCP's batch per step).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
from gemsmpc.models import TrainConfig, WaeConfig, WaeModel, train_models, usable_mask
from gemsmpc.models.evaluation import moments
from gemsmpc.models.networks import MlpSpec, build_mlp, deterministic_torch
from gemsmpc.models.training import residuals
from gemsmpc.models.wae import train_wae
from gemsmpc.plant.dataset import load_dataset
from gemsmpc.plant.engine import VirtualEngine

POINTS = ((7.0, 3.0), (2.0, 2.2), (4.0, 2.6), (10.0, 3.4), (12.0, 3.9), (4.0, 3.4))
PAPER = dict(latent_mmd="marginal", encoder_conditioning=False)  # the paper, literally
JOINT = dict(latent_mmd="joint", encoder_conditioning=True)  # the `joint` option
# Explicit settings, independent of WaeConfig's defaults.
VARIANTS = {
    "paper (marginal MMD, Q(W|Y)), tanh": dict(PAPER, decoder_activation="tanh"),
    "paper, softplus": dict(PAPER, decoder_activation="softplus"),
    "paper, silu": dict(PAPER, decoder_activation="silu"),
    "paper, relu": dict(PAPER, decoder_activation="relu"),
    "marginal MMD, Q(W|Y,X), silu": dict(
        latent_mmd="marginal", encoder_conditioning=True, decoder_activation="silu"
    ),
    "joint MMD, Q(W|Y,X), tanh": dict(JOINT, decoder_activation="tanh"),
    "joint, softplus": dict(JOINT, decoder_activation="softplus"),
    "joint, silu": dict(JOINT, decoder_activation="silu"),
}


def hessian_cost(repeats: int = 2000) -> None:
    from gemsmpc import _core

    if not hasattr(_core, "Mlp"):
        print("gemsmpc._core.Mlp not available: skipping the Hessian timing")
        return
    rng = np.random.default_rng(0)
    x = rng.standard_normal((45, 4))
    lam = rng.standard_normal((45, 2))
    print(f"decoder 4-30-30-30-2, 45 samples, mean of {repeats} calls:")
    for act in ("tanh", "softplus", "silu", "relu"):
        with deterministic_torch(0):
            spec = MlpSpec.from_torch(build_mlp([4, 30, 30, 30, 2], act))
        net = spec.to_core()
        for name, fn in (("forward", lambda n=net: n.forward(x)),
                         ("jacobian", lambda n=net: n.jacobian(x)),
                         ("hessian_contracted", lambda n=net: n.hessian_contracted(x, lam))):
            fn()
            t = time.perf_counter()
            for _ in range(repeats):
                fn()
            print(f"  {act:9s} {name:19s} {1e6 * (time.perf_counter() - t) / repeats:8.2f} µs")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--hessian-only", action="store_true")
    ap.add_argument("--variants", nargs="+", default=None, metavar="PREFIX",
                    help="only the variants whose label starts with one of these")
    args = ap.parse_args()
    hessian_cost()
    if args.hessian_only:
        return
    eng = VirtualEngine()
    ds = load_dataset(args.data)
    base = train_models(ds, TrainConfig(wae=WaeConfig(epochs=1), uncertainty="wae-paper"))
    norm = base.normalisation
    tr = usable_mask(ds) & ds.is_train
    y = residuals(base.prediction, ds.x[tr], ds.u[tr], ds.x_next[tr])
    rng = np.random.default_rng(123)
    truth = {p: moments(eng.residual(np.broadcast_to(p, (10_000, 2)),
                                     rng.standard_normal((10_000, 2)))) for p in POINTS}
    print("state: truth std CA50 / IMEP, skew CA50, corr")
    for p, t in truth.items():
        print(f"  {p}: {t['std'][0]:.3f} / {t['std'][1]:.4f}, {t['skewness'][0]:+.2f}, "
              f"{t['corr']:+.2f}")
    for label, kw in VARIANTS.items():
        if args.variants and not any(label.startswith(v) for v in args.variants):
            continue
        for seed in args.seeds:
            cfg = replace(WaeConfig(), **kw)
            t0 = time.perf_counter()
            enc, dec, rm, rs, _ = train_wae(norm.residual_to_n(y), norm.x_to_n(ds.x[tr, :2]),
                                            cfg, seed)
            wae = WaeModel(enc, dec, rm, rs, norm, cfg)
            dt = time.perf_counter() - t0
            cells = []
            for p in POINTS:
                m = moments(wae.sample(np.array(p), 10_000, seed=1))
                rel = 100 * (m["std"][0] / truth[p]["std"][0] - 1)
                cells.append(f"{p}: {rel:+4.0f}% {m['std'][1]:.3f} {m['skewness'][0]:+.2f} "
                             f"{m['corr']:+.2f}")
            print(f"{label} seed {seed} ({dt:.0f} s)\n    " + "\n    ".join(cells), flush=True)


if __name__ == "__main__":
    main()
