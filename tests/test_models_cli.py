"""`gemsmpc train` end to end on a small data set: files, figures, summary, errors."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
from gemsmpc.cli import main
from gemsmpc.models import load_models
from gemsmpc.report.model_figures import (
    CONDITIONAL_NAME,
    FIDELITY_GRID_NAME,
    GRID_NAME,
    HISTORY_NAME,
    MARGINAL_HIST_NAME,
    MARGINAL_SCATTER_NAME,
    VISIT_ENERGY_NAME,
)
from matplotlib.image import imread
from models_fixtures import write_tiny_dataset

# an end-to-end job of the command line: run once, not in the test command's second pass
# with other kernel sets (`-m "not pipeline"`: its exact assertions are same-path ones,
# resume and file round trips; the numerics it drives are tested across kernels elsewhere)
pytestmark = pytest.mark.pipeline

PNGS = (MARGINAL_SCATTER_NAME, MARGINAL_HIST_NAME, CONDITIONAL_NAME, GRID_NAME, HISTORY_NAME,
        FIDELITY_GRID_NAME, VISIT_ENERGY_NAME)


def _run(argv: list[str]) -> tuple[int, str]:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(argv)
    return rc, buf.getvalue()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> tuple[Path, Path, str]:
    base = tmp_path_factory.mktemp("cli_train")
    data = write_tiny_dataset(base / "data")
    out = base / "models"
    rc, text = _run(["train", "--data", str(data), "--out", str(out), "--seed", "4",
                     "--epochs-fhat", "2", "--epochs-wae", "1", "--eval-samples", "400",
                     "--decoder-activation", "softplus", "--no-progress"])
    assert rc == 0
    return data, out, text


def test_writes_models_evaluation_and_figures(run_dir):
    data, out, text = run_dir
    m = load_models(out)
    assert m.info["seed"] == 4
    assert m.uncertainty.decoder.activations[:3] == ("softplus",) * 3
    assert m.uncertainty.config.epochs == 1 and m.prediction.config.epochs == 2
    meta = json.loads((data / "metadata.json").read_text())
    assert m.info["data"]["sha256"] == meta["file_sha256"]
    ev = json.loads((out / "evaluation.json").read_text())
    assert ev["config"]["n_samples"] == 400
    assert [c["state"] for c in ev["conditional"]][:2] == [[7.0, 3.0], [2.0, 2.2]]
    assert "energy" in ev["done_criterion"]  # the default uncertainty type
    assert ev["timings"]["total_s"] > 0
    doc = json.loads((out / "models.json").read_text())
    assert doc["metrics"]["evaluation"]["file"] == "evaluation.json"
    assert "prediction_noise_floor_rmse" in doc["metrics"]
    for name in PNGS:
        img = imread(out / name)
        assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 400
    assert "done criterion" in text and "timings:" in text
    assert np.all(np.isfinite(m.uncertainty.sample(np.array([7.0, 3.0]), 10, seed=0)))


def test_encoder_input_and_latent_mmd_flags(run_dir, tmp_path):
    data, _, _ = run_dir
    rc, _ = _run(["train", "--data", str(data), "--out", str(tmp_path / "m"), "--epochs-fhat",
                  "1", "--epochs-wae", "1", "--eval-samples", "200", "--encoder-input", "yx",
                  "--latent-mmd", "joint", "--no-plots", "--no-progress"])
    assert rc == 0
    m = load_models(tmp_path / "m")
    assert m.uncertainty.encoder.n_in == 4
    assert m.uncertainty.config.latent_mmd == "joint"
    assert not (tmp_path / "m" / MARGINAL_SCATTER_NAME).exists()


def test_errors(tmp_path, capsys):
    rc = main(["train", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "o"),
               "--no-progress"])
    assert rc == 2
    assert "error" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train", "--data", str(tmp_path), "--decoder-activation", "gelu"])
    with pytest.raises(SystemExit):
        main(["train", "--data", str(tmp_path), "--epochs-wae", "0"])


def test_bad_variants_are_refused_before_the_data_is_read(tmp_path, capsys):
    for text, msg in (("vae", "unknown uncertainty type 'vae'"),
                      ("energy", "is the main uncertainty model")):
        rc = main(["train", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "o"),
                   "--variants", text, "--no-progress"])
        assert rc == 2
        err = capsys.readouterr().err
        assert msg in err and "missing" not in err
    assert not (tmp_path / "o").exists()
