//! Propagation of the samples through f̂ and the decoder, and its derivatives.
//!
//! One [`Stage`] maps decision block s to the samples x̄_{s+1} and their PCE coefficients
//! `X̂ = A x̄` (values), to the sample Jacobians 𝒥 = ∂x̄/∂(block) and `Z = A 𝒥` (first order),
//! and maps an adjoint on X̂ back to the block's gradient and Hessian (second order).
//!
//! Why the Jacobians are cheap: at stage s ≥ 1 the model input of sample j is `Θ ζ_j` with
//! `ζ_j = (1, ξ_j)` and Θ (6×4) holding (x̲, L, ũ, K̃) (see [`ENTRY`]), so
//! `∂x̄_j/∂(block) = D_j ⊗ ζ_jᵀ` with `D_j` the 3×6 model Jacobian, and the models'
//! second-order term is `Σ_j H_j ⊗ ζ_jζ_jᵀ`, one small GEMM. Sample-space vectors are stored
//! component-major (`[o·n + j]`) so that the loops over samples are contiguous.
//!
//! With an input saturation ([`Saturation`]) the f̂ input of sample j at a stage s ≥ 1 is
//! `[Θ_x ζ_j, sat(Θ_u ζ_j)]`: the chain rule scales the input columns of `D_j` by `sat'` and
//! adds `sat''` times the adjoint of the (saturated) input to the models' second-order term,
//! which keeps the `Σ_j H_j ⊗ ζ_jζ_jᵀ` structure.

use super::super::linalg::{gemm, gemv_t};
use super::layout::{ENTRY, NB};
use super::saturation::Saturation;
use super::SampleSet;
use crate::error::check_finite;
use crate::model::BatchModel;
use crate::Result;

/// The models of the propagation.
#[derive(Clone, Copy)]
pub(super) struct Models<'a> {
    /// f̂: R⁶ → R³, input `[x, u]`.
    pub fhat: &'a dyn BatchModel,
    /// Decoder g: R^{n_w+2} → R², input `[w, x₀, x₁]`: the residual on (CA50, IMEP).
    pub dec: &'a dyn BatchModel,
}

/// The data and scratch of one stage: its draws, the propagated samples and their
/// derivatives. Sizes: n draws, P basis functions, nb block entries (3 at stage 0, [`NB`]
/// after), `ne` model evaluations of f̂ (1 at stage 0, where all samples share (x₀, ũ₀); n
/// after), `gin = n_w + 2` decoder inputs.
pub(super) struct Stage {
    /// Stage 0: the samples differ only by the decoder residual, a constant of x₀.
    pub first: bool,
    /// Number of draws n.
    pub n: usize,
    /// Number of PCE basis functions P.
    pub p: usize,
    /// Latent dimension n_w.
    n_w: usize,
    /// Latent draws w⁽ʲ⁾, (n, n_w).
    w: Vec<f64>,
    /// ζ_j = (1, ξ_j), (n, 4); unused at stage 0.
    pub zeta: Vec<f64>,
    /// ζ_j ζ_jᵀ, (n, 16): the sample weights of the models' second-order term.
    zz: Vec<f64>,
    /// PCE projection A, (P, n); row 0 gives the mean.
    pub a: Vec<f64>,
    /// f̂ inputs `[x, u]`, (ne, 6); at stages ≥ 1 with a saturation, u is the saturated
    /// sample input.
    pub xin: Vec<f64>,
    /// The saturation of the sample inputs (stages ≥ 1 only), if any.
    pub sat: Option<Saturation>,
    /// sat' and sat'' of the sample inputs, (n, 3) each (with a saturation).
    pub sd1: Vec<f64>,
    /// See `sd1`.
    pub sd2: Vec<f64>,
    /// The f̂ Jacobian's input columns before the sat' scaling, (n, 3, 3) (with a saturation).
    fu: Vec<f64>,
    /// Decoder inputs `[w, x₀, x₁]`, (n, gin).
    din: Vec<f64>,
    /// f̂ outputs, (ne, 3).
    fy: Vec<f64>,
    /// f̂ Jacobians (ne, 3, 6) after the values pass; after `sample_jacobians` D_j, the
    /// Jacobians of the samples x̄_j with respect to the model input (f̂ plus the decoder's
    /// x₀₁ columns).
    fj: Vec<f64>,
    /// Decoder outputs, (n, 2); at stage 0 set by [`Stage::set_decoder_residuals`].
    gy: Vec<f64>,
    /// Decoder Jacobians, (n, 2, gin); unused at stage 0.
    gj: Vec<f64>,
    /// The samples x̄_{s+1}, (n, 3).
    pub xbar: Vec<f64>,
    /// x̄ component-major (3 × n): the layout of every sample-space vector below.
    pub xs: Vec<f64>,
    /// PCE coefficients X̂ = A x̄, (P, 3).
    pub xhat: Vec<f64>,
    /// 𝒥 = ∂x̄/∂(block), component-major rows `o·n + j`, (3n, nb).
    pub jcal: Vec<f64>,
    /// Z = ∂X̂/∂(block) = A 𝒥 per component, rows `o·P + q`, (3P, nb).
    pub z: Vec<f64>,
    /// Adjoint of the samples, component-major (3 × n).
    pub lam: Vec<f64>,
    /// `lam` sample-major for f̂, (n, 3).
    lamf: Vec<f64>,
    /// `lam` of the first two components sample-major for the decoder, (n, 2).
    lamg: Vec<f64>,
    /// Adjoint of the PCE coefficients Ψ, (P, 3).
    pub psi: Vec<f64>,
    /// Contracted f̂ Hessians, (ne, 6, 6); the decoder's x₀₁ block is added into them.
    hf: Vec<f64>,
    /// Contracted decoder Hessians, (n, gin, gin).
    hg: Vec<f64>,
    /// S Z for the quadratic forms of [`Stage::add_pce_quadratic`], (3P, nb).
    sz: Vec<f64>,
    /// T[(r, r'), (c, c')] = Σ_j H_j[r, r'] ζ_jc ζ_jc', (36, 16).
    tz: Vec<f64>,
}

impl Stage {
    /// Stage `first` (step 0: draws of w) or a later one (draws of (ξ, w)) from its set;
    /// `sat` saturates the sample inputs of a later stage (ignored at stage 0, whose input ũ₀
    /// has the hard box).
    pub fn new(set: &SampleSet, first: bool, n_w: usize, sat: Option<Saturation>) -> Self {
        let sat = if first { None } else { sat };
        let ns = if sat.is_some() { set.n_draws } else { 0 };
        let gin = n_w + 2;
        let n = set.n_draws;
        let p = set.n_basis;
        let nb = if first { 3 } else { NB };
        let ne = if first { 1 } else { n };
        let mut w = vec![0.0; n * n_w];
        let mut zeta = vec![0.0; n * 4];
        let mut zz = vec![0.0; n * 16];
        for j in 0..n {
            let row = &set.draws[j * set.dim..(j + 1) * set.dim];
            if first {
                w[j * n_w..(j + 1) * n_w].copy_from_slice(row);
            } else {
                zeta[4 * j] = 1.0;
                zeta[4 * j + 1..4 * j + 4].copy_from_slice(&row[..3]);
                w[j * n_w..(j + 1) * n_w].copy_from_slice(&row[3..]);
                for c in 0..4 {
                    for c2 in 0..4 {
                        zz[16 * j + 4 * c + c2] = zeta[4 * j + c] * zeta[4 * j + c2];
                    }
                }
            }
        }
        Stage {
            first,
            n,
            p,
            n_w,
            w,
            zeta,
            zz,
            a: set.projection.clone(),
            xin: vec![0.0; ne * 6],
            sat,
            sd1: vec![0.0; ns * 3],
            sd2: vec![0.0; ns * 3],
            fu: vec![0.0; ns * 9],
            din: vec![0.0; n * gin],
            fy: vec![0.0; ne * 3],
            fj: vec![0.0; ne * 18],
            gy: vec![0.0; n * 2],
            gj: vec![0.0; n * 2 * gin],
            xbar: vec![0.0; n * 3],
            xs: vec![0.0; n * 3],
            xhat: vec![0.0; p * 3],
            jcal: vec![0.0; n * 3 * nb],
            z: vec![0.0; p * 3 * nb],
            lam: vec![0.0; n * 3],
            lamf: vec![0.0; n * 3],
            lamg: vec![0.0; n * 2],
            psi: vec![0.0; p * 3],
            hf: vec![0.0; ne * 36],
            hg: vec![0.0; n * gin * gin],
            sz: vec![0.0; p * 3 * nb],
            tz: vec![0.0; 36 * 16],
        }
    }

    /// Length of the decision block this stage depends on.
    pub fn nb(&self) -> usize {
        if self.first {
            3
        } else {
            NB
        }
    }

    fn gin(&self) -> usize {
        self.n_w + 2
    }

    /// Stage 0: the decoder residuals `g(w⁽ʲ⁾, x₀,₀₁)`, constants of the parameter x₀.
    ///
    /// # Errors
    /// Decoder errors.
    pub fn set_decoder_residuals(&mut self, dec: &dyn BatchModel, x0: &[f64; 3]) -> Result<()> {
        let (n_w, gin) = (self.n_w, self.gin());
        for j in 0..self.n {
            let row = &mut self.din[j * gin..(j + 1) * gin];
            row[..n_w].copy_from_slice(&self.w[j * n_w..(j + 1) * n_w]);
            row[n_w] = x0[0];
            row[n_w + 1] = x0[1];
        }
        dec.forward(&self.din, self.n, &mut self.gy)
    }

    /// The samples of the stage and their PCE coefficients, from block `blk` (ũ₀ at stage 0,
    /// with the state x₀); model Jacobians too if `with_jac`.
    ///
    /// # Errors
    /// Model errors, non-finite samples.
    pub fn propagate(
        &mut self,
        m: Models<'_>,
        x0: &[f64; 3],
        blk: &[f64],
        with_jac: bool,
    ) -> Result<()> {
        let (n, n_w, gin) = (self.n, self.n_w, self.gin());
        if self.first {
            self.xin[..3].copy_from_slice(x0);
            self.xin[3..6].copy_from_slice(blk);
            if with_jac {
                m.fhat
                    .forward_jacobian(&self.xin, 1, &mut self.fy, &mut self.fj)?;
            } else {
                m.fhat.forward(&self.xin, 1, &mut self.fy)?;
            }
            for j in 0..n {
                self.xbar[3 * j] = self.fy[0] + self.gy[2 * j];
                self.xbar[3 * j + 1] = self.fy[1] + self.gy[2 * j + 1];
                self.xbar[3 * j + 2] = self.fy[2];
            }
        } else {
            let mut theta = [[0.0f64; 4]; 6];
            for (k, &(r, c)) in ENTRY.iter().enumerate() {
                theta[r][c] = blk[k];
            }
            for j in 0..n {
                let zt = &self.zeta[4 * j..4 * j + 4];
                for r in 0..6 {
                    self.xin[6 * j + r] = theta[r][0] * zt[0]
                        + theta[r][1] * zt[1]
                        + theta[r][2] * zt[2]
                        + theta[r][3] * zt[3];
                }
                if let Some(sat) = &self.sat {
                    for r in 0..3 {
                        let (v, d1, d2) = sat.eval(r, self.xin[6 * j + 3 + r]);
                        self.xin[6 * j + 3 + r] = v;
                        self.sd1[3 * j + r] = d1;
                        self.sd2[3 * j + r] = d2;
                    }
                }
                let drow = &mut self.din[j * gin..(j + 1) * gin];
                drow[..n_w].copy_from_slice(&self.w[j * n_w..(j + 1) * n_w]);
                drow[n_w] = self.xin[6 * j];
                drow[n_w + 1] = self.xin[6 * j + 1];
            }
            if with_jac {
                m.fhat
                    .forward_jacobian(&self.xin, n, &mut self.fy, &mut self.fj)?;
                m.dec
                    .forward_jacobian(&self.din, n, &mut self.gy, &mut self.gj)?;
            } else {
                m.fhat.forward(&self.xin, n, &mut self.fy)?;
                m.dec.forward(&self.din, n, &mut self.gy)?;
            }
            for j in 0..n {
                self.xbar[3 * j] = self.fy[3 * j] + self.gy[2 * j];
                self.xbar[3 * j + 1] = self.fy[3 * j + 1] + self.gy[2 * j + 1];
                self.xbar[3 * j + 2] = self.fy[3 * j + 2];
            }
        }
        check_finite("propagated samples", &self.xbar)?;
        // PCE coefficients X̂ = A x̄.
        self.xhat.fill(0.0);
        for p in 0..self.p {
            let arow = &self.a[p * n..(p + 1) * n];
            let (mut s0, mut s1, mut s2) = (0.0, 0.0, 0.0);
            for (j, &apj) in arow.iter().enumerate() {
                s0 += apj * self.xbar[3 * j];
                s1 += apj * self.xbar[3 * j + 1];
                s2 += apj * self.xbar[3 * j + 2];
            }
            self.xhat[3 * p] = s0;
            self.xhat[3 * p + 1] = s1;
            self.xhat[3 * p + 2] = s2;
        }
        for j in 0..n {
            for o in 0..3 {
                self.xs[o * n + j] = self.xbar[3 * j + o];
            }
        }
        Ok(())
    }

    /// 𝒥 from the model Jacobians (after `propagate(.., true)`), and Z = A 𝒥 if `with_z`
    /// (Z is needed when an adjoint on X̂ follows: constraints of the next step or the PC
    /// terminal cost).
    pub fn sample_jacobians(&mut self, with_z: bool) {
        let (n, p, nb, n_w, gin) = (self.n, self.p, self.nb(), self.n_w, self.gin());
        if self.first {
            // All samples share ∂f̂/∂ũ₀.
            for o in 0..3 {
                for j in 0..n {
                    for k in 0..3 {
                        self.jcal[(o * n + j) * 3 + k] = self.fj[6 * o + 3 + k];
                    }
                }
            }
        } else {
            // D_j = ∂x̄_j/∂(x, u): f̂ Jacobian plus the decoder's x₀₁ columns.
            for j in 0..n {
                for o in 0..2 {
                    for c in 0..2 {
                        self.fj[18 * j + 6 * o + c] += self.gj[2 * gin * j + gin * o + n_w + c];
                    }
                }
            }
            // The input columns through the saturation: keep the raw ones for the Hessian.
            if self.sat.is_some() {
                for j in 0..n {
                    for o in 0..3 {
                        for c in 0..3 {
                            let k = 18 * j + 6 * o + 3 + c;
                            self.fu[9 * j + 3 * o + c] = self.fj[k];
                            self.fj[k] *= self.sd1[3 * j + c];
                        }
                    }
                }
            }
            // Row (o n + j) of 𝒥 holds ∂x̄_{j,o}/∂(block) = D_j[o, r_k] ζ_j[c_k].
            for j in 0..n {
                let zt = &self.zeta[4 * j..4 * j + 4];
                for o in 0..3 {
                    let drow = &self.fj[18 * j + 6 * o..18 * j + 6 * o + 6];
                    let jrow = &mut self.jcal[(o * n + j) * NB..(o * n + j + 1) * NB];
                    for (k, &(r, c)) in ENTRY.iter().enumerate() {
                        jrow[k] = drow[r] * zt[c];
                    }
                }
            }
        }
        if with_z {
            // Contiguous destinations on purpose: with a row-strided destination faer 0.24's
            // small GEMM path (nano-gemm, masked AVX stores) wrote past the end of the slice.
            for o in 0..3 {
                gemm(
                    &mut self.z[o * p * nb..(o + 1) * p * nb],
                    p,
                    nb,
                    n,
                    false,
                    1.0,
                    &self.a,
                    false,
                    &self.jcal[o * n * nb..(o + 1) * n * nb],
                    false,
                );
            }
        }
    }

    /// The sample adjoint `lam = Aᵀ Ψ` (component-major) from the PCE adjoint `psi`.
    pub fn adjoint_from_psi(&mut self) {
        let (n, p) = (self.n, self.p);
        self.lam.fill(0.0);
        for pp in 0..p {
            let arow = &self.a[pp * n..(pp + 1) * n];
            for o in 0..3 {
                let ps = self.psi[3 * pp + o];
                if ps != 0.0 {
                    for (l, &x) in self.lam[o * n..(o + 1) * n].iter_mut().zip(arow) {
                        *l += x * ps;
                    }
                }
            }
        }
    }

    /// `grad += 𝒥ᵀ lam`: the block gradient of whatever `lam` is the sample adjoint of.
    pub fn add_gradient(&self, grad: &mut [f64]) {
        gemv_t(grad, &self.jcal, 3 * self.n, self.nb(), &self.lam, 1.0);
    }

    /// `hb += ∂²(lamᵀ x̄)/∂(block)²` through the models (hb: nb × nb row-major).
    ///
    /// # Errors
    /// Model errors.
    pub fn add_model_hessian(&mut self, m: Models<'_>, hb: &mut [f64]) -> Result<()> {
        let (n, n_w, gin) = (self.n, self.n_w, self.gin());
        if self.first {
            // One f̂ evaluation: the multipliers of all samples add up.
            let mut ls = [0.0; 3];
            for o in 0..3 {
                ls[o] = self.lam[o * n..(o + 1) * n].iter().sum();
            }
            m.fhat.hessian_contracted(&self.xin, 1, &ls, &mut self.hf)?;
            for k in 0..3 {
                for k2 in 0..3 {
                    hb[3 * k + k2] += self.hf[6 * (3 + k) + 3 + k2];
                }
            }
            return Ok(());
        }
        // The models take per-sample multipliers (sample-major).
        for j in 0..n {
            for o in 0..3 {
                self.lamf[3 * j + o] = self.lam[o * n + j];
            }
            self.lamg[2 * j] = self.lam[j];
            self.lamg[2 * j + 1] = self.lam[n + j];
        }
        m.fhat
            .hessian_contracted(&self.xin, n, &self.lamf, &mut self.hf)?;
        m.dec
            .hessian_contracted(&self.din, n, &self.lamg, &mut self.hg)?;
        for j in 0..n {
            let hgj = &self.hg[j * gin * gin..(j + 1) * gin * gin];
            for a in 0..2 {
                for b in 0..2 {
                    self.hf[36 * j + 6 * a + b] += hgj[gin * (n_w + a) + n_w + b];
                }
            }
        }
        if self.sat.is_some() {
            self.saturate_model_hessian();
        }
        // T[(r,r'),(c,c')] = Σ_j H_j[r,r'] ζ_jc ζ_jc'.
        gemm(
            &mut self.tz,
            36,
            16,
            n,
            false,
            1.0,
            &self.hf,
            true,
            &self.zz,
            false,
        );
        for (k, &(r, c)) in ENTRY.iter().enumerate() {
            for (k2, &(r2, c2)) in ENTRY.iter().enumerate() {
                hb[NB * k + k2] += self.tz[16 * (6 * r + r2) + 4 * c + c2];
            }
        }
        Ok(())
    }

    /// The chain rule of the saturation on the per-sample Hessians `hf` (of the adjoint-weighted
    /// model outputs with respect to `[x, sat(u)]`): `H ← S H S` with `S = diag(1, 1, 1, sat')`,
    /// plus `sat''_c · Σ_o lam_o ∂f̂_o/∂u_c` on the diagonal of the input block.
    fn saturate_model_hessian(&mut self) {
        for j in 0..self.n {
            let d1 = &self.sd1[3 * j..3 * j + 3];
            let d = [1.0, 1.0, 1.0, d1[0], d1[1], d1[2]];
            let h = &mut self.hf[36 * j..36 * (j + 1)];
            for a in 0..6 {
                for b in 0..6 {
                    h[6 * a + b] *= d[a] * d[b];
                }
            }
            let lam = &self.lamf[3 * j..3 * j + 3];
            let fu = &self.fu[9 * j..9 * (j + 1)];
            for c in 0..3 {
                let gu = lam[0] * fu[c] + lam[1] * fu[3 + c] + lam[2] * fu[6 + c];
                h[6 * (3 + c) + 3 + c] += self.sd2[3 * j + c] * gu;
            }
        }
    }

    /// `hb += Σ_p Z_pᵀ S_p Z_p` with `S_0 = s0` and `S_p = srest` for p ≥ 1: the
    /// Gauss–Newton-exact part of terms quadratic in the PCE coefficients (the Z must be
    /// current). Skipped when both forms are zero.
    pub fn add_pce_quadratic(&mut self, hb: &mut [f64], s0: &[f64; 9], srest: &[f64; 9]) {
        if srest.iter().all(|&x| x == 0.0) && s0.iter().all(|&x| x == 0.0) {
            return;
        }
        let (p, nb) = (self.p, self.nb());
        for pp in 0..p {
            let sm = if pp == 0 { s0 } else { srest };
            for a in 0..3 {
                let dst = &mut self.sz[(a * p + pp) * nb..(a * p + pp + 1) * nb];
                let (z0, z1, z2) = (pp * nb, (p + pp) * nb, (2 * p + pp) * nb);
                for k in 0..nb {
                    dst[k] = sm[3 * a] * self.z[z0 + k]
                        + sm[3 * a + 1] * self.z[z1 + k]
                        + sm[3 * a + 2] * self.z[z2 + k];
                }
            }
        }
        gemm(hb, nb, nb, 3 * p, true, 1.0, &self.z, true, &self.sz, false);
    }
}
