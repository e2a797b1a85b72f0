"""Does the `dompc-ms-ode` row reproduce do-mpc's own CSTR example? (issue 22, item 3)

Runs do-mpc's example as its main.py does (template_model, template_mpc, template_simulator
of a do-mpc checkout's examples/CSTR: x0 = (0.8, 0.5, 134.14, 130), the simulator at
α = β = 1, CVODES), and the row (and the nominal row) on the same start with the package's
plant step at α = β = 1 and no noise (`gemsmpc.plant.cstr.integrate`), and prints the
inputs of the first steps of both and their largest differences.

    PYTHONPATH=python .venv/bin/python benches/dompc_cstr_example.py \
        --example-dir /path/to/do-mpc/examples/CSTR --steps 10

The example's files are do-mpc's (LGPL-3) and are imported from the checkout, not copied.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
import warnings
from pathlib import Path

import numpy as np

X0 = np.array([0.8, 0.5, 134.14, 130.0])


def example_loop(example_dir: Path, steps: int) -> np.ndarray:
    sys.path.insert(0, str(example_dir))
    import do_mpc
    from template_model import template_model
    from template_mpc import template_mpc
    from template_simulator import template_simulator

    model = template_model()
    with contextlib.redirect_stdout(io.StringIO()):
        mpc = template_mpc(model, silence_solver=True)
    sim = template_simulator(model)
    est = do_mpc.estimator.StateFeedback(model)
    x0 = X0.reshape(-1, 1)
    mpc.x0 = x0
    sim.x0 = x0
    mpc.set_initial_guess()
    sim.set_initial_guess()
    us = []
    for _ in range(steps):
        u0 = mpc.make_step(x0)
        us.append(np.asarray(u0).ravel())
        x0 = est.make_step(sim.make_step(u0))
    return np.array(us)


def row_loop(name: str, steps: int) -> np.ndarray:
    from gemsmpc.controllers.dompc_ode import DompcOdeController
    from gemsmpc.plant import cstr, cstr_mpc
    from gemsmpc.system import load_system

    class Quiet:  # the plant at α = β = 1 without noise
        def step(self, x, u, w):
            return cstr.integrate(x, u)

        def ode(self):
            return cstr_mpc.ode_model()

    here = Path(__file__).resolve().parent.parent
    system = load_system(here / "tests" / "plants" / "reactor.toml")
    ctrl = DompcOdeController(system, Quiet(), robust=name == "dompc-ms-ode")
    x = X0.copy()
    us = []
    for _ in range(steps):
        u = ctrl.solve(x, [0.6]).u0
        us.append(u)
        x = cstr.integrate(x, u)
    return np.array(us)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--example-dir", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=10)
    a = ap.parse_args()
    warnings.filterwarnings("ignore")
    ref = example_loop(a.example_dir, a.steps)
    ms = row_loop("dompc-ms-ode", a.steps)
    nom = row_loop("dompc-nominal-ode", a.steps)
    np.set_printoptions(precision=6, suppress=True, linewidth=120)
    print("step  example F, Q_dot            dompc-ms-ode F, Q_dot       dompc-nominal-ode")
    for k in range(a.steps):
        print(k, ref[k], ms[k], nom[k])
    d = np.abs(ms - ref)
    rel = (d / np.maximum(np.abs(ref), 1e-12)).max()
    print(f"largest |row - example|: F {d[:, 0].max():.3e} 1/h, Q_dot {d[:, 1].max():.3e} kW; "
          f"relative {rel:.3e}")
    d = np.abs(nom - ref)
    print(f"nominal vs example (should differ): F {d[:, 0].max():.3e}, "
          f"Q_dot {d[:, 1].max():.3e}")


if __name__ == "__main__":
    main()
