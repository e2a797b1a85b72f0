"""The data layer for any System: the engine's records unchanged, the tank (2 states, 1 input)
through run_campaign, the dataset, the figures and `gemsmpc data --system` end to end."""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import json
import shutil
import types
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from gemsmpc.cli import main
from gemsmpc.plant.campaign import operating_point_counts, run_campaign
from gemsmpc.plant.dataset import (
    DatasetError,
    campaign_metadata,
    data_digest,
    dataset_columns,
    load_dataset,
    write_dataset,
)
from gemsmpc.plant.engine import VirtualEngine
from gemsmpc.report.data_figures import plot_all
from gemsmpc.system import System, TriggerSpec, load_system

TANK_FILE = Path(__file__).resolve().parent / "plants" / "tank.toml"
TANK = load_system(TANK_FILE)
PNGS = ("data_timeseries.png", "data_histograms.png", "data_residuals.png")

# The engine's 2,000-cycle campaign of seed 3 as the landed package (before the data layer
# took a System) made it: sha256 over cycle (<i8), x, u, x_next (<f8, row-major), misfire,
# safety, is_train (one byte each), computed by running `run_campaign(2000, seed=3,
# progress=False)` with the previously installed gemsmpc (its own interpreter, no source
# tree on the path); its counts, data_sha256 and operating-point counts from the same run.
# Its arrays are stored in LANDED_FILE (x_0, u, x_next and the flags: x is x_0 then
# x_next[:-1]); the file reproduces both digests bit for bit.
LANDED_ARRAYS_SHA256 = "94b96400ec75573c240005a7aaecf2108ecf715c962f60034367f1c84a38ea14"
LANDED_COUNTS = {"misfires": 36, "safety_interventions": 98, "safety_records": 527,
                 "misfire_triggers": 36, "dpmax_triggers": 94}
LANDED_DATA_SHA256 = "9190aa35714a8b1f0ded43ec193a90e129591e0fcb1f180050178b0b1dbe0c69"
LANDED_OPERATING_POINTS = [
    {"ca50": 7.0, "imep": 3.0, "tol_ca50": 0.5, "tol_imep": 0.1, "count": 39, "train": 28,
     "test": 11},
    {"ca50": 2.0, "imep": 2.2, "tol_ca50": 0.5, "tol_imep": 0.1, "count": 4, "train": 4,
     "test": 0},
]
LANDED_FILE = Path(__file__).resolve().parent / "data" / "engine_campaign_seed3.npz"
# The records of this machine against the landed ones: the states within LANDED_RTOL of
# each state's largest recorded magnitude, not bitwise. The engine's exp, log, pow and
# expm1 are the C library's, which is not correctly rounded and differs between builds:
# glibc picks an FMA or a non-FMA variant by the CPU, so a CPU without FMA (x86-64 before
# AVX2) computes other last bits. Measured with glibc 2.36's non-FMA variants
# (GLIBC_TUNABLES=glibc.cpu.hwcaps=-AVX2,-FMA): the arrays' sha256 changes, 28 of the
# 6,000 x_next values differ, by at most 1.8e-15 of their state's largest magnitude;
# injecting +-2 ulps into every state of every step (a coarser libm, carried through the
# cycle-to-cycle recursion) moves the records by at most 1.7e-14 of it (6 seeds). 1e-13
# leaves a factor 6 over that. The inputs, flags and counts stay exact: the inputs are the
# seeded draws and the safe input (no libm), and every flag, trigger and operating-point
# count is a comparison with a threshold that no recorded state comes near (nearest 1.5e-4,
# checked in test_the_stored_landed_records_reproduce_the_landed_digests).
LANDED_RTOL = 1e-13


def _arrays_sha256(c) -> str:
    h = hashlib.sha256()
    for a, dt in ((c.cycle, "<i8"), (c.x, "<f8"), (c.u, "<f8"), (c.x_next, "<f8"),
                  (c.failed, "u1"), (c.safety, "u1"), (c.is_train, "u1")):
        h.update(np.ascontiguousarray(a, dtype=dt).tobytes())
    return h.hexdigest()


def tank_with(**changes) -> System:
    """The tank system with some top-level keys of its file replaced."""
    d = TANK.to_dict()
    d.update(changes)
    return System.from_dict(d, source=TANK_FILE)


class Wrapped:
    """The engine's plant behind another class: the generic path (plant.step, then the
    system's failure rule), not the campaign's direct binding call."""

    def __init__(self) -> None:
        self.inner = load_system(None).make_plant()

    def step(self, x, u, w):
        return self.inner.step(x, u, w)

    def steady_state(self, u):
        return self.inner.steady_state(u)


# --- the engine: the same draws, the same records ------------------------------------------


def _landed() -> types.SimpleNamespace:
    """The landed campaign's arrays (LANDED_FILE) with a Campaign's array fields."""
    with np.load(LANDED_FILE) as f:
        d = {k: f[k] for k in f.files}
    return types.SimpleNamespace(
        cycle=np.arange(len(d["u"]), dtype=np.int64),
        x=np.vstack([d["x0"][None, :], d["x_next"][:-1]]), u=d["u"], x_next=d["x_next"],
        failed=d["failed"], safety=d["safety"], is_train=d["is_train"])


def _digest_args(c) -> tuple:
    return c.cycle, c.x, c.u, c.x_next, c.failed, c.safety, c.is_train


def test_the_stored_landed_records_reproduce_the_landed_digests():
    landed = _landed()
    # bitwise: the file stores the landed arrays exactly (a file round trip)
    assert _arrays_sha256(landed) == LANDED_ARRAYS_SHA256
    assert data_digest(*_digest_args(landed)) == LANDED_DATA_SHA256
    eng = load_system(None)
    assert operating_point_counts(landed.x, landed.is_train, eng) == LANDED_OPERATING_POINTS
    assert int(landed.failed.sum()) == LANDED_COUNTS["misfires"]
    assert int(landed.safety.sum()) == LANDED_COUNTS["safety_records"]
    assert int((landed.x_next[:, 2] > 8.0).sum()) == LANDED_COUNTS["dpmax_triggers"]
    # every decision threshold is far from the recorded states (compared with LANDED_RTOL of
    # their magnitudes, <= 8e-12): within that tolerance the flags and counts cannot change
    ca50, imep = eng.state_index("ca50"), eng.state_index("imep")
    dpmax = eng.state_index("dpmax")
    margins = [np.abs(landed.x_next[:, dpmax] - 8.0).min(),
               np.abs(landed.x_next[:, imep] - VirtualEngine.MISFIRE_IMEP).min()]
    for op in LANDED_OPERATING_POINTS:
        for j, name in ((ca50, "ca50"), (imep, "imep")):
            margins.append(np.abs(np.abs(landed.x[:, j] - op[name]) - op[f"tol_{name}"]).min())
    assert min(margins) > 1e-6, margins


@pytest.fixture(scope="module")
def engine_campaign():
    return run_campaign(2000, seed=3, progress=False)


@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"system": "virtual-engine"},
        {"engine": VirtualEngine()},
        {"plant": Wrapped()},
    ],
    ids=["default", "system", "engine-object", "generic-plant-path"],
)
def test_engine_records_are_the_landed_code(kwargs, engine_campaign):
    c = run_campaign(2000, seed=3, progress=False, **kwargs)
    # bitwise between the entries: each runs the Rust engine_step on the same records in
    # this process (the generic path through plant.step, the others the direct binding)
    for name in ("cycle", "x", "u", "x_next", "failed", "safety", "is_train"):
        assert np.array_equal(getattr(c, name), getattr(engine_campaign, name)), name
    # against the landed records: the states to LANDED_RTOL (another C library rounds the
    # engine's exp/log/pow otherwise), the rest exactly (see LANDED_RTOL)
    landed = _landed()
    for name in ("x", "x_next"):
        got, want = getattr(c, name), getattr(landed, name)
        err = np.abs(got - want).max(axis=0)
        scale = np.abs(want).max(axis=0)
        assert np.all(err <= LANDED_RTOL * scale), (name, err, scale)
    for name in ("cycle", "u", "failed", "safety", "is_train"):
        assert np.array_equal(getattr(c, name), getattr(landed, name)), name
    assert c.counts == LANDED_COUNTS
    meta = campaign_metadata(c)
    assert meta["data_sha256"] == data_digest(*_digest_args(c))  # the digest of these records
    assert meta["operating_point_counts"] == LANDED_OPERATING_POINTS
    assert c.misfire is c.failed  # the old name


def test_engine_metadata_records_the_system(tmp_path):
    c = run_campaign(300, seed=1, progress=False)
    meta = write_dataset(c, tmp_path / "d")
    eng = load_system(None)
    assert meta["system"] == {"name": "virtual-engine", "version": eng.version,
                              "digest": eng.digest(), "to_dict": eng.to_dict()}
    assert meta["settings"]["input_names"] == ["nvo", "tf", "tw"]
    assert meta["settings"]["triggers"] == [{"state": "dpmax", "above": 8.0}]
    assert pq.read_schema(tmp_path / "d" / "campaign.parquet").names == [
        "cycle", "ca50", "imep", "dpmax", "nvo", "tf", "tw", "ca50_next", "imep_next",
        "dpmax_next", "misfire", "safety", "split",
    ]
    ds = load_dataset(tmp_path / "d")
    assert ds.system == eng and ds.train().system == eng


# --- the tank: another dimension ----------------------------------------------------------


@pytest.fixture(scope="module")
def tank_camp():
    return run_campaign(3000, seed=4, progress=False, system=TANK)


def test_tank_campaign_shapes_and_records(tank_camp):
    c = tank_camp
    assert c.x.shape == (3000, 2) and c.u.shape == (3000, 1) and c.x_next.shape == (3000, 2)
    assert c.system is TANK and c.engine_version == "1"
    assert np.array_equal(c.x[1:], c.x_next[:-1])
    plant = TANK.make_plant()
    assert np.allclose(c.x[0], plant.steady_state(np.array(TANK.safe_input)), rtol=0, atol=0)
    # the noise (n, noise_dim = 1) is the first draw of default_rng(seed)
    w = np.random.default_rng(4).standard_normal((3000, 1))
    replay = np.array([plant.step(c.x[k], c.u[k], w[k]) for k in range(3000)])
    assert np.array_equal(replay, c.x_next)
    free = ~c.safety
    assert np.all(c.u[free] >= TANK.u_low) and np.all(c.u[free] <= TANK.u_high)
    assert c.u[free, 0].min() < 0.26 and c.u[free, 0].max() > 0.74
    assert c.counts == {"overflows": 0, "safety_interventions": 0, "safety_records": 0,
                        "overflow_triggers": 0}
    assert c.settings["state_names"] == ["h", "T"] and c.settings["input_names"] == ["F"]
    # the tank's file has no [campaign] table: the default design, no operating points
    assert (c.settings["aprbs_hold_min"], c.settings["aprbs_hold_max"]) == (5, 30)
    assert operating_point_counts(c.x, c.is_train, TANK) == []


def _runs(mask):
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(m))
    return list(zip(edges[0::2], edges[1::2], strict=True))


def test_declared_triggers_and_the_failure_rule_drive_the_filter():
    # overflow: h above 2.0 (reached at high inflow); trigger: T below 343 K
    d = TANK.to_dict()
    d["failure"] = {"name": "overflow", "state": "h", "above": 2.0}
    d["campaign"] = {"hold_min": 3, "hold_max": 9, "safety_cycles": 4,
                     "triggers": [{"state": "T", "below": 343.0}]}
    s = System.from_dict(d, source=TANK_FILE)
    c = run_campaign(3000, seed=2, progress=False, system=s)
    fail = c.x_next[:, 0] > 2.0
    cold = c.x_next[:, 1] < 343.0
    assert np.array_equal(c.failed, fail) and fail.sum() > 0 and cold.sum() > 0
    trig = fail | cold
    for k in np.flatnonzero(trig):
        assert np.all(c.safety[k + 1 : min(3000, k + 5)]), k
    runs = _runs(c.safety)
    for a, b in runs:
        assert trig[a - 1]
        last = a - 1 + int(np.flatnonzero(trig[a - 1 : b])[-1])
        assert b == min(3000, last + 5)
        assert np.all(c.u[a:b] == s.safe_input)
    assert c.counts == {"overflows": int(fail.sum()), "safety_interventions": len(runs),
                        "safety_records": int(c.safety.sum()),
                        "overflow_triggers": int(fail.sum()), "T_triggers": int(cold.sum())}
    assert c.settings["triggers"] == [{"state": "T", "below": 343.0}]
    assert c.settings["T_limit"] == 343.0 and c.settings["safety_cycles"] == 4
    # APRBS holds of 3..9 cycles between safety periods
    for a, b in _runs(~c.safety):
        u = c.u[a:b, 0]
        lengths = np.diff(np.concatenate([[0], np.flatnonzero(np.diff(u) != 0) + 1, [b - a]]))
        assert np.all(lengths <= 9) and np.all(lengths[:-1] >= 3)
    # a limit keyword replaces the threshold of a one-sided trigger
    c2 = run_campaign(3000, seed=2, progress=False, system=s, T_limit=342.0)
    assert c2.counts["T_triggers"] == int((c2.x_next[:, 1] < 342.0).sum())
    assert c2.settings["T_limit"] == 342.0


class FlaggingTank:
    """The tank with its own failure flag (a level above 1.8 m), no [failure] rule needed."""

    def __init__(self) -> None:
        self.inner = TANK.make_plant()

    def step(self, x, u, w):
        return self.inner.step(x, u, w)

    def failed(self, x_next):
        return bool(x_next[0] > 1.8)


def test_a_plant_failed_method_and_no_failure_rule(tmp_path):
    d = TANK.to_dict()
    del d["failure"]
    s = System.from_dict(d, source=TANK_FILE)
    c = run_campaign(2000, seed=1, progress=False, system=s, plant=FlaggingTank())
    assert np.array_equal(c.failed, c.x_next[:, 0] > 1.8) and c.failed.any()
    assert c.counts["failures"] == int(c.failed.sum()) == c.counts["failed_triggers"]
    # no steady_state: the campaign starts at the centre of the state box
    assert np.array_equal(c.x[0], (s.x_low + s.x_high) / 2)
    write_dataset(c, tmp_path / "d")
    ds = load_dataset(tmp_path / "d", system=s)
    assert pq.read_schema(tmp_path / "d" / "campaign.parquet").names[-3:] == [
        "failed", "safety", "split"]
    assert np.array_equal(ds.failed, c.failed)
    # without a failure rule only the flag of x_{k+1} makes a record unusable
    assert np.array_equal(ds.valid_mask(), ~c.failed)


def test_bad_arguments_name_the_problem():
    with pytest.raises(TypeError, match="unexpected keyword argument 'h_limit'.*none"):
        run_campaign(100, progress=False, system=TANK, h_limit=1.0)
    with pytest.raises(TypeError, match="'bogus'.*dpmax_limit"):
        run_campaign(100, progress=False, bogus=1.0)
    with pytest.raises(ValueError, match="triggers: .*'x' is not a state"):
        run_campaign(100, progress=False, system=TANK, triggers=[TriggerSpec("x", above=1.0)])
    with pytest.raises(ValueError, match="plant or engine"):
        run_campaign(100, progress=False, plant=Wrapped(), engine=VirtualEngine())

    class ThreeStates(FlaggingTank):
        def step(self, x, u, w):
            return np.zeros(3)

    with pytest.raises(ValueError, match=r"expected shape \(2,\) = \(n_x,\) of system 'tank', "
                                         r"got \(3,\)"):
        run_campaign(100, progress=False, system=TANK, plant=ThreeStates())


# --- the tank's dataset -------------------------------------------------------------------


@pytest.fixture(scope="module")
def tank_dir(tank_camp, tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("tank") / "data"
    write_dataset(tank_camp, d)
    return d


def test_tank_dataset_round_trip(tank_camp, tank_dir):
    cols = dataset_columns(TANK)
    assert cols.all == ("cycle", "h", "T", "F", "h_next", "T_next", "overflow", "safety",
                        "split")
    assert pq.read_schema(tank_dir / "campaign.parquet").names == list(cols.all)
    for system in (None, TANK, TANK_FILE, str(TANK_FILE)):
        ds = load_dataset(tank_dir, system=system)
        for name in ("x", "u", "x_next", "failed", "safety", "is_train", "cycle"):
            assert np.array_equal(getattr(ds, name), getattr(tank_camp, name)), name
        assert ds.system == TANK
    assert load_dataset(tank_dir, system=TANK).system.source == TANK_FILE
    assert load_dataset(tank_dir).metadata["system"]["digest"] == TANK.digest()


def test_another_systems_data_is_refused_in_one_line(tank_dir, tmp_path):
    with pytest.raises(DatasetError) as exc:
        load_dataset(tank_dir, system="virtual-engine")
    msg = str(exc.value)
    assert msg == (f"{tank_dir} was made for system tank (digest {TANK.digest()[:12]}), not "
                   f"virtual-engine (digest {load_system(None).digest()[:12]})")
    other = tank_with(horizon=6)  # the same name, another system
    with pytest.raises(DatasetError, match="made for system tank .*, not tank"):
        load_dataset(tank_dir, system=other)
    eng = tmp_path / "eng"
    write_dataset(run_campaign(200, seed=0, progress=False), eng)
    with pytest.raises(DatasetError, match="made for system virtual-engine .*, not tank"):
        load_dataset(eng, system=TANK)


def test_an_older_schema_version_is_refused_with_regenerate(tank_dir, tmp_path):
    d = tmp_path / "old"
    shutil.copytree(tank_dir, d)
    js = json.loads((d / "metadata.json").read_text())
    js["schema_version"] = 1
    (d / "metadata.json").write_text(json.dumps(js))
    with pytest.raises(DatasetError) as exc:
        load_dataset(d)
    msg = str(exc.value)
    assert "\n" not in msg
    assert "schema_version is 1" in msg and "regenerate" in msg and "gemsmpc data" in msg


def test_a_tampered_system_record_is_refused(tank_dir, tmp_path):
    d = tmp_path / "t"
    shutil.copytree(tank_dir, d)
    js = json.loads((d / "metadata.json").read_text())
    js["system"]["to_dict"]["horizon"] = 9
    (d / "metadata.json").write_text(json.dumps(js))
    with pytest.raises(DatasetError, match="does not match its digest"):
        load_dataset(d)
    del js["system"]
    (d / "metadata.json").write_text(json.dumps(js))
    with pytest.raises(DatasetError, match="'system' must record"):
        load_dataset(d)


def test_column_names_must_not_clash(tmp_path):
    d = TANK.to_dict()
    d["state"][1]["name"] = "safety"
    d["reference"]["tracked"] = ["safety"]
    d["metric"][0]["state"] = "safety"
    s = System.from_dict(d, source=TANK_FILE)
    with pytest.raises(DatasetError, match="two dataset columns are named 'safety'"):
        dataset_columns(s)
    c = run_campaign(100, seed=0, progress=False, system=s)
    with pytest.raises(DatasetError, match="named 'safety'"):
        write_dataset(c, tmp_path / "d")
    assert not (tmp_path / "d").exists()


def test_write_refuses_wrong_shapes(tank_camp, tmp_path):
    bad = dataclasses.replace(tank_camp, u=np.zeros((3000, 2)))
    with pytest.raises(DatasetError, match=r"campaign.u: expected shape \(3000, 1\) = "
                                           r"\(n, n_u\) of system 'tank'"):
        write_dataset(bad, tmp_path / "d")


def test_valid_mask_applies_the_failure_rule_to_x_k(tank_dir):
    ds = load_dataset(tank_dir)
    x = np.array(ds.x)
    x[5, 0] = 2.95  # above the overflow level 2.9
    forged = dataclasses.replace(ds, x=x)
    assert not forged.valid_mask()[5] and ds.valid_mask()[5]


def test_tank_figures(tank_dir, tmp_path):
    ds = load_dataset(tank_dir, system=TANK)
    paths = plot_all(ds, tmp_path)
    assert [p.name for p in paths] == list(PNGS)
    assert all(p.stat().st_size > 10_000 for p in paths)
    # a plant without mean: no residual figure (and an old one is removed)
    bare = tank_with(plant="tank.py:Bare")
    c = run_campaign(500, seed=0, progress=False, system=bare)
    write_dataset(c, tmp_path / "bare")
    (tmp_path / "bare" / PNGS[2]).write_bytes(b"old")
    paths = plot_all(load_dataset(tmp_path / "bare", system=bare), tmp_path / "bare")
    assert [p.name for p in paths] == list(PNGS[:2])
    assert not (tmp_path / "bare" / PNGS[2]).exists()


# --- `gemsmpc data --system` end to end ----------------------------------------------------


def test_cli_data_with_the_tank_system(tmp_path, capsys):
    out = tmp_path / "data"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["data", "--system", str(TANK_FILE), "--cycles", "3000", "--seed", "2",
                   "--out", str(out), "--no-progress"])
    assert rc == 0
    text = buf.getvalue()
    ds = load_dataset(out, system=TANK_FILE)
    assert len(ds) == 3000 and len(ds.train()) == 2400 and ds.x.shape == (3000, 2)
    assert ds.system == TANK
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["system"]["name"] == "tank" and meta["seed"] == 2
    assert sorted(meta["generation"]["plots"]) == sorted(PNGS)
    assert all((out / p).stat().st_size > 10_000 for p in PNGS)
    assert "system tank 1" in text
    assert f"overflows     {meta['counts']['overflows']}" in text
    assert "(0 overflow triggers)" in text and "near (" not in text
    # the same --out for another system: refused without --force
    rc = main(["data", "--cycles", "3000", "--seed", "2", "--out", str(out), "--no-progress",
               "--no-plots"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "different settings" in err and "system: 'tank (digest" in err
    assert load_dataset(out).system == TANK
