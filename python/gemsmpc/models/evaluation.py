"""Evaluation of the residual models against data and, for a plant that provides its true
residual law (:func:`gemsmpc.models.truth.truth_law`), against that law.

Everything is indexed and labelled from the models' System: f̂'s errors per state (keyed by
the state labels), the residual statistics per residual state (the ``scale`` keyed by their
labels). Residual samples are compared in *scaled units*: each component divided by the
training residual std (physical), so the components weigh alike. Statistics:

- moments per component (mean, std, skewness, excess kurtosis) and, for n_r ≥ 2, the
  correlation of the first two components, on all samples (10,000 per set by default);
- MMD² (unbiased U-statistic), Gaussian kernel k(a, b) = exp(−‖a − b‖² / (2 h²)) with a fixed
  bandwidth h = 1 scaled unit (fixed rather than median-heuristic so that rows are
  comparable), on a random subsample of ``n_kernel`` (4,000) per set (the full 10k × 10k
  kernel costs ~7 s per row on the shared 2-core machine);
- permutation p-value of that MMD² from ``n_permutations`` (200) random relabellings of a
  pooled subsample of ``n_perm_subsample`` (1,000) per set: p = (1 + #{perm ≥ obs}) /
  (1 + n_perm), so the smallest reportable p is 1/201 ≈ 0.005;
- energy distance 2 E‖X − Y‖ − E‖X − X'‖ − E‖Y − Y'‖ (Székely's squared form, U-statistics
  for the within-set terms) on the same ``n_kernel`` subsample.

Cases: (a) marginal (every system) — one model draw at each usable test state vs the test
residuals (y = x_{k+1} − f̂); with a true law, that law at the same states (``engine`` row)
shows what a perfect uncertainty model would score, given f̂'s error. (b) conditional (true
law only) — at fixed states, ``n_samples`` model draws vs ``n_samples`` draws of the true
r(x, w) with fresh w ~ N(0, I_{noise_dim}); ``truth_resample`` (a second independent truth
draw) is the sampling floor of every statistic; the engine's fidelity grid and targets
(:mod:`gemsmpc.models.engine_fidelity`), the lobe share and the done criterion. (c) both for the
uncertainty model and the Gaussian model. The f̂ noise floor uses the true law's f, else the
plant's ``mean(x, u)`` if it has one.

Conditional states and grid (:func:`evaluation_states`; ``EvaluationConfig.points`` None):

- the shipped virtual engine (:func:`gemsmpc.experiments.start.is_shipped_engine`): its
  fixed states, fidelity grid, targets, lobe share, visit weights and done criterion
  (:mod:`gemsmpc.models.engine_fidelity`, every number the engine's);
- any other plant with a true law: the conditional states (with p-values and figures) are
  the median residual state of the usable training records at each campaign operating
  point (records within ``operating_tolerance`` of the point; all usable training records
  if the system declares none), then ``reference.start`` if the system gives explicit
  values; the grid is the product of the 10 %, 50 % and 90 % quantiles of each residual
  state over the usable training records, keeping the nodes with at least
  :data:`GRID_MIN_NEAR` usable training records "near" them (and at most
  :data:`GRID_MAX_NODES`, those with the most records). "Near": within
  :data:`NEAR_SHARE` of each residual state's box span. The grid's summary
  (``grid_fidelity``) is per model the largest |std ratio − 1| of each residual state and
  the mean energy distance over the nodes, with the truth-resample floor; no targets.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from concurrent.futures import Future
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from gemsmpc.models import engine_fidelity as fidelity
from gemsmpc.models.bundle import Models
from gemsmpc.models.engine_fidelity import (
    ALL_POINTS,
    GRID_POINTS,
    PAPER_POINTS,
    done_criterion,
    format_fidelity,
)
from gemsmpc.models.evaluation_draws import (
    DEFAULT_WORKERS,
    Tasks,
    draw_lobe_law,
    draw_lobe_model,
    draw_model,
    truth_at,
)
from gemsmpc.models.networks import F64
from gemsmpc.models.normalisation import take_residual
from gemsmpc.models.training import (
    MIN_TEST_RECORDS,
    DatasetLike,
    data_arrays,
    residuals,
    rmse_per_state,
    usable_mask,
)
from gemsmpc.progress import progress_bar

__all__ = ["ALL_POINTS", "GRID_POINTS", "PAPER_POINTS", "Evaluation", "EvaluationConfig",
           "done_criterion", "evaluate_models", "format_fidelity", "format_table"]
_BLOCK = 2048


@dataclass(frozen=True)
class EvaluationConfig:
    """Sizes, kernel and states of the evaluation (see module docstring)."""

    n_samples: int = 100_000
    n_kernel: int = 2_000
    n_perm_subsample: int = 1_000
    n_permutations: int = 200
    bandwidth: float = 1.0
    #: half-widths of "data near" a state, per residual state (None: the system's rule,
    #: :func:`evaluation_states`)
    near_tolerance: tuple[float, ...] | None = None
    #: conditional states (None: the system's, :func:`evaluation_states`)
    points: tuple[tuple[float, ...], ...] | None = None
    #: conditional states with a permutation p-value (the others: None, to save time; None:
    #: the system's)
    p_value_points: tuple[tuple[float, ...], ...] | None = None
    n_figure_samples: int = 20_000
    #: draws for the lobe shares (`engine_fidelity`) at the states where the truth's share in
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


# --- the conditional states ---------------------------------------------------------------

#: "Near" a conditional state: within this share of each residual state's box span.
NEAR_SHARE = 0.1
#: Quantiles of each residual state (usable training records) spanning the generic grid.
GRID_QUANTILES = (0.1, 0.5, 0.9)
#: A grid node is kept if at least this many usable training records are near it.
GRID_MIN_NEAR = 20
#: At most this many grid nodes (those with the most records near them).
GRID_MAX_NODES = 81


@dataclass(frozen=True)
class EvaluationStates:
    """The conditional states of an evaluation: ``points`` (all, in order), ``p_value_points``
    (with a permutation p-value), ``figure_points`` (kept for the figures), ``grid`` (the
    fidelity grid), ``near_tolerance`` (per residual state) and ``rule`` (a sentence)."""

    points: tuple[tuple[float, ...], ...]
    p_value_points: tuple[tuple[float, ...], ...]
    figure_points: tuple[tuple[float, ...], ...]
    grid: tuple[tuple[float, ...], ...]
    near_tolerance: tuple[float, ...]
    rule: str
    engine: bool


def _near(xr: F64, point: F64, tol: F64) -> Any:
    return np.all(np.abs(xr - point) <= tol, axis=1)


def evaluation_states(system: Any, xr_train: F64) -> EvaluationStates:
    """The conditional states and grid of ``system`` (module docstring), from the residual
    states ``xr_train`` (m, n_r) of its usable training records (unused for the shipped
    engine, whose states are fixed)."""
    from gemsmpc.experiments.start import is_shipped_engine

    if is_shipped_engine(system):
        return EvaluationStates(ALL_POINTS, PAPER_POINTS + GRID_POINTS, PAPER_POINTS,
                                fidelity.grid_points(), fidelity.NEAR_TOLERANCE,
                                "the virtual engine's fixed states and grid "
                                "(gemsmpc.models.engine_fidelity)", True)
    d = system.dims
    res = list(d.residual)
    span = (system.x_high - system.x_low)[res]
    tol = NEAR_SHARE * span
    xr = np.asarray(xr_train, dtype=np.float64).reshape(-1, d.n_r)
    pts: list[tuple[float, ...]] = []

    def add(p: Any) -> None:
        q = tuple(float(v) for v in np.asarray(p, dtype=np.float64))
        if not any(np.allclose(q, r) for r in pts):
            pts.append(q)

    cp = system.campaign
    if cp.operating_points:
        idx = [system.state_names.index(n) for n in cp.operating_states]
        full = np.full((xr.shape[0], d.n_x), np.nan)
        full[:, res] = xr
        for op in cp.operating_points:
            cols = [full[:, i] for i in idx]
            band = np.ones(xr.shape[0], dtype=bool)
            for c, v, t in zip(cols, op, cp.operating_tolerance, strict=True):
                band &= np.abs(c - v) <= t
            if band.any():
                add(np.median(xr[band], axis=0))
    elif len(xr):
        add(np.median(xr, axis=0))
    start = system.reference.start
    if not isinstance(start, str):
        add(np.asarray(start, dtype=np.float64)[res])
    conditional = tuple(pts)
    grid: list[tuple[tuple[float, ...], int]] = []
    if len(xr):
        qs = np.quantile(xr, GRID_QUANTILES, axis=0)  # (n_q, n_r)
        mesh = np.stack(np.meshgrid(*[qs[:, j] for j in range(d.n_r)], indexing="ij"), -1)
        for node in mesh.reshape(-1, d.n_r):
            n = int(_near(xr, node, tol).sum())
            if n >= GRID_MIN_NEAR:
                grid.append((tuple(float(v) for v in node), n))
        if len(grid) > GRID_MAX_NODES:
            keep = sorted(range(len(grid)), key=lambda i: -grid[i][1])[:GRID_MAX_NODES]
            grid = [grid[i] for i in sorted(keep)]
    nodes = tuple(g for g, _ in grid)
    rule = (f"conditional states: the median residual state of the usable training records at "
            f"each campaign operating point, then the reference start; grid: quantiles "
            f"{', '.join(f'{q:g}' for q in GRID_QUANTILES)} of each residual state, nodes with "
            f">= {GRID_MIN_NEAR} records within {NEAR_SHARE:g} of each box span")
    return EvaluationStates(conditional + nodes, conditional, conditional, nodes,
                            tuple(float(t) for t in tol), rule, False)


def grid_fidelity(conditional: list[dict[str, Any]], names: list[str],
                  labels: list[str]) -> dict[str, Any]:
    """Per model (and the truth resample): the largest |std ratio − 1| of each residual state
    over the grid nodes and the mean energy distance there (a system without the engine's
    targets)."""
    grid = [e for e in conditional if e.get("on_grid")]
    out: dict[str, Any] = {"n_nodes": len(grid), "models": {}}
    for k in [*names, "gaussian", "truth_resample"]:
        rows = [e["models"][k] for e in grid if k in e["models"]]
        if not rows:
            continue
        ratios = np.abs(np.array([r["std_ratio"] for r in rows]) - 1.0)
        out["models"][k] = {
            "max_std_error": dict(zip(labels, ratios.max(0).tolist(), strict=True)),
            "mean_energy_distance": float(np.mean([r["energy_distance"] for r in rows])),
        }
    return out


def format_grid_fidelity(g: Mapping[str, Any]) -> str:
    lines = [f"conditional fidelity over the grid ({g['n_nodes']} nodes; vs the true r(x, w)): "
             "largest |std ratio - 1| per residual state, mean energy distance"]
    for k, r in g["models"].items():
        errs = ", ".join(f"{lab} {100 * v:.1f}%" for lab, v in r["max_std_error"].items())
        lines.append(f"  {k:15s} {errs}; energy {r['mean_energy_distance']:.4f}")
    return "\n".join(lines)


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
    labels = permutation_labels(a.shape[0], b.shape[0], n_permutations, rng)
    return _permutation_stat(a, b, bandwidth, labels)


def permutation_labels(n: int, m: int, n_permutations: int,
                       rng: np.random.Generator) -> F64:
    """The permutation test's labels (n + m, n_permutations + 1): column 0 the observed
    split (the first n are a's), each further column a random relabelling."""
    labels = np.zeros((n + m, n_permutations + 1))
    labels[:n, 0] = 1.0
    for j in range(1, n_permutations + 1):
        labels[rng.permutation(n + m)[:n], j] = 1.0
    return labels


def _permutation_stat(a: F64, b: F64, bandwidth: float, labels: F64) -> tuple[float, float]:
    """`mmd_permutation_test` given its labels (`permutation_labels`)."""
    n, m = a.shape[0], b.shape[0]
    n_permutations = labels.shape[1] - 1
    z = np.concatenate([a, b])
    sq = (z * z).sum(1)
    d2 = np.maximum(sq[:, None] + sq[None, :] - 2.0 * z @ z.T, 0.0)
    np.fill_diagonal(d2, 0.0)
    k = np.exp((-0.5 / bandwidth**2) * d2)
    ka = k @ labels
    krow = k.sum(1)
    sxx = (labels * ka).sum(0)
    sxy = ((1.0 - labels) * ka).sum(0)
    syy = krow.sum() - sxx - 2.0 * sxy
    stat = (sxx - n) / (n * (n - 1)) + (syy - m) / (m * (m - 1)) - 2.0 * sxy / (n * m)
    p = (1.0 + np.count_nonzero(stat[1:] >= stat[0])) / (1.0 + n_permutations)
    return float(stat[0]), float(p)


def law_stats(s: F64, lobe: bool = True) -> dict[str, Any]:
    """:func:`moments` of residual samples (n, n_r) and (``lobe``, the engine's) the lobe
    share :func:`gemsmpc.models.engine_fidelity.lobe_share`."""
    if not lobe:
        return moments(s)
    return {**moments(s), fidelity.LOBE_KEY: fidelity.lobe_share(s)}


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
    return _subsample_with(truth, rng.permutation(truth.shape[0]), scale, cfg, kernel)


def _subsample_with(truth: F64, it: np.ndarray, scale: F64, cfg: EvaluationConfig,
                    kernel: bool, std: Any = None) -> TruthSubsample:
    """`truth_subsample` given its permutation ``it`` of the truth's rows (and the truth's
    std, if its moments are computed already)."""
    if it.shape != (truth.shape[0],):
        raise ValueError(f"truth subsample: {it.shape[0]} indices for {truth.shape[0]} draws")
    ts = truth / scale
    sub = ts[it[:cfg.n_kernel]]
    return TruthSubsample(sub, ts[it[:cfg.n_perm_subsample]],
                          _pair_sums(sub, sub, cfg.bandwidth, True, kernel), kernel,
                          np.asarray(moments(truth)["std"] if std is None else std))


def compare(truth: F64 | TruthSubsample, model: F64, scale: F64, cfg: EvaluationConfig,
            rng: np.random.Generator, p_value: bool = True, lobe: bool = True) -> dict[str, Any]:
    """Statistics of model samples against truth samples (both (n, n_r) physical, or the
    truth as a :class:`TruthSubsample`); ``p_value=False`` skips the permutation test
    (``mmd2_p_value`` None). With a TruthSubsample made with ``kernel=False`` the MMD² is
    None (energy distance only). ``lobe``: with the engine's lobe share."""
    t = truth if isinstance(truth, TruthSubsample) else truth_subsample(truth, scale, cfg, rng)
    model = _as2("model", model)
    d = _compare_draws(t.perm_ts.shape[0], model.shape[0], cfg, rng, p_value)
    return _compare_with(t, model, scale, cfg, d, lobe)


@dataclass(frozen=True)
class _CompareDraws:
    """The random part of one `compare`: the model rows' permutation and the permutation
    test's labels (None: no p-value)."""

    im: np.ndarray
    labels: F64 | None


def _compare_draws(n_truth_perm: int, n: int, cfg: EvaluationConfig, rng: np.random.Generator,
                   p_value: bool) -> _CompareDraws:
    """`compare`'s draws for n model rows against a truth subsample whose permutation-test
    part has ``n_truth_perm`` rows, in `compare`'s order."""
    im = rng.permutation(n)
    labels = (permutation_labels(n_truth_perm, min(cfg.n_perm_subsample, n),
                                 cfg.n_permutations, rng) if p_value else None)
    return _CompareDraws(im, labels)


def _compare_with(t: TruthSubsample, model: F64, scale: F64, cfg: EvaluationConfig,
                  d: _CompareDraws, lobe: bool) -> dict[str, Any]:
    """`compare` given its draws (`_compare_draws`)."""
    if model.shape[0] != d.im.shape[0]:
        raise ValueError(f"compare: drawn for {d.im.shape[0]} model rows, got {model.shape[0]}")
    ms = model / scale
    mmd, energy = kernel_and_energy(t.ts, ms[d.im[:cfg.n_kernel]], cfg.bandwidth, t.kernel,
                                    t.self_sums)
    p = None
    if d.labels is not None:
        _, p = _permutation_stat(t.perm_ts, ms[d.im[:cfg.n_perm_subsample]], cfg.bandwidth,
                                 d.labels)
    mo = law_stats(model, lobe)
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


def true_law(system: Any) -> Any:
    """The system's true residual law (:func:`gemsmpc.models.truth.truth_law`), or None if
    its plant has none."""
    from gemsmpc.models.truth import has_truth_law

    plant = system.make_plant()
    return plant.residual_law() if has_truth_law(plant) else None


def _plant_mean(system: Any) -> Any:
    """A vectorised f(x (m, n_x), u (m, n_u)) -> (m, n_x) from the plant's mean(x, u), or
    None if the plant has no mean."""
    from gemsmpc.plant.interface import has_mean

    plant = system.make_plant()
    if not has_mean(plant):
        return None

    def f(x: F64, u: F64) -> F64:
        return np.array([np.asarray(plant.mean(xi.copy(), ui.copy()), dtype=np.float64)
                         for xi, ui in zip(x, u, strict=True)]).reshape(x.shape)

    return f


def evaluate_models(
    models: Models,
    ds: DatasetLike,
    engine: Any = None,
    config: EvaluationConfig | None = None,
    progress: bool = False,
    others: Mapping[str, Any] | None = None,
    workers: int | None = None,
) -> Evaluation:
    """Evaluate f̂, the uncertainty model and the Gaussian model of ``models.system`` (see
    module docstring).

    Rows are keyed by the uncertainty model's type (``models.uncertainty.kind``: energy,
    wae, wae-paper, truth), then ``others`` (further uncertainty models by name, e.g. of a
    comparison), then ``gaussian``. ``engine``: the true residual law, with ``f(x, u) ->
    (..., n_x)`` and ``residual(x (..., n_r), w (..., noise_dim)) -> (..., n_r)`` (default:
    the system's plant's, if it has one; without one only f̂'s errors and the marginal case
    are evaluated). Deterministic for a fixed ``config.seed``: ``workers`` (threads for the
    conditional states' work; None: `evaluation_draws.DEFAULT_WORKERS`) changes no bit.
    """
    cfg = config or EvaluationConfig()
    system = models.system
    dims = system.dims
    res_labels = [system.state_labels[i] for i in dims.residual]
    eng = engine if engine is not None else true_law(system)
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 0xE7A1]))
    usable = usable_mask(ds, system)
    is_train = np.asarray(ds.is_train, dtype=bool)
    x, u, xn = data_arrays(ds, system)
    tr, te = usable & is_train, usable & ~is_train
    if te.sum() < MIN_TEST_RECORDS:
        raise ValueError(f"evaluation needs at least {MIN_TEST_RECORDS} usable test records, "
                         f"got {int(te.sum())}")
    pred = models.prediction
    y_all = np.full((x.shape[0], dims.n_r), np.nan)
    y_all[usable] = residuals(pred, x[usable], u[usable], xn[usable])
    scale = y_all[tr].std(0)
    y_te = y_all[te]

    fhat = pred.predict(x[te], u[te])
    prediction: dict[str, Any] = {
        "n_test": int(te.sum()),
        "test_rmse": rmse_per_state(xn[te] - fhat, system),
    }
    mean_f = eng.f if eng is not None else _plant_mean(system)
    if mean_f is not None:
        fx = np.asarray(mean_f(x[te], u[te]))
        prediction["noise_floor_rmse"] = rmse_per_state(xn[te] - fx, system)
        prediction["model_error_rmse"] = rmse_per_state(fhat - fx, system)
        prediction["note"] = (fidelity.NOISE_FLOOR_NOTE if eng is not None else
                              "noise floor = RMSE of the plant's own mean(x, u) on the same "
                              "records")
    n_noise = dims.noise_dim

    unc: dict[str, Any] = {row_name(models.uncertainty.kind): models.uncertainty,
                           **dict(others or {})}
    names = list(unc)
    if {"gaussian", "engine", "truth_resample", "truth"} & set(unc):
        raise ValueError(f"uncertainty model names {names} clash with the fixed rows")
    gen: dict[str, Callable[[F64, np.random.Generator], F64]] = {
        **{k: (lambda xs, r, mdl=mdl: mdl.generate(xs, r)) for k, mdl in unc.items()},
        "gaussian": lambda xs, r: models.gaussian.generate(xs, r),
    }
    if eng is not None:
        gen["engine"] = lambda xs, r: np.asarray(
            eng.residual(take_residual(xs, dims.residual), r.standard_normal((len(xs),
                                                                              n_noise)))
        )
    xr_train = take_residual(x[tr], dims.residual)
    est = evaluation_states(system, xr_train)
    is_engine = est.engine
    with_lobe = eng is not None and is_engine
    points = (cfg.points if cfg.points is not None else est.points) if eng is not None else ()
    p_points = cfg.p_value_points if cfg.p_value_points is not None else est.p_value_points
    figure_points = est.figure_points if cfg.points is None else tuple(
        p for p in points if any(np.allclose(p, q) for q in PAPER_POINTS))
    grid_nodes = est.grid
    near_tol = (cfg.near_tolerance if cfg.near_tolerance is not None else
                est.near_tolerance)
    total = len(gen) + len(points) * (len(unc) + 2)
    bar = progress_bar(enabled=progress, total=total, desc="evaluation", unit="row", leave=False)
    marginal_rows: dict[str, Any] = {}
    samples: dict[str, Any] = {"marginal": {"truth": y_te}, "conditional": []}
    for name, g in gen.items():
        s = g(x[te], rng)
        samples["marginal"][name] = s
        marginal_rows[name] = compare(y_te, s, scale, cfg, rng, lobe=with_lobe)
        bar.update()
    marginal = {"n_states": int(te.sum()), "truth": moments(y_te), "models": marginal_rows,
                "truth_label": "test residuals y = x_{k+1} - f̂(x_k, u_k)"}

    conditional = []
    cores: dict[int, Any] = {}
    tol = np.asarray(near_tol, dtype=np.float64)
    n = cfg.n_samples
    n_truth_perm = min(cfg.n_perm_subsample, n)
    thr = fidelity.LOBE_THRESHOLD
    with Tasks(DEFAULT_WORKERS if workers is None else workers) as tasks:
        for point in points:
            xc = np.asarray(point, dtype=np.float64)
            if xc.shape != (dims.n_r,):
                raise ValueError(f"evaluation state {list(point)}: expected {dims.n_r} values "
                                 f"(n_r = {dims.n_r}: {', '.join(res_labels)})")
            # Every draw of this state now, in one fixed order; the work on the draws on the
            # tasks' threads (`gemsmpc.models.evaluation_draws`): the same bits either way.
            truth_f = tasks.submit(truth_at, eng, xc, rng.standard_normal((n, n_noise)))
            row_f = {k: tasks.submit(draw_model(mdl, xc, n, rng, cores))
                     for k, mdl in unc.items()}
            row_f["gaussian"] = tasks.submit(draw_model(models.gaussian, xc, n, rng, cores))
            row_f["truth_resample"] = tasks.submit(truth_at, eng, xc,
                                                   rng.standard_normal((n, n_noise)))
            stats_f = tasks.submit(_stats_after, truth_f, with_lobe)
            # MMD² and its p-value at the p-value states; the energy distance everywhere
            with_p = any(np.allclose(xc, q) for q in p_points)
            tsub_f = tasks.submit(_subsample_after, truth_f, stats_f, rng.permutation(n), scale,
                                  cfg, with_p)
            cmp_f = {name: tasks.submit(_compare_after, tsub_f, f, scale, cfg,
                                        _compare_draws(n_truth_perm, n, cfg, rng, with_p),
                                        with_lobe)
                     for name, f in row_f.items()}
            near = usable & np.all(np.abs(take_residual(x, dims.residual) - xc) <= tol, axis=1)
            entry: dict[str, Any] = {
                "state": xc.tolist(),
                "on_grid": (fidelity.on_grid(xc) if is_engine else
                            any(np.allclose(xc, q) for q in grid_nodes)),
                "core": fidelity.is_core(xc) if is_engine else False,
                "stress": float(np.asarray(eng.stress(xc))) if hasattr(eng, "stress") else None,
                "truth": stats_f.result(),
                "models": {},
                "n_data_near": int(near.sum()),
                "data_near": law_stats(y_all[near], with_lobe) if near.sum() >= 2 else None,
            }
            lobe_f = None
            if (with_lobe and cfg.n_lobe_samples > n
                    and entry["truth"][fidelity.LOBE_KEY] >= cfg.lobe_min_share):
                nl = cfg.n_lobe_samples
                lobe_f = {
                    "truth": tasks.submit(draw_lobe_law(eng, xc, nl, rng, n_noise, thr)),
                    **{k: tasks.submit(draw_lobe_model(mdl, xc, nl, rng, cores, thr))
                       for k, mdl in unc.items()},
                    "gaussian": tasks.submit(draw_lobe_model(models.gaussian, xc, nl, rng,
                                                             cores, thr)),
                    "truth_resample": tasks.submit(draw_lobe_law(eng, xc, nl, rng, n_noise,
                                                                 thr)),
                }
            for name, f in cmp_f.items():
                entry["models"][name] = f.result()
                bar.update()
            if lobe_f is not None:
                entry["truth"][fidelity.LOBE_KEY] = lobe_f["truth"].result()
                for k, f in lobe_f.items():
                    if k != "truth":
                        entry["models"][k][fidelity.LOBE_KEY] = f.result()
                entry["n_lobe_samples"] = cfg.n_lobe_samples
            conditional.append(entry)
            if any(np.allclose(xc, q) for q in figure_points):
                k = cfg.n_figure_samples
                samples["conditional"].append({"state": xc, "truth": truth_f.result()[:k],
                                               **{nm: f.result()[:k] for nm, f in row_f.items()},
                                               "data_near": y_all[near]})
    bar.close()

    units = ", ".join(system.state_units[i] for i in dims.residual)
    summary: dict[str, Any] = {
        "config": {**asdict(cfg), "points": [list(p) for p in points],
                   "p_value_points": [list(p) for p in p_points],
                   "near_tolerance": list(near_tol)},
        "states_rule": est.rule if cfg.points is None else "given (EvaluationConfig.points)",
        "units": f"moments in physical units ({units}); MMD2 / energy in scaled units",
        "scale": dict(zip(res_labels, scale.tolist(), strict=True)),
        "prediction": prediction,
        "marginal": marginal,
        "conditional": conditional,
        "uncertainty_models": names,
        "labels": {k: _label(k) for k in [*names, "gaussian"]},
    }
    if eng is not None and not is_engine:
        summary["grid_fidelity"] = grid_fidelity(conditional, names, res_labels)
    if eng is not None and is_engine:
        # the true law's fidelity protocol (the engine's grid and targets)
        summary["fidelity"] = {k: fidelity.check(conditional, k,
                                                 ceiling=k.startswith(TRUTH_ROW))
                               for k in names}
        summary["visit_weighted_energy"] = fidelity.visit_weighted(conditional,
                                                                   [*names, "gaussian"])
        summary["done_criterion"] = done_criterion(conditional)
    summary["system"] = {"name": system.name, "version": system.version,
                         "digest": system.digest()}
    summary["residual_states"] = [system.state_names[i] for i in dims.residual]
    summary["residual_labels"] = res_labels
    summary["true_law"] = eng is not None
    return Evaluation(summary, samples)


def _stats_after(truth_f: Future[F64], lobe: bool) -> dict[str, Any]:
    return law_stats(truth_f.result(), lobe)


def _subsample_after(truth_f: Future[F64], stats_f: Future[dict[str, Any]], it: np.ndarray,
                     scale: F64, cfg: EvaluationConfig, kernel: bool) -> TruthSubsample:
    # the truth's std from its law_stats (the same moments), not computed a second time
    return _subsample_with(_as2("truth", truth_f.result()), it, scale, cfg, kernel,
                           stats_f.result()["std"])


def _compare_after(tsub_f: Future[TruthSubsample], row_f: Future[F64], scale: F64,
                   cfg: EvaluationConfig, d: _CompareDraws, lobe: bool) -> dict[str, Any]:
    return _compare_with(tsub_f.result(), _as2("model", row_f.result()), scale, cfg, d, lobe)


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


def format_table(summary: dict[str, Any]) -> str:
    """A plain-text table of the main rows (marginal and the conditional points), labelled
    from the summary's residual states (the keys of ``scale``)."""
    lines = []
    p = summary["prediction"]
    labels = list(summary["scale"])
    if "noise_floor_rmse" in p:
        lines.append("f̂ test RMSE vs noise floor (engine f) and model error |f̂ − f|:"
                     if summary.get("true_law", True) else
                     "f̂ test RMSE vs noise floor (plant mean) and model error |f̂ − f|:")
        for s in p["test_rmse"]:
            lines.append(f"  {s:6s} f̂ {p['test_rmse'][s]:.4f}  floor "
                         f"{p['noise_floor_rmse'][s]:.4f}  |f̂−f| {p['model_error_rmse'][s]:.4f}")
    else:
        lines.append("f̂ test RMSE (the plant has no mean: no noise floor):")
        for s in p["test_rmse"]:
            lines.append(f"  {s:6s} f̂ {p['test_rmse'][s]:.4f}")
    # columns per statistic: (first component, further components) widths and formats
    stats = (("mean", 9, 7, ".3f", ".4f"), ("std", 8, 6, ".3f", ".4f"),
             ("skew", 9, 6, ".2f", ".2f"), ("kurt", 9, 6, ".2f", ".2f"))
    keys = {"mean": "mean", "std": "std", "skew": "skewness", "kurt": "kurtosis"}
    corr = len(labels) >= 2
    hdr = f"{'case':22s} {'model':15s}"
    for name, w0, w1, _, _ in stats:
        for j, lab in enumerate(labels):
            hdr += f" {f'{name} {lab}' if j == 0 else lab:>{w0 if j == 0 else w1}s}"
    hdr += (f" {'corr':>6s}" if corr else "") + f" {'MMD2':>8s} {'p':>6s} {'energy':>7s}"
    lines.append(hdr)

    def row(case: str, name: str, r: dict[str, Any]) -> str:
        p = r.get("mmd2_p_value")
        k = r.get("mmd2")
        extra = (f" {k if k is not None else float('nan'):8.5f} "
                 f"{p if p is not None else float('nan'):6.3f} "
                 f"{r['energy_distance']:7.4f}" if "mmd2" in r else "")
        text = f"{case:22s} {name:15s}"
        for stat, w0, w1, f0, f1 in stats:
            for j, v in enumerate(r[keys[stat]]):
                text += f" {v:{w0 if j == 0 else w1}{f0 if j == 0 else f1}}"
        return text + (f" {r['corr']:6.2f}" if corr else "") + extra

    m = summary["marginal"]
    lines.append(row("marginal", "test data", m["truth"]))
    for name, r in m["models"].items():
        lines.append(row("marginal", name, r))
    pv = [tuple(q) for q in summary["config"].get("p_value_points", [])]
    for e in summary["conditional"]:
        if pv and not any(np.allclose(e["state"], q) for q in pv):
            continue  # the rest of the grid: in the fidelity table below
        st = ", ".join(f"{v:g}" for v in e["state"])
        case = f"({st}) b={e['stress']:.2f}" if e.get("stress") is not None else f"({st})"
        lines.append(row(case, "truth r(x,w)", e["truth"]))
        for name, r in e["models"].items():
            lines.append(row(case, name, r))
        if e.get("data_near"):
            lines.append(row(case, f"data near n={e['n_data_near']}", e["data_near"]))
    if "done_criterion" in summary:
        lines.extend(fidelity.format_done_criterion(summary["done_criterion"]))
    if "fidelity" in summary:
        lines.append(format_fidelity(summary))
    if "grid_fidelity" in summary:
        lines.append(format_grid_fidelity(summary["grid_fidelity"]))
    return "\n".join(lines)
