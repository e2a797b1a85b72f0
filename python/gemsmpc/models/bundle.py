"""The trained model set and its export to the OCP."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from gemsmpc.models.gaussian import GaussianParameters, GaussianResidualModel
from gemsmpc.models.networks import F64, MlpSpec
from gemsmpc.models.normalisation import Normalisation
from gemsmpc.models.prediction import PredictionModel
from gemsmpc.models.uncertainty import UncertaintyModel


@dataclass(frozen=True, eq=False)
class OcpNetworks:
    """What the Rust OCP consumes, everything in normalised units.

    - ``fhat``: ``_core.Mlp`` R⁶ → R³, input [x_n (3), u_n (3)] → next x_n (3).
    - ``decoder``: ``_core.Mlp`` R⁴ → R², input [w (2), x_n[0:2]] → residual on
      (CA50, IMEP) in normalised state units (physical residual / x_std[:2]).
    - ``gaussian_a`` (2,), ``gaussian_b`` (2, 2), ``gaussian_c`` (2, 2) lower triangular:
      y_n = a + B x_n[0:2] + C w in the same units.
    - ``normalisation``: the affine maps x_n = (x − x_mean)/x_std, u_n = (u − u_mean)/u_std.
    - ``fhat_spec``, ``decoder_spec``: the same networks as numpy :class:`MlpSpec`.
    """

    fhat: Any
    decoder: Any
    gaussian_a: F64
    gaussian_b: F64
    gaussian_c: F64
    normalisation: Normalisation
    fhat_spec: MlpSpec
    decoder_spec: MlpSpec


@dataclass(frozen=True, eq=False)
class Models:
    """f̂, the uncertainty model (any registered type, :mod:`gemsmpc.models.uncertainty`), the
    Gaussian residual model and their normalisation.

    ``info`` holds the provenance written to ``models.json`` (seed, data SHA-256, training
    configuration, metrics, loss histories).
    """

    normalisation: Normalisation
    prediction: PredictionModel
    uncertainty: UncertaintyModel
    gaussian: GaussianResidualModel
    info: dict[str, Any] = field(default_factory=dict)
    #: other uncertainty models on the same f̂ ({type: Models}; :mod:`gemsmpc.models.variants`)
    variants: Mapping[str, Models] = field(default_factory=dict)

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
        )
