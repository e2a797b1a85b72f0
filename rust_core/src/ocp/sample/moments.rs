//! Moment matching (paper eqs. mean_constraint, covariance_constraint): the PCE mean and
//! covariance of the samples of stage i−1 must equal x̲_i and L_iL_iᵀ.
//!
//! The mean always enters as n_x equality rows. The covariance match `C = X̃ᵀX̃ = LLᵀ` enters
//! either as the n_x (n_x + 1)/2 lower-triangle equality rows of `E = C − LLᵀ` or, in
//! Frobenius mode, as the penalty `w_F ‖E‖²_F` on the objective (the full n_x × n_x norm:
//! off-diagonal entries count twice).
//! Its Hessian is Gauss–Newton plus the exact curvature of LLᵀ; the curvature of C through
//! the samples is carried by the PCE adjoint like every other term on X̂.

use super::super::linalg::add_sym_from_tri_multipliers;
use super::layout::{Blk, Group, Layout};
use super::propagation::Stage;
use super::tri::{
    add_rows_times_sym, add_scaled, gram_l, jac_llt, pce_moments, scale, sym_times_l,
};
use super::CovarianceMode;

/// Per constrained step i = 1..N−1: the covariance pieces shared by the passes.
#[derive(Clone)]
pub(super) struct Step {
    /// The block arithmetic.
    b: Blk,
    /// The lower-triangle pairs (a, b) in storage order.
    tri: Vec<(usize, usize)>,
    /// E = X̃ᵀX̃ − LLᵀ (n_x × n_x) at the cached point.
    pub e: Vec<f64>,
    /// ∂C_t/∂(block i−1) for the lower-triangle pairs t, (nt, nb_{i−1}).
    jc: Vec<f64>,
    /// ∂(LLᵀ)_t/∂L_e, (nt, nt).
    jl: Vec<f64>,
    /// Scratch of `sample_jacobian`: Σ_p X̃_pb Z_p[a] per (a, b), (n_x², nb_{i−1}).
    t3: Vec<f64>,
}

impl Step {
    /// Zeroed, for a previous block of `nbp` entries.
    pub fn new(b: Blk, nbp: usize) -> Self {
        Step {
            b,
            tri: b.tri(),
            e: vec![0.0; b.nx * b.nx],
            jc: vec![0.0; b.nt * nbp],
            jl: vec![0.0; b.nt * b.nt],
            t3: vec![0.0; b.nx * b.nx * nbp],
        }
    }

    /// Values: the mean rows and the covariance rows (equality mode, `g` from the step's
    /// first row) or `f += w_F ‖E‖²` (Frobenius mode), from the samples `st` of stage i−1
    /// and block `blk` of step i; `jitter` ε is added to the diagonal of the matched
    /// covariance (`E = X̃ᵀX̃ + εI − LLᵀ`). Returns LLᵀ (the PC objective uses it too).
    pub fn values(
        &mut self,
        st: &Stage,
        blk: &[f64],
        cov: CovarianceMode,
        jitter: f64,
        g: &mut [f64],
        f: &mut f64,
    ) -> Vec<f64> {
        let (nx, lo, nt) = (self.b.nx, self.b.lo(), self.b.nt);
        let (mean, mut cmat) = pce_moments(&st.xhat, st.p, nx);
        if jitter != 0.0 {
            for a in 0..nx {
                cmat[(nx + 1) * a] += jitter;
            }
        }
        let llt = gram_l(&blk[lo..lo + nt], nx);
        for k in 0..nx * nx {
            self.e[k] = cmat[k] - llt[k];
        }
        for a in 0..nx {
            g[a] = mean[a] - blk[Blk::XM + a];
        }
        match cov {
            CovarianceMode::Equality => {
                for (t, &(a, b)) in self.tri.iter().enumerate() {
                    g[nx + t] = self.e[nx * a + b];
                }
            }
            CovarianceMode::Frobenius { weight } => {
                *f += weight * self.e.iter().map(|x| x * x).sum::<f64>();
            }
        }
        llt
    }

    /// First order, Frobenius mode: adds `∂(w_F ‖E‖²)/∂X̂` to the PCE adjoint of stage i−1.
    pub fn add_penalty_adjoint(&self, st: &mut Stage, wf: f64) {
        let sf = scale(&self.e, 4.0 * wf);
        add_rows_times_sym(&mut st.psi, &st.xhat, st.p, &sf, self.b.nx);
    }

    /// First order, the columns of block i−1 in the step's Jacobian group: the mean rows are
    /// row 0 of Z, ∂C is built from Z and X̃.
    pub fn sample_jacobian(&mut self, st: &Stage, cov: CovarianceMode, grp: &mut Group<'_>) {
        by_size!(self.b, |b| self.sample_jacobian_b(b, st, cov, grp))
    }

    #[inline(always)]
    fn sample_jacobian_b(&mut self, b: Blk, st: &Stage, cov: CovarianceMode, grp: &mut Group<'_>) {
        let nb = if st.first { b.nu } else { b.nb };
        let (p, nx) = (st.p, b.nx);
        let (loc, ncl) = (&mut *grp.loc, grp.ncl);
        for a in 0..nx {
            loc[a * ncl..a * ncl + nb].copy_from_slice(&st.z[a * p * nb..(a * p + 1) * nb]);
        }
        // ∂C_ab = Σ_{p≥1} X̃_pb Z_p[a] + X̃_pa Z_p[b].
        let t3 = &mut self.t3;
        t3.fill(0.0);
        for pp in 1..p {
            for a in 0..nx {
                let zr = &st.z[(a * p + pp) * nb..(a * p + pp + 1) * nb];
                for b in 0..nx {
                    let x = st.xhat[nx * pp + b];
                    let tr = &mut t3[(nx * a + b) * nb..(nx * a + b + 1) * nb];
                    for (t, zv) in tr.iter_mut().zip(zr) {
                        *t += x * zv;
                    }
                }
            }
        }
        for (t, &(a, b)) in self.tri.iter().enumerate() {
            for k in 0..nb {
                self.jc[t * nb + k] = t3[(nx * a + b) * nb + k] + t3[(nx * b + a) * nb + k];
            }
        }
        if cov == CovarianceMode::Equality {
            for t in 0..b.nt {
                loc[(nx + t) * ncl..(nx + t) * ncl + nb]
                    .copy_from_slice(&self.jc[t * nb..(t + 1) * nb]);
            }
        }
    }

    /// First order, the direct derivatives in block i: −1 on x̲ in the mean rows, −∂(LLᵀ) in
    /// the covariance rows, or the penalty's gradient `−4 w_F E L` on L (into `grad`, block
    /// i's slice of ∇f).
    pub fn direct_jacobian(
        &mut self,
        blk: &[f64],
        cov: CovarianceMode,
        grp: &mut Group<'_>,
        grad: &mut [f64],
    ) {
        let (nx, lo, nt) = (self.b.nx, self.b.lo(), self.b.nt);
        let (loc, ncl, nbp) = (&mut *grp.loc, grp.ncl, grp.nbp);
        let l = &blk[lo..lo + nt];
        self.jl = jac_llt(&self.b, l);
        for a in 0..nx {
            loc[a * ncl + nbp + Blk::XM + a] = -1.0;
        }
        match cov {
            CovarianceMode::Equality => {
                for t in 0..nt {
                    for e in 0..nt {
                        loc[(nx + t) * ncl + nbp + lo + e] = -self.jl[nt * t + e];
                    }
                }
            }
            CovarianceMode::Frobenius { weight } => {
                // ∂/∂L of w‖C − LLᵀ‖² = −4w E L.
                let el = sym_times_l(&scale(&self.e, -4.0 * weight), l, nx);
                for e in 0..nt {
                    grad[lo + e] += el[e];
                }
            }
        }
    }

    /// Second order: the PCE adjoint of the step's rows on the samples of stage i−1: the
    /// mean multipliers on row 0 of Ψ, and the form S (rows ≥ 1) of the covariance rows or
    /// of the penalty (σ-scaled), added to `srest`. `lambda` holds the step's multipliers.
    pub fn adjoint(
        &self,
        st: &mut Stage,
        cov: CovarianceMode,
        sigma: f64,
        lambda: &[f64],
        srest: &mut [f64],
    ) {
        let (nx, nt) = (self.b.nx, self.b.nt);
        st.psi[..nx].copy_from_slice(&lambda[..nx]);
        match cov {
            CovarianceMode::Equality => {
                add_sym_from_tri_multipliers(srest, &lambda[nx..nx + nt], nx, 1.0);
            }
            CovarianceMode::Frobenius { weight } => {
                add_scaled(srest, &self.e, 4.0 * weight * sigma)
            }
        }
    }

    /// Second order, Frobenius mode: the Gauss–Newton part `2 w_F σ Σ ∂E_abᵀ ∂E_ab` (pairs
    /// off the diagonal twice) of step i = s + 1, into the local Hessian `hloc`: the diagonal
    /// blocks of stages s and i (L entries only) and their cross block.
    pub fn add_penalty_gauss_newton(
        &self,
        s: usize,
        lay: &Layout,
        wf: f64,
        sigma: f64,
        hloc: &mut [f64],
    ) {
        if sigma == 0.0 {
            return;
        }
        let (lo, nt, nbi) = (self.b.lo(), self.b.nt, self.b.nb);
        let nb = self.b.block_len(s);
        let (prev_off, hb_off, cross_off) =
            (lay.hess_diag[s], lay.hess_diag[s + 1], lay.hess_cross[s]);
        {
            let hb = &mut hloc[prev_off..prev_off + nb * nb];
            for (t, &(a, b)) in self.tri.iter().enumerate() {
                let gam = sigma * wf * if a == b { 2.0 } else { 4.0 };
                let jc = &self.jc[t * nb..(t + 1) * nb];
                for k in 0..nb {
                    for k2 in 0..nb {
                        hb[nb * k + k2] += gam * jc[k] * jc[k2];
                    }
                }
            }
        }
        for (t, &(a, b)) in self.tri.iter().enumerate() {
            let gam = sigma * wf * if a == b { 2.0 } else { 4.0 };
            let jl = &self.jl[nt * t..nt * (t + 1)];
            let jc = &self.jc[t * nb..(t + 1) * nb];
            for e in 0..nt {
                for e2 in 0..nt {
                    hloc[hb_off + nbi * (lo + e) + lo + e2] += gam * jl[e] * jl[e2];
                }
                for k in 0..nb {
                    hloc[cross_off + nb * (lo + e) + k] -= gam * jl[e] * jc[k];
                }
            }
        }
    }

    /// Second order: the form S of the direct curvature `½ tr(S LLᵀ)` of the step's terms in
    /// L (multipliers of the covariance rows, or the penalty's −4 w_F σ E), added to `sl`.
    pub fn add_gram_form(&self, cov: CovarianceMode, sigma: f64, lambda: &[f64], sl: &mut [f64]) {
        let (nx, nt) = (self.b.nx, self.b.nt);
        match cov {
            CovarianceMode::Equality => {
                add_sym_from_tri_multipliers(sl, &lambda[nx..nx + nt], nx, -1.0);
            }
            CovarianceMode::Frobenius { weight } => add_scaled(sl, &self.e, -4.0 * weight * sigma),
        }
    }
}
