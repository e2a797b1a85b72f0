//! The NLPs of the four controllers, with exact first and second derivatives.
//!
//! Two problem types, both implementing [`Nlp`]:
//!
//! - [`SampleOcp`] — GEM-SMPC ([`SampleKind::Gem`], MMD objective) and PC-SMPC
//!   ([`SampleKind::Pc`], quadratic objective on PCE moments): sample-based moment propagation
//!   through the prediction model f̂ and the decoder g (paper eqs. state_samples …  MMD_obj).
//! - [`MeanOcp`] — nominal NMPC and Gaussian SMPC: multiple shooting on the mean with a linear
//!   residual mean and fixed backoffs.
//!
//! All quantities are in **normalised units** (the Python side maps physical ↔ normalised).
//!
//! # Dimensions
//!
//! Both NLPs take the plant's dimensions at run time from a [`Dims`]: n_x states, n_u inputs
//! and the n_r state indices `res` (sorted, unique) a learned residual acts on; slacks
//! `n_s = n_x + n_u`; a triangle has `n_t = n_x (n_x + 1)/2` entries. The paper's virtual
//! engine ([`Dims::engine`]) has n_x = n_u = 3 and `res = (0, 1)` (CA50, IMEP), so n_r = 2,
//! n_s = 6, n_t = 6. Models enter only through [`BatchModel`]: f̂: R^{n_x + n_u} → R^{n_x},
//! input `[x, u]`; decoder g: R^{n_w + n_r} → R^{n_r}, input `[w (n_w), x_res]`, output the
//! residual on the residual states, with n_w = decoder inputs − n_r ≥ 1 (2 in the paper;
//! [`decoder_latent_dim`]). One sample of the next state is `f̂(x, u) + E_res g(w, x_res)`,
//! with `E_res` (n_x × n_r) scattering the residual into the states `res`. Every size below
//! follows from these; every shape error names the dimension.
//!
//! # SampleOcp: decision vector
//!
//! `v = [ũ₀ (n_u); for i = 1..N−1: x̲_i (n_x), L_i (n_t), K̃_i (n_u n_x), ũ_i (n_u); s (n_s)]`,
//! `n_v = n_u + n_b (N−1) + n_s` with the block length `n_b = n_x + n_t + n_u n_x + n_u`
//! (21 for the engine). `L_i` is lower triangular, stored row-major by rows of the triangle
//! (L00, L10, L11, L20, …); `K̃_i` is n_u × n_x row-major (it maps ξ ∈ R^{n_x} to the input).
//! The horizon N is the number of sample sets: one for step 0 plus one per step i = 1..N−1;
//! the draws have n_w columns at step 0 and n_x + n_w (ξ, w) after.
//!
//! Samples: step 0, `x̄₁⁽ʲ⁾ = f̂(x₀, ũ₀) + E_res g(w₀⁽ʲ⁾, x₀,res)` (the decoder part is a constant
//! of the parameters, computed in `set_parameters`); step i ≥ 1, `x⁽ʲ⁾ = L_i ξ⁽ʲ⁾ + x̲_i`,
//! `u⁽ʲ⁾ = K̃_i ξ⁽ʲ⁾ + ũ_i`, `x̄_{i+1}⁽ʲ⁾ = f̂(x⁽ʲ⁾, u⁽ʲ⁾) + E_res g(w⁽ʲ⁾, x⁽ʲ⁾_res)`. PCE
//! coefficients `X̂_{i+1} = A_i x̄_{i+1}` (P × n_x); mean `X̂[0]`, `X̃ = X̂[1..]`, covariance
//! `X̃ᵀX̃`.
//!
//! Constraints, grouped per step i = 1..N−1 (rows per step: `n_x + n_t + 2 n_x + 2 n_u` with
//! [`CovarianceMode::Equality`], `3 n_x + 2 n_u` with [`CovarianceMode::Frobenius`]; 21 and
//! 15 for the engine), in this order:
//!
//! 1. mean (n_x): `A_{i−1}[0,:] x̄_i − x̲_i = 0`;
//! 2. covariance (n_t, equality mode only): `(X̃ᵀX̃ + εI − L_i L_iᵀ)_ab = 0` for the
//!    lower-triangle pairs (a, b) in storage order (0,0), (1,0), (1,1), (2,0), …;
//! 3. state upper (n_x): `x̲_{i,r} + κ_x σ_r − s_r ≤ x_hi_r`;
//! 4. state lower (n_x): `−x̲_{i,r} + κ_x σ_r − s_r ≤ −x_lo_r`;
//! 5. input upper (n_u): `ũ_{i,r} + κ_u τ_r − s_{n_x+r} ≤ u_hi_r`;
//! 6. input lower (n_u): `−ũ_{i,r} + κ_u τ_r − s_{n_x+r} ≤ −u_lo_r`;
//!
//! with `σ_r = sqrt(Σ_c L_{i,rc}² + δ²)`, `τ_r = sqrt(Σ_c K̃_{i,rc}² + δ²)`. Since
//! `Cov x = L Lᵀ`, the standard deviation of `x_r` is the norm of **row** r of L; the paper's
//! `‖L G_xᵀ‖` (with `G_x` a row selector, a column norm of L) is a typo. δ (default 1e-6,
//! [`SampleOcpConfig::sigma_smoothing`]) keeps the square root differentiable at L = 0; it
//! overstates the standard deviation by at most δ. Step 0 has the hard box on ũ₀ as variable
//! bounds; the diagonal of every L_i and the slacks s are ≥ 0 by variable bounds; everything else
//! is free. Infinite box entries give infinite constraint bounds.
//!
//! Objectives (ρ Σ s, the exact penalty on the slacks, is added to both):
//!
//! - GEM: `Σ_{i=1..N} MMD²_i + Σ_{i=0..N−1} (ũ_i − u_trim)ᵀ R (ũ_i − u_trim)`, with the
//!   weights `a = A_{i−1}[0,:]` of the samples x̄_i and the pair term of
//!   [`SampleOcpConfig::pair_term`]: [`PairTerm::Paper`] `MMD²_i = 1 + Σ_j a_j χ_j`,
//!   `χ_j = (1/(n−1)) Σ_{z≠j} k(x_j, x_z) − 2 k(x_ref, x_j)`; [`PairTerm::Product`]
//!   `MMD²_i = 1 + Σ_j Σ_z a_j a_z k(x_j, x_z) − 2 Σ_j a_j k(x_ref, x_j)` (the rule of the
//!   weights on the product measure; ≥ 0 for a ≥ 0). The kernel k on all n_x states is
//!   [`SampleOcpConfig::kernel`]: the paper's Gaussian `k(a,b) = exp(−‖a−b‖²/(2h²))` by
//!   default, or the smoothed energy or Laplacian kernel ([`kernel`]); the formulas above are
//!   the Gaussian's, for which `k(x_ref, x_ref) = k(x_j, x_j) = 1`; in general the constant 1
//!   is φ(0) = k(x_ref, x_ref) and the product rule's diagonal is φ(0) too (module `mmd`). The
//!   constant is kept so that the value is the MMD² estimate.
//! - PC (paper eq. objective_ref on deviations):
//!   `Σ_{i=0..N−1} [(E x_i − x_ref)ᵀQ(·) + Tr(Q Cov x_i) + (E u_i − u_trim)ᵀR(·) + Tr(R Cov u_i)]
//!   + (E x_N − x_ref)ᵀQ_T(·) + Tr(Q_T Cov x_N)` with `E x₀ = x₀` (a constant term, kept),
//!   `Cov x₀ = Cov u₀ = 0`, `E x_i = x̲_i`, `Cov x_i = L_iL_iᵀ`, `E u_i = ũ_i`,
//!   `Cov u_i = K̃_iK̃_iᵀ`, and `E x_N`, `Cov x_N` the PCE moments of the last propagation.
//! - Frobenius mode adds `w_F Σ_{i=1..N−1} ‖X̃_iᵀX̃_i + εI − L_iL_iᵀ‖²_F` (full n_x × n_x norm) instead
//!   of the covariance equalities.
//!
//! Input saturation ([`SampleOcpConfig::saturation`], off by default): the sample inputs of
//! steps i ≥ 1 become `s_j = sat(K̃_i ξ⁽ʲ⁾ + ũ_i)`, a C² saturation to the input box (identity
//! inside, the plant's clip beyond ±δ of the bounds), and the input terms of steps i ≥ 1 go
//! through them with the weights a of the stage: GEM `(Σ_j a_j s_j − u_trim)ᵀR(·)`, PC
//! `Σ_j a_j (s_j − u_trim)ᵀR(·)` (replacing `(ũ_i − u_trim)ᵀR(·) + Tr(R K̃_iK̃_iᵀ)`). The
//! covariance jitter ε ([`SampleOcpConfig::jitter`], 0 by default) is added to the diagonal
//! of the matched covariance: `X̃ᵀX̃ + εI − L_iL_iᵀ`.
//!
//! # MeanOcp: decision vector
//!
//! `v = [u₀ (n_u); for i = 1..N−1: x_i (n_x), u_i (n_u); x_N (n_x); s (n_s)]`,
//! `n_v = n_u + (n_x + n_u)(N−1) + n_x + n_s` (6N + 6 for the engine).
//! Constraints: dynamics of step 0 `x₁ − F(x₀, u₀) = 0` (n_x rows), then per step
//! i = 1..N−1: dynamics `x_{i+1} − F(x_i, u_i) = 0` (n_x), state upper
//! `x_{i,r} + b − s_r ≤ x_hi_r` (n_x), state lower `−x_{i,r} + b − s_r ≤ −x_lo_r` (n_x), input
//! upper (n_u), input lower (n_u), where the b are the backoffs and
//! `F(x, u) = f̂(x, u) + E_res (a + B x_res)` with a (n_r) and B (n_r × n_r) the linear
//! residual mean. `n_g = n_x + (3 n_x + 2 n_u)(N−1)` (3 + 15 (N−1) for the engine).
//!
//! # Sparse formats
//!
//! [`Sparsity`] lists structural nonzeros in compressed-column order (column-major, rows
//! ascending within a column); values are returned in the same order. The constraint Jacobian
//! pattern is exact (every listed entry is structurally nonzero). The Hessian of the Lagrangian
//! `σ ∇²f + Σ_k λ_k ∇²g_k` is given by its **lower triangle** (row ≥ col); its pattern is dense
//! within each stage block (all entries couple through the networks): block-diagonal for
//! equality covariance, with Frobenius mode adding the coupling of the L entries of block i to
//! block i−1.
//!
//! # Decisions (where the paper and `docs/method.md` leave room)
//!
//! - Covariance match: equality constraints by default; the Frobenius alternative uses the
//!   full n_x × n_x norm (off-diagonal entries count twice), weight chosen by the caller (the Python
//!   constructors default to 1e2).
//! - Cantelli constraints use row norms of L and K̃ (see above) with smoothing δ; they share
//!   n_s = n_x + n_u global slacks: `s_r` for state row r (upper and lower, every step),
//!   `s_{n_x+r}` for input row r, penalised by `ρ Σ s` (ρ = 1e3 by default).
//! - MMD: kernel on all n_x normalised states, bandwidth h = 2.5 by default; the constant
//!   `k(x_ref, x_ref)` is kept; the kernel matrix is computed once per step (both
//!   triangles) and reused for value, gradient and Hessian.
//! - Step 0: all samples share `f̂(x₀, ũ₀)` (one model evaluation); the decoder residuals of
//!   step 0 depend on the parameter x₀ only and are computed in `set_parameters`.
//! - PC objective keeps the constant `(x₀ − x_ref)ᵀQ(x₀ − x_ref)` so that the value is the
//!   paper's expected cost; `Cov u₀ = 0`.
//! - The latent dimension n_w is the decoder's input width minus n_r, computed once at
//!   construction (2 in the paper, whose decoder takes `[w, x₀, x₁]`).
//! - MeanOcp backoffs enter the constraint values (the bounds stay fixed between solves).
//! - Evaluations cache the last v (values, then first derivatives); `set_parameters`
//!   invalidates the cache. The Hessian at a cached point reuses the sample Jacobians.
//!
//! # Cost
//!
//! The sample Jacobians are affine-structured: at step i ≥ 1 the model input of sample j is
//! `Θ ζ_j` with `ζ_j = (1, ξ_j)` and `Θ` ((n_x + n_u) × (1 + n_x), 6×4 for the engine) holding
//! (x̲, L, ũ, K̃), so the Jacobian of sample j with respect to the block is `D_j ⊗ ζ_jᵀ` with
//! `D_j` the n_x × (n_x + n_u) model Jacobian, and the model second-order term is
//! `Σ_j H_j ⊗ ζ_jζ_jᵀ`, one small GEMM ((n_x + n_u)² × (1 + n_x)² × n). The MMD sample Hessian is built
//! once per step from the kernel matrix and mapped with two GEMMs. Sample-space vectors are
//! stored component-major (`[a·n + j]`) so that the kernel, gradient and sample-Hessian loops
//! run contiguously over samples; they are compiled for AVX-512 / AVX2 and chosen at run time,
//! with a branch-free `exp` (libm calls neither vectorize nor mix well with faer's AVX-512
//! kernels). The kernel rows take the squared distances in one contiguous pass per state
//! component, so the dimension is a run-time loop bound outside the vectorised loops.
//!
//! Per step and sample the work grows as follows with the dimensions: the networks'
//! Jacobians and contracted Hessians with their input width n_x + n_u (and n_w + n_r), the
//! sample Jacobian 𝒥 with n_x n_b, the MMD sample Hessian with n_x² n per sample, the
//! Gauss–Newton products `Zᵀ S Z` with n_x P n_b². The sizes and sums are run-time loops
//! over the dimensions; the order of every floating-point sum is that of the written-out
//! engine formulas, so the engine's numbers are bit for bit those of the fixed-size code.
//!
//! Measured at the paper's sizes (N = 4, 20 + 3×45 samples, f̂ 6→32→32→3, decoder
//! 4→30→30→30→2, `cargo bench -p gemsmpc-core --bench ocp`, shared 2-core Xeon): eval_all
//! ≈ 430 µs GEM, ≈ 330 µs PC, ≈ 10 µs MeanOcp; about 2/3 of the GEM figure is the networks'
//! Jacobians and contracted Hessians. Flop estimate of one GEM eval_all ≈ 11 Mflop (7.1 in the
//! networks).

// Index loops mirror the formulas (rows, components, block entries).
#![allow(clippy::needless_range_loop)]

mod eval;
pub mod kernel;
mod linalg;
pub mod mean;
mod mmd;
pub mod sample;
#[doc(hidden)]
pub mod testing;
#[cfg(test)]
mod tests;
#[cfg(test)]
mod tests_dims;

pub use kernel::{MmdKernel, DEFAULT_KERNEL_SMOOTHING};
pub use mean::{MeanOcp, MeanOcpConfig};
pub use mmd::mc_mmd2_to_point;
pub use sample::{
    decoder_latent_dim, CovarianceMode, PairTerm, SampleKind, SampleOcp, SampleOcpConfig,
    SampleSet, SampleSets, DEFAULT_BANDWIDTH, DEFAULT_FROBENIUS_WEIGHT, DEFAULT_SIGMA_SMOOTHING,
};

use crate::model::BatchModel;
use crate::{Error, Result};

/// The dimensions of a plant as the NLPs see them: n_x states, n_u inputs, and the state
/// indices a learned residual acts on (sorted, unique, at least one). Validated once at
/// construction; every size of both NLPs follows from it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Dims {
    nx: usize,
    nu: usize,
    residual: Vec<usize>,
}

impl Dims {
    /// Checked dimensions.
    ///
    /// # Errors
    /// [`Error::InvalidArgument`] unless n_x ≥ 1, n_u ≥ 1 and `residual` is a non-empty,
    /// strictly increasing list of state indices < n_x.
    pub fn new(nx: usize, nu: usize, residual: Vec<usize>) -> Result<Self> {
        if nx == 0 || nu == 0 {
            return Err(Error::InvalidArgument(format!(
                "dimensions: need n_x >= 1 and n_u >= 1, got n_x = {nx}, n_u = {nu}"
            )));
        }
        if residual.is_empty() {
            return Err(Error::InvalidArgument(
                "residual: need at least one state index".into(),
            ));
        }
        if let Some(&k) = residual.iter().find(|&&k| k >= nx) {
            return Err(Error::InvalidArgument(format!(
                "residual: state index {k} out of range for n_x = {nx}"
            )));
        }
        if residual.windows(2).any(|w| w[0] >= w[1]) {
            return Err(Error::InvalidArgument(format!(
                "residual: state indices must be sorted and unique, got {residual:?}"
            )));
        }
        Ok(Dims { nx, nu, residual })
    }

    /// The paper's virtual engine: 3 states, 3 inputs, the residual on states 0 and 1
    /// (CA50, IMEP).
    pub fn engine() -> Self {
        Dims {
            nx: 3,
            nu: 3,
            residual: vec![0, 1],
        }
    }

    /// Number of states n_x.
    pub fn nx(&self) -> usize {
        self.nx
    }

    /// Number of inputs n_u.
    pub fn nu(&self) -> usize {
        self.nu
    }

    /// The state indices of the residual (sorted, unique).
    pub fn residual(&self) -> &[usize] {
        &self.residual
    }

    /// Number of residual states n_r.
    pub fn nr(&self) -> usize {
        self.residual.len()
    }

    /// Number of slacks n_s = n_x + n_u (one per state row, then one per input row).
    pub fn ns(&self) -> usize {
        self.nx + self.nu
    }

    /// Entries of a lower triangle of an n_x × n_x matrix, n_x (n_x + 1) / 2.
    pub fn ntri(&self) -> usize {
        self.nx * (self.nx + 1) / 2
    }

    /// Length of a decision block of [`SampleOcp`] at steps i ≥ 1:
    /// `n_x + n_x (n_x + 1)/2 + n_u n_x + n_u` (x̲, L, K̃, ũ).
    pub fn nb(&self) -> usize {
        self.nx + self.ntri() + self.nu * self.nx + self.nu
    }

    /// Rows of the box constraints of one step, `2 n_x + 2 n_u`.
    pub fn box_rows(&self) -> usize {
        2 * self.nx + 2 * self.nu
    }

    /// Checks that a vector has `n` entries, naming the formula `sym` of n in the message
    /// (`x0: expected shape (2,) = (n_x,), got (3,)`).
    ///
    /// # Errors
    /// [`Error::Shape`].
    pub(crate) fn check_len(what: &str, got: usize, n: usize, sym: &str) -> Result<()> {
        if got == n {
            Ok(())
        } else {
            Err(Error::shape(
                what,
                format!("({n},) = ({sym},)"),
                format!("({got},)"),
            ))
        }
    }

    /// Checks a row-major square matrix of side `n` (`sym`: its formula) given flat.
    ///
    /// # Errors
    /// [`Error::Shape`].
    pub(crate) fn check_square(what: &str, got: usize, n: usize, sym: &str) -> Result<()> {
        if got == n * n {
            Ok(())
        } else {
            Err(Error::shape(
                what,
                format!("({n}, {n}) = ({sym}, {sym}), {} values", n * n),
                format!("{got} values"),
            ))
        }
    }
}

/// A sparsity pattern in compressed-column order.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Sparsity {
    /// Number of rows.
    pub nrows: usize,
    /// Number of columns.
    pub ncols: usize,
    /// Row index of each nonzero.
    pub rows: Vec<usize>,
    /// Column index of each nonzero.
    pub cols: Vec<usize>,
    /// Column pointers (length ncols + 1): the nonzeros of column c are
    /// `colptr[c]..colptr[c+1]`.
    pub colptr: Vec<usize>,
}

impl Sparsity {
    /// Number of structural nonzeros.
    pub fn nnz(&self) -> usize {
        self.rows.len()
    }

    /// Builds the pattern from (row, col, source) triplets; returns it with the source index of
    /// each nonzero in CCS order. Duplicates are a bug of the caller.
    fn from_triplets(
        nrows: usize,
        ncols: usize,
        mut t: Vec<(usize, usize, usize)>,
    ) -> (Self, Vec<usize>) {
        t.sort_unstable_by_key(|&(r, c, _)| (c, r));
        debug_assert!(t.windows(2).all(|w| (w[0].0, w[0].1) != (w[1].0, w[1].1)));
        let mut colptr = vec![0usize; ncols + 1];
        for &(_, c, _) in &t {
            colptr[c + 1] += 1;
        }
        for c in 0..ncols {
            colptr[c + 1] += colptr[c];
        }
        let rows = t.iter().map(|x| x.0).collect();
        let cols = t.iter().map(|x| x.1).collect();
        let src = t.iter().map(|x| x.2).collect();
        (
            Sparsity {
                nrows,
                ncols,
                rows,
                cols,
                colptr,
            },
            src,
        )
    }

    /// Dense row-major (nrows × ncols) copy of `values` given in this pattern's order.
    pub fn to_dense(&self, values: &[f64]) -> Vec<f64> {
        let mut d = vec![0.0; self.nrows * self.ncols];
        for ((&r, &c), &x) in self.rows.iter().zip(&self.cols).zip(values) {
            d[r * self.ncols + c] = x;
        }
        d
    }
}

/// Variable and constraint bounds (infinite entries are ±`f64::INFINITY`).
#[derive(Clone, Debug, PartialEq)]
pub struct Bounds {
    /// Lower bounds of v.
    pub lbx: Vec<f64>,
    /// Upper bounds of v.
    pub ubx: Vec<f64>,
    /// Lower bounds of g(v).
    pub lbg: Vec<f64>,
    /// Upper bounds of g(v).
    pub ubg: Vec<f64>,
}

/// Everything one evaluation returns: f, g, ∇f, Jacobian values (in
/// [`Nlp::jac_sparsity`] order) and Lagrangian Hessian values (in [`Nlp::hess_sparsity`] order).
#[derive(Clone, Debug, Default)]
pub struct Evaluation {
    /// Objective value.
    pub f: f64,
    /// Constraint values (n_cons).
    pub g: Vec<f64>,
    /// Objective gradient (n_vars).
    pub grad: Vec<f64>,
    /// Jacobian nonzeros.
    pub jac: Vec<f64>,
    /// Lower-triangle Hessian nonzeros.
    pub hess: Vec<f64>,
}

impl Evaluation {
    /// Buffers of the right sizes for `nlp`.
    pub fn new(nlp: &dyn Nlp) -> Self {
        Evaluation {
            f: 0.0,
            g: vec![0.0; nlp.n_cons()],
            grad: vec![0.0; nlp.n_vars()],
            jac: vec![0.0; nlp.jac_sparsity().nnz()],
            hess: vec![0.0; nlp.hess_sparsity().nnz()],
        }
    }
}

/// A named slice of a vector: (name, start, length).
pub type Slice = (String, usize, usize);

/// The interface IPOPT-style solvers need. Evaluations take `&mut self` because they reuse
/// scratch buffers and cache the last point: calling `eval_f_g`, `eval_grad_jac` and
/// `eval_hess` at the same v shares the sample propagation.
pub trait Nlp: Send {
    /// Number of decision variables.
    fn n_vars(&self) -> usize;
    /// Number of constraints.
    fn n_cons(&self) -> usize;
    /// Variable and constraint bounds.
    fn bounds(&self) -> Bounds;
    /// Pattern of the constraint Jacobian (n_cons × n_vars).
    fn jac_sparsity(&self) -> &Sparsity;
    /// Pattern of the lower triangle of the Lagrangian Hessian (n_vars × n_vars).
    fn hess_sparsity(&self) -> &Sparsity;
    /// Names of the slices of v.
    fn var_layout(&self) -> Vec<Slice>;
    /// Names of the slices of g.
    fn con_layout(&self) -> Vec<Slice>;
    /// Objective and constraints: returns f, writes g (n_cons).
    ///
    /// # Errors
    /// Shape errors on wrong lengths, [`Error::NonFinite`] on a non-finite v, model errors.
    fn eval_f_g(&mut self, v: &[f64], g: &mut [f64]) -> Result<f64>;
    /// [`Nlp::eval_f_g`] for a solver that will most likely ask for the derivatives at v
    /// next (IPOPT does at nearly every point whose values it asks for): the same f and g,
    /// with the model Jacobians behind them computed along, so that a following
    /// [`Nlp::eval_grad_jac`] at v needs only the first-order pass (the native crossing's
    /// CasADi functions call this; the default is `eval_f_g`).
    ///
    /// # Errors
    /// As [`Nlp::eval_f_g`].
    fn eval_f_g_ahead(&mut self, v: &[f64], g: &mut [f64]) -> Result<f64> {
        self.eval_f_g(v, g)
    }
    /// Objective gradient (n_vars) and Jacobian nonzeros.
    ///
    /// # Errors
    /// As [`Nlp::eval_f_g`].
    fn eval_grad_jac(&mut self, v: &[f64], grad: &mut [f64], jac: &mut [f64]) -> Result<()>;
    /// Lower-triangle nonzeros of `σ ∇²f + Σ_k λ_k ∇²g_k`.
    ///
    /// # Errors
    /// As [`Nlp::eval_f_g`], also on a wrong λ length or non-finite σ, λ.
    fn eval_hess(&mut self, v: &[f64], sigma: f64, lambda: &[f64], hess: &mut [f64]) -> Result<()>;
    /// Everything in one pass.
    ///
    /// # Errors
    /// As [`Nlp::eval_hess`], also on wrongly sized buffers in `out`.
    fn eval_all(
        &mut self,
        v: &[f64],
        sigma: f64,
        lambda: &[f64],
        out: &mut Evaluation,
    ) -> Result<()>;
}

/// Box constraints in normalised units; entries may be infinite. States n_x, inputs n_u.
#[derive(Clone, Debug, PartialEq)]
pub struct Boxes {
    /// State lower bounds (n_x).
    pub x_lo: Vec<f64>,
    /// State upper bounds (n_x).
    pub x_hi: Vec<f64>,
    /// Input lower bounds (n_u).
    pub u_lo: Vec<f64>,
    /// Input upper bounds (n_u).
    pub u_hi: Vec<f64>,
}

impl Boxes {
    /// No constraints at all, for `dims`.
    pub fn unbounded(dims: &Dims) -> Self {
        Boxes {
            x_lo: vec![f64::NEG_INFINITY; dims.nx()],
            x_hi: vec![f64::INFINITY; dims.nx()],
            u_lo: vec![f64::NEG_INFINITY; dims.nu()],
            u_hi: vec![f64::INFINITY; dims.nu()],
        }
    }

    fn validate(&self, dims: &Dims) -> Result<()> {
        let pairs = [
            ("x", &self.x_lo, &self.x_hi, dims.nx(), "n_x"),
            ("u", &self.u_lo, &self.u_hi, dims.nu(), "n_u"),
        ];
        for (name, lo, hi, n, sym) in pairs {
            Dims::check_len(&format!("{name}_lo"), lo.len(), n, sym)?;
            Dims::check_len(&format!("{name}_hi"), hi.len(), n, sym)?;
            for r in 0..n {
                if lo[r].is_nan() || hi[r].is_nan() || lo[r] > hi[r] {
                    return Err(Error::InvalidArgument(format!(
                        "box on {name}[{r}]: need lo <= hi, got [{}, {}]",
                        lo[r], hi[r]
                    )));
                }
            }
        }
        Ok(())
    }
}

/// The paper's chance-constraint level ε of the state and input constraints (both).
///
/// With the convention of [`cantelli_kappa`] this gives κ = sqrt(0.05/0.95) ≈ 0.229.
pub const PAPER_EPS: f64 = 0.95;

/// The paper's state weight Q and terminal weight Q_T for the engine's dimensions
/// ([`Dims::engine`]): diag(10, 10, 0.1), 3×3 row-major, normalised units.
pub const DEFAULT_Q: &[f64] = &[10.0, 0.0, 0.0, 0.0, 10.0, 0.0, 0.0, 0.0, 0.1];

/// The paper's input weight R for the engine's dimensions: diag(0.2, 1, 0.5), 3×3 row-major,
/// normalised units.
pub const DEFAULT_R: &[f64] = &[0.2, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.5];

/// The n × n identity, row-major: the default weight for dimensions other than the paper's.
pub fn identity(n: usize) -> Vec<f64> {
    let mut m = vec![0.0; n * n];
    for k in 0..n {
        m[k * (n + 1)] = 1.0;
    }
    m
}

/// Default exact-penalty weight ρ of the slacks of both NLPs.
pub const DEFAULT_RHO: f64 = 1e3;

/// Cantelli factor `κ = sqrt((1 − ε)/ε)` for a chance-constraint level ε in (0, 1].
///
/// # Errors
/// [`Error::InvalidArgument`] if ε is not in (0, 1].
pub fn cantelli_kappa(eps: f64) -> Result<f64> {
    if eps > 0.0 && eps <= 1.0 {
        Ok(kappa_of(eps))
    } else {
        Err(Error::InvalidArgument(format!(
            "chance level eps must be in (0, 1], got {eps}"
        )))
    }
}

/// κ at the paper's level [`PAPER_EPS`]: the default of both Cantelli factors.
pub fn paper_kappa() -> f64 {
    kappa_of(PAPER_EPS)
}

/// The formula of [`cantelli_kappa`], unchecked.
fn kappa_of(eps: f64) -> f64 {
    ((1.0 - eps) / eps).sqrt()
}

/// Checks that an n×n row-major matrix (`sym`: the formula of n) has the right size and is
/// finite and symmetric.
fn check_sym(what: &str, m: &[f64], n: usize, sym: &str) -> Result<()> {
    Dims::check_square(what, m.len(), n, sym)?;
    crate::error::check_finite(what, m)?;
    let scale = m.iter().fold(0.0f64, |a, x| a.max(x.abs())).max(1e-300);
    for a in 0..n {
        for b in 0..a {
            if (m[n * a + b] - m[n * b + a]).abs() > 1e-12 * scale {
                return Err(Error::InvalidArgument(format!("{what} must be symmetric")));
            }
        }
    }
    Ok(())
}

/// Checks the settings both NLPs share: the boxes, ρ ≥ 0 and symmetric Q, R, Q_T of the
/// sizes of `dims`.
fn check_common(
    dims: &Dims,
    boxes: &Boxes,
    rho: f64,
    q: &[f64],
    r: &[f64],
    q_t: &[f64],
) -> Result<()> {
    boxes.validate(dims)?;
    check_nonneg("rho", rho)?;
    check_sym("Q", q, dims.nx(), "n_x")?;
    check_sym("R", r, dims.nu(), "n_u")?;
    check_sym("Q_T", q_t, dims.nx(), "n_x")
}

/// `x` finite and ≥ 0, or an error naming it.
fn check_nonneg(what: &str, x: f64) -> Result<()> {
    if x.is_finite() && x >= 0.0 {
        Ok(())
    } else {
        Err(Error::InvalidArgument(format!(
            "{what} must be finite and >= 0, got {x}"
        )))
    }
}

/// The prediction model f̂ must map R^{n_x + n_u} → R^{n_x}.
fn check_prediction_model(dims: &Dims, fhat: &dyn BatchModel) -> Result<()> {
    let (nx, nu) = (dims.nx(), dims.nu());
    if fhat.n_in() == nx + nu && fhat.n_out() == nx {
        Ok(())
    } else {
        Err(Error::shape(
            "prediction model (n_in, n_out)",
            format!("({}, {nx}) = (n_x + n_u, n_x)", nx + nu),
            format!("({}, {})", fhat.n_in(), fhat.n_out()),
        ))
    }
}

/// Names of the four groups of the box rows of one step, in order: state upper, state lower
/// (n_x each), input upper, input lower (n_u each). Both NLPs write them as
/// `±x_r + b_r − s_r ≤ bound` with a backoff b (fixed in [`MeanOcp`], `κ σ_r` in
/// [`SampleOcp`]) and shared slacks s; [`Dims::box_rows`] rows in all.
const BOX_NAMES: [&str; 4] = ["x_hi", "x_lo", "u_hi", "u_lo"];

/// Bounds both NLPs share: v free except the hard box on u₀ (the first n_u entries) and the
/// slacks ≥ 0 (the last n_s); g unbounded. The caller adds the rest.
fn base_bounds(dims: &Dims, n_v: usize, n_g: usize, boxes: &Boxes) -> Bounds {
    let inf = f64::INFINITY;
    let nu = dims.nu();
    let mut lbx = vec![-inf; n_v];
    let mut ubx = vec![inf; n_v];
    lbx[..nu].copy_from_slice(&boxes.u_lo);
    ubx[..nu].copy_from_slice(&boxes.u_hi);
    lbx[n_v - dims.ns()..].fill(0.0);
    Bounds {
        lbx,
        ubx,
        lbg: vec![-inf; n_g],
        ubg: vec![inf; n_g],
    }
}

/// Makes rows `r0..r0 + n` equalities (`= 0`).
fn set_equalities(b: &mut Bounds, r0: usize, n: usize) {
    b.lbg[r0..r0 + n].fill(0.0);
    b.ubg[r0..r0 + n].fill(0.0);
}

/// Upper bounds of the box rows of one step starting at `row`.
fn set_box_rows(dims: &Dims, b: &mut Bounds, row: usize, boxes: &Boxes) {
    let (nx, nu) = (dims.nx(), dims.nu());
    for r in 0..nx {
        b.ubg[row + r] = boxes.x_hi[r];
        b.ubg[row + nx + r] = -boxes.x_lo[r];
    }
    for r in 0..nu {
        b.ubg[row + 2 * nx + r] = boxes.u_hi[r];
        b.ubg[row + 2 * nx + nu + r] = -boxes.u_lo[r];
    }
}

/// Appends the box-row slices of step i starting at `row`; returns the next row.
fn box_layout(dims: &Dims, out: &mut Vec<Slice>, i: usize, mut row: usize) -> usize {
    let lens = [dims.nx(), dims.nx(), dims.nu(), dims.nu()];
    for (name, len) in BOX_NAMES.iter().zip(lens) {
        out.push((format!("{name}_{i}"), row, len));
        row += len;
    }
    row
}
