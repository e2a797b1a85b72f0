"""The coverage report (gemsmpc.plant.coverage): reference points of the protocol, their
neighbourhoods and counts, the thin rule, box coverage, the figure, and the warning
`gemsmpc train` prints."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from gemsmpc.commands.train import warn_thin_coverage
from gemsmpc.plant import coverage as cv
from gemsmpc.plant.campaign import Records
from gemsmpc.system import System, load_system
from matplotlib.image import imread

ENGINE = load_system("virtual-engine")
TANK = load_system(Path(__file__).resolve().parent / "plants" / "tank.toml")


def _records(x: np.ndarray, u: np.ndarray, failed: np.ndarray | None = None,
             n_train: int | None = None) -> Records:
    n = x.shape[0]
    is_train = np.zeros(n, dtype=bool)
    is_train[: (4 * n) // 5 if n_train is None else n_train] = True
    return Records(x=x, u=u, x_next=x.copy(), failed=np.zeros(n, bool) if failed is None
                   else failed, safety=np.zeros(n, bool), is_train=is_train,
                   cycle=np.arange(n, dtype=np.int64))


def test_engine_points_schedule_then_operating_points():
    pts = cv.reference_points(ENGINE)
    assert [p.values for p in pts] == [(7.0, 2.8), (7.0, 2.2), (7.0, 3.2), (7.0, 3.9),
                                       (7.0, 3.0), (2.0, 2.2)]
    assert [p.sources for p in pts] == [("reference",)] * 4 + [("operating_point",)] * 2
    # the campaign's operating_tolerance on its operating states
    assert {p.half_width for p in pts} == {(0.5, 0.1)}
    assert all(p.states == ("ca50", "imep") for p in pts)


def test_a_point_given_twice_is_listed_once_and_default_half_width():
    d = ENGINE.to_dict()
    d["campaign"]["operating_points"] = [[2.2, 7.0]]
    d["campaign"]["operating_states"] = ["imep", "ca50"]  # other order, same point
    d["campaign"]["operating_tolerance"] = [0.2, 1.0]
    pts = cv.reference_points(System.from_dict(d))
    assert len(pts) == 4
    assert pts[1].values == (7.0, 2.2) and pts[1].sources == ("reference", "operating_point")
    assert pts[1].half_width == (1.0, 0.2)
    # the tank declares no [campaign]: 5 % of T's box [280, 360] K
    tank = cv.reference_points(TANK)
    assert [(p.states, p.values, p.half_width) for p in tank] == [
        (("T",), (340.0,), (4.0,)), (("T",), (345.0,), (4.0,))]
    assert cv.DEFAULT_NEIGHBOURHOOD_SHARE * 80.0 == 4.0


def test_counts_and_the_thin_threshold_exactly():
    rng = np.random.default_rng(0)
    n_thin = cv.THIN_RECORDS - 1
    n_far = 500
    # n_thin records at (2 °CA, 2.2 bar), some just inside the tolerance; the rest far away
    near = np.column_stack([2.0 + rng.uniform(-0.5, 0.5, n_thin),
                            2.2 + rng.uniform(-0.1, 0.1, n_thin), np.full(n_thin, 2.0)])
    near[0, :2] = (2.5, 2.3)  # on the border: inside (inclusive)
    far = np.column_stack([np.full(n_far, 10.0), np.full(n_far, 4.3), np.full(n_far, 2.0)])
    x = np.vstack([far, near])
    u = np.tile(ENGINE.safe_input, (x.shape[0], 1))
    rep = cv.coverage_report(_records(x, u), ENGINE)
    by = {tuple(p["values"]): p for p in rep["points"]}
    p = by[(2.0, 2.2)]
    assert p["records"] == n_thin and p["thin"] and p["test"] == n_thin - (
        (4 * x.shape[0]) // 5 - n_far)
    assert p["train"] + p["test"] == n_thin
    assert by[(7.0, 2.8)]["records"] == 0
    assert len(rep["warnings"]) == 6
    w = next(t for t in rep["warnings"] if "(2 °CA, 2.2 bar)" in t)
    assert f"{n_thin} records within ±0.5 °CA/±0.1 bar" in w and "fewer than 200" in w
    assert w.startswith("an operating point of the protocol, ca50, imep")
    # one more record near: no longer thin
    x2 = np.vstack([x, [[2.0, 2.2, 2.0]]])
    rep2 = cv.coverage_report(_records(x2, np.vstack([u, u[:1]])), ENGINE)
    assert not next(p for p in rep2["points"] if p["values"] == [2.0, 2.2])["thin"]


def test_box_coverage_figures():
    n = 400
    h = np.linspace(0.05, 3.0, n)  # the whole box of h
    t = np.full(n, 340.0)
    t[:40] = 370.0  # 10 % above T's box
    x = np.column_stack([h, t])
    u = np.full((n, 1), 0.5)
    failed = np.zeros(n, dtype=bool)
    failed[-1] = True  # x_{k+1} failed: the state still counts; x_k over 2.9 m does not
    rep = cv.coverage_report(_records(x, u, failed), TANK)
    bh, bt, bf = rep["box"]["states"]["h"], rep["box"]["states"]["T"], rep["box"]["inputs"]["F"]
    fit = ~failed & ~(h > 2.9)
    assert bh["n"] == bt["n"] == fit.sum() and bf["n"] == n
    assert bh["covered_share"] == pytest.approx(19 / 20)  # the last bin: failure states out
    assert bt["share_above"] == pytest.approx(40 / fit.sum()) and bt["share_below"] == 0
    assert bt["covered_share"] == pytest.approx(1 / 20)
    assert bf["covered_share"] == pytest.approx(1 / 20) and sum(bf["bin_counts"]) == n
    assert rep["rules"]["thin_records"] == cv.THIN_RECORDS
    assert rep["n_fit"] == int(fit.sum())


def test_write_coverage_json_and_figure(tmp_path):
    rng = np.random.default_rng(1)
    n = 3000
    x = np.column_stack([rng.uniform(2, 13, n), rng.uniform(2, 4.5, n), rng.uniform(0, 5, n)])
    u = rng.uniform(ENGINE.u_low, ENGINE.u_high, (n, 3))
    rep, paths = cv.write_coverage(_records(x, u), tmp_path, system=ENGINE)
    assert [p.name for p in paths] == [cv.COVERAGE_NAME, cv.COVERAGE_FIGURE]
    assert json.loads((tmp_path / cv.COVERAGE_NAME).read_text()) == json.loads(
        json.dumps(rep))
    img = imread(tmp_path / cv.COVERAGE_FIGURE)
    assert img.ndim == 3 and img.shape[1] > 1000
    assert np.unique(img.reshape(-1, img.shape[2])[::7], axis=0).shape[0] > 20
    # without plots an older figure goes (it would not match the data)
    cv.write_coverage(_records(x, u), tmp_path, system=ENGINE, plots=False)
    assert not (tmp_path / cv.COVERAGE_FIGURE).exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp files


def test_train_prints_the_warning(tmp_path, capsys):
    from models_fixtures import tiny_dataset

    ds = tiny_dataset(tmp_path / "data")
    warn_thin_coverage(ds)
    err = capsys.readouterr().err.splitlines()
    assert len(err) == len(cv.coverage_report(ds)["warnings"]) >= 1
    assert all(line.startswith("gemsmpc train: warning: ") and "thin" in line for line in err)
