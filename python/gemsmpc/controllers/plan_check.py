"""Is a sample OCP's plan what it claims? Its objective against a Monte Carlo evaluation of the
same plan (docs/method.md, "Expectations must be averages"; docs/controllers.md).

The plan of a sample OCP (PC-SMPC, GEM-SMPC) is a feedback policy per step: the state of step
i = 1..N−1 is represented as x = x̲_i + L_i ξ, ξ ~ N(0, I_{n_x}), and the input is
u = ũ_i + K̃_i ξ; step 0 applies ũ₀. The OCP estimates every expectation of its objective
from its fixed sample set (rule nodes and weights). :func:`check_plan` evaluates the same plan
with `n_draws` fresh draws of (ξ, w) per step (w ~ N(0, I) the decoder's latent), propagated
through f̂ and the decoder, with the inputs **as the plant applies them** (clipped to the input
box), each step from the plan's own representation of its state (the OCP's propagation, stage
by stage), and compares term by term:

- GEM: MMD²_i of the samples of x_i to the Dirac at x_ref, i = 1..N, with the OCP's kernel
  (`mmd_kernel`, bandwidth and smoothing read from its NLP) (Monte Carlo: the U-statistic,
  its pair term over n_draws·32 independent pairs (cyclic shifts), unbiased), and the input
  terms `(E u_i − u_trim)ᵀR(·)`;
- PC: the expected state costs `E (x_i − x_ref)ᵀQ(·)` (Q_T at i = N; the constant step-0 term
  included) and the expected input costs `E (u_i − u_trim)ᵀR(·)`.

The slack penalty ρ Σ s is left out of both sides (it is exact, and it would hide errors in
the rest). Everything is in normalised units.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from gemsmpc import _core
from gemsmpc.nlp.ocp import DEFAULT_KERNEL_SMOOTHING, mmd_kernel_values, tri_to_mat

__all__ = ["PlanCheck", "check_plan", "weighted_mmd2"]

F64 = npt.NDArray[np.float64]

#: Cyclic shifts of the Monte Carlo pair term (n_draws · SHIFTS independent pairs).
SHIFTS = 32


@dataclass(frozen=True)
class PlanCheck:
    """The OCP's estimates of one plan against their Monte Carlo evaluation (normalised).

    `ocp_terms`, `mc_terms` (N,): per step i = 1..N the MMD²_i (GEM) or the expected state
    cost (PC); `ocp_inputs`, `mc_inputs` (N,): the input terms of steps 0..N−1; `ocp_objective`
    and `mc_objective` their sums (plus PC's constant step-0 state cost), the slack penalty
    excluded. `u_out_share`: share of the OCP's sample inputs ũ_i + K̃_i ξ_j (its own nodes,
    steps 1..N−1, every input) outside the input box, i.e. inputs the plant would clip;
    `mc_u_out_share`: the same share under the policy (the Monte Carlo draws).
    `min_weight`: the smallest expectation weight of the OCP's sample sets. `mc_samples`:
    with `keep_draws`, the Monte Carlo samples of x_1..x_N, (n_draws, n_x) each, normalised;
    empty otherwise.
    """

    kind: str
    ocp_terms: F64
    mc_terms: F64
    ocp_inputs: F64
    mc_inputs: F64
    ocp_objective: float
    mc_objective: float
    u_out_share: float
    mc_u_out_share: float
    min_weight: float
    n_draws: int
    mc_samples: tuple[F64, ...] = ()

    @property
    def error(self) -> float:
        """|OCP − MC| of the objective."""
        return abs(self.ocp_objective - self.mc_objective)

    @property
    def ratio(self) -> float:
        """OCP / MC of the objective (NaN if the MC value is 0)."""
        return self.ocp_objective / self.mc_objective if self.mc_objective else float("nan")

    def agrees(self, rel: float = 0.10, atol: float = 0.01) -> bool:
        """The objective within `rel` of its Monte Carlo value or `atol`, whichever is larger."""
        return self.error <= max(rel * abs(self.mc_objective), atol)


def weighted_mmd2(
    xs: F64,
    a: F64,
    x_ref: F64,
    h: float,
    pair_term: str,
    kernel: str = "gaussian",
    smoothing: float = DEFAULT_KERNEL_SMOOTHING,
) -> float:
    """The OCP's MMD² estimate of samples `xs (n, n_x)` with weights `a (n,)` to the Dirac at
    `x_ref (n_x,)`, kernel `kernel` of bandwidth `h` and smoothing ε = `smoothing`
    (`gemsmpc.nlp.ocp.mmd_kernel_values`, φ(0) = k(x, x)): pair term "product"
    (φ(0) + Σ_j Σ_z a_j a_z k_jz − 2 Σ_j a_j k(x_ref, x_j)) or "paper"
    (Σ_j a_j (1/(n−1)) Σ_{z≠j} k_jz as the pair term) (the Rust core's `mmd` module)."""
    d = xs[:, None, :] - xs[None, :, :]
    k = mmd_kernel_values(kernel, np.sum(d * d, axis=-1), h, smoothing)
    kr = mmd_kernel_values(kernel, np.sum((xs - x_ref) ** 2, axis=1), h, smoothing)
    phi0 = float(mmd_kernel_values(kernel, 0.0, h, smoothing))
    n = xs.shape[0]
    if pair_term == "product":
        pair = float(a @ k @ a)
    elif pair_term == "paper":
        pair = float(a @ (k.sum(axis=1) - phi0)) / (n - 1)
    else:
        raise ValueError(f"pair_term: expected 'product' or 'paper', got {pair_term!r}")
    return phi0 + pair - 2.0 * float(a @ kr)


def _mc_mmd2(
    xs: F64,
    x_ref: F64,
    h: float,
    kernel: str = "gaussian",
    smoothing: float = DEFAULT_KERNEL_SMOOTHING,
) -> float:
    """Unbiased Monte Carlo MMD² of i.i.d. samples `xs (n, n_x)` to the Dirac at x_ref, kernel
    as in :func:`weighted_mmd2`: the pair term E k(x, x') over the pairs (j, j − s mod n),
    s = 1..SHIFTS (independent draws), those of numpy's `x − np.roll(x, s)`. In the Rust core
    (`_core.mc_mmd2_to_point`: 320,000 kernel values per step at 10,000 draws; the numpy
    twin in the tests agrees to rounding)."""
    return float(_core.mc_mmd2_to_point(np.ascontiguousarray(xs, dtype=np.float64),
                                        np.ascontiguousarray(x_ref, dtype=np.float64),
                                        kernel, float(h), float(smoothing), SHIFTS))


def _quad_mean(m: F64, d: F64) -> float:
    """Mean over rows of dᵀ M d, d (n, k): tr(M E[d dᵀ])."""
    return float(np.sum(m * (d.T @ d)) / d.shape[0])


def _propagate(net: Any, x: F64, u: F64 | None, w: F64, residual: Any,
               y: F64 | None = None) -> F64:
    """f̂(x, u) + E g(w, x_r) for rows of x (n, n_x), u (n, n_u), w (n, n_w); the decoder's
    residual acts on the states r = `residual` (the system's `dims.residual`). `y` (n, n_x):
    f̂(x, u) when the caller has it (then `u` is not read); it is overwritten."""
    if y is None:
        y = np.asarray(net.fhat.forward(np.ascontiguousarray(np.column_stack([x, u]))))
    res = list(residual)
    r = np.asarray(net.decoder.forward(np.ascontiguousarray(np.column_stack([w, x[:, res]]))))
    y[:, res] += r
    return y


def check_plan(
    controller: Any,
    v: F64,
    x0: F64,
    x_ref: F64,
    u_trim: F64,
    n_draws: int = 10_000,
    seed: int | np.random.SeedSequence = 0,
    keep_draws: bool = False,
) -> PlanCheck:
    """The plan `v` (normalised NLP vector) of a sample controller (`PCSMPC` / `GEMSMPC`) at
    the parameters `x0`, `x_ref` (n_x,), `u_trim` (n_u,) (normalised) against `n_draws` fresh
    draws per step (module doc). Deterministic in `seed`. The controller's Rust NLP must hold
    the same parameters (as after its solve). `keep_draws` returns the Monte Carlo samples
    of the states too (`PlanCheck.mc_samples`)."""
    if int(n_draws) < 2:
        raise ValueError(f"n_draws: need at least 2 draws, got {n_draws!r}")
    n_draws = int(n_draws)
    cfg = controller.config
    kind = controller.kind
    nlp = controller.rust_nlp()
    sets = controller._sets
    vsl = controller.vsl
    net = controller.networks
    n = controller.horizon
    r_m, q_m, qt_m = cfg.r(), cfg.q(), np.asarray(controller.terminal.QT)
    # The kernel the OCP evaluates (its NLP's settings; GEM only).
    h, mmd_kernel, eps = float(nlp.bandwidth), str(nlp.kernel), float(nlp.kernel_smoothing)
    lo, hi = controller.u_lo_n, controller.u_hi_n
    sat = controller.saturation_widths() is not None
    weights = sets.expectation_weights
    n_w = controller.n_w
    n_x, n_u = controller.n_x, controller.n_u
    residual = controller.system.dims.residual
    rng = np.random.default_rng(seed)

    # --- the OCP's own estimates, from its samples -------------------------------------------
    samples = [np.asarray(s) for s in nlp.samples(v)]
    inputs = [np.asarray(s) for s in nlp.sample_inputs(v)]
    u0 = v[vsl["u_0"]]
    ocp_in = [float((u0 - u_trim) @ r_m @ (u0 - u_trim))]
    ocp_terms = []
    raw_out = []
    for i in range(1, n):
        k_m = v[vsl[f"K_{i}"]].reshape(n_u, n_x)
        ut = v[vsl[f"u_{i}"]]
        xi = np.asarray(sets.z[i - 1])[:, :n_x]
        raw = xi @ k_m.T + ut
        raw_out.append((raw < lo) | (raw > hi))
        a = weights[i]
        if sat:
            if kind == "gem":
                d = a @ inputs[i - 1] - u_trim
                ocp_in.append(float(d @ r_m @ d))
            else:
                ocp_in.append(float(a @ np.einsum("ij,jk,ik->i", inputs[i - 1] - u_trim,
                                                  r_m, inputs[i - 1] - u_trim)))
        else:
            d = ut - u_trim
            extra = float(np.trace(r_m @ k_m @ k_m.T)) if kind == "pc" else 0.0
            ocp_in.append(float(d @ r_m @ d) + extra)
    pc_const = 0.0
    if kind == "gem":
        for i in range(1, n + 1):
            ocp_terms.append(weighted_mmd2(samples[i - 1], weights[i - 1], x_ref, h,
                                           sets.pair_term, mmd_kernel, eps))
    else:
        pc_const = float((x0 - x_ref) @ q_m @ (x0 - x_ref))
        for i in range(1, n):
            xm = v[vsl[f"xbar_{i}"]]
            lm = tri_to_mat(v[vsl[f"L_{i}"]])
            ocp_terms.append(float((xm - x_ref) @ q_m @ (xm - x_ref) + np.trace(q_m @ lm @ lm.T)))
        mean_n, cov_n = nlp.terminal_moments(v)
        dm = np.asarray(mean_n) - x_ref
        ocp_terms.append(float(dm @ qt_m @ dm + np.trace(qt_m @ np.asarray(cov_n))))

    # --- Monte Carlo of the same plan, inputs as the plant applies them ----------------------
    mc_terms = []
    mc_in = [ocp_in[0]]
    mc_out = []
    w = rng.standard_normal((n_draws, n_w))
    # Step 0 applies ũ₀ at x₀ for every draw: f̂ once, not n_draws times (a quarter of the
    # check's f̂ passes at N = 4). A one-row pass may round differently from a row of a batch
    # (its last bit; measured 2e-16).
    f0 = np.asarray(net.fhat.forward(np.ascontiguousarray(np.concatenate([x0, u0])[None, :])))
    x1 = _propagate(net, np.tile(x0, (n_draws, 1)), None, w, residual,
                    y=np.tile(f0, (n_draws, 1)))
    mc_x = [x1]
    for i in range(1, n):
        xi = rng.standard_normal((n_draws, n_x))
        w = rng.standard_normal((n_draws, n_w))
        x = v[vsl[f"xbar_{i}"]] + xi @ tri_to_mat(v[vsl[f"L_{i}"]]).T
        raw = v[vsl[f"u_{i}"]] + xi @ v[vsl[f"K_{i}"]].reshape(n_u, n_x).T
        mc_out.append((raw < lo) | (raw > hi))
        u = np.clip(raw, lo, hi)
        if kind == "gem":
            d = u.mean(axis=0) - u_trim
            mc_in.append(float(d @ r_m @ d))
        else:
            mc_in.append(_quad_mean(r_m, u - u_trim))
        mc_x.append(_propagate(net, x, u, w, residual))
    for i in range(1, n + 1):
        xs = mc_x[i - 1]
        if kind == "gem":
            mc_terms.append(_mc_mmd2(xs, x_ref, h, mmd_kernel, eps))
        else:
            mc_terms.append(_quad_mean(qt_m if i == n else q_m, xs - x_ref))

    ocp_terms_a, mc_terms_a = np.array(ocp_terms), np.array(mc_terms)
    ocp_in_a, mc_in_a = np.array(ocp_in), np.array(mc_in)
    share = float(np.mean(np.concatenate(raw_out))) if raw_out else 0.0
    mc_share = float(np.mean(np.concatenate(mc_out))) if mc_out else 0.0
    return PlanCheck(
        kind=kind,
        ocp_terms=ocp_terms_a,
        mc_terms=mc_terms_a,
        ocp_inputs=ocp_in_a,
        mc_inputs=mc_in_a,
        ocp_objective=float(pc_const + ocp_terms_a.sum() + ocp_in_a.sum()),
        mc_objective=float(pc_const + mc_terms_a.sum() + mc_in_a.sum()),
        u_out_share=share,
        mc_u_out_share=mc_share,
        min_weight=float(min(np.min(a) for a in weights)),
        n_draws=n_draws,
        mc_samples=tuple(mc_x) if keep_draws else (),
    )
