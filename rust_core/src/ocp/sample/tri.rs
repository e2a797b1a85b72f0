//! 3×3 algebra of the sample NLP: the lower-triangular factor L (6 entries, row by row, see
//! [`TRI`]), Gram matrices LLᵀ and K̃K̃ᵀ, PCE moments and small symmetric products. All full
//! matrices are 3×3 row-major.

use super::layout::{lidx, LO, NB, TRI};

/// Mean `X̂[0]` and covariance X̃ᵀX̃ (full 3×3) of PCE coefficients X̂ (p × 3): with an
/// orthonormal basis the mean is the first coefficient and the covariance the Gram matrix of
/// the others.
pub(super) fn pce_moments(xhat: &[f64], p: usize) -> ([f64; 3], [f64; 9]) {
    let mean = [xhat[0], xhat[1], xhat[2]];
    let mut c = [0.0; 9];
    for pp in 1..p {
        let x = &xhat[3 * pp..3 * pp + 3];
        for a in 0..3 {
            for b in 0..3 {
                c[3 * a + b] += x[a] * x[b];
            }
        }
    }
    (mean, c)
}

/// `Σ_ab M_ab N_ab` = tr(M N) for symmetric M, N.
pub(super) fn trace_prod(m: &[f64; 9], n: &[f64; 9]) -> f64 {
    m.iter().zip(n).map(|(a, b)| a * b).sum()
}

/// L Lᵀ (full 3×3) from the 6 lower-triangle entries.
pub(super) fn gram_l(l6: &[f64]) -> [f64; 9] {
    gram_k(&unpack_l(l6))
}

/// K Kᵀ (full 3×3) from a row-major 3×3 K.
pub(super) fn gram_k(k9: &[f64]) -> [f64; 9] {
    let mut g = [0.0; 9];
    for a in 0..3 {
        for b in 0..3 {
            g[3 * a + b] = (0..3).map(|c| k9[3 * a + c] * k9[3 * b + c]).sum();
        }
    }
    g
}

/// The full 3×3 L from its 6 lower-triangle entries.
fn unpack_l(l6: &[f64]) -> [f64; 9] {
    [l6[0], 0.0, 0.0, l6[1], l6[2], 0.0, l6[3], l6[4], l6[5]]
}

/// ‖row r of L‖² (the variance of x_r, as Cov x = LLᵀ).
pub(super) fn row_norm2_l(l6: &[f64], r: usize) -> f64 {
    (0..=r).map(|c| l6[r * (r + 1) / 2 + c].powi(2)).sum()
}

/// (S L) restricted to the lower triangle, 6 entries: the gradient of ½ tr(S LLᵀ).
pub(super) fn sym_times_l(s: &[f64; 9], l6: &[f64]) -> [f64; 6] {
    let l = unpack_l(l6);
    let mut out = [0.0; 6];
    for (t, &(a, c)) in TRI.iter().enumerate() {
        out[t] = (0..3).map(|b| s[3 * a + b] * l[3 * b + c]).sum();
    }
    out
}

/// S K (3×3 row-major): the gradient of ½ tr(S KKᵀ).
pub(super) fn sym_times_full(s: &[f64; 9], k9: &[f64]) -> [f64; 9] {
    let mut out = [0.0; 9];
    for a in 0..3 {
        for c in 0..3 {
            out[3 * a + c] = (0..3).map(|b| s[3 * a + b] * k9[3 * b + c]).sum();
        }
    }
    out
}

/// ∂(LLᵀ)_t/∂L_e (6 × 6, row-major) for the lower-triangle pairs t and entries e.
pub(super) fn jac_llt(l6: &[f64]) -> [f64; 36] {
    let mut j = [0.0; 36];
    for (t, &(a, b)) in TRI.iter().enumerate() {
        for c in 0..=b {
            j[6 * t + lidx(a, c) - LO] += l6[lidx(b, c) - LO];
            j[6 * t + lidx(b, c) - LO] += l6[lidx(a, c) - LO];
        }
    }
    j
}

/// s M.
pub(super) fn scale9(m: &[f64; 9], s: f64) -> [f64; 9] {
    m.map(|x| s * x)
}

/// dst += s M.
pub(super) fn add9(dst: &mut [f64; 9], m: &[f64; 9], s: f64) {
    for (d, x) in dst.iter_mut().zip(m) {
        *d += s * x;
    }
}

/// ψ_p += X̂_p S for the rows p ≥ 1 of the PCE coefficients X̂ (p × 3): the adjoint of a
/// term ½ tr(S X̃ᵀX̃) on the coefficients.
pub(super) fn add_rows_times_sym(psi: &mut [f64], xhat: &[f64], p: usize, s: &[f64; 9]) {
    for pp in 1..p {
        let x = [xhat[3 * pp], xhat[3 * pp + 1], xhat[3 * pp + 2]];
        for b in 0..3 {
            psi[3 * pp + b] += x[0] * s[b] + x[1] * s[3 + b] + x[2] * s[6 + b];
        }
    }
}

/// `hb += ∇²_L ½ tr(S LLᵀ)` on the L entries of a block (hb: NB × NB row-major): the entry
/// δ_cc' S_ab at (L_ac, L_bc'). All terms of the objective and constraints quadratic in LLᵀ
/// add their S first, so that this runs once per block.
pub(super) fn add_gram_l_hessian(hb: &mut [f64], s: &[f64; 9]) {
    for a in 0..3 {
        for b in 0..3 {
            for c in 0..=a.min(b) {
                hb[NB * lidx(a, c) + lidx(b, c)] += s[3 * a + b];
            }
        }
    }
}
