//! Elementwise kernels on slices, layout conversions between row-major and padded
//! column-major arrays, and per-sample column dot products: the vector kernels of the MLP,
//! written in fixed blocks so that they vectorize without a scalar tail.

use super::fmadd;

/// SIMD block of the elementwise loops and padding unit of the internal leading dimension.
/// Explicit fixed-size blocks vectorize without a scalar tail (LLVM's own vectorization of
/// a length-155 loop leaves up to 31 scalar iterations).
pub(crate) const LANES: usize = 8;

/// `dst = a ⊙ b` (elementwise).
#[inline(always)]
pub(crate) fn mul_into(dst: &mut [f64], a: &[f64], b: &[f64]) {
    let mut d = dst.chunks_exact_mut(LANES);
    let (mut ac, mut bc) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    for ((d, a), b) in (&mut d).zip(&mut ac).zip(&mut bc) {
        for u in 0..LANES {
            d[u] = a[u] * b[u];
        }
    }
    let (d, a, b) = (d.into_remainder(), ac.remainder(), bc.remainder());
    for ((d, &a), &b) in d.iter_mut().zip(a).zip(b) {
        *d = a * b;
    }
}

/// `dst ⊙= a`.
#[inline(always)]
pub(crate) fn mul_assign(dst: &mut [f64], a: &[f64]) {
    let mut d = dst.chunks_exact_mut(LANES);
    let mut ac = a.chunks_exact(LANES);
    for (d, a) in (&mut d).zip(&mut ac) {
        for u in 0..LANES {
            d[u] *= a[u];
        }
    }
    for (d, &a) in d.into_remainder().iter_mut().zip(ac.remainder()) {
        *d *= a;
    }
}

/// `dst = s a`.
#[inline(always)]
pub(crate) fn scale_into(dst: &mut [f64], a: &[f64], s: f64) {
    let mut d = dst.chunks_exact_mut(LANES);
    let mut ac = a.chunks_exact(LANES);
    for (d, a) in (&mut d).zip(&mut ac) {
        for u in 0..LANES {
            d[u] = a[u] * s;
        }
    }
    for (d, &a) in d.into_remainder().iter_mut().zip(ac.remainder()) {
        *d = a * s;
    }
}

/// `dst` (rows, cols) row-major = the first `rows` rows of `src` (ld, cols) column-major.
#[inline(always)]
pub(crate) fn rm_from_cm(dst: &mut [f64], src: &[f64], rows: usize, cols: usize, ld: usize) {
    for (r, drow) in dst.chunks_exact_mut(cols).enumerate().take(rows) {
        for (c, v) in drow.iter_mut().enumerate() {
            *v = src[c * ld + r];
        }
    }
}

/// `dst` (ld, cols) column-major = `src` (rows, cols) row-major, zero-padded to ld rows.
#[inline(always)]
pub(crate) fn cm_from_rm(dst: &mut [f64], src: &[f64], rows: usize, cols: usize, ld: usize) {
    for (c, dcol) in dst.chunks_exact_mut(ld).enumerate().take(cols) {
        for (r, v) in dcol.iter_mut().enumerate() {
            *v = if r < rows { src[r * cols + c] } else { 0.0 };
        }
    }
}

/// Samples per register block of [`add_column_dots`] (the path for n_in > 8): 4 AVX-512 or
/// 8 AVX2 accumulators, enough to hide the FMA latency at two loads per FMA.
const DOT_BLOCK: usize = 32;

/// One register block of [`add_column_dots`] starting at sample `j0` (a named function, as
/// closures are not reliably inlined into the multiversioned callers).
#[inline(always)]
fn dots_block<const F: bool>(
    t: &[f64],
    ldt: usize,
    g: &[f64],
    ldg: usize,
    d: usize,
    j0: usize,
) -> [f64; DOT_BLOCK] {
    let mut a = [0.0; DOT_BLOCK];
    for k in 0..d {
        let tk = &t[k * ldt + j0..][..DOT_BLOCK];
        let gk = &g[k * ldg + j0..][..DOT_BLOCK];
        for u in 0..DOT_BLOCK {
            a[u] = fmadd::<F>(tk[u], gk[u], a[u]);
        }
    }
    a
}

/// `acc[j] += Σ_k t[k·ldt + j] g[k·ldg + j]` for `j < acc.len()`: per-sample dot products
/// over the columns of two column-major matrices, accumulated in registers per block of
/// samples (the last block overlaps the previous one instead of a scalar tail).
#[inline(always)]
pub(crate) fn add_column_dots<const F: bool>(
    acc: &mut [f64],
    t: &[f64],
    ldt: usize,
    g: &[f64],
    ldg: usize,
    d: usize,
) {
    const B: usize = DOT_BLOCK;
    let n = acc.len();
    if n < B {
        for (j, v) in acc.iter_mut().enumerate() {
            for k in 0..d {
                *v = fmadd::<F>(t[k * ldt + j], g[k * ldg + j], *v);
            }
        }
        return;
    }
    let mut j0 = 0;
    while j0 + B <= n {
        let a = dots_block::<F>(t, ldt, g, ldg, d, j0);
        for (v, a) in acc[j0..j0 + B].iter_mut().zip(a) {
            *v += a;
        }
        j0 += B;
    }
    if j0 < n {
        let start = n - B;
        let a = dots_block::<F>(t, ldt, g, ldg, d, start);
        for (v, a) in acc[j0..].iter_mut().zip(&a[j0 - start..]) {
            *v += a;
        }
    }
}
