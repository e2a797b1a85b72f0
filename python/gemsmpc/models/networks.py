"""Plain feed-forward networks as numbers: one representation for torch, numpy, files and Rust.

An :class:`MlpSpec` is the list of affine layers ``z_{l+1} = act_l(W_l z_l + b_l)`` with
``W_l`` of shape (out, in) — the layout of ``torch.nn.Linear`` and of ``gemsmpc._core.Mlp``.
All arrays are float64. Activation names: ``identity, relu, tanh, softplus, silu``;
softplus is the exact ``log(1 + e^z)`` everywhere (torch's default switches to the
identity above z = 20, which differs by ~2e-9 from the exact value, more than the 1e-10 the
export test allows).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

F64 = npt.NDArray[np.float64]

ACTIVATIONS = ("identity", "relu", "tanh", "softplus", "silu")


class ExactSoftplus(nn.Module):
    """softplus(z) = log(1 + e^z), computed stably for every z (no threshold switch)."""

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return torch.logaddexp(z, torch.zeros_like(z))


def torch_activation(name: str) -> nn.Module:
    """The torch module of an activation name."""
    if name == "identity":
        return nn.Identity()
    if name == "relu":
        return nn.ReLU()
    if name == "tanh":
        return nn.Tanh()
    if name == "softplus":
        return ExactSoftplus()
    if name == "silu":
        return nn.SiLU()
    raise ValueError(f"unknown activation {name!r}; expected one of {ACTIVATIONS}")


def _np_activation(name: str, z: F64) -> F64:
    if name == "identity":
        return z
    if name == "relu":
        return np.maximum(z, 0.0)
    if name == "tanh":
        return np.tanh(z)
    if name == "softplus":
        return np.logaddexp(z, 0.0)
    if name == "silu":
        return z / (1.0 + np.exp(-z))
    raise ValueError(f"unknown activation {name!r}")


def _np_activation_derivative(name: str, z: F64) -> F64:
    if name == "identity":
        return np.ones_like(z)
    if name == "relu":
        return (z > 0).astype(np.float64)
    if name == "tanh":
        t = np.tanh(z)
        return 1.0 - t * t
    s = 1.0 / (1.0 + np.exp(-z))
    if name == "softplus":
        return s
    if name == "silu":
        return s + z * s * (1.0 - s)
    raise ValueError(f"unknown activation {name!r}")


# torch layer class name -> activation name; layers that are the identity at inference.
_TORCH_ACTIVATIONS = {
    "Tanh": "tanh",
    "ReLU": "relu",
    "SiLU": "silu",
    "Softplus": "softplus",
    "ExactSoftplus": "softplus",
}
_NO_OPS = ("Identity", "Dropout")


def _flatten(module: nn.Module) -> list[nn.Module]:
    """The leaf layers of a (possibly nested) nn.Sequential, in order."""
    out: list[nn.Module] = []
    for child in module.children():
        out.extend(_flatten(child) if isinstance(child, nn.Sequential) else [child])
    return out


@dataclass(frozen=True, eq=False)
class MlpSpec:
    """A feed-forward network: weights (out, in), biases (out,), one activation per layer."""

    weights: tuple[F64, ...]
    biases: tuple[F64, ...]
    activations: tuple[str, ...]

    def __post_init__(self) -> None:
        # C order whatever the source, as a loaded network holds them: numpy's products take
        # the same BLAS kernel for a built and a loaded network (see GaussianParameters)
        ws = tuple(np.array(w, dtype=np.float64, order="C") for w in self.weights)
        bs = tuple(np.array(b, dtype=np.float64, order="C") for b in self.biases)
        acts = tuple(str(a) for a in self.activations)
        if not ws or not (len(ws) == len(bs) == len(acts)):
            raise ValueError(
                f"MlpSpec: need equally many (>= 1) weights, biases and activations, got "
                f"{len(ws)}, {len(bs)}, {len(acts)}"
            )
        for i, (w, b, a) in enumerate(zip(ws, bs, acts, strict=True)):
            if w.ndim != 2:
                raise ValueError(f"MlpSpec: layer {i} weight must be 2-D, got shape {w.shape}")
            if b.shape != (w.shape[0],):
                raise ValueError(
                    f"MlpSpec: layer {i} bias shape {b.shape}, expected ({w.shape[0]},)"
                )
            if i > 0 and w.shape[1] != ws[i - 1].shape[0]:
                raise ValueError(
                    f"MlpSpec: layer {i} takes {w.shape[1]} inputs but layer {i - 1} gives "
                    f"{ws[i - 1].shape[0]}"
                )
            if a not in ACTIVATIONS:
                raise ValueError(f"MlpSpec: layer {i} activation {a!r} not in {ACTIVATIONS}")
            if not (np.all(np.isfinite(w)) and np.all(np.isfinite(b))):
                raise ValueError(f"MlpSpec: layer {i} has non-finite weights or biases")
            w.setflags(write=False)
            b.setflags(write=False)
        object.__setattr__(self, "weights", ws)
        object.__setattr__(self, "biases", bs)
        object.__setattr__(self, "activations", acts)

    @property
    def n_in(self) -> int:
        return int(self.weights[0].shape[1])

    @property
    def n_out(self) -> int:
        return int(self.weights[-1].shape[0])

    @property
    def sizes(self) -> list[int]:
        """Layer widths [n_in, hidden..., n_out]."""
        return [self.n_in] + [int(w.shape[0]) for w in self.weights]

    def forward(self, x: F64) -> F64:
        """Evaluate on x (..., n_in) → (..., n_out) in numpy float64."""
        z = np.asarray(x, dtype=np.float64)
        if z.ndim == 0 or z.shape[-1] != self.n_in:
            raise ValueError(f"MlpSpec.forward: expected (..., {self.n_in}), got {z.shape}")
        for w, b, a in zip(self.weights, self.biases, self.activations, strict=True):
            z = _np_activation(a, z @ w.T + b)
        return z

    def value_jacobian(self, z: F64) -> tuple[F64, F64]:
        """y = net(z) (n_out,) and its Jacobian ∂y/∂z (n_out, n_in) at one input z (n_in,)
        (forward mode through the layers; the same values as `forward`)."""
        y = np.asarray(z, dtype=np.float64).ravel()
        if y.shape != (self.n_in,):
            raise ValueError(f"MlpSpec.value_jacobian: expected ({self.n_in},), got {y.shape}")
        jac = np.eye(self.n_in)
        for w, b, a in zip(self.weights, self.biases, self.activations, strict=True):
            pre = w @ y + b
            y = _np_activation(a, pre)
            jac = _np_activation_derivative(a, pre)[:, None] * (w @ jac)
        return y, jac

    def to_torch(self) -> nn.Sequential:
        """A float64 ``nn.Sequential`` with these parameters (Linear, activation, ...)."""
        layers: list[nn.Module] = []
        for w, b, a in zip(self.weights, self.biases, self.activations, strict=True):
            lin = nn.Linear(w.shape[1], w.shape[0], dtype=torch.float64)
            with torch.no_grad():
                lin.weight.copy_(torch.from_numpy(np.array(w, dtype=np.float64)))
                lin.bias.copy_(torch.from_numpy(np.array(b, dtype=np.float64)))
            layers.append(lin)
            if a != "identity":
                layers.append(torch_activation(a))
        return nn.Sequential(*layers)

    @classmethod
    def from_torch(cls, module: nn.Sequential) -> MlpSpec:
        """The parameters of an ``nn.Sequential`` of ``nn.Linear`` layers, each optionally
        followed by one activation, as float64 copies (``(out, in)`` weights).

        Supported activations: ``nn.Tanh``, ``nn.ReLU``, ``nn.SiLU``, ``nn.Softplus(beta=1)``
        with threshold >= 20 and :class:`ExactSoftplus` (the kernels compute the exact
        softplus, which differs from torch's linear cut-off above the threshold by at most
        ln(1 + e^-20) = 2.1e-9). ``nn.Identity`` and ``nn.Dropout`` are skipped (inference
        semantics); nested ``nn.Sequential`` is flattened.

        # Errors
        TypeError if ``module`` is not an ``nn.Sequential``; ValueError for unsupported
        layers or orders (an activation first or twice in a row), Softplus with beta != 1 or
        threshold < 20, or no Linear layer at all.
        """
        if not isinstance(module, nn.Sequential):
            raise TypeError(
                f"from_torch expects a torch.nn.Sequential, got {type(module).__name__}"
            )
        weights: list[F64] = []
        biases: list[F64] = []
        acts: list[str] = []
        pending = False  # the last Linear has no activation yet
        for i, layer in enumerate(_flatten(module)):
            name = type(layer).__name__
            if isinstance(layer, nn.Linear):
                if pending:
                    acts.append("identity")
                w = layer.weight.detach().to("cpu", dtype=torch.float64).numpy()
                weights.append(np.ascontiguousarray(w, dtype=np.float64))
                if layer.bias is None:
                    biases.append(np.zeros(w.shape[0]))
                else:
                    b = layer.bias.detach().to("cpu", dtype=torch.float64).numpy()
                    biases.append(np.ascontiguousarray(b, dtype=np.float64))
                pending = True
            elif name in _NO_OPS:
                continue
            elif name in _TORCH_ACTIVATIONS:
                if not pending:
                    where = "first" if not weights else "right after another activation"
                    raise ValueError(
                        f"layer {i} ({name}): an activation must follow an nn.Linear, "
                        f"found it {where}"
                    )
                if isinstance(layer, nn.Softplus):
                    if layer.beta != 1:
                        raise ValueError(
                            f"layer {i}: only Softplus(beta=1) is supported, got "
                            f"beta={layer.beta}"
                        )
                    if layer.threshold < 20:
                        raise ValueError(
                            f"layer {i}: Softplus threshold must be >= 20 (torch default), "
                            f"got {layer.threshold}"
                        )
                acts.append(_TORCH_ACTIVATIONS[name])
                pending = False
            else:
                supported = ", ".join(["Linear", *_TORCH_ACTIVATIONS, *_NO_OPS])
                raise ValueError(f"layer {i}: unsupported layer {name} (supported: {supported})")
        if not weights:
            raise ValueError("the module has no nn.Linear layer")
        if pending:
            acts.append("identity")
        return cls(tuple(weights), tuple(biases), tuple(acts))

    def to_core(self) -> Any:
        """The Rust network ``gemsmpc._core.Mlp`` with these parameters."""
        from gemsmpc import _core

        return _core.Mlp(
            [np.ascontiguousarray(w) for w in self.weights],
            [np.ascontiguousarray(b) for b in self.biases],
            list(self.activations),
        )

    def fold_affine(
        self,
        in_scale: F64 | None = None,
        in_shift: F64 | None = None,
        out_scale: F64 | None = None,
        out_shift: F64 | None = None,
    ) -> MlpSpec:
        """The network x ↦ out_scale ⊙ net(in_scale ⊙ x + in_shift) + out_shift.

        Folded into the first and last layer (the last activation must be the identity
        when an output map is given), so no extra affine maps are needed outside.
        """
        ws = list(self.weights)
        bs = list(self.biases)
        if in_scale is not None or in_shift is not None:
            s = np.ones(self.n_in) if in_scale is None else np.asarray(in_scale, np.float64)
            t = np.zeros(self.n_in) if in_shift is None else np.asarray(in_shift, np.float64)
            if s.shape != (self.n_in,) or t.shape != (self.n_in,):
                raise ValueError(f"fold_affine: input maps must be ({self.n_in},)")
            bs[0] = bs[0] + ws[0] @ t
            ws[0] = ws[0] * s[None, :]
        if out_scale is not None or out_shift is not None:
            if self.activations[-1] != "identity":
                raise ValueError("fold_affine: output map needs an identity last layer")
            s = np.ones(self.n_out) if out_scale is None else np.asarray(out_scale, np.float64)
            t = np.zeros(self.n_out) if out_shift is None else np.asarray(out_shift, np.float64)
            if s.shape != (self.n_out,) or t.shape != (self.n_out,):
                raise ValueError(f"fold_affine: output maps must be ({self.n_out},)")
            ws[-1] = ws[-1] * s[:, None]
            bs[-1] = bs[-1] * s + t
        return MlpSpec(tuple(ws), tuple(bs), self.activations)

    def n_parameters(self) -> int:
        return int(sum(w.size + b.size for w, b in zip(self.weights, self.biases, strict=True)))


def build_mlp(sizes: Sequence[int], hidden_activation: str, out_activation: str = "identity"):
    """A fresh float64 ``nn.Sequential`` (torch default init, from the global torch RNG)."""
    if len(sizes) < 2 or any(int(s) < 1 for s in sizes):
        raise ValueError(f"build_mlp: invalid layer sizes {list(sizes)}")
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(int(sizes[i]), int(sizes[i + 1]), dtype=torch.float64))
        act = hidden_activation if i < len(sizes) - 2 else out_activation
        if act != "identity":
            layers.append(torch_activation(act))
    return nn.Sequential(*layers)


def derive_seed(seed: int, stream: str) -> int:
    """A 63-bit seed for one named random stream of a seeded training run."""
    tag = [ord(c) for c in stream]
    state = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, *tag]).generate_state(1, np.uint64)
    return int(state[0] >> np.uint64(1))


@contextmanager
def deterministic_torch(seed: int, threads: int = 1) -> Iterator[torch.Generator]:
    """Seeded, deterministic torch on the CPU for the duration of a training run.

    Seeds the global torch RNG (used by the layer initialisers) from ``seed``, enables
    ``torch.use_deterministic_algorithms(True)``, runs on ``threads`` intra-op threads
    (default 1: these nets are too small to gain from more, a fixed count keeps reductions
    reproducible, and oversubscribed shared cores made 2 threads ~10x slower here) and
    yields an independent generator for shuffling and noise. The caller's RNG state,
    thread count and determinism flag are restored afterwards.
    """
    prev = torch.are_deterministic_algorithms_enabled()
    prev_threads = torch.get_num_threads()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(derive_seed(seed, "init"))
        torch.use_deterministic_algorithms(True)
        torch.set_num_threads(max(1, int(threads)))
        try:
            yield torch.Generator().manual_seed(derive_seed(seed, "stream"))
        finally:
            torch.use_deterministic_algorithms(prev)
            torch.set_num_threads(prev_threads)
