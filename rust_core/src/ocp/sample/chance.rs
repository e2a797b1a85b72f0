//! Chance constraints as Cantelli bounds with shared slacks (paper eq. chance_constraint):
//!
//! `±x̲_r + κ_x σ_r − s_r ≤ bound`, `±ũ_r + κ_u τ_r − s_{n_x+r} ≤ bound`, with
//! `σ_r = sqrt(‖row r of L‖² + δ²)`, `τ_r = sqrt(‖row r of K̃‖² + δ²)`.
//!
//! Why rows: `Cov x = LLᵀ`, so the standard deviation of x_r is the norm of row r of L (the
//! paper's `‖L G_xᵀ‖` is a column norm, a typo). δ keeps the square root differentiable at
//! L = 0 and overstates the standard deviation by at most δ. The n_x + n_u slacks are shared by all
//! steps and penalised by ρ Σ s in the objective (an exact penalty: feasible problems keep
//! s = 0, infeasible ones stay solvable).

use super::layout::{Blk, Group};
use super::tri::row_norm2_l;
use super::SampleOcpConfig;

/// σ_r of state row r (r < n_x) of block `blk`; `dl2 = δ²`.
fn sigma_x(b: &Blk, blk: &[f64], r: usize, dl2: f64) -> f64 {
    (row_norm2_l(&blk[b.lo()..b.lo() + b.nt], r) + dl2).sqrt()
}

/// τ_r of input row r (r < n_u) of block `blk`; `dl2 = δ²`.
fn tau_u(b: &Blk, blk: &[f64], r: usize, dl2: f64) -> f64 {
    let kr = &blk[b.kidx(r, 0)..b.kidx(r, 0) + b.nx];
    (kr.iter().map(|x| x * x).sum::<f64>() + dl2).sqrt()
}

/// Values of the 2 n_x + 2 n_u box rows of one step into `g`, given block `blk` and the
/// slacks `s`.
pub(super) fn values(cfg: &SampleOcpConfig, b: &Blk, blk: &[f64], s: &[f64], g: &mut [f64]) {
    let (kx, ku, dl2) = (cfg.kappa_x, cfg.kappa_u, cfg.sigma_smoothing.powi(2));
    let (nx, nu) = (b.nx, b.nu);
    for r in 0..nx {
        let sig = sigma_x(b, blk, r, dl2);
        let xr = blk[Blk::XM + r];
        g[r] = xr + kx * sig - s[r];
        g[nx + r] = -xr + kx * sig - s[r];
    }
    for r in 0..nu {
        let tau = tau_u(b, blk, r, dl2);
        let ur = blk[b.uo() + r];
        g[2 * nx + r] = ur + ku * tau - s[nx + r];
        g[2 * nx + nu + r] = -ur + ku * tau - s[nx + r];
    }
}

/// Jacobian of the box rows into the step's Jacobian group, from row `row` of the group.
pub(super) fn jacobian(
    cfg: &SampleOcpConfig,
    b: &Blk,
    blk: &[f64],
    grp: &mut Group<'_>,
    row: usize,
) {
    let (loc, ncl, nbp) = (&mut *grp.loc, grp.ncl, grp.nbp);
    let (kx, ku, dl2) = (cfg.kappa_x, cfg.kappa_u, cfg.sigma_smoothing.powi(2));
    let (nx, nu, nb, lo) = (b.nx, b.nu, b.nb, b.lo());
    let l = &blk[lo..lo + b.nt];
    for (side, sgn) in [(0usize, 1.0), (1, -1.0)] {
        for r in 0..nx {
            let sig = sigma_x(b, blk, r, dl2);
            let lr = row + nx * side + r;
            loc[lr * ncl + nbp + Blk::XM + r] = sgn;
            for c in 0..=r {
                loc[lr * ncl + nbp + b.lidx(r, c)] = kx * l[b.lidx(r, c) - lo] / sig;
            }
            loc[lr * ncl + nbp + nb + r] = -1.0;
        }
        for r in 0..nu {
            let tau = tau_u(b, blk, r, dl2);
            let kr = &blk[b.kidx(r, 0)..b.kidx(r, 0) + nx];
            let lr = row + 2 * nx + nu * side + r;
            loc[lr * ncl + nbp + b.uo() + r] = sgn;
            for c in 0..nx {
                loc[lr * ncl + nbp + b.kidx(r, c)] = ku * kr[c] / tau;
            }
            loc[lr * ncl + nbp + nb + nx + r] = -1.0;
        }
    }
}

/// `hb += Σ λ ∇²(κ σ_r)` and the same for τ_r, with the multipliers `lambda` of the box
/// rows (upper and lower rows share σ_r: their multipliers add); hb is block i's nb × nb.
pub(super) fn hessian(cfg: &SampleOcpConfig, b: &Blk, blk: &[f64], lambda: &[f64], hb: &mut [f64]) {
    let (kx, ku, dl) = (cfg.kappa_x, cfg.kappa_u, cfg.sigma_smoothing);
    let (nx, nu, lo) = (b.nx, b.nu, b.lo());
    let l = &blk[lo..lo + b.nt];
    for r in 0..nx {
        let nu_x = kx * (lambda[r] + lambda[nx + r]);
        // ∇² sqrt(‖ℓ‖² + δ²) = I/σ − ℓℓᵀ/σ³.
        let sig = (row_norm2_l(l, r) + dl * dl).sqrt();
        norm_hessian(b.nb, hb, blk, b.lidx(r, 0), r + 1, sig, nu_x);
    }
    for r in 0..nu {
        let nu_u = ku * (lambda[2 * nx + r] + lambda[2 * nx + nu + r]);
        let kr = &blk[b.kidx(r, 0)..b.kidx(r, 0) + nx];
        let tau = (kr.iter().map(|x| x * x).sum::<f64>() + dl * dl).sqrt();
        norm_hessian(b.nb, hb, blk, b.kidx(r, 0), nx, tau, nu_u);
    }
}

/// `hb[e, e'] += ν (δ_ee'/σ − ℓ_e ℓ_e'/σ³)` over the `len` consecutive entries from `start`:
/// the Hessian of `ν sqrt(‖ℓ‖² + δ²)` (hb: nb × nb).
fn norm_hessian(
    nb: usize,
    hb: &mut [f64],
    blk: &[f64],
    start: usize,
    len: usize,
    sig: f64,
    nu: f64,
) {
    if nu == 0.0 {
        return;
    }
    let s3 = sig * sig * sig;
    for e in start..start + len {
        for e2 in start..start + len {
            let id = if e == e2 { 1.0 / sig } else { 0.0 };
            hb[nb * e + e2] += nu * (id - blk[e] * blk[e2] / s3);
        }
    }
}
