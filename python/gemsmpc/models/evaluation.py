"""Evaluation of the residual models against data and against the engine's TRUE law.

Residual samples are compared in *scaled units*: each component divided by the training
residual std (physical, (CA50, IMEP)), so both components weigh alike. Statistics:

- moments per component (mean, std, skewness, excess kurtosis) and the CA50–IMEP correlation,
  on all samples (10,000 per set by default);
- MMD² (unbiased U-statistic), Gaussian kernel k(a, b) = exp(−‖a − b‖² / (2 h²)) with a fixed
  bandwidth h = 1 scaled unit (fixed rather than median-heuristic so that rows are
  comparable), on a random subsample of ``n_kernel`` (4,000) per set (the full 10k × 10k
  kernel costs ~7 s per row on the shared 2-core machine);
- permutation p-value of that MMD² from ``n_permutations`` (200) random relabellings of a
  pooled subsample of ``n_perm_subsample`` (1,000) per set: p = (1 + #{perm ≥ obs}) /
  (1 + n_perm), so the smallest reportable p is 1/201 ≈ 0.005;
- energy distance 2 E‖X − Y‖ − E‖X − X'‖ − E‖Y − Y'‖ (Székely's squared form, U-statistics
  for the within-set terms) on the same ``n_kernel`` subsample.

Cases: (a) marginal — one model draw at each usable test state vs the test residuals
(y = x_{k+1} − f̂); the engine's true law at the same states (``engine`` row) shows what a
perfect uncertainty model would score, given f̂'s error. (b) conditional — at fixed states,
``n_samples`` model draws vs ``n_samples`` draws of the engine's r(x, w) with fresh
w ~ N(0, I); ``truth_resample`` (a second independent truth draw) is the sampling floor of
every statistic. (c) both for the WAE and the Gaussian model.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from gemsmpc.models import fidelity
from gemsmpc.models.bundle import Models
from gemsmpc.models.networks import F64
from gemsmpc.models.normalisation import STATE_NAMES
from gemsmpc.models.training import DatasetLike, residuals, rmse_per_state, usable_mask
from gemsmpc.progress import progress_bar

PAPER_POINTS = ((7.0, 3.0), (2.0, 2.2))
GRID_POINTS = ((4.0, 2.6), (4.0, 3.4), (10.0, 2.6), (10.0, 3.4), (12.0, 3.9), (6.5, 2.5))
#: The states evaluated by default: the paper's two, the earlier six, then the rest of the
#: fidelity grid (35 states, :mod:`gemsmpc.models.fidelity`).
ALL_POINTS = PAPER_POINTS + GRID_POINTS + tuple(
    p for p in fidelity.grid_points() if not any(np.allclose(p, q)
                                                   for q in PAPER_POINTS + GRID_POINTS))
COMPONENTS = ("CA50", "IMEP")
_BLOCK = 2048


@dataclass(frozen=True)
class EvaluationConfig:
    """Sizes, kernel and states of the evaluation (see module docstring)."""

    n_samples: int = 100_000
    n_kernel: int = 2_000
    n_perm_subsample: int = 1_000
    n_permutations: int = 200
    bandwidth: float = 1.0
    near_tolerance: tuple[float, float] = (0.5, 0.1)
    points: tuple[tuple[float, float], ...] = ALL_POINTS
    #: conditional states with a permutation p-value (the others: None, to save time)
    p_value_points: tuple[tuple[float, float], ...] = PAPER_POINTS + GRID_POINTS
    n_figure_samples: int = 20_000
    #: draws for the lobe shares P(r_CA50 > 5 °CA) at the states where the truth's share in
    #: the moment samples is ≥ ``lobe_min_share`` (through the Rust OCP decoder, which equals
    #: the sampler to 1e-12, ~15× faster than numpy); ≤ n_samples (default): the moment
    #: samples (±3 % sampling error at a 1 % share; 10⁶ draws: ±1 %)
    n_lobe_samples: int = 0
    lobe_min_share: float = 0.005
    seed: int = 0

    def __post_init__(self) -> None:
        if min(self.n_samples, self.n_kernel, self.n_perm_subsample) < 2:
            raise ValueError("EvaluationConfig: sample sizes must be >= 2")
        if self.n_permutations < 1 or not self.bandwidth > 0:
            raise ValueError("EvaluationConfig: n_permutations >= 1 and bandwidth > 0 needed")


# --- statistics -----------------------------------------------------------------------------


def _as2(name: str, a: F64) -> F64:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] < 2:
        raise ValueError(f"{name}: expected (n >= 2, d) samples, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: non-finite samples")
    return a


def moments(s: F64) -> dict[str, Any]:
    """Per-component mean, std (ddof 0), skewness, excess kurtosis, and the correlation of
    the first two components, of samples s (n, d)."""
    s = _as2("samples", s)
    m = s.mean(0)
    c = s - m
    sd = np.sqrt((c**2).mean(0))
    z = c / np.where(sd > 0, sd, 1.0)
    out: dict[str, Any] = {
        "mean": m.tolist(),
        "std": sd.tolist(),
        "skewness": (z**3).mean(0).tolist(),
        "kurtosis": ((z**4).mean(0) - 3.0).tolist(),
    }
    if s.shape[1] >= 2:
        out["corr"] = float((z[:, 0] * z[:, 1]).mean())
    return out


def _pair_sums(a: F64, b: F64, bandwidth: float, same: bool,
               kernel: bool = True) -> tuple[float, float]:
    """(Σ k(a_i, b_j), Σ ‖a_i − b_j‖) over all pairs, diagonal included (``same``: a is b,
    each pair computed once). Exact distances (scipy), blockwise; ``kernel=False`` skips the
    kernel sum (nan)."""
    from scipy.spatial.distance import cdist, pdist

    g = -0.5 / bandwidth**2
    if same:
        d = pdist(a)
        ks = 2.0 * float(np.exp(g * d * d).sum()) + a.shape[0] if kernel else float("nan")
        return ks, 2.0 * float(d.sum())
    ks = 0.0 if kernel else float("nan")
    ds = 0.0
    for i in range(0, a.shape[0], _BLOCK):
        d = cdist(a[i:i + _BLOCK], b)
        if kernel:
            ks += float(np.exp(g * d * d).sum())
        ds += float(d.sum())
    return ks, ds


def kernel_and_energy(a: F64, b: F64, bandwidth: float, kernel: bool = True,
                      a_self: tuple[float, float] | None = None) -> tuple[float, float]:
    """(unbiased MMD², energy distance) of samples a (n, d), b (m, d), Gaussian kernel
    width ``bandwidth`` (same units as the samples). ``kernel=False``: MMD² is nan (energy
    only, cheaper); ``a_self``: a's own pair sums (:func:`_pair_sums` of a with itself), when
    a is compared with several b."""
    a = _as2("a", a)
    b = _as2("b", b)
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"samples of different dimension: {a.shape}, {b.shape}")
    n, m = a.shape[0], b.shape[0]
    kaa, daa = a_self if a_self is not None else _pair_sums(a, a, bandwidth, True, kernel)
    kbb, dbb = _pair_sums(b, b, bandwidth, True, kernel)
    kab, dab = _pair_sums(a, b, bandwidth, False, kernel)
    mmd2 = (kaa - n) / (n * (n - 1)) + (kbb - m) / (m * (m - 1)) - 2.0 * kab / (n * m)
    energy = 2.0 * dab / (n * m) - daa / (n * (n - 1)) - dbb / (m * (m - 1))
    return float(mmd2), float(energy)


def mmd2(a: F64, b: F64, bandwidth: float) -> float:
    """Unbiased MMD² of a (n, d) and b (m, d), Gaussian kernel of width ``bandwidth``."""
    return kernel_and_energy(a, b, bandwidth)[0]


def energy_distance(a: F64, b: F64) -> float:
    """Energy distance 2E‖X−Y‖ − E‖X−X'‖ − E‖Y−Y'‖ (U-statistics within sets)."""
    return kernel_and_energy(a, b, 1.0)[1]


def mmd_permutation_test(
    a: F64, b: F64, bandwidth: float, n_permutations: int = 200,
    seed: int | np.random.Generator | None = None,
) -> tuple[float, float]:
    """(unbiased MMD², permutation p-value) of a (n, d) vs b (m, d); all relabellings are
    evaluated at once from the pooled kernel matrix ((n + m)² entries: subsample first)."""
    a = _as2("a", a)
    b = _as2("b", b)
    rng = np.random.default_rng(seed)
    n, m = a.shape[0], b.shape[0]
    z = np.concatenate([a, b])
    sq = (z * z).sum(1)
    d2 = np.maximum(sq[:, None] + sq[None, :] - 2.0 * z @ z.T, 0.0)
    np.fill_diagonal(d2, 0.0)
    k = np.exp((-0.5 / bandwidth**2) * d2)
    labels = np.zeros((n + m, n_permutations + 1))
    labels[:n, 0] = 1.0
    for j in range(1, n_permutations + 1):
        labels[rng.permutation(n + m)[:n], j] = 1.0
    ka = k @ labels
    krow = k.sum(1)
    sxx = (labels * ka).sum(0)
    sxy = ((1.0 - labels) * ka).sum(0)
    syy = krow.sum() - sxx - 2.0 * sxy
    stat = (sxx - n) / (n * (n - 1)) + (syy - m) / (m * (m - 1)) - 2.0 * sxy / (n * m)
    p = (1.0 + np.count_nonzero(stat[1:] >= stat[0])) / (1.0 + n_permutations)
    return float(stat[0]), float(p)


def law_stats(s: F64) -> dict[str, Any]:
    """:func:`moments` and the lobe share P(r_CA50 > 5 °CA) of residual samples (n, 2)."""
    return {**moments(s), "p_ca50_gt_5": fidelity.lobe_share(s)}


@dataclass
class TruthSubsample:
    """A truth sample's scaled random subsample and its own pair sums, shared by every row
    compared with it (one state's truth): ``ts`` (n_kernel, 2), ``perm_ts`` (the
    permutation-test subsample), ``self_sums``, ``std``."""

    ts: F64
    perm_ts: F64
    self_sums: tuple[float, float]
    kernel: bool
    std: F64


def truth_subsample(truth: F64, scale: F64, cfg: EvaluationConfig, rng: np.random.Generator,
                    kernel: bool = True) -> TruthSubsample:
    truth = _as2("truth", truth)
    ts = truth / scale
    it = rng.permutation(ts.shape[0])
    sub = ts[it[:cfg.n_kernel]]
    return TruthSubsample(sub, ts[it[:cfg.n_perm_subsample]],
                          _pair_sums(sub, sub, cfg.bandwidth, True, kernel), kernel,
                          np.asarray(moments(truth)["std"]))


def compare(truth: F64 | TruthSubsample, model: F64, scale: F64, cfg: EvaluationConfig,
            rng: np.random.Generator, p_value: bool = True) -> dict[str, Any]:
    """Statistics of model samples against truth samples (both (n, 2) physical, or the
    truth as a :class:`TruthSubsample`); ``p_value=False`` skips the permutation test
    (``mmd2_p_value`` None). With a TruthSubsample made with ``kernel=False`` the MMD² is
    None (energy distance only)."""
    t = truth if isinstance(truth, TruthSubsample) else truth_subsample(truth, scale, cfg, rng)
    model = _as2("model", model)
    ms = model / scale
    im = rng.permutation(ms.shape[0])
    mmd, energy = kernel_and_energy(t.ts, ms[im[:cfg.n_kernel]], cfg.bandwidth, t.kernel,
                                    t.self_sums)
    p = None
    if p_value:
        _, p = mmd_permutation_test(t.perm_ts, ms[im[:cfg.n_perm_subsample]], cfg.bandwidth,
                                    cfg.n_permutations, rng)
    mo = law_stats(model)
    tm = {"std": t.std}
    return {
        **mo,
        "n": int(model.shape[0]),
        "mmd2": mmd if t.kernel else None,
        "mmd2_p_value": p,
        "energy_distance": energy,
        "std_ratio": (np.array(mo["std"]) / np.array(tm["std"])).tolist(),
    }


# --- the evaluation -------------------------------------------------------------------------


@dataclass
class Evaluation:
    """``summary`` (JSON-ready dict, written to evaluation.json) and ``samples`` (arrays for
    the figures: physical residuals)."""

    summary: dict[str, Any]
    samples: dict[str, Any] = field(default_factory=dict)


def _engine_default() -> Any:
    from gemsmpc.plant.engine import VirtualEngine

    return VirtualEngine()


def evaluate_models(
    models: Models,
    ds: DatasetLike,
    engine: Any = None,
    config: EvaluationConfig | None = None,
    progress: bool = False,
    others: Mapping[str, Any] | None = None,
) -> Evaluation:
    """Evaluate f̂, the uncertainty model and the Gaussian model (see module docstring).

    Rows are keyed by the uncertainty model's type (``models.uncertainty.kind``: energy,
    wae, wae-paper, truth), then ``others`` (further uncertainty models by name, e.g. of a
    comparison), then ``gaussian``. ``engine`` needs ``f(x, u) -> (..., 3)`` and
    ``residual(x, w) -> (..., 2)`` (default: the virtual engine). Deterministic for a fixed
    ``config.seed``.
    """
    cfg = config or EvaluationConfig()
    eng = engine if engine is not None else _engine_default()
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 0xE7A1]))
    usable = usable_mask(ds)
    is_train = np.asarray(ds.is_train, dtype=bool)
    x, u, xn = (np.asarray(a, dtype=np.float64) for a in (ds.x, ds.u, ds.x_next))
    tr, te = usable & is_train, usable & ~is_train
    if te.sum() < 2:
        raise ValueError("evaluation needs usable test records")
    pred = models.prediction
    y_all = np.full((x.shape[0], 2), np.nan)
    y_all[usable] = residuals(pred, x[usable], u[usable], xn[usable])
    scale = y_all[tr].std(0)
    y_te = y_all[te]

    fx = np.asarray(eng.f(x[te], u[te]))
    fhat = pred.predict(x[te], u[te])
    prediction = {
        "n_test": int(te.sum()),
        "test_rmse": rmse_per_state(xn[te] - fhat),
        "noise_floor_rmse": rmse_per_state(xn[te] - fx),
        "model_error_rmse": rmse_per_state(fhat - fx),
        "note": "noise floor = RMSE of the engine's own f on the same records; for DPmax "
                "f gives D(f_CA50, f_IMEP), not E[D], so f̂ may undercut it there",
    }

    unc: dict[str, Any] = {row_name(models.uncertainty.kind): models.uncertainty,
                           **dict(others or {})}
    names = list(unc)
    if {"gaussian", "engine", "truth_resample", "truth"} & set(unc):
        raise ValueError(f"uncertainty model names {names} clash with the fixed rows")
    gen: dict[str, Callable[[F64, np.random.Generator], F64]] = {
        **{k: (lambda xs, r, mdl=mdl: mdl.generate(xs, r)) for k, mdl in unc.items()},
        "gaussian": lambda xs, r: models.gaussian.generate(xs, r),
        "engine": lambda xs, r: np.asarray(
            eng.residual(xs[:, :2], r.standard_normal((len(xs), 2)))
        ),
    }
    total = len(gen) + len(cfg.points) * (len(unc) + 2)
    bar = progress_bar(enabled=progress, total=total, desc="evaluation", unit="row", leave=False)
    marginal_rows: dict[str, Any] = {}
    samples: dict[str, Any] = {"marginal": {"truth": y_te}, "conditional": []}
    for name, g in gen.items():
        s = g(x[te], rng)
        samples["marginal"][name] = s
        marginal_rows[name] = compare(y_te, s, scale, cfg, rng)
        bar.update()
    marginal = {"n_states": int(te.sum()), "truth": moments(y_te), "models": marginal_rows,
                "truth_label": "test residuals y = x_{k+1} - f̂(x_k, u_k)"}

    conditional = []
    cores: dict[int, Any] = {}
    tol = np.asarray(cfg.near_tolerance, dtype=np.float64)
    for point in cfg.points:
        xc = np.asarray(point, dtype=np.float64)
        xs = np.broadcast_to(xc, (cfg.n_samples, 2))
        truth = np.asarray(eng.residual(xs, rng.standard_normal((cfg.n_samples, 2))))
        rows = {
            **{k: mdl.sample(xc, cfg.n_samples, rng) for k, mdl in unc.items()},
            "gaussian": models.gaussian.sample(xc, cfg.n_samples, rng),
            "truth_resample": np.asarray(eng.residual(xs, rng.standard_normal((cfg.n_samples, 2)))),
        }
        near = usable & np.all(np.abs(x[:, :2] - xc) <= tol, axis=1)
        entry: dict[str, Any] = {
            "state": xc.tolist(),
            "on_grid": fidelity.on_grid(xc),
            "core": fidelity.is_core(xc),
            "stress": float(np.asarray(eng.stress(xc))) if hasattr(eng, "stress") else None,
            "truth": law_stats(truth),
            "models": {},
            "n_data_near": int(near.sum()),
            "data_near": law_stats(y_all[near]) if near.sum() >= 2 else None,
        }
        # MMD² and its p-value at the eight earlier states; the energy distance everywhere
        with_p = any(np.allclose(xc, q) for q in cfg.p_value_points)
        tsub = truth_subsample(truth, scale, cfg, rng, kernel=with_p)
        for name, s in rows.items():
            entry["models"][name] = compare(tsub, s, scale, cfg, rng, p_value=with_p)
            bar.update()
        if (cfg.n_lobe_samples > cfg.n_samples
                and entry["truth"]["p_ca50_gt_5"] >= cfg.lobe_min_share):
            lobe = {"truth": _lobe_engine(eng, xc, cfg.n_lobe_samples, rng),
                    **{k: _lobe_model(mdl, xc, cfg.n_lobe_samples, rng, cores)
                       for k, mdl in unc.items()},
                    "gaussian": _lobe_model(models.gaussian, xc, cfg.n_lobe_samples, rng, cores),
                    "truth_resample": _lobe_engine(eng, xc, cfg.n_lobe_samples, rng)}
            entry["truth"]["p_ca50_gt_5"] = lobe["truth"]
            for k, v in lobe.items():
                if k != "truth":
                    entry["models"][k]["p_ca50_gt_5"] = v
            entry["n_lobe_samples"] = cfg.n_lobe_samples
        conditional.append(entry)
        if any(np.allclose(xc, q) for q in PAPER_POINTS):
            k = cfg.n_figure_samples
            samples["conditional"].append({"state": xc, "truth": truth[:k],
                                           **{n: v[:k] for n, v in rows.items()},
                                           "data_near": y_all[near]})
    bar.close()

    summary = {
        "config": {**asdict(cfg), "points": [list(p) for p in cfg.points]},
        "units": "moments in physical units (degCA, bar); MMD2 / energy in scaled units",
        "scale": dict(zip(COMPONENTS, scale.tolist(), strict=True)),
        "prediction": prediction,
        "marginal": marginal,
        "conditional": conditional,
        "uncertainty_models": names,
        "labels": {k: _label(k) for k in [*names, "gaussian"]},
        "fidelity": {k: fidelity.check(conditional, k, ceiling=k.startswith(TRUTH_ROW))
                     for k in names},
        "visit_weighted_energy": fidelity.visit_weighted(conditional, [*names, "gaussian"]),
        "done_criterion": done_criterion(conditional),
    }
    return Evaluation(summary, samples)


_LOBE_CHUNK = 200_000


def _lobe_engine(eng: Any, xc: F64, n: int, rng: np.random.Generator) -> float:
    hits = 0
    for i in range(0, n, _LOBE_CHUNK):
        k = min(_LOBE_CHUNK, n - i)
        r = np.asarray(eng.residual(np.broadcast_to(xc, (k, 2)), rng.standard_normal((k, 2))))
        hits += int(np.count_nonzero(r[:, 0] > fidelity.LOBE_THRESHOLD))
    return hits / n


def _lobe_model(mdl: Any, xc: F64, n: int, rng: np.random.Generator,
                cores: dict[int, Any]) -> float:
    """Lobe share of ``n`` draws of an uncertainty model at xc, through its OCP decoder in
    Rust when available (the same function as ``sample``, to 1e-12, ~8× faster)."""
    norm = mdl.normalisation
    if id(mdl) not in cores:
        try:
            cores[id(mdl)] = mdl.ocp_decoder().to_core()
        except (ImportError, AttributeError):
            cores[id(mdl)] = None
    core = cores[id(mdl)]
    xn = norm.x_to_n(np.asarray(xc, dtype=np.float64)[:2])
    hits = 0
    for i in range(0, n, _LOBE_CHUNK):
        k = min(_LOBE_CHUNK, n - i)
        w = rng.standard_normal((k, mdl.latent_dim))
        if core is None:
            y = mdl.decode(w, np.broadcast_to(xc, (k, 2)))
        else:
            inp = np.empty((k, mdl.latent_dim + 2))
            inp[:, :-2] = w
            inp[:, -2:] = xn
            y = norm.residual_from_n(np.asarray(core.forward(inp)))
        hits += int(np.count_nonzero(y[:, 0] > fidelity.LOBE_THRESHOLD))
    return hits / n


TRUTH_ROW = "truth-ceiling"


def row_name(kind: str) -> str:
    """Row key of an uncertainty type in the evaluation: the type name, except that the
    truth ceiling is ``truth-ceiling`` (``truth`` is the engine's own law)."""
    return TRUTH_ROW if kind == "truth" else kind


def _label(name: str) -> str:
    from gemsmpc.models.uncertainty import REGISTRY, label

    if name == "gaussian":
        return "Gaussian residual model"
    if name.startswith(TRUTH_ROW):
        return label("truth") + name[len(TRUTH_ROW):]
    return label(name) if name in REGISTRY else name


def done_criterion(conditional: list[dict[str, Any]], point: tuple[float, float] = (7.0, 3.0),
                   rel_tol: float = 0.2) -> dict[str, Any]:
    """At ``point``: generated CA50 std within ``rel_tol`` of the truth's, and the CA50–IMEP
    correlation of the truth's sign, for each model."""
    entry = next((e for e in conditional if np.allclose(e["state"], point)), None)
    if entry is None:
        return {"point": list(point), "available": False}
    t_std = entry["truth"]["std"][0]
    t_corr = entry["truth"]["corr"]
    out: dict[str, Any] = {"point": list(point), "truth_ca50_std": t_std, "truth_corr": t_corr}
    for name in [k for k in entry["models"] if k != "truth_resample"]:
        row = entry["models"][name]
        ratio = row["std"][0] / t_std
        out[name] = {
            "ca50_std": row["std"][0],
            "ca50_std_rel_error": ratio - 1.0,
            "corr": row["corr"],
            "std_within_tolerance": bool(abs(ratio - 1.0) <= rel_tol),
            "corr_sign_matches": bool(np.sign(row["corr"]) == np.sign(t_corr)),
        }
        out[name]["passed"] = out[name]["std_within_tolerance"] and out[name]["corr_sign_matches"]
    return out


def format_table(summary: dict[str, Any]) -> str:
    """A plain-text table of the main rows (marginal and the conditional points)."""
    lines = []
    p = summary["prediction"]
    lines.append("f̂ test RMSE vs noise floor (engine f) and model error |f̂ − f|:")
    for s in STATE_NAMES:
        lines.append(f"  {s:6s} f̂ {p['test_rmse'][s]:.4f}  floor {p['noise_floor_rmse'][s]:.4f}"
                     f"  |f̂−f| {p['model_error_rmse'][s]:.4f}")
    hdr = (f"{'case':22s} {'model':15s} {'mean CA50':>9s} {'IMEP':>7s} {'std CA50':>8s} "
           f"{'IMEP':>6s} {'skew CA50':>9s} {'IMEP':>6s} {'kurt CA50':>9s} {'IMEP':>6s} "
           f"{'corr':>6s} {'MMD2':>8s} {'p':>6s} {'energy':>7s}")
    lines.append(hdr)

    def row(case: str, name: str, r: dict[str, Any]) -> str:
        p = r.get("mmd2_p_value")
        k = r.get("mmd2")
        extra = (f" {k if k is not None else float('nan'):8.5f} "
                 f"{p if p is not None else float('nan'):6.3f} "
                 f"{r['energy_distance']:7.4f}" if "mmd2" in r else "")
        return (f"{case:22s} {name:15s} {r['mean'][0]:9.3f} {r['mean'][1]:7.4f} "
                f"{r['std'][0]:8.3f} {r['std'][1]:6.4f} {r['skewness'][0]:9.2f} "
                f"{r['skewness'][1]:6.2f} {r['kurtosis'][0]:9.2f} {r['kurtosis'][1]:6.2f} "
                f"{r['corr']:6.2f}" + extra)

    m = summary["marginal"]
    lines.append(row("marginal", "test data", m["truth"]))
    for name, r in m["models"].items():
        lines.append(row("marginal", name, r))
    pv = [tuple(q) for q in summary["config"].get("p_value_points", [])]
    for e in summary["conditional"]:
        if pv and not any(np.allclose(e["state"], q) for q in pv):
            continue  # the rest of the grid: in the fidelity table below
        case = f"({e['state'][0]:g}, {e['state'][1]:g}) b={e['stress']:.2f}" if e.get(
            "stress") is not None else f"({e['state'][0]:g}, {e['state'][1]:g})"
        lines.append(row(case, "truth r(x,w)", e["truth"]))
        for name, r in e["models"].items():
            lines.append(row(case, name, r))
        if e.get("data_near"):
            lines.append(row(case, f"data near n={e['n_data_near']}", e["data_near"]))
    d = summary["done_criterion"]
    for name in [k for k in d if isinstance(d[k], dict) and "passed" in d[k]]:
        if name in d:
            r = d[name]
            lines.append(f"done criterion at {tuple(d['point'])} [{name}]: CA50 std "
                         f"{r['ca50_std']:.3f} vs truth {d['truth_ca50_std']:.3f} "
                         f"({100 * r['ca50_std_rel_error']:+.1f} %), corr {r['corr']:.2f} vs "
                         f"{d['truth_corr']:.2f} -> {'PASS' if r['passed'] else 'FAIL'}")
    if "fidelity" in summary:
        lines.append(format_fidelity(summary))
    return "\n".join(lines)


def format_fidelity(summary: dict[str, Any]) -> str:
    """The grid table (per state: truth and each uncertainty model's CA50 / IMEP std, CA50
    skewness, lobe share, mean, energy distance) and the worst case of each target."""
    names = [*summary["uncertainty_models"], "gaussian"]
    lines = [f"conditional fidelity over the grid (vs the engine's r(x, w); std relative to "
             f"the truth; '*' = core state): models {', '.join(names)}"]
    lines.append(f"{'state':13s} {'model':14s} {'std CA50':>8s} {'IMEP':>7s} {'skew':>6s} "
                 f"{'P(>5)':>7s} {'mean':>7s} {'energy':>7s}")
    for e in summary["conditional"]:
        if not e.get("on_grid"):
            continue
        t = e["truth"]
        st = f"({e['state'][0]:g}, {e['state'][1]:g}){'*' if e.get('core') else ''}"
        lines.append(f"{st:13s} {'truth':14s} {t['std'][0]:8.3f} {t['std'][1]:7.4f} "
                     f"{t['skewness'][0]:+6.2f} {t['p_ca50_gt_5']:7.4f} {t['mean'][0]:+7.3f} "
                     f"{e['models']['truth_resample']['energy_distance']:7.4f}")
        for k in names:
            r = e["models"][k]
            lines.append(f"{'':13s} {k:14s} {100 * (r['std_ratio'][0] - 1):+7.1f}% "
                         f"{100 * (r['std_ratio'][1] - 1):+6.1f}% "
                         f"{r['skewness'][0] - t['skewness'][0]:+6.2f} "
                         f"{r['p_ca50_gt_5']:7.4f} {r['mean'][0]:+7.3f} "
                         f"{r['energy_distance']:7.4f}")
    for k, f in summary["fidelity"].items():
        parts = []
        for key, v in f.items():
            if isinstance(v, dict) and "worst" in v and v["worst"] is not None:
                parts.append(f"{key} {v['worst']:.3f}/{v['limit']:g}"
                             f"{'' if v['passed'] else '!'}")
        lines.append(f"targets [{k}]: {'PASS' if f['passed'] else 'FAIL'}  " + ", ".join(parts))
    vw = summary.get("visit_weighted_energy")
    if vw:
        lines.append("visit-weighted energy distance (" + vw["weights_provenance"] + "): "
                     + ", ".join(f"{k} {v:.4f}" for k, v in vw["models"].items()
                                 if v is not None))
    return "\n".join(lines)
