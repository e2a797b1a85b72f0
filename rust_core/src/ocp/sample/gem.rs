//! The GEM-SMPC objective: the weighted MMD² of each stage's samples to the Dirac at x_ref
//! (paper eq. MMD_obj; the two pair terms and the formulas in [`mmd`]), with the stage's
//! expectation weights A[0, :].
//!
//! The kernel matrix of a stage is computed once per point in the values pass and reused
//! for the gradient and the Hessian, which is why it lives here between the passes (with,
//! for the non-Gaussian kernels, the kernel derivatives of the first-order pass, which the
//! Hessian pass reuses).

use super::super::kernel::{KernelSpec, MmdKernel};
use super::super::linalg::gemm;
use super::super::mmd;
use super::propagation::Stage;

/// The kernel data of one stage (n samples), kept between the passes.
pub(super) struct Kernel {
    /// Kernel matrix K_jz between the samples, (n, n), diagonal excluded from the sums.
    kmat: Vec<f64>,
    /// k(x_ref, x_j), (n).
    kref: Vec<f64>,
    /// The stage's MMD² estimate.
    pub mmd: f64,
    /// ∂MMD²/∂x̄, component-major (n_x × n); also used by the second-order pass.
    dmmd: Vec<f64>,
    /// ∂²MMD²/∂x̄² (times σ), (n_x n, n_x n).
    wm: Vec<f64>,
    /// wm 𝒥, (n_x n, nb).
    wj: Vec<f64>,
    /// 2φ' and 4φ'' per pair (non-Gaussian kernels; empty for the Gaussian).
    derivs: mmd::Derivs,
    /// The product-rule pair term (else the paper's).
    product: bool,
    /// The kernel and its parameters.
    kernel: KernelSpec,
}

impl Kernel {
    /// Buffers for a stage of n samples of n_x states and a block of nb entries; `product`
    /// selects the
    /// product-rule pair term, `kernel` the MMD kernel and its bandwidth.
    pub fn new(n: usize, nx: usize, nb: usize, product: bool, kernel: KernelSpec) -> Self {
        let nd = if kernel.kind == MmdKernel::Gaussian {
            0
        } else {
            n
        };
        Kernel {
            kmat: vec![0.0; n * n],
            kref: vec![0.0; n],
            mmd: 0.0,
            dmmd: vec![0.0; n * nx],
            wm: vec![0.0; nx * nx * n * n],
            wj: vec![0.0; nx * n * nb],
            derivs: mmd::Derivs::new(nd),
            product,
            kernel,
        }
    }

    /// Values pass: the kernel matrix and the MMD² of the stage's samples.
    pub fn value(&mut self, st: &Stage, x_ref: &[f64]) {
        self.mmd = mmd::kernel(
            samples(st, x_ref, self.product, self.kernel),
            &mut self.kmat,
            &mut self.kref,
        );
    }

    /// First-order pass: adds ∂MMD²/∂x̄ to the sample adjoint `st.lam`.
    pub fn add_adjoint(&mut self, st: &mut Stage, x_ref: &[f64]) {
        mmd::gradient(
            samples(st, x_ref, self.product, self.kernel),
            &self.kmat,
            &self.kref,
            &mut self.derivs,
            &mut self.dmmd,
        );
        for (l, d) in st.lam.iter_mut().zip(&self.dmmd) {
            *l += d;
        }
    }

    /// Second-order pass, part 1: adds σ ∂MMD²/∂x̄ to the sample adjoint (the models'
    /// curvature term).
    pub fn add_scaled_adjoint(&self, st: &mut Stage, sigma: f64) {
        for (l, d) in st.lam.iter_mut().zip(&self.dmmd) {
            *l += sigma * d;
        }
    }

    /// Second-order pass, part 2: `hb += σ 𝒥ᵀ (∂²MMD²/∂x̄²) 𝒥` (hb: nb × nb); the sample
    /// Hessian is built once from the kernel matrix and mapped with two GEMMs.
    pub fn add_hessian(&mut self, st: &Stage, x_ref: &[f64], sigma: f64, hb: &mut [f64]) {
        if sigma == 0.0 {
            return;
        }
        let (n, nb) = (st.b.nx * st.n, st.nb());
        mmd::hessian(
            samples(st, x_ref, self.product, self.kernel),
            &self.kmat,
            &self.kref,
            &self.derivs,
            sigma,
            &mut self.wm,
        );
        gemm(
            &mut self.wj,
            n,
            nb,
            n,
            false,
            1.0,
            &self.wm,
            false,
            &st.jcal,
            false,
        );
        gemm(hb, nb, nb, n, true, 1.0, &st.jcal, true, &self.wj, false);
    }
}

/// The read-only MMD inputs of a stage: its samples and expectation weights A[0, :].
fn samples<'a>(
    st: &'a Stage,
    x_ref: &'a [f64],
    product: bool,
    kernel: KernelSpec,
) -> mmd::Samples<'a> {
    mmd::Samples {
        n: st.n,
        d: st.b.nx,
        xs: &st.xs,
        a: &st.a[..st.n],
        x_ref,
        kernel,
        product,
    }
}
