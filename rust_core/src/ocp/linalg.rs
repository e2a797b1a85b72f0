//! Small dense kernels on row-major slices (faer's GEMM for the large products) and the
//! 3×3 quadratic form both NLPs use for their costs.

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

/// Symmetric 3×3 matrix from lower-triangle multipliers `(00, 10, 11, 20, 21, 22)` such that
/// `Σ_{a≥b} μ_ab M_ab = ½ tr(S M)` for every symmetric M: `S_aa = 2 μ_aa`, `S_ab = μ_ab`.
pub(crate) fn sym_from_tri_multipliers(mu: &[f64]) -> [f64; 9] {
    [
        2.0 * mu[0],
        mu[1],
        mu[3],
        mu[1],
        2.0 * mu[2],
        mu[4],
        mu[3],
        mu[4],
        2.0 * mu[5],
    ]
}

/// `(y − r)ᵀ M (y − r)` for a 3×3 row-major M, adding its gradient `2 M (y − r)` to `grad`.
pub(crate) fn quad3(m: &[f64; 9], y: &[f64], r: &[f64], grad: Option<&mut [f64]>) -> f64 {
    let d = [y[0] - r[0], y[1] - r[1], y[2] - r[2]];
    let md = [
        m[0] * d[0] + m[1] * d[1] + m[2] * d[2],
        m[3] * d[0] + m[4] * d[1] + m[5] * d[2],
        m[6] * d[0] + m[7] * d[1] + m[8] * d[2],
    ];
    if let Some(g) = grad {
        for k in 0..3 {
            g[k] += 2.0 * md[k];
        }
    }
    d[0] * md[0] + d[1] * md[1] + d[2] * md[2]
}
