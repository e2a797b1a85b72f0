"""Training of the whole model set from a data set (Pipeline steps 2–4 and the Gaussian fit)
for any System (``system=None``: the virtual engine).

Records used ("usable"): no failure flag on x_{k+1}, the system's failure rule false on x_k
itself (the other states of a failed cycle may be meaningless) and all values finite. The
normalisation, f̂, the uncertainty model and the Gaussian model are fitted on the usable
records of the training split; metrics use the usable records of the test split.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from gemsmpc.models.bundle import Models
from gemsmpc.models.gaussian import GaussianResidualModel
from gemsmpc.models.networks import F64, derive_seed
from gemsmpc.models.normalisation import (
    Normalisation,
    resolve_system,
    take_residual,
)
from gemsmpc.models.prediction import PredictionConfig, PredictionModel, train_prediction
from gemsmpc.models.uncertainty import DEFAULT_KIND, TrainingData, get_type
from gemsmpc.models.wae import WaeConfig

if TYPE_CHECKING:
    from gemsmpc.system import System

#: Fewest usable training records `train_models` fits on (normalisation, f̂ and the
#: uncertainty model need a spread of records; below this the fit is refused), and the fewest
#: usable test records the evaluation needs (`evaluate_models`). `gemsmpc import` refuses logs
#: that give fewer, before anything is written.
MIN_TRAIN_RECORDS = 10
MIN_TEST_RECORDS = 2


class DatasetLike(Protocol):
    """What training needs of :class:`gemsmpc.plant.dataset.Dataset` (duck typed): x (n, n_x),
    u (n, n_u), x_next (n, n_x), the failure flag ``failed`` (n,) bool (older data sets:
    ``failed``), is_train (n,) bool, metadata."""

    x: F64
    u: F64
    x_next: F64
    is_train: Any
    metadata: dict[str, Any]


def failed_flags(ds: Any) -> np.ndarray:
    """The data set's failure flag ``failed`` (n,) bool."""
    if not hasattr(ds, "failed"):
        raise ValueError("data set has no failure flag 'failed'")
    return np.asarray(ds.failed, dtype=bool)


def check_data_system(ds: Any, system: System) -> None:
    """ValueError (one line) if the data set's metadata records another system than
    ``system`` (data without a system record: not checked; older data are the engine's)."""
    meta = getattr(ds, "metadata", None) or {}
    rec = meta.get("system") if isinstance(meta, dict) else None
    if not isinstance(rec, dict) or not isinstance(rec.get("digest"), str):
        return
    if rec["digest"] != system.digest():
        raise ValueError(f"the data set was made for system {rec.get('name')!r} (digest "
                         f"{rec['digest'][:12]}), not {system.name!r} (digest "
                         f"{system.digest()[:12]})")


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
        self._resolve(None)  # validates type and configuration

    def _resolve(self, system: System | None) -> Any:
        utype = get_type(self.uncertainty)
        cfg = self.uncertainty_config
        custom_wae = self.wae != WaeConfig()
        if custom_wae and (utype.config_type is not WaeConfig or cfg is not None):
            raise ValueError(f"TrainConfig.wae is set, but the uncertainty model is "
                             f"{self.uncertainty!r}"
                             + (" with its own uncertainty_config" if cfg is not None else ""))
        if cfg is None:
            cfg = self.wae if custom_wae else utype.default_config()
            if system is not None:
                # the default configuration takes the system's latent dimension
                cfg = replace(cfg, latent_dim=system.dims.n_w)
        utype.check_config(cfg)
        return cfg

    def resolved_uncertainty_config(self, system: System | None = None) -> Any:
        """The configuration the uncertainty model is trained with for ``system`` (None: the
        virtual engine), validated: a given configuration's latent_dim must be the system's
        n_w (ValueError naming both), the default configuration takes it."""
        s = resolve_system(system)
        cfg = self._resolve(s)
        check_latent_dim(self.uncertainty, cfg, s)
        return cfg


def check_latent_dim(kind: str, config: Any, system: System) -> None:
    """ValueError if an uncertainty configuration's latent dimension is not the system's."""
    nw = getattr(config, "latent_dim", None)
    if nw is not None and nw != system.dims.n_w:
        raise ValueError(f"the {kind} configuration has latent_dim {nw}; system "
                         f"{system.name!r} has n_w = {system.dims.n_w} (system key "
                         f"latent_dim): the latent dimension is the system's")


def _shape_error(name: str, got: tuple[int, ...], want: str, system: System) -> ValueError:
    return ValueError(f"data set {name}: expected shape {want} of system {system.name!r}, "
                      f"got {got}")


def data_arrays(ds: Any, system: System | None = None) -> tuple[F64, F64, F64]:
    """(x (n, n_x), u (n, n_u), x_next (n, n_x)) as float64, checked against the system's
    dimensions (one clear error naming them) — the seam of the models layer."""
    s = resolve_system(system)
    d = s.dims
    x, u, xn = (np.asarray(a, dtype=np.float64) for a in (ds.x, ds.u, ds.x_next))
    n = x.shape[0] if x.ndim >= 1 else 0
    for name, a, k, sym in (("x", x, d.n_x, "n_x"), ("u", u, d.n_u, "n_u"),
                            ("x_next", xn, d.n_x, "n_x")):
        if a.shape != (n, k):
            raise _shape_error(name, a.shape, f"(n, {k}) = (n, {sym})", s)
    return x, u, xn


def usable_mask(ds: Any, system: System | None = None) -> np.ndarray:
    """Records usable for modelling (see module docstring), (n,) bool: finite, no failure
    flag on x_{k+1}, and the system's failure rule false on x_k."""
    s = resolve_system(system)
    x, u, xn = data_arrays(ds, s)
    n = x.shape[0]
    failed = failed_flags(ds)
    if failed.shape != (n,) or np.asarray(ds.is_train).shape != (n,):
        raise ValueError(f"data set failure flag / is_train must be ({n},) bool, got "
                         f"{failed.shape}, {np.asarray(ds.is_train).shape}")
    finite = np.isfinite(x).all(1) & np.isfinite(u).all(1) & np.isfinite(xn).all(1)
    return finite & ~failed & ~s.failure_mask(x)


def selection_text(system: System) -> str:
    """The record selection in words (e.g. "no overflow flag, h_k <= 2.9 m, finite")."""
    f = system.failure
    if f is None:
        return "finite"
    i = system.state_index(f.state)
    lab, unit = system.state_labels[i], system.state_units[i]
    unit = f" {unit}" if unit else ""
    keep = []
    if f.below is not None:
        keep.append(f"{lab}_k >= {f.below:g}{unit}")
    if f.above is not None:
        keep.append(f"{lab}_k <= {f.above:g}{unit}")
    return f"no {f.name} flag, {' and '.join(keep)}, finite"


def residuals(prediction: PredictionModel, x: F64, u: F64, x_next: F64) -> F64:
    """y = x_{k+1} − f̂(x_k, u_k) on the residual states, physical (n, n_r)."""
    r = prediction.normalisation.residual
    return (take_residual(np.asarray(x_next), r)  # type: ignore[arg-type]
            - take_residual(prediction.predict(x, u), r))  # type: ignore[arg-type]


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


def rmse_per_state(err: F64, system: System | None = None) -> dict[str, float]:
    """Root mean square of err (n, n_x) per state, keyed by the system's state labels."""
    labels = resolve_system(system).state_labels
    r = np.sqrt(np.mean(np.asarray(err) ** 2, axis=0))
    return {name: float(v) for name, v in zip(labels, r, strict=True)}


def truth_law_for(kind: str, system: System, engine: Any) -> Any:
    """The true residual law the type ``kind`` needs (only ``truth``): ``engine`` if given,
    else the system's plant's (ValueError, one line, for a plant without one)."""
    if kind != "truth" or engine is not None:
        return engine
    from gemsmpc.models.truth import truth_law

    return truth_law(system)


def train_uncertainty(ds: DatasetLike, prediction: PredictionModel, kind: str, config: Any,
                      seed: int, progress: bool = False, engine: Any = None,
                      system: System | None = None) -> tuple[Any, Any]:
    """Train an uncertainty model of type ``kind`` with ``config`` on the residuals of
    ``prediction`` (usable training records), with the random stream :func:`train_models`
    uses for ``seed`` (so a set trained with one type can be compared with another type on
    the same f̂). Returns (model, history). ``engine``: the true residual law for ``truth``
    (None: the system's plant's)."""
    s = resolve_system(system)
    utype = get_type(kind)
    utype.check_config(config)
    check_latent_dim(kind, config, s)
    engine = truth_law_for(kind, s, engine)
    tr = usable_mask(ds, s) & np.asarray(ds.is_train, dtype=bool)
    x, u, xn = data_arrays(ds, s)
    norm = prediction.normalisation
    y_tr = residuals(prediction, x[tr], u[tr], xn[tr])
    data = TrainingData(norm.residual_to_n(y_tr),
                        norm.x_to_n(take_residual(x[tr], norm.residual)),  # type: ignore[arg-type]
                        norm, engine)
    # the WAE types keep the random stream of the WAE (same weights as before the types)
    stream = "wae" if utype.config_type is WaeConfig else utype.name
    return utype.train(data, config, derive_seed(seed, stream), progress)


def train_models(ds: DatasetLike, config: TrainConfig | None = None,
                 progress: bool = False, engine: Any = None,
                 system: System | None = None, variants: Any = None,
                 workers: int = 1) -> Models:
    """Fit normalisation, f̂, the uncertainty model of type ``config.uncertainty`` and the
    Gaussian model for ``system`` (None: the virtual engine); returns :class:`Models` with
    provenance, histories, timings and f̂ / residual metrics in ``info``. ``engine`` (default:
    the system's plant's true residual law) is used only by the truth ceiling, which is
    refused (ValueError, one line) for a plant without one, before any training.
    ``variants`` (types or {type: config or None}, `variants.resolve_variants`): further
    uncertainty models on the same f̂, in ``Models.variants``; they and the main one train
    on up to ``workers`` processes (`gemsmpc.models.parallel`; the same models as one after
    the other)."""
    from gemsmpc.models.parallel import train_uncertainties
    from gemsmpc.models.variants import resolve_variants, variant_models

    cfg = config or TrainConfig()
    s = resolve_system(system)
    ucfg = cfg.resolved_uncertainty_config(s)
    engine = truth_law_for(cfg.uncertainty, s, engine)
    extra = resolve_variants(s, variants or (), engine)
    if cfg.uncertainty in extra:
        raise ValueError(f"variants: {cfg.uncertainty!r} is the main uncertainty model already")
    check_data_system(ds, s)
    usable = usable_mask(ds, s)
    is_train = np.asarray(ds.is_train, dtype=bool)
    tr = usable & is_train
    te = usable & ~is_train
    if tr.sum() < MIN_TRAIN_RECORDS:
        raise ValueError(f"only {int(tr.sum())} usable training records (at least "
                         f"{MIN_TRAIN_RECORDS} needed)")
    x, u, xn = data_arrays(ds, s)
    norm = Normalisation.fit(x[tr], u[tr], s.dims.residual)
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
    trained = train_uncertainties(ds, prediction, {cfg.uncertainty: ucfg, **extra}, cfg.seed,
                                  s, engine, progress, workers)
    unc, u_hist, timings["uncertainty_s"] = trained.pop(cfg.uncertainty)
    if trained:
        timings["uncertainty_and_variants_s"] = time.perf_counter() - t0
        timings["variants_s"] = {k: t for k, (_, _, t) in trained.items()}
    if utype.config_type is WaeConfig:
        timings["wae_s"] = timings["uncertainty_s"]

    t0 = time.perf_counter()
    gauss = GaussianResidualModel.fit(take_residual(x[tr], s.dims.residual), y_tr, norm)
    timings["gaussian_s"] = time.perf_counter() - t0

    metrics: dict[str, Any] = {
        "prediction_train_rmse": rmse_per_state(xn[tr] - prediction.predict(x[tr], u[tr]), s),
        "uncertainty_type": utype.name,
        "uncertainty_final_loss": {k: v[-1] for k, v in u_hist.items() if v},
        "residual_train_std": y_tr.std(0).tolist(),
    }
    if utype.config_type is WaeConfig:
        metrics["wae_final_mse"] = u_hist["epoch_mse"][-1]
        metrics["wae_final_mmd2"] = u_hist["epoch_mmd"][-1]
    if te.any():
        metrics["prediction_test_rmse"] = rmse_per_state(
            xn[te] - prediction.predict(x[te], u[te]), s
        )
    info: dict[str, Any] = {
        "seed": cfg.seed,
        "data": {
            **data_provenance(ds),
            "n_records": int(len(usable)),
            "n_train_used": int(tr.sum()),
            "n_test_used": int(te.sum()),
            "n_excluded_train": int((is_train & ~usable).sum()),
            "selection": selection_text(s),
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
    base = Models(norm, prediction, unc, gauss, info, system=s)
    if not trained:
        return base
    return replace(base, variants=variant_models(base, {k: (m, h) for k, (m, h, _) in
                                                        trained.items()}, cfg.seed))
