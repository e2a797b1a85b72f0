"""What a larger uncertainty decoder costs in the OCP: one full evaluation of the Rust
GEM-SMPC / PC-SMPC NLP (`eval_all`: f, g, ∇f, Jacobian, Hessian) per decoder size.

    python benches/decoder_ocp_cost.py --models results/models [--sizes 30,30,30 60,60,60]

Solves the NLP of `--models` cold once at the engine's steady state (7 °CA, 2.8 bar
reference) and takes that point (v, λ); the NLP's variables do not depend on the decoder,
so the same point serves every decoder size. For each size a decoder with that hidden
layout (SiLU, the default initialisation: the evaluation cost does not depend on the weight
values) replaces the trained one, and `gemsmpc.experiments.benchmark.ocp_eval_us` times `eval_all`
(median of 200 calls, each at its own point; best of `--repeats` medians, the machine is
shared).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
from gemsmpc.controllers import ControllerConfig, make_controller
from gemsmpc.experiments.benchmark import initial_state, ocp_eval_us
from gemsmpc.models import load_models
from gemsmpc.models.energy import EnergyConfig, EnergyModel
from gemsmpc.models.networks import MlpSpec, build_mlp, deterministic_torch
from gemsmpc.plant.engine import VirtualEngine


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", type=Path, required=True)
    ap.add_argument("--sizes", nargs="+",
                    default=["30,30,30", "20,20,20", "45,45,45", "60,60,60", "30,30,30,30"])
    ap.add_argument("--controllers", default="gem,pc")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    base = load_models(a.models)
    eng = VirtualEngine()
    cfg = ControllerConfig().with_(backend="rust")
    unc = base.uncertainty
    print(f"models {a.models} ({unc.kind}, decoder {unc.ocp_decoder().sizes})")
    for name in a.controllers.split(","):
        ctrl = make_controller(name, base, cfg)
        x0 = initial_state(ctrl, eng, 2.8)
        ctrl.reset()
        sol = ctrl.solve(x0, np.array([7.0, 2.8]), warm=False)
        w = ctrl._last_good
        if not sol.success or w is None:
            print(f"{name}: the cold solve failed ({sol.status}); no point to time at")
            continue
        print(f"{name}: cold solve {sol.iterations} iterations, {1e3 * sol.wall_time:.1f} ms")
        print("| decoder | parameters | eval_all µs |")
        print("|---|---|---|")
        for text in a.sizes:
            hidden = tuple(int(v) for v in text.split(","))
            with deterministic_torch(0):
                spec = MlpSpec.from_torch(build_mlp([4, *hidden, 2], "silu"))
            dec = EnergyModel(spec, np.zeros(2), np.ones(2), base.normalisation,
                              dataclasses.replace(EnergyConfig(), decoder_hidden=hidden))
            models = dataclasses.replace(base, uncertainty=dec)
            c = make_controller(name, models, cfg)
            t = min(ocp_eval_us(c, w.v, w.lam_g) for _ in range(a.repeats))
            print(f"| {'×'.join(map(str, hidden))} | {spec.n_parameters()} | {t:.0f} |",
                  flush=True)


if __name__ == "__main__":
    main()
