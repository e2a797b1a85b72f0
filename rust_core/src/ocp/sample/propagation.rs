//! Propagation of the samples through f̂ and the decoder, and its derivatives.
//!
//! One [`Stage`] maps decision block s to the samples x̄_{s+1} and their PCE coefficients
//! `X̂ = A x̄` (values), to the sample Jacobians 𝒥 = ∂x̄/∂(block) and `Z = A 𝒥` (first order),
//! and maps an adjoint on X̂ back to the block's gradient and Hessian (second order).
//!
//! Why the Jacobians are cheap: at stage s ≥ 1 the model input of sample j is `Θ ζ_j` with
//! `ζ_j = (1, ξ_j)` and Θ ((n_x + n_u) × (1 + n_x)) holding (x̲, L, ũ, K̃) (see
//! [`Blk::entry`]), so `∂x̄_j/∂(block) = D_j ⊗ ζ_jᵀ` with `D_j` the n_x × (n_x + n_u) model
//! Jacobian, and the models' second-order term is `Σ_j H_j ⊗ ζ_jζ_jᵀ`, one small GEMM.
//! Sample-space vectors are stored component-major (`[o·n + j]`) so that the loops over
//! samples are contiguous.
//!
//! With an input saturation ([`Saturation`]) the f̂ input of sample j at a stage s ≥ 1 is
//! `[Θ_x ζ_j, sat(Θ_u ζ_j)]`: the chain rule scales the input columns of `D_j` by `sat'` and
//! adds `sat''` times the adjoint of the (saturated) input to the models' second-order term,
//! which keeps the `Σ_j H_j ⊗ ζ_jζ_jᵀ` structure.

use super::super::linalg::{gemm, gemv_t, sum_first};
use super::layout::Blk;
use super::saturation::Saturation;
use super::SampleSet;
use crate::error::check_finite;
use crate::model::BatchModel;
use crate::Result;

/// The models of the propagation.
#[derive(Clone, Copy)]
pub(super) struct Models<'a> {
    /// f̂: R^{n_x + n_u} → R^{n_x}, input `[x, u]`.
    pub fhat: &'a dyn BatchModel,
    /// Decoder g: R^{n_w + n_r} → R^{n_r}, input `[w, x_res]`: the residual on the residual
    /// states.
    pub dec: &'a dyn BatchModel,
}

/// One model evaluation of a stage on borrowed buffers: a parallel pass runs the calls of
/// all stages side by side (each writes only its own outputs).
pub(super) enum ModelCall<'a> {
    /// `y = model(x)` for n rows, and the input Jacobians if `jac`.
    Forward {
        model: &'a dyn BatchModel,
        x: &'a [f64],
        n: usize,
        y: &'a mut [f64],
        jac: Option<&'a mut [f64]>,
    },
    /// The contracted Hessians `h[j] = Σ_o lam[j, o] ∇²y_o(x_j)` for n rows.
    Hessian {
        model: &'a dyn BatchModel,
        x: &'a [f64],
        n: usize,
        lam: &'a [f64],
        h: &'a mut [f64],
    },
}

impl ModelCall<'_> {
    /// Runs the evaluation (the buffers hold at least n rows: the stage sized them).
    ///
    /// # Errors
    /// Model errors.
    pub fn run(&mut self) -> Result<()> {
        match self {
            ModelCall::Forward {
                model,
                x,
                n,
                y,
                jac: Some(jac),
            } => model.forward_jacobian(x, *n, y, jac),
            ModelCall::Forward {
                model,
                x,
                n,
                y,
                jac: None,
            } => model.forward(x, *n, y),
            ModelCall::Hessian {
                model,
                x,
                n,
                lam,
                h,
            } => model.hessian_contracted(x, *n, lam, h),
        }
    }
}

/// The data and scratch of one stage: its draws, the propagated samples and their
/// derivatives. Sizes: n draws, P basis functions, nb block entries (n_u at stage 0,
/// [`Blk::nb`] after), `ne` model evaluations of f̂ (1 at stage 0, where all samples share
/// (x₀, ũ₀); n after), `gin = n_w + n_r` decoder inputs, `nxu = n_x + n_u` f̂ inputs,
/// `nz = 1 + n_x` entries of ζ.
pub(super) struct Stage {
    /// Stage 0: the samples differ only by the decoder residual, a constant of x₀.
    pub first: bool,
    /// The block arithmetic.
    pub b: Blk,
    /// The residual's state indices.
    res: Vec<usize>,
    /// Per state: its index among the residual states, if any.
    rmap: Vec<Option<usize>>,
    /// For each block entry of a stage ≥ 1: (row, column) of Θ ([`Blk::entry`]).
    entry: Vec<(usize, usize)>,
    /// Number of draws n.
    pub n: usize,
    /// Number of PCE basis functions P.
    pub p: usize,
    /// Latent dimension n_w.
    n_w: usize,
    /// Latent draws w⁽ʲ⁾, (n, n_w).
    w: Vec<f64>,
    /// ζ_j = (1, ξ_j), (n, nz); unused at stage 0.
    pub zeta: Vec<f64>,
    /// ζ_j ζ_jᵀ, (n, nz²): the sample weights of the models' second-order term.
    zz: Vec<f64>,
    /// Θ of the current block, (nxu, nz).
    theta: Vec<f64>,
    /// PCE projection A, (P, n); row 0 gives the mean.
    pub a: Vec<f64>,
    /// f̂ inputs `[x, u]`, (ne, nxu); at stages ≥ 1 with a saturation, u is the saturated
    /// sample input.
    pub xin: Vec<f64>,
    /// The saturation of the sample inputs (stages ≥ 1 only), if any.
    pub sat: Option<Saturation>,
    /// sat' and sat'' of the sample inputs, (n, n_u) each (with a saturation).
    pub sd1: Vec<f64>,
    /// See `sd1`.
    pub sd2: Vec<f64>,
    /// The f̂ Jacobian's input columns before the sat' scaling, (n, n_x, n_u) (with a
    /// saturation).
    fu: Vec<f64>,
    /// Decoder inputs `[w, x_res]`, (n, gin).
    din: Vec<f64>,
    /// f̂ outputs, (ne, n_x).
    fy: Vec<f64>,
    /// f̂ Jacobians (ne, n_x, nxu) after the values pass; after `sample_jacobians` D_j, the
    /// Jacobians of the samples x̄_j with respect to the model input (f̂ plus the decoder's
    /// x_res columns).
    fj: Vec<f64>,
    /// Decoder outputs, (n, n_r); at stage 0 set by [`Stage::set_decoder_residuals`].
    gy: Vec<f64>,
    /// Decoder Jacobians, (n, n_r, gin); unused at stage 0.
    gj: Vec<f64>,
    /// The samples x̄_{s+1}, (n, n_x).
    pub xbar: Vec<f64>,
    /// x̄ component-major (n_x × n): the layout of every sample-space vector below.
    pub xs: Vec<f64>,
    /// PCE coefficients X̂ = A x̄, (P, n_x).
    pub xhat: Vec<f64>,
    /// 𝒥 = ∂x̄/∂(block), component-major rows `o·n + j`, (n_x n, nb).
    pub jcal: Vec<f64>,
    /// Z = ∂X̂/∂(block) = A 𝒥 per component, rows `o·P + q`, (n_x P, nb).
    pub z: Vec<f64>,
    /// Adjoint of the samples, component-major (n_x × n).
    pub lam: Vec<f64>,
    /// `lam` sample-major for f̂, (n, n_x).
    lamf: Vec<f64>,
    /// `lam` of the residual components sample-major for the decoder, (n, n_r).
    lamg: Vec<f64>,
    /// Adjoint of the PCE coefficients Ψ, (P, n_x).
    pub psi: Vec<f64>,
    /// Contracted f̂ Hessians, (ne, nxu, nxu); the decoder's x_res block is added into them.
    hf: Vec<f64>,
    /// Contracted decoder Hessians, (n, gin, gin).
    hg: Vec<f64>,
    /// S Z for the quadratic forms of [`Stage::add_pce_quadratic`], (n_x P, nb).
    sz: Vec<f64>,
    /// T[(r, r'), (c, c')] = Σ_j H_j[r, r'] ζ_jc ζ_jc', (nxu², nz²).
    tz: Vec<f64>,
    /// Workspace of the input term's Hessian (`inputs::hessian`): the curvature weights
    /// per input, (n_u, nz²).
    pub in_curv: Vec<f64>,
    /// See `in_curv`: GEM's G[o] = ∂ū_o/∂θ_o·, (n_u, nz).
    pub in_gm: Vec<f64>,
}

impl Stage {
    /// Stage `first` (step 0: draws of w) or a later one (draws of (ξ, w)) from its set;
    /// `sat` saturates the sample inputs of a later stage (ignored at stage 0, whose input ũ₀
    /// has the hard box); `res` are the residual's state indices.
    pub fn new(
        set: &SampleSet,
        first: bool,
        n_w: usize,
        sat: Option<Saturation>,
        b: Blk,
        res: &[usize],
    ) -> Self {
        let (nx, nu, nxu, nz, nr) = (b.nx, b.nu, b.nxu(), b.nz(), res.len());
        let sat = if first { None } else { sat };
        let ns = if sat.is_some() { set.n_draws } else { 0 };
        let gin = n_w + nr;
        let n = set.n_draws;
        let p = set.n_basis;
        let nb = if first { nu } else { b.nb };
        let ne = if first { 1 } else { n };
        let mut w = vec![0.0; n * n_w];
        let mut zeta = vec![0.0; n * nz];
        let mut zz = vec![0.0; n * nz * nz];
        for j in 0..n {
            let row = &set.draws[j * set.dim..(j + 1) * set.dim];
            if first {
                w[j * n_w..(j + 1) * n_w].copy_from_slice(row);
            } else {
                zeta[nz * j] = 1.0;
                zeta[nz * j + 1..nz * (j + 1)].copy_from_slice(&row[..nx]);
                w[j * n_w..(j + 1) * n_w].copy_from_slice(&row[nx..]);
                for c in 0..nz {
                    for c2 in 0..nz {
                        zz[nz * nz * j + nz * c + c2] = zeta[nz * j + c] * zeta[nz * j + c2];
                    }
                }
            }
        }
        let mut rmap = vec![None; nx];
        for (k, &r) in res.iter().enumerate() {
            rmap[r] = Some(k);
        }
        Stage {
            first,
            b,
            res: res.to_vec(),
            rmap,
            entry: b.entry(),
            n,
            p,
            n_w,
            w,
            zeta,
            zz,
            theta: vec![0.0; nxu * nz],
            a: set.projection.clone(),
            xin: vec![0.0; ne * nxu],
            sat,
            sd1: vec![0.0; ns * nu],
            sd2: vec![0.0; ns * nu],
            fu: vec![0.0; ns * nx * nu],
            din: vec![0.0; n * gin],
            fy: vec![0.0; ne * nx],
            fj: vec![0.0; ne * nx * nxu],
            gy: vec![0.0; n * nr],
            gj: vec![0.0; n * nr * gin],
            xbar: vec![0.0; n * nx],
            xs: vec![0.0; n * nx],
            xhat: vec![0.0; p * nx],
            jcal: vec![0.0; n * nx * nb],
            z: vec![0.0; p * nx * nb],
            lam: vec![0.0; n * nx],
            lamf: vec![0.0; n * nx],
            lamg: vec![0.0; n * nr],
            psi: vec![0.0; p * nx],
            hf: vec![0.0; ne * nxu * nxu],
            hg: vec![0.0; n * gin * gin],
            sz: vec![0.0; p * nx * nb],
            tz: vec![0.0; nxu * nxu * nz * nz],
            in_curv: vec![0.0; nu * nz * nz],
            in_gm: vec![0.0; nu * nz],
        }
    }

    /// Length of the decision block this stage depends on.
    pub fn nb(&self) -> usize {
        if self.first {
            self.b.nu
        } else {
            self.b.nb
        }
    }

    fn gin(&self) -> usize {
        self.n_w + self.res.len()
    }

    /// Stage 0: the decoder residuals `g(w⁽ʲ⁾, x₀,res)`, constants of the parameter x₀.
    ///
    /// # Errors
    /// Decoder errors.
    pub fn set_decoder_residuals(&mut self, dec: &dyn BatchModel, x0: &[f64]) -> Result<()> {
        let (n_w, gin) = (self.n_w, self.gin());
        for j in 0..self.n {
            let row = &mut self.din[j * gin..(j + 1) * gin];
            row[..n_w].copy_from_slice(&self.w[j * n_w..(j + 1) * n_w]);
            for (k, &r) in self.res.iter().enumerate() {
                row[n_w + k] = x0[r];
            }
        }
        dec.forward(&self.din, self.n, &mut self.gy)
    }

    /// The samples of the stage and their PCE coefficients, from block `blk` (ũ₀ at stage 0,
    /// with the state x₀); model Jacobians too if `with_jac`. The three phases in order:
    /// [`Stage::prepare_inputs`], the [`Stage::forward_calls`], [`Stage::finish_propagate`]
    /// (a parallel pass runs the model calls of all stages between the other two).
    ///
    /// # Errors
    /// Model errors, non-finite samples.
    pub fn propagate(
        &mut self,
        m: Models<'_>,
        x0: &[f64],
        blk: &[f64],
        with_jac: bool,
    ) -> Result<()> {
        self.prepare_inputs(x0, blk);
        for mut call in self.forward_calls(m, with_jac) {
            call.run()?;
        }
        self.finish_propagate()
    }

    /// The model inputs of the samples from block `blk` (and x₀ at stage 0).
    pub fn prepare_inputs(&mut self, x0: &[f64], blk: &[f64]) {
        by_size!(self.b, |b| self.prepare_inputs_b(b, x0, blk))
    }

    #[inline(always)]
    fn prepare_inputs_b(&mut self, b: Blk, x0: &[f64], blk: &[f64]) {
        let (n, n_w, gin) = (self.n, self.n_w, self.gin());
        let (nx, nu, nxu, nz) = (b.nx, b.nu, b.nxu(), b.nz());
        if self.first {
            self.xin[..nx].copy_from_slice(x0);
            self.xin[nx..nxu].copy_from_slice(blk);
            return;
        }
        for (k, &(r, c)) in self.entry.iter().enumerate() {
            self.theta[nz * r + c] = blk[k];
        }
        for j in 0..n {
            let zt = &self.zeta[nz * j..nz * (j + 1)];
            for r in 0..nxu {
                let th = &self.theta[nz * r..nz * (r + 1)];
                self.xin[nxu * j + r] = sum_first(nz, |c| th[c] * zt[c]);
            }
            if let Some(sat) = &self.sat {
                for r in 0..nu {
                    let (v, d1, d2) = sat.eval(r, self.xin[nxu * j + nx + r]);
                    self.xin[nxu * j + nx + r] = v;
                    self.sd1[nu * j + r] = d1;
                    self.sd2[nu * j + r] = d2;
                }
            }
            let drow = &mut self.din[j * gin..(j + 1) * gin];
            drow[..n_w].copy_from_slice(&self.w[j * n_w..(j + 1) * n_w]);
            for (k, &r) in self.res.iter().enumerate() {
                drow[n_w + k] = self.xin[nxu * j + r];
            }
        }
    }

    /// The model evaluations of the values pass (after [`Stage::prepare_inputs`]): f̂ at
    /// one point at stage 0 (the decoder's residuals are those of x₀, computed when it was
    /// set), else f̂ and the decoder at the n samples; with Jacobians if `with_jac`.
    pub fn forward_calls<'a>(&'a mut self, m: Models<'a>, with_jac: bool) -> Vec<ModelCall<'a>> {
        let ne = if self.first { 1 } else { self.n };
        let Stage {
            xin,
            din,
            fy,
            fj,
            gy,
            gj,
            ..
        } = self;
        let f = ModelCall::Forward {
            model: m.fhat,
            x: xin,
            n: ne,
            y: fy,
            jac: with_jac.then_some(&mut fj[..]),
        };
        if self.first {
            return vec![f];
        }
        let g = ModelCall::Forward {
            model: m.dec,
            x: din,
            n: ne,
            y: gy,
            jac: with_jac.then_some(&mut gj[..]),
        };
        vec![f, g]
    }

    /// The samples and their PCE coefficients from the model outputs (after the
    /// [`Stage::forward_calls`]).
    ///
    /// # Errors
    /// Non-finite samples.
    pub fn finish_propagate(&mut self) -> Result<()> {
        by_size!(self.b, |b| self.finish_propagate_b(b))
    }

    #[inline(always)]
    fn finish_propagate_b(&mut self, b: Blk) -> Result<()> {
        let (n, nx) = (self.n, b.nx);
        let nr = self.res.len();
        let first = self.first;
        for j in 0..n {
            let fo = if first { 0 } else { nx * j };
            for o in 0..nx {
                self.xbar[nx * j + o] = match self.rmap[o] {
                    Some(k) => self.fy[fo + o] + self.gy[nr * j + k],
                    None => self.fy[fo + o],
                };
            }
        }
        check_finite("propagated samples", &self.xbar)?;
        for j in 0..n {
            for o in 0..nx {
                self.xs[o * n + j] = self.xbar[nx * j + o];
            }
        }
        // PCE coefficients X̂ = A x̄ (each a sum over the samples in order).
        for p in 0..self.p {
            let arow = &self.a[p * n..(p + 1) * n];
            for o in 0..nx {
                let mut s = 0.0;
                for (&apj, &x) in arow.iter().zip(&self.xs[o * n..(o + 1) * n]) {
                    s += apj * x;
                }
                self.xhat[nx * p + o] = s;
            }
        }
        Ok(())
    }

    /// 𝒥 from the model Jacobians (after `propagate(.., true)`), and Z = A 𝒥 if `with_z`
    /// (Z is needed when an adjoint on X̂ follows: constraints of the next step or the PC
    /// terminal cost).
    pub fn sample_jacobians(&mut self, with_z: bool) {
        by_size!(self.b, |b| self.sample_jacobians_b(b, with_z))
    }

    #[inline(always)]
    fn sample_jacobians_b(&mut self, b: Blk, with_z: bool) {
        let nb = if self.first { b.nu } else { b.nb };
        let (n, p, n_w, gin) = (self.n, self.p, self.n_w, self.gin());
        let (nx, nu, nxu, nz) = (b.nx, b.nu, b.nxu(), b.nz());
        let (nr, fjn) = (self.res.len(), nx * nxu);
        if self.first {
            // All samples share ∂f̂/∂ũ₀.
            for o in 0..nx {
                for j in 0..n {
                    for k in 0..nu {
                        self.jcal[(o * n + j) * nu + k] = self.fj[nxu * o + nx + k];
                    }
                }
            }
        } else {
            // D_j = ∂x̄_j/∂(x, u): f̂ Jacobian plus the decoder's x_res columns.
            for j in 0..n {
                for (o, &ro) in self.res.iter().enumerate() {
                    for (c, &rc) in self.res.iter().enumerate() {
                        self.fj[fjn * j + nxu * ro + rc] +=
                            self.gj[nr * gin * j + gin * o + n_w + c];
                    }
                }
            }
            // The input columns through the saturation: keep the raw ones for the Hessian.
            if self.sat.is_some() {
                for j in 0..n {
                    for o in 0..nx {
                        for c in 0..nu {
                            let k = fjn * j + nxu * o + nx + c;
                            self.fu[nx * nu * j + nu * o + c] = self.fj[k];
                            self.fj[k] *= self.sd1[nu * j + c];
                        }
                    }
                }
            }
            // Row (o n + j) of 𝒥 holds ∂x̄_{j,o}/∂(block) = D_j[o, r_k] ζ_j[c_k].
            for j in 0..n {
                let zt = &self.zeta[nz * j..nz * (j + 1)];
                for o in 0..nx {
                    let drow = &self.fj[fjn * j + nxu * o..fjn * j + nxu * (o + 1)];
                    let jrow = &mut self.jcal[(o * n + j) * nb..(o * n + j + 1) * nb];
                    for (k, &(r, c)) in self.entry.iter().enumerate() {
                        jrow[k] = drow[r] * zt[c];
                    }
                }
            }
        }
        if with_z {
            // Contiguous destinations on purpose: with a row-strided destination faer 0.24's
            // small GEMM path (nano-gemm, masked AVX stores) wrote past the end of the slice.
            for o in 0..nx {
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
        by_size!(self.b, |b| self.adjoint_from_psi_b(b))
    }

    #[inline(always)]
    fn adjoint_from_psi_b(&mut self, b: Blk) {
        let (n, p, nx) = (self.n, self.p, b.nx);
        self.lam.fill(0.0);
        for pp in 0..p {
            let arow = &self.a[pp * n..(pp + 1) * n];
            for o in 0..nx {
                let ps = self.psi[nx * pp + o];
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
        gemv_t(
            grad,
            &self.jcal,
            self.b.nx * self.n,
            self.nb(),
            &self.lam,
            1.0,
        );
    }

    /// Second order, `hb += ∂²(lamᵀ x̄)/∂(block)²` through the models (hb: nb × nb
    /// row-major) in three phases: this one (the models' multipliers from the sample
    /// adjoint `lam`: per sample, sample-major, or at stage 0, where f̂ is evaluated once,
    /// their sums), the [`Stage::hessian_calls`], then [`Stage::finish_model_hessian`]. A
    /// pass runs the model calls of all stages side by side between the other two.
    pub fn prepare_model_hessian(&mut self) {
        let (n, nx) = (self.n, self.b.nx);
        let nr = self.res.len();
        if self.first {
            for o in 0..nx {
                self.lamf[o] = self.lam[o * n..(o + 1) * n].iter().sum();
            }
            return;
        }
        for j in 0..n {
            for o in 0..nx {
                self.lamf[nx * j + o] = self.lam[o * n + j];
            }
            for (k, &r) in self.res.iter().enumerate() {
                self.lamg[nr * j + k] = self.lam[r * n + j];
            }
        }
    }

    /// The contracted model Hessians of the second-order pass (after
    /// [`Stage::prepare_model_hessian`]): f̂'s at one point at stage 0, else f̂'s and the
    /// decoder's at the n samples.
    pub fn hessian_calls<'a>(&'a mut self, m: Models<'a>) -> Vec<ModelCall<'a>> {
        let nx = self.b.nx;
        let Stage {
            xin,
            din,
            lamf,
            lamg,
            hf,
            hg,
            ..
        } = self;
        if self.first {
            return vec![ModelCall::Hessian {
                model: m.fhat,
                x: xin,
                n: 1,
                lam: &lamf[..nx],
                h: hf,
            }];
        }
        let n = self.n;
        vec![
            ModelCall::Hessian {
                model: m.fhat,
                x: xin,
                n,
                lam: lamf,
                h: hf,
            },
            ModelCall::Hessian {
                model: m.dec,
                x: din,
                n,
                lam: lamg,
                h: hg,
            },
        ]
    }

    /// `hb += ` the models' second-order term from their Hessians (after the
    /// [`Stage::hessian_calls`]).
    pub fn finish_model_hessian(&mut self, hb: &mut [f64]) {
        by_size!(self.b, |b| self.finish_model_hessian_b(b, hb))
    }

    #[inline(always)]
    fn finish_model_hessian_b(&mut self, b: Blk, hb: &mut [f64]) {
        let (n, n_w, gin) = (self.n, self.n_w, self.gin());
        let (nx, nu, nxu, nz) = (b.nx, b.nu, b.nxu(), b.nz());
        if self.first {
            for k in 0..nu {
                for k2 in 0..nu {
                    hb[nu * k + k2] += self.hf[nxu * (nx + k) + nx + k2];
                }
            }
            return;
        }
        let hn = nxu * nxu;
        for j in 0..n {
            let hgj = &self.hg[j * gin * gin..(j + 1) * gin * gin];
            for (a, &ra) in self.res.iter().enumerate() {
                for (b, &rb) in self.res.iter().enumerate() {
                    self.hf[hn * j + nxu * ra + rb] += hgj[gin * (n_w + a) + n_w + b];
                }
            }
        }
        if self.sat.is_some() {
            self.saturate_model_hessian_b(b);
        }
        // T[(r,r'),(c,c')] = Σ_j H_j[r,r'] ζ_jc ζ_jc'.
        let nzz = nz * nz;
        gemm(
            &mut self.tz,
            hn,
            nzz,
            n,
            false,
            1.0,
            &self.hf,
            true,
            &self.zz,
            false,
        );
        let nb = b.nb;
        for (k, &(r, c)) in self.entry.iter().enumerate() {
            for (k2, &(r2, c2)) in self.entry.iter().enumerate() {
                hb[nb * k + k2] += self.tz[nzz * (nxu * r + r2) + nz * c + c2];
            }
        }
    }

    /// The chain rule of the saturation on the per-sample Hessians `hf` (of the adjoint-weighted
    /// model outputs with respect to `[x, sat(u)]`): `H ← S H S` with `S = diag(1 (n_x), sat')`,
    /// plus `sat''_c · Σ_o lam_o ∂f̂_o/∂u_c` on the diagonal of the input block.
    #[inline(always)]
    fn saturate_model_hessian_b(&mut self, b: Blk) {
        let (nx, nu, nxu) = (b.nx, b.nu, b.nxu());
        for j in 0..self.n {
            let d1 = &self.sd1[nu * j..nu * (j + 1)];
            let d = |a: usize| if a < nx { 1.0 } else { d1[a - nx] };
            let h = &mut self.hf[nxu * nxu * j..nxu * nxu * (j + 1)];
            for a in 0..nxu {
                for b in 0..nxu {
                    h[nxu * a + b] *= d(a) * d(b);
                }
            }
            let lam = &self.lamf[nx * j..nx * (j + 1)];
            let fu = &self.fu[nx * nu * j..nx * nu * (j + 1)];
            for c in 0..nu {
                let gu = sum_first(nx, |o| lam[o] * fu[nu * o + c]);
                h[nxu * (nx + c) + nx + c] += self.sd2[nu * j + c] * gu;
            }
        }
    }

    /// `hb += Σ_p Z_pᵀ S_p Z_p` with `S_0 = s0` and `S_p = srest` for p ≥ 1 (n_x × n_x): the
    /// Gauss–Newton-exact part of terms quadratic in the PCE coefficients (the Z must be
    /// current). Skipped when both forms are zero.
    pub fn add_pce_quadratic(&mut self, hb: &mut [f64], s0: &[f64], srest: &[f64]) {
        by_size!(self.b, |b| self.add_pce_quadratic_b(b, hb, s0, srest))
    }

    #[inline(always)]
    fn add_pce_quadratic_b(&mut self, b: Blk, hb: &mut [f64], s0: &[f64], srest: &[f64]) {
        if srest.iter().all(|&x| x == 0.0) && s0.iter().all(|&x| x == 0.0) {
            return;
        }
        let nb = if self.first { b.nu } else { b.nb };
        let (p, nx) = (self.p, b.nx);
        for pp in 0..p {
            let sm = if pp == 0 { s0 } else { srest };
            for a in 0..nx {
                let (dst, z) = (&mut self.sz, &self.z);
                let dst = &mut dst[(a * p + pp) * nb..(a * p + pp + 1) * nb];
                for k in 0..nb {
                    dst[k] = sum_first(nx, |b| sm[nx * a + b] * z[(b * p + pp) * nb + k]);
                }
            }
        }
        gemm(
            hb,
            nb,
            nb,
            nx * p,
            true,
            1.0,
            &self.z,
            true,
            &self.sz,
            false,
        );
    }
}
