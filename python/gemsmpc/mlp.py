"""Bridge from torch MLPs to the Rust kernels :class:`gemsmpc._core.Mlp`.

torch is imported lazily, inside the functions, so that importing :mod:`gemsmpc.mlp` stays
cheap.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from gemsmpc._core import Mlp

if TYPE_CHECKING:
    import torch

__all__ = ["Mlp", "from_torch", "to_arrays"]

F64 = npt.NDArray[np.float64]

# torch layer class name -> Rust activation name.
_ACTIVATIONS = {
    "Tanh": "tanh",
    "ReLU": "relu",
    "SiLU": "silu",
    "Softplus": "softplus",
}
# Layers that are the identity at inference time.
_NO_OPS = ("Identity", "Dropout")


def _flatten(module: Any) -> list[Any]:
    """The leaf layers of a (possibly nested) nn.Sequential, in order."""
    import torch.nn as nn

    out: list[Any] = []
    for child in module.children():
        if isinstance(child, nn.Sequential):
            out.extend(_flatten(child))
        else:
            out.append(child)
    return out


def to_arrays(module: torch.nn.Sequential) -> tuple[list[F64], list[F64], list[str]]:
    """Parameters of an ``nn.Sequential`` of ``nn.Linear`` layers, each optionally followed
    by one activation, as float64 copies: ``(weights, biases, activations)`` with
    ``weights[l]`` of shape (out, in), ``biases[l]`` of shape (out,) and activation names
    ("identity" when a Linear is not followed by an activation).

    Supported activations: ``nn.Tanh``, ``nn.ReLU``, ``nn.SiLU``, ``nn.Softplus(beta=1)``
    (threshold >= 20; the Rust kernel computes the exact softplus, which differs from torch's
    linear cut-off above the threshold by at most ln(1 + e^-20) = 2.1e-9). ``nn.Identity``
    and ``nn.Dropout`` are skipped (inference semantics); nested ``nn.Sequential`` is
    flattened.

    Raises:
        TypeError: if ``module`` is not an ``nn.Sequential``.
        ValueError: for unsupported layers or orders (an activation first or twice in a
            row), Softplus with beta != 1 or threshold < 20, or no Linear layer at all.
    """
    import torch.nn as nn

    if not isinstance(module, nn.Sequential):
        raise TypeError(f"from_torch expects a torch.nn.Sequential, got {type(module).__name__}")
    weights: list[F64] = []
    biases: list[F64] = []
    acts: list[str] = []
    pending = False  # the last Linear has no activation yet
    for i, layer in enumerate(_flatten(module)):
        name = type(layer).__name__
        if isinstance(layer, nn.Linear):
            if pending:
                acts.append("identity")
            w = layer.weight.detach().to("cpu", dtype=_torch_f64()).numpy()
            weights.append(np.ascontiguousarray(w, dtype=np.float64))
            if layer.bias is None:
                biases.append(np.zeros(w.shape[0]))
            else:
                b = layer.bias.detach().to("cpu", dtype=_torch_f64()).numpy()
                biases.append(np.ascontiguousarray(b, dtype=np.float64))
            pending = True
        elif name in _NO_OPS:
            continue
        elif name in _ACTIVATIONS:
            if not pending:
                where = "first" if not weights else "right after another activation"
                raise ValueError(
                    f"layer {i} ({name}): an activation must follow an nn.Linear, found it {where}"
                )
            if isinstance(layer, nn.Softplus):
                if layer.beta != 1:
                    raise ValueError(
                        f"layer {i}: only Softplus(beta=1) is supported, got beta={layer.beta}"
                    )
                if layer.threshold < 20:
                    raise ValueError(
                        f"layer {i}: Softplus threshold must be >= 20 (torch default), got "
                        f"{layer.threshold}"
                    )
            acts.append(_ACTIVATIONS[name])
            pending = False
        else:
            supported = ", ".join(["Linear", *_ACTIVATIONS, *_NO_OPS])
            raise ValueError(f"layer {i}: unsupported layer {name} (supported: {supported})")
    if not weights:
        raise ValueError("the module has no nn.Linear layer")
    if pending:
        acts.append("identity")
    return weights, biases, acts


def _torch_f64() -> Any:
    import torch

    return torch.float64


def from_torch(module: torch.nn.Sequential) -> Mlp:
    """The Rust MLP with the parameters of ``module`` (see :func:`to_arrays` for what is
    supported). The result is independent of ``module`` (parameters are copied).
    """
    return Mlp(*to_arrays(module))
