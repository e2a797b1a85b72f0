"""Energy-score generator (engression; Shen & Meinshausen, JRSS-B 2024): the default
uncertainty model.

g(w, x), w ~ N(0, I_{n_w}) (n_w: the system's latent dimension), is trained directly on the
(x, y) pairs with the energy score, a strictly proper scoring rule for the conditional law
of y given x (no encoder):

    ES(g; x, y) = E‖g(w, x) − y‖ − ½ E‖g(w, x) − g(w', x)‖,

estimated per record with m independent draws w_1 … w_m at its state (the engression
package's ``energy_loss`` with β = 1; written here in torch, the formula checked against
an independent numpy computation in the tests):

    ES_i = (1/m) Σ_j ‖g_j − y_i‖ − 1/(2 m (m − 1)) Σ_{j≠k} ‖g_j − g_k‖.

Its expectation over the data is minimised exactly by g(·, x) having the law of y | x at
every x, whatever the distribution of the states, so state weights (``state_balance``)
re-allocate the fit towards sparse states without biasing it.

- Residual scaling as the WAE: the network works on residual z-scores y_r = (y_n − m_r)/s_r
  (training mean / std per component) and the map is folded into the last layer on export;
  the norm in the score is the Euclidean norm of y_r.
- Zero conditional mean (``mean_penalty``): f̂ is the conditional mean, so the residual's
  conditional mean is zero (the engine's E[r | x] = 0). The penalty is λ‖E_w g(w, x)‖²
  in normalised state units divided by s_r, estimated without bias from the same m draws:
  (‖Σ_j g_j‖² − Σ_j ‖g_j‖²) / (m (m − 1)) (so it does not also penalise the spread).
- ``average_last``: the exported weights are the average of the end-of-epoch weights over
  that last share of the epochs (stochastic weight averaging; 0 = the last weights).
- Training in float32 (3× faster than float64 at these batch sizes on this CPU); the
  weights are exported as float64 and the exported network is the one evaluated.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from gemsmpc.models.networks import ACTIVATIONS, F64, MlpSpec, build_mlp, deterministic_torch
from gemsmpc.models.uncertainty import (
    DecoderModel,
    TrainingData,
    UncertaintyType,
    decoder_array_shapes,
    decoder_file_parts,
    decoder_from_file,
)
from gemsmpc.progress import progress_bar

SECTION = "energy"
DTYPES = {"float32": torch.float32, "float64": torch.float64}


@dataclass(frozen=True)
class EnergyConfig:
    """Energy-score generator: architecture and training (defaults measured, docs/models.md)."""

    latent_dim: int = 2
    decoder_hidden: tuple[int, ...] = (30, 30, 30)
    decoder_activation: str = "silu"
    samples_per_state: int = 4
    epochs: int = 400
    batch_size: int = 2048
    learning_rate: float = 1e-2
    learning_rate_final: float = 1e-5
    mean_penalty: float = 0.3
    state_balance: float = 0.0
    balance_bin: float = 0.25
    balance_cap: float = 10.0
    average_last: float = 0.0
    beta: float = 1.0
    dtype: str = "float32"

    def __post_init__(self) -> None:
        object.__setattr__(self, "decoder_hidden", tuple(int(h) for h in self.decoder_hidden))
        if self.decoder_activation not in ACTIVATIONS:
            raise ValueError(f"EnergyConfig.decoder_activation: {self.decoder_activation!r} "
                             f"not in {ACTIVATIONS}")
        if self.dtype not in DTYPES:
            raise ValueError(f"EnergyConfig.dtype: {self.dtype!r} not in {tuple(DTYPES)}")
        if (self.latent_dim < 1 or self.epochs < 1 or self.batch_size < 1
                or self.samples_per_state < 2 or not self.decoder_hidden
                or min(self.decoder_hidden) < 1):
            raise ValueError("EnergyConfig: latent_dim, epochs, batch_size, hidden widths >= 1 "
                             "and samples_per_state >= 2 needed")
        if not (self.learning_rate > 0 and self.learning_rate_final > 0):
            raise ValueError("EnergyConfig: learning rates must be > 0")
        if not 0.0 < self.beta < 2.0:
            raise ValueError("EnergyConfig.beta must be in (0, 2) (strictly proper)")
        if not 0.0 <= self.average_last < 1.0:
            raise ValueError("EnergyConfig.average_last must be in [0, 1)")
        if not (self.mean_penalty >= 0 and self.state_balance >= 0 and self.balance_bin > 0
                and self.balance_cap >= 1):
            raise ValueError("EnergyConfig: mean_penalty, state_balance >= 0, balance_bin > 0, "
                             "balance_cap >= 1 needed")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["decoder_hidden"] = list(self.decoder_hidden)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> EnergyConfig:
        d = dict(d)
        if "decoder_hidden" in d:
            d["decoder_hidden"] = tuple(d["decoder_hidden"])
        return cls(**d)


@dataclass(frozen=True, eq=False)
class EnergyModel(DecoderModel):
    """Trained energy-score generator (see module docstring)."""

    KIND = "energy"


def energy_score(y: torch.Tensor, g: torch.Tensor,
                 weight: torch.Tensor | None = None, beta: float = 1.0) -> torch.Tensor:
    """Mean (or ``weight``-weighted mean) energy score of draws g (m, n, d) for the
    observations y (n, d), m ≥ 2: (1/m) Σ_j ‖g_j − y‖^β − Σ_{j≠k} ‖g_j − g_k‖^β / (2m(m−1))
    (strictly proper for 0 < β < 2; β = 1 by default)."""
    m = g.shape[0]
    if m < 2 or g.shape[1:] != y.shape:
        raise ValueError(f"energy_score: need g (m >= 2, n, d) and y (n, d), got "
                         f"{tuple(g.shape)}, {tuple(y.shape)}")
    j, k = torch.triu_indices(m, m, offset=1)
    if beta == 1.0:
        fit = torch.linalg.vector_norm(g - y[None], dim=2).mean(0)
        spread = torch.linalg.vector_norm(g[j] - g[k], dim=2).sum(0)
    else:  # ‖·‖^β from the squared norm (no sqrt at 0)
        fit = ((g - y[None]) ** 2).sum(2).clamp_min(1e-30).pow(0.5 * beta).mean(0)
        spread = ((g[j] - g[k]) ** 2).sum(2).clamp_min(1e-30).pow(0.5 * beta).sum(0)
    per = fit - spread / (m * (m - 1))  # Σ_{j≠k} = 2 Σ_{j<k}, halved
    if weight is None:
        return per.mean()
    return (per * weight).sum() / weight.sum()


def mean_square_estimate(g: torch.Tensor) -> torch.Tensor:
    """Unbiased per-state estimate of ‖E g‖² from m ≥ 2 draws g (m, n, d): (n,)."""
    m = g.shape[0]
    return ((g.sum(0) ** 2).sum(1) - (g**2).sum((0, 2))) / (m * (m - 1))


def state_weights(xc_n: F64, bin_width: float, alpha: float, cap: float) -> F64:
    """Record weights ∝ (records in the record's state cell)^(−alpha), cells of
    ``bin_width`` normalised units in the residual states, at most ``cap`` × the smallest weight;
    normalised to mean 1."""
    cells = np.floor(np.asarray(xc_n) / bin_width).astype(np.int64)
    _, inv, cnt = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    w = cnt[inv.ravel()].astype(np.float64) ** (-alpha)
    w = np.minimum(w, cap * w.min())
    return w / w.mean()


def train_energy(data: TrainingData, config: EnergyConfig, seed: int,
                 progress: bool = False) -> tuple[EnergyModel, dict[str, list[float]]]:
    """Train the energy-score generator on ``data`` (see module docstring).

    History keys: ``epoch_loss``, ``epoch_energy``, ``epoch_mean_penalty`` (per-epoch means).
    """
    y_n = np.asarray(data.y_n, dtype=np.float64)
    xc_n = np.asarray(data.xc_n, dtype=np.float64)
    n = y_n.shape[0]
    n_r = data.normalisation.n_r
    if y_n.shape != (n, n_r) or xc_n.shape != (n, n_r) or n < 2:
        raise ValueError(f"train_energy: need y (n, {n_r}), x (n, {n_r}) (n_r = {n_r}), got "
                         f"{y_n.shape}, {xc_n.shape}")
    if not (np.all(np.isfinite(y_n)) and np.all(np.isfinite(xc_n))):
        raise ValueError("train_energy: non-finite training data")
    r_mean, r_std = y_n.mean(0), y_n.std(0)
    if not np.all(r_std > 0):
        raise ValueError(f"train_energy: residual has zero spread {r_std}")
    dt = DTYPES[config.dtype]
    yr = torch.from_numpy((y_n - r_mean) / r_std).to(dt)
    xc = torch.from_numpy(xc_n.copy()).to(dt)
    zero = torch.from_numpy(r_mean / r_std).to(dt)  # y_n = 0 ⇔ y_r = −m_r/s_r
    wt = None
    if config.state_balance > 0:
        wt = torch.from_numpy(state_weights(xc_n, config.balance_bin, config.state_balance,
                                            config.balance_cap)).to(dt)
    nw, m = config.latent_dim, config.samples_per_state
    bs = min(config.batch_size, n)
    steps = math.ceil(n / bs)
    hist: dict[str, list[float]] = {"epoch_loss": [], "epoch_energy": [],
                                    "epoch_mean_penalty": []}
    with deterministic_torch(seed) as gen:
        dec = build_mlp([nw + n_r, *config.decoder_hidden, n_r],
                        config.decoder_activation).to(dt)
        opt = torch.optim.Adam(dec.parameters(), lr=config.learning_rate)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(
            opt, T_max=config.epochs * steps, eta_min=config.learning_rate_final)
        bar = progress_bar(range(config.epochs), enabled=progress,
                           desc="energy-score generator", unit="ep", leave=False)
        first_avg = config.epochs - int(round(config.average_last * config.epochs))
        avg: list[torch.Tensor] | None = None
        n_avg = 0
        for epoch in bar:
            perm = torch.randperm(n, generator=gen)
            sums = [0.0, 0.0, 0.0]
            for i in range(steps):
                idx = perm[i * bs:(i + 1) * bs]
                k = len(idx)
                yb, xb = yr[idx], xc[idx]
                wb = None if wt is None else wt[idx]
                w = torch.randn((m, k, nw), generator=gen, dtype=dt)
                g = dec(torch.cat([w.reshape(m * k, nw), xb.repeat(m, 1)], 1)).reshape(m, k,
                                                                                     n_r)
                es = energy_score(yb, g, wb, config.beta)
                loss = es
                pen = torch.zeros((), dtype=dt)
                if config.mean_penalty > 0:
                    ms = mean_square_estimate(g + zero)
                    pen = ms.mean() if wb is None else (ms * wb).sum() / wb.sum()
                    loss = es + config.mean_penalty * pen
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                sums[0] += float(loss.detach())
                sums[1] += float(es.detach())
                sums[2] += float(pen.detach())
            for key, s in zip(hist, sums, strict=True):
                hist[key].append(s / steps)
            bar.set_postfix(es=f"{hist['epoch_energy'][-1]:.4f}")
            if epoch >= first_avg and first_avg < config.epochs:
                params = [p.detach().to(torch.float64) for p in dec.parameters()]
                avg = params if avg is None else [a + p for a, p in zip(avg, params,
                                                                        strict=True)]
                n_avg += 1
    dec = dec.to(torch.float64)
    if avg is not None and n_avg > 1:
        with torch.no_grad():
            for p, a in zip(dec.parameters(), avg, strict=True):
                p.copy_(a / n_avg)
    model = EnergyModel(MlpSpec.from_torch(dec), r_mean, r_std, data.normalisation, config)
    return model, hist


def _check_config(config: Any) -> None:
    if not isinstance(config, EnergyConfig):
        raise ValueError(f"uncertainty type 'energy' needs an EnergyConfig, got "
                         f"{type(config).__name__}")


def _to_file(model: EnergyModel):
    return decoder_file_parts(model, SECTION, {
        "loss": "energy score E|g(w,x) - y| - 1/2 E|g(w,x) - g(w',x)| on residual z-scores",
    })


ENERGY = UncertaintyType(
    name="energy",
    label="energy-score generator",
    config_type=EnergyConfig,
    default_config=EnergyConfig,
    check_config=_check_config,
    train=train_energy,
    to_file=_to_file,
    from_file=decoder_from_file(EnergyModel, EnergyConfig, SECTION),
    network_names=("decoder",),
    array_shapes=decoder_array_shapes(SECTION),
    sections=(SECTION,),
)
