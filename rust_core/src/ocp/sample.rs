//! GEM-SMPC and PC-SMPC: the sample-based NLP (layout and formulas in [`super`]).
//!
//! This file holds the settings, the sample sets and [`SampleOcp`], which runs the passes
//! (values, first order, second order) over the stages and steps and calls the concepts in
//! the submodules, in a fixed order (the order of the floating-point sums is part of the
//! results):
//!
//! - `layout`: where everything sits in v, g and the local derivative buffers;
//! - `propagation`: the samples through f̂ and the decoder, their Jacobians, and the
//!   mapping of adjoints on the PCE coefficients back to the decision blocks;
//! - `saturation`: the smooth saturation of the sample inputs to the input box (optional);
//! - `gem`: the MMD objective; `pc`: the expected quadratic cost; `inputs`: the input terms
//!   through the saturated sample inputs (with a saturation);
//! - `moments`: the mean and covariance matching; `chance`: the Cantelli constraints
//!   and their slacks;
//! - `tri`: the small dense algebra of L, LLᵀ and the PCE moments.
//!
//! The input cost `(ũ_i − u_trim)ᵀR(·)` (without a saturation) and the slack penalty ρ Σ s are
//! shared by both objectives and written here.

/// `by_size!(blk, |b| call)`: `call` with `b` bound to `Blk::SMALL` when `blk` is the
/// small block (n_x = n_u = 3), else to `blk` itself. The hot loops behind `call` are
/// `#[inline(always)]`, so they are compiled twice: with constant bounds at the engine's
/// size, and for any size.
macro_rules! by_size {
    ($blk:expr, |$b:ident| $call:expr) => {{
        let blk: $crate::ocp::sample::layout::Blk = $blk;
        if blk.is_small() {
            let $b = $crate::ocp::sample::layout::Blk::SMALL;
            $call
        } else {
            let $b = blk;
            $call
        }
    }};
}

mod chance;
mod gem;
mod inputs;
mod lanes;
mod layout;
mod moments;
mod pc;
mod propagation;
pub(crate) mod saturation;
mod tri;

use std::sync::Arc;

use super::eval::{check_v, ensure, EvalState, Level, Parameters, Problem};
use super::kernel::{KernelSpec, MmdKernel, DEFAULT_KERNEL_SMOOTHING};
use super::linalg::quad;
use super::{
    check_common, check_nonneg, check_prediction_model, identity, paper_kappa, Bounds, Boxes, Dims,
    Slice, DEFAULT_Q, DEFAULT_R, DEFAULT_RHO,
};
use crate::error::check_finite;
use crate::model::BatchModel;
use crate::{Error, Result};
use gem::Kernel;
use lanes::Lanes;
use layout::Group;
use layout::Layout;
use moments::Step;
use propagation::{ModelCall, Models, Stage};
use saturation::Saturation;
use tri::{add_gram_l_hessian, add_rows_times_sym, pce_moments};

/// Default bandwidth h of the MMD kernel (normalised units; its meaning per kernel in
/// [`super::kernel`]).
pub const DEFAULT_BANDWIDTH: f64 = 2.5;

/// Default smoothing δ of the standard deviations in the chance constraints.
pub const DEFAULT_SIGMA_SMOOTHING: f64 = 1e-6;

/// Default weight w_F of [`CovarianceMode::Frobenius`] (the constructors of the bindings
/// use it; [`SampleOcpConfig::new`] picks [`CovarianceMode::Equality`]).
pub const DEFAULT_FROBENIUS_WEIGHT: f64 = 1e2;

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

/// How the MMD's pair term `E k(x, x')` (x, x' independent) is estimated from the weighted
/// samples of a step (GEM only; formulas in the module docs of [`super`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PairTerm {
    /// The paper's singleton form `Σ_j a_j (1/(n−1)) Σ_{z≠j} k(x_j, x_z)`: the uniform
    /// average over the other samples, weighted by a (the U-statistic for a = 1/n).
    Paper,
    /// The product rule `Σ_j Σ_z a_j a_z k(x_j, x_z)` (diagonal included): the expectation
    /// weights applied to the product measure, the consistent term for a cubature rule; with
    /// a ≥ 0 the MMD² estimate is a squared norm, never negative.
    Product,
}

/// Settings of a [`SampleOcp`]. All matrices are row-major and symmetric: Q, Q_T
/// n_x × n_x, R n_u × n_u.
#[derive(Clone, Debug, PartialEq)]
pub struct SampleOcpConfig {
    /// The plant's dimensions (states, inputs, residual states).
    pub dims: Dims,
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
    /// Bandwidth h of the MMD kernel (normalised units): the Gaussian's and the Laplacian's
    /// length scale; for the energy kernel the scale of the objective, `MMD² = energy
    /// distance / h` ([`super::kernel`]).
    pub bandwidth: f64,
    /// The MMD kernel (GEM only; [`MmdKernel::Gaussian`], the paper's, by default).
    pub kernel: MmdKernel,
    /// Smoothing ε > 0 of the energy and Laplacian kernels as a fraction of h: the distance
    /// is `sqrt(‖x − y‖² + δ²)` with `δ = ε h` (normalised units), so that the exact Hessian
    /// exists where two samples (or a sample and x_ref) meet. Unused by the Gaussian.
    pub kernel_smoothing: f64,
    /// δ in `σ_r = sqrt(‖L_r‖² + δ²)`.
    pub sigma_smoothing: f64,
    /// State weight Q (PC only; n_x × n_x).
    pub q: Vec<f64>,
    /// Input weight R (both kinds; n_u × n_u).
    pub r: Vec<f64>,
    /// Terminal weight Q_T (PC only; n_x × n_x).
    pub q_t: Vec<f64>,
    /// The MMD's pair term (GEM only).
    pub pair_term: PairTerm,
    /// ε ≥ 0 added to the diagonal of the matched covariance, `X̃ᵀX̃ + εI = LLᵀ` (normalised
    /// variance). Why: a state without a residual (the engine's DPmax) has at step 1 an
    /// exactly singular covariance under an estimator whose rows p ≥ 1 annihilate constants
    /// (the cubature's), which pins its row of L₁ at zero, where the constraint's gradient
    /// vanishes (LICQ fails); ε > 0 keeps L₁ regular. 0 in the paper's formulation.
    pub jitter: f64,
    /// Smooth saturation of the sample inputs of steps ≥ 1 to the input box: the transition
    /// half-width δ_r of each input (n_u; normalised units, `0 < 2δ_r ≤ u_hi,r − u_lo,r`,
    /// finite box), or None (the paper: unsaturated sample inputs). With a saturation the
    /// input terms of the objective are taken through the saturated samples (module `inputs`).
    pub saturation: Option<Vec<f64>>,
}

impl SampleOcpConfig {
    /// The paper's formulation for the engine ([`Dims::engine`]): [`SampleOcpConfig::with_dims`]
    /// with Q = Q_T = [`DEFAULT_Q`], R = [`DEFAULT_R`].
    pub fn new(kind: SampleKind, boxes: Boxes) -> Self {
        let mut cfg = Self::with_dims(kind, Dims::engine(), boxes);
        cfg.q = DEFAULT_Q.to_vec();
        cfg.r = DEFAULT_R.to_vec();
        cfg.q_t = DEFAULT_Q.to_vec();
        cfg
    }

    /// Defaults for any dimensions: equality covariance, κ_x = κ_u = [`paper_kappa`]
    /// (ε = 0.95, κ ≈ 0.229), ρ = [`DEFAULT_RHO`], h = [`DEFAULT_BANDWIDTH`],
    /// δ = [`DEFAULT_SIGMA_SMOOTHING`], Q = Q_T = I, R = I, [`PairTerm::Paper`], the Gaussian
    /// kernel (ε = [`DEFAULT_KERNEL_SMOOTHING`] for the others), no input saturation, no
    /// covariance jitter.
    pub fn with_dims(kind: SampleKind, dims: Dims, boxes: Boxes) -> Self {
        let (nx, nu) = (dims.nx(), dims.nu());
        SampleOcpConfig {
            dims,
            kind,
            covariance: CovarianceMode::Equality,
            boxes,
            kappa_x: paper_kappa(),
            kappa_u: paper_kappa(),
            rho: DEFAULT_RHO,
            bandwidth: DEFAULT_BANDWIDTH,
            kernel: MmdKernel::Gaussian,
            kernel_smoothing: DEFAULT_KERNEL_SMOOTHING,
            sigma_smoothing: DEFAULT_SIGMA_SMOOTHING,
            q: identity(nx),
            r: identity(nu),
            q_t: identity(nx),
            pair_term: PairTerm::Paper,
            saturation: None,
            jitter: 0.0,
        }
    }

    /// The saturation of the sample inputs, if configured.
    fn input_saturation(&self) -> Result<Option<Saturation>> {
        self.saturation
            .as_ref()
            .map(|d| {
                Dims::check_len("saturation", d.len(), self.dims.nu(), "n_u")?;
                Saturation::new(&self.boxes.u_lo, &self.boxes.u_hi, d)
            })
            .transpose()
    }

    fn validate(&self) -> Result<()> {
        check_common(
            &self.dims,
            &self.boxes,
            self.rho,
            &self.q,
            &self.r,
            &self.q_t,
        )?;
        check_nonneg("kappa_x", self.kappa_x)?;
        check_nonneg("kappa_u", self.kappa_u)?;
        let pos = [
            ("bandwidth", self.bandwidth),
            ("kernel_smoothing", self.kernel_smoothing),
            ("sigma_smoothing", self.sigma_smoothing),
        ];
        for (name, x) in pos {
            if !(x.is_finite() && x > 0.0) {
                return Err(Error::InvalidArgument(format!(
                    "{name} must be finite and > 0, got {x}"
                )));
            }
        }
        check_nonneg("frobenius weight", self.frobenius_weight())?;
        check_nonneg("covariance jitter", self.jitter)?;
        self.input_saturation().map(|_| ())
    }

    /// The MMD kernel with its parameters: h = bandwidth, δ = ε h.
    fn kernel_spec(&self) -> KernelSpec {
        KernelSpec {
            kind: self.kernel,
            h: self.bandwidth,
            delta: self.kernel_smoothing * self.bandwidth,
        }
    }

    /// w_F of the Frobenius mode, 0 in equality mode (no penalty).
    fn frobenius_weight(&self) -> f64 {
        match self.covariance {
            CovarianceMode::Equality => 0.0,
            CovarianceMode::Frobenius { weight } => weight,
        }
    }
}

/// One set of fixed draws and its PCE projection matrix.
#[derive(Clone, Debug, PartialEq)]
pub struct SampleSet {
    /// Draws, (n_draws, dim) row-major: at step 0 `w` (dim = n_w), at steps i ≥ 1 `(ξ, w)`
    /// (dim = n_x + n_w).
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

/// The GEM-SMPC / PC-SMPC NLP. See the [module docs](super) for the layout.
///
/// ```no_run
/// # use std::sync::Arc;
/// # use gemsmpc_core::ocp::*;
/// # fn f(fhat: Arc<dyn gemsmpc_core::model::BatchModel>, dec: Arc<dyn gemsmpc_core::model::BatchModel>, sets: SampleSets) -> gemsmpc_core::Result<()> {
/// let cfg = SampleOcpConfig::new(SampleKind::Gem, Boxes::unbounded(&Dims::engine()));
/// let mut ocp = SampleOcp::new(cfg, fhat, dec, sets)?;
/// ocp.set_parameters(&[0.0; 3], &[0.0; 3], &[0.0; 3])?; // x₀, x_ref (n_x), u_trim (n_u)
/// let v = vec![0.1; ocp.n_vars()];
/// let mut out = Evaluation::new(&ocp);
/// ocp.eval_all(&v, 1.0, &vec![0.0; ocp.n_cons()], &mut out)?;
/// # Ok(()) }
/// ```
pub struct SampleOcp {
    cfg: SampleOcpConfig,
    /// Prediction model f̂: R^{n_x + n_u} → R^{n_x}.
    fhat: Arc<dyn BatchModel>,
    /// Decoder g: R^{n_w + n_r} → R^{n_r}.
    dec: Arc<dyn BatchModel>,
    /// Latent dimension n_w = decoder inputs − n_r (≥ 1), computed once in `new`.
    n_w: usize,
    params: Parameters,
    lay: Layout,
    /// Per stage s = 0..N−1: the propagation from step s to s+1.
    stages: Vec<Stage>,
    /// GEM only, per stage: the MMD's kernel data (empty for PC).
    kernels: Vec<Kernel>,
    /// Per constrained step i = 1..N−1 (index i−1): the moment-matching pieces.
    steps: Vec<Step>,
    /// The threads of the passes (the calling one unless [`SampleOcp::set_threads`] says
    /// otherwise).
    lanes: Lanes,
    out: EvalState,
}

/// What one stage's part of a pass reads and writes: disjoint from every other stage's, so
/// the stages of a pass can run on several threads.
struct StageWork<'a> {
    /// Stage index.
    s: usize,
    st: &'a mut Stage,
    /// GEM: the stage's MMD kernel data.
    kernel: Option<&'a mut Kernel>,
    /// The step s + 1 this stage's samples feed (none for the last stage).
    step: Option<&'a mut Step>,
    /// The pass's block of this stage: its gradient block (first order) or its diagonal
    /// Hessian block (second order); empty in the values pass.
    out: &'a mut [f64],
    /// First order: the Jacobian group of step s + 1.
    grp: Option<Group<'a>>,
}

/// One [`StageWork`] per stage, in stage order, with empty outputs.
fn stage_work<'a>(
    stages: &'a mut [Stage],
    kernels: &'a mut [Kernel],
    steps: &'a mut [Step],
) -> Vec<StageWork<'a>> {
    let (mut ks, mut sp) = (kernels.iter_mut(), steps.iter_mut());
    stages
        .iter_mut()
        .enumerate()
        .map(|(s, st)| StageWork {
            s,
            st,
            kernel: ks.next(),
            step: sp.next(),
            out: Default::default(),
            grp: None,
        })
        .collect()
}

impl SampleOcp {
    /// Builds the NLP for the dimensions `cfg.dims`. `fhat`: R^{n_x + n_u} → R^{n_x};
    /// `dec`: R^{n_w + n_r} → R^{n_r} with n_w ≥ 1 (input `[w, x_res]`); the horizon is
    /// `sets.steps.len() + 1`, the draws have n_w columns at step 0 and n_x + n_w after.
    /// Parameters start at zero (call [`SampleOcp::set_parameters`]).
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
        let dims = cfg.dims.clone();
        check_prediction_model(&dims, &*fhat)?;
        let (nx, nr) = (dims.nx(), dims.nr());
        let n_w = decoder_latent_dim(&dims, &*dec)?;
        if sets.step0.dim != n_w {
            return Err(Error::shape(
                "step-0 draws columns",
                format!("{n_w} = n_w"),
                format!("{}", sets.step0.dim),
            ));
        }
        for (i, st) in sets.steps.iter().enumerate() {
            if st.dim != nx + n_w {
                return Err(Error::shape(
                    format!("step-{} draws columns (xi, w)", i + 1),
                    format!("{} = n_x + n_w", nx + n_w),
                    format!("{}", st.dim),
                ));
            }
        }
        debug_assert_eq!(dec.n_out(), nr);
        let horizon = sets.steps.len() + 1;
        let eq = cfg.covariance == CovarianceMode::Equality;
        let (lay, jac, hess) = Layout::new(&dims, horizon, eq);
        let bk = lay.b;
        let sat = cfg.input_saturation()?;
        let all = std::iter::once(&sets.step0).chain(sets.steps.iter());
        let stages: Vec<Stage> = all
            .enumerate()
            .map(|(s, set)| Stage::new(set, s == 0, n_w, sat.clone(), bk, dims.residual()))
            .collect();
        let product = cfg.pair_term == PairTerm::Product;
        let spec = cfg.kernel_spec();
        let kernels = match cfg.kind {
            SampleKind::Gem => stages
                .iter()
                .map(|st| Kernel::new(st.n, nx, st.nb(), product, spec))
                .collect(),
            SampleKind::Pc => Vec::new(),
        };
        let steps = (1..horizon)
            .map(|i| Step::new(bk, bk.block_len(i - 1)))
            .collect();
        let out = EvalState::new(lay.n_vars(), lay.n_cons(), jac, hess);
        let mut ocp = SampleOcp {
            params: Parameters::zeros(&dims),
            cfg,
            fhat,
            dec,
            n_w,
            lay,
            stages,
            kernels,
            steps,
            lanes: Lanes::one(),
            out,
        };
        ocp.stages[0].set_decoder_residuals(&*ocp.dec, &ocp.params.x0)?;
        Ok(ocp)
    }

    /// The dimensions.
    pub fn dims(&self) -> &Dims {
        &self.cfg.dims
    }

    /// The latent dimension n_w of the decoder (its inputs minus n_r).
    pub fn n_w(&self) -> usize {
        self.n_w
    }

    /// Horizon N.
    pub fn horizon(&self) -> usize {
        self.lay.horizon
    }

    /// The settings.
    pub fn config(&self) -> &SampleOcpConfig {
        &self.cfg
    }

    /// Sets the parameters of the next solve: measured state x₀, reference x_ref and trim input
    /// u_trim (normalised; n_x, n_x and n_u values). Invalidates the cache.
    ///
    /// # Errors
    /// Shape / non-finite errors, decoder errors.
    pub fn set_parameters(&mut self, x0: &[f64], x_ref: &[f64], u_trim: &[f64]) -> Result<()> {
        self.params = Parameters::new(&self.cfg.dims, x0, x_ref, u_trim)?;
        self.out.invalidate();
        self.stages[0].set_decoder_residuals(&*self.dec, &self.params.x0)
    }

    /// Runs the passes of every evaluation on `n` threads (the calling one and n − 1
    /// helpers taking model calls and stages; 1, the default, runs them on the calling
    /// thread). The results are bitwise the same for every n (module `lanes`); what n buys
    /// depends on the free cores.
    ///
    /// # Errors
    /// [`Error::InvalidArgument`] for n = 0, n above the horizon, or threads the operating
    /// system refuses.
    pub fn set_threads(&mut self, n: usize) -> Result<()> {
        self.lanes = Lanes::new(n, self.lay.horizon)?;
        Ok(())
    }

    /// Number of threads of the passes ([`SampleOcp::set_threads`]).
    pub fn threads(&self) -> usize {
        self.lanes.count()
    }

    /// Current parameters (x₀, x_ref, u_trim).
    pub fn parameters(&self) -> (&[f64], &[f64], &[f64]) {
        let p = &self.params;
        (&p.x0, &p.x_ref, &p.u_trim)
    }

    /// PCE mean (n_x) and covariance (n_x × n_x row-major, `X̃ᵀX̃`) of the state at step N, the
    /// moments the PC objective uses, at v.
    ///
    /// # Errors
    /// As [`Nlp::eval_f_g`](super::Nlp::eval_f_g).
    pub fn terminal_moments(&mut self, v: &[f64]) -> Result<(Vec<f64>, Vec<f64>)> {
        check_v(self, v)?;
        ensure(self, v, Level::Values)?;
        let st = &self.stages[self.lay.horizon - 1];
        Ok(pce_moments(&st.xhat, st.p, st.b.nx))
    }

    /// The propagated samples at v: for each stage s = 0..N−1 the samples x̄_{s+1}, (n_s × n_x)
    /// row-major.
    ///
    /// # Errors
    /// As [`Nlp::eval_f_g`](super::Nlp::eval_f_g).
    pub fn samples(&mut self, v: &[f64]) -> Result<Vec<Vec<f64>>> {
        check_v(self, v)?;
        ensure(self, v, Level::Values)?;
        Ok(self.stages.iter().map(|st| st.xbar.clone()).collect())
    }

    /// The propagated samples x̄_{s+1} of stage s alone at v, (n_s × n_x) row-major: the same
    /// numbers as `samples(v)[s]`, for the cost of one stage's propagation (a stage's samples
    /// depend only on its own block of v: x₀ or x̄_s, L_s and the inputs and gains). Why: the
    /// controllers' guess repair needs stage s after it changed the blocks of stage s − 1, N−1
    /// times per guess. The cached point is dropped unless it is v.
    ///
    /// # Errors
    /// As [`Nlp::eval_f_g`](super::Nlp::eval_f_g); [`Error::InvalidArgument`] if s >= N.
    pub fn stage_samples(&mut self, v: &[f64], s: usize) -> Result<Vec<f64>> {
        check_v(self, v)?;
        let nh = self.lay.horizon;
        if s >= nh {
            return Err(Error::InvalidArgument(format!(
                "stage {s}: the horizon has stages 0..{}",
                nh - 1
            )));
        }
        if !self.state().holds(v, Level::Values) {
            // stage s's buffers are about to hold v's numbers: no other pass may read them as
            // the cached point's
            self.state_mut().invalidate();
            let m = Models {
                fhat: &*self.fhat,
                dec: &*self.dec,
            };
            let bk = self.lay.b;
            let off = bk.block_off(s);
            self.stages[s].propagate(m, &self.params.x0, &v[off..off + bk.block_len(s)], false)?;
        }
        Ok(self.stages[s].xbar.clone())
    }

    /// The inputs the samples are propagated with at v: for each stage s = 1..N−1 the
    /// (n_s × n_u) row-major sample inputs `K̃_s ξ⁽ʲ⁾ + ũ_s`, saturated if a saturation is set.
    ///
    /// # Errors
    /// As [`Nlp::eval_f_g`](super::Nlp::eval_f_g).
    pub fn sample_inputs(&mut self, v: &[f64]) -> Result<Vec<Vec<f64>>> {
        check_v(self, v)?;
        ensure(self, v, Level::Values)?;
        let (nx, nxu) = (self.lay.b.nx, self.lay.b.nxu());
        Ok(self.stages[1..]
            .iter()
            .map(|st| {
                st.xin
                    .chunks_exact(nxu)
                    .flat_map(|r| r[nx..nxu].to_vec())
                    .collect()
            })
            .collect())
    }

    fn gem(&self) -> bool {
        self.cfg.kind == SampleKind::Gem
    }

    /// The input terms go through the saturated samples (module `inputs`).
    fn saturating(&self) -> bool {
        self.cfg.saturation.is_some()
    }

    /// f and g from the propagated samples (values pass, after the stages).
    fn assemble_values(&mut self, v: &[f64]) {
        let (gem, sat) = (self.gem(), self.saturating());
        let (cfg, p, lay) = (&self.cfg, &self.params, &self.lay);
        let bk = lay.b;
        let (nb, nu, ns, uo) = (bk.nb, bk.nu, bk.ns, bk.uo());
        let sl = lay.slack_off();
        let mut f = 0.0;
        // Terms on the step-0 input (and the constant state cost of PC).
        f += quad(&cfg.r, &v[0..nu], &p.u_trim, None);
        if !gem {
            f += pc::initial_cost(cfg, p);
        }
        if gem {
            for k in &self.kernels {
                f += k.mmd;
            }
        } else {
            f += pc::terminal_cost(cfg, p, &self.stages[lay.horizon - 1]);
        }
        for i in 1..lay.horizon {
            let o = bk.block_off(i);
            let blk = &v[o..o + nb];
            let r0 = lay.step_row(i);
            let g = &mut self.out.g[r0..r0 + lay.rows_per_step()];
            let st = &self.stages[i - 1];
            let llt = self.steps[i - 1].values(st, blk, cfg.covariance, cfg.jitter, g, &mut f);
            chance::values(cfg, &bk, blk, &v[sl..sl + ns], &mut g[lay.box_row()..]);
            if sat {
                f += inputs::value(cfg.kind, &cfg.r, &p.u_trim, &self.stages[i]);
            } else {
                f += quad(&cfg.r, &blk[uo..uo + nu], &p.u_trim, None);
            }
            if !gem {
                pc::add_stage_cost(cfg, &bk, p, blk, &llt, !sat, &mut f);
            }
        }
        f += cfg.rho * v[sl..sl + ns].iter().sum::<f64>();
        self.out.f = f;
    }
}

/// The latent dimension n_w of a decoder for `dims`: it must map R^{n_w + n_r} → R^{n_r}
/// with n_w ≥ 1 (its input is `[w, x_res]`). The one place n_w is derived.
///
/// # Errors
/// [`Error::Shape`] naming n_w and n_r otherwise.
pub fn decoder_latent_dim(dims: &Dims, dec: &dyn BatchModel) -> Result<usize> {
    let nr = dims.nr();
    if dec.n_out() != nr || dec.n_in() <= nr {
        return Err(Error::shape(
            "decoder (n_in, n_out)",
            format!("(n_w + {nr}, {nr}) = (n_w + n_r, n_r) with n_w >= 1"),
            format!("({}, {})", dec.n_in(), dec.n_out()),
        ));
    }
    Ok(dec.n_in() - nr)
}

impl Problem for SampleOcp {
    // The Hessian reuses the sample Jacobians of the first-order pass.
    const HESSIAN_NEEDS: Level = Level::Derivs;

    fn state(&self) -> &EvalState {
        &self.out
    }

    fn state_mut(&mut self) -> &mut EvalState {
        &mut self.out
    }

    fn nlp_bounds(&self) -> Bounds {
        self.lay.bounds(&self.cfg.boxes)
    }

    fn variables(&self) -> Vec<Slice> {
        self.lay.variables()
    }

    fn constraints(&self) -> Vec<Slice> {
        self.lay.constraints()
    }

    fn values(&mut self, v: &[f64], with_jac: bool) -> Result<()> {
        let m = Models {
            fhat: &*self.fhat,
            dec: &*self.dec,
        };
        let (x0, x_ref) = (&self.params.x0, &self.params.x_ref);
        let bk = self.lay.b;
        // The model inputs (cheap, here), every model evaluation of every stage side by
        // side, then each stage's samples, PCE coefficients and kernel matrix.
        for (s, st) in self.stages.iter_mut().enumerate() {
            let off = bk.block_off(s);
            st.prepare_inputs(x0, &v[off..off + bk.block_len(s)]);
        }
        let mut calls: Vec<ModelCall<'_>> = self
            .stages
            .iter_mut()
            .flat_map(|st| st.forward_calls(m, with_jac))
            .collect();
        self.lanes.run(&mut calls, ModelCall::run)?;
        drop(calls);
        let mut work = stage_work(&mut self.stages, &mut self.kernels, &mut self.steps);
        self.lanes.run(&mut work, |w| {
            w.st.finish_propagate()?;
            if let Some(k) = w.kernel.as_deref_mut() {
                // The kernel matrix once per point, reused by the derivative passes.
                k.value(w.st, x_ref);
            }
            Ok(())
        })?;
        self.assemble_values(v);
        Ok(())
    }

    fn first_order(&mut self, v: &[f64]) -> Result<()> {
        let (gem, sat) = (self.gem(), self.saturating());
        let pc = !gem;
        let (cfg, p, lay) = (&self.cfg, &self.params, &self.lay);
        let bk = lay.b;
        let (nb, nu, uo) = (bk.nb, bk.nu, bk.uo());
        let cov = cfg.covariance;
        let nh = lay.horizon;
        let grad = &mut self.out.grad;
        let jloc = &mut self.out.jac.local;
        grad.fill(0.0);
        jloc.fill(0.0);
        // Through the samples: adjoints of the objective terms on X̂ and x̄ mapped to the
        // blocks, and the sample columns of the next step's Jacobian group.
        let mut work = stage_work(&mut self.stages, &mut self.kernels, &mut self.steps);
        let blocks = lanes::chop(grad, (0..nh).map(|s| bk.block_len(s)));
        let mut groups = lay.groups(jloc).into_iter();
        for (w, g) in work.iter_mut().zip(blocks) {
            w.out = g;
            w.grp = groups.next();
        }
        self.lanes.run(&mut work, |w| {
            let st = &mut *w.st;
            let last = w.s + 1 == nh;
            st.sample_jacobians(!last || pc);
            st.psi.fill(0.0);
            if pc && last {
                pc::terminal_adjoint(cfg, p, st);
            }
            if let (CovarianceMode::Frobenius { weight }, Some(step)) = (cov, &w.step) {
                step.add_penalty_adjoint(st, weight);
            }
            st.adjoint_from_psi();
            if let Some(k) = w.kernel.as_deref_mut() {
                k.add_adjoint(st, &p.x_ref);
            }
            st.add_gradient(w.out);
            if let (Some(step), Some(grp)) = (w.step.as_deref_mut(), w.grp.as_mut()) {
                step.sample_jacobian(st, cov, grp);
            }
            Ok(())
        })?;
        drop(work);
        let grad = &mut self.out.grad;
        let jloc = &mut self.out.jac.local;
        // Direct terms: inputs, moments of the blocks, chance constraints, slacks.
        quad(&cfg.r, &v[0..nu], &p.u_trim, Some(&mut grad[0..nu]));
        for i in 1..nh {
            let o = bk.block_off(i);
            let blk = &v[o..o + nb];
            let mut grp = lay.group(jloc, i);
            let g = &mut grad[o..o + nb];
            self.steps[i - 1].direct_jacobian(blk, cov, &mut grp, g);
            chance::jacobian(cfg, &bk, blk, &mut grp, lay.box_row());
            if sat {
                inputs::gradient(cfg.kind, &cfg.r, &p.u_trim, &self.stages[i], g);
            } else {
                quad(
                    &cfg.r,
                    &blk[uo..uo + nu],
                    &p.u_trim,
                    Some(&mut g[uo..uo + nu]),
                );
            }
            if pc {
                pc::add_stage_gradient(cfg, &bk, p, blk, !sat, g);
            }
        }
        let sl = lay.slack_off();
        grad[sl..sl + bk.ns].fill(cfg.rho);
        Ok(())
    }

    fn second_order(&mut self, v: &[f64], sigma: f64, lambda: &[f64]) -> Result<()> {
        let (gem, sat) = (self.gem(), self.saturating());
        let pc = !gem;
        let models = Models {
            fhat: &*self.fhat,
            dec: &*self.dec,
        };
        let (cfg, p, lay) = (&self.cfg, &self.params, &self.lay);
        let bk = lay.b;
        let (nx, nu, nb, uo) = (bk.nx, bk.nu, bk.nb, bk.uo());
        let cov = cfg.covariance;
        let nh = lay.horizon;
        let m = lay.rows_per_step();
        let hloc = &mut self.out.hess.local;
        hloc.fill(0.0);
        // Through the samples: the adjoint on X̂ of σ f + λᵀ g (multipliers of the next
        // step's rows and the objective's terms on this stage) with its quadratic forms, the
        // models' curvature, the Gauss–Newton-exact terms and the MMD's sample Hessian.
        // Per stage (cheap, here): the adjoint on X̂ and the samples, and the models'
        // multipliers; then every model Hessian of every stage side by side; then each
        // stage's block.
        let mut forms = Vec::with_capacity(nh);
        for (s, st) in self.stages.iter_mut().enumerate() {
            let last = s + 1 == nh;
            // The quadratic forms (n_x × n_x) on row 0 and rows ≥ 1 of X̂.
            let mut s0 = vec![0.0; nx * nx];
            let mut srest = vec![0.0; nx * nx];
            st.psi.fill(0.0);
            if let Some(step) = self.steps.get(s) {
                let r0 = s * m;
                step.adjoint(st, cov, sigma, &lambda[r0..r0 + m], &mut srest);
            }
            if pc && last {
                pc::terminal_second_order(cfg, p, st, sigma, &mut s0, &mut srest);
            }
            add_rows_times_sym(&mut st.psi, &st.xhat, st.p, &srest, nx);
            st.adjoint_from_psi();
            if let Some(k) = self.kernels.get(s) {
                k.add_scaled_adjoint(st, sigma);
            }
            st.prepare_model_hessian();
            forms.push((s0, srest));
        }
        let mut calls: Vec<ModelCall<'_>> = self
            .stages
            .iter_mut()
            .flat_map(|st| st.hessian_calls(models))
            .collect();
        self.lanes.run(&mut calls, ModelCall::run)?;
        drop(calls);
        let mut work = stage_work(&mut self.stages, &mut self.kernels, &mut self.steps);
        let diag = lanes::chop(hloc, (0..nh).map(|s| bk.block_len(s).pow(2)));
        for (w, hb) in work.iter_mut().zip(diag) {
            w.out = hb;
        }
        self.lanes.run(&mut work, |w| {
            let (s0, srest) = &forms[w.s];
            let st = &mut *w.st;
            let last = w.s + 1 == nh;
            let hb = &mut *w.out;
            st.finish_model_hessian(hb);
            if !last || pc {
                st.add_pce_quadratic(hb, s0, srest);
            }
            if let Some(k) = w.kernel.as_deref_mut() {
                k.add_hessian(st, &p.x_ref, sigma, hb);
            }
            Ok(())
        })?;
        drop(work);
        let hloc = &mut self.out.hess.local;
        // Frobenius mode: the penalty's Gauss–Newton terms couple neighbouring blocks, so
        // they are added after the stage pass, in stage order.
        if let CovarianceMode::Frobenius { weight } = cov {
            for (s, step) in self.steps.iter().enumerate() {
                step.add_penalty_gauss_newton(s, lay, weight, sigma, hloc);
            }
        }
        // Direct terms: inputs, chance constraints, the terms quadratic in L, PC costs.
        for (h, r) in hloc[..nu * nu].iter_mut().zip(&cfg.r) {
            *h += 2.0 * sigma * r;
        }
        let mut sl = vec![0.0; nx * nx];
        for i in 1..nh {
            let o = bk.block_off(i);
            let blk = &v[o..o + nb];
            let hoff = lay.hess_diag[i];
            let hb = &mut hloc[hoff..hoff + nb * nb];
            let r0 = lay.step_row(i);
            let lam = &lambda[r0..r0 + m];
            chance::hessian(cfg, &bk, blk, &lam[lay.box_row()..], hb);
            sl.fill(0.0);
            self.steps[i - 1].add_gram_form(cov, sigma, lam, &mut sl);
            if pc {
                pc::add_gram_form(cfg, sigma, &mut sl);
            }
            add_gram_l_hessian(&bk, hb, &sl);
            if sat {
                inputs::hessian(cfg.kind, &cfg.r, &p.u_trim, &mut self.stages[i], sigma, hb);
            } else {
                for a in 0..nu {
                    for b in 0..nu {
                        hb[nb * (uo + a) + uo + b] += 2.0 * sigma * cfg.r[nu * a + b];
                    }
                }
            }
            if pc {
                pc::add_stage_hessian(cfg, &bk, sigma, !sat, hb);
            }
        }
        Ok(())
    }
}
