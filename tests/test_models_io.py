"""Model files: round trip, and a clear ModelFileError for every corruption or mismatch."""

from __future__ import annotations

import hashlib
import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from gemsmpc.models import FORMAT_VERSION, ModelFileError, load_models, save_models, train_models
from gemsmpc.models.io import JSON_NAME, WEIGHTS_NAME
from models_fixtures import fast_config, tiny_dataset


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    base = tmp_path_factory.mktemp("models_io")
    ds = tiny_dataset(base / "data")
    m = train_models(ds, fast_config(seed=2))
    save_models(m, base / "m")
    return m, base / "m", ds


@pytest.fixture
def copy(saved, tmp_path) -> Path:
    dst = tmp_path / "m"
    shutil.copytree(saved[1], dst)
    return dst


def _doc(d: Path) -> dict:
    return json.loads((d / JSON_NAME).read_text())


def _write_doc(d: Path, doc: dict) -> None:
    (d / JSON_NAME).write_text(json.dumps(doc))


def _arrays(d: Path) -> dict[str, np.ndarray]:
    with np.load(d / WEIGHTS_NAME) as z:
        return {k: z[k] for k in z.files}


def _write_arrays(d: Path, arrays: dict) -> None:
    """Rewrite weights.npz and re-sign it in models.json (so only the content is wrong)."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    data = buf.getvalue()
    (d / WEIGHTS_NAME).write_bytes(data)
    doc = _doc(d)
    doc["weights"]["sha256"] = hashlib.sha256(data).hexdigest()
    _write_doc(d, doc)


def test_round_trip(saved):
    m, d, ds = saved
    doc = _doc(d)
    assert doc["format"] == "gemsmpc-models" and doc["format_version"] == FORMAT_VERSION
    assert doc["seed"] == 2
    assert doc["data"]["sha256"] == ds.metadata["file_sha256"]
    assert doc["networks"]["decoder"]["activations"] == ["silu"] * 3 + ["identity"]
    assert doc["wae"]["config"]["mmd_weight"] == 2.5
    assert all(a.dtype == np.float64 for a in _arrays(d).values())
    m2 = load_models(d)
    assert m2.normalisation == m.normalisation
    x, u = ds.x[:50], ds.u[:50]
    np.testing.assert_array_equal(m2.prediction.predict(x, u), m.prediction.predict(x, u))
    xs = np.array([7.0, 3.0])
    np.testing.assert_array_equal(m2.uncertainty.sample(xs, 100, seed=4),
                                  m.uncertainty.sample(xs, 100, seed=4))
    # Bitwise: the file stores (a, B, C) exactly and both models hold them in C order, so
    # sampling runs the same numpy/BLAS path on the same numbers. (The fit's B was once a
    # transposed view: the two layouts took different BLAS kernels, one ulp apart on AVX2.)
    for k in ("a", "B", "C"):
        p, p2 = getattr(m.gaussian.params, k), getattr(m2.gaussian.params, k)
        np.testing.assert_array_equal(p2, p)
        assert p.flags.c_contiguous and p2.flags.c_contiguous, k
    np.testing.assert_array_equal(m2.gaussian.sample(xs, 100, seed=4),
                                  m.gaussian.sample(xs, 100, seed=4))
    assert m2.uncertainty.config == m.uncertainty.config
    assert m2.prediction.config == m.prediction.config
    assert m2.info["training"]["prediction_history"] == m.info["training"]["prediction_history"]
    # saving a loaded set again gives the same weights file
    save_models(m2, d.parent / "again")
    assert (d.parent / "again" / WEIGHTS_NAME).read_bytes() == (d / WEIGHTS_NAME).read_bytes()
    assert not list(d.glob(".*tmp*"))


def test_missing_directory_and_files(tmp_path, copy):
    with pytest.raises(ModelFileError, match="does not exist"):
        load_models(tmp_path / "nope")
    (copy / WEIGHTS_NAME).unlink()
    with pytest.raises(ModelFileError, match="weights.npz missing"):
        load_models(copy)
    (copy / JSON_NAME).unlink()
    with pytest.raises(ModelFileError, match="models.json missing"):
        load_models(copy)


def test_error_is_a_value_error():
    assert issubclass(ModelFileError, ValueError)


def test_invalid_json(copy):
    (copy / JSON_NAME).write_text('{"format": "gemsmpc-models", ')
    with pytest.raises(ModelFileError, match="not valid JSON"):
        load_models(copy)


def test_wrong_format_and_version(copy):
    doc = _doc(copy)
    _write_doc(copy, {**doc, "format": "something-else"})
    with pytest.raises(ModelFileError, match="not a 'gemsmpc-models' file"):
        load_models(copy)
    _write_doc(copy, {**doc, "format_version": FORMAT_VERSION + 1})
    with pytest.raises(ModelFileError, match=f"format_version {FORMAT_VERSION + 1} not supported"):
        load_models(copy)


def test_weights_not_matching_json(copy, saved):
    data = bytearray((copy / WEIGHTS_NAME).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (copy / WEIGHTS_NAME).write_bytes(bytes(data))
    with pytest.raises(ModelFileError, match="SHA-256 differs"):
        load_models(copy)


def test_truncated_weights_even_if_signed(copy):
    data = (copy / WEIGHTS_NAME).read_bytes()[:500]
    (copy / WEIGHTS_NAME).write_bytes(data)
    doc = _doc(copy)
    doc["weights"]["sha256"] = hashlib.sha256(data).hexdigest()
    _write_doc(copy, doc)
    with pytest.raises(ModelFileError, match="cannot be read"):
        load_models(copy)


def test_missing_array(copy):
    full = _arrays(copy)
    a = dict(full)
    del a["decoder.3.bias"]
    _write_arrays(copy, a)
    with pytest.raises(ModelFileError, match="missing array 'decoder.3.bias'"):
        load_models(copy)
    a = dict(full)
    del a["gaussian.C"]
    _write_arrays(copy, a)
    with pytest.raises(ModelFileError, match="gaussian.C"):
        load_models(copy)


def test_extra_array(copy):
    _write_arrays(copy, {**_arrays(copy), "decoder.9.weight": np.ones((2, 2))})
    with pytest.raises(ModelFileError, match="unexpected arrays"):
        load_models(copy)


def test_shape_mismatch(copy):
    a = _arrays(copy)
    a["prediction.0.weight"] = a["prediction.0.weight"][:, :5]
    _write_arrays(copy, a)
    with pytest.raises(ModelFileError, match=r"prediction.0.weight has shape \(16, 5\)"):
        load_models(copy)


def test_architecture_mismatch(copy):
    doc = _doc(copy)
    doc["networks"]["decoder"]["sizes"] = [4, 30, 30, 2]
    doc["networks"]["decoder"]["activations"] = ["tanh", "tanh", "identity"]
    _write_doc(copy, doc)
    with pytest.raises(ModelFileError, match="decoder"):
        load_models(copy)


def test_activation_mismatch(copy):
    doc = _doc(copy)
    doc["networks"]["decoder"]["activations"][0] = "gelu"
    _write_doc(copy, doc)
    with pytest.raises(ModelFileError, match="activation 'gelu'"):
        load_models(copy)


def test_non_finite_weights(copy):
    a = _arrays(copy)
    a["encoder.1.weight"][0, 0] = np.nan
    _write_arrays(copy, a)
    with pytest.raises(ModelFileError, match="encoder.1.weight has non-finite"):
        load_models(copy)


def test_wrong_dtype(copy):
    a = _arrays(copy)
    a["gaussian.a"] = a["gaussian.a"].astype(np.float32)
    _write_arrays(copy, a)
    with pytest.raises(ModelFileError, match="float32"):
        load_models(copy)


def test_bad_normalisation(copy):
    doc = _doc(copy)
    doc["normalisation"]["x_std"][1] = 0.0
    _write_doc(copy, doc)
    with pytest.raises(ModelFileError, match="x_std"):
        load_models(copy)
    doc["normalisation"].pop("x_std")
    _write_doc(copy, doc)
    with pytest.raises(ModelFileError, match="missing key 'x_std'"):
        load_models(copy)


def test_config_mismatch(copy):
    doc = _doc(copy)
    doc["wae"]["config"]["encoder_conditioning"] = True  # encoder has 2 inputs
    _write_doc(copy, doc)
    with pytest.raises(ModelFileError, match="encoder must map R\\^4"):
        load_models(copy)
    doc["wae"]["config"] = {"bogus": 1}
    _write_doc(copy, doc)
    with pytest.raises(ModelFileError, match="inconsistent"):
        load_models(copy)


def test_missing_section(copy):
    doc = _doc(copy)
    del doc["networks"]
    _write_doc(copy, doc)
    with pytest.raises(ModelFileError, match="missing 'networks'"):
        load_models(copy)
