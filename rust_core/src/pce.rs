//! Hermite polynomial chaos: multi-indices, orthonormal basis, weighted ridge projection.
//!
//! The basis is the tensorised orthonormal probabilists' Hermite family
//! `Φ_α(z) = Π_i He_{α_i}(z_i) / √(α_i!)`, orthonormal under the standard normal measure.
//! Coefficients of a function sampled at fixed draws `z_j` are `ŵ = A ν̄` with the projection
//! matrix of the paper's eq. `ls_solution`,
//!
//! `A = (λ Φᵀ Γ² Φ + W²)⁻¹ λ Φᵀ Γ²`,  `Γ = diag(exp(−‖z_j‖²/2))`,  `W = diag(w_{|α|})`,
//!
//! where Γ is the standard normal density divided by its peak (see `docs/method.md`).
//! Matrices are row-major `Vec<f64>`; shapes are given as `(rows, cols)`.

use crate::error::{check_finite, Error, Result};
use faer::linalg::solvers::Solve;
use faer::{Mat, Side};

/// Largest number of stored multi-index entries (`P · dim`) accepted, to turn a runaway
/// `(dim, degree)` into an error rather than an allocation failure.
const MAX_INDEX_ENTRIES: usize = 1 << 26;

/// A set of multi-indices `α ∈ ℕ^dim`, stored flat and row-major: `(P, dim)`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MultiIndices {
    dim: usize,
    data: Vec<usize>,
}

impl MultiIndices {
    /// Wraps a flat row-major `(P, dim)` table of exponents.
    ///
    /// # Errors
    /// [`Error::InvalidArgument`] if `dim == 0` or the set is empty;
    /// [`Error::Shape`] if `data.len()` is not a multiple of `dim`.
    pub fn from_flat(dim: usize, data: Vec<usize>) -> Result<Self> {
        if dim == 0 {
            return Err(Error::InvalidArgument("indices: dim must be >= 1".into()));
        }
        if data.len() % dim != 0 {
            return Err(Error::shape(
                "indices",
                format!("(P, {dim}) flat, a multiple of {dim}"),
                format!("{} entries", data.len()),
            ));
        }
        if data.is_empty() {
            return Err(Error::InvalidArgument(
                "indices: at least one multi-index is needed".into(),
            ));
        }
        Ok(Self { dim, data })
    }

    /// Number of variables.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Number of multi-indices `P`.
    pub fn len(&self) -> usize {
        self.data.len() / self.dim
    }

    /// Always `false`: a set holds at least one multi-index.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The `k`-th multi-index, or `None` if `k >= P`.
    pub fn get(&self, k: usize) -> Option<&[usize]> {
        self.data.get(k * self.dim..(k + 1) * self.dim)
    }

    /// Iterator over the multi-indices in storage order.
    pub fn iter(&self) -> std::slice::ChunksExact<'_, usize> {
        self.data.chunks_exact(self.dim)
    }

    /// The flat row-major `(P, dim)` table.
    pub fn as_flat(&self) -> &[usize] {
        &self.data
    }

    /// Total degrees `|α|`, length `P`.
    pub fn total_degrees(&self) -> Vec<usize> {
        self.iter().map(|a| a.iter().sum()).collect()
    }

    /// Largest total degree in the set.
    pub fn max_total_degree(&self) -> usize {
        self.iter().map(|a| a.iter().sum()).max().unwrap_or(0)
    }

    /// Largest single exponent in the set.
    pub fn max_exponent(&self) -> usize {
        self.data.iter().copied().max().unwrap_or(0)
    }
}

/// `C(n, k)` with overflow checking.
fn binomial(n: usize, k: usize) -> Option<usize> {
    let k = k.min(n.checked_sub(k)?);
    let mut acc: usize = 1;
    for i in 0..k {
        // acc · (n − i) / (i + 1) stays an integer at every step.
        acc = acc.checked_mul(n - i)? / (i + 1);
    }
    Some(acc)
}

/// All multi-indices of total degree `|α| ≤ degree` in `dim` variables,
/// `P = C(dim + degree, degree)` of them.
///
/// Order: graded by total degree (0, 1, …, degree); within one total degree, descending
/// lexicographic order (the exponent of the first variable decreases first). For `dim = 2`,
/// `degree = 2`: `(0,0), (1,0), (0,1), (2,0), (1,1), (0,2)`. The first index is always the
/// constant `(0, …, 0)`, so row 0 of a coefficient matrix is the mean.
///
/// # Errors
/// [`Error::InvalidArgument`] if `dim == 0` or the set would be unreasonably large.
///
/// # Example
/// ```
/// let idx = gemsmpc_core::pce::multi_indices(2, 2).unwrap();
/// assert_eq!(idx.len(), 6);
/// assert_eq!(idx.get(3), Some(&[2usize, 0][..]));
/// ```
pub fn multi_indices(dim: usize, degree: usize) -> Result<MultiIndices> {
    if dim == 0 {
        return Err(Error::InvalidArgument("dim must be >= 1".into()));
    }
    let too_large = || {
        Error::InvalidArgument(format!(
            "multi-index set for dim {dim}, degree {degree} is too large"
        ))
    };
    let p = dim
        .checked_add(degree)
        .and_then(|n| binomial(n, degree))
        .ok_or_else(too_large)?;
    if p.checked_mul(dim).is_none_or(|e| e > MAX_INDEX_ENTRIES) {
        return Err(too_large());
    }
    let mut data = Vec::with_capacity(p * dim);
    let mut alpha = vec![0usize; dim];
    for d in 0..=degree {
        push_degree(&mut alpha, 0, d, &mut data);
    }
    debug_assert_eq!(data.len(), p * dim);
    MultiIndices::from_flat(dim, data)
}

/// Appends every `α[pos..]` with sum `rest`, in descending lexicographic order.
fn push_degree(alpha: &mut [usize], pos: usize, rest: usize, out: &mut Vec<usize>) {
    if pos + 1 == alpha.len() {
        alpha[pos] = rest;
        out.extend_from_slice(alpha);
        return;
    }
    for a in (0..=rest).rev() {
        alpha[pos] = a;
        push_degree(alpha, pos + 1, rest - a, out);
    }
}

fn check_z(z: &[f64], n: usize, dim: usize) -> Result<()> {
    if dim == 0 {
        return Err(Error::InvalidArgument("z: dim must be >= 1".into()));
    }
    if n == 0 {
        return Err(Error::InvalidArgument(
            "z: at least one draw is needed".into(),
        ));
    }
    if n.checked_mul(dim) != Some(z.len()) {
        return Err(Error::shape(
            "z",
            format!("({n}, {dim}) = {} entries", n.saturating_mul(dim)),
            format!("{} entries", z.len()),
        ));
    }
    check_finite("z", z)
}

fn check_indices(indices: &MultiIndices, dim: usize) -> Result<()> {
    if indices.dim() != dim {
        return Err(Error::shape(
            "indices",
            format!("(P, {dim})"),
            format!("({}, {})", indices.len(), indices.dim()),
        ));
    }
    Ok(())
}

/// Orthonormal probabilists' Hermite basis at the draws `z`.
///
/// `z` is `(n, dim)` row-major; the result is `(n, P)` row-major with
/// `Φ[j, k] = Π_i He_{α_i}(z_{j,i}) / √(α_i!)`, `α = indices.get(k)`. The normalised
/// polynomials `ψ_m = He_m/√(m!)` follow the stable three-term recurrence
/// `ψ_{m+1}(x) = (x ψ_m(x) − √m ψ_{m−1}(x)) / √(m+1)`.
///
/// # Errors
/// [`Error::Shape`] on length mismatches, [`Error::InvalidArgument`] for `n == 0`,
/// [`Error::NonFinite`] if `z` holds NaN/∞, [`Error::Numerical`] if a value overflows.
pub fn hermite_basis(z: &[f64], n: usize, dim: usize, indices: &MultiIndices) -> Result<Vec<f64>> {
    check_z(z, n, dim)?;
    check_indices(indices, dim)?;
    let p = indices.len();
    let deg = indices.max_exponent();
    // psi[(i * (deg + 1)) + m] = ψ_m(z_{j,i}) for the current draw j.
    let mut psi = vec![0.0; dim * (deg + 1)];
    let mut out = vec![0.0; n * p];
    for (zj, row) in z.chunks_exact(dim).zip(out.chunks_exact_mut(p)) {
        for (&x, table) in zj.iter().zip(psi.chunks_exact_mut(deg + 1)) {
            table[0] = 1.0;
            if deg >= 1 {
                table[1] = x;
            }
            for m in 1..deg {
                let mf = m as f64;
                table[m + 1] = (x * table[m] - mf.sqrt() * table[m - 1]) / (mf + 1.0).sqrt();
            }
        }
        for (phi, alpha) in row.iter_mut().zip(indices.iter()) {
            *phi = alpha
                .iter()
                .zip(psi.chunks_exact(deg + 1))
                .map(|(&a, table)| table[a])
                .product();
        }
    }
    if !out.iter().all(|v| v.is_finite()) {
        return Err(Error::Numerical(
            "Hermite basis overflowed: |z| too large for the degree".into(),
        ));
    }
    Ok(out)
}

/// Which linear system [`projection_matrix`] factorises.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ProjectionMethod {
    /// [`ProjectionMethod::Woodbury`] if `P > n`, else [`ProjectionMethod::Direct`].
    #[default]
    Auto,
    /// Cholesky of the `P × P` normal matrix.
    Direct,
    /// Cholesky of the `n × n` matrix of the Woodbury (push-through) identity.
    Woodbury,
}

impl std::str::FromStr for ProjectionMethod {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "auto" => Ok(Self::Auto),
            "direct" => Ok(Self::Direct),
            "woodbury" => Ok(Self::Woodbury),
            _ => Err(Error::InvalidArgument(format!(
                "method must be 'auto', 'direct' or 'woodbury', got {s:?}"
            ))),
        }
    }
}

/// Weighted ridge projection matrix `A` (eq. `ls_solution`), `(P, n)` row-major:
///
/// `A = (λ Φᵀ Γ² Φ + W²)⁻¹ λ Φᵀ Γ²`, `Γ_jj = exp(−‖z_j‖²/2)`, `W_kk = degree_weights[|α_k|]`.
///
/// PCE coefficients of sampled outputs `ν̄ (n, m)` are then `A ν̄ (P, m)`.
///
/// Both methods work on the equilibrated system: with `B = √λ Γ Φ W⁻¹ (n, P)` and
/// `C = √λ Γ`, `λ Φᵀ Γ² Φ + W² = W (I + BᵀB) W`, so
///
/// - Direct: `A = W⁻¹ (I_P + BᵀB)⁻¹ Bᵀ C`,
/// - Woodbury: `A = W⁻¹ Bᵀ (I_n + B Bᵀ)⁻¹ C = W⁻² Φᵀ Γ (λ⁻¹ I + Γ Φ W⁻² Φᵀ Γ)⁻¹ Γ`,
///
/// equal by `(I + BᵀB)⁻¹ Bᵀ = Bᵀ (I + BBᵀ)⁻¹`. Both matrices are `I` plus a PSD term, so the
/// Cholesky factorisation cannot break down for finite input, and their condition number is
/// at most `1 + ‖B‖²`.
///
/// `degree_weights` has `max_k |α_k| + 1` entries, all `> 0`.
///
/// # Errors
/// [`Error::Shape`] on length mismatches, [`Error::InvalidArgument`] for `λ ≤ 0` or
/// non-positive weights, [`Error::NonFinite`] for NaN/∞ input, [`Error::Numerical`] if the
/// factorisation fails or the result is not finite.
pub fn projection_matrix(
    z: &[f64],
    n: usize,
    dim: usize,
    indices: &MultiIndices,
    lam: f64,
    degree_weights: &[f64],
    method: ProjectionMethod,
) -> Result<Vec<f64>> {
    check_z(z, n, dim)?;
    check_indices(indices, dim)?;
    if !lam.is_finite() {
        return Err(Error::NonFinite { what: "lam".into() });
    }
    if lam <= 0.0 {
        return Err(Error::InvalidArgument(format!(
            "lam must be > 0, got {lam}"
        )));
    }
    let max_deg = indices.max_total_degree();
    if degree_weights.len() != max_deg + 1 {
        return Err(Error::shape(
            "degree_weights",
            format!("({},) = max total degree {max_deg} + 1", max_deg + 1),
            format!("({},)", degree_weights.len()),
        ));
    }
    check_finite("degree_weights", degree_weights)?;
    if let Some(w) = degree_weights.iter().find(|&&w| w <= 0.0) {
        return Err(Error::InvalidArgument(format!(
            "degree_weights must all be > 0, got {w}"
        )));
    }

    let p = indices.len();
    let phi = hermite_basis(z, n, dim, indices)?;
    // Every |α| indexes into degree_weights: checked above against max_total_degree.
    let w: Vec<f64> = indices
        .total_degrees()
        .iter()
        .map(|&d| degree_weights[d])
        .collect();
    let sq = lam.sqrt();
    let c: Vec<f64> = z
        .chunks_exact(dim)
        .map(|zj| sq * (-0.5 * zj.iter().map(|v| v * v).sum::<f64>()).exp())
        .collect();
    let b = Mat::<f64>::from_fn(n, p, |j, k| c[j] * phi[j * p + k] / w[k]);

    let use_woodbury = match method {
        ProjectionMethod::Auto => p > n,
        ProjectionMethod::Direct => false,
        ProjectionMethod::Woodbury => true,
    };
    let singular = |e| Error::Numerical(format!("projection system is not positive definite: {e}"));

    let a = if use_woodbury {
        let mut t = &b * b.transpose();
        for j in 0..n {
            t[(j, j)] += 1.0;
        }
        // X = (I + BBᵀ)⁻¹ C, then A = W⁻¹ Bᵀ X.
        let mut x = Mat::<f64>::from_fn(n, n, |i, j| if i == j { c[j] } else { 0.0 });
        t.llt(Side::Lower).map_err(singular)?.solve_in_place(&mut x);
        let mut a = b.transpose() * &x;
        for k in 0..p {
            for j in 0..n {
                a[(k, j)] /= w[k];
            }
        }
        a
    } else {
        let mut s = b.transpose() * &b;
        for k in 0..p {
            s[(k, k)] += 1.0;
        }
        // Y = (I + BᵀB)⁻¹ Bᵀ C, then A = W⁻¹ Y.
        let mut y = Mat::<f64>::from_fn(p, n, |k, j| b[(j, k)] * c[j]);
        s.llt(Side::Lower).map_err(singular)?.solve_in_place(&mut y);
        for k in 0..p {
            for j in 0..n {
                y[(k, j)] /= w[k];
            }
        }
        y
    };

    let mut out = Vec::with_capacity(p * n);
    for k in 0..p {
        for j in 0..n {
            out.push(a[(k, j)]);
        }
    }
    if !out.iter().all(|v| v.is_finite()) {
        return Err(Error::Numerical("projection matrix is not finite".into()));
    }
    Ok(out)
}

/// Mean and covariance of a PCE from its coefficients (eqs. `PCE_mean`, `PCE_variance`).
///
/// `coeffs` is `(P, m)` row-major, row 0 the coefficient of the constant basis function.
/// Returns `mean (m)` = row 0 and `cov (m, m)` row-major `= X̃ᵀ X̃`, `X̃` = rows `1..P`
/// (valid for an orthonormal basis whose first function is the constant).
///
/// # Errors
/// [`Error::Shape`] if `coeffs.len() != p · m` or `p == 0`, [`Error::NonFinite`] on NaN/∞.
pub fn mean_covariance(coeffs: &[f64], p: usize, m: usize) -> Result<(Vec<f64>, Vec<f64>)> {
    if p == 0 || m == 0 || p.checked_mul(m) != Some(coeffs.len()) {
        return Err(Error::shape(
            "coeffs",
            format!("({p}, {m}) with P, m >= 1"),
            format!("{} entries", coeffs.len()),
        ));
    }
    check_finite("coeffs", coeffs)?;
    let mean = coeffs[..m].to_vec();
    let mut cov = vec![0.0; m * m];
    for row in coeffs.chunks_exact(m).skip(1) {
        for (a, &ra) in row.iter().enumerate() {
            for (b, &rb) in row.iter().enumerate() {
                cov[a * m + b] += ra * rb;
            }
        }
    }
    Ok((mean, cov))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg_normals(n: usize, seed: u64) -> Vec<f64> {
        // Box–Muller on a 64-bit LCG: deterministic, no extra dependency.
        let mut s = seed;
        let mut next = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        (0..n)
            .map(|_| {
                let (u1, u2) = (next(), next());
                (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
            })
            .collect()
    }

    fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn multi_index_order_and_count() {
        let idx = multi_indices(2, 2).unwrap();
        let rows: Vec<Vec<usize>> = idx.iter().map(|r| r.to_vec()).collect();
        assert_eq!(
            rows,
            vec![
                vec![0, 0],
                vec![1, 0],
                vec![0, 1],
                vec![2, 0],
                vec![1, 1],
                vec![0, 2]
            ]
        );
        for dim in 1..=6 {
            for degree in 0..=5 {
                let idx = multi_indices(dim, degree).unwrap();
                assert_eq!(idx.len(), binomial(dim + degree, degree).unwrap());
                let degs = idx.total_degrees();
                assert!(degs.windows(2).all(|w| w[0] <= w[1]));
                // Strictly descending lexicographic within each degree: all distinct too.
                for (r0, r1) in idx.iter().zip(idx.iter().skip(1)) {
                    let (d0, d1) = (r0.iter().sum::<usize>(), r1.iter().sum::<usize>());
                    assert!(d0 < d1 || r0 > r1);
                }
            }
        }
        assert_eq!(multi_indices(2, 3).unwrap().len(), 10);
        assert_eq!(multi_indices(5, 2).unwrap().len(), 21);
        assert!(multi_indices(0, 2).is_err());
        assert!(multi_indices(50, 50).is_err());
    }

    #[test]
    fn hermite_values_match_closed_form() {
        // Φ for α = (3, 2) at (x, y): He3(x) He2(y) / √(3! 2!).
        let idx = MultiIndices::from_flat(2, vec![3, 2, 4, 0]).unwrap();
        let (x, y) = (0.7, -1.3);
        let phi = hermite_basis(&[x, y], 1, 2, &idx).unwrap();
        let he3 = x * x * x - 3.0 * x;
        let he2 = y * y - 1.0;
        let he4 = x.powi(4) - 6.0 * x * x + 3.0;
        assert!((phi[0] - he3 * he2 / 12f64.sqrt()).abs() < 1e-14);
        assert!((phi[1] - he4 / 24f64.sqrt()).abs() < 1e-14);
    }

    #[test]
    fn basis_orthonormal_under_gauss_hermite() {
        // 3-point probabilists' Gauss–Hermite rule: nodes 0, ±√3, weights 2/3, 1/6;
        // exact for degree ≤ 5, so ψ_a ψ_b with a + b ≤ 4 per variable (degree ≤ 2).
        let nodes = [-(3f64.sqrt()), 0.0, 3f64.sqrt()];
        let wts = [1.0 / 6.0, 2.0 / 3.0, 1.0 / 6.0];
        let idx = multi_indices(2, 2).unwrap();
        let mut z = Vec::new();
        let mut q = Vec::new();
        for (a, wa) in nodes.iter().zip(wts) {
            for (b, wb) in nodes.iter().zip(wts) {
                z.extend_from_slice(&[*a, *b]);
                q.push(wa * wb);
            }
        }
        let p = idx.len();
        let phi = hermite_basis(&z, 9, 2, &idx).unwrap();
        for k in 0..p {
            for l in 0..p {
                let g: f64 = (0..9).map(|j| q[j] * phi[j * p + k] * phi[j * p + l]).sum();
                let expect = if k == l { 1.0 } else { 0.0 };
                assert!((g - expect).abs() < 1e-13, "G[{k},{l}] = {g}");
            }
        }
    }

    /// The literal formula, as the paper prints it, with faer's LU.
    fn literal_a(
        z: &[f64],
        n: usize,
        dim: usize,
        idx: &MultiIndices,
        lam: f64,
        wd: &[f64],
    ) -> Vec<f64> {
        let p = idx.len();
        let phi = hermite_basis(z, n, dim, idx).unwrap();
        let phi = Mat::<f64>::from_fn(n, p, |j, k| phi[j * p + k]);
        let g2: Vec<f64> = z
            .chunks_exact(dim)
            .map(|zj| (-zj.iter().map(|v| v * v).sum::<f64>()).exp())
            .collect();
        let degs = idx.total_degrees();
        let rhs = Mat::<f64>::from_fn(p, n, |k, j| lam * phi[(j, k)] * g2[j]);
        let mut m = &rhs * &phi;
        for k in 0..p {
            m[(k, k)] += wd[degs[k]] * wd[degs[k]];
        }
        let mut a = rhs.clone();
        m.partial_piv_lu().solve_in_place(&mut a);
        (0..p * n).map(|i| a[(i / n, i % n)]).collect()
    }

    #[test]
    fn direct_and_woodbury_match_literal_formula() {
        for &(dim, degree, n, lam) in &[(2, 3, 20, 200.0), (5, 2, 45, 2000.0), (5, 2, 12, 50.0)] {
            let idx = multi_indices(dim, degree).unwrap();
            let wd: Vec<f64> = (0..=degree).map(|d| 0.3f64.powi(d as i32)).collect();
            let z = lcg_normals(n * dim, 7 + n as u64);
            let lit = literal_a(&z, n, dim, &idx, lam, &wd);
            let scale = lit.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            for method in [
                ProjectionMethod::Direct,
                ProjectionMethod::Woodbury,
                ProjectionMethod::Auto,
            ] {
                let a = projection_matrix(&z, n, dim, &idx, lam, &wd, method).unwrap();
                let err = max_abs_diff(&a, &lit);
                assert!(
                    err < 1e-10 * scale.max(1.0),
                    "{dim} {degree} {n} {method:?}: {err}"
                );
            }
        }
    }

    #[test]
    fn projection_recovers_polynomial_in_span() {
        // With W → 0 and n ≥ P the projection is unregularised weighted least squares,
        // exact on the span.
        let (dim, degree, n) = (3, 2, 30);
        let idx = multi_indices(dim, degree).unwrap();
        let p = idx.len();
        let z = lcg_normals(n * dim, 99);
        let a =
            projection_matrix(&z, n, dim, &idx, 1.0, &[1e-9; 3], ProjectionMethod::Direct).unwrap();
        let phi = hermite_basis(&z, n, dim, &idx).unwrap();
        let coef: Vec<f64> = (0..p).map(|k| 1.0 / (k as f64 + 1.0) - 0.3).collect();
        let nu: Vec<f64> = (0..n)
            .map(|j| (0..p).map(|k| phi[j * p + k] * coef[k]).sum())
            .collect();
        let got: Vec<f64> = (0..p)
            .map(|k| (0..n).map(|j| a[k * n + j] * nu[j]).sum())
            .collect();
        assert!(max_abs_diff(&got, &coef) < 1e-8, "{got:?}");
    }

    #[test]
    fn mean_covariance_from_coefficients() {
        let c = [1.0, 2.0, 0.5, -1.0, 3.0, 0.25];
        let (mean, cov) = mean_covariance(&c, 3, 2).unwrap();
        assert_eq!(mean, vec![1.0, 2.0]);
        let expect = [0.25 + 9.0, -0.5 + 0.75, -0.5 + 0.75, 1.0 + 0.0625];
        assert!(max_abs_diff(&cov, &expect) < 1e-15);
        assert!(mean_covariance(&c, 4, 2).is_err());
        assert!(mean_covariance(&[f64::NAN], 1, 1).is_err());
    }

    #[test]
    fn bad_inputs_are_errors() {
        let idx = multi_indices(2, 1).unwrap();
        let z = lcg_normals(10, 1);
        let ok =
            |lam, wd: &[f64]| projection_matrix(&z, 5, 2, &idx, lam, wd, ProjectionMethod::Auto);
        assert!(ok(1.0, &[1.0, 0.5]).is_ok());
        assert!(matches!(
            ok(0.0, &[1.0, 0.5]),
            Err(Error::InvalidArgument(_))
        ));
        assert!(matches!(
            ok(-1.0, &[1.0, 0.5]),
            Err(Error::InvalidArgument(_))
        ));
        assert!(matches!(
            ok(f64::NAN, &[1.0, 0.5]),
            Err(Error::NonFinite { .. })
        ));
        assert!(matches!(
            ok(1.0, &[1.0, 0.0]),
            Err(Error::InvalidArgument(_))
        ));
        assert!(matches!(ok(1.0, &[1.0]), Err(Error::Shape { .. })));
        assert!(matches!(
            ok(1.0, &[1.0, f64::INFINITY]),
            Err(Error::NonFinite { .. })
        ));
        let mut zb = z.clone();
        zb[3] = f64::NAN;
        assert!(matches!(
            hermite_basis(&zb, 5, 2, &idx),
            Err(Error::NonFinite { .. })
        ));
        assert!(matches!(
            hermite_basis(&z, 4, 2, &idx),
            Err(Error::Shape { .. })
        ));
        assert!(matches!(
            hermite_basis(&z, 10, 1, &idx),
            Err(Error::Shape { .. })
        ));
        assert!(matches!(
            hermite_basis(&[1e200, 0.0], 1, 2, &multi_indices(2, 3).unwrap()),
            Err(Error::Numerical(_))
        ));
        assert!(MultiIndices::from_flat(2, vec![1, 0, 1]).is_err());
        assert!(MultiIndices::from_flat(2, vec![]).is_err());
        assert!("cholesky".parse::<ProjectionMethod>().is_err());
        assert_eq!(
            "Woodbury".parse::<ProjectionMethod>(),
            Ok(ProjectionMethod::Woodbury)
        );
    }

    #[test]
    fn default_sets_row0_sums_near_one() {
        // Peak-normalised Γ: Σ_j A[0, j] ≈ 1 (docs/method.md: ≈ 0.97–0.997 at steps ≥ 1).
        for &(dim, degree, n, lam, ref wd) in &[
            (2usize, 3usize, 20usize, 200.0, vec![1.0, 0.3, 0.1, 0.03]),
            (5, 2, 45, 2000.0, vec![1.0, 0.3, 0.1]),
        ] {
            let idx = multi_indices(dim, degree).unwrap();
            let z = lcg_normals(n * dim, 2025);
            let a = projection_matrix(&z, n, dim, &idx, lam, wd, ProjectionMethod::Auto).unwrap();
            let s: f64 = a[..n].iter().sum();
            assert!(s > 0.9 && s < 1.0, "dim {dim}: {s}");
        }
    }
}
