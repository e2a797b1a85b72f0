//! The PC-SMPC objective: the expected quadratic cost from the moments (paper eq.
//! objective_ref, on deviations from x_ref and u_trim):
//!
//! `Σ_{i<N} [(E x_i − x_ref)ᵀQ(·) + tr(Q Cov x_i) + tr(R Cov u_i)] + (E x_N − x_ref)ᵀQ_T(·)
//! + tr(Q_T Cov x_N)`, with `E x₀ = x₀` (a constant, kept so that the value is the expected
//! cost), `Cov x₀ = Cov u₀ = 0`, `E x_i = x̲_i`, `Cov x_i = L_iL_iᵀ`, `Cov u_i = K̃_iK̃_iᵀ` and
//! the terminal moments the PCE moments of the last stage. The input means' cost
//! `(ũ_i − u_trim)ᵀR(·)` is shared with GEM-SMPC (in [`super`]).

use super::super::eval::Parameters;
use super::super::linalg::quad;
use super::layout::Blk;
use super::propagation::Stage;
use super::tri::{
    add_rows_times_sym, add_scaled, gram_k, pce_moments, scale, sym_times_full, sym_times_l,
    trace_prod,
};
use super::SampleOcpConfig;

/// `(x₀ − x_ref)ᵀ Q (·)`: the constant cost of step 0.
pub(super) fn initial_cost(cfg: &SampleOcpConfig, p: &Parameters) -> f64 {
    quad(&cfg.q, &p.x0, &p.x_ref, None)
}

/// The terminal cost on the PCE moments of the last stage.
pub(super) fn terminal_cost(cfg: &SampleOcpConfig, p: &Parameters, last: &Stage) -> f64 {
    let (mean, cov) = pce_moments(&last.xhat, last.p, last.b.nx);
    quad(&cfg.q_t, &mean, &p.x_ref, None) + trace_prod(&cfg.q_t, &cov)
}

/// `f +=` the state-mean, state-covariance and (if `input_cov`) input-covariance costs of
/// block `blk` (`llt` = LLᵀ of the block). Without `input_cov` the input terms are taken
/// through the saturated samples instead (module `inputs`).
#[allow(clippy::too_many_arguments)]
pub(super) fn add_stage_cost(
    cfg: &SampleOcpConfig,
    b: &Blk,
    p: &Parameters,
    blk: &[f64],
    llt: &[f64],
    input_cov: bool,
    f: &mut f64,
) {
    let (nx, nu, ko) = (b.nx, b.nu, b.ko());
    *f += quad(&cfg.q, &blk[Blk::XM..Blk::XM + nx], &p.x_ref, None);
    *f += trace_prod(&cfg.q, llt);
    if input_cov {
        *f += trace_prod(&cfg.r, &gram_k(&blk[ko..ko + nu * nx], nu, nx));
    }
}

/// First order: the terminal cost's adjoint on the last stage's PCE coefficients (Ψ must be
/// zero on entry).
pub(super) fn terminal_adjoint(cfg: &SampleOcpConfig, p: &Parameters, last: &mut Stage) {
    let nx = last.b.nx;
    let (mean, _) = pce_moments(&last.xhat, last.p, nx);
    quad(&cfg.q_t, &mean, &p.x_ref, Some(&mut last.psi[..nx]));
    add_rows_times_sym(&mut last.psi, &last.xhat, last.p, &scale(&cfg.q_t, 2.0), nx);
}

/// First order: `g +=` the gradient of [`add_stage_cost`] (g: the block's slice of ∇f).
pub(super) fn add_stage_gradient(
    cfg: &SampleOcpConfig,
    b: &Blk,
    p: &Parameters,
    blk: &[f64],
    input_cov: bool,
    g: &mut [f64],
) {
    let (nx, nu, lo, ko, nt) = (b.nx, b.nu, b.lo(), b.ko(), b.nt);
    quad(
        &cfg.q,
        &blk[Blk::XM..Blk::XM + nx],
        &p.x_ref,
        Some(&mut g[Blk::XM..Blk::XM + nx]),
    );
    let ql = sym_times_l(&scale(&cfg.q, 2.0), &blk[lo..lo + nt], nx);
    for e in 0..nt {
        g[lo + e] += ql[e];
    }
    if input_cov {
        let rk = sym_times_full(&scale(&cfg.r, 2.0), &blk[ko..ko + nu * nx], nu, nx);
        for e in 0..nu * nx {
            g[ko + e] += rk[e];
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
    s0: &mut [f64],
    srest: &mut [f64],
) {
    let nx = last.b.nx;
    let (mean, _) = pce_moments(&last.xhat, last.p, nx);
    let mut g0 = vec![0.0; nx];
    quad(&cfg.q_t, &mean, &p.x_ref, Some(&mut g0));
    for k in 0..nx {
        last.psi[k] += sigma * g0[k];
    }
    add_scaled(s0, &cfg.q_t, 2.0 * sigma);
    add_scaled(srest, &cfg.q_t, 2.0 * sigma);
}

/// Second order: the form of `tr(Q LLᵀ)` for the shared Gram Hessian on L (added to `sl`).
pub(super) fn add_gram_form(cfg: &SampleOcpConfig, sigma: f64, sl: &mut [f64]) {
    add_scaled(sl, &cfg.q, 2.0 * sigma);
}

/// Second order: the constant Hessians of the state-mean and (if `input_cov`)
/// input-covariance costs in the block (hb: nb × nb).
pub(super) fn add_stage_hessian(
    cfg: &SampleOcpConfig,
    b: &Blk,
    sigma: f64,
    input_cov: bool,
    hb: &mut [f64],
) {
    let (nx, nu, nb) = (b.nx, b.nu, b.nb);
    for a in 0..nx {
        for c in 0..nx {
            hb[nb * (Blk::XM + a) + Blk::XM + c] += 2.0 * sigma * cfg.q[nx * a + c];
        }
    }
    if input_cov {
        for a in 0..nu {
            for o in 0..nu {
                let rab = 2.0 * sigma * cfg.r[nu * a + o];
                for c in 0..nx {
                    hb[nb * b.kidx(a, c) + b.kidx(o, c)] += rab;
                }
            }
        }
    }
}
