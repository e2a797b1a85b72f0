//! Batched multilayer perceptrons with analytic first and second input derivatives.
//!
//! An [`Mlp`] is a composition of affine maps and elementwise activations,
//! `z_l = W_l a_l + b_l`, `a_{l+1} = σ_l(z_l)`, `a_0 = x`, `y = a_L`. Every evaluation is
//! batched over `n` samples (rows of `x`) and the layer products run as GEMMs over the whole
//! batch (faer), so that the cost is that of a few small dense matrix products.
//!
//! - Jacobians: forward mode (tangents `∇z_l` stacked as an `(n·n_in) × width` matrix) or
//!   reverse mode (adjoints stacked as `(n·n_out) × width`), whichever needs fewer flops.
//!   The first (last) layer's sample-independent factor is folded into a precomputed wide
//!   matrix, so ∇z_1 (the last adjoint step) is one `n × d_1` by `d_1 × (d_2·n_in)` GEMM.
//! - Contracted Hessians `Σ_o λ_o ∇²y_o`: the exact decomposition
//!   `H = Σ_l Σ_k δ_{l,k} σ_l''(z_{l,k}) ∇z_{l,k} ∇z_{l,k}ᵀ`, where `δ_{l,k} = ∂(λ·y)/∂a_{l+1,k}`
//!   comes from one batched reverse sweep of vectors and `∇z_l` from the forward tangents.
//!
//! Repeated calls do not allocate once an [`MlpWorkspace`] has grown to the batch size: use
//! the `_with` methods with your own workspace, or the [`BatchModel`] methods, which borrow
//! one from a small pool inside the [`Mlp`].
//!
//! ```
//! use gemsmpc_core::mlp::{Activation, Mlp};
//! use gemsmpc_core::model::BatchModel;
//! // 2 -> 3 -> 1, tanh hidden layer.
//! let mlp = Mlp::new(
//!     &[2, 3, 1],
//!     vec![vec![1.0, 0.0, 0.0, 1.0, 1.0, -1.0], vec![1.0, 2.0, 3.0]],
//!     vec![vec![0.0; 3], vec![0.5]],
//!     vec![Activation::Tanh, Activation::Identity],
//! )?;
//! let x = [0.1, 0.2, -0.3, 0.4]; // two samples
//! let mut y = [0.0; 2];
//! mlp.forward(&x, 2, &mut y)?;
//! let expected = 0.5 + 0.1f64.tanh() + 2.0 * 0.2f64.tanh() + 3.0 * (-0.1f64).tanh();
//! assert!((y[0] - expected).abs() < 1e-14);
//! # Ok::<(), gemsmpc_core::Error>(())
//! ```

mod activation;
mod tangents;

use std::sync::{Mutex, PoisonError};

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

use crate::error::check_finite;
use crate::model::BatchModel;
use crate::vmath::slices::{
    add_column_dots, cm_from_rm, mul_assign, mul_into, rm_from_cm, scale_into, LANES,
};
use crate::{Error, Result};
pub use activation::Activation;
use activation::{act_slice0, act_slice1, act_slice2};
use tangents::{tangent_pass_dispatch, TangentPass, MAX_FUSED_IN};

/// Reusable scratch memory of the `_with` methods of [`Mlp`].
///
/// Buffers grow to the largest batch chunk seen and are then reused without allocation. One
/// workspace may serve several MLPs (it grows to the largest).
///
/// Internal layout (why: every elementwise step is then a long contiguous loop over
/// samples): per-layer arrays are column-major `(n, d)`; stacked tangents are column-major
/// `(n_in·n, d)` with row `i·n + j` for input direction `i` and sample `j`.
#[derive(Debug, Default, Clone)]
pub struct MlpWorkspace {
    /// Per layer: pre-activations, overwritten in place by the post-activations.
    act: Vec<Vec<f64>>,
    /// Per layer: σ'(z_l).
    d1: Vec<Vec<f64>>,
    /// Per layer: σ''(z_l).
    d2: Vec<Vec<f64>>,
    /// Per layer: adjoints δ_l of a_{l+1}, then the curvature weights δ_l ⊙ σ''(z_l).
    adj: Vec<Vec<f64>>,
    /// δ_l ⊙ σ'(z_l), the adjoint of z_l.
    zeta: Vec<f64>,
    /// Ping-pong buffers of the stacked tangents (forward) or adjoints (reverse) of a layer.
    tan: [Vec<f64>; 2],
    /// Curvature-weighted tangents of one input direction, `(n, d)`.
    tmp: Vec<f64>,
    /// Hessian lower triangles, `(n, n_in(n_in+1)/2)` column-major.
    hacc: Vec<f64>,
}

impl MlpWorkspace {
    /// An empty workspace; it grows on first use.
    pub fn new() -> Self {
        Self::default()
    }

    fn prepare(&mut self, n_layers: usize) {
        for v in [&mut self.act, &mut self.d1, &mut self.d2, &mut self.adj] {
            if v.len() < n_layers {
                v.resize_with(n_layers, Vec::new);
            }
        }
    }
}

/// Slice `v[..len]`, growing `v` first if needed.
fn grown(v: &mut Vec<f64>, len: usize) -> &mut [f64] {
    if v.len() < len {
        v.resize(len, 0.0);
    }
    &mut v[..len]
}

/// Output slots of [`Mlp::evaluate_with`]; `None` skips an output.
///
/// Shapes for `n` samples: `y` (n, n_out), `jac` (n, n_out, n_in), `hess` (n, n_in, n_in).
#[derive(Debug, Default)]
pub struct MlpOutputs<'a> {
    /// Outputs, (n, n_out).
    pub y: Option<&'a mut [f64]>,
    /// Input Jacobians, (n, n_out, n_in).
    pub jac: Option<&'a mut [f64]>,
    /// Contracted Hessians Σ_o λ_o ∇²y_o, (n, n_in, n_in); needs `lambda`.
    pub hess: Option<&'a mut [f64]>,
}

/// A multilayer perceptron with analytic first and second input derivatives.
///
/// Weights are stored as given (row-major `(d_{l+1}, d_l)`, torch's `nn.Linear.weight`).
/// Cloning copies the parameters; each clone has its own workspace pool.
#[derive(Debug)]
pub struct Mlp {
    dims: Vec<usize>,
    weights: Vec<Vec<f64>>,
    biases: Vec<Vec<f64>>,
    activations: Vec<Activation>,
    /// `p0[k·P + p] = W_0[k,i1] W_0[k,i2]` for the pairs p = (i1 >= i2), P = n_in(n_in+1)/2:
    /// the first layer's tangents are the same for every sample, so its Hessian term is
    /// one GEMM of the curvature weights with `p0`.
    p0: Vec<f64>,
    /// `m1[k, m·n_in + i] = W_0[k,i] W_1[m,k]`, row-major (d_1, d_2·n_in), when small enough:
    /// then ∇z_1 = σ'(z_0) · m1 is one wide GEMM whose output is already in the stacked
    /// tangent layout (no scaled copy of W_0 per sample). Empty if not used.
    m1: Vec<f64>,
    /// With an Identity output layer, `mrev[k, m·n_out + o] = W_{L-1}[o,k] W_{L-2}[k,m]`,
    /// row-major (d_{L-1}, d_{L-2}·n_out): the same trick for the reverse-mode Jacobian.
    /// Empty if not used.
    mrev: Vec<f64>,
    /// First and last layer with curvature, if any.
    curved: Option<(usize, usize)>,
    /// Workspaces of the [`BatchModel`] methods (which take `&self`).
    pool: Mutex<Vec<MlpWorkspace>>,
}

impl Clone for Mlp {
    fn clone(&self) -> Self {
        Mlp {
            dims: self.dims.clone(),
            weights: self.weights.clone(),
            biases: self.biases.clone(),
            activations: self.activations.clone(),
            p0: self.p0.clone(),
            m1: self.m1.clone(),
            mrev: self.mrev.clone(),
            curved: self.curved,
            pool: Mutex::new(Vec::new()),
        }
    }
}

/// Rows of the stacked tangent matrices per batch chunk: keeps the working set in L2 and
/// bounds memory for large batches. The 155-sample OCP batches fit in one chunk.
const CHUNK_ROWS: usize = 1024;

/// Largest precomputed first-layer product [`Mlp`]`::m1` (8 MB).
const MAX_M1_LEN: usize = 1 << 20;

/// Whether `f64::mul_add` is a native instruction in the portable build.
const NATIVE_FMA: bool = cfg!(any(target_arch = "aarch64", target_feature = "fma"));

/// What one chunk evaluation computes; lengths already validated.
struct Chunk<'a> {
    x: &'a [f64],
    n: usize,
    lambda: Option<&'a [f64]>,
    y: Option<&'a mut [f64]>,
    jac: Option<&'a mut [f64]>,
    hess: Option<&'a mut [f64]>,
}

/// Index of the pair (i1, i2), i2 <= i1, in the packed lower triangle.
#[inline(always)]
pub(crate) fn pair(i1: usize, i2: usize) -> usize {
    i1 * (i1 + 1) / 2 + i2
}

impl Mlp {
    /// Builds an MLP from layer widths `dims = [n_in, h_1, ..., n_out]`, row-major weights
    /// `weights[l]` of shape `(dims[l+1], dims[l])`, biases `biases[l]` of length `dims[l+1]`
    /// and `activations[l]` applied after layer `l` (normally `Identity` for the last).
    ///
    /// # Errors
    /// - [`Error::InvalidArgument`] if there is no layer, a width is zero, or the numbers of
    ///   weights, biases and activations differ from `dims.len() - 1`.
    /// - [`Error::Shape`] if a weight or bias has the wrong length.
    /// - [`Error::NonFinite`] if a weight or bias is NaN or infinite.
    pub fn new(
        dims: &[usize],
        weights: Vec<Vec<f64>>,
        biases: Vec<Vec<f64>>,
        activations: Vec<Activation>,
    ) -> Result<Mlp> {
        if dims.len() < 2 {
            return Err(Error::InvalidArgument(format!(
                "an MLP needs at least one layer: dims must have >= 2 entries, got {dims:?}"
            )));
        }
        if let Some(i) = dims.iter().position(|&d| d == 0) {
            return Err(Error::InvalidArgument(format!(
                "layer widths must be positive, dims[{i}] = 0 in {dims:?}"
            )));
        }
        let n_layers = dims.len() - 1;
        for (what, len) in [
            ("weights", weights.len()),
            ("biases", biases.len()),
            ("activations", activations.len()),
        ] {
            if len != n_layers {
                return Err(Error::InvalidArgument(format!(
                    "{what}: expected {n_layers} entries (one per layer of dims {dims:?}), got {len}"
                )));
            }
        }
        for l in 0..n_layers {
            let (din, dout) = (dims[l], dims[l + 1]);
            let len = din.checked_mul(dout).ok_or_else(|| {
                Error::InvalidArgument(format!("layer {l} of size {dout} x {din} is too large"))
            })?;
            check_param(
                &format!("weights[{l}]"),
                &weights[l],
                len,
                format!("({dout}, {din}) = {len} values"),
                format!("{} values", weights[l].len()),
            )?;
            check_param(
                &format!("biases[{l}]"),
                &biases[l],
                dout,
                format!("({dout},)"),
                format!("({},)", biases[l].len()),
            )?;
        }
        let (n_in, d1) = (dims[0], dims[1]);
        let np = n_in * (n_in + 1) / 2;
        let mut p0 = vec![0.0; d1 * np];
        for k in 0..d1 {
            let w = &weights[0][k * n_in..(k + 1) * n_in];
            for i1 in 0..n_in {
                for i2 in 0..=i1 {
                    p0[k * np + pair(i1, i2)] = w[i1] * w[i2];
                }
            }
        }
        let mut m1 = Vec::new();
        if n_layers >= 2 && n_in.saturating_mul(d1).saturating_mul(dims[2]) <= MAX_M1_LEN {
            let d2 = dims[2];
            m1 = vec![0.0; d1 * d2 * n_in];
            for k in 0..d1 {
                for m in 0..d2 {
                    let w1 = weights[1][m * d1 + k];
                    for i in 0..n_in {
                        m1[k * d2 * n_in + m * n_in + i] = weights[0][k * n_in + i] * w1;
                    }
                }
            }
        }
        let mut mrev = Vec::new();
        let n_out = dims[n_layers];
        if n_layers >= 2 && activations[n_layers - 1] == Activation::Identity {
            let (dl, dm) = (dims[n_layers - 1], dims[n_layers - 2]);
            if n_out.saturating_mul(dl).saturating_mul(dm) <= MAX_M1_LEN {
                let (wl, wm) = (&weights[n_layers - 1], &weights[n_layers - 2]);
                mrev = vec![0.0; dl * dm * n_out];
                for k in 0..dl {
                    for m in 0..dm {
                        for o in 0..n_out {
                            mrev[k * dm * n_out + m * n_out + o] = wl[o * dl + k] * wm[k * dm + m];
                        }
                    }
                }
            }
        }
        let first = activations.iter().position(|a| a.has_curvature());
        let last = activations.iter().rposition(|a| a.has_curvature());
        Ok(Mlp {
            dims: dims.to_vec(),
            weights,
            biases,
            activations,
            p0,
            m1,
            mrev,
            curved: first.zip(last),
            pool: Mutex::new(Vec::new()),
        })
    }

    /// Layer widths `[n_in, h_1, ..., n_out]`.
    pub fn dims(&self) -> &[usize] {
        &self.dims
    }

    /// Number of affine layers (`dims().len() - 1`).
    pub fn n_layers(&self) -> usize {
        self.dims.len() - 1
    }

    /// Row-major weights, `weights()[l]` of shape `(dims[l+1], dims[l])`.
    pub fn weights(&self) -> &[Vec<f64>] {
        &self.weights
    }

    /// Biases, `biases()[l]` of length `dims[l+1]`.
    pub fn biases(&self) -> &[Vec<f64>] {
        &self.biases
    }

    /// Activations, one per layer.
    pub fn activations(&self) -> &[Activation] {
        &self.activations
    }

    /// Outputs `y` (n, n_out) for inputs `x` (n, n_in), using `ws` for scratch.
    ///
    /// # Errors
    /// [`Error::Shape`] on a length mismatch, [`Error::NonFinite`] if `x` has NaN/inf.
    pub fn forward_with(
        &self,
        ws: &mut MlpWorkspace,
        x: &[f64],
        n: usize,
        y: &mut [f64],
    ) -> Result<()> {
        let out = MlpOutputs {
            y: Some(y),
            ..MlpOutputs::default()
        };
        self.evaluate_with(ws, x, n, None, out)
    }

    /// Outputs `y` (n, n_out) and Jacobians `jac` (n, n_out, n_in), `jac[j,o,i] = ∂y_o/∂x_i`.
    ///
    /// # Errors
    /// [`Error::Shape`] on a length mismatch, [`Error::NonFinite`] if `x` has NaN/inf.
    pub fn forward_jacobian_with(
        &self,
        ws: &mut MlpWorkspace,
        x: &[f64],
        n: usize,
        y: &mut [f64],
        jac: &mut [f64],
    ) -> Result<()> {
        let out = MlpOutputs {
            y: Some(y),
            jac: Some(jac),
            hess: None,
        };
        self.evaluate_with(ws, x, n, None, out)
    }

    /// Contracted Hessians `hess[j] = Σ_o lambda[j,o] ∇²y_o(x_j)`, (n, n_in, n_in), symmetric
    /// with both triangles filled; `lambda` is (n, n_out).
    ///
    /// # Errors
    /// [`Error::Shape`] on a length mismatch, [`Error::NonFinite`] if `x` or `lambda` has
    /// NaN/inf.
    pub fn hessian_contracted_with(
        &self,
        ws: &mut MlpWorkspace,
        x: &[f64],
        n: usize,
        lambda: &[f64],
        hess: &mut [f64],
    ) -> Result<()> {
        let out = MlpOutputs {
            hess: Some(hess),
            ..MlpOutputs::default()
        };
        self.evaluate_with(ws, x, n, Some(lambda), out)
    }

    /// Outputs, Jacobians and contracted Hessians in one pass (shapes as in
    /// [`Mlp::forward_jacobian_with`] and [`Mlp::hessian_contracted_with`]). Cheaper than the
    /// separate calls: the forward pass is shared and the Jacobian is a by-product of the
    /// Hessian's forward tangents. Uses a pooled workspace; see [`Mlp::evaluate_with`] to pass
    /// your own.
    ///
    /// # Errors
    /// As [`Mlp::hessian_contracted_with`].
    pub fn forward_jacobian_hessian(
        &self,
        x: &[f64],
        n: usize,
        lambda: &[f64],
        y: &mut [f64],
        jac: &mut [f64],
        hess: &mut [f64],
    ) -> Result<()> {
        let out = MlpOutputs {
            y: Some(y),
            jac: Some(jac),
            hess: Some(hess),
        };
        self.with_pooled(|ws| self.evaluate_with(ws, x, n, Some(lambda), out))
    }

    /// The general entry point: computes whichever of `out.y`, `out.jac`, `out.hess` are
    /// given, for inputs `x` (n, n_in) and, for the Hessian, weights `lambda` (n, n_out).
    ///
    /// # Errors
    /// - [`Error::Shape`] on a length mismatch (or a batch so large its sizes overflow).
    /// - [`Error::InvalidArgument`] if `out.hess` is given without `lambda`.
    /// - [`Error::NonFinite`] if `x` or `lambda` has NaN/inf.
    pub fn evaluate_with(
        &self,
        ws: &mut MlpWorkspace,
        x: &[f64],
        n: usize,
        lambda: Option<&[f64]>,
        out: MlpOutputs<'_>,
    ) -> Result<()> {
        let (n_in, n_out) = (self.n_in(), self.n_out());
        check_len("x", x.len(), n, &[n_in])?;
        if let Some(lam) = lambda {
            check_len("lambda", lam.len(), n, &[n_out])?;
        }
        let MlpOutputs {
            mut y,
            mut jac,
            mut hess,
        } = out;
        if let Some(y) = &y {
            check_len("y", y.len(), n, &[n_out])?;
        }
        if let Some(jac) = &jac {
            check_len("jac", jac.len(), n, &[n_out, n_in])?;
        }
        if let Some(hess) = &hess {
            check_len("hess", hess.len(), n, &[n_in, n_in])?;
            if lambda.is_none() {
                return Err(Error::InvalidArgument(
                    "the contracted Hessian needs lambda".into(),
                ));
            }
        }
        check_finite("x", x)?;
        if let Some(lam) = lambda {
            check_finite("lambda", lam)?;
        }
        let chunk = (CHUNK_ROWS / n_in.max(n_out)).clamp(16, 512);
        let mut start = 0;
        while start < n {
            let m = chunk.min(n - start);
            let end = start + m;
            let c = Chunk {
                x: &x[start * n_in..end * n_in],
                n: m,
                lambda: lambda.map(|l| &l[start * n_out..end * n_out]),
                y: y.as_deref_mut().map(|v| &mut v[start * n_out..end * n_out]),
                jac: jac
                    .as_deref_mut()
                    .map(|v| &mut v[start * n_out * n_in..end * n_out * n_in]),
                hess: hess
                    .as_deref_mut()
                    .map(|v| &mut v[start * n_in * n_in..end * n_in * n_in]),
            };
            self.eval_chunk(ws, c);
            start = end;
        }
        Ok(())
    }

    /// [`Mlp::evaluate_with`] with a workspace from the internal pool.
    ///
    /// # Errors
    /// As [`Mlp::evaluate_with`].
    pub fn evaluate(
        &self,
        x: &[f64],
        n: usize,
        lambda: Option<&[f64]>,
        out: MlpOutputs<'_>,
    ) -> Result<()> {
        self.with_pooled(|ws| self.evaluate_with(ws, x, n, lambda, out))
    }

    /// Runs `f` with a workspace from the pool (a new one if all are in use).
    fn with_pooled<R>(&self, f: impl FnOnce(&mut MlpWorkspace) -> R) -> R {
        let ws = self
            .pool
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .pop();
        let mut ws = ws.unwrap_or_default();
        let r = f(&mut ws);
        self.pool
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .push(ws);
        r
    }

    /// Dispatches to the best build of the kernel for this CPU, capped by `GEMSMPC_SIMD`
    /// ([`crate::simd`]).
    fn eval_chunk(&self, ws: &mut MlpWorkspace, c: Chunk<'_>) {
        #[cfg(target_arch = "x86_64")]
        {
            use crate::simd::SimdLevel;
            match crate::simd::level() {
                SimdLevel::Avx512 => {
                    // SAFETY: level() is at most the detected level, and Avx512 is detected
                    // only with avx512f, avx512dq, avx2 and fma available.
                    unsafe { self.eval_chunk_avx512(ws, c) };
                    return;
                }
                SimdLevel::Avx2 => {
                    // SAFETY: as above (Avx2 needs avx2 and fma).
                    unsafe { self.eval_chunk_avx2(ws, c) };
                    return;
                }
                SimdLevel::Portable => {}
            }
        }
        self.eval_chunk_impl::<NATIVE_FMA, 4>(ws, c);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn eval_chunk_avx2(&self, ws: &mut MlpWorkspace, c: Chunk<'_>) {
        self.eval_chunk_impl::<true, 4>(ws, c);
        // faer's AVX-512 GEMM kernels return with dirty upper register halves; without this,
        // every legacy-SSE instruction of the caller (libm, most of the binary) pays a
        // transition penalty (measured: libm tanh 18 ns -> 226 ns).
        std::arch::x86_64::_mm256_zeroupper();
    }

    /// The AVX-512 build: 8 lanes for the activations (their divisions dominate).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512dq,avx2,fma")]
    fn eval_chunk_avx512(&self, ws: &mut MlpWorkspace, c: Chunk<'_>) {
        self.eval_chunk_impl::<true, 8>(ws, c);
        std::arch::x86_64::_mm256_zeroupper();
    }

    /// One chunk, all requested outputs. Inlined into the multiversioned callers so that the
    /// elementwise loops are vectorized for the dispatched target; `F`: use fused mul-add;
    /// `W`: samples per register block of the fused tangent pass (the SIMD width).
    #[inline(always)]
    fn eval_chunk_impl<const F: bool, const W: usize>(&self, ws: &mut MlpWorkspace, c: Chunk<'_>) {
        let Chunk {
            x,
            n,
            lambda,
            y,
            jac,
            hess,
        } = c;
        if n == 0 {
            return;
        }
        // Internal arrays have ld >= n rows so that every column is whole SIMD blocks; the
        // padding rows hold finite junk that never reaches an output.
        let ld = n.next_multiple_of(LANES);
        let nl = self.n_layers();
        let n_out = self.n_out();
        let want_hess = hess.is_some() && self.curved.is_some();
        let want_d1 = jac.is_some() || want_hess;
        ws.prepare(nl);

        // Forward pass: a_{l+1} = σ(a_l W_lᵀ + b_l), with σ' and σ'' where needed.
        for l in 0..nl {
            let (din, dout) = (self.dims[l], self.dims[l + 1]);
            let (prev, cur) = ws.act.split_at_mut(l);
            let za = grown(&mut cur[0], ld * dout);
            for (col, &b) in za.chunks_exact_mut(ld).zip(&self.biases[l]) {
                col.fill(b);
            }
            let w = MatRef::from_row_major_slice(&self.weights[l], dout, din).transpose();
            match prev.last() {
                Some(a) => matmul(
                    MatMut::from_column_major_slice_mut(za, ld, dout),
                    Accum::Add,
                    MatRef::from_column_major_slice(&a[..ld * din], ld, din),
                    w,
                    1.0,
                    Par::Seq,
                ),
                None => matmul(
                    MatMut::from_column_major_slice_with_stride_mut(za, n, dout, ld),
                    Accum::Add,
                    MatRef::from_row_major_slice(x, n, din),
                    w,
                    1.0,
                    Par::Seq,
                ),
            }
            let act = self.activations[l];
            if want_hess && act.has_curvature() {
                let d1 = grown(&mut ws.d1[l], ld * dout);
                let d2 = grown(&mut ws.d2[l], ld * dout);
                act_slice2::<F>(act, za, d1, d2);
            } else if want_d1 {
                act_slice1::<F>(act, za, grown(&mut ws.d1[l], ld * dout));
            } else {
                act_slice0::<F>(act, za);
            }
        }
        if let Some(y) = y {
            rm_from_cm(y, &ws.act[nl - 1][..ld * n_out], n, n_out, ld);
        }

        match (hess, lambda, self.curved) {
            (Some(hess), Some(lambda), Some((first, last))) => {
                self.backward_adjoints(ws, n, ld, lambda, first);
                let end = if jac.is_some() { nl - 1 } else { last };
                self.forward_tangents::<F, W>(ws, n, ld, end, Some(hess), jac);
            }
            (hess, _, _) => {
                // Without curvature the map is piecewise affine: zero Hessian.
                if let Some(hess) = hess {
                    hess.fill(0.0);
                }
                if let Some(jac) = jac {
                    self.jacobian_only::<F, W>(ws, n, ld, jac);
                }
            }
        }
    }

    /// Jacobian by whichever mode needs fewer flops.
    #[inline(always)]
    fn jacobian_only<const F: bool, const W: usize>(
        &self,
        ws: &mut MlpWorkspace,
        n: usize,
        ld: usize,
        jac: &mut [f64],
    ) {
        let (n_in, n_out) = (self.n_in(), self.n_out());
        let d = &self.dims;
        let fwd: usize = d[1..].windows(2).map(|w| w[0] * w[1]).sum();
        let rev: usize = d[..d.len() - 1].windows(2).map(|w| w[0] * w[1]).sum();
        if n_out * rev < n_in * fwd {
            self.reverse_jacobian(ws, n, ld, jac);
        } else {
            self.forward_tangents::<F, W>(ws, n, ld, self.n_layers() - 1, None, Some(jac));
        }
    }

    /// Reverse sweep of the vectors δ_l = ∂(λ·y)/∂a_{l+1} down to layer `first`, leaving the
    /// curvature weights δ_l ⊙ σ''(z_l) in `ws.adj[l]` for the layers with curvature.
    #[inline(always)]
    fn backward_adjoints(
        &self,
        ws: &mut MlpWorkspace,
        n: usize,
        ld: usize,
        lambda: &[f64],
        first: usize,
    ) {
        let nl = self.n_layers();
        let n_out = self.n_out();
        cm_from_rm(grown(&mut ws.adj[nl - 1], ld * n_out), lambda, n, n_out, ld);
        for l in (first + 1..nl).rev() {
            let (din, dout) = (self.dims[l], self.dims[l + 1]);
            let (lower, upper) = ws.adj.split_at_mut(l);
            let zeta = grown(&mut ws.zeta, ld * dout);
            mul_into(zeta, &upper[0][..ld * dout], &ws.d1[l][..ld * dout]);
            matmul(
                MatMut::from_column_major_slice_mut(grown(&mut lower[l - 1], ld * din), ld, din),
                Accum::Replace,
                MatRef::from_column_major_slice(zeta, ld, dout),
                MatRef::from_row_major_slice(&self.weights[l], dout, din),
                1.0,
                Par::Seq,
            );
        }
        for l in first..nl {
            if self.activations[l].has_curvature() {
                let len = ld * self.dims[l + 1];
                mul_assign(&mut ws.adj[l][..len], &ws.d2[l][..len]);
            }
        }
    }

    /// Forward tangents ∇z_l for l = 0..=end (∇z_0 = W_0 is not materialized). Adds the
    /// curvature terms of the layers with curvature to `hess`, and extracts `jac` when `end`
    /// is the last layer.
    #[inline(always)]
    fn forward_tangents<const F: bool, const W: usize>(
        &self,
        ws: &mut MlpWorkspace,
        n: usize,
        ld: usize,
        end: usize,
        hess: Option<&mut [f64]>,
        mut jac: Option<&mut [f64]>,
    ) {
        let MlpWorkspace {
            d1,
            adj,
            tan,
            tmp,
            hacc,
            ..
        } = ws;
        let n_in = self.n_in();
        let nl = self.n_layers();
        let nn = n_in * ld;
        let np = n_in * (n_in + 1) / 2;
        let mut hacc = hess.is_some().then(|| {
            let h = grown(hacc, ld * np);
            h.fill(0.0);
            h
        });
        let w0 = &self.weights[0];
        // tan[cur] holds ∇z_l, (nn, d) column-major, for l >= 1.
        let mut cur = 0;
        for l in 0..=end {
            let d = self.dims[l + 1];
            let curved = self.activations[l].has_curvature();
            let d1l = &d1[l][..ld * d];
            if l == 0 {
                if let (Some(h), true) = (hacc.as_deref_mut(), curved) {
                    matmul(
                        MatMut::from_column_major_slice_mut(h, ld, np),
                        Accum::Add,
                        MatRef::from_column_major_slice(&adj[0][..ld * d], ld, d),
                        MatRef::from_row_major_slice(&self.p0, d, np),
                        1.0,
                        Par::Seq,
                    );
                }
                if l == nl - 1 {
                    if let Some(jac) = jac.as_deref_mut() {
                        jacobian_from_w0(jac, w0, d1l, n, ld, n_in, d);
                    }
                }
            } else {
                let scale = l != end;
                if n_in <= MAX_FUSED_IN {
                    // One pass over ∇z_l: curvature terms and the σ' scaling for the next GEMM.
                    let g = &mut tan[cur][..nn * d];
                    let with_h = curved && hacc.is_some();
                    let c = if with_h { &adj[l][..ld * d] } else { &[][..] };
                    let p = TangentPass {
                        g,
                        ld,
                        d,
                        c,
                        d1: if scale { d1l } else { &[][..] },
                        acc: hacc.as_deref_mut().filter(|_| with_h),
                    };
                    tangent_pass_dispatch::<F, W>(p, n_in);
                } else {
                    let g = &tan[cur][..nn * d];
                    if let (Some(h), true) = (hacc.as_deref_mut(), curved) {
                        let c = &adj[l][..ld * d];
                        let t = grown(tmp, ld * d);
                        for i1 in 0..n_in {
                            for k in 0..d {
                                let ck = &c[k * ld..(k + 1) * ld];
                                let gk = &g[k * nn + i1 * ld..][..ld];
                                mul_into(&mut t[k * ld..(k + 1) * ld], ck, gk);
                            }
                            for i2 in 0..=i1 {
                                let acc = &mut h[pair(i1, i2) * ld..][..ld];
                                add_column_dots::<F>(acc, t, ld, &g[i2 * ld..], nn, d);
                            }
                        }
                    }
                }
                let g = &tan[cur][..nn * d];
                if l == nl - 1 {
                    if let Some(jac) = jac.as_deref_mut() {
                        // jac[j, o, i] = σ'(z_{L-1})[j, o] ∇z_{L-1}[o][i, j].
                        for (jj, j) in jac.chunks_exact_mut(d * n_in).zip(0..n) {
                            for o in 0..d {
                                let s = d1l[o * ld + j];
                                for i in 0..n_in {
                                    jj[o * n_in + i] = s * g[o * nn + i * ld + j];
                                }
                            }
                        }
                    }
                }
            }
            if l == end {
                break;
            }
            // S_l = ∇z_l ⊙ σ'(z_l) (broadcast over directions), then ∇z_{l+1} = S_l W_{l+1}ᵀ.
            let [t0, t1] = tan;
            let (src, dst) = if cur == 0 { (t0, t1) } else { (t1, t0) };
            let dn = self.dims[l + 2];
            if l == 0 && !self.m1.is_empty() {
                matmul(
                    MatMut::from_column_major_slice_mut(grown(dst, nn * dn), ld, dn * n_in),
                    Accum::Replace,
                    MatRef::from_column_major_slice(d1l, ld, d),
                    MatRef::from_row_major_slice(&self.m1, d, dn * n_in),
                    1.0,
                    Par::Seq,
                );
                cur = 1 - cur;
                continue;
            }
            let s = grown(src, nn * d);
            if l == 0 || n_in > MAX_FUSED_IN {
                for k in 0..d {
                    let dk = &d1l[k * ld..(k + 1) * ld];
                    for i in 0..n_in {
                        let sk = &mut s[k * nn + i * ld..][..ld];
                        if l == 0 {
                            scale_into(sk, dk, w0[k * n_in + i]);
                        } else {
                            mul_assign(sk, dk);
                        }
                    }
                }
            }
            matmul(
                MatMut::from_column_major_slice_mut(grown(dst, nn * dn), nn, dn),
                Accum::Replace,
                MatRef::from_column_major_slice(s, nn, d),
                MatRef::from_row_major_slice(&self.weights[l + 1], dn, d).transpose(),
                1.0,
                Par::Seq,
            );
            cur = 1 - cur;
        }
        if let (Some(hess), Some(h)) = (hess, hacc) {
            for (hj, j) in hess.chunks_exact_mut(n_in * n_in).zip(0..n) {
                for i1 in 0..n_in {
                    for i2 in 0..=i1 {
                        let v = h[pair(i1, i2) * ld + j];
                        hj[i1 * n_in + i2] = v;
                        hj[i2 * n_in + i1] = v;
                    }
                }
            }
        }
    }

    /// Reverse-mode Jacobian: adjoints stacked as (n_out·n, d) column-major, row o·n + j.
    #[inline(always)]
    fn reverse_jacobian(&self, ws: &mut MlpWorkspace, n: usize, ld: usize, jac: &mut [f64]) {
        let nl = self.n_layers();
        let (n_in, n_out) = (self.n_in(), self.n_out());
        let last = nl - 1;
        let d1last = &ws.d1[last][..ld * n_out];
        if nl == 1 {
            jacobian_from_w0(jac, &self.weights[0], d1last, n, ld, n_in, n_out);
            return;
        }
        let m = n_out * ld;
        let [ra, rb] = &mut ws.tan;
        let (mut ra, mut rb) = (ra, rb);
        // ra: adjoints of a_top, (n_out·ld, d_top) column-major, row o·ld + j.
        let top = if self.mrev.is_empty() {
            // R[k][o, j] = σ'(z_{L-1})[j, o] W_{L-1}[o, k].
            let dl = self.dims[last];
            let w = &self.weights[last];
            let r = grown(ra, m * dl);
            for k in 0..dl {
                for o in 0..n_out {
                    let (dst, src) = (
                        &mut r[k * m + o * ld..][..ld],
                        &d1last[o * ld..(o + 1) * ld],
                    );
                    scale_into(dst, src, w[o * dl + k]);
                }
            }
            last
        } else {
            // Identity output: the adjoints of a_{L-2} are σ'(z_{L-2}) · mrev.
            let (dl, dm) = (self.dims[last], self.dims[last - 1]);
            matmul(
                MatMut::from_column_major_slice_mut(grown(ra, m * dm), ld, dm * n_out),
                Accum::Replace,
                MatRef::from_column_major_slice(&ws.d1[last - 1][..ld * dl], ld, dl),
                MatRef::from_row_major_slice(&self.mrev, dl, dm * n_out),
                1.0,
                Par::Seq,
            );
            last - 1
        };
        for l in (0..top).rev() {
            let (din, dout) = (self.dims[l], self.dims[l + 1]);
            let r = &mut ra[..m * dout];
            let d1l = &ws.d1[l][..ld * dout];
            for k in 0..dout {
                for o in 0..n_out {
                    mul_assign(&mut r[k * m + o * ld..][..ld], &d1l[k * ld..(k + 1) * ld]);
                }
            }
            matmul(
                MatMut::from_column_major_slice_mut(grown(rb, m * din), m, din),
                Accum::Replace,
                MatRef::from_column_major_slice(r, m, dout),
                MatRef::from_row_major_slice(&self.weights[l], dout, din),
                1.0,
                Par::Seq,
            );
            std::mem::swap(&mut ra, &mut rb);
        }
        // ra: (n_out·ld, n_in) column-major.
        let r = &ra[..m * n_in];
        for (jj, j) in jac.chunks_exact_mut(n_out * n_in).zip(0..n) {
            for o in 0..n_out {
                for i in 0..n_in {
                    jj[o * n_in + i] = r[i * m + o * ld + j];
                }
            }
        }
    }
}

/// Single-layer Jacobian `jac[j, o, i] = σ'[o][j] W_0[o, i]`, σ' column-major (ld, d).
#[inline(always)]
fn jacobian_from_w0(
    jac: &mut [f64],
    w0: &[f64],
    d1: &[f64],
    n: usize,
    ld: usize,
    n_in: usize,
    d: usize,
) {
    for (jj, j) in jac.chunks_exact_mut(d * n_in).zip(0..n) {
        for o in 0..d {
            let s = d1[o * ld + j];
            scale_into(
                &mut jj[o * n_in..(o + 1) * n_in],
                &w0[o * n_in..(o + 1) * n_in],
                s,
            );
        }
    }
}

/// A parameter array of `len` finite values, or an error naming it (`expected`, `got`: the
/// shapes for the message).
fn check_param(what: &str, v: &[f64], len: usize, expected: String, got: String) -> Result<()> {
    if v.len() != len {
        return Err(Error::shape(what, expected, got));
    }
    check_finite(what, v)
}

/// Checks `len == n · Π inner`, naming `what` and the expected shape.
fn check_len(what: &str, len: usize, n: usize, inner: &[usize]) -> Result<()> {
    let shape = std::iter::once(n)
        .chain(inner.iter().copied())
        .map(|d| d.to_string())
        .collect::<Vec<_>>()
        .join(", ");
    let expected = inner.iter().try_fold(n, |acc, &d| acc.checked_mul(d));
    match expected {
        Some(e) if e == len => Ok(()),
        Some(e) => Err(Error::shape(
            what,
            format!("({shape}) = {e} values"),
            format!("{len} values"),
        )),
        None => Err(Error::shape(
            what,
            format!("({shape}) (overflows)"),
            format!("{len} values"),
        )),
    }
}

impl BatchModel for Mlp {
    fn n_in(&self) -> usize {
        self.dims[0]
    }

    fn n_out(&self) -> usize {
        self.dims[self.dims.len() - 1]
    }

    fn forward(&self, x: &[f64], n: usize, y: &mut [f64]) -> Result<()> {
        self.with_pooled(|ws| self.forward_with(ws, x, n, y))
    }

    fn forward_jacobian(&self, x: &[f64], n: usize, y: &mut [f64], jac: &mut [f64]) -> Result<()> {
        self.with_pooled(|ws| self.forward_jacobian_with(ws, x, n, y, jac))
    }

    fn hessian_contracted(
        &self,
        x: &[f64],
        n: usize,
        lambda: &[f64],
        hess: &mut [f64],
    ) -> Result<()> {
        self.with_pooled(|ws| self.hessian_contracted_with(ws, x, n, lambda, hess))
    }
}

#[cfg(test)]
mod tests;
