"""The learned policy as an ONNX model (`gemsmpc export --format onnx`, docs/policy.md
"Deploying without Python"), for onnxruntime users.

Inputs ``x`` (N, n_x) and ``ref`` (N, n_ref), float64, physical units (the feature names are
in the model's metadata, ``features``/``outputs``); outputs ``u`` (N, n_u) float64 in the
input box and ``inside`` (N,) bool (True: the guard trusts the policy; False: hand over), plus
``distance`` (N,) and ``disagreement`` (N,) float64, the guard's measurements. Double precision
throughout, opset 18, the same formulas as the Rust core (`gemsmpc.policy.file` module doc):
the K members run as one batched MatMul per layer on weights stacked (K, in, out); the
logistic is the Rust one, where(y ≥ 0, 1/(1+e), e/(1+e)) with e = exp(−|y|); the distance is
the broadcast (N, n_anchors, n_in) difference, squared, summed, min, sqrt.

Unlike the C file and the Rust core, a graph cannot refuse an input: a NaN feature gives NaN
in ``u``, ±inf is clipped like a huge value; ``inside`` is False for both. Check the inputs
before (the Rust core refuses them).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from gemsmpc.fileio import atomic_write
from gemsmpc.policy.export_c import EXP_CLAMP
from gemsmpc.policy.file import Z_MAX, PolicyFile

OPSET = 18
IR_VERSION = 8  # the IR of opset 18; onnxruntime >= 1.14 loads it


def onnx_model(p: PolicyFile, n_x: int, provenance: str = "") -> Any:
    """The `onnx.ModelProto` of policy `p` whose first `n_x` features are the state x, the
    rest the reference (module doc); checked by `onnx.checker.check_model`."""
    try:
        import onnx
        from onnx import TensorProto, helper, numpy_helper
    except ImportError as exc:
        from gemsmpc.errors import MissingExtraError

        raise MissingExtraError(f"--format onnx needs the onnx package: pip install "
                                f"'gemsmpc[export]' ({exc})") from None

    if not (0 <= n_x <= p.n_in):
        raise ValueError(f"export: n_x = {n_x} must be in [0, {p.n_in}] (the policy's features)")
    n_in, n_u, k = p.n_in, p.n_u, len(p.members)
    n_ref = n_in - n_x
    acts = p.members[0].activations
    inits: list[Any] = []
    nodes: list[Any] = []

    def const(name: str, value: Any, dtype: Any = np.float64) -> str:
        inits.append(numpy_helper.from_array(np.ascontiguousarray(value, dtype=dtype), name))
        return name

    counter = [0]

    def node(op: str, inputs: list[str], out: str | None = None, **attrs: Any) -> str:
        counter[0] += 1
        name = out or f"t{counter[0]}_{op.lower()}"
        nodes.append(helper.make_node(op, inputs, [name], name=f"n{counter[0]}_{op}", **attrs))
        return name

    zero, one = const("zero", 0.0), const("one", 1.0)
    # features (N, n_in); a 0-column input cannot be declared, so n_x or n_ref 0 skips it
    graph_inputs = []
    parts = []
    if n_x:
        graph_inputs.append(helper.make_tensor_value_info("x", TensorProto.DOUBLE, ["N", n_x]))
        parts.append("x")
    if n_ref:
        graph_inputs.append(
            helper.make_tensor_value_info("ref", TensorProto.DOUBLE, ["N", n_ref]))
        parts.append("ref")
    f = node("Concat", parts, axis=1) if len(parts) == 2 else node("Identity", parts)
    z = node("Div", [node("Sub", [f, const("feat_mean", p.feat_mean)]),
                     const("feat_scale", p.feat_scale)])
    # guard distance: (N, 1, n_in) - (n_anchors, n_in) -> (N, n_anchors, n_in)
    z3 = node("Unsqueeze", [z, const("axis1", [1], np.int64)])
    diff = node("Sub", [z3, const("anchors", p.anchors)])
    d2 = node("ReduceSum", [node("Mul", [diff, diff]), const("axis2", [2], np.int64)],
              keepdims=0)
    distance = node("Sqrt", [node("ReduceMin", [d2, const("axis1b", [1], np.int64)],
                                  keepdims=0)], "distance")
    # the members: (N, n_in) -> (K, N, n_out) by batched MatMul on stacked weights
    h = node("Clip", [z, const("zmin", -Z_MAX), const("zmax", Z_MAX)])
    for i, act in enumerate(acts):
        w = np.stack([m.weights[i].T for m in p.members])  # (K, in, out)
        b = np.stack([m.biases[i][None, :] for m in p.members])  # (K, 1, out)
        h = node("Add", [node("MatMul", [h, const(f"w{i}", w)]), const(f"b{i}", b)])
        if act == "tanh":
            h = node("Tanh", [h])
        elif act == "relu":
            h = node("Max", [h, zero])
        elif act == "softplus":  # max(s, 0) + log(1 + e^{-|s|})
            e = node("Exp", [node("Neg", [node("Abs", [h])])])
            h = node("Add", [node("Max", [h, zero]), node("Log", [node("Add", [one, e])])])
        elif act == "silu":  # s * 1/(1 + e^{-s}), the exponent clamped to ±708
            t = node("Clip", [node("Neg", [h]), const(f"cmin{i}", -EXP_CLAMP),
                              const(f"cmax{i}", EXP_CLAMP)])
            h = node("Mul", [h, node("Reciprocal", [node("Add", [one, node("Exp", [t])])])])
        elif act != "identity":
            raise ValueError(f"export: activation {act!r} has no ONNX form")
    # the Rust logistic: y >= 0: 1/(1+e), else e/(1+e), e = exp(-|y|)
    e = node("Exp", [node("Neg", [node("Abs", [h])])])
    den = node("Add", [one, e])
    s = node("Where", [node("GreaterOrEqual", [h, zero]), node("Div", [one, den]),
                       node("Div", [e, den])])
    lo, hi = const("u_lo", p.u_lo), const("u_hi", p.u_hi)
    span = const("u_span", p.u_hi - p.u_lo)
    um = node("Add", [lo, node("Mul", [span, s])])  # (K, N, n_u)
    axis0 = const("axis0", [0], np.int64)
    mean = node("ReduceMean", [um, axis0], keepdims=0)  # (N, n_u)
    dev = node("Sub", [um, mean])
    var = node("ReduceMean", [node("Mul", [dev, dev]), axis0], keepdims=0)
    sd = node("Div", [node("Sqrt", [var]), span])
    disagreement = node("ReduceMax", [sd, const("axis_last", [1], np.int64)], "disagreement",
                        keepdims=0)
    node("Max", [node("Min", [mean, hi]), lo], "u")
    node("And", [node("LessOrEqual", [distance, const("max_distance", p.max_distance)]),
                 node("LessOrEqual", [disagreement,
                                      const("max_disagreement", p.max_disagreement)])],
         "inside")
    outputs = [
        helper.make_tensor_value_info("u", TensorProto.DOUBLE, ["N", n_u]),
        helper.make_tensor_value_info("inside", TensorProto.BOOL, ["N"]),
        helper.make_tensor_value_info("distance", TensorProto.DOUBLE, ["N"]),
        helper.make_tensor_value_info("disagreement", TensorProto.DOUBLE, ["N"]),
    ]
    graph = helper.make_graph(nodes, "gemsmpc_policy", graph_inputs, outputs, inits)
    from gemsmpc import __version__

    model = helper.make_model(
        graph, producer_name="gemsmpc", producer_version=__version__,
        opset_imports=[helper.make_opsetid("", OPSET)], ir_version=IR_VERSION,
        doc_string=("The learned GEM-SMPC policy (docs/policy.md): u in the input box, inside "
                    "= the guard trusts it. " + provenance).strip(),
    )
    meta = {"features": "; ".join(p.features), "outputs": "; ".join(p.outputs),
            "n_x": str(n_x), "n_ref": str(n_ref), "members": str(k),
            "max_distance": repr(p.max_distance),
            "max_disagreement": repr(p.max_disagreement)}
    helper.set_model_props(model, meta)
    onnx.checker.check_model(model, full_check=True)
    return model


def write_onnx(p: PolicyFile, n_x: int, out: str | Path, provenance: str = "") -> Path:
    """Write the ONNX model of `p` (`onnx_model`) to `out` atomically; returns the path."""
    model = onnx_model(p, n_x, provenance)
    path = Path(out)
    atomic_write(path, model.SerializeToString())
    return path
