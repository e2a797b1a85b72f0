"""The README's walkthrough "Your own system", run literally: its files are written into a
fresh folder and its shell commands run there, each through the in-process
`gemsmpc.cli.main` with the command's own argv (shlex), options untouched. Then the outcomes
are checked: the data set loads for the walkthrough's system, the models record it, the
study's summary holds NMPC, Gaussian, PC- and GEM-SMPC with finite metrics named from the
system's states, the report is labelled with the system's names, and the learned policy
(DAgger on the tank) runs in a study paired with exact GEM-SMPC.

On the same trained tank (the end to end of issue 20, item 5): `gemsmpc bench --system` on
both backends, the Rust and CasADi optima of NMPC, PC- and GEM-SMPC at states of the
walkthrough's study, the labelled baselines in a tank study, and the one-line refusals of
another system's models (study, policy)."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import shlex
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from gemsmpc.cli import main
from gemsmpc.models import load_models
from gemsmpc.plant.dataset import load_dataset
from gemsmpc.system import load_system

# an end-to-end job of the command line: run once, not in the test command's second pass
# with other kernel sets (`-m "not pipeline"`: its exact assertions are same-path ones,
# resume and file round trips; the numerics it drives are tested across kernels elsewhere)
pytestmark = pytest.mark.pipeline

README = Path(__file__).resolve().parent.parent / "README.md"
HEADING = "## Your own system"
CONTROLLERS = ("nmpc", "gaussian", "pc", "gem")


def readme_section(text: str | None = None) -> str:
    """The README's section under HEADING, up to the next second-level heading."""
    text = README.read_text() if text is None else text
    start = text.index(HEADING + "\n")
    end = text.find("\n## ", start + len(HEADING))
    return text[start: end if end >= 0 else len(text)]


_FILE = re.compile(r"<!-- file: (\S+) -->\n```[a-z]*\n(.*?)^```", re.S | re.M)
_RUN = re.compile(r"<!-- run -->\n```bash\n(.*?)^```", re.S | re.M)


def section_files(section: str) -> dict[str, str]:
    """{file name: text} of the blocks marked `<!-- file: NAME -->`."""
    return {name: body for name, body in _FILE.findall(section)}


def section_commands(section: str) -> list[list[str]]:
    """The argv of every `gemsmpc` command of the blocks marked `<!-- run -->` (a line
    ending in a backslash continues on the next), without the program name."""
    cmds = []
    for block in _RUN.findall(section):
        for line in block.replace("\\\n", " ").splitlines():
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            argv = shlex.split(line, comments=True)
            assert argv[0] == "gemsmpc", line
            cmds.append(argv[1:])
    return cmds


@contextlib.contextmanager
def _cwd(path: Path) -> Iterator[None]:
    old = os.getcwd()
    os.chdir(path)
    try:
        yield
    finally:
        os.chdir(old)


def run_cli(argv: list[str], cwd: Path) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with _cwd(cwd), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(list(argv))
    return rc, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def walkthrough(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The README walkthrough, run once in an empty folder; {folder, files, commands,
    results: [(argv, rc, stdout, stderr)]}. It stops at the first command that fails."""
    section = readme_section()
    files = section_files(section)
    cmds = section_commands(section)
    root = tmp_path_factory.mktemp("readme")
    for name, body in files.items():
        (root / name).write_text(body)
    results = []
    for argv in cmds:
        rc, out, err = run_cli(argv, root)
        results.append((argv, rc, out, err))
        if rc != 0:
            break
    return {"root": root, "files": files, "commands": cmds, "results": results}


def _opt(argv: list[str], name: str) -> str:
    return argv[argv.index(name) + 1]


def _command(w: dict[str, Any], name: str) -> list[str]:
    (argv,) = [c for c in w["commands"] if c[0] == name]
    return argv


# -- the section itself -------------------------------------------------------------------------


def test_the_section_has_a_plant_a_system_file_and_the_four_stages() -> None:
    section = readme_section()
    files = section_files(section)
    assert set(files) == {"my_tank.py", "my_tank.toml"}
    # the plant needs nothing of gemsmpc
    assert "gemsmpc" not in files["my_tank.py"]
    assert [c[0] for c in section_commands(section)][:4] == ["data", "train", "study",
                                                             "report"]
    for c in section_commands(section):
        if c[0] != "report":  # the report reads the system from the study's manifest
            assert _opt(c, "--system") == "my_tank.toml", c
    study = [c for c in section_commands(section) if c[0] == "study"][0]
    assert _opt(study, "--controllers") == ",".join(CONTROLLERS)
    assert "docs/systems.md" in section


def test_the_extraction_of_marked_blocks() -> None:
    text = ("# x\n## Your own system\n<!-- file: a.py -->\n```python\nprint(1)\n```\n"
            "```bash\ngemsmpc ignored\n```\n<!-- run -->\n```bash\ngemsmpc data --out 'a b' \\\n"
            "  --seed 1  # comment\n\ngemsmpc report --study s\n```\n## Next\n"
            "<!-- file: b.py -->\n```python\n```\n")
    s = readme_section(text)
    assert section_files(s) == {"a.py": "print(1)\n"}
    assert section_commands(s) == [["data", "--out", "a b", "--seed", "1"],
                                   ["report", "--study", "s"]]


# -- the walkthrough, run ---------------------------------------------------------------------


def test_every_command_of_the_walkthrough_exits_0(walkthrough: dict[str, Any]) -> None:
    assert len(walkthrough["results"]) == len(walkthrough["commands"])
    for argv, rc, _out, err in walkthrough["results"]:
        assert rc == 0, (argv, err)
        assert "Traceback" not in err, (argv, err)


def test_the_data_set_loads_for_the_walkthroughs_system(walkthrough: dict[str, Any]) -> None:
    root = walkthrough["root"]
    argv = _command(walkthrough, "data")
    system = load_system(root / "my_tank.toml")
    assert system.name == "my-tank" and system.dims.n_x == 2 and system.dims.n_u == 1
    ds = load_dataset(root / _opt(argv, "--out"), system=system)
    n = int(_opt(argv, "--cycles"))
    assert ds.x.shape == (n, 2) and ds.u.shape == (n, 1) and ds.x_next.shape == (n, 2)
    assert np.all(np.isfinite(ds.x)) and np.all((ds.u >= 0.2) & (ds.u <= 0.8))
    assert ds.metadata["system"]["name"] == "my-tank"
    # the campaign excites the tank: both inputs' extremes and a range of temperatures
    assert np.ptp(ds.u[:, 0]) > 0.4 and np.ptp(ds.x[:, 1]) > 3.0


def test_the_models_record_the_walkthroughs_system(walkthrough: dict[str, Any]) -> None:
    root = walkthrough["root"]
    out = root / _opt(_command(walkthrough, "train"), "--out")
    doc = json.loads((out / "models.json").read_text())
    assert doc["system"]["name"] == "my-tank"
    m = load_models(out, system=root / "my_tank.toml")
    assert m.uncertainty.latent_dim == 1 and m.uncertainty.decoder.sizes == [2, 16, 16, 1]
    with pytest.raises(ValueError, match="my-tank"):
        load_models(out, system="virtual-engine")


def test_the_study_summary_has_the_four_controllers_with_the_systems_metrics(
    walkthrough: dict[str, Any]
) -> None:
    root = walkthrough["root"]
    argv = _command_study(walkthrough)
    summary = json.loads((root / _opt(argv, "--out") / "summary.json").read_text())
    assert summary["study"]["system"]["name"] == "my-tank" and summary["study"]["complete"]
    runs, cycles = int(_opt(argv, "--runs")), int(_opt(argv, "--cycles"))
    assert set(summary["controllers"]) == set(CONTROLLERS)
    for c in CONTROLLERS:
        e = summary["controllers"][c]
        assert (e["runs"], e["cycles"]) == (runs, cycles)
        for key in ("T_variance", "T_variance_across_runs", "rmse_T", "violation_h",
                    "violation_T"):
            assert math.isfinite(e[key]), (c, key, e[key])
        assert e["overflows"] == 0 and e["fallbacks"] == 0, (c, e["overflows"], e["fallbacks"])
        assert "ca50_variance" not in e and "misfires" not in e
        assert [s["ref_T"] for s in e["per_segment"]] == [344.0, 346.0]
        # the controllers track: the run-mean temperature is within 1.5 K of the reference
        # on the tiny models (2 runs, models trained for a few seconds)
        assert e["rmse_T"] < 1.5, (c, e["rmse_T"])
    for c in ("pc", "gem"):
        assert summary["controllers"][c]["plan_check"]["cycles"] == runs * cycles


def test_the_report_is_labelled_with_the_systems_names(walkthrough: dict[str, Any]) -> None:
    root = walkthrough["root"]
    study = _opt(_command_study(walkthrough), "--out")
    (argv,) = [c for c in walkthrough["commands"] if c[0] == "report"
               and _opt(c, "--study") == study]
    rep = root / _opt(argv, "--out")
    md = (rep / "report.md").read_text()
    for text in ("System: `my-tank` (version 1)", "T reference 344, 346 K, each for 15 cycles",
                 "T variance [K²]", "RMSE T [K]", "| overflows |", "NMPC", "Gaussian SMPC",
                 "PC-SMPC", "GEM-SMPC"):
        assert text in md, text
    for engine_word in ("CA50", "IMEP", "misfire", "°CA"):
        assert engine_word not in md, engine_word
    for name in ("T_trajectories.png", "mean_trajectories.png", "solve_times.png",
                 "tradeoff.png", "predicted_distributions.png"):
        assert (rep / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    html = (rep / "report.html").read_text()
    assert "<title>GEM-SMPC study: my-tank" in html


# -- the learned policy, in the walkthrough ------------------------------------------------------


def test_the_policy_learns_on_the_tank_and_runs_in_a_study(walkthrough: dict[str, Any]) -> None:
    root = walkthrough["root"]
    argv = _command(walkthrough, "policy")
    pol = root / _opt(argv, "--out")
    doc = json.loads((pol / "policy.json").read_text())
    assert doc["features"] == ["h [m]", "T [K]", "ref_T [K]"]
    assert doc["outputs"] == ["F [m3/min]"]
    assert doc["network"]["sizes"][0] == 3 and doc["network"]["sizes"][-1] == 1
    rounds, rollouts, cycles = (int(_opt(argv, k)) for k in ("--rounds", "--rollouts",
                                                            "--cycles"))
    training = json.loads((pol / "training.json").read_text())
    assert training["exact_solves"] == rounds * rollouts * cycles
    assert training["exact_solves_failed"] == 0
    assert training["failures_in_rollouts"] == {str(r): 0 for r in range(rounds)}
    from gemsmpc.policy import load_policy

    p = load_policy(pol)
    # the policy's inputs are in the tank's box, also far outside the training region
    u, dist, _ = p.to_core().decide_batch(np.array([[1.2, 344.0, 344.0], [0.1, 300.0, 350.0]]))
    assert np.all((u >= 0.2) & (u <= 0.8)) and dist[1] > dist[0]
    # the study of the policy, paired with exact GEM-SMPC on the same runs
    sargv = [c for c in walkthrough["commands"] if c[0] == "study" and "gem-policy" in
             _opt(c, "--controllers")][0]
    summary = json.loads((root / _opt(sargv, "--out") / "summary.json").read_text())
    runs, cycles = int(_opt(sargv, "--runs")), int(_opt(sargv, "--cycles"))
    assert set(summary["controllers"]) == {"gem", "gem-policy"}
    e = summary["controllers"]["gem-policy"]
    assert e["guard_fallbacks"] + e["solve_time_s_policy"]["decisions"] == runs * cycles
    assert e["solve_time_s_policy"]["decisions"] > 0  # the policy decides, not only the guard
    assert math.isfinite(e["rmse_T"]) and math.isfinite(e["T_variance"])
    assert e["fallbacks"] == 0 and e["overflows"] == 0
    assert "paired_difference_vs_gem" in e
    # the imitation tracks about as well as the exact controller on these runs
    assert abs(e["rmse_T"] - summary["controllers"]["gem"]["rmse_T"]) < 0.5
    # its report: the policy labelled, the predicted distributions of the controller that
    # plans (GEM-SMPC; a policy's decision predicts nothing)
    rargv = [c for c in walkthrough["commands"] if c[0] == "report"
             and _opt(c, "--study") == _opt(sargv, "--out")][0]
    rep = root / _opt(rargv, "--out")
    md = (rep / "report.md").read_text()
    assert "GEM-SMPC policy (learned)" in md and "guard hand-overs" in md
    assert "System: `my-tank` (version 1)" in md
    assert (rep / "predicted_distributions.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_policy_refuses_the_models_of_another_system(
    walkthrough: dict[str, Any], tmp_path: Path
) -> None:
    models = walkthrough["root"] / _opt(_command(walkthrough, "train"), "--out")
    rc, _out, err = run_cli(["policy", "--models", str(models), "--out", str(tmp_path / "p"),
                             "--workers", "1", "--no-progress"], tmp_path)
    assert rc == 2 and len(err.splitlines()) == 1
    assert "the models were trained for system 'my-tank', not 'virtual-engine'" in err
    assert not (tmp_path / "p").exists()


# -- the benchmark and the two backends on the tank ----------------------------------------------

#: Fewer PCE draws than the defaults (20 and 45): the CasADi reference builds its exact
#: Hessian symbolically, seconds per sample NLP at the default sizes (as tests/test_controllers).
SMALL_PCE = {"pce0": {"n_draws": 6, "degree": 2, "lam": 200.0, "weights": [1.0, 0.3, 0.1]},
             "pce": {"n_draws": 8, "degree": 1, "lam": 2000.0, "weights": [1.0, 0.3]}}


def test_bench_runs_on_the_tank_with_both_backends(
    walkthrough: dict[str, Any], tmp_path: Path
) -> None:
    root = walkthrough["root"]
    models = root / _opt(_command(walkthrough, "train"), "--out")
    (tmp_path / "small.json").write_text(json.dumps({"*": SMALL_PCE}))
    out = tmp_path / "bench.json"
    rc, text, err = run_cli(["bench", "--system", str(root / "my_tank.toml"), "--models",
                             str(models), "--out", str(out), "--quick", "--states", "3",
                             "--controllers", ",".join(CONTROLLERS), "--controller-config",
                             str(tmp_path / "small.json")], tmp_path)
    assert rc == 0, err
    res = json.loads(out.read_text())
    assert res["n_states"] == 3 and res["closed_loop"]["failures"] == 0
    assert set(res["closed_loop"]) == {"cycles", "failures", "T_mean", "T_var"}
    # the recorded GEM-SMPC loop tracks the tank's schedule (344 K, then 346 K)
    assert 343.0 < res["closed_loop"]["T_mean"] < 347.0
    for name in CONTROLLERS:
        for backend in ("rust", "casadi"):
            for start in ("cold", "warm"):
                s = res["solve"][name][backend][start]
                assert s["n"] == 3 and s["failures"] == 0, (name, backend, start)
        # the benchmark's criterion: objectives within 1e-6 relative at every state
        assert res["cold_agreement"][name]["share_within"] == 1.0, res["cold_agreement"][name]
    assert "cold rust vs casadi gem: same optimum" in text


def test_both_backends_reach_the_same_optima_on_the_tank(walkthrough: dict[str, Any]) -> None:
    """NMPC, PC- and GEM-SMPC on the walkthrough's trained tank models, cold from the same
    guess at states of its GEM-SMPC study (on the reference and just after its step, where
    the cost is large): the Rust NLP and the CasADi reference (its own symbolic derivatives)
    under the same IPOPT options reach the same optimum.

    Tolerance: the two backends evaluate the same functions with differently rounded
    arithmetic, so IPOPT's iterates differ by rounding amplified along the iterations;
    at tol 1e-10 the optima of a nondegenerate local minimum agree far below it. Measured on
    these models: objectives within 2e-13 relative, u0 within 2e-16 m³/min, slacks
    identical. Held to 1e-8 relative on the objective and 1e-7 of the input span on u0
    (tests/test_controllers.py's `_same`), and 1e-10 on the slacks (inactive slacks sit in
    IPOPT's relaxed bound band, where their place depends on the iterate path)."""
    from gemsmpc.controllers import ControllerConfig, make_controller
    from gemsmpc.experiments import load_study

    root = walkthrough["root"]
    system = load_system(root / "my_tank.toml")
    models = load_models(root / _opt(_command(walkthrough, "train"), "--out"), system=system)
    sargv = _command_study(walkthrough)
    df = load_study(root / _opt(sargv, "--out"))
    d = df[(df.controller == "gem") & (df.run == 0)].sort_values("cycle")
    cycles = [2, 15, 16]  # on 344 K; the first cycle of the 346 K step; one after it
    xs = d[["h_meas", "T_meas"]].to_numpy()[cycles]
    refs = d[["ref_T"]].to_numpy()[cycles]
    assert refs[:, 0].tolist() == [344.0, 346.0, 346.0]
    span = system.u_high - system.u_low
    cfg = ControllerConfig.for_system(system).with_(ipopt={"tol": 1e-10, "max_iter": 1000},
                                                    **SMALL_PCE)
    for name in ("nmpc", "pc", "gem"):
        rust = make_controller(name, models, cfg)
        ref = make_controller(name, models, cfg.with_(backend="casadi"))
        for x, r in zip(xs, refs, strict=True):
            rust.reset()
            ref.reset()
            a = rust.solve(x, r, warm=False)
            b = ref.solve(x, r, warm=False)
            assert a.success and b.success, (name, x, a.status, b.status)
            ds = np.abs(np.asarray(a.slacks) - np.asarray(b.slacks))
            assert np.all(ds <= 1e-10), (name, ds)
            assert abs(a.objective - b.objective) <= 1e-8 * abs(b.objective) + 1e-10 + (
                cfg.slack_penalty * ds.sum()), (name, a.objective, b.objective)
            assert np.all(np.abs(a.u0 - b.u0) <= 1e-7 * span), (name, a.u0, b.u0)


def _command_study(w: dict[str, Any]) -> list[str]:
    """The walkthrough's study of the four controllers."""
    (argv,) = [c for c in w["commands"] if c[0] == "study"
               and _opt(c, "--controllers") == ",".join(CONTROLLERS)]
    return argv


def test_a_study_refuses_the_models_of_another_system(
    walkthrough: dict[str, Any], tmp_path: Path
) -> None:
    """The tank's models in a study of the virtual engine: one line, exit code 2, nothing
    written (they used to run, every solve an exception on the engine's states)."""
    models = walkthrough["root"] / _opt(_command(walkthrough, "train"), "--out")
    rc, _out, err = run_cli(["study", "--models", str(models), "--controllers", "nmpc",
                             "--runs", "1", "--cycles", "3", "--workers", "1",
                             "--no-progress", "--out", str(tmp_path / "s")], tmp_path)
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert "holds models of system 'my-tank'" in err and "not of 'virtual-engine'" in err
    assert not (tmp_path / "s").exists()


def test_the_labelled_baselines_run_on_the_walkthroughs_system(
    walkthrough: dict[str, Any], tmp_path: Path
) -> None:
    """oracle and openloop need no models: the study builds them for its system (they were
    built for the virtual engine, and every solve of a tank study raised on the reference's
    shape)."""
    root = walkthrough["root"]
    out = tmp_path / "s"
    rc, _text, err = run_cli(["study", "--system", str(root / "my_tank.toml"), "--controllers",
                              "oracle,openloop", "--runs", "1", "--cycles", "20", "--workers",
                              "1", "--bootstrap", "50", "--no-progress", "--out", str(out)],
                             tmp_path)
    assert rc == 0, err
    from gemsmpc.experiments import load_study

    df = load_study(out)
    assert df.success.all() and not df.fallback.any(), df.status.unique()
    assert not any(s.startswith("exception") for s in df.status), df.status.unique()
    assert set(df[df.controller == "openloop"].status) == {"open loop"}
    # open loop applies the true trim input of 344 K, then of 346 K (more inflow cools)
    ol = df[df.controller == "openloop"].sort_values("cycle").F.to_numpy()
    assert np.all(ol[:15] == ol[0]) and np.all(ol[15:] == ol[15]) and ol[15] < ol[0]
