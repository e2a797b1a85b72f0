"""Data-collection designs of `gemsmpc data --design` (gemsmpc.plant.designs): the default
`aprbs` is bit-identical to the campaign before designs existed, every design runs on the
tank and the engine, loads, trains and is reproducible, space-filling covers the input box
more evenly, closed-loop needs a first model, and bad input is one line, exit code 2."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from gemsmpc.plant.campaign import run_campaign
from gemsmpc.plant.dataset import data_digest
from gemsmpc.system import System, load_system

TANK_FILE = Path(__file__).resolve().parent / "plants" / "tank.toml"
TANK = load_system(TANK_FILE)


def _tank_with_trigger() -> System:
    # the tank's overflow never happens in a short campaign: a trigger on T exercises the
    # safety filter (and the restart after it) on the tank too
    d = TANK.to_dict()
    d["campaign"] = {"safety_cycles": 3, "triggers": [{"state": "T", "below": 342.0}]}
    return System.from_dict(d, source=TANK_FILE)


def _digest(c) -> str:
    return data_digest(c.cycle, c.x, c.u, c.x_next, c.failed, c.safety, c.is_train)


def _aprbs_before(c, system: System | None, seed: int) -> np.ndarray:
    """The inputs (n, n_u) the campaign's APRBS gave before the design registry existed
    (commit 760a50c), replayed on the records' own safety mask: one rng of `seed` draws the
    noise (n, noise_dim), then the levels (m, n_u) uniform over the input box, then the holds
    (m, n_u); a safety record is at the safe input and the APRBS restarts with fresh segments
    after each run of them. Replayed on the same machine, so the comparison is exact on any
    CPU (the digests of the states would depend on its floating point; docs/testing)."""
    sys_ = load_system(system)
    cp, d = sys_.campaign, sys_.dims
    n = len(c.u)
    rng = np.random.default_rng(seed)
    rng.standard_normal((n, d.noise_dim))
    m = n // cp.hold_min + n // (cp.safety_cycles + 1) + 3
    levels = rng.uniform(sys_.u_low, sys_.u_high, size=(m, d.n_u))
    holds = rng.integers(cp.hold_min, cp.hold_max + 1, size=(m, d.n_u))
    seg, left, cur = [-1] * d.n_u, [0] * d.n_u, [0.0] * d.n_u
    out = np.empty((n, d.n_u))
    for k in range(n):
        if c.safety[k]:
            out[k] = sys_.safe_input
            if k + 1 < n and not c.safety[k + 1]:
                left = [0] * d.n_u  # the APRBS restarts after the filter's records
            continue
        for j in range(d.n_u):
            if left[j] == 0:
                seg[j] += 1
                cur[j] = levels[seg[j], j]
                left[j] = holds[seg[j], j]
            left[j] -= 1
        out[k] = cur
    return out


@pytest.mark.parametrize("name", ["engine", "tank", "tank-trigger"])
def test_aprbs_is_bit_identical_to_the_campaign_before_designs(name):
    system = {"engine": None, "tank": TANK, "tank-trigger": _tank_with_trigger()}[name]
    c = run_campaign(800, seed=3, progress=False, system=system)
    assert c.safety.any() or name == "tank"  # the filter's restart is exercised
    np.testing.assert_array_equal(c.u, _aprbs_before(c, system, 3))
    # the default is aprbs, the same records
    assert _digest(run_campaign(800, seed=3, progress=False, system=system,
                                design="aprbs")) == _digest(c)


# --- helpers -----------------------------------------------------------------------------


def _cli(argv: list[str]) -> tuple[int, str]:
    import contextlib
    import io

    from gemsmpc.cli import main

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(argv)
    return rc, buf.getvalue()


def _meta(out: Path) -> dict:
    import json

    return json.loads((out / "metadata.json").read_text())


def _check_records(c, system: System) -> None:
    """Inputs inside the box, the filter's records at exactly u_safe, a consistent chain."""
    import numpy as np

    assert np.all(c.u >= system.u_low) and np.all(c.u <= system.u_high)
    assert np.all(c.u[c.safety] == system.safe_input)
    assert np.array_equal(c.x[1:], c.x_next[:-1])


OPEN_LOOP = ("space-filling", "space-filling-retreat")
SYSTEMS = {"tank": (TANK, 1000), "tank-trigger": (None, 800), "engine": (None, 400)}


def _system(name: str):
    return {"tank": TANK, "tank-trigger": _tank_with_trigger(), "engine": load_system(None)}[name]


# --- the open-loop designs ----------------------------------------------------------------


@pytest.mark.parametrize("design", OPEN_LOOP)
@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_open_loop_designs_run_and_are_reproducible(design, name):
    system, n = _system(name), SYSTEMS[name][1]
    a = run_campaign(n, seed=4, progress=False, system=system, design=design)
    b = run_campaign(n, seed=4, progress=False, system=system, design=design)
    c = run_campaign(n, seed=5, progress=False, system=system, design=design)
    assert _digest(a) == _digest(b) != _digest(c)
    _check_records(a, system)
    assert a.design["name"] == design and a.budget_cycles_total == n
    # the noise is the campaign's, drawn first: the same as aprbs's for the same seed, so
    # designs differ in their inputs only (the first record, before any input acted)
    ref = run_campaign(n, seed=4, progress=False, system=system)
    assert _digest(a) != _digest(ref) and (a.x[0] == ref.x[0]).all()
    if name != "tank":
        assert a.counts["safety_interventions"] > 0  # the filter acted and released


def test_space_filling_switches_all_inputs_together():
    import numpy as np

    c = run_campaign(600, seed=1, progress=False, design="space-filling")
    switch = np.any(c.u[1:] != c.u[:-1], axis=1)
    each = c.u[1:] != c.u[:-1]
    free = ~c.safety[1:] & ~c.safety[:-1]
    assert np.all(each[free & switch].all(axis=1))  # one input switches: all do


def test_retreat_pulls_the_first_segment_after_the_filter_halfway_to_u_safe():
    import numpy as np

    system = _tank_with_trigger()
    c = run_campaign(800, seed=4, progress=False, system=system, design="space-filling-retreat")
    lo, hi = np.asarray(system.u_low), np.asarray(system.u_high)
    safe = np.asarray(system.safe_input)
    first = np.flatnonzero(c.safety[:-1] & ~c.safety[1:]) + 1  # records just after a release
    assert first.size == c.counts["safety_interventions"] - int(c.safety[-1]) > 3
    u = c.u[first]
    assert np.all(u >= (lo + safe) / 2) and np.all(u <= (hi + safe) / 2)
    assert c.design["retreat_segments"] == first.size


def _cell_cv(c, system: System, bins: int) -> float:
    """Coefficient of variation (std / mean) of the records the design set (not the
    filter's) over `bins` equal bins per input of the input box (bins^n_u cells)."""
    import numpy as np

    lo, hi = np.asarray(system.u_low), np.asarray(system.u_high)
    q = (c.u[~c.safety] - lo) / (hi - lo)
    cell = np.minimum((q * bins).astype(int), bins - 1)
    counts = np.bincount(np.ravel_multi_index(cell.T, (bins,) * q.shape[1]),
                         minlength=bins ** q.shape[1])
    return float(counts.std() / counts.mean())


def test_space_filling_covers_the_input_box_more_evenly_than_aprbs():
    """Measured (seeds 0..4, 2000 cycles): on the tank (10 bins of F; no trigger acts) the
    per-bin record counts vary with CV 0.28..0.40 under aprbs and 0.11..0.16 under
    space-filling; on the engine (4 bins per input, 64 cells) 0.81..0.96 against
    0.72..0.78 (at 20,000 engine cycles both are about 0.6: the filter's truncation of
    segments, not the levels, dominates there; docs/data.md). Asserted for seed 0."""
    a = run_campaign(2000, seed=0, progress=False, system=TANK)
    s = run_campaign(2000, seed=0, progress=False, system=TANK, design="space-filling")
    assert _cell_cv(s, TANK, 10) < 0.5 * _cell_cv(a, TANK, 10)
    eng = load_system(None)
    a = run_campaign(2000, seed=0, progress=False)
    s = run_campaign(2000, seed=0, progress=False, design="space-filling")
    assert _cell_cv(s, eng, 4) < _cell_cv(a, eng, 4)


# --- the command line ---------------------------------------------------------------------


@pytest.mark.pipeline
def test_cli_aprbs_default_is_unchanged_and_records_its_design(tmp_path):
    out = tmp_path / "d"
    n = 800
    rc, text = _cli(["data", "--system", str(TANK_FILE), "--cycles", str(n), "--seed", "3",
                     "--out", str(out), "--no-plots", "--no-progress"])
    assert rc == 0
    meta = _meta(out)
    # the CLI's records are the API's default campaign (itself checked against the
    # pre-design APRBS above)
    assert meta["data_sha256"] == _digest(run_campaign(n, seed=3, progress=False, system=TANK))
    assert meta["design"]["name"] == "aprbs" and meta["design"]["options"] == {}
    assert meta["budget_cycles_total"] == n and "design        aprbs" in text


@pytest.mark.pipeline
@pytest.mark.parametrize("design", OPEN_LOOP)
def test_cli_open_loop_design_writes_a_loadable_dataset_with_coverage(design, tmp_path):
    from gemsmpc.plant.dataset import load_dataset

    out = tmp_path / "d"
    rc, text = _cli(["data", "--system", str(TANK_FILE), "--cycles", "600", "--seed", "2",
                     "--design", design, "--out", str(out), "--no-plots", "--no-progress"])
    assert rc == 0
    ds = load_dataset(out, system=TANK)
    ref = run_campaign(600, seed=2, progress=False, system=TANK, design=design)
    assert ds.metadata["data_sha256"] == _digest(ref)
    assert ds.metadata["design"]["name"] == design and f"design        {design}" in text
    assert (out / "coverage.json").is_file() and "coverage" in text


@pytest.mark.pipeline
def test_an_existing_dataset_of_another_design_is_not_overwritten(tmp_path, capsys):
    out = tmp_path / "d"
    base = ["data", "--system", str(TANK_FILE), "--cycles", "300", "--out", str(out),
            "--no-plots", "--no-progress"]
    assert _cli(base)[0] == 0
    capsys.readouterr()
    rc, _ = _cli([*base, "--design", "space-filling"])
    err = capsys.readouterr().err
    assert rc == 2 and "design" in err and "--force" in err and len(err.splitlines()) == 1
    assert _cli([*base, "--design", "space-filling", "--force"])[0] == 0
    assert _meta(out)["design"]["name"] == "space-filling"


# --- closed-loop --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tank_models(tmp_path_factory) -> Path:
    """Tiny tank models on 1000 aprbs cycles (30 f̂ epochs: enough for the trim at the
    tank's references; one uncertainty epoch)."""
    root = tmp_path_factory.mktemp("first")
    rc, _ = _cli(["data", "--system", str(TANK_FILE), "--cycles", "1000", "--seed", "1",
                  "--out", str(root / "data"), "--no-plots", "--no-progress"])
    assert rc == 0
    rc, _ = _cli(["train", "--system", str(TANK_FILE), "--data", str(root / "data"),
                  "--out", str(root / "models"), "--epochs-fhat", "30",
                  "--epochs-uncertainty", "1", "--eval-samples", "100", "--no-plots",
                  "--no-progress"])
    assert rc == 0
    return root / "models"


CLOSED = ["--design", "closed-loop", "--design-option", "reference_margin=0.02",
          "--design-option", "dither=0.03"]


@pytest.mark.pipeline
def test_closed_loop_on_the_tank_loads_trains_is_reproducible_and_counts_the_budget(
    tank_models, tmp_path
):
    from gemsmpc.plant.dataset import load_dataset

    out = tmp_path / "cl"
    rc, text = _cli(["data", "--system", str(TANK_FILE), "--cycles", "400", "--seed", "6",
                     *CLOSED, "--models", str(tank_models), "--out", str(out), "--no-plots",
                     "--no-progress"])
    assert rc == 0
    ds = load_dataset(out, system=TANK)
    _check_records(ds, TANK)
    meta = ds.metadata
    rec = meta["design"]
    assert rec["name"] == "closed-loop" and rec["controller"] == "nmpc"
    assert rec["options"] == {"dither": 0.03, "reference_margin": 0.02, "reference_levels": 9}
    assert rec["first_model"]["data_cycles"] == 1000 and meta["budget_cycles_total"] == 1400
    assert rec["first_model"]["data_design"] == "aprbs"
    assert "budget 1400 cycles" in text
    # the controller acted: most solves gave an input (a row whose solve raised, on a
    # reference the model cannot hold, ends at once)
    counts = rec["counts"]
    assert counts["solves"] == 400 - int(ds.safety.sum())
    assert counts["solve_exceptions"] < counts["solves"] / 4
    # reproducible from the seed, through the Python API as well
    again = run_campaign(400, seed=6, progress=False, system=TANK, design="closed-loop",
                         design_options={"reference_margin": 0.02, "dither": 0.03},
                         models=tank_models)
    assert _digest(again) == meta["data_sha256"]
    # and it trains
    rc, _ = _cli(["train", "--system", str(TANK_FILE), "--data", str(out), "--out",
                  str(tmp_path / "m2"), "--epochs-fhat", "2", "--epochs-uncertainty", "1",
                  "--eval-samples", "100", "--no-plots", "--no-progress"])
    assert rc == 0


@pytest.mark.pipeline
def test_closed_loop_on_the_engine(tmp_path):
    from gemsmpc.plant.dataset import load_dataset

    rc, _ = _cli(["data", "--cycles", "1000", "--seed", "1", "--out", str(tmp_path / "d0"),
                  "--no-plots", "--no-progress"])
    assert rc == 0
    rc, _ = _cli(["train", "--data", str(tmp_path / "d0"), "--out", str(tmp_path / "m"),
                  "--epochs-fhat", "3", "--epochs-uncertainty", "1", "--eval-samples", "100",
                  "--no-plots", "--no-progress"])
    assert rc == 0
    out = tmp_path / "cl"
    rc, _ = _cli(["data", "--cycles", "120", "--seed", "2", "--design", "closed-loop",
                  "--models", str(tmp_path / "m"), "--out", str(out), "--no-plots",
                  "--no-progress"])
    assert rc == 0
    ds = load_dataset(out)
    _check_records(ds, load_system(None))
    assert ds.metadata["budget_cycles_total"] == 1120
    grid = ds.metadata["design"]["reference_levels_per_state"]
    assert list(grid) == list(load_system(None).reference.tracked)
    again = run_campaign(120, seed=2, progress=False, design="closed-loop",
                         models=tmp_path / "m")
    assert _digest(again) == ds.metadata["data_sha256"]


def test_the_budget_counts_the_first_models_own_budget():
    """A first model trained on closed-loop data: its data's budget_cycles_total (which
    already holds that data's own first model) counts, not only its n_cycles."""
    from types import SimpleNamespace

    from gemsmpc.plant.closed_loop_design import first_model

    meta = {"n_cycles": 500, "budget_cycles_total": 1500, "data_sha256": "x",
            "design": {"name": "closed-loop"}}
    m = SimpleNamespace(info={"data": {"metadata": meta}})
    _, prov, prior = first_model(m, TANK)
    assert prior == 1500 and prov["data_design"] == "closed-loop"
    with pytest.warns(UserWarning, match="no data cycles"):
        _, _, prior = first_model(SimpleNamespace(info={}), TANK)
    assert prior is None


def test_reference_grid_spans_the_schedule_widened_by_the_margin_inside_the_box():
    import numpy as np
    from gemsmpc.plant.closed_loop_design import reference_grid

    g = reference_grid(TANK, 0.05, 5)  # T schedule 340, 345 K; box 280..360 K (width 80)
    assert np.allclose(g[:, 0], [336.0, 339.25, 342.5, 345.75, 349.0])
    assert np.allclose(reference_grid(TANK, 2.0, 3)[:, 0], [280.0, 320.0, 360.0])


# --- bad input ----------------------------------------------------------------------------


@pytest.mark.parametrize("extra, words", [
    (["--design", "sobol"], ["unknown design 'sobol'", "aprbs", "closed-loop"]),
    (["--design", "closed-loop"], ["needs a first model", "gemsmpc train"]),
    (["--models", "MODELS"], ["'aprbs' does not use --models"]),
    (["--design", "space-filling", "--models", "MODELS"], ["does not use --models"]),
    (["--design-option", "dither=0.1"], ["'aprbs' has no option 'dither'", "none"]),
    (["--design", "closed-loop", "--models", "MODELS", "--design-option", "dither=-1"],
     ["option dither", ">= 0"]),
    (["--design", "closed-loop", "--models", "MODELS", "--design-option", "levels"],
     ["expected KEY=VALUE"]),
    (["--design", "closed-loop", "--models", "MODELS", "--design-option",
      "reference_levels=2.5"], ["must be an integer"]),
])
def test_bad_design_input_is_one_line_exit_2_nothing_written(extra, words, tmp_path, capsys):
    models = tmp_path / "m"
    models.mkdir()
    (models / "models.json").write_text("{}")  # never read: the request is refused first
    out = tmp_path / "d"
    argv = ["data", "--system", str(TANK_FILE), "--cycles", "100", "--out", str(out),
            "--no-plots", "--no-progress", *[str(models) if a == "MODELS" else a
                                              for a in extra]]
    rc, _ = _cli(argv)
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    for w in words:
        assert w in err, (w, err)
    assert not out.exists()


@pytest.mark.pipeline
def test_models_of_another_system_are_refused(tank_models, tmp_path, capsys):
    out = tmp_path / "d"
    rc, _ = _cli(["data", "--cycles", "100", "--design", "closed-loop", "--models",
                  str(tank_models), "--out", str(out), "--no-plots", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert "holds models of system 'tank'" in err and "virtual-engine" in err
    assert not out.exists()


def test_python_api_refuses_bad_requests():
    with pytest.raises(ValueError, match="unknown design"):
        run_campaign(100, design="nope", progress=False, system=TANK)
    with pytest.raises(ValueError, match="needs a first model"):
        run_campaign(100, design="closed-loop", progress=False, system=TANK)


@pytest.mark.parametrize("module", ["designs", "closed_loop_design", "excitation"])
def test_each_design_module_imports_first(module):
    """No import cycle: any of the three modules can be the first one imported."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c", f"import gemsmpc.plant.{module}"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
