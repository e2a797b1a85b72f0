//! The state-dependent, non-Gaussian residual r(x, w) on (CA50, IMEP) and its centring.
//!
//! Everything depends on the state through the stress b(θ, I) ∈ [0, 1]. The centring
//! constants (m_S, s_S, m_h, m_v, m_w) are expectations over w ~ N(0, I₂) at fixed b,
//! computed once by composite Gauss–Legendre quadrature on a 1025-point grid in b and
//! interpolated by a clamped cubic spline (absolute error below 1e-11, see the tests).

use std::sync::OnceLock;

use super::quadrature::{Rule, UniformSpline};

/// Noise inputs are clipped to ±`W_CLIP` before use. A float64 Gaussian sampler never
/// returns |w| > 40 (the normal quantile of the smallest subnormal is ≈ 38.6), so the clip
/// never acts on genuine draws; it only keeps the output finite for absurd `w`.
pub const W_CLIP: f64 = 50.0;

/// Number of grid points of the centring table on b ∈ [0, 1].
pub const CENTRING_GRID: usize = 1025;

/// Half-width of the integration domain in w (φ(13) ≈ 1.6e-37).
const W_DOMAIN: f64 = 13.0;
/// Panel width of the composite rules. The integrands are analytic with singularities at
/// least 0.2π from the real axis (logistic gate) or 1 (asinh), so 20-point panels of
/// width 0.5 are exact to round-off.
const PANEL: f64 = 0.5;
const ORDER: usize = 20;

/// The centring constants at one stress value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Centring {
    /// E[S], S the sinh-arcsinh transform of w₁.
    pub m_s: f64,
    /// std[S].
    pub s_s: f64,
    /// E[h], h the partial-burn gate on w₂.
    pub m_h: f64,
    /// E[max(v, 0)²], v = σ (S − m_S)/s_S.
    pub m_v: f64,
    /// E[w₂ (1 − h)].
    pub m_w: f64,
}

impl Centring {
    /// As an array (m_S, s_S, m_h, m_v, m_w).
    pub fn to_array(self) -> [f64; 5] {
        [self.m_s, self.s_s, self.m_h, self.m_v, self.m_w]
    }

    /// From an array (m_S, s_S, m_h, m_v, m_w).
    fn from_array([m_s, s_s, m_h, m_v, m_w]: [f64; 5]) -> Self {
        Centring {
            m_s,
            s_s,
            m_h,
            m_v,
            m_w,
        }
    }
}

/// The shape parameters of the residual at stress `b`.
#[derive(Debug, Clone, Copy)]
struct Shape {
    sigma: f64,
    eps: f64,
    delta: f64,
    kappa: f64,
    sigma_i: f64,
    /// Gate threshold q.
    q: f64,
}

impl Shape {
    fn new(b: f64) -> Shape {
        let p = (0.16 * b * b).clamp(1e-9, 0.5);
        Shape {
            sigma: 1.6 * (1.0 + 0.9 * b),
            eps: 0.12 + 0.6 * b,
            delta: 1.0 - 0.25 * b,
            kappa: 0.015 + 0.03 * b,
            sigma_i: 0.055 * (1.0 + 1.2 * b),
            q: ((1.0 - p) / p).ln() / 1.702,
        }
    }

    /// S = sinh((asinh w₁ + ε)/δ).
    #[inline]
    fn s(&self, w1: f64) -> f64 {
        ((w1.asinh() + self.eps) / self.delta).sinh()
    }

    /// (h, 1 − h) of the gate, each computed without cancellation.
    #[inline]
    fn gate(&self, w2: f64) -> (f64, f64) {
        let z = (w2 - self.q) / 0.2;
        (1.0 / (1.0 + (-z).exp()), 1.0 / (1.0 + z.exp()))
    }
}

/// Stress b(θ, I) ∈ [0, 1]: 0 in the stable region around (6.5 °CA, ≥ 3 bar).
///
/// b = 1 − exp(−½ [((θ − 6.5)/w_θ)² + (max(0, 3 − I)/0.6)²]), w_θ = 4 if θ > 6.5 else 7.
/// Finite for every finite input (overflow of the square gives b = 1).
pub fn stress(theta: f64, imep: f64) -> f64 {
    let w_theta = if theta > 6.5 { 4.0 } else { 7.0 };
    let a = (theta - 6.5) / w_theta;
    let c = (3.0 - imep).max(0.0) / 0.6;
    -(-0.5 * (a * a + c * c)).exp_m1()
}

fn phi(w: f64) -> f64 {
    (-0.5 * w * w).exp() * (0.5 / std::f64::consts::PI).sqrt()
}

/// The standard rule on [−13, 13] with the Gaussian density folded into the weights.
fn gauss_rule() -> &'static Rule {
    static RULE: OnceLock<Rule> = OnceLock::new();
    RULE.get_or_init(|| {
        let mut r = Rule::with_width(-W_DOMAIN, W_DOMAIN, PANEL, ORDER);
        for (w, x) in r.weights.iter_mut().zip(&r.nodes) {
            *w *= phi(*x);
        }
        r
    })
}

/// Centring constants at `b` by direct quadrature (no table), with panel width `panel`.
///
/// Each constant is a 1-D Gaussian expectation. E[max(v, 0)²] has a kink where S = m_S,
/// at w₁* = sinh(δ asinh(m_S) − ε); it is integrated over [w₁*, 13] only, so every
/// panel integrand is smooth.
fn centring_quadrature(b: f64, rule: &Rule, panel: f64, domain: f64) -> Centring {
    let sh = Shape::new(b);
    let s_vals: Vec<f64> = rule.nodes.iter().map(|&w| sh.s(w)).collect();
    let dot = |g: &mut dyn FnMut(usize) -> f64| -> f64 {
        rule.weights
            .iter()
            .enumerate()
            .map(|(i, &wt)| wt * g(i))
            .sum()
    };
    let m_s = dot(&mut |i| s_vals[i]);
    let s_s = dot(&mut |i| (s_vals[i] - m_s).powi(2)).sqrt();
    let m_h = dot(&mut |i| sh.gate(rule.nodes[i]).0);
    // E[w₂] = 0, so E[w₂ (1 − h)] = −E[w₂ h]; this form has no cancellation when h ≈ 0.
    let m_w = -dot(&mut |i| rule.nodes[i] * sh.gate(rule.nodes[i]).0);
    let kink = (sh.delta * m_s.asinh() - sh.eps).sinh();
    let m_v = if kink < domain {
        let scale = sh.sigma / s_s;
        Rule::with_width(kink, domain, panel, ORDER).integrate(|w| {
            let v = scale * (sh.s(w) - m_s);
            v * v * phi(w)
        })
    } else {
        0.0
    };
    Centring::from_array([m_s, s_s, m_h, m_v, m_w])
}

/// Centring constants at `b` by direct quadrature (no table; ~3000 function evaluations).
///
/// `b` is clamped to [0, 1]. Used to build the table and to test it.
pub fn centring_exact(b: f64) -> Centring {
    centring_quadrature(b.clamp(0.0, 1.0), gauss_rule(), PANEL, W_DOMAIN)
}

/// The same with a rule twice as fine and a wider domain: an independent check.
#[cfg(test)]
pub(crate) fn centring_fine(b: f64) -> Centring {
    let mut r = Rule::with_width(-15.0, 15.0, 0.25, ORDER);
    for (w, x) in r.weights.iter_mut().zip(&r.nodes) {
        *w *= phi(*x);
    }
    centring_quadrature(b, &r, 0.25, 15.0)
}

struct Table {
    splines: [UniformSpline; 5],
}

fn table() -> &'static Table {
    static TABLE: OnceLock<Table> = OnceLock::new();
    TABLE.get_or_init(|| {
        let h = 1.0 / (CENTRING_GRID - 1) as f64;
        let vals: Vec<[f64; 5]> = (0..CENTRING_GRID)
            .map(|j| centring_exact(j as f64 * h).to_array())
            .collect();
        let splines = std::array::from_fn(|k| {
            UniformSpline::new(0.0, h, vals.iter().map(|v| v[k]).collect())
        });
        Table { splines }
    })
}

/// Centring constants at `b` (clamped to [0, 1]) from the table.
///
/// The first call builds the table (~0.1 s in release builds); later calls are cheap and
/// thread-safe.
pub fn centring(b: f64) -> Centring {
    let b = b.clamp(0.0, 1.0);
    let t = table();
    Centring::from_array(std::array::from_fn(|k| t.splines[k].eval(b)))
}

/// Residual r(x, w) = (r_CA50, r_IMEP) at state (θ, I) = `x` for noise `w`.
///
/// E[r | x] = 0 for w ~ N(0, I₂). `w` is clipped to ±[`W_CLIP`] (never acts on genuine
/// Gaussian draws). Finite for every finite input; NaN propagates.
pub fn residual(x: [f64; 2], w: [f64; 2]) -> [f64; 2] {
    let b = stress(x[0], x[1]);
    let sh = Shape::new(b);
    let c = centring(b);
    let w1 = w[0].clamp(-W_CLIP, W_CLIP);
    let w2 = w[1].clamp(-W_CLIP, W_CLIP);
    let v = sh.sigma * (sh.s(w1) - c.m_s) / c.s_s;
    let (h, one_minus_h) = sh.gate(w2);
    let vp = v.max(0.0);
    let r_ca50 = v + 9.0 * (h - c.m_h);
    let r_imep = -sh.kappa * v
        - 0.004 * (vp * vp - c.m_v)
        - sh.sigma_i * (w2 * one_minus_h - c.m_w)
        - 0.7 * (h - c.m_h);
    [r_ca50, r_imep]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stress_check_values() {
        assert!((stress(7.0, 3.0) - 0.0078).abs() < 1e-4);
        assert!((stress(2.0, 2.2) - 0.6656).abs() < 1e-4);
        assert_eq!(stress(6.5, 3.5), 0.0);
        assert_eq!(stress(1e300, 0.0), 1.0);
        assert_eq!(stress(-1e308, -1e308), 1.0);
    }

    #[test]
    fn direct_quadrature_agrees_with_finer_rule() {
        let mut worst = 0.0f64;
        for b in [0.0, 1e-4, 0.0078, 0.05, 0.2, 0.37, 0.6656, 0.9, 1.0] {
            let a = centring_exact(b).to_array();
            let f = centring_fine(b).to_array();
            for k in 0..5 {
                worst = worst.max((a[k] - f[k]).abs());
                assert!(
                    (a[k] - f[k]).abs() < 1e-12,
                    "b={b} k={k}: {} vs {}",
                    a[k],
                    f[k]
                );
            }
        }
        eprintln!("direct vs finer quadrature: max difference {worst:.2e}");
    }

    #[test]
    fn centring_at_zero_stress_is_analytic() {
        // b = 0: ε = 0.12, δ = 1, so S = sinh(asinh w + 0.12) = w cosh 0.12 + sqrt(1+w²) sinh 0.12.
        let c = centring_exact(0.0);
        let e_sqrt: f64 = gauss_rule().integrate(|w| (1.0 + w * w).sqrt());
        assert!((c.m_s - e_sqrt * 0.12f64.sinh()).abs() < 1e-14);
        assert!(c.m_h < 1e-15 && c.m_w.abs() < 1e-15);
    }

    #[test]
    fn table_interpolation_matches_quadrature() {
        // Midpoints between knots are where the spline error is largest.
        let h = 1.0 / (CENTRING_GRID - 1) as f64;
        let mut worst = [0.0f64; 5];
        for j in (0..CENTRING_GRID - 1).step_by(7) {
            for b in [(j as f64 + 0.5) * h, (j as f64 + 0.3) * h] {
                let t = centring(b).to_array();
                let e = centring_exact(b).to_array();
                for k in 0..5 {
                    worst[k] = worst[k].max((t[k] - e[k]).abs());
                }
            }
        }
        eprintln!("worst interpolation error (m_S, s_S, m_h, m_v, m_w): {worst:?}");
        assert!(
            worst.iter().all(|&e| e < 1e-11),
            "worst interpolation error {worst:?}"
        );
    }

    #[test]
    fn centring_known_values() {
        // scipy.integrate.quad values (m_v split at the kink); tests/test_engine.py repeats this.
        let c = centring(stress(7.0, 3.0));
        assert!((c.m_s - 0.16983088318342432).abs() < 1e-10);
        assert!((c.s_s - 1.0119791168751346).abs() < 1e-10);
        assert!((c.m_v - 1.3754518325798937).abs() < 1e-10);
        let c = centring(stress(2.0, 2.2));
        assert!((c.m_s - 1.0203956580746159).abs() < 1e-10);
        assert!((c.s_s - 1.648844605762217).abs() < 1e-10);
        assert!((c.m_h - 0.07749496412998086).abs() < 1e-10);
        assert!((c.m_v - 4.267648723289875).abs() < 1e-10);
        assert!((c.m_w + 0.13618376543947663).abs() < 1e-10);
    }

    /// E[r | x] by a 2-D product rule; w₁ is split at the kink of max(v, 0)².
    fn mean_residual(x: [f64; 2]) -> [f64; 2] {
        let b = stress(x[0], x[1]);
        let sh = Shape::new(b);
        let c = centring(b);
        let kink = (sh.delta * c.m_s.asinh() - sh.eps).sinh();
        let mut r1 = Rule::with_width(-11.0, kink, 0.5, 16);
        let upper = Rule::with_width(kink, 11.0, 0.5, 16);
        r1.nodes.extend(&upper.nodes);
        r1.weights.extend(&upper.weights);
        let r2 = Rule::with_width(-11.0, 11.0, 0.5, 16);
        let mut acc = [0.0; 2];
        for (&w1, &a1) in r1.nodes.iter().zip(&r1.weights) {
            let a1 = a1 * phi(w1);
            for (&w2, &a2) in r2.nodes.iter().zip(&r2.weights) {
                let a = a1 * a2 * phi(w2);
                let r = residual(x, [w1, w2]);
                acc[0] += a * r[0];
                acc[1] += a * r[1];
            }
        }
        acc
    }

    #[test]
    fn residual_has_zero_conditional_mean() {
        for x in [
            [7.0, 3.0],
            [2.0, 2.2],
            [6.5, 3.5],
            [13.0, 2.0],
            [10.0, 4.5],
            [-20.0, 0.5],
        ] {
            let m = mean_residual(x);
            eprintln!("x = {x:?}: E[r] = {m:?}");
            assert!(
                m[0].abs() < 1e-9 && m[1].abs() < 1e-9,
                "x={x:?}: E[r]={m:?}"
            );
        }
    }

    #[test]
    fn residual_at_zero_noise_low_load() {
        // The spec: at low load r(x, 0) ≈ (−1.24 °CA, +0.08 bar).
        let r = residual([2.0, 2.2], [0.0, 0.0]);
        assert!(
            (r[0] + 1.24).abs() < 0.01 && (r[1] - 0.08).abs() < 0.01,
            "{r:?}"
        );
    }

    #[test]
    fn residual_finite_for_extreme_inputs() {
        let big = [
            0.0,
            1.0,
            -1.0,
            1e3,
            -1e3,
            1e150,
            -1e150,
            f64::MAX,
            f64::MIN,
            1e-300,
        ];
        for &a in &big {
            for &b in &big {
                for &c in &big {
                    for &d in &big {
                        let r = residual([a, b], [c, d]);
                        assert!(
                            r[0].is_finite() && r[1].is_finite(),
                            "{a} {b} {c} {d}: {r:?}"
                        );
                    }
                }
            }
        }
    }
}
