//! Small dense algebra of the sample NLP: the lower-triangular factor L (n_x (n_x + 1)/2
//! entries, row by row, see [`Blk::tri`]), Gram matrices LLᵀ and K̃K̃ᵀ, PCE moments and small
//! symmetric products. All full matrices are row-major; n is n_x unless said otherwise. The
//! sums run in the order of the written-out 3×3 formulas they generalise (bit for bit).

use super::layout::Blk;

/// Mean `X̂[0]` (n) and covariance X̃ᵀX̃ (n × n) of PCE coefficients X̂ (p × n): with an
/// orthonormal basis the mean is the first coefficient and the covariance the Gram matrix of
/// the others.
pub(super) fn pce_moments(xhat: &[f64], p: usize, n: usize) -> (Vec<f64>, Vec<f64>) {
    let mean = xhat[..n].to_vec();
    let mut c = vec![0.0; n * n];
    for pp in 1..p {
        let x = &xhat[n * pp..n * pp + n];
        for a in 0..n {
            for b in 0..n {
                c[n * a + b] += x[a] * x[b];
            }
        }
    }
    (mean, c)
}

/// `Σ_ab M_ab N_ab` = tr(M N) for symmetric M, N of the same size.
pub(super) fn trace_prod(m: &[f64], n: &[f64]) -> f64 {
    m.iter().zip(n).map(|(a, b)| a * b).sum()
}

/// L Lᵀ (n × n) from the lower-triangle entries.
pub(super) fn gram_l(l: &[f64], n: usize) -> Vec<f64> {
    gram_k(&unpack_l(l, n), n, n)
}

/// K Kᵀ (rows × rows) from a row-major K (rows × cols).
pub(super) fn gram_k(k: &[f64], rows: usize, cols: usize) -> Vec<f64> {
    let mut g = vec![0.0; rows * rows];
    for a in 0..rows {
        for b in 0..rows {
            g[rows * a + b] = (0..cols).map(|c| k[cols * a + c] * k[cols * b + c]).sum();
        }
    }
    g
}

/// The full n × n L from its lower-triangle entries.
fn unpack_l(l: &[f64], n: usize) -> Vec<f64> {
    let mut full = vec![0.0; n * n];
    let mut t = 0;
    for a in 0..n {
        for c in 0..=a {
            full[n * a + c] = l[t];
            t += 1;
        }
    }
    full
}

/// ‖row r of L‖² (the variance of x_r, as Cov x = LLᵀ).
pub(super) fn row_norm2_l(l: &[f64], r: usize) -> f64 {
    (0..=r).map(|c| l[r * (r + 1) / 2 + c].powi(2)).sum()
}

/// (S L) restricted to the lower triangle: the gradient of ½ tr(S LLᵀ).
pub(super) fn sym_times_l(s: &[f64], l: &[f64], n: usize) -> Vec<f64> {
    let full = unpack_l(l, n);
    let mut out = Vec::with_capacity(n * (n + 1) / 2);
    for a in 0..n {
        for c in 0..=a {
            out.push((0..n).map(|b| s[n * a + b] * full[n * b + c]).sum());
        }
    }
    out
}

/// S K (rows × cols) for S (rows × rows) and K (rows × cols): the gradient of ½ tr(S KKᵀ).
pub(super) fn sym_times_full(s: &[f64], k: &[f64], rows: usize, cols: usize) -> Vec<f64> {
    let mut out = vec![0.0; rows * cols];
    for a in 0..rows {
        for c in 0..cols {
            out[cols * a + c] = (0..rows).map(|b| s[rows * a + b] * k[cols * b + c]).sum();
        }
    }
    out
}

/// ∂(LLᵀ)_t/∂L_e (nt × nt, row-major) for the lower-triangle pairs t and entries e.
pub(super) fn jac_llt(bk: &Blk, l: &[f64]) -> Vec<f64> {
    let (nt, lo) = (bk.nt, bk.lo());
    let mut j = vec![0.0; nt * nt];
    for (t, (a, b)) in bk.tri().into_iter().enumerate() {
        for c in 0..=b {
            j[nt * t + bk.lidx(a, c) - lo] += l[bk.lidx(b, c) - lo];
            j[nt * t + bk.lidx(b, c) - lo] += l[bk.lidx(a, c) - lo];
        }
    }
    j
}

/// s M.
pub(super) fn scale(m: &[f64], s: f64) -> Vec<f64> {
    m.iter().map(|x| s * x).collect()
}

/// dst += s M.
pub(super) fn add_scaled(dst: &mut [f64], m: &[f64], s: f64) {
    for (d, x) in dst.iter_mut().zip(m) {
        *d += s * x;
    }
}

/// ψ_p += X̂_p S for the rows p ≥ 1 of the PCE coefficients X̂ (p × n): the adjoint of a
/// term ½ tr(S X̃ᵀX̃) on the coefficients.
pub(super) fn add_rows_times_sym(psi: &mut [f64], xhat: &[f64], p: usize, s: &[f64], n: usize) {
    for pp in 1..p {
        let x = &xhat[n * pp..n * (pp + 1)];
        for b in 0..n {
            let mut t = x[0] * s[b];
            for a in 1..n {
                t += x[a] * s[n * a + b];
            }
            psi[n * pp + b] += t;
        }
    }
}

/// `hb += ∇²_L ½ tr(S LLᵀ)` on the L entries of a block (hb: nb × nb row-major): the entry
/// δ_cc' S_ab at (L_ac, L_bc'). All terms of the objective and constraints quadratic in LLᵀ
/// add their S first, so that this runs once per block.
pub(super) fn add_gram_l_hessian(bk: &Blk, hb: &mut [f64], s: &[f64]) {
    let (n, nb) = (bk.nx, bk.nb);
    for a in 0..n {
        for b in 0..n {
            for c in 0..=a.min(b) {
                hb[nb * bk.lidx(a, c) + bk.lidx(b, c)] += s[n * a + b];
            }
        }
    }
}
