"""The WAE uncertainty models: a conditional Wasserstein autoencoder (paper eqs.
w-loss-complete, objective_wasser; Setup section; docs/method.md, "Uncertainty model").

Two registered types (:mod:`gemsmpc.models.uncertainty`), one implementation; the type is
the latent MMD of the configuration (:attr:`WaeModel.kind`):

- ``wae``: the latent made independent of the state in training, as docs/method.md reads
  the paper (joint MMD of (w, x) against (ε, x); encoder Q(W | Y, X) by default);
- ``wae-paper``: the paper's text, literally (marginal latent MMD, encoder Q(W | Y)): it
  learns the marginal law (docs/models.md). ``WaeConfig()`` is this variant.

Residual y = x_{k+1} − f̂(x_k, u_k) on the system's n_r residual states, conditioning state
x = x_k[residual]; latent dimension n_w = ``config.latent_dim`` (the system's ``latent_dim``).
Sizes below are for n_r = n_w = 2.

- Residual scaling: the network works on residual z-scores y_r = (y_n − m_r) / s_r, where
  y_n is the residual in normalised state units (y / x_std[:2]) and (m_r, s_r) are its
  training mean and std per component. This puts the residual states on equal footing in the
  MSE (in state units one may be several times smaller than another). The affine map is
  folded into the decoder's last layer on export (:meth:`WaeModel.folded_decoder`).
- Encoder Q(W | Y, X): ``[y_r (2), x_n (2)] → 3 × 30 ReLU → (mean (2), log-variance (2))``,
  then the reparameterised sampling layer w = mean + exp(½ logvar) ⊙ ε, ε ~ N(0, I).
  The paper writes Q(W | Y), but in its conditional setting (all laws conditioned on X) the
  encoder may need x to map the conditional law of y to one latent law; ``encoder_conditioning``
  switches between Q(W | Y) (``WaeConfig`` default, the paper's text) and Q(W | Y, X) (the
  ``wae`` type's default).
- Decoder g(w, x): ``[w (2), x_n (2)] → 3 × 30 (SiLU by default) → y_r (2)``, deterministic.
  Smooth activation because the OCP differentiates the decoder twice (ReLU has a zero Hessian
  almost everywhere); see docs/models.md for the activation study.
- Loss per batch: MSE(y_r, g(w, x)) + λ · MMD²_u(encoded w, fresh N(0, I) draws), Gaussian
  kernel k(a, b) = exp(−‖a − b‖² / (2σ²)), σ = 0.5, λ = 2.5, batch 320, 15 epochs, Adam
  (learning rate 1e-3; the paper gives none).
- ``latent_mmd``: which law the MMD matches to the prior.
  ``"marginal"`` (type ``wae-paper``, the paper's text, docs/method.md; ``WaeConfig``
  default): the batch of encoded w against N(0, I) draws, i.e. only the aggregate
  Q_w = P_w. Nothing then stops the code from depending on x (measured: the encoder keeps
  the marginal residual scale in w and the decoder largely ignores x, so conditional
  samples come out close to the marginal law).
  ``"joint"`` (type ``wae``): the pairs (w_i, x_i) against (ε_i, x_i) with the product kernel
  k_w(w, w') · exp(−‖x − x'‖² / (2 σ_x²)), σ_x = ``state_bandwidth`` (0.5, normalised state
  units). That estimates the constraint of the paper's Theorem in its conditional form,
  Q(W | X = x) = P_w for every x (W ⟂ X, as the paper's remark assumes), so that fresh
  N(0, I) draws decoded at x give the conditional law. Same kernel width, weight, batch and
  epochs; see docs/models.md for the measured difference.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from gemsmpc.models.latent import LatentSampling
from gemsmpc.models.networks import (
    ACTIVATIONS,
    F64,
    MlpSpec,
    build_mlp,
    deterministic_torch,
)
from gemsmpc.models.normalisation import Normalisation
from gemsmpc.models.uncertainty import (
    FileParts,
    UncertaintyType,
    as_residual_scaling,
    check_decoder,
    cond_n,
    decode_residual_n,
    doc_n_r,
    ocp_decoder_input,
    section_config,
)
from gemsmpc.progress import progress_bar

LOGVAR_CLAMP = (-30.0, 10.0)
LATENT_MMD = ("marginal", "joint")


@dataclass(frozen=True)
class WaeConfig:
    """WAE architecture and training (defaults = the paper; docs/method.md)."""

    latent_dim: int = 2
    encoder_hidden: tuple[int, ...] = (30, 30, 30)
    decoder_hidden: tuple[int, ...] = (30, 30, 30)
    encoder_activation: str = "relu"
    decoder_activation: str = "silu"
    encoder_conditioning: bool = False
    mmd_bandwidth: float = 0.5
    mmd_weight: float = 2.5
    latent_mmd: str = "marginal"
    state_bandwidth: float = 0.5
    batch_size: int = 320
    epochs: int = 15
    learning_rate: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("encoder_hidden", "decoder_hidden"):
            object.__setattr__(self, name, tuple(int(h) for h in getattr(self, name)))
        for name in ("encoder_activation", "decoder_activation"):
            if getattr(self, name) not in ACTIVATIONS:
                raise ValueError(f"WaeConfig.{name}: {getattr(self, name)!r} not in "
                                 f"{ACTIVATIONS}")
        if self.latent_mmd not in LATENT_MMD:
            raise ValueError(f"WaeConfig.latent_mmd: {self.latent_mmd!r} not in {LATENT_MMD}")
        if not self.state_bandwidth > 0:
            raise ValueError("WaeConfig.state_bandwidth must be > 0")
        if self.latent_dim < 1 or self.epochs < 1 or self.batch_size < 2:
            raise ValueError("WaeConfig: latent_dim, epochs >= 1 and batch_size >= 2 needed")
        if not (self.mmd_bandwidth > 0 and self.mmd_weight >= 0 and self.learning_rate > 0):
            raise ValueError("WaeConfig: bandwidth, learning rate > 0 and weight >= 0 needed")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["encoder_hidden"] = list(self.encoder_hidden)
        d["decoder_hidden"] = list(self.decoder_hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> WaeConfig:
        d = dict(d)
        for k in ("encoder_hidden", "decoder_hidden"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


def mmd2_gaussian(
    a: torch.Tensor,
    b: torch.Tensor,
    sigma: float,
    weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """Unbiased MMD² (U-statistic) of samples a (n, d), b (m, d), Gaussian kernel
    k(p, q) = exp(−‖p − q‖² / (2σ²)).

    ``weight`` (n, n), for n = m: an extra factor on every kernel entry, k(p_i, q_j) ·
    weight[i, j], with weight[i, i] = 1 (a product kernel with a second, shared coordinate:
    the joint MMD of (a_i, x_i) against (b_i, x_i)).
    """
    n, m = a.shape[0], b.shape[0]
    g = -0.5 / sigma**2
    kaa = torch.exp(g * torch.cdist(a, a).pow(2))
    kbb = torch.exp(g * torch.cdist(b, b).pow(2))
    kab = torch.exp(g * torch.cdist(a, b).pow(2))
    if weight is not None:
        kaa, kbb, kab = kaa * weight, kbb * weight, kab * weight
    # The Gaussian kernel is 1 on the diagonal: drop it for the U-statistic.
    return (
        (kaa.sum() - n) / (n * (n - 1))
        + (kbb.sum() - m) / (m * (m - 1))
        - 2.0 * kab.mean()
    )


@dataclass(frozen=True, eq=False)
class WaeModel(LatentSampling):
    """Trained WAE. ``decoder``: [w, x_n[residual]] → residual z-score; see module docstring."""

    encoder: MlpSpec
    decoder: MlpSpec
    residual_mean: F64
    residual_std: F64
    normalisation: Normalisation
    config: WaeConfig = field(default_factory=WaeConfig)

    def __post_init__(self) -> None:
        nw = self.config.latent_dim
        n_r = self.normalisation.n_r
        n_enc_in = 2 * n_r if self.config.encoder_conditioning else n_r
        if (self.encoder.n_in, self.encoder.n_out) != (n_enc_in, 2 * nw):
            raise ValueError(f"WAE encoder must map R^{n_enc_in} → R^{2 * nw} (n_r = {n_r}, "
                             f"n_w = {nw}), got R^{self.encoder.n_in} → R^{self.encoder.n_out}")
        check_decoder("WAE", self.decoder, nw, n_r)
        for name in ("residual_mean", "residual_std"):
            object.__setattr__(self, name, as_residual_scaling(
                f"WAE {name}", getattr(self, name), n_r))
        if not np.all(self.residual_std > 0):
            raise ValueError(f"WAE residual_std must be > 0, got {self.residual_std}")

    @property
    def latent_dim(self) -> int:
        return self.config.latent_dim

    @property
    def kind(self) -> str:
        """Registered uncertainty type: ``wae`` (joint latent MMD: latent independent of the
        state) or ``wae-paper`` (the literal marginal latent MMD)."""
        return "wae" if self.config.latent_mmd == "joint" else "wae-paper"

    def _cond_n(self, x: F64) -> F64:
        return cond_n(self.normalisation, x)

    def decode_n(self, w: F64, xr_n: F64) -> F64:
        """Latent w (..., n_w), normalised residual states (..., n_r) → residual (..., n_r)
        in normalised state units."""
        return decode_residual_n(self.decoder, self.residual_mean, self.residual_std, w, xr_n,
                                 self.latent_dim)

    def decode(self, w: F64, x: F64) -> F64:
        """Latent w (..., n_w) and physical states (..., n_x|n_r) → physical residual
        (..., n_r)."""
        return self.normalisation.residual_from_n(self.decode_n(w, self._cond_n(x)))

    def encode(self, y: F64, x: F64) -> tuple[F64, F64]:
        """Encoder mean and log-variance (..., n_w) of physical residuals y (..., n_r) at
        physical states x (..., n_x|n_r)."""
        yn = self.normalisation.residual_to_n(np.asarray(y, dtype=np.float64))
        yr = (yn - self.residual_mean) / self.residual_std
        inp = np.concatenate([yr, self._cond_n(x)], axis=-1) if (
            self.config.encoder_conditioning) else yr
        out = self.encoder.forward(inp)
        return out[..., : self.latent_dim], out[..., self.latent_dim:]

    def folded_decoder(self) -> MlpSpec:
        """Decoder R^{n_w+n_r} → R^{n_r} with input [w, x_n[residual]] and output the residual
        in normalised state units (the residual scaling folded into the last layer)."""
        return self.decoder.fold_affine(out_scale=self.residual_std,
                                        out_shift=self.residual_mean)

    def ocp_decoder(self) -> MlpSpec:
        """The decoder in the OCP's layout (:class:`UncertaintyModel`): the folded decoder."""
        return self.folded_decoder()


def train_wae(
    y_n: F64,
    xc_n: F64,
    config: WaeConfig,
    seed: int,
    progress: bool = False,
) -> tuple[MlpSpec, MlpSpec, F64, F64, dict[str, list[float]]]:
    """Train the WAE on residuals y_n (n, n_r) (normalised state units) at normalised
    conditioning states xc_n (n, n_r).

    Returns (encoder, decoder, residual_mean (n_r,), residual_std (n_r,), history) with history
    keys ``epoch_loss, epoch_mse, epoch_mmd`` (per-epoch means over batches).
    """
    y_n = np.asarray(y_n, dtype=np.float64)
    xc_n = np.asarray(xc_n, dtype=np.float64)
    n = y_n.shape[0]
    n_r = y_n.shape[-1] if y_n.ndim == 2 else 0
    if n_r < 1 or y_n.shape != (n, n_r) or xc_n.shape != (n, n_r) or n < 2:
        raise ValueError(f"train_wae: need y (n, n_r), x (n, n_r), got {y_n.shape}, "
                         f"{xc_n.shape}")
    if not (np.all(np.isfinite(y_n)) and np.all(np.isfinite(xc_n))):
        raise ValueError("train_wae: non-finite training data")
    r_mean = y_n.mean(0)
    r_std = y_n.std(0)
    if not np.all(r_std > 0):
        raise ValueError(f"train_wae: residual has zero spread {r_std}")
    yr = torch.from_numpy((y_n - r_mean) / r_std)
    xc = torch.from_numpy(xc_n.copy())
    nw = config.latent_dim
    n_enc_in = 2 * n_r if config.encoder_conditioning else n_r
    bs = min(config.batch_size, n)
    steps = math.ceil(n / bs)
    hist: dict[str, list[float]] = {"epoch_loss": [], "epoch_mse": [], "epoch_mmd": []}
    with deterministic_torch(seed) as gen:
        enc = build_mlp([n_enc_in, *config.encoder_hidden, 2 * nw], config.encoder_activation)
        dec = build_mlp([nw + n_r, *config.decoder_hidden, n_r], config.decoder_activation)
        opt = torch.optim.Adam([*enc.parameters(), *dec.parameters()], lr=config.learning_rate)
        bar = progress_bar(
            range(config.epochs), enabled=progress, desc="WAE (uncertainty)", unit="ep",
            leave=False,
        )
        for _ in bar:
            perm = torch.randperm(n, generator=gen)
            sums = [0.0, 0.0, 0.0]
            n_batches = 0
            for i in range(steps):
                idx = perm[i * bs:(i + 1) * bs]
                if len(idx) < 2:
                    continue
                yb, xb = yr[idx], xc[idx]
                out = enc(torch.cat([yb, xb], 1) if config.encoder_conditioning else yb)
                mu = out[:, :nw]
                logvar = out[:, nw:].clamp(*LOGVAR_CLAMP)
                eps = torch.randn(mu.shape, generator=gen, dtype=torch.float64)
                w = mu + torch.exp(0.5 * logvar) * eps
                prior = torch.randn(mu.shape, generator=gen, dtype=torch.float64)
                mse = torch.mean((dec(torch.cat([w, xb], 1)) - yb) ** 2)
                kx = None
                if config.latent_mmd == "joint":
                    kx = torch.exp((-0.5 / config.state_bandwidth**2) * torch.cdist(xb, xb).pow(2))
                mmd = mmd2_gaussian(w, prior, config.mmd_bandwidth, kx)
                loss = mse + config.mmd_weight * mmd
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sums[0] += float(loss.detach())
                sums[1] += float(mse.detach())
                sums[2] += float(mmd.detach())
                n_batches += 1
            for key, s in zip(("epoch_loss", "epoch_mse", "epoch_mmd"), sums, strict=True):
                hist[key].append(s / max(n_batches, 1))
            bar.set_postfix(mse=f"{hist['epoch_mse'][-1]:.4g}",
                            mmd=f"{hist['epoch_mmd'][-1]:.3g}")
    return MlpSpec.from_torch(enc), MlpSpec.from_torch(dec), r_mean, r_std, hist


# --- registered uncertainty types: "wae" and "wae-paper" ------------------------------------

WAE_SECTION = "wae"


def wae_conditional_config() -> WaeConfig:
    """The ``wae`` default: the paper's sizes and training, the latent made independent of
    the state (joint MMD of (w, x) against (ε, x)) and the encoder Q(W | Y, X)."""
    return WaeConfig(latent_mmd="joint", encoder_conditioning=True)


def _check(kind: str) -> Callable[[Any], None]:
    want = "joint" if kind == "wae" else "marginal"

    def check(config: Any) -> None:
        if not isinstance(config, WaeConfig):
            raise ValueError(f"uncertainty type {kind!r} needs a WaeConfig, got "
                             f"{type(config).__name__}")
        if config.latent_mmd != want:
            other = "wae-paper" if kind == "wae" else "wae"
            raise ValueError(f"uncertainty type {kind!r} has latent_mmd={want!r}, got "
                             f"{config.latent_mmd!r} (that is type {other!r})")

    return check


def _train(data: Any, config: WaeConfig, seed: int,
           progress: bool = False) -> tuple[WaeModel, dict[str, list[float]]]:
    enc, dec, r_mean, r_std, hist = train_wae(data.y_n, data.xc_n, config, seed, progress)
    return WaeModel(enc, dec, r_mean, r_std, data.normalisation, config), hist


def _to_file(model: WaeModel) -> FileParts:
    res = model.normalisation.residual
    n_r = len(res)
    cond = ocp_decoder_input(res).removeprefix("[w (n_w), ")
    return FileParts(
        sections={WAE_SECTION: {
            "config": model.config.to_dict(),
            "encoder_input": f"[y_r ({n_r}), {cond}"
            if model.config.encoder_conditioning else f"[y_r ({n_r})]",
            "encoder_output": "[mean (n_w), log-variance (n_w)]",
            "decoder_input": ocp_decoder_input(res),
            "decoder_output": f"y_r ({n_r}); y_n = y_r * residual_std + residual_mean",
        }},
        networks={"encoder": model.encoder, "decoder": model.decoder},
        arrays={"wae.residual_mean": model.residual_mean,
                "wae.residual_std": model.residual_std},
    )


def _from_file(doc: Any, networks: Any, arrays: Any, normalisation: Normalisation) -> WaeModel:
    cfg = WaeConfig.from_dict(section_config(doc, WAE_SECTION))
    return WaeModel(networks["encoder"], networks["decoder"], arrays["wae.residual_mean"],
                    arrays["wae.residual_std"], normalisation, cfg)


def _array_shapes(doc: Any) -> dict[str, tuple[int, ...]]:
    n_r = doc_n_r(doc)
    return {"wae.residual_mean": (n_r,), "wae.residual_std": (n_r,)}


def _wae_type(kind: str, label: str, default: Callable[[], WaeConfig]) -> UncertaintyType:
    return UncertaintyType(
        name=kind, label=label, config_type=WaeConfig, default_config=default,
        check_config=_check(kind), train=_train, to_file=_to_file, from_file=_from_file,
        network_names=("encoder", "decoder"), array_shapes=_array_shapes,
        sections=(WAE_SECTION,),
    )


WAE = _wae_type("wae", "WAE (latent independent of the state)", wae_conditional_config)
WAE_PAPER = _wae_type("wae-paper", "WAE, literal paper (marginal latent MMD)", WaeConfig)
