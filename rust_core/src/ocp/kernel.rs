//! The MMD kernels: one home for their definitions.
//!
//! Every kernel is radial, `k(x, y) = φ(s)` with `s = ‖x − y‖²`, so that one set of MMD loops
//! ([`super::mmd`]) serves all of them through three scalar functions of s:
//!
//! - `∇_x k = 2φ'(s) d`, `∇²_x k = 2φ'(s) I + 4φ''(s) d dᵀ` with `d = x − y`;
//! - hence each kernel provides `φ(s)` and the pair `(2φ'(s), 4φ''(s))` ([`Radial`]).
//!
//! The kernels, in normalised units with bandwidth h ([`super::SampleOcpConfig::bandwidth`])
//! and smoothing `δ = ε h` (ε = [`super::SampleOcpConfig::kernel_smoothing`]), with the
//! smoothed distance `r = sqrt(s + δ²)`:
//!
//! - [`MmdKernel::Gaussian`] (the paper's): `φ(s) = exp(−s/(2h²))`; h is the length scale of
//!   the kernel; δ is not used. Positive definite, φ(0) = 1.
//! - [`MmdKernel::Energy`]: `φ(s) = (δ − r)/h`, the negative distance (the energy-distance
//!   kernel), smoothed so that the exact Hessian exists at s = 0 (the plain distance has a
//!   cone there). With weights summing to one the MMD² is the smoothed energy distance
//!   divided by h, `[2 E r(X − y) − E r(X − X') − δ]/h`. The distance has no length scale;
//!   h only scales the objective (and δ), chosen so that the kernel is the first-order,
//!   short-distance form of the Laplacian kernel below (`exp(−(r − δ)/h) ≈ 1 + φ(s)`), i.e.
//!   the energy objective weighs tracking against the input cost as the Laplacian one does
//!   near the target. `r` is conditionally negative definite (a Bernstein function of the
//!   conditionally negative definite s), so φ is conditionally positive definite: the MMD² of
//!   the product rule is ≥ 0 whenever the weights are ≥ 0 and sum to one (the measure
//!   `Σ a_j δ_{x_j} − δ_{x_ref}` then has total mass zero). φ(0) = 0.
//! - [`MmdKernel::Laplacian`]: `φ(s) = exp(−(r − δ)/h)`, the Laplacian (exponential) kernel
//!   `exp(−‖x − y‖/h)` with the distance smoothed as for the energy kernel and normalised to
//!   φ(0) = 1 (the factor e^{δ/h} only rescales the MMD²); h is its length scale. Positive definite (Schoenberg: exp of minus a conditionally negative definite
//!   function).
//!
//! The smoothing `δ = ε h` (default ε = [`DEFAULT_KERNEL_SMOOTHING`] = 0.2, δ = 0.5 at the
//! default h = 2.5) makes both smoothed kernels pseudo-Huber in the distance: quadratic
//! within about δ (`r ≈ δ + ‖d‖²/(2δ)`), linear beyond (`r ≈ ‖d‖`, changed by at most δ);
//! it bounds their curvature, `‖∇²_x k‖ ≤ 1/(δ h)` (for δ ≤ h), which IPOPT sees wherever
//! two samples, or a sample and x_ref, come close. Why not smaller: the OCP estimates the kernel's
//! expectations with the fixed rule of its sample sets (a cubature of low polynomial degree:
//! at steps ≥ 2 a centre node with weight 0.29 and 42 nodes on one sphere), which is exact
//! for smooth, nearly polynomial integrands, as the Gaussian with h ≫ the sample spread is,
//! but not for a cone: the rule's E‖Z‖ of a 5-dimensional standard normal is 11 % low. With
//! ε = 0.02 the OCP's objective at its optima was 14–20 % below a Monte Carlo evaluation of
//! the same plan (default models, plan check; steps ≥ 2 alone 28–31 %); with ε = 0.2 within
//! 2–12 %, with fewer IPOPT iterations (docs/method.md, "The MMD kernel", for the
//! measurements). At the default models' optima the median distance between samples is
//! ≈ 0.6 normalised units.

use crate::vmath::exp_neg;
use crate::{Error, Result};

/// Default smoothing ε = δ/h of the energy and Laplacian kernels (module docs).
pub const DEFAULT_KERNEL_SMOOTHING: f64 = 0.2;

/// Which kernel the MMD objective uses (module docs for the formulas).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum MmdKernel {
    /// `exp(−‖x − y‖²/(2h²))`, the paper's.
    #[default]
    Gaussian,
    /// `(δ − sqrt(‖x − y‖² + δ²))/h`, the smoothed energy-distance kernel.
    Energy,
    /// `exp(−(sqrt(‖x − y‖² + δ²) − δ)/h)`, the smoothed Laplacian kernel.
    Laplacian,
}

impl MmdKernel {
    /// All kernels, in the order of their names in error messages.
    pub const ALL: [MmdKernel; 3] = [MmdKernel::Gaussian, MmdKernel::Energy, MmdKernel::Laplacian];

    /// The kernel's name: "gaussian", "energy" or "laplacian".
    pub fn name(self) -> &'static str {
        match self {
            MmdKernel::Gaussian => "gaussian",
            MmdKernel::Energy => "energy",
            MmdKernel::Laplacian => "laplacian",
        }
    }

    /// The kernel of a name ([`MmdKernel::name`]).
    ///
    /// # Errors
    /// [`Error::InvalidArgument`] naming the known kernels for any other name.
    pub fn from_name(name: &str) -> Result<Self> {
        Self::ALL
            .into_iter()
            .find(|k| k.name() == name)
            .ok_or_else(|| {
                Error::InvalidArgument(format!(
                    "kernel: expected 'gaussian', 'energy' or 'laplacian', got {name:?}"
                ))
            })
    }
}

/// A kernel with its parameters: bandwidth h > 0 and smoothing δ > 0 (normalised units).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct KernelSpec {
    /// Which kernel.
    pub kind: MmdKernel,
    /// Bandwidth h.
    pub h: f64,
    /// Smoothing δ = ε h of the distance (unused by the Gaussian).
    pub delta: f64,
}

/// A radial kernel `φ(s)`, s = ‖x − y‖², with the derivatives the MMD needs. Implementations
/// are small `Copy` values with their constants precomputed, `#[inline(always)]` and
/// branch-free, so that the MMD loops over them vectorize.
pub(crate) trait Radial: Copy {
    /// φ(s).
    fn phi(self, s: f64) -> f64;
    /// `(2φ'(s), 4φ''(s))`, given `phi = φ(s)` (which the kernels that need it reuse).
    fn derivs(self, s: f64, phi: f64) -> (f64, f64);
}

/// `exp(−s/(2h²))`: `2φ' = −φ/h²`, `4φ'' = φ/h⁴`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Gaussian {
    /// −1/(2h²).
    inv: f64,
    /// 1/h².
    ih2: f64,
    /// 1/h⁴.
    ih4: f64,
}

/// `(δ − r)/h`, r = sqrt(s + δ²): `2φ' = −1/(h r)`, `4φ'' = 1/(h r³)`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Energy {
    delta: f64,
    d2: f64,
    ih: f64,
}

/// `exp(−(r − δ)/h)`: `2φ' = −φ/(h r)`, `4φ'' = φ/(h r²) (1/h + 1/r)`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Laplacian {
    delta: f64,
    d2: f64,
    ih: f64,
}

impl Gaussian {
    pub fn new(h: f64) -> Self {
        let h2 = h * h;
        Gaussian {
            inv: -0.5 / h2,
            ih2: 1.0 / h2,
            ih4: 1.0 / (h2 * h2),
        }
    }
}

impl Energy {
    pub fn new(h: f64, delta: f64) -> Self {
        Energy {
            delta,
            d2: delta * delta,
            ih: 1.0 / h,
        }
    }
}

impl Laplacian {
    pub fn new(h: f64, delta: f64) -> Self {
        Laplacian {
            delta,
            d2: delta * delta,
            ih: 1.0 / h,
        }
    }
}

impl Radial for Gaussian {
    #[inline(always)]
    fn phi(self, s: f64) -> f64 {
        exp_neg(self.inv * s)
    }
    #[inline(always)]
    fn derivs(self, _s: f64, phi: f64) -> (f64, f64) {
        (-phi * self.ih2, phi * self.ih4)
    }
}

impl Radial for Energy {
    #[inline(always)]
    fn phi(self, s: f64) -> f64 {
        (self.delta - (s + self.d2).sqrt()) * self.ih
    }
    #[inline(always)]
    fn derivs(self, s: f64, _phi: f64) -> (f64, f64) {
        let ir = 1.0 / (s + self.d2).sqrt();
        let d1 = -self.ih * ir;
        (d1, -d1 * ir * ir)
    }
}

impl Radial for Laplacian {
    #[inline(always)]
    fn phi(self, s: f64) -> f64 {
        // r ≥ δ, so the argument is ≤ 0 (exp_neg's domain).
        exp_neg((self.delta - (s + self.d2).sqrt()) * self.ih)
    }
    #[inline(always)]
    fn derivs(self, s: f64, phi: f64) -> (f64, f64) {
        let ir = 1.0 / (s + self.d2).sqrt();
        let d1 = -phi * self.ih * ir;
        (d1, -d1 * ir * (self.ih + ir))
    }
}

// The scalar forms, for the tests (the MMD loops evaluate the kernels through [`Radial`]).
#[cfg(test)]
impl KernelSpec {
    /// φ(0) = k(x, x): 1 (Gaussian, Laplacian) or 0 (energy).
    pub fn phi0(self) -> f64 {
        self.eval(0.0).0
    }

    /// `(φ(s), 2φ'(s), 4φ''(s))` at one s (scalar reference of the vectorized loops).
    pub fn eval(self, s: f64) -> (f64, f64, f64) {
        fn at<K: Radial>(k: K, s: f64) -> (f64, f64, f64) {
            let phi = k.phi(s);
            let (d1, d2) = k.derivs(s, phi);
            (phi, d1, d2)
        }
        match self.kind {
            MmdKernel::Gaussian => at(Gaussian::new(self.h), s),
            MmdKernel::Energy => at(Energy::new(self.h, self.delta), s),
            MmdKernel::Laplacian => at(Laplacian::new(self.h, self.delta), s),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn specs() -> Vec<KernelSpec> {
        let mut v = Vec::new();
        for kind in MmdKernel::ALL {
            for (h, delta) in [(2.5, 0.05), (1.3, 0.2), (0.7, 0.01)] {
                v.push(KernelSpec { kind, h, delta });
            }
        }
        v
    }

    /// 2φ' and 4φ'' against central differences of φ and of 2φ' (relative 1e-7), on s from
    /// 0 (one-sided: s ≥ 0 is the domain) to far beyond the bandwidth.
    #[test]
    fn derivatives_match_central_differences() {
        for k in specs() {
            for s in [0.0, 1e-4, 0.003, 0.04, 0.3, 1.0, 2.7, 9.0, 30.0] {
                let (_, d1, d2) = k.eval(s);
                let e = 1e-6 * (s + k.delta * k.delta).max(1e-3);
                let (lo, hi) = if s == 0.0 {
                    (0.0, 2.0 * e)
                } else {
                    (s - e, s + e)
                };
                let w = hi - lo;
                let fd1 = 2.0 * (k.eval(hi).0 - k.eval(lo).0) / w;
                let fd2 = 2.0 * (k.eval(hi).1 - k.eval(lo).1) / w;
                // At s = 0 the one-sided difference is the derivative at s = e (O(e) error).
                let (dd1, dd2) = if s == 0.0 {
                    (k.eval(e).1, k.eval(e).2)
                } else {
                    (d1, d2)
                };
                let scale1 = dd1.abs().max(1e-300);
                let scale2 = dd2.abs().max(1e-300);
                assert!(
                    (fd1 - dd1).abs() <= 1e-7 * scale1,
                    "{k:?} s={s}: 2φ' {dd1} vs fd {fd1}"
                );
                assert!(
                    (fd2 - dd2).abs() <= 1e-6 * scale2,
                    "{k:?} s={s}: 4φ'' {dd2} vs fd {fd2}"
                );
            }
        }
    }

    #[test]
    fn values_and_names() {
        for k in specs() {
            let phi0 = if k.kind == MmdKernel::Energy {
                0.0
            } else {
                1.0
            };
            assert_eq!(k.phi0(), phi0, "{k:?}");
            // The closed forms at one point.
            let s: f64 = 1.7;
            let r = (s + k.delta * k.delta).sqrt();
            let want = match k.kind {
                MmdKernel::Gaussian => (-s / (2.0 * k.h * k.h)).exp(),
                MmdKernel::Energy => (k.delta - r) / k.h,
                MmdKernel::Laplacian => (-(r - k.delta) / k.h).exp(),
            };
            assert!((k.eval(s).0 - want).abs() <= 1e-15, "{k:?}");
        }
        for kind in MmdKernel::ALL {
            assert_eq!(MmdKernel::from_name(kind.name()), Ok(kind));
        }
        assert_eq!(MmdKernel::default(), MmdKernel::Gaussian);
        let e = MmdKernel::from_name("Gaussian").unwrap_err().to_string();
        assert!(e.contains("kernel") && e.contains("'energy'"), "{e}");
    }
}
