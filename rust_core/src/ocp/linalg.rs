//! Small dense kernels on row-major slices (faer's GEMM for the large products) and the
//! quadratic form both NLPs use for their costs (any size; sums in the order of the written-out
//! 3×3 formulas they replaced, bit for bit).

use faer::{Accum, MatMut, MatRef, Par};

/// `dst (m×n) = [dst +] alpha · op(a) · op(b)`, all row-major and contiguous.
///
/// `a` is stored (m×k), or (k×m) if `ta`; `b` is stored (k×n), or (n×k) if `tb`.
/// Slice lengths are the caller's invariant (checked in debug builds by faer).
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm(
    dst: &mut [f64],
    m: usize,
    n: usize,
    k: usize,
    accumulate: bool,
    alpha: f64,
    a: &[f64],
    ta: bool,
    b: &[f64],
    tb: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    let dst = MatMut::from_row_major_slice_mut(&mut dst[..m * n], m, n);
    let a = if ta {
        MatRef::from_row_major_slice(&a[..k * m], k, m).transpose()
    } else {
        MatRef::from_row_major_slice(&a[..m * k], m, k)
    };
    let b = if tb {
        MatRef::from_row_major_slice(&b[..n * k], n, k).transpose()
    } else {
        MatRef::from_row_major_slice(&b[..k * n], k, n)
    };
    let acc = if accumulate {
        Accum::Add
    } else {
        Accum::Replace
    };
    faer::linalg::matmul::matmul(dst, acc, a, b, alpha, Par::Seq);
}

/// `y (n) [+]= alpha · Aᵀ x` with A (m×n) row-major.
pub(crate) fn gemv_t(y: &mut [f64], a: &[f64], m: usize, n: usize, x: &[f64], alpha: f64) {
    for i in 0..m {
        let xi = alpha * x[i];
        if xi != 0.0 {
            let row = &a[i * n..(i + 1) * n];
            for (yj, aij) in y.iter_mut().zip(row) {
                *yj += xi * aij;
            }
        }
    }
}

/// `dst += s · S` with S the symmetric n×n matrix (row-major) from lower-triangle multipliers
/// `μ` (rows of the triangle in order: 00, 10, 11, 20, …) such that `Σ_{a≥b} μ_ab M_ab =
/// ½ tr(S M)` for every symmetric M: `S_aa = 2 μ_aa`, `S_ab = μ_ab`.
pub(crate) fn add_sym_from_tri_multipliers(dst: &mut [f64], mu: &[f64], n: usize, s: f64) {
    let mut t = 0;
    for a in 0..n {
        for b in 0..=a {
            if a == b {
                dst[n * a + a] += s * (2.0 * mu[t]);
            } else {
                dst[n * a + b] += s * mu[t];
                dst[n * b + a] += s * mu[t];
            }
            t += 1;
        }
    }
}

/// `Σ_k f(k)` for k = 0..n (n ≥ 1), summed left to right from the first term (the order of
/// the written-out sums this replaces, bit for bit).
#[inline(always)]
pub(crate) fn sum_first(n: usize, f: impl Fn(usize) -> f64) -> f64 {
    let mut s = f(0);
    for k in 1..n {
        s += f(k);
    }
    s
}

/// `(y − r)ᵀ M (y − r)` for an n×n row-major M (n = `y.len()`), adding its gradient
/// `2 M (y − r)` to `grad`.
pub(crate) fn quad(m: &[f64], y: &[f64], r: &[f64], grad: Option<&mut [f64]>) -> f64 {
    let n = y.len();
    let d = |k: usize| y[k] - r[k];
    let md = |a: usize| sum_first(n, |b| m[n * a + b] * d(b));
    if let Some(g) = grad {
        for k in 0..n {
            g[k] += 2.0 * md(k);
        }
    }
    sum_first(n, |k| d(k) * md(k))
}
