"""`gemsmpc bench` end to end on the tiny model set (Rust backend, few states)."""

from __future__ import annotations

import json

import pytest
from gemsmpc.cli import main
from gemsmpc.models import save_models
from gemsmpc.platform import describe
from tinymodels import tiny_models

# an end-to-end job of the command line: run once, not in the test command's second pass
# with other kernel sets (`-m "not pipeline"`: its exact assertions are same-path ones,
# resume and file round trips; the numerics it drives are tested across kernels elsewhere)
pytestmark = pytest.mark.pipeline


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("models")
    save_models(tiny_models(), d)
    return d


def test_bench_quick_writes_the_documented_keys(model_dir, tmp_path, capsys):
    out = tmp_path / "bench.json"
    rc = main(
        [
            "bench",
            "--models",
            str(model_dir),
            "--out",
            str(out),
            "--quick",
            "--states",
            "4",
            "--backends",
            "rust",
        ]
    )
    assert rc == 0
    res = json.loads(out.read_text())
    for name in ("nmpc", "gaussian", "pc", "gem"):
        for start in ("cold", "warm"):
            s = res["solve"][name]["rust"][start]
            for key in ("median_s", "p95_s", "max_s", "iterations_median"):
                assert s[key] >= 0
            assert s["n"] == res["n_states"] == 4
            assert s["median_s"] <= s["p95_s"] <= s["max_s"]
        assert res["ocp_eval_us"][name] > 0
    # do-mpc's multistage controller, timed in the same run on its own backend
    assert set(res["solve"]["multistage"]) == {"do-mpc"}
    for start in ("cold", "warm"):
        s = res["solve"]["multistage"]["do-mpc"][start]
        assert s["n"] == 4 and s["failures"] == 0 and 0 < s["median_s"] <= s["max_s"]
    assert res["construct_s"]["multistage"] > 0
    assert "profile" not in res  # only with --profile (tests/test_bench_profile.py)
    table = capsys.readouterr().out
    assert "median ms" in table and "multistage do-mpc" in table
    # the machine beside the timings
    assert res["platform"]["cpu"] and res["platform"]["versions"]["numpy"]
    assert f"platform: {describe(res['platform'])}" in table


def test_bench_casadi_speedup_key(model_dir, tmp_path):
    out = tmp_path / "bench.json"
    rc = main(
        [
            "bench",
            "--models",
            str(model_dir),
            "--out",
            str(out),
            "--states",
            "2",
            "--controllers",
            "nmpc",
            "--no-ablation",
        ]
    )
    assert rc == 0
    res = json.loads(out.read_text())
    assert set(res["solve"]["nmpc"]) == {"rust", "casadi"}
    assert res["speedup_casadi_over_rust"]["nmpc"] > 0


@pytest.mark.parametrize(
    "args, msg",
    [
        (["--controllers", "lqr"], "controllers"),
        (["--backends", "torch"], "backends"),
        (["--states", "0"], "states"),
    ],
)
def test_bench_bad_arguments(model_dir, tmp_path, capsys, args, msg):
    rc = main(["bench", "--models", str(model_dir), "--out", str(tmp_path / "b.json"), *args])
    assert rc == 2
    assert msg in capsys.readouterr().err


def test_bench_missing_models(tmp_path, capsys):
    rc = main(["bench", "--models", str(tmp_path / "nope"), "--out", str(tmp_path / "b.json")])
    assert rc == 2
    assert "models" in capsys.readouterr().err
