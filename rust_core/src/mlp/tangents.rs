//! The fused pass over the stacked forward tangents ∇z_l of one layer: curvature terms of the
//! contracted Hessian and the σ' scaling for the next layer's GEMM, in registers.

use super::pair;
use crate::vmath;

/// Largest input dimension with a register-blocked [`tangent_pass`]; above it, separate
/// passes (`vmath::slices::add_column_dots`).
pub(super) const MAX_FUSED_IN: usize = 8;

/// Operands of [`tangent_pass`] for one layer l >= 1.
pub(super) struct TangentPass<'a> {
    /// ∇z_l, (N·ld, d) column-major, row i·ld + j; scaled in place by σ' if `d1` is given.
    pub g: &'a mut [f64],
    /// Leading dimension (padded batch size) of every column.
    pub ld: usize,
    /// Width d of layer l.
    pub d: usize,
    /// Curvature weights (ld, d), used when `acc` is given.
    pub c: &'a [f64],
    /// σ'(z_l) (ld, d), or empty for no scaling.
    pub d1: &'a [f64],
    /// Packed Hessian lower triangles (ld, N(N+1)/2), or `None`.
    pub acc: Option<&'a mut [f64]>,
}

/// [`tangent_pass`] with the accumulators for `n_in` input directions in registers.
#[inline(always)]
pub(super) fn tangent_pass_dispatch<const F: bool, const W: usize>(
    p: TangentPass<'_>,
    n_in: usize,
) {
    match n_in {
        1 => tangent_pass::<F, W, 1>(p),
        2 => tangent_pass::<F, W, 2>(p),
        3 => tangent_pass::<F, W, 3>(p),
        4 => tangent_pass::<F, W, 4>(p),
        5 => tangent_pass::<F, W, 5>(p),
        6 => tangent_pass::<F, W, 6>(p),
        7 => tangent_pass::<F, W, 7>(p),
        _ => tangent_pass::<F, W, 8>(p),
    }
}

/// For blocks of W samples (outer) and columns k (inner): `acc[(i1,i2)] += Σ_k c_k g_{i1,k}
/// g_{i2,k}` with the N(N+1)/2 accumulators in registers, and `g ← g ⊙ σ'` in the same pass,
/// so that the (L2-resident) tangents are read and written once.
#[inline(always)]
fn tangent_pass<const F: bool, const W: usize, const N: usize>(p: TangentPass<'_>) {
    let TangentPass {
        g,
        ld,
        d,
        c,
        d1,
        mut acc,
    } = p;
    let nn = N * ld;
    let curv = acc.is_some();
    let scale = !d1.is_empty();
    let mut jb = 0;
    while jb + W <= ld {
        let mut a = [[[0.0f64; W]; N]; N];
        for k in 0..d {
            let mut gi = [[0.0f64; W]; N];
            for (i, gv) in gi.iter_mut().enumerate() {
                gv.copy_from_slice(&g[k * nn + i * ld + jb..][..W]);
            }
            if curv {
                let ck = &c[k * ld + jb..][..W];
                for i1 in 0..N {
                    let mut t = [0.0f64; W];
                    for u in 0..W {
                        t[u] = ck[u] * gi[i1][u];
                    }
                    for i2 in 0..=i1 {
                        for u in 0..W {
                            a[i1][i2][u] = vmath::fmadd::<F>(t[u], gi[i2][u], a[i1][i2][u]);
                        }
                    }
                }
            }
            if scale {
                // Loads into locals before the stores: lets LLVM vectorize without alias checks.
                let mut dk = [0.0f64; W];
                dk.copy_from_slice(&d1[k * ld + jb..][..W]);
                for (i, gv) in gi.iter().enumerate() {
                    let mut out = [0.0f64; W];
                    for u in 0..W {
                        out[u] = gv[u] * dk[u];
                    }
                    g[k * nn + i * ld + jb..][..W].copy_from_slice(&out);
                }
            }
        }
        if let Some(acc) = acc.as_deref_mut() {
            for i1 in 0..N {
                for i2 in 0..=i1 {
                    let dst = &mut acc[pair(i1, i2) * ld + jb..][..W];
                    let mut sum = [0.0f64; W];
                    sum.copy_from_slice(dst);
                    for u in 0..W {
                        sum[u] += a[i1][i2][u];
                    }
                    dst.copy_from_slice(&sum);
                }
            }
        }
        jb += W;
    }
}
