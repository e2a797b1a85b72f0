"""room and gain_realised of the ablation (gemsmpc.experiments.ablation), on synthetic runs
whose answers are known in closed form."""

from __future__ import annotations

import numpy as np
import pytest
from gemsmpc.experiments.ablation import ceiling_rows, room_and_gain
from gemsmpc.experiments.metrics import Trajectories, bootstrap_counts, pooled_variance
from gemsmpc.experiments.summary import _subset

R, K = 30, 40


def _arrays(scale: dict[str, float], noise: dict[str, float]) -> dict:
    rng = np.random.default_rng(4)
    z = rng.standard_normal((R, K)) * 2.0
    ref = np.full(K, 7.0)
    out = {}
    for i, (c, a) in enumerate(scale.items()):
        e = np.random.default_rng(10 + i).standard_normal((R, K)) * noise.get(c, 0.0)
        ca50 = 7.0 + a * z + e
        out[c] = {"runs": list(range(R)),
                  "traj": Trajectories(ca50, np.full((R, K), 2.8), ref, np.full(K, 2.8))}
    return out


def _room_gain(arrays):
    counts = {}

    def counts_for(n):
        return counts.setdefault(n, bootstrap_counts(n, 400, 0))

    return room_and_gain(arrays, _subset, counts_for, 0.95, "ci95")


def test_room_is_nmpc_minus_the_best_ceiling_row_and_gain_its_share():
    arrays = _arrays({"nmpc": 1.0, "pc-truth": 0.8, "gem-truth": 0.9, "pc": 0.9, "gem": 1.0},
                     {"pc": 0.3, "gem": 0.3})
    out = _room_gain(arrays)
    assert out is not None
    v = {c: float(pooled_variance(a["traj"].ca50)[0]) for c, a in arrays.items()}
    room = out["room"]["ca50_variance"]
    assert room["best_ceiling_row"] == "pc-truth"
    assert room["value"] == pytest.approx(v["nmpc"] - v["pc-truth"], rel=1e-12)
    assert room["value"] == pytest.approx(0.36 * v["nmpc"], rel=1e-12)  # scales exactly
    lo, hi = room["ci95"]
    assert lo < room["value"] < hi
    for c in ("pc", "gem", "gem-truth", "pc-truth"):
        g = out["gain_realised"][c]["ca50_variance"]
        assert g["value"] == pytest.approx((v["nmpc"] - v[c]) / room["value"], rel=1e-12)
        if c in ("pc", "gem"):
            assert g["ci95"][0] < g["value"] < g["ci95"][1]
    assert out["gain_realised"]["pc-truth"]["ca50_variance"]["value"] == pytest.approx(1.0)
    assert out["gain_realised"]["gem-truth"]["ca50_variance"]["value"] == pytest.approx(
        (1 - 0.81) / 0.36)
    assert set(out["gain_realised"]["pc"]) == {"ca50_variance", "share_ca50_ge_13"}
    assert out["room"]["ceiling_rows"] == ["pc-truth", "gem-truth"]


def test_no_room_without_nmpc_or_ceiling_rows():
    assert _room_gain(_arrays({"pc": 1.0, "gem": 0.9}, {})) is None
    assert _room_gain(_arrays({"nmpc": 1.0, "pc": 0.9}, {})) is None
    assert ceiling_rows(["nmpc", "gem-truth", "x", "pc"]) == ["gem-truth"]


def test_a_ceiling_worse_than_nmpc_gives_no_gain_ratio():
    out = _room_gain(_arrays({"nmpc": 1.0, "gem-truth": 1.1, "pc": 0.9}, {}))
    assert out["room"]["ca50_variance"]["value"] < 0
    g = out["gain_realised"]["pc"]["ca50_variance"]
    assert np.isnan(g["value"]) and g["replicates_without_room"] == 400


def test_report_ablation_table_and_tradeoff_figure(tmp_path):
    from gemsmpc.report.document import _ablation_table
    from gemsmpc.report.study_figures import plot_tradeoff

    arrays = _arrays({"nmpc": 1.0, "pc-truth": 0.8, "pc": 0.9}, {"pc": 0.3})
    abl = _room_gain(arrays)
    ctrls = {c: {"ca50_variance": 4.0 - i, "rmse_imep": 0.02 * (i + 1),
                 "share_ca50_ge_13": 0.01, "share_ca50_le_2": 0.002,
                 "ci95": {"ca50_variance": [3.5 - i, 4.5 - i], "rmse_imep": [0.01, 0.1]}}
             for i, c in enumerate(arrays)}
    summary = {"controllers": ctrls, **abl}
    t = _ablation_table(summary)
    assert t is not None and t.rows[0][0].startswith("room")
    assert [r[0] for r in t.rows[1:]] == [
        f"share of the room realised: {n}" for n in ("PC-SMPC, truth ceiling", "PC-SMPC")]
    assert _ablation_table({"controllers": ctrls}) is None
    p = plot_tradeoff(summary, tmp_path / "t.png")
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
