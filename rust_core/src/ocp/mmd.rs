//! The weighted MMD² of one sample set to the Dirac at x_ref and its first and second
//! derivatives, with one of two pair terms ([`Samples::product`]) and one of the radial
//! kernels of [`super::kernel`], `k(x, y) = φ(‖x − y‖²)`:
//!
//! - the paper's singleton form, `MMD² = φ(0) + c Σ_j a_j Σ_{z≠j} K_jz − 2 Σ_j a_j K^ref_j`,
//!   `c = 1/(n−1)` (each sample's pair term is the uniform average over the others, whatever
//!   the weights);
//! - the product rule, `MMD² = φ(0) + Σ_j Σ_z a_j a_z K_jz − 2 Σ_j a_j K^ref_j` (diagonal
//!   included, `K_jj = φ(0)`): the weights' rule applied to the product measure of (x, x'),
//!   the consistent pair term for a cubature with weights a (and `‖Σ_j a_j φ(x_j) −
//!   φ(x_ref)‖²` in feature space for a positive definite kernel, so never negative when
//!   a ≥ 0; for the conditionally positive definite energy kernel when also Σ a = 1).
//!
//! `K_jz = k(x_j, x_z)`, `K^ref_j = k(x_ref, x_j)`; φ(0) = k(x_ref, x_ref) (1 for the Gaussian
//! and Laplacian kernels, 0 for the energy kernel). Both pair terms are `Σ_{j<z} ω_jz K_jz`
//! (+ a constant) with a symmetric pair weight, `ω_jz = c (a_j + a_z)` (paper) or
//! `ω_jz = 2 a_j a_z` (product), which is all the derivatives need: with `d = x_j − x_z`,
//! `∂K_jz/∂x_j = 2φ'(s) d` and `∂²K_jz/∂x_j² = 2φ'(s) I + 4φ''(s) d dᵀ` (`= −∂²K_jz/∂x_j∂x_z`).
//!
//! The Gaussian kernel (the default and the hot path) has its own loops below: all its
//! derivatives are the kernel value times constants (`2φ' = −K/h²`, `4φ'' = K/h⁴`), so only
//! K is stored. The other kernels go through the generic loops of `radial`, which also store
//! `2φ'` and `4φ''` per pair (computed in the first-order pass and reused by the Hessian).
//!
//! Samples are component-major (`xs[a·n + j]`), so every loop runs contiguously over samples;
//! the loops use the branch-free [`exp_neg`] and are compiled for AVX-512 and AVX2 as well as
//! the baseline, chosen at run time. (libm calls neither vectorize nor mix well with faer's
//! AVX-512 kernels, which leave the upper register halves dirty.)

use super::kernel::{KernelSpec, MmdKernel};
use crate::vmath::exp_neg;
pub use monte_carlo::mc_mmd2_to_point;
pub(crate) use radial::Derivs;

/// Read-only inputs of one sample set.
#[derive(Clone, Copy)]
pub(crate) struct Samples<'a> {
    /// Number of samples n ≥ 2.
    pub n: usize,
    /// Dimension d ≥ 1 of a sample (the states n_x).
    pub d: usize,
    /// Component-major samples, d × n.
    pub xs: &'a [f64],
    /// PCE mean weights A[0, :], n.
    pub a: &'a [f64],
    /// Reference x_ref (d).
    pub x_ref: &'a [f64],
    /// The kernel and its parameters.
    pub kernel: KernelSpec,
    /// The product-rule pair term (else the paper's singleton form).
    pub product: bool,
}

impl Samples<'_> {
    /// h² of the kernel's bandwidth (the Gaussian loops): the one home of the bandwidth is
    /// `kernel.h`.
    #[inline(always)]
    fn h2(&self) -> f64 {
        self.kernel.h * self.kernel.h
    }
}

/// The pair weight ω_jz without its constant factor: `a_j + a_z` (paper; the factor c is
/// applied by the caller) or `2 a_j a_z` (product rule). A compile-time switch, so the paper's
/// arithmetic is unchanged bit for bit.
#[inline(always)]
fn omega<const P: bool>(aj: f64, az: f64) -> f64 {
    if P {
        2.0 * aj * az
    } else {
        aj + az
    }
}

/// The constant factor of the pair weights: `c = 1/(n−1)` (paper) or 1 (product).
fn pair_factor(s: &Samples<'_>) -> f64 {
    if s.product {
        1.0
    } else {
        1.0 / (s.n as f64 - 1.0)
    }
}

macro_rules! multiversion {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),*) $(-> $ret:ty)? => $imp:ident, $v512:ident, $v2:ident) => {
        $(#[$m])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            {
                // The detected level capped by GEMSMPC_SIMD (crate::simd).
                match crate::simd::level() {
                    // SAFETY: level() is at most the detected level; Avx512 implies AVX-512F.
                    crate::simd::SimdLevel::Avx512 => return unsafe { $v512($($arg),*) },
                    // SAFETY: as above; Avx2 implies AVX2.
                    crate::simd::SimdLevel::Avx2 => return unsafe { $v2($($arg),*) },
                    crate::simd::SimdLevel::Portable => {}
                }
            }
            $imp($($arg),*)
        }
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx512f")]
        unsafe fn $v512($($arg: $ty),*) $(-> $ret)? {
            $imp($($arg),*)
        }
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2")]
        unsafe fn $v2($($arg: $ty),*) $(-> $ret)? {
            $imp($($arg),*)
        }
    };
}

mod monte_carlo;
mod radial;
#[cfg(test)]
mod tests;

/// Kernel matrix (n × n, both triangles), K^ref (n) and the MMD² value.
pub(crate) fn kernel(s: Samples<'_>, kmat: &mut [f64], kref: &mut [f64]) -> f64 {
    match s.kernel.kind {
        MmdKernel::Gaussian => gauss_kernel(s, kmat, kref),
        _ => radial::kernel(s, kmat, kref),
    }
}

/// ∂MMD²/∂x̄, component-major (d × n), from the kernel values of [`kernel`]; for the
/// non-Gaussian kernels also fills `dv` (2φ', 4φ'' per pair, sized by [`Derivs::new`] with n)
/// for [`hessian`] at the same point.
pub(crate) fn gradient(
    s: Samples<'_>,
    kmat: &[f64],
    kref: &[f64],
    dv: &mut Derivs,
    out: &mut [f64],
) {
    match s.kernel.kind {
        MmdKernel::Gaussian => gauss_gradient(s, kmat, kref, out),
        _ => radial::gradient(s, kmat, kref, dv, out),
    }
}

/// σ ∇²MMD² with respect to x̄ in component-major order, (dn × dn) row-major: entry
/// `[(a n + j), (b n + z)]`. Every entry is written (no clearing pass needed). Needs the
/// [`gradient`] pass at the same point first (its `dv`, non-Gaussian kernels).
pub(crate) fn hessian(
    s: Samples<'_>,
    kmat: &[f64],
    kref: &[f64],
    dv: &Derivs,
    sigma: f64,
    wm: &mut [f64],
) {
    match s.kernel.kind {
        MmdKernel::Gaussian => gauss_hessian(s, kmat, kref, sigma, wm),
        _ => radial::hessian(s, dv, sigma, wm),
    }
}

multiversion!(
    /// [`kernel`] for the Gaussian kernel.
    fn gauss_kernel(s: Samples<'_>, kmat: &mut [f64], kref: &mut [f64]) -> f64
        => kernel_impl, kernel_avx512, kernel_avx2
);

multiversion!(
    /// [`gradient`] for the Gaussian kernel.
    fn gauss_gradient(s: Samples<'_>, kmat: &[f64], kref: &[f64], out: &mut [f64])
        => gradient_impl, gradient_avx512, gradient_avx2
);

multiversion!(
    /// [`hessian`] for the Gaussian kernel.
    fn gauss_hessian(s: Samples<'_>, kmat: &[f64], kref: &[f64], sigma: f64, wm: &mut [f64])
        => hessian_impl, hessian_avx512, hessian_avx2
);

const L: usize = 8;

#[inline(always)]
fn hsum(acc: &[f64; L]) -> f64 {
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]))
}

/// `row[z] = ‖p − x_z‖²` for the component-major samples `xs` (d × n, d = `p.len()`, n =
/// `row.len()`), one contiguous pass per component. The sum of squares runs over the
/// components in order, `(d₀² + d₁²) + d₂² + …`, as a written-out sum would.
#[inline(always)]
fn sq_dist_row(p: &[f64], xs: &[f64], row: &mut [f64]) {
    let n = row.len();
    let x0 = &xs[..n];
    for (r, &x) in row.iter_mut().zip(x0) {
        let d = p[0] - x;
        *r = d * d;
    }
    for (k, &pk) in p.iter().enumerate().skip(1) {
        let xk = &xs[k * n..(k + 1) * n];
        for (r, &x) in row.iter_mut().zip(xk) {
            let d = pk - x;
            *r += d * d;
        }
    }
}

/// One kernel row: `row[z] = exp(inv ‖p − x_z‖²)`; returns Σ_z row[z]. The squared distances
/// first ([`sq_dist_row`]), then the exponentials in eight-lane chunks so that the loop
/// vectorizes (one sequential accumulator would not).
#[inline(always)]
fn kernel_row(p: &[f64], xs: &[f64], inv: f64, row: &mut [f64]) -> f64 {
    sq_dist_row(p, xs, row);
    let mut acc = [0.0f64; L];
    let mut rc = row.chunks_exact_mut(L);
    for r in &mut rc {
        for l in 0..L {
            let k = exp_neg(inv * r[l]);
            r[l] = k;
            acc[l] += k;
        }
    }
    let mut sum = hsum(&acc);
    for r in rc.into_remainder() {
        let k = exp_neg(inv * *r);
        *r = k;
        sum += k;
    }
    sum
}

/// Sample j of the component-major samples `xs` (d × n) into `p` (d).
#[inline(always)]
fn sample_into(xs: &[f64], n: usize, j: usize, p: &mut [f64]) {
    for (k, pk) in p.iter_mut().enumerate() {
        *pk = xs[k * n + j];
    }
}

/// `Σ_z ω(aj, a_z) K_z (p − x_z)` over one kernel row (ω of [`omega`]).
#[inline(always)]
fn weighted_diff_sum<const P: bool>(aj: f64, a: &[f64], krow: &[f64], p: f64, x: &[f64]) -> f64 {
    let n = krow.len();
    let (a, x) = (&a[..n], &x[..n]);
    let mut acc = [0.0f64; L];
    let chunks = a
        .chunks_exact(L)
        .zip(krow.chunks_exact(L))
        .zip(x.chunks_exact(L));
    for ((ca, ck), cx) in chunks {
        for l in 0..L {
            acc[l] += omega::<P>(aj, ca[l]) * ck[l] * (p - cx[l]);
        }
    }
    let mut sum = hsum(&acc);
    for z in n / L * L..n {
        sum += omega::<P>(aj, a[z]) * krow[z] * (p - x[z]);
    }
    sum
}

/// `Σ_z v[z]` with eight lanes.
#[inline(always)]
fn lane_sum(v: &[f64]) -> f64 {
    let mut acc = [0.0f64; L];
    let mut it = v.chunks_exact(L);
    for c in &mut it {
        for l in 0..L {
            acc[l] += c[l];
        }
    }
    hsum(&acc) + it.remainder().iter().sum::<f64>()
}

/// `Σ_z a[z] v[z]` with eight lanes.
#[inline(always)]
fn lane_dot(a: &[f64], v: &[f64]) -> f64 {
    let n = v.len();
    let a = &a[..n];
    let mut acc = [0.0f64; L];
    let mut it = a.chunks_exact(L).zip(v.chunks_exact(L));
    for (ca, cv) in &mut it {
        for l in 0..L {
            acc[l] += ca[l] * cv[l];
        }
    }
    let full = n / L * L;
    let mut sum = hsum(&acc);
    for z in full..n {
        sum += a[z] * v[z];
    }
    sum
}

/// One row of a Hessian block: `row[z] = −c ω(aj, a_z) K_z ((pa − xa_z)(pb − xb_z)/h⁴ − id)`;
/// returns Σ_z row[z]. A pure map, then a lane sum: each vectorizes on its own.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn hessian_row<const P: bool>(
    c: f64,
    aj: f64,
    a: &[f64],
    krow: &[f64],
    pa: f64,
    xa: &[f64],
    pb: f64,
    xb: &[f64],
    ih4: f64,
    id: f64,
    row: &mut [f64],
) -> f64 {
    let n = row.len();
    let (a, krow, xa, xb) = (&a[..n], &krow[..n], &xa[..n], &xb[..n]);
    for z in 0..n {
        let w = c * omega::<P>(aj, a[z]) * krow[z];
        row[z] = w * (id - (pa - xa[z]) * (pb - xb[z]) * ih4);
    }
    lane_sum(row)
}

/// The component pairs (a, b) with a ≤ b < d, row by row.
fn upper_pairs(d: usize) -> Vec<(usize, usize)> {
    (0..d).flat_map(|a| (a..d).map(move |b| (a, b))).collect()
}

#[inline(always)]
fn kernel_impl(s: Samples<'_>, kmat: &mut [f64], kref: &mut [f64]) -> f64 {
    if s.product {
        kernel_gen::<true>(s, kmat, kref)
    } else {
        kernel_gen::<false>(s, kmat, kref)
    }
}

#[inline(always)]
fn kernel_gen<const P: bool>(s: Samples<'_>, kmat: &mut [f64], kref: &mut [f64]) -> f64 {
    let n = s.n;
    let xs = &s.xs[..s.d * n];
    let inv = -0.5 / s.h2();
    let c = pair_factor(&s);
    let mut pair = 0.0;
    let mut p = vec![0.0; s.d];
    for j in 0..n {
        let row = &mut kmat[j * n..(j + 1) * n];
        sample_into(xs, n, j, &mut p);
        let sum = kernel_row(&p, xs, inv, row);
        if P {
            // Σ_z a_z K_jz, the diagonal K_jj = 1 included (a node of the product rule).
            pair += s.a[j] * lane_dot(&s.a[..n], row);
        } else {
            // K_jj = 1 exactly (d² = 0).
            pair += s.a[j] * (sum - 1.0);
        }
    }
    kernel_row(s.x_ref, xs, inv, &mut kref[..n]);
    let refs: f64 = s.a[..n].iter().zip(&kref[..n]).map(|(a, k)| a * k).sum();
    1.0 + c * pair - 2.0 * refs
}

#[inline(always)]
fn gradient_impl(s: Samples<'_>, kmat: &[f64], kref: &[f64], out: &mut [f64]) {
    if s.product {
        gradient_gen::<true>(s, kmat, kref, out)
    } else {
        gradient_gen::<false>(s, kmat, kref, out)
    }
}

#[inline(always)]
fn gradient_gen<const P: bool>(s: Samples<'_>, kmat: &[f64], kref: &[f64], out: &mut [f64]) {
    let n = s.n;
    let xs = &s.xs[..s.d * n];
    let c = pair_factor(&s);
    let ih2 = 1.0 / s.h2();
    for j in 0..n {
        let row = &kmat[j * n..(j + 1) * n];
        let aj = s.a[j];
        for o in 0..s.d {
            let xo = &xs[o * n..(o + 1) * n];
            let p = xo[j];
            let acc = weighted_diff_sum::<P>(aj, s.a, row, p, xo);
            out[o * n + j] = -c * ih2 * acc + 2.0 * aj * ih2 * kref[j] * (p - s.x_ref[o]);
        }
    }
}

#[inline(always)]
fn hessian_impl(s: Samples<'_>, kmat: &[f64], kref: &[f64], sigma: f64, wm: &mut [f64]) {
    if s.product {
        hessian_gen::<true>(s, kmat, kref, sigma, wm)
    } else {
        hessian_gen::<false>(s, kmat, kref, sigma, wm)
    }
}

#[inline(always)]
fn hessian_gen<const P: bool>(
    s: Samples<'_>,
    kmat: &[f64],
    kref: &[f64],
    sigma: f64,
    wm: &mut [f64],
) {
    let n = s.n;
    let n3 = s.d * n;
    let xs = &s.xs[..n3];
    // Paper: σ/(n−1) as before (the same arithmetic, bit for bit).
    let c = if P { sigma } else { sigma / (n as f64 - 1.0) };
    let h2 = s.h2();
    let (ih2, ih4) = (1.0 / h2, 1.0 / (h2 * h2));
    // The pairs (a, b), a ≤ b, of the upper triangle; (b, a) is the copy.
    let pairs = upper_pairs(s.d);
    for j in 0..n {
        let krow = &kmat[j * n..(j + 1) * n];
        let aj = s.a[j];
        let wref = -2.0 * sigma * aj * kref[j];
        for &(a, b) in &pairs {
            let (xa, xb) = (&xs[a * n..(a + 1) * n], &xs[b * n..(b + 1) * n]);
            let (pa, pb) = (xa[j], xb[j]);
            let id = if a == b { ih2 } else { 0.0 };
            // Row (a n + j), column block b: −ω_jz K_jz (d_a d_b / h⁴ − δ_ab / h²).
            let ro = (a * n + j) * n3 + b * n;
            let row = &mut wm[ro..ro + n];
            let sum = hessian_row::<P>(c, aj, s.a, krow, pa, xa, pb, xb, ih4, id, row);
            // The z = j term of the loop is c ω_jj δ_ab/h²; the diagonal block is minus the
            // sum of the others plus the reference term.
            let vjj = if P {
                c * omega::<P>(aj, aj) * id
            } else {
                2.0 * c * aj * id
            };
            let (ea, eb) = (pa - s.x_ref[a], pb - s.x_ref[b]);
            row[j] = -(sum - vjj) + wref * (ea * eb * ih4 - id);
            if a != b {
                let ro2 = (b * n + j) * n3 + a * n;
                wm.copy_within(ro..ro + n, ro2);
            }
        }
    }
}
