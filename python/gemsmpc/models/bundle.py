"""The trained model set and its export to the OCP."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from gemsmpc.models.gaussian import GaussianParameters, GaussianResidualModel
from gemsmpc.models.networks import F64, MlpSpec
from gemsmpc.models.normalisation import Normalisation, resolve_system
from gemsmpc.models.prediction import PredictionModel
from gemsmpc.models.uncertainty import UncertaintyModel

if TYPE_CHECKING:
    from gemsmpc.system import System


@dataclass(frozen=True, eq=False)
class OcpNetworks:
    """What the Rust OCP consumes, everything in normalised units (n_x states, n_u inputs,
    n_r residual states, n_w latent dimensions).

    - ``fhat``: ``_core.Mlp`` R^(n_x+n_u) → R^n_x, input [x_n (n_x), u_n (n_u)] → next x_n.
    - ``decoder``: ``_core.Mlp`` R^(n_w+n_r) → R^n_r, input [w (n_w), x_n[residual] (n_r)] →
      residual on the residual states in normalised state units (physical residual /
      x_std[residual]).
    - ``gaussian_a`` (n_r,), ``gaussian_b`` (n_r, n_r), ``gaussian_c`` (n_r, n_r) lower
      triangular: y_n = a + B x_n[residual] + C w, w ~ N(0, I_{n_r}), in the same units.
    - ``normalisation``: the affine maps x_n = (x − x_mean)/x_std, u_n = (u − u_mean)/u_std.
    - ``fhat_spec``, ``decoder_spec``: the same networks as numpy :class:`MlpSpec`.
    - ``residual``: the residual state indices; ``n_w``: the decoder's latent dimension.
    """

    fhat: Any
    decoder: Any
    gaussian_a: F64
    gaussian_b: F64
    gaussian_c: F64
    normalisation: Normalisation
    fhat_spec: MlpSpec
    decoder_spec: MlpSpec
    residual: tuple[int, ...] = ()
    n_w: int = 0

    def __post_init__(self) -> None:
        # defaults for callers that build one without them: the normalisation's residual
        # and the decoder's inputs beyond the residual states
        if not self.residual:
            object.__setattr__(self, "residual", tuple(self.normalisation.residual))
        if not self.n_w:
            object.__setattr__(self, "n_w", int(self.decoder_spec.n_in) - len(self.residual))


@dataclass(frozen=True, eq=False)
class Models:
    """f̂, the uncertainty model (any registered type, :mod:`gemsmpc.models.uncertainty`), the
    Gaussian residual model and their normalisation.

    ``info`` holds the provenance written to ``models.json`` (seed, data SHA-256, training
    configuration, metrics, loss histories). ``system``: the System the models were trained
    for (None: the virtual engine), recorded in ``models.json``.
    """

    normalisation: Normalisation
    prediction: PredictionModel
    uncertainty: UncertaintyModel
    gaussian: GaussianResidualModel
    info: dict[str, Any] = field(default_factory=dict)
    #: other uncertainty models on the same f̂ ({type: Models}; :mod:`gemsmpc.models.variants`)
    variants: Mapping[str, Models] = field(default_factory=dict)
    system: System | None = None

    def __post_init__(self) -> None:
        s = resolve_system(self.system)
        object.__setattr__(self, "system", s)
        d = s.dims
        n = self.normalisation
        if (n.n_x, n.n_u, n.residual) != (d.n_x, d.n_u, d.residual):
            raise ValueError(f"models of n_x = {n.n_x}, n_u = {n.n_u}, residual "
                             f"{list(n.residual)} do not belong to system {s.name!r} (n_x = "
                             f"{d.n_x}, n_u = {d.n_u}, residual {list(d.residual)})")
        if self.uncertainty.latent_dim != d.n_w and self.uncertainty.kind != "gaussian":
            raise ValueError(f"the {self.uncertainty.kind} model has latent dimension "
                             f"{self.uncertainty.latent_dim}; system {s.name!r} has n_w = "
                             f"{d.n_w} (its latent_dim)")

    def for_system(self, system: System) -> Models:
        """These models serving `system` (its weights, horizon, plant ...): allowed when it
        agrees with the models' system on everything they depend on (`System.model_key`),
        else ValueError (one line). The same object for the same system."""
        import dataclasses

        system = resolve_system(system)
        if system == self.system:
            return self
        if system.model_key() != self.system.model_key():
            raise ValueError(f"the models are of system {self.system.name!r}, not of "
                             f"{system.name!r}: they differ in states, inputs, noise or "
                             f"latent dimension or normalisation")
        return dataclasses.replace(
            self, system=system,
            variants={k: v.for_system(system) for k, v in self.variants.items()})

    def variant(self, kind: str) -> Models:
        """The model set with uncertainty type `kind` on this f̂: this one if it is its type,
        else the variant; ValueError saying how to train a missing one."""
        if self.uncertainty.kind == kind:
            return self
        try:
            return self.variants[kind]
        except KeyError:
            have = ", ".join(sorted(self.variants)) or "none"
            raise ValueError(
                f"the models have no {kind!r} variant (uncertainty {self.uncertainty.kind!r}; "
                f"variants: {have}); train it with `gemsmpc train ... --variants {kind}`"
            ) from None

    def ocp_networks(self) -> OcpNetworks:
        """The folded Rust networks and the Gaussian parameters for the OCP."""
        g: GaussianParameters = self.gaussian.normalised()
        fhat_spec = self.prediction.net
        dec_spec = self.uncertainty.ocp_decoder()
        return OcpNetworks(
            fhat=fhat_spec.to_core(),
            decoder=dec_spec.to_core(),
            gaussian_a=g.a,
            gaussian_b=g.B,
            gaussian_c=g.C,
            normalisation=self.normalisation,
            fhat_spec=fhat_spec,
            decoder_spec=dec_spec,
            residual=tuple(self.normalisation.residual),
            n_w=int(self.uncertainty.latent_dim),
        )
