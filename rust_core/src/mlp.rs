//! Batched multilayer perceptrons with analytic first and second input derivatives.
//!
//! An [`Mlp`] is a composition of affine maps and elementwise activations,
//! `z_l = W_l a_l + b_l`, `a_{l+1} = σ_l(z_l)`, `a_0 = x`, `y = a_L`. Every evaluation is
//! batched over `n` samples (rows of `x`) and the layer products run as GEMMs over the whole
//! batch (faer), so that the cost is that of a few small dense matrix products.
//!
//! - Jacobians: forward mode (tangents `∇z_l` stacked as an `(n·n_in) × width` matrix) or
//!   reverse mode (adjoints stacked as `(n·n_out) × width`), whichever needs fewer flops.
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

mod vmath;

use std::fmt;
use std::str::FromStr;
use std::sync::{Mutex, PoisonError};

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

use crate::error::check_finite;
use crate::model::BatchModel;
use crate::{Error, Result};

/// Elementwise activation function, applied after an affine layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Activation {
    /// σ(z) = z.
    Identity,
    /// σ(z) = max(z, 0); σ'(0) = 0 as in torch.
    Relu,
    /// σ(z) = tanh z.
    Tanh,
    /// σ(z) = ln(1 + e^z) (torch's `Softplus(beta=1)` without its linear cut-off above 20,
    /// which differs by at most 2.1e-9).
    Softplus,
    /// σ(z) = z / (1 + e^{-z}) (SiLU, swish).
    Silu,
}

impl Activation {
    /// All activations, in declaration order.
    pub const ALL: [Activation; 5] = [
        Activation::Identity,
        Activation::Relu,
        Activation::Tanh,
        Activation::Softplus,
        Activation::Silu,
    ];

    /// The lowercase name: `"identity"`, `"relu"`, `"tanh"`, `"softplus"`, `"silu"`.
    pub fn as_str(self) -> &'static str {
        match self {
            Activation::Identity => "identity",
            Activation::Relu => "relu",
            Activation::Tanh => "tanh",
            Activation::Softplus => "softplus",
            Activation::Silu => "silu",
        }
    }

    /// Whether σ'' is not identically zero (Identity and ReLU have no curvature).
    pub fn has_curvature(self) -> bool {
        !matches!(self, Activation::Identity | Activation::Relu)
    }

    /// σ(z).
    pub fn value(self, z: f64) -> f64 {
        self.eval0(z)
    }

    /// σ'(z).
    pub fn derivative(self, z: f64) -> f64 {
        self.eval1(z).1
    }

    /// σ''(z).
    pub fn second_derivative(self, z: f64) -> f64 {
        self.eval2(z).2
    }

    #[inline(always)]
    fn eval0(self, z: f64) -> f64 {
        match self {
            Activation::Identity => z,
            Activation::Relu => relu(z),
            Activation::Tanh => vmath::tanh(z),
            Activation::Softplus => vmath::softplus(z),
            Activation::Silu => z * vmath::sigmoid_pair(z).0,
        }
    }

    #[inline(always)]
    fn eval1(self, z: f64) -> (f64, f64) {
        match self {
            Activation::Identity => (z, 1.0),
            Activation::Relu => (relu(z), step(z)),
            Activation::Tanh => {
                let t = vmath::tanh(z);
                (t, 1.0 - t * t)
            }
            Activation::Softplus => (vmath::softplus(z), vmath::sigmoid_pair(z).0),
            Activation::Silu => {
                let (s, c) = vmath::sigmoid_pair(z);
                (z * s, s * (1.0 + z * c))
            }
        }
    }

    #[inline(always)]
    fn eval2(self, z: f64) -> (f64, f64, f64) {
        match self {
            Activation::Identity => (z, 1.0, 0.0),
            Activation::Relu => (relu(z), step(z), 0.0),
            Activation::Tanh => {
                let t = vmath::tanh(z);
                let d = 1.0 - t * t;
                (t, d, -2.0 * t * d)
            }
            Activation::Softplus => {
                let (s, c) = vmath::sigmoid_pair(z);
                (vmath::softplus(z), s, s * c)
            }
            Activation::Silu => {
                let (s, c) = vmath::sigmoid_pair(z);
                (z * s, s * (1.0 + z * c), s * c * (2.0 + z * (c - s)))
            }
        }
    }
}

#[inline(always)]
fn relu(z: f64) -> f64 {
    if z > 0.0 {
        z
    } else {
        0.0
    }
}

#[inline(always)]
fn step(z: f64) -> f64 {
    if z > 0.0 {
        1.0
    } else {
        0.0
    }
}

impl FromStr for Activation {
    type Err = Error;

    /// Parses the lowercase name (see [`Activation::as_str`]).
    ///
    /// # Errors
    /// [`Error::InvalidArgument`] for an unknown name.
    fn from_str(s: &str) -> Result<Self> {
        Activation::ALL
            .into_iter()
            .find(|a| a.as_str() == s)
            .ok_or_else(|| {
                Error::InvalidArgument(format!(
                    "unknown activation {s:?}; expected one of identity, relu, tanh, softplus, silu"
                ))
            })
    }
}

impl fmt::Display for Activation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Reusable scratch memory of the `_with` methods of [`Mlp`].
///
/// Buffers grow to the largest batch chunk seen and are then reused without allocation. One
/// workspace may serve several MLPs (it grows to the largest).
#[derive(Debug, Default, Clone)]
pub struct MlpWorkspace {
    /// Per layer: pre-activations, overwritten in place by the post-activations `(n, d_{l+1})`.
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
    /// One row of curvature-weighted tangents.
    row: Vec<f64>,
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
    /// W_0ᵀ, (n_in, d_1): the tangents ∇z_0 of every sample, one row per input direction.
    w0t: Vec<f64>,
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
            w0t: self.w0t.clone(),
            curved: self.curved,
            pool: Mutex::new(Vec::new()),
        }
    }
}

/// Rows of the stacked tangent matrices per batch chunk: keeps the working set in L2 and
/// bounds memory for large batches. The 155-sample OCP batches fit in one chunk.
const CHUNK_ROWS: usize = 1024;

/// What one chunk evaluation computes; lengths already validated.
struct Chunk<'a> {
    x: &'a [f64],
    n: usize,
    lambda: Option<&'a [f64]>,
    y: Option<&'a mut [f64]>,
    jac: Option<&'a mut [f64]>,
    hess: Option<&'a mut [f64]>,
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
            let what = format!("weights[{l}]");
            if weights[l].len() != len {
                return Err(Error::shape(
                    what,
                    format!("({dout}, {din}) = {len} values"),
                    format!("{} values", weights[l].len()),
                ));
            }
            check_finite(&what, &weights[l])?;
            let what = format!("biases[{l}]");
            if biases[l].len() != dout {
                return Err(Error::shape(
                    what,
                    format!("({dout},)"),
                    format!("({},)", biases[l].len()),
                ));
            }
            check_finite(&what, &biases[l])?;
        }
        let (n_in, d1) = (dims[0], dims[1]);
        let mut w0t = vec![0.0; n_in * d1];
        for k in 0..d1 {
            for i in 0..n_in {
                w0t[i * d1 + k] = weights[0][k * n_in + i];
            }
        }
        let first = activations.iter().position(|a| a.has_curvature());
        let last = activations.iter().rposition(|a| a.has_curvature());
        Ok(Mlp {
            dims: dims.to_vec(),
            weights,
            biases,
            activations,
            w0t,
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
    /// separate calls: the Jacobian is a by-product of the Hessian's forward tangents.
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

    /// Dispatches to the AVX2 build of the kernel when the CPU has it.
    fn eval_chunk(&self, ws: &mut MlpWorkspace, c: Chunk<'_>) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 is available (checked just above).
            unsafe { self.eval_chunk_avx2(ws, c) };
            return;
        }
        self.eval_chunk_impl(ws, c);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn eval_chunk_avx2(&self, ws: &mut MlpWorkspace, c: Chunk<'_>) {
        self.eval_chunk_impl(ws, c);
        // faer's AVX-512 GEMM kernels return with dirty upper register halves; without this,
        // every legacy-SSE instruction of the caller (libm, most of the binary) pays a
        // transition penalty (measured: libm tanh 18 ns -> 226 ns).
        std::arch::x86_64::_mm256_zeroupper();
    }

    /// One chunk, all requested outputs. Inlined into the multiversioned callers so that the
    /// elementwise loops are vectorized for the dispatched target.
    #[inline(always)]
    fn eval_chunk_impl(&self, ws: &mut MlpWorkspace, c: Chunk<'_>) {
        let Chunk {
            x,
            n,
            lambda,
            y,
            jac,
            hess,
        } = c;
        let nl = self.n_layers();
        let n_out = self.n_out();
        let want_hess = hess.is_some() && self.curved.is_some();
        let want_d1 = jac.is_some() || want_hess;
        ws.prepare(nl);

        // Forward pass: a_{l+1} = σ(a_l W_lᵀ + b_l), with σ' and σ'' where needed.
        for l in 0..nl {
            let (din, dout) = (self.dims[l], self.dims[l + 1]);
            let (prev, cur) = ws.act.split_at_mut(l);
            let input: &[f64] = match prev.last() {
                Some(a) => &a[..n * din],
                None => x,
            };
            let za = grown(&mut cur[0], n * dout);
            for row in za.chunks_exact_mut(dout) {
                row.copy_from_slice(&self.biases[l]);
            }
            gemm(
                za,
                Accum::Add,
                input,
                n,
                MatRef::from_row_major_slice(&self.weights[l], dout, din).transpose(),
            );
            let act = self.activations[l];
            if want_hess && act.has_curvature() {
                let d1 = grown(&mut ws.d1[l], n * dout);
                let d2 = grown(&mut ws.d2[l], n * dout);
                act_slice2(act, za, d1, d2);
            } else if want_d1 {
                act_slice1(act, za, grown(&mut ws.d1[l], n * dout));
            } else {
                act_slice0(act, za);
            }
        }
        if let Some(y) = y {
            y.copy_from_slice(&ws.act[nl - 1][..n * n_out]);
        }

        match (hess, lambda, self.curved) {
            (Some(hess), Some(lambda), Some((first, last))) => {
                hess.fill(0.0);
                self.backward_adjoints(ws, n, lambda, first);
                let end = if jac.is_some() { nl - 1 } else { last };
                self.forward_tangents(ws, n, end, Some(hess), jac);
            }
            (hess, _, _) => {
                // Without curvature the map is piecewise affine: zero Hessian.
                if let Some(hess) = hess {
                    hess.fill(0.0);
                }
                if let Some(jac) = jac {
                    self.jacobian_only(ws, n, jac);
                }
            }
        }
    }

    /// Jacobian by whichever mode needs fewer flops.
    #[inline(always)]
    fn jacobian_only(&self, ws: &mut MlpWorkspace, n: usize, jac: &mut [f64]) {
        let (n_in, n_out) = (self.n_in(), self.n_out());
        let inner: usize = self.dims[1..].windows(2).map(|w| w[0] * w[1]).sum();
        let inner_rev: usize = self.dims[..self.dims.len() - 1]
            .windows(2)
            .map(|w| w[0] * w[1])
            .sum();
        if n_out * inner_rev < n_in * inner {
            self.reverse_jacobian(ws, n, jac);
        } else {
            self.forward_tangents(ws, n, self.n_layers() - 1, None, Some(jac));
        }
    }

    /// Reverse sweep of the vectors δ_l = ∂(λ·y)/∂a_{l+1} down to layer `first`, leaving the
    /// curvature weights δ_l ⊙ σ''(z_l) in `ws.adj[l]` for the layers with curvature.
    #[inline(always)]
    fn backward_adjoints(&self, ws: &mut MlpWorkspace, n: usize, lambda: &[f64], first: usize) {
        let nl = self.n_layers();
        grown(&mut ws.adj[nl - 1], lambda.len()).copy_from_slice(lambda);
        for l in (first + 1..nl).rev() {
            let (din, dout) = (self.dims[l], self.dims[l + 1]);
            let zeta = grown(&mut ws.zeta, n * dout);
            mul_into(zeta, &ws.adj[l][..n * dout], &ws.d1[l][..n * dout]);
            gemm(
                grown(&mut ws.adj[l - 1], n * din),
                Accum::Replace,
                zeta,
                n,
                MatRef::from_row_major_slice(&self.weights[l], dout, din),
            );
        }
        for l in first..nl {
            if self.activations[l].has_curvature() {
                let len = n * self.dims[l + 1];
                mul_assign(&mut ws.adj[l][..len], &ws.d2[l][..len]);
            }
        }
    }

    /// Forward tangents ∇z_l for l = 0..=end, stacked per sample as (n_in, d_{l+1}) blocks.
    /// Adds the curvature terms of layers with curvature to `hess` (then symmetrizes), and
    /// extracts `jac` from ∇z_{L-1} when `end` is the last layer.
    #[inline(always)]
    fn forward_tangents(
        &self,
        ws: &mut MlpWorkspace,
        n: usize,
        end: usize,
        mut hess: Option<&mut [f64]>,
        mut jac: Option<&mut [f64]>,
    ) {
        let n_in = self.n_in();
        let nl = self.n_layers();
        // ws.tan[cur] holds ∇z_l for l >= 1; ∇z_0 = W_0 for every sample (stride 0).
        let mut cur = 0;
        for l in 0..=end {
            let d = self.dims[l + 1];
            let block = n_in * d;
            {
                let (g, stride): (&[f64], usize) = if l == 0 {
                    (&self.w0t, 0)
                } else {
                    (&ws.tan[cur][..n * block], block)
                };
                if let Some(h) = hess.as_deref_mut() {
                    if self.activations[l].has_curvature() {
                        let c = &ws.adj[l][..n * d];
                        let row = grown(&mut ws.row, d);
                        for j in 0..n {
                            add_curvature(
                                &mut h[j * n_in * n_in..(j + 1) * n_in * n_in],
                                &g[j * stride..j * stride + block],
                                &c[j * d..(j + 1) * d],
                                row,
                                n_in,
                            );
                        }
                    }
                }
                if l == nl - 1 {
                    if let Some(jac) = jac.as_deref_mut() {
                        extract_jacobian(jac, g, stride, &ws.d1[l][..n * d], n, n_in, d);
                    }
                }
            }
            if l == end {
                break;
            }
            // S_l = ∇z_l ⊙ σ'(z_l) (row-broadcast per sample), then ∇z_{l+1} = S_l W_{l+1}ᵀ.
            let [t0, t1] = &mut ws.tan;
            let (src, dst) = if cur == 0 { (t0, t1) } else { (t1, t0) };
            let d1 = &ws.d1[l][..n * d];
            let s = grown(src, n * block);
            if l == 0 {
                for (sj, dj) in s.chunks_exact_mut(block).zip(d1.chunks_exact(d)) {
                    for (srow, wrow) in sj.chunks_exact_mut(d).zip(self.w0t.chunks_exact(d)) {
                        mul_into(srow, wrow, dj);
                    }
                }
            } else {
                for (sj, dj) in s.chunks_exact_mut(block).zip(d1.chunks_exact(d)) {
                    for srow in sj.chunks_exact_mut(d) {
                        mul_assign(srow, dj);
                    }
                }
            }
            let dn = self.dims[l + 2];
            gemm(
                grown(dst, n * n_in * dn),
                Accum::Replace,
                s,
                n * n_in,
                MatRef::from_row_major_slice(&self.weights[l + 1], dn, d).transpose(),
            );
            cur = 1 - cur;
        }
        if let Some(h) = hess {
            for hj in h.chunks_exact_mut(n_in * n_in) {
                for i1 in 0..n_in {
                    for i2 in 0..i1 {
                        hj[i2 * n_in + i1] = hj[i1 * n_in + i2];
                    }
                }
            }
        }
    }

    /// Reverse-mode Jacobian: adjoints stacked per sample as (n_out, d) blocks.
    #[inline(always)]
    fn reverse_jacobian(&self, ws: &mut MlpWorkspace, n: usize, jac: &mut [f64]) {
        let nl = self.n_layers();
        let n_out = self.n_out();
        let last = nl - 1;
        let dlast = self.dims[last];
        let d1 = &ws.d1[last][..n * n_out];
        let w = &self.weights[last];
        let [ra, rb] = &mut ws.tan;
        let (mut ra, mut rb) = (ra, rb);
        // R[(j,o), :] = σ'(z_{L-1})[j,o] W_{L-1}[o, :], the adjoints of a_{L-1}.
        let r: &mut [f64] = if nl == 1 {
            jac
        } else {
            grown(ra, n * n_out * dlast)
        };
        for (rj, dj) in r
            .chunks_exact_mut(n_out * dlast)
            .zip(d1.chunks_exact(n_out))
        {
            for ((row, wrow), &s) in rj
                .chunks_exact_mut(dlast)
                .zip(w.chunks_exact(dlast))
                .zip(dj)
            {
                scale_into(row, wrow, s);
            }
        }
        if nl == 1 {
            return;
        }
        let mut out = Some(jac);
        for l in (0..last).rev() {
            let (din, dout) = (self.dims[l], self.dims[l + 1]);
            let block = n_out * dout;
            let r = &mut ra[..n * block];
            let d1 = &ws.d1[l][..n * dout];
            for (rj, dj) in r.chunks_exact_mut(block).zip(d1.chunks_exact(dout)) {
                for row in rj.chunks_exact_mut(dout) {
                    mul_assign(row, dj);
                }
            }
            let wl = MatRef::from_row_major_slice(&self.weights[l], dout, din);
            if l == 0 {
                if let Some(jac) = out.take() {
                    gemm(jac, Accum::Replace, r, n * n_out, wl);
                }
            } else {
                gemm(grown(rb, n * n_out * din), Accum::Replace, r, n * n_out, wl);
                std::mem::swap(&mut ra, &mut rb);
            }
        }
    }
}

/// `dst (m, b.ncols()) = [dst +] a (m, k) · b`, all row-major except `b` (any strides).
#[inline(always)]
fn gemm(dst: &mut [f64], accum: Accum, a: &[f64], m: usize, b: MatRef<'_, f64>) {
    let (k, ncols) = (b.nrows(), b.ncols());
    matmul(
        MatMut::from_row_major_slice_mut(dst, m, ncols),
        accum,
        MatRef::from_row_major_slice(a, m, k),
        b,
        1.0,
        Par::Seq,
    );
}

#[inline(always)]
fn act_slice0(act: Activation, za: &mut [f64]) {
    // One loop per activation so that each is a straight-line vectorizable body.
    macro_rules! run {
        ($a:expr) => {
            for v in za.iter_mut() {
                *v = $a.eval0(*v);
            }
        };
    }
    match act {
        Activation::Identity => {}
        Activation::Relu => run!(Activation::Relu),
        Activation::Tanh => run!(Activation::Tanh),
        Activation::Softplus => run!(Activation::Softplus),
        Activation::Silu => run!(Activation::Silu),
    }
}

#[inline(always)]
fn act_slice1(act: Activation, za: &mut [f64], d1: &mut [f64]) {
    macro_rules! run {
        ($a:expr) => {
            for (v, g) in za.iter_mut().zip(d1.iter_mut()) {
                (*v, *g) = $a.eval1(*v);
            }
        };
    }
    match act {
        Activation::Identity => d1.fill(1.0),
        Activation::Relu => run!(Activation::Relu),
        Activation::Tanh => run!(Activation::Tanh),
        Activation::Softplus => run!(Activation::Softplus),
        Activation::Silu => run!(Activation::Silu),
    }
}

#[inline(always)]
fn act_slice2(act: Activation, za: &mut [f64], d1: &mut [f64], d2: &mut [f64]) {
    macro_rules! run {
        ($a:expr) => {
            for ((v, g), h) in za.iter_mut().zip(d1.iter_mut()).zip(d2.iter_mut()) {
                (*v, *g, *h) = $a.eval2(*v);
            }
        };
    }
    match act {
        Activation::Identity => {
            d1.fill(1.0);
            d2.fill(0.0);
        }
        Activation::Relu => run!(Activation::Relu),
        Activation::Tanh => run!(Activation::Tanh),
        Activation::Softplus => run!(Activation::Softplus),
        Activation::Silu => run!(Activation::Silu),
    }
}

#[inline(always)]
fn mul_into(dst: &mut [f64], a: &[f64], b: &[f64]) {
    for ((d, &a), &b) in dst.iter_mut().zip(a).zip(b) {
        *d = a * b;
    }
}

#[inline(always)]
fn mul_assign(dst: &mut [f64], a: &[f64]) {
    for (d, &a) in dst.iter_mut().zip(a) {
        *d *= a;
    }
}

#[inline(always)]
fn scale_into(dst: &mut [f64], a: &[f64], s: f64) {
    for (d, &a) in dst.iter_mut().zip(a) {
        *d = a * s;
    }
}

/// Dot product with 8 independent accumulators (strict IEEE order forbids LLVM from
/// vectorizing a plain sum).
#[inline(always)]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0f64; 8];
    let (ac, bc) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ar, br) = (ac.remainder(), bc.remainder());
    for (x, y) in ac.zip(bc) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    let mut tail = 0.0;
    for (x, y) in ar.iter().zip(br) {
        tail += x * y;
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + tail
}

/// Lower triangle of `h (n_in, n_in) += g diag(c) gᵀ` for one sample, `g` (n_in, d).
#[inline(always)]
fn add_curvature(h: &mut [f64], g: &[f64], c: &[f64], row: &mut [f64], n_in: usize) {
    let d = c.len();
    for i1 in 0..n_in {
        mul_into(row, &g[i1 * d..(i1 + 1) * d], c);
        for i2 in 0..=i1 {
            h[i1 * n_in + i2] += dot(row, &g[i2 * d..(i2 + 1) * d]);
        }
    }
}

/// `jac[j, o, i] = σ'[j, o] · g[j·stride + i·d + o]` (g: tangents of the last layer).
#[inline(always)]
fn extract_jacobian(
    jac: &mut [f64],
    g: &[f64],
    stride: usize,
    d1: &[f64],
    n: usize,
    n_in: usize,
    d: usize,
) {
    for j in 0..n {
        let gj = &g[j * stride..j * stride + n_in * d];
        let jj = &mut jac[j * d * n_in..(j + 1) * d * n_in];
        for o in 0..d {
            let s = d1[j * d + o];
            for i in 0..n_in {
                jj[o * n_in + i] = s * gj[i * d + o];
            }
        }
    }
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
