"""`gemsmpc learning-curve` on a tiny tank data set (another system than the engine): the
file, the fixed test split, resuming, the figure, bad input; the scores' formulas."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
from gemsmpc.cli import main

TANK_FILE = Path(__file__).resolve().parent / "plants" / "tank.toml"
SIZES, SEEDS = (300, 1200), (0, 1)
FAST = ["--epochs-fhat", "2", "--epochs-uncertainty", "2", "--score-samples", "8",
        "--no-progress"]


def _run(argv: list[str]) -> tuple[int, str]:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(argv)
    return rc, buf.getvalue()


def _curve(data: Path, out: Path, sizes=SIZES, seeds=SEEDS, extra=()) -> list[str]:
    return ["learning-curve", "--system", str(TANK_FILE), "--data", str(data),
            "--sizes", ",".join(map(str, sizes)), "--seeds", ",".join(map(str, seeds)),
            "--out", str(out), *FAST, *extra]


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("lc") / "data"
    rc, _ = _run(["data", "--system", str(TANK_FILE), "--cycles", "1500", "--seed", "3",
                  "--out", str(d), "--no-plots", "--no-progress"])
    assert rc == 0
    return d


@pytest.fixture(scope="module")
def curve(data, tmp_path_factory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("lc") / "curve"
    rc, text = _run(_curve(data, out))
    assert rc == 0
    return out, text


@pytest.mark.pipeline
def test_file_structure_and_the_fixed_test_split(data, curve):
    out, text = curve
    doc = json.loads((out / "learning_curve.json").read_text())
    meta = json.loads((data / "metadata.json").read_text())
    assert doc["format"] == "gemsmpc.learning_curve"
    s = doc["settings"]
    assert s["dataset"] == {"file_sha256": meta["file_sha256"],
                            "data_sha256": meta["data_sha256"]}
    assert s["system"]["name"] == "tank" and s["uncertainty"] == "energy"
    assert s["prediction"]["epochs"] == 2 and s["uncertainty_config"]["epochs"] == 2
    assert doc["dataset"]["n_train_records"] == 1200 and doc["test"]["n_records"] == 300
    assert [(p["size"], p["seed"]) for p in doc["points"]] == [
        (n, k) for n in SIZES for k in SEEDS]
    for p in doc["points"]:
        assert p["test_digest"] == doc["test"]["digest"]  # the same test records every size
        assert p["n_test_used"] == doc["test"]["n_used"]
        assert p["n_train_used"] <= p["size"]
        assert set(p["fhat_mse"]["physical"]) == set(p["fhat_mse"]["normalised"]) == {
            "level", "T"}
        for model in ("uncertainty", "gaussian"):
            r = p[model]
            assert set(r["crps"]) == {"level"}  # the tank's one residual state
            assert r["energy_score"] > 0 and np.isfinite(r["energy_score"])
            # one residual state: the energy score is the CRPS (normalised)
            assert r["energy_score"] == pytest.approx(r["crps_normalised"]["level"])
            assert r["crps"]["level"] == pytest.approx(
                r["crps_normalised"]["level"] * doc["test"]["scale"]["level"])
    # the seeds differ (different training streams)
    a, b = doc["points"][:2]
    assert a["fhat_mse"]["physical"] != b["fhat_mse"]["physical"]
    assert "ES energy" in text


@pytest.mark.pipeline
def test_figure_exists(curve):
    from matplotlib.image import imread

    img = imread(curve[0] / "learning_curve.png")
    assert img.shape[0] > 200 and img.shape[1] > 600


@pytest.mark.pipeline
def test_resume_skips_finished_points_and_adds_new_ones(data, curve, tmp_path):
    import shutil

    out = tmp_path / "curve"
    shutil.copytree(curve[0], out)
    before = (out / "learning_curve.json").read_text()
    rc, text = _run(_curve(data, out))
    assert rc == 0 and "resuming: 4 point(s)" in text
    assert (out / "learning_curve.json").read_text() == before  # nothing retrained
    rc, text = _run(_curve(data, out, sizes=(300, 600), seeds=(1,)))
    assert rc == 0 and "resuming: 1 point(s)" in text
    doc = json.loads((out / "learning_curve.json").read_text())
    old = json.loads(before)["points"]
    assert [(p["size"], p["seed"]) for p in doc["points"]] == [
        (300, 0), (300, 1), (600, 1), (1200, 0), (1200, 1)]
    assert [p for p in doc["points"] if p["size"] != 600] == old


@pytest.mark.pipeline
def test_other_settings_are_refused(data, curve, tmp_path, capsys):
    import shutil

    out = tmp_path / "curve"
    shutil.copytree(curve[0], out)
    argv = _curve(data, out, sizes=(300,), seeds=(0,))
    argv[argv.index("--epochs-fhat") + 1] = "3"
    rc, _ = _run(argv)
    assert rc == 2
    err = capsys.readouterr().err
    assert "other settings" in err and "prediction" in err and len(err.strip().splitlines()) == 1


@pytest.mark.pipeline
def test_size_beyond_the_training_split_is_refused(data, tmp_path, capsys):
    rc, _ = _run(_curve(data, tmp_path / "o", sizes=(300, 5000), seeds=(0,)))
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert "5000" in err and "only 1200 records" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o" / "learning_curve.json").exists()


def test_missing_data_dir(tmp_path, capsys):
    rc, _ = _run(_curve(tmp_path / "missing", tmp_path / "o"))
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert "does not exist" in err and len(err.splitlines()) == 1


@pytest.mark.parametrize(("flag", "value", "message"), [
    ("--sizes", "0,abc", "must be"),
    ("--sizes", "0", ">= 1"),
    ("--sizes", "300,300", "duplicate"),
    ("--sizes", "300,", "comma-separated"),
    ("--seeds", "-1", ">= 0"),
    ("--seeds", "1,1", "duplicate"),
])
def test_bad_sizes_and_seeds(tmp_path, capsys, flag, value, message):
    argv = _curve(tmp_path, tmp_path / "o")
    argv[argv.index(flag) + 1] = value
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_prefix_keeps_the_first_records_and_the_whole_test_split():
    from types import SimpleNamespace

    from gemsmpc.models.learning_curve import prefix_mask

    ds = SimpleNamespace(is_train=np.array([True] * 8 + [False] * 2))
    m = prefix_mask(ds, 3)
    assert m.tolist() == [True] * 3 + [False] * 5 + [True] * 2
    assert np.all(prefix_mask(ds, 5) >= m)  # nested
    with pytest.raises(ValueError, match="has 8 records"):
        prefix_mask(ds, 9)


def test_scores_of_a_gaussian_law_match_the_closed_form():
    """CRPS of N(μ, σ²) at y: σ (z (2Φ(z) − 1) + 2φ(z) − 1/√π), z = (y − μ)/σ; f̂ MSE."""
    from types import SimpleNamespace

    from gemsmpc.models.scores import TestRecords, fhat_mse, residual_scores
    from scipy.stats import norm

    rng = np.random.default_rng(0)
    n, sigma = 400, np.array([0.5, 2.0])
    x = rng.normal(size=(n, 3))
    x_next = x.copy()
    x_next[:, :2] += rng.normal(size=(n, 2)) * sigma
    pred = SimpleNamespace(predict=lambda x, u: x)
    model = SimpleNamespace(generate=lambda xs, r: r.standard_normal((len(xs), 2)) * sigma)
    t = TestRecords(x, np.zeros((n, 1)), x_next, np.array([1.0, 2.0, 1.0]), "d", n)
    got = residual_scores(model, pred, t, (0, 1), ["a", "b"], 400, seed=1)
    y = x_next[:, :2] - x[:, :2]
    z = y / sigma
    want = (sigma * (z * (2 * norm.cdf(z) - 1) + 2 * norm.pdf(z) - 1 / np.sqrt(np.pi))).mean(0)
    assert [got["crps"]["a"], got["crps"]["b"]] == pytest.approx(want.tolist(), rel=0.02)
    assert got["crps_normalised"]["b"] == pytest.approx(got["crps"]["b"] / 2.0)
    mse = fhat_mse(pred, t, ["a", "b", "c"])
    assert mse["physical"]["c"] == 0.0
    assert mse["normalised"]["b"] == pytest.approx(np.mean(y[:, 1] ** 2) / 4.0)


@pytest.mark.pipeline
def test_closed_loop_runs_add_the_room_and_the_fidelity_per_point(tmp_path):
    """--closed-loop-runs on the virtual engine (a true residual law): each point gets the
    truth ceiling on its f̂, the fidelity against the true law and a paired study whose
    summary gives PC-/GEM-SMPC's share of the room; resuming reuses every part."""
    data = tmp_path / "engine"
    rc, _ = _run(["data", "--cycles", "2000", "--seed", "3", "--out", str(data), "--no-plots",
                  "--no-progress"])
    assert rc == 0
    out = tmp_path / "cl"
    extra = ["--closed-loop-runs", "2", "--closed-loop-cycles", "6", "--eval-samples", "200",
             "--truth-states", "500", "--workers", "1"]

    def curve() -> tuple[int, str]:
        return _run(["learning-curve", "--data", str(data), "--sizes", "1200", "--seeds", "0",
                     "--out", str(out), *FAST, *extra])

    rc, text = curve()
    assert rc == 0
    doc = json.loads((out / "learning_curve.json").read_text())
    assert doc["settings"]["closed_loop"] == {"runs": 2, "cycles": 6, "eval_samples": 200}
    (p,) = doc["points"]
    point = out / "points" / "n1200-seed0"
    assert (point / "models" / "variants" / "truth" / "models.json").is_file()
    summary = json.loads((point / "study" / "summary.json").read_text())
    assert list(summary["controllers"]) == ["nmpc", "pc", "gem", "pc-truth", "gem-truth"]
    assert summary["study"]["settings"]["cycles"] == 6
    cl = p["closed_loop"]
    assert cl["runs"] == 2 and set(cl["share"]) == {"pc", "gem"}
    metric = next(iter(cl["room"]))
    assert metric == "ca50_variance" and cl["room"][metric] == summary["room"][metric]
    assert cl["share"]["pc"][metric] == summary["gain_realised"]["pc"][metric]
    assert "share of the ca50_variance room: pc" in text
    # the evaluation against the engine's true law: the visit-weighted energy distance
    assert set(p["fidelity"]["visit_weighted_energy"]) >= {"energy", "truth-ceiling"}
    png = out / "learning_curve.png"
    assert png.stat().st_size > 0
    # resumed with the same settings: nothing is recomputed
    mtimes = {f: f.stat().st_mtime_ns for f in point.rglob("*") if f.is_file()}
    rc, text = curve()
    assert rc == 0 and "resuming: 1 point(s)" in text
    assert mtimes == {f: f.stat().st_mtime_ns for f in point.rglob("*") if f.is_file()}


def test_closed_loop_runs_need_a_true_law(tmp_path, capsys):
    """A plant without a true residual law (tests/plants/reactor.toml): one line, before the
    data is read or anything trained."""
    reactor = Path(__file__).resolve().parent / "plants" / "reactor.toml"
    rc = main(["learning-curve", "--system", str(reactor), "--data", str(tmp_path / "none"),
               "--sizes", "100", "--closed-loop-runs", "2", "--out", str(tmp_path / "o")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "--closed-loop-runs: system" in err and "has no true residual law" in err
    assert not (tmp_path / "o").exists()
