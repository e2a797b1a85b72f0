"""The prediction model f̂: x_{k+1} ≈ f̂(x_k, u_k), a tanh MLP identified from the data.

The network maps ``[x_n (n_x), u_n (n_u)] → x_{k+1,n} (n_x)`` in the normalised coordinates of
:class:`~gemsmpc.models.normalisation.Normalisation` (exactly the map the OCP evaluates).
Trained by MSE on the usable training records with Adam and a cosine learning-rate decay,
in float64 (cheap at this size; the exported Rust net then equals the trained net to
rounding, and CPU float64 training is bit-reproducible for a fixed seed and thread count).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from gemsmpc.models.networks import (
    ACTIVATIONS,
    F64,
    MlpSpec,
    build_mlp,
    deterministic_torch,
)
from gemsmpc.models.normalisation import Normalisation
from gemsmpc.progress import progress_bar


@dataclass(frozen=True)
class PredictionConfig:
    """Architecture and optimiser of f̂ (see module docstring)."""

    hidden: tuple[int, ...] = (32, 32)
    activation: str = "tanh"
    epochs: int = 120
    batch_size: int = 500
    learning_rate: float = 3e-3
    final_learning_rate: float = 3e-5
    weight_decay: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        if self.activation not in ACTIVATIONS or self.activation == "relu":
            raise ValueError(
                f"f̂ activation must be smooth (identity/tanh/softplus/silu), got "
                f"{self.activation!r}"
            )
        if self.epochs < 1 or self.batch_size < 1 or any(h < 1 for h in self.hidden):
            raise ValueError("PredictionConfig: epochs, batch_size, hidden sizes must be >= 1")
        if not (self.learning_rate > 0 and self.final_learning_rate > 0):
            raise ValueError("PredictionConfig: learning rates must be > 0")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PredictionConfig:
        return cls(**{**d, "hidden": tuple(d.get("hidden", cls.hidden))})


@dataclass(frozen=True, eq=False)
class PredictionModel:
    """f̂ with its normalisation; ``net`` works in normalised units (R^(n_x+n_u) → R^n_x)."""

    net: MlpSpec
    normalisation: Normalisation
    config: PredictionConfig = field(default_factory=PredictionConfig)

    def __post_init__(self) -> None:
        n_x, n_u = self.normalisation.n_x, self.normalisation.n_u
        if self.net.n_in != n_x + n_u or self.net.n_out != n_x:
            raise ValueError(f"f̂ net must map R^{n_x + n_u} → R^{n_x} (n_x = {n_x}, n_u = "
                             f"{n_u}), got R^{self.net.n_in} → R^{self.net.n_out}")

    def _check(self, what: str, x: F64, u: F64) -> None:
        n_x, n_u = self.normalisation.n_x, self.normalisation.n_u
        if x.shape[-1:] != (n_x,) or u.shape[-1:] != (n_u,):
            raise ValueError(f"{what}: need x (..., {n_x}) = (..., n_x), u (..., {n_u}) = "
                             f"(..., n_u), got {x.shape}, {u.shape}")

    def predict_n(self, xn: F64, un: F64) -> F64:
        """Normalised (..., n_x), (..., n_u) → normalised next state (..., n_x)."""
        xn = np.asarray(xn, dtype=np.float64)
        un = np.asarray(un, dtype=np.float64)
        self._check("predict_n", xn, un)
        lead = np.broadcast_shapes(xn.shape[:-1], un.shape[:-1])
        xn = np.broadcast_to(xn, lead + xn.shape[-1:])
        un = np.broadcast_to(un, lead + un.shape[-1:])
        return self.net.forward(np.concatenate([xn, un], axis=-1))

    def predict(self, x: F64, u: F64) -> F64:
        """Physical states (..., n_x) and inputs (..., n_u) → predicted next state (..., n_x)."""
        x = np.asarray(x, dtype=np.float64)
        u = np.asarray(u, dtype=np.float64)
        self._check("predict", x, u)
        n = self.normalisation
        return n.x_from_n(self.predict_n(n.x_to_n(x), n.u_to_n(u)))


def _cosine_lr(cfg: PredictionConfig, step: int, total: int) -> float:
    frac = min(step / max(total - 1, 1), 1.0)
    lo, hi = cfg.final_learning_rate, cfg.learning_rate
    return lo + 0.5 * (hi - lo) * (1.0 + math.cos(math.pi * frac))


def train_prediction(
    xn: F64,
    un: F64,
    xnext_n: F64,
    config: PredictionConfig,
    seed: int,
    progress: bool = False,
) -> tuple[MlpSpec, dict[str, list[float]]]:
    """Fit f̂ on normalised arrays xn (n, n_x), un (n, n_u), xnext_n (n, n_x); returns the
    net and the loss history.

    History: ``{"epoch_loss": [...]}``, the mean training MSE (normalised units) per epoch.
    """
    arrs = [np.asarray(a, dtype=np.float64) for a in (xn, un, xnext_n)]
    n = arrs[0].shape[0]
    n_x = arrs[0].shape[-1] if arrs[0].ndim == 2 else 0
    n_u = arrs[1].shape[-1] if arrs[1].ndim == 2 else 0
    if (min(n_x, n_u) < 1 or arrs[1].shape != (n, n_u) or arrs[2].shape != (n, n_x)
            or n < 2):
        raise ValueError(f"train_prediction: need xn (n, n_x), un (n, n_u), xnext_n "
                         f"(n, n_x), got {[a.shape for a in arrs]}")
    if not all(np.all(np.isfinite(a)) for a in arrs):
        raise ValueError("train_prediction: non-finite training data")
    inp = torch.from_numpy(np.concatenate(arrs[:2], axis=1))
    tgt = torch.from_numpy(arrs[2].copy())
    bs = min(config.batch_size, n)
    steps_per_epoch = math.ceil(n / bs)
    total = steps_per_epoch * config.epochs
    history: list[float] = []
    with deterministic_torch(seed) as gen:
        net = build_mlp([n_x + n_u, *config.hidden, n_x], config.activation)
        opt = torch.optim.Adam(
            net.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
        )
        step = 0
        bar = progress_bar(
            range(config.epochs), enabled=progress, desc="f̂ (prediction)", unit="ep", leave=False
        )
        for _ in bar:
            perm = torch.randperm(n, generator=gen)
            acc = 0.0
            for i in range(steps_per_epoch):
                idx = perm[i * bs:(i + 1) * bs]
                for g in opt.param_groups:
                    g["lr"] = _cosine_lr(config, step, total)
                opt.zero_grad(set_to_none=True)
                loss = torch.mean((net(inp[idx]) - tgt[idx]) ** 2)
                loss.backward()
                opt.step()
                acc += float(loss.detach()) * len(idx)
                step += 1
            history.append(acc / n)
            bar.set_postfix(mse=f"{history[-1]:.4g}")
    return MlpSpec.from_torch(net), {"epoch_loss": history}
