"""The CSTR of do-mpc's example as a system (`systems/cstr.toml`, `gemsmpc.plant.cstr`):
its parameters against do-mpc's file, the RK4 step against CVODES, the quadrature mean
against Monte Carlo, the truth law against the step, the per-run-constant variant, and a
short campaign."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import gemsmpc
import numpy as np
import pytest
from gemsmpc.controllers.baselines import BaselineSolution
from gemsmpc.experiments.closed_loop import simulate_run
from gemsmpc.experiments.protocol import StudySettings, run_draw
from gemsmpc.plant import cstr
from gemsmpc.system import load_system, shipped_systems

ROOT = Path(__file__).resolve().parents[1]

# do-mpc examples/CSTR/template_model.py (commit 0d202d9df649a565e812b0fcbf2e86ede0cdb6af),
# its lines quoted:
#   K0_ab = 1.287e12 # K0 [h^-1]          K0_bc = 1.287e12 # K0 [h^-1]
#   K0_ad = 9.043e9 # K0 [l/mol.h]        E_A_ab = 9758.3*1.00   E_A_bc = 9758.3*1.00
#   E_A_ad = 8560.0*1.0                   H_R_ab = 4.2   H_R_bc = -11.0   H_R_ad = -41.85
#   Rou = 0.9342   Cp = 3.01   Cp_k = 2.0   A_R = 0.215   V_R = 10.01   m_k = 5.0
#   T_in = 130.0   K_w = 4032.0           C_A0 = (5.7+4.5)/2.0*1.0
DOMPC = {
    "K0_AB": 1.287e12, "K0_BC": 1.287e12, "K0_AD": 9.043e9, "E_AB": 9758.3 * 1.00,
    "E_BC": 9758.3 * 1.00, "E_AD": 8560.0 * 1.0, "H_AB": 4.2, "H_BC": -11.0, "H_AD": -41.85,
    "RHO": 0.9342, "CP": 3.01, "CP_K": 2.0, "A_R": 0.215, "V_R": 10.01, "M_K": 5.0,
    "T_IN": 130.0, "K_W": 4032.0, "C_A0": (5.7 + 4.5) / 2.0 * 1.0,
}


def test_parameters_are_do_mpcs() -> None:
    for name, value in DOMPC.items():
        assert getattr(cstr, name) == value, name
    assert cstr.C_A0 == 5.1 and cstr.T_STEP == 0.005
    assert (cstr.ALPHA_SD, cstr.BETA_SD) == (0.05, 0.1)  # do-mpc's scenarios are ±1 sd


def _random_steps(n: int, seed: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    x = np.column_stack([rng.uniform(0.1, 2.0, n), rng.uniform(0.1, 2.0, n),
                         rng.uniform(50.0, 145.0, n), rng.uniform(50.0, 140.0, n)])
    u = np.column_stack([rng.uniform(5.0, 100.0, n), rng.uniform(-8500.0, 0.0, n)])
    a, b = cstr.parameters(rng.standard_normal((n, 2)))
    return x, u, a, b


def test_rk4_step_matches_cvodes_to_1e_8_relative() -> None:
    ca = pytest.importorskip("casadi")
    xs, us = ca.SX.sym("x", 4), ca.SX.sym("u", 2)
    a_s, b_s = ca.SX.sym("a"), ca.SX.sym("b")
    ode = cstr.rhs(xs, us, a_s, b_s, xp=ca)  # the same rhs, as CasADi symbols
    integ = ca.integrator("cstr", "cvodes", {"x": xs, "p": ca.vertcat(us, a_s, b_s), "ode": ode},
                          0.0, cstr.T_STEP, {"abstol": 1e-14, "reltol": 1e-13})
    x, u, a, b = _random_steps(1000, 7)
    ref = np.array([np.asarray(integ(x0=x[i], p=np.r_[u[i], a[i], b[i]])["xf"]).ravel()
                    for i in range(len(x))])
    got = cstr.integrate(x, u, a, b)
    assert np.max(np.abs(got - ref) / np.abs(ref)) < 1e-8
    # the scalar (float) path is the same RK4
    one = cstr.integrate(x[3], u[3], float(a[3]), float(b[3]))
    np.testing.assert_allclose(one, got[3], rtol=1e-14, atol=0.0)


def test_mean_by_quadrature_matches_monte_carlo() -> None:
    plant = cstr.CSTRPlant()
    x, u = np.array(cstr.X0_DOMPC), np.array([20.0, -3000.0])
    m = plant.mean(x, u)
    rng = np.random.default_rng(0)
    w = rng.standard_normal((200_000, 2))
    a, b = cstr.parameters(w)
    y = cstr.integrate(np.broadcast_to(x, (len(w), 4)), u, a, b)
    se = y.std(0) / np.sqrt(len(w))
    # 4.5 standard errors per state (4 states: a false alarm about 3e-5)
    assert np.all(np.abs(y.mean(0) - m) < 4.5 * se)
    # the mean is not the nominal step (alpha sits in an exponent): the gap exceeds the MC error
    assert np.abs(plant.nominal(x, u) - m)[0] > 10 * se[0]
    # more nodes change it by little (the module's stated accuracy)
    m15 = cstr.mean_next(x, u, 15)
    assert np.max(np.abs(m - m15) / np.abs(m15)) < 5e-8
    # leading dimensions broadcast
    mm = plant.mean(np.stack([x, x]), u)
    np.testing.assert_allclose(mm, np.stack([m, m]), rtol=1e-13)


def test_residual_law_is_the_step() -> None:
    plant = cstr.CSTRPlant()
    law = plant.residual_law()
    x, u, _, _ = _random_steps(5, 3)
    w = np.random.default_rng(1).standard_normal((5, 2))
    for i in range(5):
        nxt = plant.step(x[i], u[i], w[i])
        r = law.residual(x[i], w[i], u[i])
        np.testing.assert_allclose(law.f(x[i], u[i]) + r, nxt, rtol=1e-12, atol=1e-12)
    # without u: the stated reference input (the safe input of the system file)
    s = load_system("cstr")
    np.testing.assert_array_equal(law.reference_input, s.safe_input)
    np.testing.assert_allclose(law.residual(x[0], w[0]), law.residual(x[0], w[0], s.safe_input))
    assert len(law.TRUTH_STATE_BOX) == s.dims.n_r == 4
    # draws at repeated states (the truth pool's (P, 1, 4) against (P, draws, 2), the data
    # report's 20,000 at one state): the mean once per distinct state, the same residual
    ww = np.random.default_rng(2).standard_normal((3, 4, 2))
    pooled = law.residual(x[:3, None, :], ww)
    assert pooled.shape == (3, 4, 4)
    for i in range(3):
        np.testing.assert_allclose(pooled[i], law.residual(np.tile(x[i], (4, 1)), ww[i]),
                                   rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(pooled[i, 1], law.residual(x[i], ww[i, 1]),
                                   rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(plant.residual(np.tile(x[0], (4, 1)), ww[0]), pooled[0],
                               rtol=1e-12, atol=1e-12)


def test_systems_load_by_name_and_the_safe_input_holds_the_reference() -> None:
    assert {"cstr", "cstr-constant"} <= set(shipped_systems())
    s = load_system("cstr")
    assert s.state_names == ("ca", "cb", "tr", "tk") and s.input_names == ("f", "qdot")
    assert s.dims.n_r == 4 and s.noise_dim == 2 and s.latent_dim == 2 and s.horizon == 8
    assert s.reference.start == cstr.X0_DOMPC
    assert s.states[2].high == 140.0 and s.states[2].chance_eps == 0.1
    plant = s.make_plant()
    xs = plant.steady_state(s.safe_input)
    np.testing.assert_allclose(plant.mean(xs, s.safe_input), xs, atol=1e-8)
    assert abs(xs[1] - 0.6) < 1e-4 and xs[2] < 140.0 - 15.0
    c = load_system("cstr-constant")
    # the variant is the system but for its name, plant and the main job's [paper] table
    # (the job of cstr runs it as a plant variant, on cstr's models: same model key)
    main = {k: v for k, v in s.to_dict().items() if k != "paper"}
    assert c.to_dict() | {"name": "cstr", "plant": s.plant} == main
    assert c.model_key() == s.model_key() and c.paper == type(c.paper)()
    names = [m.name for m in s.metrics]
    assert names == ["share_tr_ge_140", "mean_excess_tr_140", "max_excess_tr_140",
                     "input_effort"]


class _Hold:
    """A controller that applies one input."""

    def __init__(self, u: np.ndarray) -> None:
        self.u = u

    def reset(self) -> None:
        pass

    def solve(self, x, reference):  # type: ignore[no-untyped-def]
        return BaselineSolution(u0=self.u.copy(), status="ok", success=True, iterations=0,
                                wall_time=0.0, slacks=np.zeros(0))


def test_constant_variant_holds_alpha_beta_through_a_run() -> None:
    s = load_system("cstr-constant")
    plant = s.make_plant()
    st = StudySettings(controllers=("oracle",), runs=2, cycles=6, seed=5, system=s)
    x0 = np.array(cstr.X0_DOMPC)
    cols = [simulate_run(_Hold(s.safe_input), plant, st, r, x0, s.safe_input, "hold",
                         system=s) for r in (0, 1)]
    for r, c in enumerate(cols):
        a, b = cstr.parameters(run_draw(5, r, 2))
        x = x0.copy()
        for k in range(6):  # every step with the run's alpha, beta, whatever its w_k
            x = cstr.integrate(x, s.safe_input, float(a), float(b))
            np.testing.assert_allclose([c[n][k] for n in s.state_names], x, rtol=1e-13)
    assert not np.allclose(cols[0]["cb"], cols[1]["cb"])
    # the i.i.d. plant under the same settings draws per step from w_k
    iid = load_system("cstr")
    c0 = simulate_run(_Hold(s.safe_input), iid.make_plant(), st, 0, x0, s.safe_input, "hold",
                      system=iid)
    a0, b0 = cstr.parameters(np.array([c0["w1"][0], c0["w2"][0]]))
    np.testing.assert_allclose(
        [c0[n][0] for n in s.state_names],
        cstr.integrate(x0, s.safe_input, float(a0), float(b0)), rtol=1e-13)


def test_a_short_campaign_runs_and_its_data_load(tmp_path: Path) -> None:
    from gemsmpc.plant.dataset import load_dataset

    out = tmp_path / "data"
    proc = subprocess.run(
        [sys.executable, "-m", "gemsmpc.cli", "data", "--system", "cstr", "--cycles", "500",
         "--out", str(out), "--no-plots", "--no-progress"],
        capture_output=True, text=True, cwd=tmp_path,
        # the gemsmpc this test imports (installed, or a source tree with its compiled core)
        env={"PYTHONPATH": str(Path(gemsmpc.__file__).resolve().parent.parent),
             "PATH": "/usr/bin:/bin"},
    )
    assert proc.returncode == 0, proc.stderr
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["system"]["name"] == "cstr"
    ds = load_dataset(out, system="cstr")
    assert ds.system.name == "cstr" and len(ds) == 500


def test_the_oracles_trim_holds_the_reference() -> None:
    from gemsmpc.controllers.baselines import true_trim_input

    s = load_system("cstr")
    plant = s.make_plant()
    u = true_trim_input(s, plant, (0.6,), "the oracle")
    # the safe input holds C_b = 0.6 (the file's rule), so the weak pull picks it
    np.testing.assert_allclose(u, s.safe_input, rtol=1e-4)
