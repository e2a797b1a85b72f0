"""The learned policy as one dependency-free C99 file and its header (`gemsmpc export
--format c`, docs/policy.md "Deploying without Python").

`c_source(policy, n_x)` returns the texts of ``NAME.c`` and ``NAME.h``; `write_c` writes them
atomically. The C file holds the whole policy as ``static const double`` arrays (every value
printed with ``%.17g``, so it reads back bit-exactly) and mirrors the Rust core
(`gemsmpc_core::policy::Policy::decide`) operation by operation:

1. features f = (x (n_x), ref (n_ref)); any NaN/inf → return `GEMSMPC_POLICY_BAD_INPUT`
   (−1) with u untouched (the Rust core refuses non-finite features);
2. z = (f − feat_mean)/feat_scale; distance = sqrt(min over anchors Σ_i (z_i − a_i)²), the
   anchors stored by coordinate in lanes of 8 padded with +inf and each sum in feature order
   from 0.0, as the Rust loop (so the distance is bit-identical when the compiler does not
   contract ``a*b + c`` into FMAs: gcc's default with ``-std=c99``);
3. each member network on clip(z, ±Z_MAX): affine layers ``s = b_j + Σ_k W_jk a_k`` (the
   weights stored transposed, so the loop over the outputs j is contiguous) and the
   hidden activations (identity, relu, tanh, softplus = max(z, 0) + log1p(e^{−|z|}),
   silu = z · 1/(1 + e^{−z}) with the exponent clamped to ±708 as the Rust kernels), then
   u_mj = lo_j + (hi_j − lo_j)·logistic(y_mj) with the Rust logistic (no overflow);
4. u_j = clamp(mean_m u_mj, lo_j, hi_j); disagreement = max_j sqrt(Σ_m (u_mj − mean)²/K) /
   (hi_j − lo_j); a non-finite u → `GEMSMPC_POLICY_NUMERICAL` (−2), u untouched (the Rust
   core's Numerical error);
5. return 1 (inside: distance ≤ max_distance and disagreement ≤ max_disagreement, the policy
   is trusted) or 0 (handed over: the caller applies its fallback); u is written in both.

Agreement with the Rust core: the distance (and so the distance test) exactly; the inputs to
~1e-15 relative. The Rust networks use faer's dot products (FMA, other summation order) and
the package's vectorised exp/tanh (`rust_core/src/vmath.rs`, tested < 1e-15 relative to
libm), the C file the plain sums and libm's exp/tanh/log1p (glibc: < 1 ulp): a few ulps per
layer, far below 1e-12 for any input box of moderate magnitude (tests/test_export.py).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from gemsmpc.fileio import atomic_write
from gemsmpc.policy.file import Z_MAX, PolicyFile

#: Return codes of ``gemsmpc_policy`` (also #defined in the header).
INSIDE, HANDED_OVER, BAD_INPUT, NUMERICAL = 1, 0, -1, -2
#: The Rust vmath kernels clamp exp's argument here (`EXP_CLAMP`); the C silu mirrors it.
EXP_CLAMP = 708.0
_PER_LINE = 4
#: Anchors per lane of the distance loop (`LANE` of rust_core/src/policy.rs).
LANE = 8


def c_double(v: float) -> str:
    """A C double literal that reads back as exactly `v` (``%.17g``; ±inf as ``HUGE_VAL``;
    a decimal point kept, and the sign of −0.0)."""
    v = float(v)
    if math.isnan(v):
        raise ValueError("c_double: NaN has no literal in the policy")
    if math.isinf(v):
        return "HUGE_VAL" if v > 0 else "(-HUGE_VAL)"
    s = f"{v:.17g}"
    if not any(c in s for c in ".en"):
        s += ".0"
    return s


def _array(name: str, values: np.ndarray, comment: str) -> str:
    flat = np.ascontiguousarray(values, dtype=np.float64).ravel()
    lits = [c_double(v) for v in flat]
    lines = [", ".join(lits[i:i + _PER_LINE]) for i in range(0, len(lits), _PER_LINE)]
    body = ",\n    ".join(lines)
    return f"/* {comment} */\nstatic const double {name}[{flat.size}] = {{\n    {body}\n}};\n"


def _anchors_by_coordinate(anchors: np.ndarray) -> str:
    """The anchors as the Rust core stores them for its distance loop: by coordinate,
    (n_in, n_padded) row-major, padded with +inf to whole lanes of `LANE` anchors."""
    n_a, n_in = anchors.shape
    n_pad = -(-n_a // LANE) * LANE
    t = np.full((n_in, n_pad), np.inf)
    t[:, :n_a] = anchors.T
    return _array("gp_anchors_t", t, f"guard anchors (normalised features) by coordinate: "
                  f"({n_in}, {n_pad}) row-major, anchor a of coordinate i at [i * {n_pad} + a], "
                  f"{n_a} anchors padded with +inf to lanes of {LANE}")


def _comment_text(text: str) -> str:
    """`text` safe inside a C block comment (no ``*/``, one line)."""
    return " ".join(str(text).replace("*/", "* /").split())


_ACT_C = {
    "tanh": "tanh(t)",
    "relu": "(t > 0.0 ? t : 0.0)",
    "softplus": "gp_softplus(t)",
    "silu": "gp_silu(t)",
}


def _activation_helpers(used: set[str]) -> str:
    out = []
    if "softplus" in used:
        out.append(
            "/* softplus(s) = max(s, 0) + ln(1 + e^{-|s|}) (the Rust kernel's form). */\n"
            "static double gp_softplus(double s)\n{\n"
            "    double e = exp(-fabs(s) < -GP_EXP_CLAMP ? -GP_EXP_CLAMP : -fabs(s));\n"
            "    return (s > 0.0 ? s : 0.0) + log1p(e);\n}\n"
        )
    if "silu" in used:
        out.append(
            "/* silu(s) = s / (1 + e^{-s}), as s * (1/(1 + e^{-s})), the exponent clamped to\n"
            "   +-GP_EXP_CLAMP (the Rust kernel's form). */\n"
            "static double gp_silu(double s)\n{\n"
            "    double t = -s;\n"
            "    if (t > GP_EXP_CLAMP) t = GP_EXP_CLAMP;\n"
            "    if (t < -GP_EXP_CLAMP) t = -GP_EXP_CLAMP;\n"
            "    return s * (1.0 / (1.0 + exp(t)));\n}\n"
        )
    return "\n".join(out)


def _layer_function(i: int, din: int, dout: int, act: str) -> str:
    value = "t" if act == "identity" else _ACT_C[act]
    return (
        f"/* layer {i}: {din} -> {dout}, {act}. wt: the weight transposed, ({din}, {dout})\n"
        f"   row-major (wt[k * {dout} + j] = W[j][k]), so the loop over the outputs j is\n"
        f"   contiguous (vectorisable); each output's sum runs over k in order from 0.0. */\n"
        f"static void gp_layer{i}(const double wt[], const double b[], const double in[],\n"
        f"                       double out[])\n{{\n"
        f"    double s[{dout}];\n"
        f"    int j, k;\n"
        f"    for (j = 0; j < {dout}; ++j) s[j] = 0.0;\n"
        f"    for (k = 0; k < {din}; ++k) {{\n"
        f"        const double *r = wt + k * {dout};\n"
        f"        double v = in[k];\n"
        f"        for (j = 0; j < {dout}; ++j) s[j] += r[j] * v;\n"
        f"    }}\n"
        f"    for (j = 0; j < {dout}; ++j) {{\n"
        f"        double t = b[j] + s[j];\n"
        f"        out[j] = {value};\n"
        f"    }}\n}}\n"
    )


def _split_names(p: PolicyFile, n_x: int) -> tuple[Sequence[str], Sequence[str]]:
    if not (0 <= n_x <= p.n_in):
        raise ValueError(f"export: n_x = {n_x} must be in [0, {p.n_in}] (the policy's features)")
    return p.features[:n_x], p.features[n_x:]


def c_source(p: PolicyFile, n_x: int, header_name: str = "gemsmpc_policy.h",
             provenance: str = "") -> tuple[str, str]:
    """(C file text, header text) of policy `p` whose first `n_x` features are the state x
    and the rest (n_ref = n_in − n_x) the reference (module doc). `header_name`: the file
    name the C file includes; `provenance`: one line for the header comment (e.g. the policy
    directory and its SHA-256)."""
    xs, refs = _split_names(p, n_x)
    n_in, n_u, k = p.n_in, p.n_u, len(p.members)
    net = p.members[0]
    sizes, acts = net.sizes, net.activations
    n_layers = len(acts)
    width = max(sizes)
    for a in acts:
        if a != "identity" and a not in _ACT_C:
            raise ValueError(f"export: activation {a!r} has no C form")
    guard = "GEMSMPC_POLICY_H"
    feat_lines = "\n".join(
        [f" *   x[{i}]   {_comment_text(n)}" for i, n in enumerate(xs)]
        + [f" *   ref[{i}] {_comment_text(n)}" for i, n in enumerate(refs)])
    out_lines = "\n".join(
        f" *   u[{j}]   {_comment_text(n)} in [{c_double(p.u_lo[j])}, {c_double(p.u_hi[j])}]"
        for j, n in enumerate(p.outputs))
    prov = f" * {_comment_text(provenance)}\n" if provenance else ""
    header = f"""/* Generated by `gemsmpc export --format c`: the learned GEM-SMPC policy,
 * dependency-free C99 (docs/policy.md, "Deploying without Python"). Do not edit: re-export instead.
{prov} *
 * Features (physical units), x then the reference of the tracked states:
{feat_lines}
 * Outputs (physical units) and their box:
{out_lines}
 * Ensemble of {k} member networks {sizes}, activations {list(acts)}; {p.anchors.shape[0]} anchors;
 * guard: max_distance {c_double(p.max_distance)}, max_disagreement {c_double(p.max_disagreement)}.
 */
#ifndef {guard}
#define {guard}

#ifdef __cplusplus
extern "C" {{
#endif

#define GEMSMPC_POLICY_NX {n_x}
#define GEMSMPC_POLICY_NREF {n_in - n_x}
#define GEMSMPC_POLICY_NIN {n_in}
#define GEMSMPC_POLICY_NU {n_u}
#define GEMSMPC_POLICY_MEMBERS {k}

/* Return values of gemsmpc_policy:
 * INSIDE: inside the guard, the policy is trusted: apply u;
 * HANDED_OVER: outside the guard: hand the decision to the fallback (u is still written);
 * BAD_INPUT: a NaN/inf in x or ref, or a NULL pointer: u untouched (the Rust core refuses);
 * NUMERICAL: the networks gave a non-finite output: u untouched. */
#define GEMSMPC_POLICY_INSIDE {INSIDE}
#define GEMSMPC_POLICY_HANDED_OVER {HANDED_OVER}
#define GEMSMPC_POLICY_BAD_INPUT ({BAD_INPUT})
#define GEMSMPC_POLICY_NUMERICAL ({NUMERICAL})

/* The decision u (GEMSMPC_POLICY_NU) for the measured state x (GEMSMPC_POLICY_NX) and the
 * reference ref (GEMSMPC_POLICY_NREF), physical units. u lies in the box above. Returns
 * GEMSMPC_POLICY_INSIDE (1), GEMSMPC_POLICY_HANDED_OVER (0) or a negative error code.
 * Reentrant (no global state is written), no allocation; ref may be NULL when NREF is 0. */
int gemsmpc_policy(const double x[], const double ref[], double u[]);

/* gemsmpc_policy, and the guard's measurements when guard is not NULL: guard[0] the
 * distance of the normalised features to the nearest anchor, guard[1] the ensemble
 * disagreement (largest std of an input over its box width); written for return values
 * 0 and 1. */
int gemsmpc_policy_guard(const double x[], const double ref[], double u[], double guard[2]);

#ifdef __cplusplus
}}
#endif

#endif /* {guard} */
"""
    parts = [
        f"/* Generated by `gemsmpc export --format c` (see {header_name}). C99, no dependency "
        "beyond <math.h>.\n"
        " * Compile without FMA contraction (gcc -std=c99 does not contract; otherwise\n"
        " * -ffp-contract=off) for the guard's distance to equal the Rust core's bit for bit. */\n",
        f'#include <math.h>\n#include <stddef.h>\n#include "{header_name}"\n',
        f"#define GP_NIN {n_in}\n#define GP_NU {n_u}\n#define GP_K {k}\n"
        f"#define GP_NPAD {-(-p.anchors.shape[0] // LANE) * LANE}\n#define GP_LANE {LANE}\n"
        f"#define GP_WIDTH {width}\n"
        f"#define GP_Z_MAX {c_double(Z_MAX)}\n#define GP_EXP_CLAMP {c_double(EXP_CLAMP)}\n"
        f"#define GP_MAX_DISTANCE {c_double(p.max_distance)}\n"
        f"#define GP_MAX_DISAGREEMENT {c_double(p.max_disagreement)}\n",
        _array("gp_feat_mean", p.feat_mean, "feature normalisation: mean (n_in)"),
        _array("gp_feat_scale", p.feat_scale, "feature normalisation: scale (n_in), > 0"),
        _array("gp_u_lo", p.u_lo, "input box: lower bounds (n_u)"),
        _array("gp_u_hi", p.u_hi, "input box: upper bounds (n_u)"),
        _anchors_by_coordinate(p.anchors),
    ]
    for m, mem in enumerate(p.members):
        for i, (w, b) in enumerate(zip(mem.weights, mem.biases, strict=True)):
            parts.append(_array(f"gp_w{m}_{i}", w.T, f"member {m}, layer {i}: weight "
                                f"{w.shape} transposed, ({w.shape[1]}, {w.shape[0]}) row-major"))
            parts.append(_array(f"gp_b{m}_{i}", b, f"member {m}, layer {i}: bias {b.shape}"))
    parts.append(_activation_helpers(set(acts)))
    for i in range(n_layers):
        parts.append(_layer_function(i, sizes[i], sizes[i + 1], acts[i]))
    # the member forward pass: ping-pong buffers of the widest layer
    calls = []
    for i in range(n_layers):
        src = "zc" if i == 0 else ("h0" if i % 2 == 1 else "h1")
        dst = "y" if i == n_layers - 1 else ("h0" if i % 2 == 0 else "h1")
        calls.append(f"        gp_layer{i}(gp_w[m][{i}], gp_b[m][{i}], {src}, {dst});")
    wtab = ",\n    ".join(
        "{" + ", ".join(f"gp_w{m}_{i}" for i in range(n_layers)) + "}" for m in range(k))
    btab = ",\n    ".join(
        "{" + ", ".join(f"gp_b{m}_{i}" for i in range(n_layers)) + "}" for m in range(k))
    parts.append(
        f"static const double *const gp_w[GP_K][{n_layers}] = {{\n    {wtab}\n}};\n"
        f"static const double *const gp_b[GP_K][{n_layers}] = {{\n    {btab}\n}};\n"
    )
    bufs = ("double h0[GP_WIDTH], h1[GP_WIDTH];\n    " if n_layers >= 3
            else "double h0[GP_WIDTH];\n    " if n_layers == 2 else "")
    fill = "" if n_x == n_in else (
        "    for (i = 0; i < GP_NIN - GEMSMPC_POLICY_NX; ++i) f[GEMSMPC_POLICY_NX + i] = ref[i];\n")
    null_ref = "" if n_x == n_in else " || ref == NULL"
    copy_x = ("    (void)x;\n" if n_x == 0
              else "    for (i = 0; i < GEMSMPC_POLICY_NX; ++i) f[i] = x[i];\n")
    if n_x == n_in:
        fill = "    (void)ref;\n"
    null_x = "" if n_x == 0 else "x == NULL || "
    parts.append(f"""/* The Rust core's logistic: 1/(1 + e^{{-y}}) without overflow. */
static double gp_logistic(double y)
{{
    if (y >= 0.0) {{
        return 1.0 / (1.0 + exp(-y));
    }} else {{
        double e = exp(y);
        return e / (1.0 + e);
    }}
}}

int gemsmpc_policy_guard(const double x[], const double ref[], double u[], double guard[2])
{{
    double f[GP_NIN], z[GP_NIN], zc[GP_NIN];
    {bufs}double y[GP_NU];
    double um[GP_K][GP_NU], uo[GP_NU];
    double lane_best[GP_LANE], best = HUGE_VAL, distance, disagreement = 0.0;
    int i, j, a, l, m;
    if ({null_x}u == NULL{null_ref}) return GEMSMPC_POLICY_BAD_INPUT;
{copy_x}{fill}    for (i = 0; i < GP_NIN; ++i) {{
        if (!isfinite(f[i])) return GEMSMPC_POLICY_BAD_INPUT;
    }}
    for (i = 0; i < GP_NIN; ++i) z[i] = (f[i] - gp_feat_mean[i]) / gp_feat_scale[i];
    /* guard: distance to the nearest anchor, in lanes of GP_LANE anchors as the Rust core
       (each anchor's sum in feature order from 0.0: the same roundings) */
    for (l = 0; l < GP_LANE; ++l) lane_best[l] = HUGE_VAL;
    for (a = 0; a < GP_NPAD; a += GP_LANE) {{
        double d2[GP_LANE];
        for (l = 0; l < GP_LANE; ++l) d2[l] = 0.0;
        for (i = 0; i < GP_NIN; ++i) {{
            const double *col = gp_anchors_t + i * GP_NPAD + a;
            double zi = z[i];
            for (l = 0; l < GP_LANE; ++l) {{
                double d = zi - col[l];
                d2[l] += d * d;
            }}
        }}
        for (l = 0; l < GP_LANE; ++l) lane_best[l] = d2[l] < lane_best[l] ? d2[l] : lane_best[l];
    }}
    for (l = 0; l < GP_LANE; ++l) best = lane_best[l] < best ? lane_best[l] : best;
    distance = sqrt(best);
    /* the networks see z clamped to +-Z_MAX (finite outputs for any finite feature) */
    for (i = 0; i < GP_NIN; ++i) {{
        double v = z[i];
        if (v < -GP_Z_MAX) v = -GP_Z_MAX;
        if (v > GP_Z_MAX) v = GP_Z_MAX;
        zc[i] = v;
    }}
    for (m = 0; m < GP_K; ++m) {{
{chr(10).join(calls)}
        for (j = 0; j < GP_NU; ++j) {{
            double span = gp_u_hi[j] - gp_u_lo[j];
            um[m][j] = gp_u_lo[j] + span * gp_logistic(y[j]);
        }}
    }}
    for (j = 0; j < GP_NU; ++j) {{
        double mean = 0.0, var = 0.0, sd;
        for (m = 0; m < GP_K; ++m) mean += um[m][j];
        mean /= (double)GP_K;
        for (m = 0; m < GP_K; ++m) {{
            double d = um[m][j] - mean;
            var += d * d;
        }}
        sd = sqrt(var / (double)GP_K) / (gp_u_hi[j] - gp_u_lo[j]);
        if (sd > disagreement) disagreement = sd;
        /* the mean of points of the box is in the box up to rounding: clamp that away */
        if (mean < gp_u_lo[j]) mean = gp_u_lo[j];
        if (mean > gp_u_hi[j]) mean = gp_u_hi[j];
        uo[j] = mean;
    }}
    for (j = 0; j < GP_NU; ++j) {{
        if (!isfinite(uo[j])) return GEMSMPC_POLICY_NUMERICAL;
    }}
    for (j = 0; j < GP_NU; ++j) u[j] = uo[j];
    if (guard != NULL) {{
        guard[0] = distance;
        guard[1] = disagreement;
    }}
    return (distance <= GP_MAX_DISTANCE && disagreement <= GP_MAX_DISAGREEMENT)
        ? GEMSMPC_POLICY_INSIDE : GEMSMPC_POLICY_HANDED_OVER;
}}

int gemsmpc_policy(const double x[], const double ref[], double u[])
{{
    return gemsmpc_policy_guard(x, ref, u, NULL);
}}
""")
    return "\n".join(parts), header


def write_c(p: PolicyFile, n_x: int, out: str | Path, provenance: str = "") -> tuple[Path, Path]:
    """Write ``out`` (the C file) and the header next to it (``out`` with suffix ``.h``),
    each atomically; returns (C path, header path)."""
    c_path = Path(out)
    h_path = c_path.with_suffix(".h")
    if h_path == c_path:
        raise ValueError(f"export: --out {c_path} must not end in .h (the header's name)")
    src, hdr = c_source(p, n_x, h_path.name, provenance)
    atomic_write(h_path, hdr.encode())
    atomic_write(c_path, src.encode())
    return c_path, h_path
