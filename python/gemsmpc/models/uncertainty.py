"""The uncertainty-model interface: one home for every generator g(w, x) of the residual.

An uncertainty model describes the conditional law of the residual
y = x_{k+1}[residual] − f̂(x_k, u_k)[residual] on the system's n_r residual states given the
conditioning state x = x_k[residual] as y = g(w, x), w ~ N(0, I_{n_w}); n_w is the system's
latent dimension (``system.dims.n_w``, system key ``latent_dim``), recorded in the trained
model's configuration (``config.latent_dim``). Everything that consumes one (the OCP, the
evaluation, the figures, the model files) goes through :class:`UncertaintyModel`:

- ``sample(x, n, seed)`` / ``generate(x, seed)`` / ``decode(w, x)``: draws in physical units;
- ``ocp_decoder()``: the decoder as an :class:`MlpSpec` with the OCP's input layout
  ``[w (n_w), x_n[residual] (n_r)] → residual (n_r)`` in normalised state units
  (y_n = y / x_std[residual]); the Rust OCP consumes ``ocp_decoder().to_core()`` unchanged;
- ``kind``: the registry name written to ``models.json`` (``uncertainty.type``).

Registered types (:data:`REGISTRY`; adding a type = one module defining an
:class:`UncertaintyType` + one entry here):

- ``energy``: energy-score generator (engression), :mod:`gemsmpc.models.energy`;
- ``wae``: Wasserstein autoencoder with the latent made independent of the state (joint MMD
  of (w, x), encoder Q(W | Y, X)), :mod:`gemsmpc.models.wae`;
- ``wae-paper``: the literal paper WAE (marginal latent MMD, Q(W | Y));
- ``truth``: truth ceiling (simulated plants only): a decoder of the same size distilled from
  the plant's true r(x, w), :mod:`gemsmpc.models.truth`; refused for a system whose plant
  has no true residual law (:func:`gemsmpc.models.truth.truth_law`).

The Gaussian residual model of Gaussian SMPC (:mod:`gemsmpc.models.gaussian`) also satisfies
the protocol (its decoder is one affine layer) but is always fitted next to the uncertainty
model and keeps its own file layout; it is not a registered type.

Most types share :class:`DecoderModel`: a decoder network on residual z-scores
y_r = (y_n − residual_mean) / residual_std, folded into the last layer on export.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from gemsmpc.models.latent import LatentSampling
from gemsmpc.models.networks import F64, MlpSpec
from gemsmpc.models.normalisation import Normalisation, index_text, take_residual

#: type name → "module:attribute" of its :class:`UncertaintyType` (imported lazily).
REGISTRY: dict[str, str] = {
    "energy": "gemsmpc.models.energy:ENERGY",
    "wae": "gemsmpc.models.wae:WAE",
    "wae-paper": "gemsmpc.models.wae:WAE_PAPER",
    "truth": "gemsmpc.models.truth:TRUTH",
}
DEFAULT_KIND = "energy"


def ocp_decoder_input(residual: tuple[int, ...]) -> str:
    """The OCP decoder's input layout as text (engine: "[w (n_w), x_n[0:2] (2)]")."""
    return f"[w (n_w), x_n[{index_text(residual)}] ({len(residual)})]"


def ocp_decoder_output(system: Any) -> str:
    """The OCP decoder's output as text (e.g. "residual on (h, T) in normalised state units
    (y / x_std[:2])")."""
    r = system.dims.residual
    names = ", ".join(system.state_labels[i] for i in r)
    return (f"residual on ({names}) in normalised state units "
            f"(y / x_std[{index_text(r, start=False)}])")


def doc_n_r(doc: Mapping[str, Any]) -> int:
    """n_r of a models.json: its normalisation's ``residual`` (files before the systems:
    the virtual engine's)."""
    norm = doc.get("normalisation") if isinstance(doc, Mapping) else None
    res = norm.get("residual") if isinstance(norm, Mapping) else None
    if isinstance(res, list) and res:
        return len(res)
    from gemsmpc.models.normalisation import engine_system

    return engine_system().dims.n_r


@runtime_checkable
class UncertaintyModel(Protocol):
    """What every uncertainty model gives (see module docstring)."""

    normalisation: Normalisation

    @property
    def kind(self) -> str: ...

    @property
    def latent_dim(self) -> int: ...

    def decode_n(self, w: F64, xr_n: F64) -> F64: ...

    def decode(self, w: F64, x: F64) -> F64: ...

    def generate(self, x: F64, seed: int | np.random.Generator | None = None) -> F64: ...

    def sample(self, x: F64, n: int,
               seed: int | np.random.Generator | None = None) -> F64: ...

    def ocp_decoder(self) -> MlpSpec: ...


@dataclass(frozen=True)
class TrainingData:
    """What a type's trainer gets: the usable training records' residuals and states.

    ``y_n`` (n, n_r) residuals in normalised state units, ``xc_n`` (n, n_r) normalised
    conditioning states (the residual states), ``normalisation``; ``engine`` (the plant's
    true residual law, :func:`gemsmpc.models.truth.truth_law`, or None) for the truth
    ceiling only.
    """

    y_n: F64
    xc_n: F64
    normalisation: Normalisation
    engine: Any = None


@dataclass(frozen=True)
class FileParts:
    """A model's share of the files: top-level JSON sections (e.g. ``{"energy": {...}}``),
    networks by name (``networks.{name}`` in the JSON, ``{name}.{i}.weight|bias`` in the
    weights) and further float64 arrays by key."""

    sections: dict[str, Any]
    networks: dict[str, MlpSpec]
    arrays: dict[str, F64] = field(default_factory=dict)


@dataclass(frozen=True)
class UncertaintyType:
    """A registered uncertainty-model type.

    - ``default_config()``: the type's configuration (a frozen dataclass with ``to_dict``,
      ``from_dict``, ``epochs`` and ``decoder_activation``);
    - ``check_config(config)``: raises ValueError if the configuration does not belong to
      the type (e.g. a marginal latent MMD for ``wae``);
    - ``train(data, config, seed, progress) → (model, history)``;
    - ``to_file(model) → FileParts``; ``from_file(doc, networks, arrays, normalisation) →
      model`` (ValueError on inconsistency); ``network_names`` and ``array_shapes(doc)``
      name what ``from_file`` needs, so the loader can check the files before;
    - ``sections``: the top-level JSON keys the type writes.
    """

    name: str
    label: str
    config_type: type
    default_config: Callable[[], Any]
    check_config: Callable[[Any], None]
    train: Callable[..., tuple[Any, dict[str, list[float]]]]
    to_file: Callable[[Any], FileParts]
    from_file: Callable[..., Any]
    network_names: tuple[str, ...]
    array_shapes: Callable[[Mapping[str, Any]], dict[str, tuple[int, ...]]]
    sections: tuple[str, ...]
    bench_only: bool = False


def kinds() -> tuple[str, ...]:
    """The registered type names."""
    return tuple(REGISTRY)


def get_type(kind: str) -> UncertaintyType:
    """The registered type ``kind`` (ValueError naming the known types otherwise)."""
    if kind not in REGISTRY:
        raise ValueError(f"unknown uncertainty type {kind!r}; expected one of {kinds()}")
    mod, attr = REGISTRY[kind].split(":")
    t = getattr(importlib.import_module(mod), attr)
    if not isinstance(t, UncertaintyType) or t.name != kind:
        raise RuntimeError(f"registry entry {kind!r} -> {REGISTRY[kind]} is not its type")
    return t


def label(kind: str) -> str:
    """Human-readable label of a type (e.g. "truth ceiling (simulated plants only)")."""
    return get_type(kind).label


# --- the shared decoder model ---------------------------------------------------------------


def as_residual_scaling(name: str, v: Any, n_r: int) -> F64:
    a = np.array(v, dtype=np.float64)
    if a.shape != (n_r,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite ({n_r},) = (n_r,), got {a}")
    a.setflags(write=False)
    return a


def _bcast(w: F64, xr: F64) -> tuple[F64, F64]:
    lead = np.broadcast_shapes(w.shape[:-1], xr.shape[:-1])
    return (np.broadcast_to(w, lead + w.shape[-1:]), np.broadcast_to(xr, lead + xr.shape[-1:]))


def decode_residual_n(decoder: MlpSpec, residual_mean: F64, residual_std: F64, w: F64,
                      xr_n: F64, n_w: int) -> F64:
    """A residual decoder g(w, x) on z-scores: latent w (..., n_w) and the normalised
    residual states (..., n_r) → residual (..., n_r) in normalised state units,
    `g([w, x]) · residual_std + residual_mean` (every decoder type of this package)."""
    n_r = residual_mean.shape[-1]
    w = np.asarray(w, dtype=np.float64)
    xr_n = np.asarray(xr_n, dtype=np.float64)
    if w.shape[-1:] != (n_w,) or xr_n.shape[-1:] != (n_r,):
        raise ValueError(f"decode_n: need w (..., {n_w}) = (..., n_w), x (..., {n_r}) = "
                         f"(..., n_r), got {w.shape}, {xr_n.shape}")
    w, xr_n = _bcast(w, xr_n)
    out = decoder.forward(np.concatenate([w, xr_n], axis=-1))
    return out * residual_std + residual_mean


def check_decoder(kind: str, decoder: MlpSpec, n_w: int, n_r: int) -> None:
    """The decoder maps R^(n_w + n_r) → R^n_r (ValueError naming the dimensions)."""
    if (decoder.n_in, decoder.n_out) != (n_w + n_r, n_r):
        raise ValueError(f"{kind} decoder must map R^{n_w + n_r} → R^{n_r} (n_w = {n_w} "
                         f"latent + n_r = {n_r} residual states), got R^{decoder.n_in} → "
                         f"R^{decoder.n_out}")


class SamplerMixin(LatentSampling):
    """``decode`` (and, from :class:`LatentSampling`, ``generate`` / ``sample``) from
    ``decode_n``, ``latent_dim`` and ``normalisation`` (the physical-unit side of the
    protocol)."""

    normalisation: Normalisation
    latent_dim: int

    def decode_n(self, w: F64, xr_n: F64) -> F64:  # pragma: no cover - abstract
        raise NotImplementedError

    def _cond_n(self, x: F64) -> F64:
        """Normalised residual states (..., n_r) of physical states (..., n_x) or of the
        residual states themselves (..., n_r)."""
        return cond_n(self.normalisation, x)

    def decode(self, w: F64, x: F64) -> F64:
        """Latent w (..., n_w) and physical states (..., n_x|n_r) → physical residual
        (..., n_r)."""
        return self.normalisation.residual_from_n(self.decode_n(w, self._cond_n(x)))


def cond_n(norm: Normalisation, x: F64) -> F64:
    """The normalised conditioning (residual) states (..., n_r) of physical states x
    (..., n_x) or (..., n_r)."""
    x = np.asarray(x, dtype=np.float64)
    dims = tuple(dict.fromkeys((norm.n_x, norm.n_r)))
    if x.ndim == 0 or x.shape[-1] not in dims:
        raise ValueError(f"conditioning state must be (..., {norm.n_x}) = (..., n_x) or "
                         f"(..., {norm.n_r}) = (..., n_r), got {x.shape}")
    if x.shape[-1] == norm.n_x:
        x = take_residual(x, norm.residual)  # type: ignore[arg-type]
    return norm.x_to_n(x)


@dataclass(frozen=True, eq=False)
class DecoderModel(SamplerMixin):
    """A decoder g(w, x) on residual z-scores: ``decoder`` maps [w (n_w), x_n[residual]
    (n_r)] to y_r (n_r), and y_n = y_r · residual_std + residual_mean (normalised state
    units). n_w is ``config.latent_dim``.

    Subclasses set ``KIND`` and carry their configuration in ``config``.
    """

    decoder: MlpSpec
    residual_mean: F64
    residual_std: F64
    normalisation: Normalisation
    config: Any = None

    KIND = ""

    def __post_init__(self) -> None:
        if self.config is None or not hasattr(self.config, "latent_dim"):
            raise ValueError(f"{self.kind} model needs its configuration (with latent_dim)")
        n_r = self.normalisation.n_r
        check_decoder(self.kind, self.decoder, int(self.config.latent_dim), n_r)
        if self.decoder.activations[-1] != "identity":
            raise ValueError(f"{self.kind} decoder: the last layer must be linear")
        for name in ("residual_mean", "residual_std"):
            object.__setattr__(self, name, as_residual_scaling(
                f"{self.kind} {name}", getattr(self, name), n_r))
        if not np.all(self.residual_std > 0):
            raise ValueError(f"{self.kind} residual_std must be > 0, got {self.residual_std}")

    @property
    def kind(self) -> str:
        return self.KIND

    @property
    def latent_dim(self) -> int:
        return int(self.config.latent_dim)

    def decode_n(self, w: F64, xr_n: F64) -> F64:
        """Latent w (..., n_w), normalised residual states (..., n_r) → residual (..., n_r)
        in normalised state units."""
        return decode_residual_n(self.decoder, self.residual_mean, self.residual_std, w, xr_n,
                                 self.latent_dim)

    def ocp_decoder(self) -> MlpSpec:
        """The decoder with the residual scaling folded into its last layer (OCP layout)."""
        return self.decoder.fold_affine(out_scale=self.residual_std,
                                        out_shift=self.residual_mean)


def decoder_file_parts(model: DecoderModel, section: str, extra: dict[str, Any]) -> FileParts:
    """The files of a :class:`DecoderModel`: JSON section ``section`` with its config and
    ``extra``; network ``decoder``; arrays ``{section}.residual_mean|std``."""
    return FileParts(
        sections={section: {
            "config": model.config.to_dict(),
            "decoder_input": ocp_decoder_input(model.normalisation.residual),
            "decoder_output": f"y_r ({model.normalisation.n_r}); y_n = y_r * residual_std + "
                              "residual_mean",
            **extra,
        }},
        networks={"decoder": model.decoder},
        arrays={f"{section}.residual_mean": model.residual_mean,
                f"{section}.residual_std": model.residual_std},
    )


def decoder_array_shapes(section: str) -> Callable[[Mapping[str, Any]], dict[str, tuple[int]]]:
    def shapes(doc: Mapping[str, Any]) -> dict[str, tuple[int]]:
        n_r = doc_n_r(doc)
        return {f"{section}.residual_mean": (n_r,), f"{section}.residual_std": (n_r,)}

    return shapes


def decoder_from_file(cls: type[DecoderModel], config_type: type, section: str) -> Callable[
        [Mapping[str, Any], Mapping[str, MlpSpec], Mapping[str, F64], Any], DecoderModel]:
    """The `from_file` of a :class:`DecoderModel` type written by :func:`decoder_file_parts`:
    the config of JSON section ``section`` (``config_type.from_dict``), the network
    ``decoder`` checked against it, the arrays ``{section}.residual_mean|std``."""

    def from_file(doc: Mapping[str, Any], networks: Mapping[str, MlpSpec],
                  arrays: Mapping[str, F64], normalisation: Any) -> DecoderModel:
        cfg = config_type.from_dict(section_config(doc, section))
        dec = networks["decoder"]
        if (dec.n_in != cfg.latent_dim + normalisation.n_r
                or dec.sizes[1:-1] != list(cfg.decoder_hidden)):
            raise ValueError(f"{cls.KIND} decoder sizes {dec.sizes} do not match the config "
                             f"(latent {cfg.latent_dim}, hidden {list(cfg.decoder_hidden)})")
        return cls(dec, arrays[f"{section}.residual_mean"], arrays[f"{section}.residual_std"],
                   normalisation, cfg)

    return from_file


def section_config(doc: Mapping[str, Any], section: str) -> Mapping[str, Any]:
    """``doc[section]["config"]`` (ValueError naming what is missing)."""
    sec = doc.get(section)
    if not isinstance(sec, Mapping):
        raise ValueError(f"missing section {section!r}")
    cfg = sec.get("config")
    if not isinstance(cfg, Mapping):
        raise ValueError(f"missing {section}.config")
    return cfg
