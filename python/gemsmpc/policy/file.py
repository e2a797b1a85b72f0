"""The policy file: ``policy.json`` (metadata) + ``policy.npz`` (every array, float64).

Format ``gemsmpc-policy``, version 1, of the models' file family (`gemsmpc.models.io`):
no pickles; the JSON records the SHA-256 of the npz; every ``.npy`` header (names, shapes,
dtypes, sizes) is checked against the JSON before any array is allocated; any problem is a
`ModelFileError` naming it.

- ``policy.json``: ``format``, ``format_version``, ``gemsmpc_version``, ``created``,
  ``features`` (names of the n_in inputs, physical units), ``outputs`` (the n_u inputs),
  ``members`` (K), ``network`` (``sizes``, ``activations``: every member has this shape),
  ``n_anchors``, ``guard`` (``max_distance``, ``max_disagreement``, how they were set),
  ``models_sha256`` (the models directory the labels came from), ``training`` (provenance:
  DAgger iterations, exact solves, times), ``weights`` (file name and SHA-256).
- ``policy.npz``: ``member.{m}.{i}.weight`` (out, in) and ``member.{m}.{i}.bias`` (out,) for
  member m and layer i; ``feat_mean``, ``feat_scale`` (n_in,); ``u_lo``, ``u_hi`` (n_u,);
  ``anchors`` (n_anchors, n_in), normalised features.

The evaluation (`reference_decide`, the numpy reference; `PolicyFile.to_core`, the Rust one):
z = (f − feat_mean)/feat_scale; distance = min over anchors ‖z − a‖₂; member m gives
u_m = u_lo + (u_hi − u_lo)·logistic(net_m(clip(z, ±Z_MAX))); u = mean_m u_m; disagreement =
max_j std_m(u_{m,j})/(u_hi_j − u_lo_j) (population std); inside = distance ≤ max_distance and
disagreement ≤ max_disagreement.
"""

from __future__ import annotations

import datetime as _dt
import io
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gemsmpc.checks import check_format_version, is_int
from gemsmpc.errors import ModelFileError
from gemsmpc.fileio import atomic_write, jsonable, sha256_bytes
from gemsmpc.models.io import _check_headers, _load_net, _net_shapes, _npz_headers
from gemsmpc.models.networks import F64, MlpSpec

FORMAT = "gemsmpc-policy"
FORMAT_VERSION = 1
JSON_NAME = "policy.json"
WEIGHTS_NAME = "policy.npz"
#: The networks see the normalised features clipped to ±Z_MAX (as `gemsmpc_core::policy`).
Z_MAX = 1e6


def logistic(y: F64) -> F64:
    """1/(1 + e^{−y}) without overflow (the formula of the Rust core)."""
    y = np.asarray(y, dtype=np.float64)
    e = np.exp(-np.abs(y))
    return np.where(y >= 0, 1.0 / (1.0 + e), e / (1.0 + e))


@dataclass(frozen=True, eq=False)
class PolicyFile:
    """A policy: K member networks, feature normalisation, the input box, guard anchors and
    thresholds (module doc), and provenance `info` (JSON-able)."""

    members: tuple[MlpSpec, ...]
    feat_mean: F64
    feat_scale: F64
    u_lo: F64
    u_hi: F64
    anchors: F64
    max_distance: float
    max_disagreement: float
    #: names with units (`gemsmpc.experiments.dagger.policy_names`: x_k, then the reference
    #: of cycle k; the inputs); empty: ``feature_<i>``, ``output_<j>``
    features: tuple[str, ...] = ()
    outputs: tuple[str, ...] = ()
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.members:
            raise ValueError("policy: needs at least one member network")
        first = self.members[0]
        for m, net in enumerate(self.members):
            if net.sizes != first.sizes or net.activations != first.activations:
                raise ValueError(f"policy: member {m} differs in shape from member 0")
        if first.activations[-1] != "identity":
            raise ValueError("policy: the members' last layer must be linear (identity)")
        n_in, n_u = first.n_in, first.n_out
        for name, n in (("feat_mean", n_in), ("feat_scale", n_in), ("u_lo", n_u), ("u_hi", n_u)):
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if a.shape != (n,) or not np.all(np.isfinite(a)):
                raise ValueError(f"policy: {name} must be {n} finite values, got {a}")
            object.__setattr__(self, name, a)
        if np.any(self.feat_scale <= 0):
            raise ValueError("policy: feat_scale must be positive")
        if np.any(self.u_lo >= self.u_hi):
            raise ValueError("policy: u_lo must be below u_hi")
        anchors = np.ascontiguousarray(self.anchors, dtype=np.float64)
        if anchors.ndim != 2 or anchors.shape[1] != n_in or anchors.shape[0] < 1:
            raise ValueError(f"policy: anchors must be (n >= 1, {n_in}), got {anchors.shape}")
        if not np.all(np.isfinite(anchors)):
            raise ValueError("policy: anchors must be finite")
        object.__setattr__(self, "anchors", anchors)
        for name in ("max_distance", "max_disagreement"):
            v = float(getattr(self, name))
            if not v >= 0:
                raise ValueError(f"policy: {name} must be >= 0, got {v}")
            object.__setattr__(self, name, v)
        if not self.features:
            object.__setattr__(self, "features", tuple(f"feature_{i}" for i in range(n_in)))
        if not self.outputs:
            object.__setattr__(self, "outputs", tuple(f"output_{j}" for j in range(n_u)))
        if len(self.features) != n_in or len(self.outputs) != n_u:
            raise ValueError("policy: features/outputs names do not match the network")

    @property
    def n_in(self) -> int:
        return self.members[0].n_in

    @property
    def n_u(self) -> int:
        return self.members[0].n_out

    def to_core(self) -> Any:
        """The Rust policy ``gemsmpc._core.Policy`` with these parameters."""
        from gemsmpc import _core

        return _core.Policy(
            [m.to_core() for m in self.members],
            self.feat_mean, self.feat_scale, self.u_lo, self.u_hi, self.anchors,
            self.max_distance, self.max_disagreement,
        )


def reference_decide(p: PolicyFile, features: F64) -> tuple[F64, F64, F64]:
    """The numpy reference of the policy for features (..., n_in) → (u (..., n_u),
    distance (...), disagreement (...)). Port these lines to a control unit."""
    with np.errstate(over="ignore"):  # features near the float limit: z, distance = inf
        z = (np.asarray(features, dtype=np.float64) - p.feat_mean) / p.feat_scale
        distance = np.sqrt(((z[..., None, :] - p.anchors) ** 2).sum(-1)).min(-1)
    zc = np.clip(z, -Z_MAX, Z_MAX)
    us = np.stack([p.u_lo + (p.u_hi - p.u_lo) * logistic(m.forward(zc)) for m in p.members])
    u = np.clip(us.mean(0), p.u_lo, p.u_hi)
    disagreement = (us.std(0) / (p.u_hi - p.u_lo)).max(-1)
    return u, distance, disagreement


def save_policy(p: PolicyFile, out_dir: str | Path) -> Path:
    """Write ``policy.npz`` then ``policy.json`` (atomically) into `out_dir`; returns the
    JSON's path."""
    from gemsmpc import __version__

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, F64] = {}
    for m, net in enumerate(p.members):
        for i, (w, b) in enumerate(zip(net.weights, net.biases, strict=True)):
            arrays[f"member.{m}.{i}.weight"] = w
            arrays[f"member.{m}.{i}.bias"] = b
    arrays.update(feat_mean=p.feat_mean, feat_scale=p.feat_scale, u_lo=p.u_lo, u_hi=p.u_hi,
                  anchors=p.anchors)
    buf = io.BytesIO()
    np.savez(buf, **{k: np.ascontiguousarray(v, dtype=np.float64) for k, v in arrays.items()})
    wbytes = buf.getvalue()
    net = p.members[0]
    doc = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "gemsmpc_version": __version__,
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "features": list(p.features),
        "outputs": list(p.outputs),
        "members": len(p.members),
        "network": {"sizes": net.sizes, "activations": list(net.activations)},
        "n_anchors": int(p.anchors.shape[0]),
        "saturation": "u = u_lo + (u_hi - u_lo) * logistic(net(z)), mean over members",
        "guard": {
            "max_distance": p.max_distance,
            "max_disagreement": p.max_disagreement,
            **{k: v for k, v in p.info.get("guard", {}).items()
               if k not in ("max_distance", "max_disagreement")},
        },
        **{k: v for k, v in p.info.items() if k != "guard"},
        "weights": {"file": WEIGHTS_NAME, "sha256": sha256_bytes(wbytes)},
    }
    jbytes = (json.dumps(jsonable(doc), indent=2, allow_nan=False) + "\n").encode()
    atomic_write(out / WEIGHTS_NAME, wbytes)
    atomic_write(out / JSON_NAME, jbytes)
    return out / JSON_NAME


def _req(d: Any, key: str, where: str = "") -> Any:
    if not isinstance(d, dict) or key not in d:
        raise ModelFileError(f"{JSON_NAME}: missing {where}{key!r}")
    return d[key]


def load_policy(policy_dir: str | Path) -> PolicyFile:
    """Load and validate a policy directory written by `save_policy`.

    # Errors
    `ModelFileError` naming the problem: missing directory or file, invalid JSON, another
    format or version, npz not matching the JSON's SHA-256, missing/extra arrays, wrong
    shapes or dtypes (checked on the .npy headers before anything is allocated), non-finite
    values, inconsistent parameters.
    """
    d = Path(policy_dir)
    if not d.is_dir():
        raise ModelFileError(f"policy directory {str(d)!r} does not exist")
    jpath, wpath = d / JSON_NAME, d / WEIGHTS_NAME
    if not jpath.is_file():
        raise ModelFileError(f"{JSON_NAME} missing in {str(d)!r}")
    try:
        doc = json.loads(jpath.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFileError(f"{JSON_NAME} is not valid JSON: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ModelFileError(f"{JSON_NAME}: not a {FORMAT!r} file")
    check_format_version(doc.get("format_version"), FORMAT_VERSION, JSON_NAME, ModelFileError)
    if not wpath.is_file():
        raise ModelFileError(f"{WEIGHTS_NAME} missing in {str(d)!r}")
    wbytes = wpath.read_bytes()
    if sha256_bytes(wbytes) != _req(_req(doc, "weights"), "sha256", "weights."):
        raise ModelFileError(
            f"{WEIGHTS_NAME} does not match {JSON_NAME} (SHA-256 differs): corrupt or mixed files"
        )
    k = _req(doc, "members")
    n_anchors = _req(doc, "n_anchors")
    if not (is_int(k) and k >= 1) or not (is_int(n_anchors) and n_anchors >= 1):
        raise ModelFileError(f"{JSON_NAME}: members and n_anchors must be positive integers")
    net_desc = _req(doc, "network")
    expected: dict[str, tuple[int, ...]] = {}
    for m in range(k):
        expected.update(_net_shapes(f"member.{m}", net_desc))
    sizes = net_desc["sizes"]
    n_in, n_u = int(sizes[0]), int(sizes[-1])
    fixed = {"feat_mean": (n_in,), "feat_scale": (n_in,), "u_lo": (n_u,), "u_hi": (n_u,),
             "anchors": (n_anchors, n_in)}
    expected.update(fixed)
    _check_headers(_npz_headers(wbytes), expected, set(), len(wbytes))
    try:
        with np.load(io.BytesIO(wbytes), allow_pickle=False) as npz:
            arrays = {key: np.asarray(npz[key]) for key in npz.files}
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
        raise ModelFileError(f"{WEIGHTS_NAME} cannot be read: {exc}") from None
    for key, a in arrays.items():
        if not np.all(np.isfinite(a)):
            raise ModelFileError(f"{WEIGHTS_NAME}: {key} has non-finite values")
    members = tuple(_load_net(f"member.{m}", net_desc, arrays) for m in range(k))
    guard = _req(doc, "guard")
    info = {key: v for key, v in doc.items()
            if key not in ("format", "format_version", "weights", "members", "network",
                           "n_anchors", "features", "outputs", "saturation")}
    try:
        return PolicyFile(
            members, arrays["feat_mean"], arrays["feat_scale"], arrays["u_lo"], arrays["u_hi"],
            arrays["anchors"], float(_req(guard, "max_distance", "guard.")),
            float(_req(guard, "max_disagreement", "guard.")),
            tuple(_req(doc, "features")), tuple(_req(doc, "outputs")), info,
        )
    except (ValueError, TypeError) as exc:
        raise ModelFileError(f"{JSON_NAME}/{WEIGHTS_NAME} inconsistent: {exc}") from None


def policy_sha256(policy_dir: str | Path) -> str:
    """SHA-256 of the policy's npz as its JSON records it (identifies the policy)."""
    doc = json.loads((Path(policy_dir) / JSON_NAME).read_text())
    return str(doc["weights"]["sha256"])
