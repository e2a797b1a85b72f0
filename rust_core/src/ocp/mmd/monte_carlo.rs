//! The Monte Carlo MMD² of i.i.d. draws to a point: the plan check's reference for the OCP's
//! MMD terms (`gemsmpc.controllers.plan_check`).
//!
//! For draws `x_1..x_n` of one law and a point `x_ref`,
//!
//! `MMD² ≈ φ(0) + (1/S) Σ_{s=1..S} (1/n) Σ_j φ(‖x_j − x_{(j−s) mod n}‖²) − (2/n) Σ_j φ(‖x_j − x_ref‖²)`,
//!
//! unbiased: each cyclic shift s pairs every draw with another, independent one, so the pair
//! term averages `E k(X, X')` over n·S pairs (S = `shifts` < n). The pairs are those of
//! numpy's `x − np.roll(x, s)`, and every squared distance sums its components in order, as
//! the numpy twin in the tests does; only the means' summation order differs (lanes here,
//! pairwise there), so the two agree to rounding.
//!
//! Why in Rust: the check runs after every checked solve of a sample controller, on 10,000
//! draws per step; its 32 shifts are 320,000 kernel values per step, which numpy evaluates
//! one temporary array at a time.

use super::super::kernel::{Energy, Gaussian, KernelSpec, Laplacian, MmdKernel, Radial};
use super::{lane_sum, sq_dist_row};
use crate::error::check_finite;
use crate::{Error, Result};

/// `(1/n) Σ_j φ(s_j)`, `s` overwritten by the kernel values.
#[inline(always)]
fn mean_phi<K: Radial>(k: K, s: &mut [f64]) -> f64 {
    for v in s.iter_mut() {
        *v = k.phi(*v);
    }
    lane_sum(s) / s.len() as f64
}

/// `s2[j] = Σ_a (c_a[j] − c_a[(j − s) mod n])²` for the component-major draws `cm` (d × n).
#[inline(always)]
fn shifted_sq_dist(cm: &[f64], n: usize, s: usize, s2: &mut [f64]) {
    for (a, c) in cm.chunks_exact(n).enumerate() {
        // j ≥ s pairs with j − s, j < s wraps to j + n − s
        let (head, tail) = s2.split_at_mut(s);
        let pairs = [(tail, &c[s..], &c[..n - s]), (head, &c[..s], &c[n - s..])];
        for (out, x, y) in pairs {
            for ((o, &xj), &yj) in out.iter_mut().zip(x).zip(y) {
                let t = xj - yj;
                if a == 0 {
                    *o = t * t;
                } else {
                    *o += t * t;
                }
            }
        }
    }
}

/// The estimate for one kernel (module docs), `s2` a work buffer of n.
#[inline(always)]
fn estimate<K: Radial>(
    k: K,
    cm: &[f64],
    n: usize,
    x_ref: &[f64],
    shifts: usize,
    s2: &mut [f64],
) -> f64 {
    let mut pair = 0.0;
    for s in 1..=shifts {
        shifted_sq_dist(cm, n, s, s2);
        pair += mean_phi(k, s2);
    }
    sq_dist_row(x_ref, cm, s2);
    let kr = mean_phi(k, s2);
    k.phi(0.0) + pair / shifts as f64 - 2.0 * kr
}

// inlined into each build of `estimate_dispatch` (a plain fn would be the baseline build)
#[inline(always)]
fn estimate_impl(
    spec: KernelSpec,
    cm: &[f64],
    n: usize,
    x_ref: &[f64],
    shifts: usize,
    s2: &mut [f64],
) -> f64 {
    match spec.kind {
        MmdKernel::Gaussian => estimate(Gaussian::new(spec.h), cm, n, x_ref, shifts, s2),
        MmdKernel::Energy => estimate(Energy::new(spec.h, spec.delta), cm, n, x_ref, shifts, s2),
        MmdKernel::Laplacian => {
            estimate(Laplacian::new(spec.h, spec.delta), cm, n, x_ref, shifts, s2)
        }
    }
}

multiversion!(
    /// [`estimate_impl`], built for the CPU's level.
    fn estimate_dispatch(
        spec: KernelSpec,
        cm: &[f64],
        n: usize,
        x_ref: &[f64],
        shifts: usize,
        s2: &mut [f64]
    ) -> f64 => estimate_impl, estimate_avx512, estimate_avx2
);

/// The Monte Carlo MMD² (module docs) of the draws `xs` (n, d), row-major, to `x_ref` (d),
/// with the OCP's kernel `kernel` of bandwidth `h` and smoothing `δ = smoothing · h`
/// ([`super::super::kernel`]), over `shifts` cyclic shifts.
///
/// # Errors
/// [`Error::Shape`] if `xs` is not n·d long with n ≥ 2 and d ≥ 1 or `x_ref` not d long;
/// [`Error::InvalidArgument`] unless 1 ≤ shifts < n, h > 0 and smoothing > 0 (both finite);
/// [`Error::NonFinite`] if a draw or `x_ref` is not finite.
#[allow(clippy::too_many_arguments)]
pub fn mc_mmd2_to_point(
    xs: &[f64],
    n: usize,
    d: usize,
    x_ref: &[f64],
    kernel: MmdKernel,
    h: f64,
    smoothing: f64,
    shifts: usize,
) -> Result<f64> {
    if n < 2 || d == 0 || xs.len() != n * d {
        return Err(Error::shape(
            "xs",
            "(n >= 2, d >= 1)",
            format!("{} values for ({n}, {d})", xs.len()),
        ));
    }
    if x_ref.len() != d {
        return Err(Error::shape(
            "x_ref",
            format!("({d},)"),
            format!("({},)", x_ref.len()),
        ));
    }
    if shifts == 0 || shifts >= n {
        return Err(Error::InvalidArgument(format!(
            "shifts: need 1 <= shifts < n = {n} (distinct pairs), got {shifts}"
        )));
    }
    if !(h.is_finite() && h > 0.0 && smoothing.is_finite() && smoothing > 0.0) {
        return Err(Error::InvalidArgument(format!(
            "bandwidth and smoothing must be finite and > 0, got h = {h}, smoothing = {smoothing}"
        )));
    }
    check_finite("xs", xs)?;
    check_finite("x_ref", x_ref)?;
    let mut cm = vec![0.0; n * d];
    for (j, row) in xs.chunks_exact(d).enumerate() {
        for (a, &v) in row.iter().enumerate() {
            cm[a * n + j] = v;
        }
    }
    let spec = KernelSpec {
        kind: kernel,
        h,
        delta: smoothing * h,
    };
    let mut s2 = vec![0.0; n];
    Ok(estimate_dispatch(spec, &cm, n, x_ref, shifts, &mut s2))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A plain scalar transcription of the formula (modulo indices, libm's exp).
    fn reference(
        xs: &[f64],
        n: usize,
        d: usize,
        x_ref: &[f64],
        spec: KernelSpec,
        shifts: usize,
    ) -> f64 {
        let phi = |s: f64| {
            let r = (s + spec.delta * spec.delta).sqrt();
            match spec.kind {
                MmdKernel::Gaussian => (-s / (2.0 * spec.h * spec.h)).exp(),
                MmdKernel::Energy => (spec.delta - r) / spec.h,
                MmdKernel::Laplacian => (-(r - spec.delta) / spec.h).exp(),
            }
        };
        let sq =
            |p: &[f64], q: &[f64]| p.iter().zip(q).map(|(a, b)| (a - b) * (a - b)).sum::<f64>();
        let row = |j: usize| &xs[j * d..(j + 1) * d];
        let mut pair = 0.0;
        for s in 1..=shifts {
            pair += (0..n)
                .map(|j| phi(sq(row(j), row((j + n - s) % n))))
                .sum::<f64>()
                / n as f64;
        }
        let kr = (0..n).map(|j| phi(sq(row(j), x_ref))).sum::<f64>() / n as f64;
        phi(0.0) + pair / shifts as f64 - 2.0 * kr
    }

    fn draws(n: usize, d: usize) -> Vec<f64> {
        // a deterministic, irregular cloud
        (0..n * d)
            .map(|i| ((i as f64 * 0.7548776662).fract() - 0.5) * 3.0 + (i % d) as f64 * 0.3)
            .collect()
    }

    #[test]
    fn matches_the_scalar_formula_for_every_kernel() {
        for (n, d, shifts) in [(2, 1, 1), (37, 3, 5), (1000, 5, 32)] {
            let xs = draws(n, d);
            let x_ref: Vec<f64> = (0..d).map(|a| 0.1 * a as f64).collect();
            for kind in MmdKernel::ALL {
                let (h, eps) = (1.7, 0.2);
                let got = mc_mmd2_to_point(&xs, n, d, &x_ref, kind, h, eps, shifts).unwrap();
                let spec = KernelSpec {
                    kind,
                    h,
                    delta: eps * h,
                };
                let want = reference(&xs, n, d, &x_ref, spec, shifts);
                assert!(
                    (got - want).abs() <= 1e-13 * (1.0 + want.abs()),
                    "{kind:?} n={n}: {got} vs {want}"
                );
            }
        }
    }

    #[test]
    fn bad_input_is_an_error_naming_it() {
        let xs = draws(10, 2);
        let k = MmdKernel::Gaussian;
        let msg = |r: Result<f64>| r.unwrap_err().to_string();
        assert!(msg(mc_mmd2_to_point(&xs, 10, 3, &[0.0; 3], k, 1.0, 0.2, 3)).contains("xs"));
        assert!(msg(mc_mmd2_to_point(&xs, 10, 2, &[0.0; 3], k, 1.0, 0.2, 3)).contains("x_ref"));
        assert!(msg(mc_mmd2_to_point(&xs, 10, 2, &[0.0; 2], k, 1.0, 0.2, 10)).contains("shifts"));
        assert!(msg(mc_mmd2_to_point(&xs, 10, 2, &[0.0; 2], k, 0.0, 0.2, 3)).contains("bandwidth"));
        let mut bad = xs.clone();
        bad[3] = f64::NAN;
        assert!(msg(mc_mmd2_to_point(&bad, 10, 2, &[0.0; 2], k, 1.0, 0.2, 3)).contains("NaN"));
    }
}
