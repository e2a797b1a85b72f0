//! Chance constraints as Cantelli bounds with shared slacks (paper eq. chance_constraint):
//!
//! `±x̲_r + κ_x σ_r − s_r ≤ bound`, `±ũ_r + κ_u τ_r − s_{3+r} ≤ bound`, with
//! `σ_r = sqrt(‖row r of L‖² + δ²)`, `τ_r = sqrt(‖row r of K̃‖² + δ²)`.
//!
//! Why rows: `Cov x = LLᵀ`, so the standard deviation of x_r is the norm of row r of L (the
//! paper's `‖L G_xᵀ‖` is a column norm, a typo). δ keeps the square root differentiable at
//! L = 0 and overstates the standard deviation by at most δ. The six slacks are shared by all
//! steps and penalised by ρ Σ s in the objective (an exact penalty: feasible problems keep
//! s = 0, infeasible ones stay solvable).

use super::layout::{lidx, Group, KO, LO, NB, UO, XM};
use super::tri::row_norm2_l;
use super::SampleOcpConfig;

/// σ_r and τ_r of block `blk` for r = 0..3; `dl2 = δ²`.
fn spreads(blk: &[f64], r: usize, dl2: f64) -> (f64, f64) {
    let sig = (row_norm2_l(&blk[LO..LO + 6], r) + dl2).sqrt();
    let kr = &blk[KO + 3 * r..KO + 3 * r + 3];
    let tau = (kr.iter().map(|x| x * x).sum::<f64>() + dl2).sqrt();
    (sig, tau)
}

/// Values of the 12 box rows of one step into `g`, given block `blk` and the slacks `s`.
pub(super) fn values(cfg: &SampleOcpConfig, blk: &[f64], s: &[f64], g: &mut [f64]) {
    let (kx, ku, dl2) = (cfg.kappa_x, cfg.kappa_u, cfg.sigma_smoothing.powi(2));
    for r in 0..3 {
        let (sig, tau) = spreads(blk, r, dl2);
        let (xr, ur) = (blk[XM + r], blk[UO + r]);
        g[r] = xr + kx * sig - s[r];
        g[3 + r] = -xr + kx * sig - s[r];
        g[6 + r] = ur + ku * tau - s[3 + r];
        g[9 + r] = -ur + ku * tau - s[3 + r];
    }
}

/// Jacobian of the 12 box rows into the step's Jacobian group, from row `row` of the group.
pub(super) fn jacobian(cfg: &SampleOcpConfig, blk: &[f64], grp: &mut Group<'_>, row: usize) {
    let (loc, ncl, nbp) = (&mut *grp.loc, grp.ncl, grp.nbp);
    let (kx, ku, dl2) = (cfg.kappa_x, cfg.kappa_u, cfg.sigma_smoothing.powi(2));
    let l6 = &blk[LO..LO + 6];
    for r in 0..3 {
        let (sig, tau) = spreads(blk, r, dl2);
        let kr = &blk[KO + 3 * r..KO + 3 * r + 3];
        for (side, sgn) in [(0usize, 1.0), (1, -1.0)] {
            let lr = row + 3 * side + r;
            loc[lr * ncl + nbp + XM + r] = sgn;
            for c in 0..=r {
                loc[lr * ncl + nbp + lidx(r, c)] = kx * l6[lidx(r, c) - LO] / sig;
            }
            loc[lr * ncl + nbp + NB + r] = -1.0;
            let lr = row + 6 + 3 * side + r;
            loc[lr * ncl + nbp + UO + r] = sgn;
            for c in 0..3 {
                loc[lr * ncl + nbp + KO + 3 * r + c] = ku * kr[c] / tau;
            }
            loc[lr * ncl + nbp + NB + 3 + r] = -1.0;
        }
    }
}

/// `hb += Σ λ ∇²(κ σ_r)` and the same for τ_r, with the 12 multipliers `lambda` of the box
/// rows (upper and lower rows share σ_r: their multipliers add); hb is block i's NB × NB.
pub(super) fn hessian(cfg: &SampleOcpConfig, blk: &[f64], lambda: &[f64], hb: &mut [f64]) {
    let (kx, ku, dl) = (cfg.kappa_x, cfg.kappa_u, cfg.sigma_smoothing);
    let l6 = &blk[LO..LO + 6];
    for r in 0..3 {
        let nu_x = kx * (lambda[r] + lambda[3 + r]);
        let nu_u = ku * (lambda[6 + r] + lambda[9 + r]);
        // ∇² sqrt(‖ℓ‖² + δ²) = I/σ − ℓℓᵀ/σ³.
        let sig = (row_norm2_l(l6, r) + dl * dl).sqrt();
        norm_hessian(hb, blk, lidx(r, 0), r + 1, sig, nu_x);
        let kr = &blk[KO + 3 * r..KO + 3 * r + 3];
        let tau = (kr.iter().map(|x| x * x).sum::<f64>() + dl * dl).sqrt();
        norm_hessian(hb, blk, KO + 3 * r, 3, tau, nu_u);
    }
}

/// `hb[e, e'] += ν (δ_ee'/σ − ℓ_e ℓ_e'/σ³)` over the `len` consecutive entries from `start`:
/// the Hessian of `ν sqrt(‖ℓ‖² + δ²)`.
fn norm_hessian(hb: &mut [f64], blk: &[f64], start: usize, len: usize, sig: f64, nu: f64) {
    if nu == 0.0 {
        return;
    }
    let s3 = sig * sig * sig;
    for e in start..start + len {
        for e2 in start..start + len {
            let id = if e == e2 { 1.0 / sig } else { 0.0 };
            hb[NB * e + e2] += nu * (id - blk[e] * blk[e2] / s3);
        }
    }
}
