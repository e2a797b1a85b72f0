//! The PC-SMPC objective: the expected quadratic cost from the moments (paper eq.
//! objective_ref, on deviations from x_ref and u_trim):
//!
//! `Σ_{i<N} [(E x_i − x_ref)ᵀQ(·) + tr(Q Cov x_i) + tr(R Cov u_i)] + (E x_N − x_ref)ᵀQ_T(·)
//! + tr(Q_T Cov x_N)`, with `E x₀ = x₀` (a constant, kept so that the value is the expected
//! cost), `Cov x₀ = Cov u₀ = 0`, `E x_i = x̲_i`, `Cov x_i = L_iL_iᵀ`, `Cov u_i = K̃_iK̃_iᵀ` and
//! the terminal moments the PCE moments of the last stage. The input means' cost
//! `(ũ_i − u_trim)ᵀR(·)` is shared with GEM-SMPC (in [`super`]).

use super::super::eval::Parameters;
use super::super::linalg::quad3;
use super::layout::{KO, LO, NB, XM};
use super::propagation::Stage;
use super::tri::{
    add9, add_rows_times_sym, gram_k, pce_moments, scale9, sym_times_full, sym_times_l, trace_prod,
};
use super::SampleOcpConfig;

/// `(x₀ − x_ref)ᵀ Q (·)`: the constant cost of step 0.
pub(super) fn initial_cost(cfg: &SampleOcpConfig, p: &Parameters) -> f64 {
    quad3(&cfg.q, &p.x0, &p.x_ref, None)
}

/// The terminal cost on the PCE moments of the last stage.
pub(super) fn terminal_cost(cfg: &SampleOcpConfig, p: &Parameters, last: &Stage) -> f64 {
    let (mean, cov) = pce_moments(&last.xhat, last.p);
    quad3(&cfg.q_t, &mean, &p.x_ref, None) + trace_prod(&cfg.q_t, &cov)
}

/// `f +=` the state-mean, state-covariance and (if `input_cov`) input-covariance costs of
/// block `blk` (`llt` = LLᵀ of the block). Without `input_cov` the input terms are taken
/// through the saturated samples instead (module `inputs`).
pub(super) fn add_stage_cost(
    cfg: &SampleOcpConfig,
    p: &Parameters,
    blk: &[f64],
    llt: &[f64; 9],
    input_cov: bool,
    f: &mut f64,
) {
    *f += quad3(&cfg.q, &blk[XM..XM + 3], &p.x_ref, None);
    *f += trace_prod(&cfg.q, llt);
    if input_cov {
        *f += trace_prod(&cfg.r, &gram_k(&blk[KO..KO + 9]));
    }
}

/// First order: the terminal cost's adjoint on the last stage's PCE coefficients (Ψ must be
/// zero on entry).
pub(super) fn terminal_adjoint(cfg: &SampleOcpConfig, p: &Parameters, last: &mut Stage) {
    let (mean, _) = pce_moments(&last.xhat, last.p);
    let mut g0 = [0.0; 3];
    quad3(&cfg.q_t, &mean, &p.x_ref, Some(&mut g0));
    last.psi[..3].copy_from_slice(&g0);
    add_rows_times_sym(&mut last.psi, &last.xhat, last.p, &scale9(&cfg.q_t, 2.0));
}

/// First order: `g +=` the gradient of [`add_stage_cost`] (g: the block's slice of ∇f).
pub(super) fn add_stage_gradient(
    cfg: &SampleOcpConfig,
    p: &Parameters,
    blk: &[f64],
    input_cov: bool,
    g: &mut [f64],
) {
    quad3(&cfg.q, &blk[XM..XM + 3], &p.x_ref, Some(&mut g[XM..XM + 3]));
    let ql = sym_times_l(&scale9(&cfg.q, 2.0), &blk[LO..LO + 6]);
    for e in 0..6 {
        g[LO + e] += ql[e];
    }
    if input_cov {
        let rk = sym_times_full(&scale9(&cfg.r, 2.0), &blk[KO..KO + 9]);
        for e in 0..9 {
            g[KO + e] += rk[e];
        }
    }
}

/// Second order: σ × the terminal cost's adjoint on the last stage's Ψ (added), and its
/// quadratic forms on row 0 (`s0`) and rows ≥ 1 (`srest`) of X̂.
pub(super) fn terminal_second_order(
    cfg: &SampleOcpConfig,
    p: &Parameters,
    last: &mut Stage,
    sigma: f64,
    s0: &mut [f64; 9],
    srest: &mut [f64; 9],
) {
    let (mean, _) = pce_moments(&last.xhat, last.p);
    let mut g0 = [0.0; 3];
    quad3(&cfg.q_t, &mean, &p.x_ref, Some(&mut g0));
    for k in 0..3 {
        last.psi[k] += sigma * g0[k];
    }
    add9(s0, &cfg.q_t, 2.0 * sigma);
    add9(srest, &cfg.q_t, 2.0 * sigma);
}

/// Second order: the form of `tr(Q LLᵀ)` for the shared Gram Hessian on L (added to `sl`).
pub(super) fn add_gram_form(cfg: &SampleOcpConfig, sigma: f64, sl: &mut [f64; 9]) {
    add9(sl, &cfg.q, 2.0 * sigma);
}

/// Second order: the constant Hessians of the state-mean and (if `input_cov`)
/// input-covariance costs in the block (hb: NB × NB).
pub(super) fn add_stage_hessian(
    cfg: &SampleOcpConfig,
    sigma: f64,
    input_cov: bool,
    hb: &mut [f64],
) {
    for a in 0..3 {
        for b in 0..3 {
            let rab = 2.0 * sigma * cfg.r[3 * a + b];
            hb[NB * (XM + a) + XM + b] += 2.0 * sigma * cfg.q[3 * a + b];
            if input_cov {
                for c in 0..3 {
                    hb[NB * (KO + 3 * a + c) + KO + 3 * b + c] += rab;
                }
            }
        }
    }
}
