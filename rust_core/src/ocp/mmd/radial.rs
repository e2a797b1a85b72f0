//! The MMD loops for any radial kernel ([`Radial`]): the energy and Laplacian kernels (and the
//! Gaussian in the tests, as a check of these loops against the Gaussian's own).
//!
//! The same structure as the Gaussian loops of the parent module, with `2φ'` and `4φ''` in
//! place of the Gaussian's `−K/h²` and `K/h⁴`: the first-order pass stores them per pair
//! ([`Derivs`], diagonal set to zero: the z = j terms have d = 0 and are never needed), and
//! the Hessian pass reads them. Each kernel is a monomorphized instance, so the inner loops
//! are branch-free and vectorize (sqrt and division are vector instructions).

use super::super::kernel::{Energy, Gaussian, Laplacian, MmdKernel, Radial};
use super::{
    hsum, lane_dot, lane_sum, omega, pair_factor, sample_into, sq_dist_row, upper_pairs,
    weighted_diff_sum, Samples, L,
};

/// `2φ'` and `4φ''` of every pair and of the reference (first-order pass → Hessian pass).
pub(crate) struct Derivs {
    /// 2φ'(s_jz), (n, n), zero diagonal.
    d1: Vec<f64>,
    /// 4φ''(s_jz), (n, n), zero diagonal.
    d2: Vec<f64>,
    /// 2φ'(‖x_j − x_ref‖²), (n).
    d1ref: Vec<f64>,
    /// 4φ''(‖x_j − x_ref‖²), (n).
    d2ref: Vec<f64>,
}

impl Derivs {
    /// Buffers for n samples (n = 0: none, for the Gaussian kernel, which needs none).
    pub fn new(n: usize) -> Self {
        Derivs {
            d1: vec![0.0; n * n],
            d2: vec![0.0; n * n],
            d1ref: vec![0.0; n],
            d2ref: vec![0.0; n],
        }
    }
}

multiversion!(
    /// [`super::kernel`] for any kernel.
    pub(crate) fn kernel(s: Samples<'_>, kmat: &mut [f64], kref: &mut [f64]) -> f64
        => kernel_impl, kernel_avx512, kernel_avx2
);

multiversion!(
    /// [`super::gradient`] for any kernel; fills `dv`.
    pub(crate) fn gradient(s: Samples<'_>, kmat: &[f64], kref: &[f64], dv: &mut Derivs, out: &mut [f64])
        => gradient_impl, gradient_avx512, gradient_avx2
);

multiversion!(
    /// [`super::hessian`] for any kernel, from the `dv` of [`gradient`] at the same point.
    pub(crate) fn hessian(s: Samples<'_>, dv: &Derivs, sigma: f64, wm: &mut [f64])
        => hessian_impl, hessian_avx512, hessian_avx2
);

/// Calls `$f::<K, P>($args)` with the kernel `K` of `$s.kernel` and `P = $s.product`.
macro_rules! dispatch {
    ($s:expr, $f:ident($($arg:expr),*)) => {{
        let spec = $s.kernel;
        match (spec.kind, $s.product) {
            (MmdKernel::Gaussian, true) => $f::<_, true>(Gaussian::new(spec.h), $($arg),*),
            (MmdKernel::Gaussian, false) => $f::<_, false>(Gaussian::new(spec.h), $($arg),*),
            (MmdKernel::Energy, true) => $f::<_, true>(Energy::new(spec.h, spec.delta), $($arg),*),
            (MmdKernel::Energy, false) => {
                $f::<_, false>(Energy::new(spec.h, spec.delta), $($arg),*)
            }
            (MmdKernel::Laplacian, true) => {
                $f::<_, true>(Laplacian::new(spec.h, spec.delta), $($arg),*)
            }
            (MmdKernel::Laplacian, false) => {
                $f::<_, false>(Laplacian::new(spec.h, spec.delta), $($arg),*)
            }
        }
    }};
}

#[inline(always)]
fn kernel_impl(s: Samples<'_>, kmat: &mut [f64], kref: &mut [f64]) -> f64 {
    dispatch!(s, kernel_gen(s, kmat, kref))
}

#[inline(always)]
fn gradient_impl(s: Samples<'_>, kmat: &[f64], kref: &[f64], dv: &mut Derivs, out: &mut [f64]) {
    dispatch!(s, gradient_gen(s, kmat, kref, dv, out))
}

#[inline(always)]
fn hessian_impl(s: Samples<'_>, dv: &Derivs, sigma: f64, wm: &mut [f64]) {
    dispatch!(s, hessian_gen(s, dv, sigma, wm))
}

/// One kernel row: `row[z] = φ(‖p − x_z‖²)`; returns Σ_z row[z] (eight lanes), from the
/// component-major samples `xs`.
#[inline(always)]
fn kernel_row<K: Radial>(k: K, p: &[f64], xs: &[f64], row: &mut [f64]) -> f64 {
    sq_dist_row(p, xs, row);
    let mut acc = [0.0f64; L];
    let mut rc = row.chunks_exact_mut(L);
    for r in &mut rc {
        for l in 0..L {
            let v = k.phi(r[l]);
            r[l] = v;
            acc[l] += v;
        }
    }
    let mut sum = hsum(&acc);
    for r in rc.into_remainder() {
        let v = k.phi(*r);
        *r = v;
        sum += v;
    }
    sum
}

/// One row of derivatives: `(d1[z], d2[z]) = (2φ', 4φ'')(‖p − x_z‖²)` given `phi[z]`
/// (n = `phi.len()`; the squared distances pass through `d1`).
#[inline(always)]
fn derivs_row<K: Radial>(k: K, p: &[f64], xs: &[f64], phi: &[f64], d1: &mut [f64], d2: &mut [f64]) {
    let n = phi.len();
    let (d1, d2) = (&mut d1[..n], &mut d2[..n]);
    sq_dist_row(p, xs, d1);
    for z in 0..n {
        let (a, b) = k.derivs(d1[z], phi[z]);
        d1[z] = a;
        d2[z] = b;
    }
}

#[inline(always)]
fn kernel_gen<K: Radial, const P: bool>(
    k: K,
    s: Samples<'_>,
    kmat: &mut [f64],
    kref: &mut [f64],
) -> f64 {
    let n = s.n;
    let xs = &s.xs[..s.d * n];
    let phi0 = k.phi(0.0);
    let c = pair_factor(&s);
    let mut pair = 0.0;
    let mut p = vec![0.0; s.d];
    for j in 0..n {
        let row = &mut kmat[j * n..(j + 1) * n];
        sample_into(xs, n, j, &mut p);
        let sum = kernel_row(k, &p, xs, row);
        if P {
            // Σ_z a_z K_jz, the diagonal K_jj = φ(0) included.
            pair += s.a[j] * lane_dot(&s.a[..n], row);
        } else {
            // K_jj = φ(0) exactly (d = 0).
            pair += s.a[j] * (sum - phi0);
        }
    }
    kernel_row(k, s.x_ref, xs, &mut kref[..n]);
    let refs: f64 = s.a[..n].iter().zip(&kref[..n]).map(|(a, k)| a * k).sum();
    phi0 + c * pair - 2.0 * refs
}

#[inline(always)]
fn gradient_gen<K: Radial, const P: bool>(
    k: K,
    s: Samples<'_>,
    kmat: &[f64],
    kref: &[f64],
    dv: &mut Derivs,
    out: &mut [f64],
) {
    let n = s.n;
    let xs = &s.xs[..s.d * n];
    let mut p = vec![0.0; s.d];
    for j in 0..n {
        let r = j * n..(j + 1) * n;
        sample_into(xs, n, j, &mut p);
        derivs_row(
            k,
            &p,
            xs,
            &kmat[r.clone()],
            &mut dv.d1[r.clone()],
            &mut dv.d2[r],
        );
        // The z = j terms have d = 0: zero, so that the Hessian's row sums skip them.
        dv.d1[j * n + j] = 0.0;
        dv.d2[j * n + j] = 0.0;
    }
    derivs_row(k, s.x_ref, xs, &kref[..n], &mut dv.d1ref, &mut dv.d2ref);
    let c = pair_factor(&s);
    for j in 0..n {
        let row = &dv.d1[j * n..(j + 1) * n];
        let aj = s.a[j];
        for o in 0..s.d {
            let xo = &xs[o * n..(o + 1) * n];
            let p = xo[j];
            // Σ_z ω_jz 2φ'(s_jz) (x_j − x_z) − 2 a_j 2φ'(s_ref) (x_j − x_ref).
            let acc = weighted_diff_sum::<P>(aj, s.a, row, p, xo);
            out[o * n + j] = c * acc - 2.0 * aj * dv.d1ref[j] * (p - s.x_ref[o]);
        }
    }
}

/// One row of a Hessian block:
/// `row[z] = −c ω(aj, a_z) (id 2φ'_z + 4φ''_z (pa − xa_z)(pb − xb_z))`; returns Σ_z row[z].
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn hessian_row<const P: bool>(
    c: f64,
    aj: f64,
    a: &[f64],
    d1: &[f64],
    d2: &[f64],
    pa: f64,
    xa: &[f64],
    pb: f64,
    xb: &[f64],
    id: f64,
    row: &mut [f64],
) -> f64 {
    let n = row.len();
    let (a, d1, d2, xa, xb) = (&a[..n], &d1[..n], &d2[..n], &xa[..n], &xb[..n]);
    for z in 0..n {
        let w = c * omega::<P>(aj, a[z]);
        row[z] = -w * (id * d1[z] + d2[z] * (pa - xa[z]) * (pb - xb[z]));
    }
    lane_sum(row)
}

#[inline(always)]
fn hessian_gen<K: Radial, const P: bool>(
    _k: K,
    s: Samples<'_>,
    dv: &Derivs,
    sigma: f64,
    wm: &mut [f64],
) {
    let n = s.n;
    let n3 = s.d * n;
    let xs = &s.xs[..n3];
    let c = sigma * pair_factor(&s);
    let pairs = upper_pairs(s.d);
    for j in 0..n {
        let (d1, d2) = (&dv.d1[j * n..(j + 1) * n], &dv.d2[j * n..(j + 1) * n]);
        let aj = s.a[j];
        let (w1, w2) = (
            -2.0 * sigma * aj * dv.d1ref[j],
            -2.0 * sigma * aj * dv.d2ref[j],
        );
        for &(a, b) in &pairs {
            let (xa, xb) = (&xs[a * n..(a + 1) * n], &xs[b * n..(b + 1) * n]);
            let (pa, pb) = (xa[j], xb[j]);
            let id = if a == b { 1.0 } else { 0.0 };
            // Row (a n + j), column block b: −ω_jz ∂²K_jz/∂x_j,a∂x_j,b off the diagonal;
            // the diagonal block is minus the sum of the others (row[j] = 0 in the loop:
            // the zero diagonal of dv) plus the reference term.
            let ro = (a * n + j) * n3 + b * n;
            let row = &mut wm[ro..ro + n];
            let sum = hessian_row::<P>(c, aj, s.a, d1, d2, pa, xa, pb, xb, id, row);
            let (ea, eb) = (pa - s.x_ref[a], pb - s.x_ref[b]);
            row[j] = -sum + w1 * id + w2 * ea * eb;
            if a != b {
                let ro2 = (b * n + j) * n3 + a * n;
                wm.copy_within(ro..ro + n, ro2);
            }
        }
    }
}
