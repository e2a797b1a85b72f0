"""Versioned model files: ``models.json`` (metadata) + ``weights.npz`` (all tensors, float64).

Format ``gemsmpc-models``, version 2 (version 1 files still load, see below):

- ``models.json``: ``format``, ``format_version``, ``gemsmpc_version``, ``created``,
  ``seed``, ``data`` (SHA-256 of the data set's parquet file, record counts, data metadata),
  ``normalisation`` (x/u means and stds, physical units), ``uncertainty`` (``type``: the
  registered uncertainty-model type, :mod:`gemsmpc.models.uncertainty`; its label and the
  OCP decoder's layout), ``networks`` (``prediction`` and the uncertainty model's networks,
  e.g. ``decoder`` and for a WAE ``encoder``: layer sizes and activations), the uncertainty
  type's own section (``energy`` / ``wae`` / ``truth``: its config; the residual scaling
  lives in the weights), ``prediction`` (config), ``gaussian`` (description), ``training``
  (histories, timings), ``metrics``, and ``weights`` (file name and its SHA-256).
- ``weights.npz`` (no pickles): ``{net}.{i}.weight`` (out, in), ``{net}.{i}.bias`` (out,)
  for every network; the uncertainty type's arrays (``{section}.residual_mean``,
  ``{section}.residual_std``, normalised state units); ``gaussian.a`` (2,), ``gaussian.B``
  (2, 2), ``gaussian.C`` (2, 2) (physical units).

Version 1 (before the uncertainty types) is version 2 with a WAE and without the
``uncertainty`` section; it loads as type ``wae-paper`` (marginal latent MMD) or ``wae``
(joint), read from its WAE config. Any other version is refused with an error naming it.

Both files are written atomically (temporary file in the same directory, fsync,
``os.replace``), weights first; the JSON records the weights' SHA-256, so a JSON that does
not belong to the weights next to it is detected on load.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import io
import json
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from gemsmpc.models.bundle import Models
from gemsmpc.models.gaussian import GaussianParameters, GaussianResidualModel
from gemsmpc.models.networks import F64, MlpSpec
from gemsmpc.models.normalisation import Normalisation
from gemsmpc.models.prediction import PredictionConfig, PredictionModel
from gemsmpc.models.uncertainty import (
    OCP_DECODER_INPUT,
    OCP_DECODER_OUTPUT,
    UncertaintyType,
    get_type,
    kinds,
)

FORMAT = "gemsmpc-models"
FORMAT_VERSION = 2
#: Older versions that still load (version 1: a WAE without the ``uncertainty`` section).
LEGACY_VERSIONS = (1,)
JSON_NAME = "models.json"
WEIGHTS_NAME = "weights.npz"
# Keys save_models derives from the models themselves (not copied from Models.info), and
# the sections of every registered uncertainty type (:func:`generated_keys`).
GENERATED = frozenset({
    "format", "format_version", "gemsmpc_version", "created", "seed", "data", "normalisation",
    "networks", "prediction", "uncertainty", "gaussian", "weights",
})


def generated_keys() -> frozenset[str]:
    """:data:`GENERATED` and every registered uncertainty type's JSON sections."""
    return GENERATED | {sec for k in kinds() for sec in get_type(k).sections}


class ModelFileError(ValueError):
    """A model directory is missing, corrupt or inconsistent (the message names the problem)."""


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def _net_arrays(name: str, spec: MlpSpec) -> dict[str, F64]:
    out: dict[str, F64] = {}
    for i, (w, b) in enumerate(zip(spec.weights, spec.biases, strict=True)):
        out[f"{name}.{i}.weight"] = np.asarray(w, dtype=np.float64)
        out[f"{name}.{i}.bias"] = np.asarray(b, dtype=np.float64)
    return out


def save_models(models: Models, out_dir: str | os.PathLike[str]) -> Path:
    """Write ``models.json`` and ``weights.npz`` into ``out_dir`` (created if needed).

    Returns the path of ``models.json``.
    """
    from gemsmpc import __version__

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    unc = models.uncertainty
    utype = get_type(unc.kind)
    parts = utype.to_file(unc)
    nets = {"prediction": models.prediction.net, **parts.networks}
    gp = models.gaussian.params
    arrays: dict[str, F64] = {}
    for name, spec in nets.items():
        arrays.update(_net_arrays(name, spec))
    arrays.update(parts.arrays)
    arrays["gaussian.a"] = gp.a
    arrays["gaussian.B"] = gp.B
    arrays["gaussian.C"] = gp.C
    buf = io.BytesIO()
    np.savez(buf, **{k: np.ascontiguousarray(v, dtype=np.float64) for k, v in arrays.items()})
    wbytes = buf.getvalue()
    info = dict(models.info)
    doc: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "gemsmpc_version": __version__,
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "seed": info.pop("seed", None),
        "data": info.pop("data", {}),
        "normalisation": models.normalisation.to_dict(),
        "uncertainty": {
            "type": utype.name,
            "label": utype.label,
            "bench_only": utype.bench_only,
            "ocp_decoder_input": OCP_DECODER_INPUT,
            "ocp_decoder_output": OCP_DECODER_OUTPUT,
            "networks": list(parts.networks),
        },
        "networks": {
            name: {"sizes": spec.sizes, "activations": list(spec.activations)}
            for name, spec in nets.items()
        },
        "prediction": {
            "config": models.prediction.config.to_dict(),
            "input": "[x_n (3), u_n (3)]",
            "output": "x_{k+1,n} (3)",
        },
        **parts.sections,
        "gaussian": {
            "model": "y = a + B x_c + C w, physical units, x_c = (CA50_k, IMEP_k)",
            "fit": "OLS for (a, B); C = chol(cov of OLS residuals, denominator n - 3)",
        },
        "weights": {"file": WEIGHTS_NAME, "sha256": _sha256(wbytes)},
    }
    # Provenance (training histories, metrics, ...) never overrides the generated keys.
    generated = generated_keys()
    doc.update({k: v for k, v in info.items() if k not in doc and k not in generated})
    jbytes = (json.dumps(_jsonable(doc), indent=2, allow_nan=False) + "\n").encode()
    _atomic_write(out / WEIGHTS_NAME, wbytes)
    _atomic_write(out / JSON_NAME, jbytes)
    return out / JSON_NAME


def _require(d: Any, key: str, where: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise ModelFileError(f"{JSON_NAME}: missing {where}{key!r}")
    return d[key]


def _load_net(name: str, desc: Any, arrays: dict[str, F64]) -> MlpSpec:
    sizes = _require(desc, "sizes", f"networks.{name}.")
    acts = _require(desc, "activations", f"networks.{name}.")
    if (
        not isinstance(sizes, list)
        or not isinstance(acts, list)
        or len(sizes) < 2
        or len(acts) != len(sizes) - 1
    ):
        raise ModelFileError(f"{JSON_NAME}: networks.{name} has inconsistent sizes/activations")
    ws, bs = [], []
    for i in range(len(acts)):
        for part, shape in (("weight", (sizes[i + 1], sizes[i])), ("bias", (sizes[i + 1],))):
            key = f"{name}.{i}.{part}"
            if key not in arrays:
                raise ModelFileError(f"{WEIGHTS_NAME}: missing array {key!r}")
            a = arrays[key]
            if a.shape != tuple(shape):
                raise ModelFileError(
                    f"{WEIGHTS_NAME}: {key} has shape {a.shape}, {JSON_NAME} says {tuple(shape)}"
                )
            (ws if part == "weight" else bs).append(a)
    try:
        return MlpSpec(tuple(ws), tuple(bs), tuple(acts))
    except ValueError as exc:
        raise ModelFileError(f"network {name!r}: {exc}") from None


def load_models(model_dir: str | os.PathLike[str]) -> Models:
    """Load and validate a model directory written by :func:`save_models`.

    # Errors
    :class:`ModelFileError` (a ValueError) naming the problem: missing directory or file,
    invalid JSON, wrong format or version, weights not matching the JSON's SHA-256, missing
    or extra arrays, wrong shapes, non-finite values, inconsistent configuration.
    """
    d = Path(model_dir)
    if not d.is_dir():
        raise ModelFileError(f"model directory {str(d)!r} does not exist")
    jpath, wpath = d / JSON_NAME, d / WEIGHTS_NAME
    if not jpath.is_file():
        raise ModelFileError(f"{JSON_NAME} missing in {str(d)!r}")
    try:
        doc = json.loads(jpath.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFileError(f"{JSON_NAME} is not valid JSON: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ModelFileError(f"{JSON_NAME}: not a {FORMAT!r} file")
    version = doc.get("format_version")
    if version != FORMAT_VERSION and version not in LEGACY_VERSIONS:
        raise ModelFileError(
            f"{JSON_NAME}: format_version {version!r} not supported (expected {FORMAT_VERSION}"
            f"; version {', '.join(map(str, LEGACY_VERSIONS))} files also load)"
        )
    utype = _uncertainty_type(doc, version)
    if not wpath.is_file():
        raise ModelFileError(f"{WEIGHTS_NAME} missing in {str(d)!r}")
    wbytes = wpath.read_bytes()
    expected_sha = _require(_require(doc, "weights", ""), "sha256", "weights.")
    if _sha256(wbytes) != expected_sha:
        raise ModelFileError(
            f"{WEIGHTS_NAME} does not match {JSON_NAME} (SHA-256 differs): corrupt or mixed files"
        )
    try:
        with np.load(io.BytesIO(wbytes), allow_pickle=False) as npz:
            arrays = {k: np.asarray(npz[k]) for k in npz.files}
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
        raise ModelFileError(f"{WEIGHTS_NAME} cannot be read: {exc}") from None
    for k, a in arrays.items():
        if a.dtype != np.float64:
            raise ModelFileError(f"{WEIGHTS_NAME}: {k} has dtype {a.dtype}, expected float64")
        if not np.all(np.isfinite(a)):
            raise ModelFileError(f"{WEIGHTS_NAME}: {k} has non-finite values")
    nets_desc = _require(doc, "networks", "")
    net_names = ("prediction", *utype.network_names)
    specs = {name: _load_net(name, _require(nets_desc, name, "networks."), arrays)
             for name in net_names}
    extra_nets = sorted(set(nets_desc) - set(net_names)) if isinstance(nets_desc, dict) else []
    if extra_nets:
        raise ModelFileError(f"{JSON_NAME}: networks {extra_nets} do not belong to uncertainty "
                             f"type {utype.name!r}")
    fixed = {**utype.array_shapes(doc), "gaussian.a": (2,), "gaussian.B": (2, 2),
             "gaussian.C": (2, 2)}
    for key, shape in fixed.items():
        if key not in arrays:
            raise ModelFileError(f"{WEIGHTS_NAME}: missing array {key!r}")
        if arrays[key].shape != shape:
            raise ModelFileError(
                f"{WEIGHTS_NAME}: {key} has shape {arrays[key].shape}, expected {shape}"
            )
    expected_keys = set(fixed) | {
        f"{n}.{i}.{p}" for n in net_names for i in range(len(specs[n].weights))
        for p in ("weight", "bias")
    }
    extra = sorted(set(arrays) - expected_keys)
    if extra:
        raise ModelFileError(f"{WEIGHTS_NAME}: unexpected arrays {extra}")
    try:
        norm = Normalisation.from_dict(_require(doc, "normalisation", ""))
        pcfg = PredictionConfig.from_dict(
            _require(_require(doc, "prediction", ""), "config", "prediction.")
        )
        prediction = PredictionModel(specs["prediction"], norm, pcfg)
        for sec in utype.sections:
            _require(doc, sec, "")
        unc = utype.from_file(doc, {n: specs[n] for n in utype.network_names}, arrays, norm)
        if unc.kind != utype.name:
            raise ModelFileError(f"{JSON_NAME}: uncertainty.type {utype.name!r} but its "
                                 f"configuration is type {unc.kind!r}")
        gauss = GaussianResidualModel(
            GaussianParameters(arrays["gaussian.a"], arrays["gaussian.B"],
                               arrays["gaussian.C"]),
            norm,
        )
    except ModelFileError:
        raise
    except (ValueError, TypeError) as exc:
        raise ModelFileError(f"{JSON_NAME}/{WEIGHTS_NAME} inconsistent: {exc}") from None
    generated = generated_keys()
    info = {k: v for k, v in doc.items() if k not in generated or k in ("seed", "data")}
    if version != FORMAT_VERSION:
        info["loaded_from_format_version"] = version
    return Models(norm, prediction, unc, gauss, info)


def _uncertainty_type(doc: dict[str, Any], version: Any) -> UncertaintyType:
    """The uncertainty type of a models.json (version 1: a WAE, read from its config)."""
    if version == 1:
        if "uncertainty" in doc:
            raise ModelFileError(f"{JSON_NAME}: format_version 1 file with an 'uncertainty' "
                                 f"section (that is format_version {FORMAT_VERSION})")
        wcfg = doc.get("wae", {}).get("config") if isinstance(doc.get("wae"), dict) else None
        if not isinstance(wcfg, dict):
            raise ModelFileError(f"{JSON_NAME}: format_version 1 file: missing 'wae' section "
                                 f"with its config (version 1 files hold a WAE)")
        mmd = wcfg.get("latent_mmd", "marginal")
        if mmd not in ("marginal", "joint"):
            raise ModelFileError(f"{JSON_NAME}: format_version 1 file: wae.config.latent_mmd "
                                 f"{mmd!r} not understood")
        return get_type("wae" if mmd == "joint" else "wae-paper")
    kind = _require(_require(doc, "uncertainty", ""), "type", "uncertainty.")
    try:
        return get_type(kind)
    except ValueError:
        raise ModelFileError(f"{JSON_NAME}: uncertainty.type {kind!r} unknown; this version "
                             f"knows {list(kinds())}") from None
