//! GEM-SMPC and PC-SMPC: the sample-based NLP (layout and formulas in [`super`]).

use std::sync::Arc;

use super::linalg::{gemm, gemv_t, sym_from_tri_multipliers};
use super::mmd;
use super::{
    cantelli_kappa, check_len, check_sym3, quad3, Bounds, Boxes, Evaluation, Nlp, Slice, Sparsity,
    NS, NU, NX,
};
use crate::error::check_finite;
use crate::model::BatchModel;
use crate::{Error, Result};

/// Which objective the sample NLP uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SampleKind {
    /// GEM-SMPC: PCE-weighted MMD² to the Dirac at x_ref (paper eq. MMD_obj).
    Gem,
    /// PC-SMPC: expected quadratic cost from the moments (paper eq. objective_ref).
    Pc,
}

/// How the covariance match `X̃ᵀX̃ = LLᵀ` (paper eq. covariance_constraint) enters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum CovarianceMode {
    /// Six equality constraints per step (the default).
    Equality,
    /// `weight · ‖X̃ᵀX̃ − LLᵀ‖²_F` added to the objective, no equalities.
    Frobenius {
        /// Penalty weight w_F ≥ 0.
        weight: f64,
    },
}

/// Settings of a [`SampleOcp`]. All matrices are 3×3 row-major and symmetric.
#[derive(Clone, Debug, PartialEq)]
pub struct SampleOcpConfig {
    /// Objective.
    pub kind: SampleKind,
    /// Covariance match mode.
    pub covariance: CovarianceMode,
    /// Box constraints (normalised).
    pub boxes: Boxes,
    /// Cantelli factor of the state chance constraints.
    pub kappa_x: f64,
    /// Cantelli factor of the input chance constraints.
    pub kappa_u: f64,
    /// Exact-penalty weight ρ of the slacks.
    pub rho: f64,
    /// Gaussian kernel bandwidth h of the MMD (normalised units).
    pub bandwidth: f64,
    /// δ in `σ_r = sqrt(‖L_r‖² + δ²)`.
    pub sigma_smoothing: f64,
    /// State weight Q (PC only).
    pub q: [f64; 9],
    /// Input weight R (both kinds).
    pub r: [f64; 9],
    /// Terminal weight Q_T (PC only).
    pub q_t: [f64; 9],
}

impl SampleOcpConfig {
    /// Defaults: equality covariance, κ_x = κ_u = κ(ε = 0.95) ≈ 0.229, ρ = 1e3, h = 2.5,
    /// δ = 1e-6, Q = Q_T = diag(10, 10, 0.1), R = diag(0.2, 1, 0.5).
    pub fn new(kind: SampleKind, boxes: Boxes) -> Self {
        let kappa = ((1.0 - 0.95f64) / 0.95).sqrt();
        let q = [10.0, 0.0, 0.0, 0.0, 10.0, 0.0, 0.0, 0.0, 0.1];
        SampleOcpConfig {
            kind,
            covariance: CovarianceMode::Equality,
            boxes,
            kappa_x: kappa,
            kappa_u: kappa,
            rho: 1e3,
            bandwidth: 2.5,
            sigma_smoothing: 1e-6,
            q,
            r: [0.2, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.5],
            q_t: q,
        }
    }

    /// Sets both Cantelli factors from a chance level ε in (0, 1].
    ///
    /// # Errors
    /// [`Error::InvalidArgument`] if ε is outside (0, 1].
    pub fn with_eps(mut self, eps_x: f64, eps_u: f64) -> Result<Self> {
        self.kappa_x = cantelli_kappa(eps_x)?;
        self.kappa_u = cantelli_kappa(eps_u)?;
        Ok(self)
    }

    fn validate(&self) -> Result<()> {
        self.boxes.validate()?;
        let nonneg = [
            ("kappa_x", self.kappa_x),
            ("kappa_u", self.kappa_u),
            ("rho", self.rho),
        ];
        for (name, x) in nonneg {
            if !(x.is_finite() && x >= 0.0) {
                return Err(Error::InvalidArgument(format!(
                    "{name} must be finite and >= 0, got {x}"
                )));
            }
        }
        let pos = [
            ("bandwidth", self.bandwidth),
            ("sigma_smoothing", self.sigma_smoothing),
        ];
        for (name, x) in pos {
            if !(x.is_finite() && x > 0.0) {
                return Err(Error::InvalidArgument(format!(
                    "{name} must be finite and > 0, got {x}"
                )));
            }
        }
        if let CovarianceMode::Frobenius { weight } = self.covariance {
            if !(weight.is_finite() && weight >= 0.0) {
                return Err(Error::InvalidArgument(format!(
                    "frobenius weight must be finite and >= 0, got {weight}"
                )));
            }
        }
        check_sym3("Q", &self.q)?;
        check_sym3("R", &self.r)?;
        check_sym3("Q_T", &self.q_t)
    }
}

/// One set of fixed draws and its PCE projection matrix.
#[derive(Clone, Debug, PartialEq)]
pub struct SampleSet {
    /// Draws, (n_draws, dim) row-major: at step 0 `w` (dim = n_w), at steps i ≥ 1 `(ξ, w)`
    /// (dim = 3 + n_w).
    pub draws: Vec<f64>,
    /// Number of draws n.
    pub n_draws: usize,
    /// Columns of `draws`.
    pub dim: usize,
    /// Projection matrix A, (n_basis, n_draws) row-major; row 0 gives the mean.
    pub projection: Vec<f64>,
    /// Number of PCE basis functions P.
    pub n_basis: usize,
}

impl SampleSet {
    /// Checks lengths (n ≥ 2, P ≥ 2) and finiteness.
    ///
    /// # Errors
    /// Shape or non-finite errors naming `what`.
    pub fn new(
        what: &str,
        draws: Vec<f64>,
        n_draws: usize,
        dim: usize,
        projection: Vec<f64>,
        n_basis: usize,
    ) -> Result<Self> {
        if draws.len() != n_draws * dim {
            return Err(Error::shape(
                format!("{what} draws"),
                format!("({n_draws}, {dim})"),
                format!("{} values", draws.len()),
            ));
        }
        if projection.len() != n_basis * n_draws {
            return Err(Error::shape(
                format!("{what} projection"),
                format!("({n_basis}, {n_draws})"),
                format!("{} values", projection.len()),
            ));
        }
        if n_draws < 2 || n_basis < 2 {
            return Err(Error::InvalidArgument(format!(
                "{what}: need at least 2 draws and 2 basis functions, got {n_draws} and {n_basis}"
            )));
        }
        check_finite(&format!("{what} draws"), &draws)?;
        check_finite(&format!("{what} projection"), &projection)?;
        Ok(SampleSet {
            draws,
            n_draws,
            dim,
            projection,
            n_basis,
        })
    }
}

/// The sample sets of a horizon: step 0 and steps 1..N−1 (so N = steps.len() + 1).
#[derive(Clone, Debug, PartialEq)]
pub struct SampleSets {
    /// Step 0: draws of w and A₀.
    pub step0: SampleSet,
    /// Steps i = 1..N−1: draws of (ξ, w) and A_i.
    pub steps: Vec<SampleSet>,
}

// Block layout of steps i ≥ 1: [x̲ (3), L (6), K̃ (9), ũ (3)].
const NB: usize = 21;
const XM: usize = 0;
const LO: usize = 3;
const KO: usize = 9;
const UO: usize = 18;
/// Lower-triangle index pairs in storage order.
const TRI: [(usize, usize); 6] = [(0, 0), (1, 0), (1, 1), (2, 0), (2, 1), (2, 2)];
/// For each block entry: (row of Θ = model input index, column of Θ = index into ζ = (1, ξ)).
const ENTRY: [(usize, usize); NB] = [
    (0, 0),
    (1, 0),
    (2, 0),
    (0, 1),
    (1, 1),
    (1, 2),
    (2, 1),
    (2, 2),
    (2, 3),
    (3, 1),
    (3, 2),
    (3, 3),
    (4, 1),
    (4, 2),
    (4, 3),
    (5, 1),
    (5, 2),
    (5, 3),
    (3, 0),
    (4, 0),
    (5, 0),
];

/// Block-local index of L_ac (c ≤ a).
const fn lidx(a: usize, c: usize) -> usize {
    LO + a * (a + 1) / 2 + c
}

/// Per-stage data (the propagation from step s to s+1) and scratch.
struct Stage {
    n: usize,
    p: usize,
    nb: usize,
    /// Model evaluations: 1 at stage 0 (all samples share (x₀, ũ₀)), n otherwise.
    w: Vec<f64>,
    zeta: Vec<f64>,
    zz: Vec<f64>,
    a: Vec<f64>,
    xin: Vec<f64>,
    din: Vec<f64>,
    fy: Vec<f64>,
    fj: Vec<f64>,
    gy: Vec<f64>,
    gj: Vec<f64>,
    xbar: Vec<f64>,
    /// x̄ component-major (3 × n): the layout of every sample-space vector below.
    xs: Vec<f64>,
    xhat: Vec<f64>,
    kmat: Vec<f64>,
    kref: Vec<f64>,
    mmd: f64,
    dmmd: Vec<f64>,
    d: Vec<f64>,
    jcal: Vec<f64>,
    z: Vec<f64>,
    lam: Vec<f64>,
    lamf: Vec<f64>,
    lamg: Vec<f64>,
    psi: Vec<f64>,
    hf: Vec<f64>,
    hg: Vec<f64>,
    wm: Vec<f64>,
    wj: Vec<f64>,
    sz: Vec<f64>,
    tz: Vec<f64>,
}

/// Per constrained step i = 1..N−1: covariance pieces shared by the passes.
#[derive(Clone)]
struct Step {
    /// X̃ᵀX̃ (full 3×3).
    c: [f64; 9],
    /// X̃ᵀX̃ − LLᵀ (full 3×3).
    e: [f64; 9],
    /// ∂C_t/∂(block i−1), 6 × nb_{i−1}.
    jc: Vec<f64>,
    /// ∂(LLᵀ)_t/∂L_e, 6 × 6.
    jl: [f64; 36],
}

#[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Level {
    None,
    Values,
    Derivs,
}

/// The GEM-SMPC / PC-SMPC NLP. See the [module docs](super) for the layout.
///
/// ```no_run
/// # use std::sync::Arc;
/// # use gemsmpc_core::ocp::*;
/// # fn f(fhat: Arc<dyn gemsmpc_core::model::BatchModel>, dec: Arc<dyn gemsmpc_core::model::BatchModel>, sets: SampleSets) -> gemsmpc_core::Result<()> {
/// let cfg = SampleOcpConfig::new(SampleKind::Gem, Boxes::unbounded());
/// let mut ocp = SampleOcp::new(cfg, fhat, dec, sets)?;
/// ocp.set_parameters(&[0.0; 3], &[0.0; 3], &[0.0; 3])?;
/// let v = vec![0.1; ocp.n_vars()];
/// let mut out = Evaluation::new(&ocp);
/// ocp.eval_all(&v, 1.0, &vec![0.0; ocp.n_cons()], &mut out)?;
/// # Ok(()) }
/// ```
pub struct SampleOcp {
    cfg: SampleOcpConfig,
    fhat: Arc<dyn BatchModel>,
    dec: Arc<dyn BatchModel>,
    n_w: usize,
    gin: usize,
    horizon: usize,
    x0: [f64; 3],
    x_ref: [f64; 3],
    u_trim: [f64; 3],
    /// Decoder residuals at step 0, (n₀, 2): constants of x₀.
    g0: Vec<f64>,
    n_v: usize,
    n_g: usize,
    rows_per_step: usize,
    stages: Vec<Stage>,
    steps: Vec<Step>,
    jac_sp: Sparsity,
    jac_src: Vec<usize>,
    jgrp_off: Vec<usize>,
    jloc: Vec<f64>,
    hess_sp: Sparsity,
    hess_src: Vec<usize>,
    hdiag_off: Vec<usize>,
    hcross_off: Vec<usize>,
    hloc: Vec<f64>,
    f_val: f64,
    g_val: Vec<f64>,
    grad_val: Vec<f64>,
    jac_val: Vec<f64>,
    cache_v: Vec<f64>,
    level: Level,
}

impl SampleOcp {
    /// Builds the NLP. `fhat`: R⁶ → R³; `dec`: R^{n_w+2} → R²; the horizon is
    /// `sets.steps.len() + 1`. Parameters start at zero (call [`SampleOcp::set_parameters`]).
    ///
    /// # Errors
    /// [`Error::Shape`] on model or sample-set dimension mismatches, [`Error::InvalidArgument`]
    /// on invalid settings.
    pub fn new(
        cfg: SampleOcpConfig,
        fhat: Arc<dyn BatchModel>,
        dec: Arc<dyn BatchModel>,
        sets: SampleSets,
    ) -> Result<Self> {
        cfg.validate()?;
        if fhat.n_in() != NX + NU || fhat.n_out() != NX {
            return Err(Error::shape(
                "prediction model (n_in, n_out)",
                "(6, 3)",
                format!("({}, {})", fhat.n_in(), fhat.n_out()),
            ));
        }
        if dec.n_out() != 2 || dec.n_in() < 3 {
            return Err(Error::shape(
                "decoder (n_in, n_out)",
                "(n_w + 2, 2)",
                format!("({}, {})", dec.n_in(), dec.n_out()),
            ));
        }
        let gin = dec.n_in();
        let n_w = gin - 2;
        if sets.step0.dim != n_w {
            return Err(Error::shape(
                "step-0 draws columns (n_w)",
                format!("{n_w}"),
                format!("{}", sets.step0.dim),
            ));
        }
        for (i, st) in sets.steps.iter().enumerate() {
            if st.dim != NX + n_w {
                return Err(Error::shape(
                    format!("step-{} draws columns (xi, w)", i + 1),
                    format!("{}", NX + n_w),
                    format!("{}", st.dim),
                ));
            }
        }
        let horizon = sets.steps.len() + 1;
        let eq = cfg.covariance == CovarianceMode::Equality;
        let rows_per_step = if eq { 21 } else { 15 };
        let n_v = 3 + NB * (horizon - 1) + NS;
        let n_g = rows_per_step * (horizon - 1);

        let mut stages = Vec::with_capacity(horizon);
        let all = std::iter::once(&sets.step0).chain(sets.steps.iter());
        for (s, set) in all.enumerate() {
            let n = set.n_draws;
            let p = set.n_basis;
            let nb = if s == 0 { 3 } else { NB };
            let ne = if s == 0 { 1 } else { n };
            let mut w = vec![0.0; n * n_w];
            let mut zeta = vec![0.0; n * 4];
            let mut zz = vec![0.0; n * 16];
            for j in 0..n {
                let row = &set.draws[j * set.dim..(j + 1) * set.dim];
                if s == 0 {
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
            stages.push(Stage {
                n,
                p,
                nb,

                w,
                zeta,
                zz,
                a: set.projection.clone(),
                xin: vec![0.0; ne * 6],
                din: vec![0.0; n * gin],
                fy: vec![0.0; ne * 3],
                fj: vec![0.0; ne * 18],
                gy: vec![0.0; n * 2],
                gj: vec![0.0; n * 2 * gin],
                xbar: vec![0.0; n * 3],
                xs: vec![0.0; n * 3],
                xhat: vec![0.0; p * 3],
                kmat: vec![0.0; n * n],
                kref: vec![0.0; n],
                mmd: 0.0,
                dmmd: vec![0.0; n * 3],
                d: vec![0.0; ne * 18],
                jcal: vec![0.0; n * 3 * nb],
                z: vec![0.0; p * 3 * nb],
                lam: vec![0.0; n * 3],
                lamf: vec![0.0; n * 3],
                lamg: vec![0.0; n * 2],
                psi: vec![0.0; p * 3],
                hf: vec![0.0; ne * 36],
                hg: vec![0.0; n * gin * gin],
                wm: vec![0.0; 9 * n * n],
                wj: vec![0.0; 3 * n * nb],
                sz: vec![0.0; p * 3 * nb],
                tz: vec![0.0; 36 * 16],
            });
        }
        let steps = (1..horizon)
            .map(|i| Step {
                c: [0.0; 9],
                e: [0.0; 9],
                jc: vec![0.0; 6 * stages[i - 1].nb],
                jl: [0.0; 36],
            })
            .collect();

        let mut ocp = SampleOcp {
            g0: vec![0.0; sets.step0.n_draws * 2],
            cfg,
            fhat,
            dec,
            n_w,
            gin,
            horizon,
            x0: [0.0; 3],
            x_ref: [0.0; 3],
            u_trim: [0.0; 3],
            n_v,
            n_g,
            rows_per_step,
            stages,
            steps,
            jac_sp: Sparsity::from_triplets(0, 0, vec![]).0,
            jac_src: vec![],
            jgrp_off: vec![],
            jloc: vec![],
            hess_sp: Sparsity::from_triplets(0, 0, vec![]).0,
            hess_src: vec![],
            hdiag_off: vec![],
            hcross_off: vec![],
            hloc: vec![],
            f_val: 0.0,
            g_val: vec![0.0; n_g],
            grad_val: vec![0.0; n_v],
            jac_val: vec![],
            cache_v: vec![0.0; n_v],
            level: Level::None,
        };
        ocp.build_patterns();
        ocp.update_g0()?;
        Ok(ocp)
    }

    /// Horizon N.
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// The settings.
    pub fn config(&self) -> &SampleOcpConfig {
        &self.cfg
    }

    /// Sets the parameters of the next solve: measured state x₀, reference x_ref and trim input
    /// u_trim (normalised, 3 each). Invalidates the cache.
    ///
    /// # Errors
    /// Shape / non-finite errors, decoder errors.
    pub fn set_parameters(&mut self, x0: &[f64], x_ref: &[f64], u_trim: &[f64]) -> Result<()> {
        for (what, x) in [("x0", x0), ("x_ref", x_ref), ("u_trim", u_trim)] {
            check_len(what, x.len(), 3)?;
            check_finite(what, x)?;
        }
        self.x0.copy_from_slice(x0);
        self.x_ref.copy_from_slice(x_ref);
        self.u_trim.copy_from_slice(u_trim);
        self.level = Level::None;
        self.update_g0()
    }

    /// Current parameters (x₀, x_ref, u_trim).
    pub fn parameters(&self) -> ([f64; 3], [f64; 3], [f64; 3]) {
        (self.x0, self.x_ref, self.u_trim)
    }

    /// PCE mean (3) and covariance (3×3 row-major, `X̃ᵀX̃`) of the state at step N, the
    /// moments the PC objective uses, at v.
    ///
    /// # Errors
    /// As [`Nlp::eval_f_g`].
    pub fn terminal_moments(&mut self, v: &[f64]) -> Result<([f64; 3], [f64; 9])> {
        self.ensure_values(v)?;
        let st = &self.stages[self.horizon - 1];
        Ok(pce_moments(&st.xhat, st.p))
    }

    /// The propagated samples at v: for each stage s = 0..N−1 the samples x̄_{s+1}, (n_s × 3)
    /// row-major.
    ///
    /// # Errors
    /// As [`Nlp::eval_f_g`].
    pub fn samples(&mut self, v: &[f64]) -> Result<Vec<Vec<f64>>> {
        self.ensure_values(v)?;
        Ok(self.stages.iter().map(|st| st.xbar.clone()).collect())
    }

    fn ensure_values(&mut self, v: &[f64]) -> Result<()> {
        self.check_v(v)?;
        if !self.cached(v, Level::Values) {
            self.level = Level::None;
            self.forward(v, false)?;
            self.cache_v.copy_from_slice(v);
            self.level = Level::Values;
        }
        Ok(())
    }

    fn update_g0(&mut self) -> Result<()> {
        let st = &mut self.stages[0];
        let n_w = self.n_w;
        for j in 0..st.n {
            let row = &mut st.din[j * self.gin..(j + 1) * self.gin];
            row[..n_w].copy_from_slice(&st.w[j * n_w..(j + 1) * n_w]);
            row[n_w] = self.x0[0];
            row[n_w + 1] = self.x0[1];
        }
        self.dec.forward(&st.din, st.n, &mut self.g0)
    }

    fn block_off(&self, b: usize) -> usize {
        if b == 0 {
            0
        } else {
            3 + NB * (b - 1)
        }
    }

    fn slack_off(&self) -> usize {
        3 + NB * (self.horizon - 1)
    }

    fn eq(&self) -> bool {
        self.cfg.covariance == CovarianceMode::Equality
    }

    fn frob_weight(&self) -> f64 {
        match self.cfg.covariance {
            CovarianceMode::Equality => 0.0,
            CovarianceMode::Frobenius { weight } => weight,
        }
    }

    fn build_patterns(&mut self) {
        let eq = self.eq();
        let m = self.rows_per_step;
        let sl = self.slack_off();
        // Jacobian: per step i, a dense local buffer m × (nb_{i−1} + 21 + 6).
        let mut trip = Vec::new();
        let mut off = 0usize;
        self.jgrp_off.clear();
        for i in 1..self.horizon {
            self.jgrp_off.push(off);
            let nbp = self.stages[i - 1].nb;
            let ncl = nbp + NB + NS;
            let r0 = (i - 1) * m;
            let pb = self.block_off(i - 1);
            let cb = self.block_off(i);
            let mut push = |lr: usize, lc: usize| {
                let gc = if lc < nbp {
                    pb + lc
                } else if lc < nbp + NB {
                    cb + lc - nbp
                } else {
                    sl + lc - nbp - NB
                };
                trip.push((r0 + lr, gc, off + lr * ncl + lc));
            };
            for a in 0..3 {
                for k in 0..nbp {
                    push(a, k);
                }
                push(a, nbp + XM + a);
            }
            let mut row = 3;
            if eq {
                for (t, &(a, b)) in TRI.iter().enumerate() {
                    for k in 0..nbp {
                        push(3 + t, k);
                    }
                    let mut ls: Vec<usize> =
                        (0..=b).flat_map(|c| [lidx(a, c), lidx(b, c)]).collect();
                    ls.sort_unstable();
                    ls.dedup();
                    for e in ls {
                        push(3 + t, nbp + e);
                    }
                }
                row += 6;
            }
            for side in 0..2 {
                for r in 0..3 {
                    let lr = row + 3 * side + r;
                    push(lr, nbp + XM + r);
                    for c in 0..=r {
                        push(lr, nbp + lidx(r, c));
                    }
                    push(lr, nbp + NB + r);
                }
            }
            for side in 0..2 {
                for r in 0..3 {
                    let lr = row + 6 + 3 * side + r;
                    for c in 0..3 {
                        push(lr, nbp + KO + 3 * r + c);
                    }
                    push(lr, nbp + UO + r);
                    push(lr, nbp + NB + 3 + r);
                }
            }
            off += m * ncl;
        }
        self.jloc = vec![0.0; off];
        let (sp, src) = Sparsity::from_triplets(self.n_g, self.n_v, trip);
        self.jac_val = vec![0.0; sp.nnz()];
        self.jac_sp = sp;
        self.jac_src = src;

        // Hessian: dense diagonal blocks per stage, plus Frobenius cross blocks (rows: L of
        // block i, cols: block i−1).
        let mut trip = Vec::new();
        let mut off = 0usize;
        self.hdiag_off.clear();
        self.hcross_off.clear();
        for b in 0..self.horizon {
            self.hdiag_off.push(off);
            let nb = self.stages[b].nb;
            let bo = self.block_off(b);
            for r in 0..nb {
                for c in 0..=r {
                    trip.push((bo + r, bo + c, off + r * nb + c));
                }
            }
            off += nb * nb;
        }
        if !eq {
            for i in 1..self.horizon {
                self.hcross_off.push(off);
                let nbp = self.stages[i - 1].nb;
                let (cb, pb) = (self.block_off(i), self.block_off(i - 1));
                for e in LO..LO + 6 {
                    for k in 0..nbp {
                        trip.push((cb + e, pb + k, off + e * nbp + k));
                    }
                }
                off += NB * nbp;
            }
        }
        self.hloc = vec![0.0; off];
        let (sp, src) = Sparsity::from_triplets(self.n_v, self.n_v, trip);
        self.hess_sp = sp;
        self.hess_src = src;
    }

    fn check_v(&self, v: &[f64]) -> Result<()> {
        check_len("v", v.len(), self.n_v)?;
        check_finite("v", v)
    }

    fn cached(&self, v: &[f64], level: Level) -> bool {
        self.level >= level && self.cache_v == v
    }

    /// Sample propagation of every stage (values, and model Jacobians if `with_jac`), then f, g.
    fn forward(&mut self, v: &[f64], with_jac: bool) -> Result<()> {
        let gem = self.cfg.kind == SampleKind::Gem;
        let n_w = self.n_w;
        let gin = self.gin;
        let h2 = self.cfg.bandwidth * self.cfg.bandwidth;
        for s in 0..self.horizon {
            let off = if s == 0 { 0 } else { 3 + NB * (s - 1) };
            let st = &mut self.stages[s];
            let n = st.n;
            if s == 0 {
                st.xin[..3].copy_from_slice(&self.x0);
                st.xin[3..6].copy_from_slice(&v[0..3]);
                if with_jac {
                    self.fhat
                        .forward_jacobian(&st.xin, 1, &mut st.fy, &mut st.fj)?;
                } else {
                    self.fhat.forward(&st.xin, 1, &mut st.fy)?;
                }
                for j in 0..n {
                    st.xbar[3 * j] = st.fy[0] + self.g0[2 * j];
                    st.xbar[3 * j + 1] = st.fy[1] + self.g0[2 * j + 1];
                    st.xbar[3 * j + 2] = st.fy[2];
                }
            } else {
                let blk = &v[off..off + NB];
                let mut theta = [[0.0f64; 4]; 6];
                for (k, &(r, c)) in ENTRY.iter().enumerate() {
                    theta[r][c] = blk[k];
                }
                for j in 0..n {
                    let zt = &st.zeta[4 * j..4 * j + 4];
                    for r in 0..6 {
                        st.xin[6 * j + r] = theta[r][0] * zt[0]
                            + theta[r][1] * zt[1]
                            + theta[r][2] * zt[2]
                            + theta[r][3] * zt[3];
                    }
                    let drow = &mut st.din[j * gin..(j + 1) * gin];
                    drow[..n_w].copy_from_slice(&st.w[j * n_w..(j + 1) * n_w]);
                    drow[n_w] = st.xin[6 * j];
                    drow[n_w + 1] = st.xin[6 * j + 1];
                }
                if with_jac {
                    self.fhat
                        .forward_jacobian(&st.xin, n, &mut st.fy, &mut st.fj)?;
                    self.dec
                        .forward_jacobian(&st.din, n, &mut st.gy, &mut st.gj)?;
                } else {
                    self.fhat.forward(&st.xin, n, &mut st.fy)?;
                    self.dec.forward(&st.din, n, &mut st.gy)?;
                }
                for j in 0..n {
                    st.xbar[3 * j] = st.fy[3 * j] + st.gy[2 * j];
                    st.xbar[3 * j + 1] = st.fy[3 * j + 1] + st.gy[2 * j + 1];
                    st.xbar[3 * j + 2] = st.fy[3 * j + 2];
                }
            }
            check_finite("propagated samples", &st.xbar)?;
            // PCE coefficients X̂ = A x̄.
            st.xhat.fill(0.0);
            for p in 0..st.p {
                let arow = &st.a[p * n..(p + 1) * n];
                let (mut s0, mut s1, mut s2) = (0.0, 0.0, 0.0);
                for (j, &apj) in arow.iter().enumerate() {
                    s0 += apj * st.xbar[3 * j];
                    s1 += apj * st.xbar[3 * j + 1];
                    s2 += apj * st.xbar[3 * j + 2];
                }
                st.xhat[3 * p] = s0;
                st.xhat[3 * p + 1] = s1;
                st.xhat[3 * p + 2] = s2;
            }
            for j in 0..n {
                for o in 0..3 {
                    st.xs[o * n + j] = st.xbar[3 * j + o];
                }
            }
            if gem {
                // Kernel matrix once per step.
                let smp = mmd::Samples {
                    n,
                    xs: &st.xs,
                    a: &st.a[..n],
                    x_ref: self.x_ref,
                    h2,
                };
                st.mmd = mmd::kernel(smp, &mut st.kmat, &mut st.kref);
            }
        }
        self.assemble_values(v);
        Ok(())
    }

    fn assemble_values(&mut self, v: &[f64]) {
        let gem = self.cfg.kind == SampleKind::Gem;
        let eq = self.eq();
        let wf = self.frob_weight();
        let m = self.rows_per_step;
        let sl = self.slack_off();
        let (kx, ku, dl2) = (
            self.cfg.kappa_x,
            self.cfg.kappa_u,
            self.cfg.sigma_smoothing.powi(2),
        );
        let mut f = 0.0;
        // Terms on the step-0 input.
        f += quad3(&self.cfg.r, &v[0..3], &self.u_trim, None);
        if !gem {
            f += quad3(&self.cfg.q, &self.x0, &self.x_ref, None);
        }
        for s in 0..self.horizon {
            let st = &self.stages[s];
            if gem {
                f += st.mmd;
            } else if s == self.horizon - 1 {
                let (mean, cov) = pce_moments(&st.xhat, st.p);
                f += quad3(&self.cfg.q_t, &mean, &self.x_ref, None)
                    + trace_prod(&self.cfg.q_t, &cov);
            }
        }
        for i in 1..self.horizon {
            let o = 3 + NB * (i - 1);
            let blk = &v[o..o + NB];
            let r0 = (i - 1) * m;
            let st = &self.stages[i - 1];
            let (mean, cmat) = pce_moments(&st.xhat, st.p);
            let llt = gram_l(&blk[LO..LO + 6]);
            let step = &mut self.steps[i - 1];
            step.c = cmat;
            for k in 0..9 {
                step.e[k] = cmat[k] - llt[k];
            }
            for a in 0..3 {
                self.g_val[r0 + a] = mean[a] - blk[XM + a];
            }
            let mut row = r0 + 3;
            if eq {
                for (t, &(a, b)) in TRI.iter().enumerate() {
                    self.g_val[row + t] = step.e[3 * a + b];
                }
                row += 6;
            } else {
                f += wf * step.e.iter().map(|x| x * x).sum::<f64>();
            }
            for r in 0..3 {
                let sig = (row_norm2_l(&blk[LO..LO + 6], r) + dl2).sqrt();
                let tau = (blk[KO + 3 * r..KO + 3 * r + 3]
                    .iter()
                    .map(|x| x * x)
                    .sum::<f64>()
                    + dl2)
                    .sqrt();
                let (xr, ur) = (blk[XM + r], blk[UO + r]);
                self.g_val[row + r] = xr + kx * sig - v[sl + r];
                self.g_val[row + 3 + r] = -xr + kx * sig - v[sl + r];
                self.g_val[row + 6 + r] = ur + ku * tau - v[sl + 3 + r];
                self.g_val[row + 9 + r] = -ur + ku * tau - v[sl + 3 + r];
            }
            f += quad3(&self.cfg.r, &blk[UO..UO + 3], &self.u_trim, None);
            if !gem {
                f += quad3(&self.cfg.q, &blk[XM..XM + 3], &self.x_ref, None);
                f += trace_prod(&self.cfg.q, &llt);
                f += trace_prod(&self.cfg.r, &gram_k(&blk[KO..KO + 9]));
            }
        }
        f += self.cfg.rho * v[sl..sl + NS].iter().sum::<f64>();
        self.f_val = f;
    }

    /// Sample Jacobians, objective gradient and constraint Jacobian (needs `forward(v, true)`).
    fn first_order(&mut self, v: &[f64]) {
        let gem = self.cfg.kind == SampleKind::Gem;
        let pc = !gem;
        let eq = self.eq();
        let wf = self.frob_weight();
        let nh = self.horizon;
        let n_w = self.n_w;
        let gin = self.gin;
        let h2 = self.cfg.bandwidth * self.cfg.bandwidth;
        let m = self.rows_per_step;
        let sl = self.slack_off();
        self.grad_val.fill(0.0);
        self.jloc.fill(0.0);
        for s in 0..nh {
            let st = &mut self.stages[s];
            let (n, p, nb) = (st.n, st.p, st.nb);
            // D_j = ∂x̄_j/∂(x, u): f̂ Jacobian plus the decoder's x₀₁ columns.
            st.d.copy_from_slice(&st.fj);
            if s > 0 {
                for j in 0..n {
                    for o in 0..2 {
                        for c in 0..2 {
                            st.d[18 * j + 6 * o + c] += st.gj[2 * gin * j + gin * o + n_w + c];
                        }
                    }
                }
                // 𝒥 is component-major: row (o n + j) holds ∂x̄_{j,o}/∂(block) = D_j[o, r_k] ζ_j[c_k].
                for j in 0..n {
                    let zt = &st.zeta[4 * j..4 * j + 4];
                    for o in 0..3 {
                        let drow = &st.d[18 * j + 6 * o..18 * j + 6 * o + 6];
                        let jrow = &mut st.jcal[(o * n + j) * NB..(o * n + j + 1) * NB];
                        for (k, &(r, c)) in ENTRY.iter().enumerate() {
                            jrow[k] = drow[r] * zt[c];
                        }
                    }
                }
            } else {
                for o in 0..3 {
                    for j in 0..n {
                        for k in 0..3 {
                            st.jcal[(o * n + j) * 3 + k] = st.d[6 * o + 3 + k];
                        }
                    }
                }
            }
            let need_z = s + 1 < nh || (pc && s == nh - 1);
            if need_z {
                // Z is component-major too: rows (o p + q) = A[q, :] 𝒥_o. Contiguous
                // destinations on purpose: with a row-strided destination faer 0.24's small
                // GEMM path (nano-gemm, masked AVX stores) wrote past the end of the slice.
                for o in 0..3 {
                    gemm(
                        &mut st.z[o * p * nb..(o + 1) * p * nb],
                        p,
                        nb,
                        n,
                        false,
                        1.0,
                        &st.a,
                        false,
                        &st.jcal[o * n * nb..(o + 1) * n * nb],
                        false,
                    );
                }
            }
            // Objective adjoint on x̄: Λ_f = Aᵀ Ψ_f + ∂MMD/∂x̄.
            st.psi.fill(0.0);
            if pc && s == nh - 1 {
                let (mean, _) = pce_moments(&st.xhat, p);
                let mut g0 = [0.0; 3];
                quad3(&self.cfg.q_t, &mean, &self.x_ref, Some(&mut g0));
                st.psi[..3].copy_from_slice(&g0);
                add_rows_times_sym(&mut st.psi, &st.xhat, p, &scale9(&self.cfg.q_t, 2.0));
            }
            if !eq && s + 1 < nh {
                let sf = scale9(&self.steps[s].e, 4.0 * wf);
                add_rows_times_sym(&mut st.psi, &st.xhat, p, &sf);
            }
            adjoint_from_psi(&mut st.lam, &st.a, &st.psi, n, p);
            if gem {
                let smp = mmd::Samples {
                    n,
                    xs: &st.xs,
                    a: &st.a[..n],
                    x_ref: self.x_ref,
                    h2,
                };
                mmd::gradient(smp, &st.kmat, &st.kref, &mut st.dmmd);
                for (l, d) in st.lam.iter_mut().zip(&st.dmmd) {
                    *l += d;
                }
            }
            let bo = if s == 0 { 0 } else { 3 + NB * (s - 1) };
            gemv_t(
                &mut self.grad_val[bo..bo + nb],
                &st.jcal,
                3 * n,
                nb,
                &st.lam,
                1.0,
            );

            // Jacobian rows of step s+1 with respect to block s.
            if s + 1 < nh {
                let i = s + 1;
                let ncl = nb + NB + NS;
                let goff = self.jgrp_off[i - 1];
                let loc = &mut self.jloc[goff..goff + m * ncl];
                for a in 0..3 {
                    loc[a * ncl..a * ncl + nb].copy_from_slice(&st.z[a * p * nb..(a * p + 1) * nb]);
                }
                // ∂C_ab = Σ_{p≥1} X̃_pb Z_p[a] + X̃_pa Z_p[b].
                let step = &mut self.steps[s];
                let mut t3 = [0.0f64; 9 * NB];
                for pp in 1..p {
                    for a in 0..3 {
                        let zr = &st.z[(a * p + pp) * nb..(a * p + pp + 1) * nb];
                        for b in 0..3 {
                            let x = st.xhat[3 * pp + b];
                            let tr = &mut t3[(3 * a + b) * nb..(3 * a + b + 1) * nb];
                            for (t, zv) in tr.iter_mut().zip(zr) {
                                *t += x * zv;
                            }
                        }
                    }
                }
                for (t, &(a, b)) in TRI.iter().enumerate() {
                    for k in 0..nb {
                        step.jc[t * nb + k] = t3[(3 * a + b) * nb + k] + t3[(3 * b + a) * nb + k];
                    }
                }
                if eq {
                    for t in 0..6 {
                        loc[(3 + t) * ncl..(3 + t) * ncl + nb]
                            .copy_from_slice(&step.jc[t * nb..(t + 1) * nb]);
                    }
                }
            }
        }

        // Direct terms: inputs, moments of the blocks, chance constraints, slacks.
        let (kx, ku, dl2) = (
            self.cfg.kappa_x,
            self.cfg.kappa_u,
            self.cfg.sigma_smoothing.powi(2),
        );
        quad3(
            &self.cfg.r,
            &v[0..3],
            &self.u_trim,
            Some(&mut self.grad_val[0..3]),
        );
        for i in 1..nh {
            let o = 3 + NB * (i - 1);
            let blk = &v[o..o + NB];
            let l6 = &blk[LO..LO + 6];
            let nbp = self.stages[i - 1].nb;
            let ncl = nbp + NB + NS;
            let goff = self.jgrp_off[i - 1];
            let loc = &mut self.jloc[goff..goff + m * ncl];
            let step = &mut self.steps[i - 1];
            step.jl = jac_llt(l6);
            for a in 0..3 {
                loc[a * ncl + nbp + XM + a] = -1.0;
            }
            let mut row = 3;
            if eq {
                for t in 0..6 {
                    for e in 0..6 {
                        loc[(3 + t) * ncl + nbp + LO + e] = -step.jl[6 * t + e];
                    }
                }
                row += 6;
            } else {
                // ∂/∂L of w‖C − LLᵀ‖² = −4w E L.
                let el = sym_times_l(&scale9(&step.e, -4.0 * wf), l6);
                for e in 0..6 {
                    self.grad_val[o + LO + e] += el[e];
                }
            }
            for r in 0..3 {
                let sig = (row_norm2_l(l6, r) + dl2).sqrt();
                let kr = &blk[KO + 3 * r..KO + 3 * r + 3];
                let tau = (kr.iter().map(|x| x * x).sum::<f64>() + dl2).sqrt();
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
            let g = &mut self.grad_val[o..o + NB];
            quad3(
                &self.cfg.r,
                &blk[UO..UO + 3],
                &self.u_trim,
                Some(&mut g[UO..UO + 3]),
            );
            if pc {
                quad3(
                    &self.cfg.q,
                    &blk[XM..XM + 3],
                    &self.x_ref,
                    Some(&mut g[XM..XM + 3]),
                );
                let ql = sym_times_l(&scale9(&self.cfg.q, 2.0), l6);
                for e in 0..6 {
                    g[LO + e] += ql[e];
                }
                let rk = sym_times_full(&scale9(&self.cfg.r, 2.0), &blk[KO..KO + 9]);
                for e in 0..9 {
                    g[KO + e] += rk[e];
                }
            }
        }
        for k in 0..NS {
            self.grad_val[sl + k] = self.cfg.rho;
        }
        for (val, &src) in self.jac_val.iter_mut().zip(&self.jac_src) {
            *val = self.jloc[src];
        }
    }

    /// Lagrangian Hessian into `hloc` (needs `first_order` at v).
    fn second_order(&mut self, v: &[f64], sigma: f64, lambda: &[f64]) -> Result<()> {
        let gem = self.cfg.kind == SampleKind::Gem;
        let pc = !gem;
        let eq = self.eq();
        let wf = self.frob_weight();
        let nh = self.horizon;
        let n_w = self.n_w;
        let gin = self.gin;
        let m = self.rows_per_step;
        let h2 = self.cfg.bandwidth * self.cfg.bandwidth;
        self.hloc.fill(0.0);
        for s in 0..nh {
            let st = &mut self.stages[s];
            let (n, p, nb) = (st.n, st.p, st.nb);
            let hoff = self.hdiag_off[s];
            // Adjoint on X̂ and the quadratic forms S_0 (row 0) and S (rows ≥ 1).
            st.psi.fill(0.0);
            let mut s0 = [0.0; 9];
            let mut srest = [0.0; 9];
            if s + 1 < nh {
                let r0 = s * m;
                st.psi[..3].copy_from_slice(&lambda[r0..r0 + 3]);
                if eq {
                    let sc = sym_from_tri_multipliers(&lambda[r0 + 3..r0 + 9]);
                    add9(&mut srest, &sc, 1.0);
                } else {
                    add9(&mut srest, &self.steps[s].e, 4.0 * wf * sigma);
                }
            }
            if pc && s == nh - 1 {
                let (mean, _) = pce_moments(&st.xhat, p);
                let mut g0 = [0.0; 3];
                quad3(&self.cfg.q_t, &mean, &self.x_ref, Some(&mut g0));
                for k in 0..3 {
                    st.psi[k] += sigma * g0[k];
                }
                add9(&mut s0, &self.cfg.q_t, 2.0 * sigma);
                add9(&mut srest, &self.cfg.q_t, 2.0 * sigma);
            }
            add_rows_times_sym(&mut st.psi, &st.xhat, p, &srest);
            adjoint_from_psi(&mut st.lam, &st.a, &st.psi, n, p);
            if gem {
                for (l, d) in st.lam.iter_mut().zip(&st.dmmd) {
                    *l += sigma * d;
                }
            }
            let hb = &mut self.hloc[hoff..hoff + nb * nb];
            // Model second order.
            if s == 0 {
                let mut ls = [0.0; 3];
                for o in 0..3 {
                    ls[o] = st.lam[o * n..(o + 1) * n].iter().sum();
                }
                self.fhat.hessian_contracted(&st.xin, 1, &ls, &mut st.hf)?;
                for k in 0..3 {
                    for k2 in 0..3 {
                        hb[3 * k + k2] += st.hf[6 * (3 + k) + 3 + k2];
                    }
                }
            } else {
                // The models take per-sample multipliers (sample-major).
                for j in 0..n {
                    for o in 0..3 {
                        st.lamf[3 * j + o] = st.lam[o * n + j];
                    }
                    st.lamg[2 * j] = st.lam[j];
                    st.lamg[2 * j + 1] = st.lam[n + j];
                }
                self.fhat
                    .hessian_contracted(&st.xin, n, &st.lamf, &mut st.hf)?;
                self.dec
                    .hessian_contracted(&st.din, n, &st.lamg, &mut st.hg)?;
                for j in 0..n {
                    let hgj = &st.hg[j * gin * gin..(j + 1) * gin * gin];
                    for a in 0..2 {
                        for b in 0..2 {
                            st.hf[36 * j + 6 * a + b] += hgj[gin * (n_w + a) + n_w + b];
                        }
                    }
                }
                // T[(r,r'),(c,c')] = Σ_j H_j[r,r'] ζ_jc ζ_jc'.
                gemm(
                    &mut st.tz, 36, 16, n, false, 1.0, &st.hf, true, &st.zz, false,
                );
                for (k, &(r, c)) in ENTRY.iter().enumerate() {
                    for (k2, &(r2, c2)) in ENTRY.iter().enumerate() {
                        hb[NB * k + k2] += st.tz[16 * (6 * r + r2) + 4 * c + c2];
                    }
                }
            }
            // Σ_p Z_pᵀ S_p Z_p.
            let need_z = s + 1 < nh || (pc && s == nh - 1);
            if need_z && (srest.iter().any(|&x| x != 0.0) || s0.iter().any(|&x| x != 0.0)) {
                for pp in 0..p {
                    let sm = if pp == 0 { &s0 } else { &srest };
                    for a in 0..3 {
                        let dst = &mut st.sz[(a * p + pp) * nb..(a * p + pp + 1) * nb];
                        let (z0, z1, z2) = (pp * nb, (p + pp) * nb, (2 * p + pp) * nb);
                        for k in 0..nb {
                            dst[k] = sm[3 * a] * st.z[z0 + k]
                                + sm[3 * a + 1] * st.z[z1 + k]
                                + sm[3 * a + 2] * st.z[z2 + k];
                        }
                    }
                }
                gemm(hb, nb, nb, 3 * p, true, 1.0, &st.z, true, &st.sz, false);
            }
            // MMD: σ 𝒥ᵀ W 𝒥.
            if gem && sigma != 0.0 {
                let smp = mmd::Samples {
                    n,
                    xs: &st.xs,
                    a: &st.a[..n],
                    x_ref: self.x_ref,
                    h2,
                };
                mmd::hessian(smp, &st.kmat, &st.kref, sigma, &mut st.wm);
                gemm(
                    &mut st.wj,
                    3 * n,
                    nb,
                    3 * n,
                    false,
                    1.0,
                    &st.wm,
                    false,
                    &st.jcal,
                    false,
                );
                gemm(hb, nb, nb, 3 * n, true, 1.0, &st.jcal, true, &st.wj, false);
            }
            // Gauss–Newton part of the Frobenius penalty of step s+1.
            if !eq && s + 1 < nh && sigma != 0.0 {
                let step = &self.steps[s];
                let i = s + 1;
                for (t, &(a, b)) in TRI.iter().enumerate() {
                    let gam = sigma * wf * if a == b { 2.0 } else { 4.0 };
                    let jc = &step.jc[t * nb..(t + 1) * nb];
                    for k in 0..nb {
                        for k2 in 0..nb {
                            hb[nb * k + k2] += gam * jc[k] * jc[k2];
                        }
                    }
                }
                let hb1_off = self.hdiag_off[i];
                let cross_off = self.hcross_off[i - 1];
                for (t, &(a, b)) in TRI.iter().enumerate() {
                    let gam = sigma * wf * if a == b { 2.0 } else { 4.0 };
                    let jl = &step.jl[6 * t..6 * t + 6];
                    let jc = &step.jc[t * nb..(t + 1) * nb];
                    for e in 0..6 {
                        for e2 in 0..6 {
                            self.hloc[hb1_off + NB * (LO + e) + LO + e2] += gam * jl[e] * jl[e2];
                        }
                        for k in 0..nb {
                            self.hloc[cross_off + nb * (LO + e) + k] -= gam * jl[e] * jc[k];
                        }
                    }
                }
            }
        }
        // Direct terms.
        let (kx, ku, dl) = (self.cfg.kappa_x, self.cfg.kappa_u, self.cfg.sigma_smoothing);
        for (h, r) in self.hloc[..9].iter_mut().zip(&self.cfg.r) {
            *h += 2.0 * sigma * r;
        }
        for i in 1..nh {
            let o = 3 + NB * (i - 1);
            let blk = &v[o..o + NB];
            let l6 = &blk[LO..LO + 6];
            let hoff = self.hdiag_off[i];
            let hb = &mut self.hloc[hoff..hoff + NB * NB];
            let r0 = (i - 1) * m;
            let row = r0 + if eq { 9 } else { 3 };
            for r in 0..3 {
                let nu_x = kx * (lambda[row + r] + lambda[row + 3 + r]);
                let nu_u = ku * (lambda[row + 6 + r] + lambda[row + 9 + r]);
                // ∇² sqrt(‖ℓ‖² + δ²) = I/σ − ℓℓᵀ/σ³.
                let sig = (row_norm2_l(l6, r) + dl * dl).sqrt();
                norm_hessian(hb, blk, lidx(r, 0), r + 1, sig, nu_x);
                let kr = &blk[KO + 3 * r..KO + 3 * r + 3];
                let tau = (kr.iter().map(|x| x * x).sum::<f64>() + dl * dl).sqrt();
                norm_hessian(hb, blk, KO + 3 * r, 3, tau, nu_u);
            }
            // Gram terms ½ tr(S LLᵀ): Hessian δ_cc' S_ab on (L_ac, L_bc').
            let mut sl = [0.0; 9];
            if eq {
                add9(
                    &mut sl,
                    &sym_from_tri_multipliers(&lambda[r0 + 3..r0 + 9]),
                    -1.0,
                );
            } else {
                add9(&mut sl, &self.steps[i - 1].e, -4.0 * wf * sigma);
            }
            if pc {
                add9(&mut sl, &self.cfg.q, 2.0 * sigma);
            }
            for a in 0..3 {
                for b in 0..3 {
                    for c in 0..=a.min(b) {
                        hb[NB * lidx(a, c) + lidx(b, c)] += sl[3 * a + b];
                    }
                }
            }
            for a in 0..3 {
                for b in 0..3 {
                    let rab = 2.0 * sigma * self.cfg.r[3 * a + b];
                    hb[NB * (UO + a) + UO + b] += rab;
                    if pc {
                        hb[NB * (XM + a) + XM + b] += 2.0 * sigma * self.cfg.q[3 * a + b];
                        for c in 0..3 {
                            hb[NB * (KO + 3 * a + c) + KO + 3 * b + c] += rab;
                        }
                    }
                }
            }
        }
        Ok(())
    }

    fn ensure_derivs(&mut self, v: &[f64]) -> Result<()> {
        if !self.cached(v, Level::Derivs) {
            self.level = Level::None;
            self.forward(v, true)?;
            self.first_order(v);
            self.cache_v.copy_from_slice(v);
            self.level = Level::Derivs;
        }
        Ok(())
    }

    fn check_multipliers(&self, sigma: f64, lambda: &[f64]) -> Result<()> {
        check_len("lambda", lambda.len(), self.n_g)?;
        check_finite("lambda", lambda)?;
        check_finite("sigma", &[sigma])
    }

    fn gather_hess(&self, hess: &mut [f64]) {
        for (h, &src) in hess.iter_mut().zip(&self.hess_src) {
            *h = self.hloc[src];
        }
    }
}

impl Nlp for SampleOcp {
    fn n_vars(&self) -> usize {
        self.n_v
    }

    fn n_cons(&self) -> usize {
        self.n_g
    }

    fn bounds(&self) -> Bounds {
        let inf = f64::INFINITY;
        let b = &self.cfg.boxes;
        let mut lbx = vec![-inf; self.n_v];
        let mut ubx = vec![inf; self.n_v];
        lbx[..3].copy_from_slice(&b.u_lo);
        ubx[..3].copy_from_slice(&b.u_hi);
        for i in 1..self.horizon {
            let o = self.block_off(i);
            for a in 0..3 {
                lbx[o + lidx(a, a)] = 0.0;
            }
        }
        let sl = self.slack_off();
        for k in 0..NS {
            lbx[sl + k] = 0.0;
        }
        let mut lbg = vec![-inf; self.n_g];
        let mut ubg = vec![inf; self.n_g];
        let m = self.rows_per_step;
        let neq = if self.eq() { 9 } else { 3 };
        for i in 1..self.horizon {
            let r0 = (i - 1) * m;
            for k in 0..neq {
                lbg[r0 + k] = 0.0;
                ubg[r0 + k] = 0.0;
            }
            let row = r0 + neq;
            for r in 0..3 {
                ubg[row + r] = b.x_hi[r];
                ubg[row + 3 + r] = -b.x_lo[r];
                ubg[row + 6 + r] = b.u_hi[r];
                ubg[row + 9 + r] = -b.u_lo[r];
            }
        }
        Bounds { lbx, ubx, lbg, ubg }
    }

    fn jac_sparsity(&self) -> &Sparsity {
        &self.jac_sp
    }

    fn hess_sparsity(&self) -> &Sparsity {
        &self.hess_sp
    }

    fn var_layout(&self) -> Vec<Slice> {
        let mut out = vec![("u_0".to_string(), 0, 3)];
        for i in 1..self.horizon {
            let o = self.block_off(i);
            out.push((format!("xbar_{i}"), o + XM, 3));
            out.push((format!("L_{i}"), o + LO, 6));
            out.push((format!("K_{i}"), o + KO, 9));
            out.push((format!("u_{i}"), o + UO, 3));
        }
        out.push(("s".to_string(), self.slack_off(), NS));
        out
    }

    fn con_layout(&self) -> Vec<Slice> {
        let mut out = Vec::new();
        let m = self.rows_per_step;
        for i in 1..self.horizon {
            let mut r = (i - 1) * m;
            out.push((format!("mean_{i}"), r, 3));
            r += 3;
            if self.eq() {
                out.push((format!("cov_{i}"), r, 6));
                r += 6;
            }
            for name in ["x_hi", "x_lo", "u_hi", "u_lo"] {
                out.push((format!("{name}_{i}"), r, 3));
                r += 3;
            }
        }
        out
    }

    fn eval_f_g(&mut self, v: &[f64], g: &mut [f64]) -> Result<f64> {
        check_len("g", g.len(), self.n_g)?;
        self.ensure_values(v)?;
        g.copy_from_slice(&self.g_val);
        Ok(self.f_val)
    }

    fn eval_grad_jac(&mut self, v: &[f64], grad: &mut [f64], jac: &mut [f64]) -> Result<()> {
        self.check_v(v)?;
        check_len("grad", grad.len(), self.n_v)?;
        check_len("jac", jac.len(), self.jac_sp.nnz())?;
        self.ensure_derivs(v)?;
        grad.copy_from_slice(&self.grad_val);
        jac.copy_from_slice(&self.jac_val);
        Ok(())
    }

    fn eval_hess(&mut self, v: &[f64], sigma: f64, lambda: &[f64], hess: &mut [f64]) -> Result<()> {
        self.check_v(v)?;
        self.check_multipliers(sigma, lambda)?;
        check_len("hess", hess.len(), self.hess_sp.nnz())?;
        self.ensure_derivs(v)?;
        self.second_order(v, sigma, lambda)?;
        self.gather_hess(hess);
        Ok(())
    }

    fn eval_all(
        &mut self,
        v: &[f64],
        sigma: f64,
        lambda: &[f64],
        out: &mut Evaluation,
    ) -> Result<()> {
        self.check_v(v)?;
        self.check_multipliers(sigma, lambda)?;
        check_len("out.g", out.g.len(), self.n_g)?;
        check_len("out.grad", out.grad.len(), self.n_v)?;
        check_len("out.jac", out.jac.len(), self.jac_sp.nnz())?;
        check_len("out.hess", out.hess.len(), self.hess_sp.nnz())?;
        self.ensure_derivs(v)?;
        self.second_order(v, sigma, lambda)?;
        out.f = self.f_val;
        out.g.copy_from_slice(&self.g_val);
        out.grad.copy_from_slice(&self.grad_val);
        out.jac.copy_from_slice(&self.jac_val);
        self.gather_hess(&mut out.hess);
        Ok(())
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

/// Mean X̂[0] and covariance X̃ᵀX̃ (full 3×3) of PCE coefficients X̂ (p × 3).
fn pce_moments(xhat: &[f64], p: usize) -> ([f64; 3], [f64; 9]) {
    let mean = [xhat[0], xhat[1], xhat[2]];
    let mut c = [0.0; 9];
    for pp in 1..p {
        let x = &xhat[3 * pp..3 * pp + 3];
        for a in 0..3 {
            for b in 0..3 {
                c[3 * a + b] += x[a] * x[b];
            }
        }
    }
    (mean, c)
}

/// `Σ_ab M_ab N_ab` = tr(M N) for symmetric M, N.
fn trace_prod(m: &[f64; 9], n: &[f64; 9]) -> f64 {
    m.iter().zip(n).map(|(a, b)| a * b).sum()
}

/// L Lᵀ (full 3×3) from the 6 lower-triangle entries.
fn gram_l(l6: &[f64]) -> [f64; 9] {
    let l = unpack_l(l6);
    let mut g = [0.0; 9];
    for a in 0..3 {
        for b in 0..3 {
            g[3 * a + b] = (0..3).map(|c| l[3 * a + c] * l[3 * b + c]).sum();
        }
    }
    g
}

/// K Kᵀ (full 3×3) from a row-major 3×3 K.
fn gram_k(k9: &[f64]) -> [f64; 9] {
    let mut g = [0.0; 9];
    for a in 0..3 {
        for b in 0..3 {
            g[3 * a + b] = (0..3).map(|c| k9[3 * a + c] * k9[3 * b + c]).sum();
        }
    }
    g
}

fn unpack_l(l6: &[f64]) -> [f64; 9] {
    [l6[0], 0.0, 0.0, l6[1], l6[2], 0.0, l6[3], l6[4], l6[5]]
}

/// ‖row r of L‖².
fn row_norm2_l(l6: &[f64], r: usize) -> f64 {
    (0..=r).map(|c| l6[r * (r + 1) / 2 + c].powi(2)).sum()
}

/// (S L) restricted to the lower triangle, 6 entries: the gradient of ½ tr(S LLᵀ).
fn sym_times_l(s: &[f64; 9], l6: &[f64]) -> [f64; 6] {
    let l = unpack_l(l6);
    let mut out = [0.0; 6];
    for (t, &(a, c)) in TRI.iter().enumerate() {
        out[t] = (0..3).map(|b| s[3 * a + b] * l[3 * b + c]).sum();
    }
    out
}

/// S K (3×3 row-major).
fn sym_times_full(s: &[f64; 9], k9: &[f64]) -> [f64; 9] {
    let mut out = [0.0; 9];
    for a in 0..3 {
        for c in 0..3 {
            out[3 * a + c] = (0..3).map(|b| s[3 * a + b] * k9[3 * b + c]).sum();
        }
    }
    out
}

/// ∂(LLᵀ)_t/∂L_e for the 6 lower-triangle pairs t and entries e.
fn jac_llt(l6: &[f64]) -> [f64; 36] {
    let mut j = [0.0; 36];
    for (t, &(a, b)) in TRI.iter().enumerate() {
        for c in 0..=b {
            j[6 * t + lidx(a, c) - LO] += l6[lidx(b, c) - LO];
            j[6 * t + lidx(b, c) - LO] += l6[lidx(a, c) - LO];
        }
    }
    j
}

fn scale9(m: &[f64; 9], s: f64) -> [f64; 9] {
    m.map(|x| s * x)
}

fn add9(dst: &mut [f64; 9], m: &[f64; 9], s: f64) {
    for (d, x) in dst.iter_mut().zip(m) {
        *d += s * x;
    }
}

/// ψ_p += X̂_p S for rows p ≥ 1.
fn add_rows_times_sym(psi: &mut [f64], xhat: &[f64], p: usize, s: &[f64; 9]) {
    for pp in 1..p {
        let x = [xhat[3 * pp], xhat[3 * pp + 1], xhat[3 * pp + 2]];
        for b in 0..3 {
            psi[3 * pp + b] += x[0] * s[b] + x[1] * s[3 + b] + x[2] * s[6 + b];
        }
    }
}

/// Sample adjoint `Λ = Aᵀ Ψ`, component-major (3 × n), from the PCE adjoint Ψ (p × 3).
fn adjoint_from_psi(lam: &mut [f64], a: &[f64], psi: &[f64], n: usize, p: usize) {
    lam.fill(0.0);
    for pp in 0..p {
        let arow = &a[pp * n..(pp + 1) * n];
        for o in 0..3 {
            let ps = psi[3 * pp + o];
            if ps != 0.0 {
                for (l, &x) in lam[o * n..(o + 1) * n].iter_mut().zip(arow) {
                    *l += x * ps;
                }
            }
        }
    }
}
