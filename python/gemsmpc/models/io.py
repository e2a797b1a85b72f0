"""Versioned model files: ``models.json`` (metadata) + ``weights.npz`` (all tensors, float64).

Format ``gemsmpc-models``, version 2 (version 1 files still load, see below):

- ``models.json``: ``format``, ``format_version``, ``gemsmpc_version``, ``created``,
  ``system`` (the System the models were trained for: ``name``, ``version``, ``digest``,
  ``source`` (the file it was read from, informative) and ``definition``, its ``to_dict()``;
  a file without it holds the virtual engine's models), ``seed``, ``data`` (SHA-256 of the
  data set's parquet file, record counts, data metadata), ``normalisation`` (x/u means and
  stds, physical units, the residual state indices), ``uncertainty`` (``type``: the
  registered uncertainty-model type, :mod:`gemsmpc.models.uncertainty`; its label and the
  OCP decoder's layout), ``networks`` (``prediction`` and the uncertainty model's networks,
  e.g. ``decoder`` and for a WAE ``encoder``: layer sizes and activations), the uncertainty
  type's own section (``energy`` / ``wae`` / ``truth``: its config; the residual scaling
  lives in the weights), ``prediction`` (config), ``gaussian`` (description), ``training``
  (histories, timings), ``metrics``, and ``weights`` (file name and its SHA-256).
- ``weights.npz`` (no pickles): ``{net}.{i}.weight`` (out, in), ``{net}.{i}.bias`` (out,)
  for every network; the uncertainty type's arrays (``{section}.residual_mean``,
  ``{section}.residual_std``, (n_r,), normalised state units); ``gaussian.a`` (n_r,),
  ``gaussian.B`` (n_r, n_r), ``gaussian.C`` (n_r, n_r) (physical units).

Version 1 (before the uncertainty types) is version 2 with a WAE and without the
``uncertainty`` section; it loads as type ``wae-paper`` (marginal latent MMD) or ``wae``
(joint), read from its WAE config. Any other version is refused with an error naming it.

Both files are written atomically (temporary file in the same directory, fsync,
``os.replace``), weights first; the JSON records the weights' SHA-256, so a JSON that does
not belong to the weights next to it is detected on load.
"""

from __future__ import annotations

import datetime as _dt
import io
import json
import math
import os
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gemsmpc.checks import check_format_version, is_int
from gemsmpc.errors import ModelFileError
from gemsmpc.fileio import atomic_write, jsonable, sha256_bytes, tree_sha256
from gemsmpc.limits import check_memory
from gemsmpc.models.bundle import Models
from gemsmpc.models.gaussian import GaussianParameters, GaussianResidualModel
from gemsmpc.models.networks import F64, MlpSpec
from gemsmpc.models.normalisation import Normalisation, engine_system, resolve_system
from gemsmpc.models.prediction import PredictionConfig, PredictionModel
from gemsmpc.models.uncertainty import (
    UncertaintyType,
    doc_n_r,
    get_type,
    kinds,
    ocp_decoder_input,
    ocp_decoder_output,
)

if TYPE_CHECKING:
    from gemsmpc.system import System

FORMAT = "gemsmpc-models"
FORMAT_VERSION = 2
#: Older versions that still load (version 1: a WAE without the ``uncertainty`` section).
LEGACY_VERSIONS = (1,)
JSON_NAME = "models.json"
#: Subfolder of the variants (:mod:`gemsmpc.models.variants`), one folder per type.
VARIANTS_DIR = "variants"
WEIGHTS_NAME = "weights.npz"
# Keys save_models derives from the models themselves (not copied from Models.info), and
# the sections of every registered uncertainty type (:func:`generated_keys`).
GENERATED = frozenset({
    "format", "format_version", "gemsmpc_version", "created", "seed", "data", "normalisation",
    "networks", "prediction", "uncertainty", "gaussian", "weights", "system",
})


def generated_keys() -> frozenset[str]:
    """:data:`GENERATED` and every registered uncertainty type's JSON sections."""
    return GENERATED | {sec for k in kinds() for sec in get_type(k).sections}


def _net_arrays(name: str, spec: MlpSpec) -> dict[str, F64]:
    out: dict[str, F64] = {}
    for i, (w, b) in enumerate(zip(spec.weights, spec.biases, strict=True)):
        out[f"{name}.{i}.weight"] = np.asarray(w, dtype=np.float64)
        out[f"{name}.{i}.bias"] = np.asarray(b, dtype=np.float64)
    return out


def save_models(models: Models, out_dir: str | os.PathLike[str]) -> Path:
    """Write ``models.json`` and ``weights.npz`` into ``out_dir`` (created if needed), and
    each of ``models.variants`` into ``out_dir/variants/<type>/``.

    Returns the path of ``models.json``.
    """
    from gemsmpc import __version__

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    system = resolve_system(models.system)
    d = system.dims
    res_labels = ", ".join(f"{system.state_labels[i]}_k" for i in d.residual)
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
        "system": system_record(system),
        "seed": info.pop("seed", None),
        "data": info.pop("data", {}),
        "normalisation": models.normalisation.to_dict(system),
        "uncertainty": {
            "type": utype.name,
            "label": utype.label,
            "bench_only": utype.bench_only,
            "ocp_decoder_input": ocp_decoder_input(d.residual),
            "ocp_decoder_output": ocp_decoder_output(system),
            "networks": list(parts.networks),
        },
        "networks": {
            name: {"sizes": spec.sizes, "activations": list(spec.activations)}
            for name, spec in nets.items()
        },
        "prediction": {
            "config": models.prediction.config.to_dict(),
            "input": f"[x_n ({d.n_x}), u_n ({d.n_u})]",
            "output": f"x_{{k+1,n}} ({d.n_x})",
        },
        **parts.sections,
        "gaussian": {
            "model": f"y = a + B x_c + C w, physical units, x_c = ({res_labels})",
            "fit": f"OLS for (a, B); C = chol(cov of OLS residuals, denominator n - "
                   f"{1 + d.n_r})",
        },
        "weights": {"file": WEIGHTS_NAME, "sha256": sha256_bytes(wbytes)},
    }
    # Provenance (training histories, metrics, ...) never overrides the generated keys.
    generated = generated_keys()
    doc.update({k: v for k, v in info.items() if k not in doc and k not in generated})
    jbytes = (json.dumps(jsonable(doc), indent=2, allow_nan=False) + "\n").encode()
    atomic_write(out / WEIGHTS_NAME, wbytes)
    atomic_write(out / JSON_NAME, jbytes)
    for kind, variant in models.variants.items():  # gemsmpc.models.variants
        save_models(variant, out / VARIANTS_DIR / kind)
    return out / JSON_NAME


def _require(d: Any, key: str, where: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise ModelFileError(f"{JSON_NAME}: missing {where}{key!r}")
    return d[key]


def _net_shapes(name: str, desc: Any) -> dict[str, tuple[int, ...]]:
    """The array shapes {key: shape} that `networks.<name>` of models.json declares."""
    sizes = _require(desc, "sizes", f"networks.{name}.")
    acts = _require(desc, "activations", f"networks.{name}.")
    if (
        not isinstance(sizes, list)
        or not isinstance(acts, list)
        or len(sizes) < 2
        or len(acts) != len(sizes) - 1
    ):
        raise ModelFileError(f"{JSON_NAME}: networks.{name} has inconsistent sizes/activations")
    if not all(is_int(n) and n >= 1 for n in sizes):
        raise ModelFileError(
            f"{JSON_NAME}: networks.{name}.sizes must be positive integers, got {sizes!r}"
        )
    out: dict[str, tuple[int, ...]] = {}
    for i in range(len(acts)):
        out[f"{name}.{i}.weight"] = (sizes[i + 1], sizes[i])
        out[f"{name}.{i}.bias"] = (sizes[i + 1],)
    return out


def gaussian_shapes(n_r: int) -> dict[str, tuple[int, ...]]:
    """The Gaussian residual model's arrays (every file); the uncertainty type adds its own."""
    return {"gaussian.a": (n_r,), "gaussian.B": (n_r, n_r), "gaussian.C": (n_r, n_r)}


def system_record(system: System) -> dict[str, Any]:
    """The ``system`` section of models.json."""
    return {"name": system.name, "version": system.version, "digest": system.digest(),
            "source": None if system.source is None else str(system.source),
            "definition": system.to_dict()}


def _system_of(doc: dict[str, Any], model_dir: Path, wanted: Any) -> System:
    """The System of a models.json (its ``system`` section; none: the virtual engine),
    checked against ``wanted`` (None: any) — ModelFileError, one line, otherwise."""
    from gemsmpc.errors import SystemFileError
    from gemsmpc.system import System

    want = None if wanted is None else resolve_system(wanted)
    rec = doc.get("system")
    if rec is None:
        have = engine_system()
    else:
        if not isinstance(rec, dict) or not isinstance(rec.get("definition"), dict):
            raise ModelFileError(f"{JSON_NAME}: 'system' must hold the system's 'definition'")
        src = rec.get("source")
        try:
            have = System.from_dict(rec["definition"],
                                    source=src if isinstance(src, str) else None)
        except SystemFileError as exc:
            raise ModelFileError(f"{JSON_NAME}: system: {exc}") from None
        if rec.get("digest") != have.digest():
            raise ModelFileError(f"{JSON_NAME}: system.digest does not match its definition "
                                 f"(edited or corrupt)")
        eng = engine_system()
        if have == eng:
            have = eng  # the shipped engine (its own source)
        elif want is not None and want == have:
            have = want  # the caller's (its source resolves a relative plant path)
    if want is not None and want != have and want.model_key() == have.model_key():
        # the models serve the wanted system: it differs only in what models do not depend
        # on (its plant class, e.g. noise held per run; weights, horizon, reference)
        return want
    if want is not None and want != have:
        raise ModelFileError(f"{model_dir} holds models of system {have.name!r} (digest "
                             f"{have.digest()[:12]}), not of {want.name!r} (digest "
                             f"{want.digest()[:12]})")
    return have
_F64 = np.dtype("<f8")


_Header = tuple[tuple[int, ...], np.dtype, int, zipfile.ZipInfo]


def _npz_headers(wbytes: bytes) -> dict[str, _Header]:
    """{key: (shape, dtype, header bytes, zip entry)} of every array in weights.npz, read from
    the .npy headers only (nothing is allocated for the data)."""
    from numpy.lib import format as npy

    out = {}
    try:
        with zipfile.ZipFile(io.BytesIO(wbytes)) as zf:
            for info in zf.infolist():
                if not info.filename.endswith(".npy"):
                    raise ModelFileError(
                        f"{WEIGHTS_NAME}: unexpected entry {info.filename!r} (not an array)"
                    )
                with zf.open(info) as fh:
                    version = npy.read_magic(fh)
                    if version == (1, 0):
                        shape, _fortran, dtype = npy.read_array_header_1_0(fh)
                    elif version == (2, 0):
                        shape, _fortran, dtype = npy.read_array_header_2_0(fh)
                    else:
                        raise ModelFileError(
                            f"{WEIGHTS_NAME}: {info.filename} has .npy format version "
                            f"{version}, expected 1.0 or 2.0"
                        )
                    header = fh.tell()
                out[info.filename[: -len(".npy")]] = (tuple(shape), dtype, header, info)
    except ModelFileError:
        raise
    except (ValueError, OSError, zipfile.BadZipFile, EOFError, KeyError) as exc:
        raise ModelFileError(f"{WEIGHTS_NAME} cannot be read: {exc}") from None
    return out


def _check_headers(
    headers: dict[str, _Header],
    expected: dict[str, tuple[int, ...]],
    fixed: set[str],
    total_bytes: int,
) -> None:
    """Names, shapes, dtypes and sizes of weights.npz's arrays against models.json, before
    any array is allocated: a crafted header (shape 1e11) is refused, not allocated."""
    for key, shape in expected.items():
        if key not in headers:
            raise ModelFileError(f"{WEIGHTS_NAME}: missing array {key!r}")
        got, dtype, _, _ = headers[key]
        if got != shape:
            says = "expected" if key in fixed else f"{JSON_NAME} says"
            raise ModelFileError(f"{WEIGHTS_NAME}: {key} has shape {got}, {says} {shape}")
        if dtype != _F64:
            raise ModelFileError(f"{WEIGHTS_NAME}: {key} has dtype {dtype}, expected float64")
    extra = sorted(set(headers) - set(expected))
    if extra:
        raise ModelFileError(f"{WEIGHTS_NAME}: unexpected arrays {extra}")
    stored = 0
    for key, (shape, _, header, info) in headers.items():
        nbytes = 8 * math.prod(shape)
        if info.file_size != header + nbytes:
            raise ModelFileError(
                f"{WEIGHTS_NAME}: {key} holds {info.file_size - header} bytes of data, its "
                f"shape {shape} needs {nbytes}: truncated or corrupt"
            )
        if info.compress_type == zipfile.ZIP_STORED and info.compress_size != info.file_size:
            raise ModelFileError(f"{WEIGHTS_NAME}: {key}: inconsistent sizes in the zip entry")
        stored += info.compress_size
    if stored > total_bytes:
        raise ModelFileError(
            f"{WEIGHTS_NAME}: its entries claim {stored} bytes, the file has {total_bytes}: "
            "truncated or corrupt"
        )
    need = sum(8 * math.prod(h[0]) for h in headers.values())
    check_memory(need, f"the arrays of {WEIGHTS_NAME}")


def _load_net(name: str, desc: Any, arrays: dict[str, F64]) -> MlpSpec:
    acts = _require(desc, "activations", f"networks.{name}.")
    shapes = _net_shapes(name, desc)
    ws, bs = [], []
    for i in range(len(acts)):
        for part in ("weight", "bias"):
            key = f"{name}.{i}.{part}"
            if key not in arrays:
                raise ModelFileError(f"{WEIGHTS_NAME}: missing array {key!r}")
            a = arrays[key]
            if a.shape != shapes[key]:
                raise ModelFileError(
                    f"{WEIGHTS_NAME}: {key} has shape {a.shape}, {JSON_NAME} says {shapes[key]}"
                )
            (ws if part == "weight" else bs).append(a)
    try:
        return MlpSpec(tuple(ws), tuple(bs), tuple(acts))
    except ValueError as exc:
        raise ModelFileError(f"network {name!r}: {exc}") from None


def load_models(model_dir: str | os.PathLike[str], variants: bool = True,
                system: Any = None) -> Models:
    """Load and validate a model directory written by :func:`save_models`, with the
    variants under ``variants/`` (:mod:`gemsmpc.models.variants`; ``variants=False``: not).
    ``system`` (a System, a shipped name or a file; None: any): the system the models must
    belong to — another system's models are refused (ModelFileError, one line). A
    models.json without a ``system`` section holds the virtual engine's models.

    # Errors
    :class:`ModelFileError` (a ValueError) naming the problem: missing directory or file,
    invalid JSON, wrong format or version (an integer: not `true`, not `1.0`), weights not
    matching the JSON's SHA-256, missing or extra arrays, wrong shapes or dtypes, arrays whose
    .npy headers claim more data than the file holds (all checked on the headers, before any
    array is allocated), non-finite values, inconsistent configuration.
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
    if not (is_int(version) and version in LEGACY_VERSIONS):
        check_format_version(version, FORMAT_VERSION, JSON_NAME, ModelFileError)
    utype = _uncertainty_type(doc, version)
    the_system = _system_of(doc, d, system)
    if not wpath.is_file():
        raise ModelFileError(f"{WEIGHTS_NAME} missing in {str(d)!r}")
    wbytes = wpath.read_bytes()
    expected_sha = _require(_require(doc, "weights", ""), "sha256", "weights.")
    if sha256_bytes(wbytes) != expected_sha:
        raise ModelFileError(
            f"{WEIGHTS_NAME} does not match {JSON_NAME} (SHA-256 differs): corrupt or mixed files"
        )
    # Every .npy header (names, shapes, dtypes, sizes) is checked against models.json before
    # any array is allocated.
    nets_desc = _require(doc, "networks", "")
    net_names = ("prediction", *utype.network_names)
    extra_nets = sorted(set(nets_desc) - set(net_names)) if isinstance(nets_desc, dict) else []
    if extra_nets:
        raise ModelFileError(f"{JSON_NAME}: networks {extra_nets} do not belong to uncertainty "
                             f"type {utype.name!r}")
    fixed = {**utype.array_shapes(doc), **gaussian_shapes(doc_n_r(doc))}
    expected: dict[str, tuple[int, ...]] = {}
    for name in net_names:
        expected.update(_net_shapes(name, _require(nets_desc, name, "networks.")))
    expected.update(fixed)
    _check_headers(_npz_headers(wbytes), expected, set(fixed), len(wbytes))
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
    specs = {name: _load_net(name, _require(nets_desc, name, "networks."), arrays)
             for name in net_names}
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
    try:
        models = Models(norm, prediction, unc, gauss, info, system=the_system)
    except ValueError as exc:
        raise ModelFileError(f"{JSON_NAME}: {exc}") from None
    if variants:
        from dataclasses import replace

        models = replace(models, variants=load_variants(d, models))
    return models


def load_variants(models_dir: Path, base: Models) -> dict[str, Models]:
    """The variants under `models_dir/variants/` (none: {}), each loaded with `load_models`
    and checked to share f̂, the normalisation and the system with `base`
    (`ModelFileError` otherwise)."""
    root = models_dir / VARIANTS_DIR
    if not root.exists():
        return {}
    if not root.is_dir():
        raise ModelFileError(f"{root} is not a directory (it is where the variants live)")
    out: dict[str, Models] = {}
    for sub in sorted(p for p in root.iterdir() if not p.name.startswith(".")):
        m = load_models(sub, variants=False, system=base.system)
        if m.uncertainty.kind != sub.name:
            raise ModelFileError(f"variant folder {sub}: holds uncertainty type "
                                 f"{m.uncertainty.kind!r}, the folder says {sub.name!r}")
        mine = (*m.prediction.net.weights, *m.prediction.net.biases)
        theirs = (*base.prediction.net.weights, *base.prediction.net.biases)
        same = len(mine) == len(theirs) and all(
            np.array_equal(a, b) for a, b in zip(mine, theirs, strict=True))
        if not same or m.normalisation != base.normalisation:
            raise ModelFileError(f"variant {sub}: its f̂ or normalisation differs from the "
                                 f"models in {models_dir} (variants must share f̂)")
        out[sub.name] = m
    return out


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


#: Files of a models directory that do not decide any number (figures, logs).
NOT_HASHED = (".png", ".pdf", ".svg", ".html", ".log", ".md")


def models_hash(models_dir: str | Path) -> str:
    """SHA-256 of a models directory's content: relative paths and bytes of its files,
    figures and logs left out (`NOT_HASHED`; they decide no number).

    # Errors
    FileNotFoundError if the directory does not exist; ValueError if it holds no model file.
    """
    root = Path(models_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"models directory {root} does not exist")
    try:
        return tree_sha256(root, NOT_HASHED)
    except ValueError:
        raise ValueError(f"models directory {root} holds no model files") from None
