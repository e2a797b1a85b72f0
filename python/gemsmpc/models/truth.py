"""Truth ceiling: a decoder distilled from the plant's true residual law r(x, w).

Only for a plant that provides its true residual law (:func:`truth_law`: the plant's
``residual_law()``, an object with ``residual(x, w)`` and ``f(x, u)``; of the shipped systems
only the virtual engine has one); any other system's ``truth`` is refused with one line.

Not a model that could be learned from bench data: it regresses a decoder of the same size
and interface as the learned generators (``[w (n_w), x_n[residual]] → residual``, 3 × 30
SiLU by default) on the plant's true residual r(x, w) for the *same* w (supervised, MSE on
residual z-scores), so it is the ceiling of what any generator of this size can give the
OCP. Labelled `LABEL` wherever it appears.

Training pairs are drawn fresh every epoch: ``states_per_epoch`` conditioning states, a
share ``uniform_share`` uniform over ``state_box`` (one interval per residual state; None:
the law's ``TRUTH_STATE_BOX`` if it declares one, its plant's closed-loop operating region
and boundary with a margin, else the range of the usable training states) and the rest
resampled from the usable training states; one w ~ N(0, I_{n_w}) per state; target r(x, w)
from the law's ``residual``.

A law whose residual is dear per state (the CSTR's conditional mean is a quadrature: 1.7 ms a
state) declares ``TRUTH_POOL = (states, draws)``: the trainer then draws ``states``
conditioning states once (same rule), ``draws`` w per state, evaluates the law once on that
fixed set (``residual`` broadcasts a (P, 1, n) state against (P, draws, n_w) noise, so the
mean is computed once per state) and every epoch resamples ``states_per_epoch`` pairs of it;
the scaling comes from the whole set. The law's pool is capped at ``scale_states`` states;
``TruthConfig.pool`` overrides it (``(0, 0)``: fresh draws).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from gemsmpc.models.energy import DTYPES
from gemsmpc.models.networks import (
    ACTIVATIONS,
    F64,
    MlpSpec,
    build_mlp,
    derive_seed,
    deterministic_torch,
)
from gemsmpc.models.uncertainty import (
    DecoderModel,
    TrainingData,
    UncertaintyType,
    decoder_array_shapes,
    decoder_file_parts,
    decoder_from_file,
)
from gemsmpc.progress import progress_bar

if TYPE_CHECKING:
    from gemsmpc.system import System

SECTION = "truth"
LABEL = "truth ceiling (simulated plants only)"


def has_truth_law(plant: Any) -> bool:
    """True if the plant provides its true residual law (a callable ``residual_law``)."""
    return callable(getattr(plant, "residual_law", None))


def truth_refusal(system: System) -> str:
    """The one-line refusal of the truth ceiling for a system without a true residual law."""
    return (f"uncertainty type 'truth' (the truth ceiling) needs the plant's true residual "
            f"law (a residual_law() method); system {system.name!r} (plant {system.plant}) "
            f"has none")


def truth_law(system: System | None = None, plant: Any = None) -> Any:
    """The true residual law of the system's plant (``plant`` or ``system.make_plant()``):
    ``plant.residual_law()``, an object with ``residual(x (..., n_x|n_r), w (..., n_w)) ->
    (..., n_r)`` and ``f(x, u) -> (..., n_x)``. ValueError (:func:`truth_refusal`, one
    line) if the plant has none."""
    from gemsmpc.models.normalisation import resolve_system

    s = resolve_system(system)
    p = plant if plant is not None else s.make_plant()
    if not has_truth_law(p):
        raise ValueError(truth_refusal(s))
    return p.residual_law()


def system_has_truth_law(system: System | None = None) -> bool:
    """True if the system's plant provides its true residual law."""
    from gemsmpc.models.normalisation import resolve_system

    return has_truth_law(resolve_system(system).make_plant())


@dataclass(frozen=True)
class TruthConfig:
    """Truth-ceiling distillation (see module docstring)."""

    latent_dim: int = 2  # n_w; training takes the system's latent_dim
    decoder_hidden: tuple[int, ...] = (30, 30, 30)
    decoder_activation: str = "silu"
    epochs: int = 600
    states_per_epoch: int = 40_000
    #: states of the one fixed draw that sets the residual scaling
    scale_states: int = 100_000
    batch_size: int = 2048
    learning_rate: float = 1e-2
    learning_rate_final: float = 1e-5
    uniform_share: float = 0.5
    #: one (low, high) per residual state [physical]; None: the law's or the data's (module doc)
    state_box: tuple[tuple[float, float], ...] | None = None
    #: (states, draws per state) of a fixed training set (module doc); None: the law's
    #: ``TRUTH_POOL`` if it declares one, else fresh draws every epoch; (0, 0): fresh draws
    pool: tuple[int, int] | None = None
    dtype: str = "float32"

    def __post_init__(self) -> None:
        object.__setattr__(self, "decoder_hidden", tuple(int(h) for h in self.decoder_hidden))
        box = None if self.state_box is None else tuple(
            tuple(float(v) for v in b) for b in self.state_box)
        object.__setattr__(self, "state_box", box)
        if self.pool is not None:
            pool = tuple(int(v) for v in self.pool)
            object.__setattr__(self, "pool", pool)
            if len(pool) != 2 or not (pool == (0, 0) or (pool[0] >= 2 and pool[1] >= 1)):
                raise ValueError("TruthConfig.pool must be (states >= 2, draws >= 1) or (0, 0)")
        if self.decoder_activation not in ACTIVATIONS:
            raise ValueError(f"TruthConfig.decoder_activation: {self.decoder_activation!r} "
                             f"not in {ACTIVATIONS}")
        if self.dtype not in DTYPES:
            raise ValueError(f"TruthConfig.dtype: {self.dtype!r} not in {tuple(DTYPES)}")
        if self.latent_dim < 1:
            raise ValueError("TruthConfig.latent_dim must be >= 1")
        if (self.epochs < 1 or self.batch_size < 1 or self.states_per_epoch < 2
                or self.scale_states < 2
                or not self.decoder_hidden or min(self.decoder_hidden) < 1):
            raise ValueError("TruthConfig: epochs, batch_size, hidden widths >= 1 and "
                             "states_per_epoch, scale_states >= 2 needed")
        if not (0.0 <= self.uniform_share <= 1.0):
            raise ValueError("TruthConfig.uniform_share must be in [0, 1]")
        if box is not None and (not box or any(len(b) != 2 or not b[0] < b[1] for b in box)):
            raise ValueError("TruthConfig.state_box must be one (low, high) per residual state")
        if not (self.learning_rate > 0 and self.learning_rate_final > 0):
            raise ValueError("TruthConfig: learning rates must be > 0")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["decoder_hidden"] = list(self.decoder_hidden)
        d["state_box"] = None if self.state_box is None else [list(b) for b in self.state_box]
        d["pool"] = None if self.pool is None else list(self.pool)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TruthConfig:
        d = dict(d)
        if "decoder_hidden" in d:
            d["decoder_hidden"] = tuple(d["decoder_hidden"])
        if d.get("state_box") is not None:
            d["state_box"] = tuple(tuple(b) for b in d["state_box"])
        if d.get("pool") is not None:
            d["pool"] = tuple(d["pool"])
        return cls(**d)


@dataclass(frozen=True, eq=False)
class TruthCeilingModel(DecoderModel):
    """The distilled truth ceiling (see module docstring)."""

    KIND = "truth"


def _draw_states(rng: np.random.Generator, x_data: F64, n: int, cfg: TruthConfig) -> F64:
    n_uni = int(round(cfg.uniform_share * n))
    uni = np.column_stack([rng.uniform(lo, hi, n_uni) for lo, hi in cfg.state_box])
    dat = x_data[rng.integers(0, len(x_data), n - n_uni)]
    return np.concatenate([uni, dat])


def train_truth(data: TrainingData, config: TruthConfig, seed: int,
                progress: bool = False) -> tuple[TruthCeilingModel, dict[str, list[float]]]:
    """Distil the true r(x, w) (``data.engine``; None: the default system's law, `truth_law`)
    into a decoder (see module docstring).

    History key ``epoch_mse`` (residual z-score units)."""
    engine = data.engine if data.engine is not None else truth_law(None)
    norm = data.normalisation
    n_r, nw = norm.n_r, config.latent_dim
    x_data = norm.x_from_n(np.asarray(data.xc_n, dtype=np.float64))
    if x_data.ndim != 2 or x_data.shape[1] != n_r or len(x_data) < 1:
        raise ValueError(f"train_truth: need conditioning states (n, {n_r}) = (n, n_r), got "
                         f"{x_data.shape}")
    if config.state_box is None:
        box = getattr(engine, "TRUTH_STATE_BOX", None)
        if box is None:
            box = tuple(zip(x_data.min(0), x_data.max(0), strict=True))
        config = dataclasses.replace(config, state_box=box)
    if len(config.state_box) != n_r:
        raise ValueError(f"TruthConfig.state_box has {len(config.state_box)} intervals, the "
                         f"system has n_r = {n_r} residual states")
    if config.pool is None:
        # the law's pool, at most `scale_states` states (the fixed draw's size: `gemsmpc
        # train --truth-states` shrinks both)
        pool = getattr(engine, "TRUTH_POOL", None)
        if pool is not None:
            pool = (min(int(pool[0]), config.scale_states), int(pool[1]))
        config = dataclasses.replace(config, pool=pool)
    rng = np.random.default_rng(derive_seed(seed, "truth-states"))
    fixed = config.pool is not None and config.pool != (0, 0)
    if fixed:
        # one fixed set: the law once on (P, 1, n_r) states against (P, draws, n_w) noise
        n_states, draws = config.pool
        xp = _draw_states(rng, x_data, n_states, config)
        wp = rng.standard_normal((n_states, draws, nw))
        rp = np.asarray(engine.residual(xp[:, None, :], wp))
        pool_x = np.repeat(xp, draws, axis=0)
        pool_w = wp.reshape(-1, nw)
        pool_y = norm.residual_to_n(rp.reshape(-1, rp.shape[-1]))
        if not np.all(np.isfinite(pool_y)):
            raise ValueError("train_truth: the law's residual is not finite on its pool")
        r_mean, r_std = pool_y.mean(0), pool_y.std(0)
    else:
        # residual scaling from one large fixed draw of the training distribution of states
        x0 = _draw_states(rng, x_data, config.scale_states, config)
        y0 = norm.residual_to_n(np.asarray(engine.residual(
            x0, rng.standard_normal(x0.shape[:-1] + (nw,)))))
        r_mean, r_std = y0.mean(0), y0.std(0)
    dt = DTYPES[config.dtype]
    n = config.states_per_epoch
    bs = min(config.batch_size, n)
    steps = math.ceil(n / bs)
    hist: dict[str, list[float]] = {"epoch_mse": []}
    with deterministic_torch(seed) as gen:
        dec = build_mlp([nw + n_r, *config.decoder_hidden, n_r],
                        config.decoder_activation).to(dt)
        opt = torch.optim.Adam(dec.parameters(), lr=config.learning_rate)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(
            opt, T_max=config.epochs * steps, eta_min=config.learning_rate_final)
        bar = progress_bar(range(config.epochs), enabled=progress,
                           desc="truth ceiling", unit="ep", leave=False)
        for _ in bar:
            if fixed:
                pick = rng.integers(0, len(pool_y), n)
                xs, w, y = pool_x[pick], pool_w[pick], (pool_y[pick] - r_mean) / r_std
            else:
                xs = _draw_states(rng, x_data, n, config)
                w = rng.standard_normal((n, nw))
                y = (norm.residual_to_n(np.asarray(engine.residual(xs, w))) - r_mean) / r_std
            inp = torch.from_numpy(np.concatenate([w, norm.x_to_n(xs)], 1)).to(dt)
            tgt = torch.from_numpy(y).to(dt)
            perm = torch.randperm(n, generator=gen)
            total = 0.0
            for i in range(steps):
                idx = perm[i * bs:(i + 1) * bs]
                loss = torch.mean((dec(inp[idx]) - tgt[idx]) ** 2)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                total += float(loss.detach())
            hist["epoch_mse"].append(total / steps)
            bar.set_postfix(mse=f"{hist['epoch_mse'][-1]:.4g}")
    dec = dec.to(torch.float64)
    return TruthCeilingModel(MlpSpec.from_torch(dec), r_mean, r_std, norm, config), hist


def _check_config(config: Any) -> None:
    if not isinstance(config, TruthConfig):
        raise ValueError(f"uncertainty type 'truth' needs a TruthConfig, got "
                         f"{type(config).__name__}")


def _to_file(model: TruthCeilingModel):
    return decoder_file_parts(model, SECTION, {
        "label": LABEL,
        "fit": "supervised regression (MSE) of the decoder on the plant's true r(x, w) for "
               "the same w; not learnable from bench data",
    })


TRUTH = UncertaintyType(
    name="truth",
    label=LABEL,
    config_type=TruthConfig,
    default_config=TruthConfig,
    check_config=_check_config,
    train=train_truth,
    to_file=_to_file,
    from_file=decoder_from_file(TruthCeilingModel, TruthConfig, SECTION),
    network_names=("decoder",),
    array_shapes=decoder_array_shapes(SECTION),
    sections=(SECTION,),
    bench_only=True,
)
