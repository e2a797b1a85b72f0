"""Training of the whole model set from a data set (Pipeline steps 2–4 and the Gaussian fit).

Records used ("usable"): no misfire flag on x_{k+1}, IMEP_k ≥ 0.5 bar (x_k itself is not a
misfired cycle, whose CA50 is meaningless) and all values finite. The normalisation, f̂,
the uncertainty model and the Gaussian model are fitted on the usable records of the training split;
metrics use the usable records of the test split.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from gemsmpc.models.bundle import Models
from gemsmpc.models.gaussian import GaussianResidualModel
from gemsmpc.models.networks import F64, derive_seed
from gemsmpc.models.normalisation import STATE_NAMES, Normalisation
from gemsmpc.models.prediction import PredictionConfig, PredictionModel, train_prediction
from gemsmpc.models.uncertainty import DEFAULT_KIND, TrainingData, get_type
from gemsmpc.models.wae import WaeConfig

MISFIRE_IMEP = 0.5  # bar; the virtual engine's misfire threshold


class DatasetLike(Protocol):
    """What training needs of :class:`gemsmpc.plant.dataset.Dataset`."""

    x: F64
    u: F64
    x_next: F64
    misfire: Any
    is_train: Any
    metadata: dict[str, Any]


@dataclass(frozen=True)
class TrainConfig:
    """Seed, the uncertainty-model type and the per-model configurations.

    ``uncertainty``: a registered type (:mod:`gemsmpc.models.uncertainty`: ``energy``
    (default), ``wae``, ``wae-paper``, ``truth``). ``uncertainty_config``: that type's
    configuration, None = the type's default. ``wae`` (kept from before the types): a
    WaeConfig other than the default is the configuration of a WAE type (it must match the
    type's latent MMD) and is an error with any other type.
    """

    seed: int = 0
    prediction: PredictionConfig = field(default_factory=PredictionConfig)
    wae: WaeConfig = field(default_factory=WaeConfig)
    uncertainty: str = DEFAULT_KIND
    uncertainty_config: Any = None

    def __post_init__(self) -> None:
        self.resolved_uncertainty_config()  # validates type and configuration

    def resolved_uncertainty_config(self) -> Any:
        """The configuration the uncertainty model is trained with (validated)."""
        utype = get_type(self.uncertainty)
        cfg = self.uncertainty_config
        custom_wae = self.wae != WaeConfig()
        if custom_wae and (utype.config_type is not WaeConfig or cfg is not None):
            raise ValueError(f"TrainConfig.wae is set, but the uncertainty model is "
                             f"{self.uncertainty!r}"
                             + (" with its own uncertainty_config" if cfg is not None else ""))
        if cfg is None:
            cfg = self.wae if custom_wae else utype.default_config()
        utype.check_config(cfg)
        return cfg


def usable_mask(ds: DatasetLike) -> np.ndarray:
    """Records usable for modelling (see module docstring), (n,) bool."""
    x, u, xn = (np.asarray(a, dtype=np.float64) for a in (ds.x, ds.u, ds.x_next))
    n = x.shape[0]
    if x.shape != (n, 3) or u.shape != (n, 3) or xn.shape != (n, 3):
        raise ValueError(f"data set arrays must be (n, 3), got {x.shape}, {u.shape}, {xn.shape}")
    mis = np.asarray(ds.misfire, dtype=bool)
    if mis.shape != (n,) or np.asarray(ds.is_train).shape != (n,):
        raise ValueError("data set misfire / is_train must be (n,) bool")
    finite = np.isfinite(x).all(1) & np.isfinite(u).all(1) & np.isfinite(xn).all(1)
    return finite & ~mis & (x[:, 1] >= MISFIRE_IMEP)


def residuals(prediction: PredictionModel, x: F64, u: F64, x_next: F64) -> F64:
    """y = x_{k+1} − f̂(x_k, u_k) on (CA50, IMEP), physical (n, 2)."""
    return np.asarray(x_next)[:, :2] - prediction.predict(x, u)[:, :2]


def data_provenance(ds: DatasetLike) -> dict[str, Any]:
    """SHA-256 and metadata of the data set for models.json."""
    meta = dict(getattr(ds, "metadata", {}) or {})
    sha = None
    for key in ("file_sha256", "sha256", "parquet_sha256"):
        if isinstance(meta.get(key), str):
            sha = meta[key]
            break
    return {
        "sha256": sha,
        "data_sha256": meta.get("data_sha256"),
        "seed": meta.get("seed"),
        "engine_version": meta.get("engine_version"),
        "metadata": meta,
    }


def rmse_per_state(err: F64) -> dict[str, float]:
    """Root mean square of err (n, 3) per state, keyed by state name."""
    r = np.sqrt(np.mean(np.asarray(err) ** 2, axis=0))
    return {name: float(v) for name, v in zip(STATE_NAMES, r, strict=True)}


def train_uncertainty(ds: DatasetLike, prediction: PredictionModel, kind: str, config: Any,
                      seed: int, progress: bool = False, engine: Any = None) -> tuple[Any, Any]:
    """Train an uncertainty model of type ``kind`` with ``config`` on the residuals of
    ``prediction`` (usable training records), with the random stream :func:`train_models`
    uses for ``seed`` (so a set trained with one type can be compared with another type on
    the same f̂). Returns (model, history)."""
    utype = get_type(kind)
    utype.check_config(config)
    tr = usable_mask(ds) & np.asarray(ds.is_train, dtype=bool)
    x, u, xn = (np.asarray(a, dtype=np.float64) for a in (ds.x, ds.u, ds.x_next))
    norm = prediction.normalisation
    y_tr = residuals(prediction, x[tr], u[tr], xn[tr])
    data = TrainingData(norm.residual_to_n(y_tr), norm.x_to_n(x[tr, :2]), norm, engine)
    # the WAE types keep the random stream of the WAE (same weights as before the types)
    stream = "wae" if utype.config_type is WaeConfig else utype.name
    return utype.train(data, config, derive_seed(seed, stream), progress)


def train_models(ds: DatasetLike, config: TrainConfig | None = None,
                 progress: bool = False, engine: Any = None) -> Models:
    """Fit normalisation, f̂, the uncertainty model of type ``config.uncertainty`` and the
    Gaussian model; returns :class:`Models` with provenance, histories, timings and f̂ /
    residual metrics in ``info``. ``engine`` (default: the virtual engine) is used only by
    the truth ceiling."""
    cfg = config or TrainConfig()
    usable = usable_mask(ds)
    is_train = np.asarray(ds.is_train, dtype=bool)
    tr = usable & is_train
    te = usable & ~is_train
    if tr.sum() < 10:
        raise ValueError(f"only {int(tr.sum())} usable training records")
    x, u, xn = (np.asarray(a, dtype=np.float64) for a in (ds.x, ds.u, ds.x_next))
    norm = Normalisation.fit(x[tr], u[tr])
    timings: dict[str, float] = {}

    t0 = time.perf_counter()
    net, p_hist = train_prediction(
        norm.x_to_n(x[tr]), norm.u_to_n(u[tr]), norm.x_to_n(xn[tr]), cfg.prediction,
        derive_seed(cfg.seed, "prediction"), progress,
    )
    prediction = PredictionModel(net, norm, cfg.prediction)
    timings["prediction_s"] = time.perf_counter() - t0

    y_tr = residuals(prediction, x[tr], u[tr], xn[tr])
    t0 = time.perf_counter()
    utype = get_type(cfg.uncertainty)
    unc, u_hist = train_uncertainty(ds, prediction, cfg.uncertainty,
                                    cfg.resolved_uncertainty_config(), cfg.seed, progress,
                                    engine)
    timings["uncertainty_s"] = time.perf_counter() - t0
    if utype.config_type is WaeConfig:
        timings["wae_s"] = timings["uncertainty_s"]

    t0 = time.perf_counter()
    gauss = GaussianResidualModel.fit(x[tr, :2], y_tr, norm)
    timings["gaussian_s"] = time.perf_counter() - t0

    metrics: dict[str, Any] = {
        "prediction_train_rmse": rmse_per_state(xn[tr] - prediction.predict(x[tr], u[tr])),
        "uncertainty_type": utype.name,
        "uncertainty_final_loss": {k: v[-1] for k, v in u_hist.items() if v},
        "residual_train_std": y_tr.std(0).tolist(),
    }
    if utype.config_type is WaeConfig:
        metrics["wae_final_mse"] = u_hist["epoch_mse"][-1]
        metrics["wae_final_mmd2"] = u_hist["epoch_mmd"][-1]
    if te.any():
        metrics["prediction_test_rmse"] = rmse_per_state(
            xn[te] - prediction.predict(x[te], u[te])
        )
    info: dict[str, Any] = {
        "seed": cfg.seed,
        "data": {
            **data_provenance(ds),
            "n_records": int(len(usable)),
            "n_train_used": int(tr.sum()),
            "n_test_used": int(te.sum()),
            "n_excluded_train": int((is_train & ~usable).sum()),
            "selection": f"no misfire flag, IMEP_k >= {MISFIRE_IMEP} bar, finite",
        },
        "training": {
            "dtype": "float64",
            "device": "cpu",
            "deterministic": "torch.use_deterministic_algorithms(True), seeded streams",
            "prediction_history": p_hist,
            "uncertainty_type": utype.name,
            "uncertainty_history": u_hist,
            **({"wae_history": u_hist} if utype.config_type is WaeConfig else {}),
            "timings": timings,
        },
        "metrics": metrics,
    }
    return Models(norm, prediction, unc, gauss, info)
