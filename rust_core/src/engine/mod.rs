//! The virtual HCCI engine: the plant and the data source (`docs/virtual-engine.md`).
//!
//! One step maps cycle k to k+1: x' = f(x, u) + r(x, w), w ~ N(0, I₂), with state
//! x = (CA50 θ [°CA], IMEP I [bar], DPmax D [bar/°CA]) and input
//! u = (NVO N [°CA], gasoline duration t_f [ms], ethanol duration t_w [ms]).
//!
//! # Input rules
//! - `u` is clipped componentwise to [`INPUT_LOW`, `INPUT_HIGH`] before use (the bench
//!   cannot apply anything else), so an outside-box `u` gives the same result as its clip.
//! - The state is used as given (no clip to the constraint box). f ignores x[2] (DPmax is
//!   an output only). Two guards keep every finite input finite and never act on a
//!   physical state: θ and I are clamped to ±1e300 (so the sums in T_r cannot overflow),
//!   and T_tdc is floored at 1 K in 8000/T_tdc (for 0 < T_tdc ≤ 1 K the ℓ clip acts
//!   anyway, so this only extends the formula to the unphysical T_tdc ≤ 0 as a misfire).
//! - ℓ = min(ℓ_raw, ln 0.9995) as the spec says (the plant is not differentiated here).
//! - `w` is clipped to ±[`W_CLIP`] (never acts on a float64 Gaussian draw).
//!
//! With these rules f, r and the step are finite for every finite input; NaN propagates in
//! the scalar helpers and is rejected with [`Error::NonFinite`] by the batched functions.

mod quadrature;
mod residual;

pub use residual::{centring, centring_exact, residual, stress, Centring, CENTRING_GRID, W_CLIP};

use crate::error::{check_finite, check_rows};
use crate::{Error, Result};

/// One engine state (CA50, IMEP, DPmax) or input (NVO, t_gasoline, t_ethanol): the engine has
/// three of each.
pub type Vec3 = [f64; 3];

/// Version of the engine equations; stored with every data set.
pub const VERSION: &str = "1.0.0";
/// Lower corner of the input box (NVO °CA, t_f ms, t_w ms).
pub const INPUT_LOW: [f64; 3] = [172.0, 0.5, 0.0];
/// Upper corner of the input box.
pub const INPUT_HIGH: [f64; 3] = [232.0, 0.97, 0.4];
/// Lower corner of the state constraint box (CA50 °CA, IMEP bar, DPmax bar/°CA).
pub const STATE_LOW: [f64; 3] = [2.0, 2.0, 0.0];
/// Upper corner of the state constraint box.
pub const STATE_HIGH: [f64; 3] = [13.0, 4.5, 5.0];
/// The safe input the bench's safety filter falls back to.
pub const SAFE_INPUT: [f64; 3] = [195.0, 0.735, 0.1];
/// CA50 set point [°CA].
pub const CA50_SET_POINT: f64 = 7.0;
/// The IMEP reference steps of the closed-loop studies [bar].
pub const IMEP_REFERENCES: [f64; 4] = [2.8, 2.2, 3.2, 3.9];
/// A cycle with realised IMEP below this [bar] is a misfire.
pub const MISFIRE_IMEP: f64 = 0.5;
/// Calibration offset of the ignition integral (steady CA50 = 7 at [`SAFE_INPUT`]).
pub const L_REF: f64 = 9.470290722;
/// Start of the damped fixed-point search in [`steady_state`]: (7 °CA, 3 bar, D(7, 3)).
pub const STEADY_STATE_START: [f64; 3] = [7.0, 3.0, 2.4];

const STATE_GUARD: f64 = 1e300;

/// Combustion efficiency η_c(θ) = 1 / (1 + exp((θ − 16)/1.6)).
#[inline]
pub fn combustion_efficiency(theta: f64) -> f64 {
    1.0 / (1.0 + ((theta - 16.0) / 1.6).exp())
}

/// DPmax D(θ, I) = 2.4 (max(I, 1e-3)/3)^1.4 exp(−0.15 (θ − 7)) [bar/°CA].
#[inline]
pub fn dpmax(theta: f64, imep: f64) -> f64 {
    2.4 * (imep.max(1e-3) / 3.0).powf(1.4) * (-0.15 * (theta - 7.0)).exp()
}

/// `u` clipped componentwise to the input box (NaN stays NaN).
#[inline]
pub fn clip_input(u: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| u[i].clamp(INPUT_LOW[i], INPUT_HIGH[i]))
}

/// Deterministic part f(x, u) = (θ', I', D(θ', I')), the conditional mean of the step.
///
/// `u` is clipped to the input box; see the module docs for the state guards.
///
/// # Example
/// ```
/// use gemsmpc_core::engine::f;
/// let y = f([7.0, 3.0, 2.5], [195.0, 0.735, 0.1]);
/// assert!((y[0] - 7.307733).abs() < 1e-5);
/// ```
pub fn f(x: [f64; 3], u: [f64; 3]) -> [f64; 3] {
    let [nvo, t_f, t_w] = clip_input(u);
    let theta = x[0].clamp(-STATE_GUARD, STATE_GUARD);
    let imep = x[1].clamp(-STATE_GUARD, STATE_GUARD);

    let x_r = 0.40 + 0.12 * (nvo - 202.0) / 30.0;
    let eta_p = combustion_efficiency(theta);
    // (θ − 7) η_p first: η_p underflows to 0 before θ can overflow the product.
    let t_r = 700.0 + 3.5 * ((theta - 7.0) * eta_p) + 20.0 * (imep - 3.0) + 110.0 * (1.0 - eta_p);
    let carry = 1.0 + x_r * (1.0 - eta_p);
    let fuel = 14.0 * (t_f - 0.12);
    let m_f = fuel * carry;
    let phi = 14.7 * fuel / (400.0 * (1.0 - x_r)) * carry;
    let t_ivc = (1.0 - x_r) * 330.0 + x_r * t_r - 10.0 * (t_f - 0.735) - 50.0 * t_w;
    let t_tdc = t_ivc * 11f64.powf(0.32);
    let l_raw = 8000.0 / t_tdc.max(1.0) - 0.3 * phi.ln() + 2.0 * x_r - L_REF;
    let l = l_raw.min(0.9995f64.ln());
    // ln(1 − e^ℓ) without cancellation near the clip.
    let theta_soc = 6.0 * (l - (-l.exp_m1()).ln());
    let theta_next = theta_soc + 4.0 * (0.04 * theta_soc).exp() * (0.55 / phi).sqrt();

    let eta = 0.43
        * (1.0 - 0.04 * (nvo - 172.0) / 60.0)
        * (1.0 - 0.0012 * (theta_next - 6.0).powi(2))
        * combustion_efficiency(theta_next);
    let q = 42.5 * m_f + 10.0 * t_w * 0.2 * 26.8;
    let imep_next = eta * q / 0.5e-3 * 1e-5;
    [theta_next, imep_next, dpmax(theta_next, imep_next)]
}

/// One plant step: x' = (θ', I', D(θ', I')) with (θ', I') = f₀,₁(x, u) + r(x, w).
///
/// Returns the next state and the misfire flag (I' < [`MISFIRE_IMEP`]); the state is kept
/// as computed on a misfire. DPmax is recomputed from the realised CA50 and IMEP.
pub fn step(x: [f64; 3], u: [f64; 3], w: [f64; 2]) -> ([f64; 3], bool) {
    let m = f(x, u);
    let r = residual([x[0], x[1]], w);
    let theta = m[0] + r[0];
    let imep = m[1] + r[1];
    ([theta, imep, dpmax(theta, imep)], imep < MISFIRE_IMEP)
}

/// An (n, width) row-major input batch: its length and finiteness.
fn check_batch(what: &str, values: &[f64], n: usize, width: usize) -> Result<()> {
    check_rows(what, values.len(), n, width)?;
    check_finite(what, values)
}

fn row<const K: usize>(values: &[f64], j: usize) -> [f64; K] {
    std::array::from_fn(|i| values[j * K + i])
}

/// f over a batch: `x`, `u` and `out` are (n, 3) row-major.
///
/// # Errors
/// [`Error::Shape`] on a length mismatch, [`Error::NonFinite`] on NaN/inf in `x` or `u`.
pub fn f_batch(x: &[f64], u: &[f64], n: usize, out: &mut [f64]) -> Result<()> {
    map_pairs(("x", x), ("u", u), n, out, f)
}

/// Residual over a batch: `x`, `w` and `out` are (n, 2) row-major (x holds (θ, I)).
///
/// # Errors
/// [`Error::Shape`] on a length mismatch, [`Error::NonFinite`] on NaN/inf.
pub fn residual_batch(x: &[f64], w: &[f64], n: usize, out: &mut [f64]) -> Result<()> {
    map_pairs(("x", x), ("w", w), n, out, residual)
}

/// `out[j] = map(a[j], b[j])` over a batch of (n, W) inputs `a`, `b` (named for the errors)
/// and (n, O) outputs, row-major.
fn map_pairs<const W: usize, const O: usize>(
    (name_a, a): (&str, &[f64]),
    (name_b, b): (&str, &[f64]),
    n: usize,
    out: &mut [f64],
    map: fn([f64; W], [f64; W]) -> [f64; O],
) -> Result<()> {
    check_batch(name_a, a, n, W)?;
    check_batch(name_b, b, n, W)?;
    check_rows("out", out.len(), n, O)?;
    for (j, o) in out.chunks_exact_mut(O).enumerate() {
        o.copy_from_slice(&map(row(a, j), row(b, j)));
    }
    Ok(())
}

/// Stress over a batch: `x` is (n, 2) row-major (θ, I), `out` is (n,).
///
/// # Errors
/// [`Error::Shape`] on a length mismatch, [`Error::NonFinite`] on NaN/inf.
pub fn stress_batch(x: &[f64], n: usize, out: &mut [f64]) -> Result<()> {
    check_batch("x", x, n, 2)?;
    if out.len() != n {
        return Err(Error::shape(
            "out",
            format!("({n},)"),
            format!("{} values", out.len()),
        ));
    }
    for (j, o) in out.iter_mut().enumerate() {
        *o = stress(x[2 * j], x[2 * j + 1]);
    }
    Ok(())
}

/// Plant step over a batch: `x`, `u`, `x_next` are (n, 3), `w` is (n, 2), `misfire` (n,).
///
/// # Errors
/// [`Error::Shape`] on a length mismatch, [`Error::NonFinite`] on NaN/inf.
pub fn step_batch(
    x: &[f64],
    u: &[f64],
    w: &[f64],
    n: usize,
    x_next: &mut [f64],
    misfire: &mut [bool],
) -> Result<()> {
    check_batch("x", x, n, 3)?;
    check_batch("u", u, n, 3)?;
    check_batch("w", w, n, 2)?;
    if x_next.len() != 3 * n || misfire.len() != n {
        return Err(Error::shape(
            "x_next/misfire",
            format!("({n}, 3)/({n},)"),
            format!("{}/{} values", x_next.len(), misfire.len()),
        ));
    }
    for (j, (o, m)) in x_next
        .chunks_exact_mut(3)
        .zip(misfire.iter_mut())
        .enumerate()
    {
        let (xn, mf) = step(row(x, j), row(u, j), row(w, j));
        o.copy_from_slice(&xn);
        *m = mf;
    }
    Ok(())
}

/// Centring constants over a batch of stress values: `out` is (n, 5) row-major
/// (m_S, s_S, m_h, m_v, m_w); `b` is clamped to [0, 1].
///
/// # Errors
/// [`Error::Shape`] on a length mismatch, [`Error::NonFinite`] on NaN/inf.
pub fn centring_batch(b: &[f64], out: &mut [f64]) -> Result<()> {
    check_finite("b", b)?;
    check_rows("out", out.len(), b.len(), 5)?;
    for (o, &bj) in out.chunks_exact_mut(5).zip(b) {
        o.copy_from_slice(&centring(bj).to_array());
    }
    Ok(())
}

/// A converged fixed point x* = f(x*, u) with its local stability.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FixedPoint {
    /// The state x*.
    pub x: [f64; 3],
    /// Spectral radius of ∂f/∂x at x* (central differences); < 1 means attracting.
    pub spectral_radius: f64,
    /// Damped iterations used.
    pub iterations: usize,
}

const FIXED_POINT_MAX_ITER: usize = 20_000;

/// Fixed point of f(·, u) by the damped iteration x ← ½x + ½f(x, u) from `start`.
///
/// Converged when the largest change of a component is below 1e-13 (1 + |x_i|). The
/// damped map also converges to flip-unstable points (eigenvalue in (−3, −1), the late
/// phasing period doubling), so the result carries the spectral radius of the undamped map.
///
/// # Errors
/// [`Error::NonFinite`] on NaN/inf in `u` or `start`; [`Error::Numerical`] if the iteration
/// does not converge in 20 000 steps.
pub fn fixed_point(u: [f64; 3], start: [f64; 3]) -> Result<FixedPoint> {
    check_finite("u", &u)?;
    check_finite("start", &start)?;
    let mut x = start;
    for k in 1..=FIXED_POINT_MAX_ITER {
        let fx = f(x, u);
        let next: [f64; 3] = std::array::from_fn(|i| 0.5 * x[i] + 0.5 * fx[i]);
        let done = (0..3).all(|i| (next[i] - x[i]).abs() <= 1e-13 * (1.0 + x[i].abs()));
        x = next;
        if done {
            return Ok(FixedPoint {
                x,
                spectral_radius: spectral_radius(x, u),
                iterations: k,
            });
        }
    }
    Err(Error::Numerical(format!(
        "steady state: damped fixed-point iteration did not converge in \
         {FIXED_POINT_MAX_ITER} steps for u = {u:?}"
    )))
}

/// Spectral radius of ∂f/∂x at (x, u) by central differences. f ignores x[2], so the
/// eigenvalues are those of the (θ, I) block and 0.
fn spectral_radius(x: [f64; 3], u: [f64; 3]) -> f64 {
    // jac[c] is column c: (∂θ'/∂x_c, ∂I'/∂x_c).
    let jac: [[f64; 2]; 2] = std::array::from_fn(|c| {
        let h = 1e-6 * (1.0 + x[c].abs());
        let (mut xp, mut xm) = (x, x);
        xp[c] += h;
        xm[c] -= h;
        let (fp, fm) = (f(xp, u), f(xm, u));
        [(fp[0] - fm[0]) / (2.0 * h), (fp[1] - fm[1]) / (2.0 * h)]
    });
    let tr = jac[0][0] + jac[1][1];
    let det = jac[0][0] * jac[1][1] - jac[1][0] * jac[0][1];
    let disc = 0.25 * tr * tr - det;
    if disc >= 0.0 {
        (0.5 * tr).abs() + disc.sqrt()
    } else {
        det.sqrt()
    }
}

/// The attracting steady state x* = f(x*, u) for the (clipped) input `u`.
///
/// Damped fixed-point iteration from [`STEADY_STATE_START`], then a check that the undamped
/// map attracts (spectral radius of ∂f/∂x < 1).
///
/// # Errors
/// [`Error::NonFinite`] on NaN/inf in `u`; [`Error::Numerical`] if the iteration does not
/// converge or the fixed point it finds is not attracting (e.g. beyond the period-doubling
/// boundary at late phasing, where the cycle settles on a 2-cycle instead).
///
/// # Example
/// ```
/// let x = gemsmpc_core::engine::steady_state([195.0, 0.735, 0.10]).unwrap();
/// assert!((x[0] - 7.0).abs() < 1e-4 && (x[1] - 3.1332).abs() < 1e-4);
/// ```
pub fn steady_state(u: [f64; 3]) -> Result<[f64; 3]> {
    let fp = fixed_point(u, STEADY_STATE_START)?;
    if fp.spectral_radius < 1.0 {
        Ok(fp.x)
    } else {
        Err(Error::Numerical(format!(
            "steady state: the fixed point {:?} for u = {u:?} is not attracting \
             (spectral radius {:.4} >= 1)",
            fp.x, fp.spectral_radius
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CHECKS: [([f64; 3], [f64; 3], [f64; 3]); 4] = [
        (
            [7.0, 3.0, 2.5],
            [195.0, 0.735, 0.1],
            [7.307733, 3.128098, 2.429892],
        ),
        (
            [2.0, 2.2, 2.0],
            [230.0, 0.58, 0.0],
            [2.120630, 2.221741, 3.276988],
        ),
        (
            [12.0, 3.9, 1.0],
            [180.0, 0.9, 0.3],
            [11.525764, 3.814727, 1.703975],
        ),
        (
            [5.0, 2.5, 3.0],
            [210.0, 0.6, 0.2],
            [7.237524, 2.469961, 1.764145],
        ),
    ];

    #[test]
    fn f_check_table() {
        for (x, u, want) in CHECKS {
            let y = f(x, u);
            for i in 0..3 {
                assert!((y[i] - want[i]).abs() < 1e-5, "f({x:?}, {u:?}) = {y:?}");
            }
        }
    }

    #[test]
    fn f_ignores_dpmax_and_clips_inputs() {
        let u = [195.0, 0.735, 0.1];
        assert_eq!(f([7.0, 3.0, 0.0], u), f([7.0, 3.0, 100.0], u));
        assert_eq!(
            f([7.0, 3.0, 2.5], [100.0, 2.0, -1.0]),
            f([7.0, 3.0, 2.5], [172.0, 0.97, 0.0])
        );
        assert_eq!(
            f([7.0, 3.0, 2.5], [300.0, 0.1, 1.0]),
            f([7.0, 3.0, 2.5], [232.0, 0.5, 0.4])
        );
    }

    #[test]
    fn steady_state_at_safe_input() {
        let x = steady_state(SAFE_INPUT).unwrap();
        let want = [7.0, 3.1332, 2.5504];
        for i in 0..3 {
            assert!((x[i] - want[i]).abs() < 1e-4, "{x:?}");
        }
        let fx = f(x, SAFE_INPUT);
        assert!((0..3).all(|i| (fx[i] - x[i]).abs() < 1e-11));
        // The undamped map attracts: iterate it from a perturbed state.
        let mut y = [x[0] + 1.0, x[1] - 0.2, x[2]];
        for _ in 0..200 {
            y = f(y, SAFE_INPUT);
        }
        assert!((0..3).all(|i| (y[i] - x[i]).abs() < 1e-9), "{y:?}");
        let fp = fixed_point(SAFE_INPUT, STEADY_STATE_START).unwrap();
        assert!(fp.spectral_radius < 1.0);
    }

    #[test]
    fn steady_state_rejects_unstable_fixed_point() {
        // Low NVO, lean: late phasing beyond the period-doubling boundary.
        let fp = fixed_point([172.0, 0.5, 0.0], STEADY_STATE_START).unwrap();
        assert!(fp.spectral_radius > 1.0, "{fp:?}");
        assert!(matches!(
            steady_state([172.0, 0.5, 0.0]),
            Err(Error::Numerical(_))
        ));
        assert!(matches!(
            steady_state([f64::NAN, 0.5, 0.0]),
            Err(Error::NonFinite { .. })
        ));
    }

    #[test]
    fn spectral_radius_matches_undamped_iteration() {
        // Near a stable fixed point the error contracts by the spectral radius per cycle.
        let u = [205.0, 0.8, 0.05];
        let fp = fixed_point(u, STEADY_STATE_START).unwrap();
        assert!(fp.spectral_radius < 1.0);
        let err = |y: [f64; 3]| (y[0] - fp.x[0]).hypot(y[1] - fp.x[1]);
        let mut y = [fp.x[0] + 1e-2, fp.x[1] + 1e-3, fp.x[2]];
        for _ in 0..6 {
            y = f(y, u);
        }
        let e0 = err(y);
        for _ in 0..6 {
            y = f(y, u);
        }
        let rate = (err(y) / e0).powf(1.0 / 6.0);
        assert!(
            (rate - fp.spectral_radius).abs() < 0.05,
            "{rate} vs {}",
            fp.spectral_radius
        );
    }

    #[test]
    fn misfire_at_low_nvo_with_much_ethanol() {
        let u = [172.0, 0.5, 0.4];
        let x = [20.0, 1.0, 0.1];
        let y = f(x, u);
        assert!(y[1] < MISFIRE_IMEP && y[0] > 25.0, "{y:?}");
        let (_, misfire) = step(x, u, [0.0, 0.0]);
        assert!(misfire);
        let (_, ok) = step([7.0, 3.0, 2.5], SAFE_INPUT, [0.0, 0.0]);
        assert!(!ok);
    }

    #[test]
    fn step_recomputes_dpmax_from_realised_state() {
        let (x, _) = step([7.0, 3.0, 2.5], SAFE_INPUT, [1.3, -0.4]);
        assert_eq!(x[2], dpmax(x[0], x[1]));
        let m = f([7.0, 3.0, 2.5], SAFE_INPUT);
        let r = residual([7.0, 3.0], [1.3, -0.4]);
        assert_eq!([x[0], x[1]], [m[0] + r[0], m[1] + r[1]]);
    }

    #[test]
    fn finite_for_extreme_finite_inputs() {
        let vals = [
            0.0,
            -1.0,
            1e-300,
            3.0,
            -400.0,
            1e4,
            -1e4,
            1e150,
            -1e150,
            1e307,
            f64::MAX,
            f64::MIN,
        ];
        for &a in &vals {
            for &b in &vals {
                for &c in &[vals[0], vals[7], vals[11]] {
                    let x = [a, b, c];
                    for u in [[a, b, c], [172.0, 0.5, 0.4], [232.0, 0.97, 0.0], SAFE_INPUT] {
                        let y = f(x, u);
                        assert!(y.iter().all(|v| v.is_finite()), "f({x:?}, {u:?}) = {y:?}");
                        for w in [[0.0, 0.0], [a, b], [f64::MIN, f64::MAX], [-50.0, -50.0]] {
                            let (z, _) = step(x, u, w);
                            assert!(z.iter().all(|v| v.is_finite()), "step {x:?} {u:?} {w:?}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn batch_functions_check_shapes_and_finiteness() {
        let x = [7.0, 3.0, 2.5, 2.0, 2.2, 2.0];
        let u = [195.0, 0.735, 0.1, 230.0, 0.58, 0.0];
        let mut out = [0.0; 6];
        f_batch(&x, &u, 2, &mut out).unwrap();
        assert_eq!(out[3..], f([2.0, 2.2, 2.0], [230.0, 0.58, 0.0]));
        assert!(matches!(
            f_batch(&x, &u[..5], 2, &mut out),
            Err(Error::Shape { .. })
        ));
        let mut bad = u;
        bad[4] = f64::INFINITY;
        assert_eq!(
            f_batch(&x, &bad, 2, &mut out),
            Err(Error::NonFinite { what: "u".into() })
        );
        let w = [0.1, 0.2, -0.3, 0.4];
        let mut xn = [0.0; 6];
        let mut mf = [true; 2];
        step_batch(&x, &u, &w, 2, &mut xn, &mut mf).unwrap();
        assert_eq!(xn[..3], step([7.0, 3.0, 2.5], SAFE_INPUT, [0.1, 0.2]).0);
        assert_eq!(mf, [false, false]);
        let mut r = [0.0; 4];
        residual_batch(&[7.0, 3.0, 2.0, 2.2], &w, 2, &mut r).unwrap();
        assert_eq!(r[2..], residual([2.0, 2.2], [-0.3, 0.4]));
        let mut b = [0.0; 2];
        stress_batch(&[7.0, 3.0, 2.0, 2.2], 2, &mut b).unwrap();
        assert_eq!(b[1], stress(2.0, 2.2));
        let mut c = [0.0; 10];
        centring_batch(&b, &mut c).unwrap();
        assert_eq!(c[5..], centring(b[1]).to_array());
        assert!(centring_batch(&b, &mut c[..9]).is_err());
    }
}
