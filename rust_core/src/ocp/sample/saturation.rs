//! Smooth saturation of the sample inputs to the input box: the samples are propagated with
//! inputs the plant can apply (the plant clips every input to the box).
//!
//! Per input r with box [lo, hi] and transition half-width δ (0 < 2δ ≤ hi − lo):
//!
//! - `sat(u) = u` on [lo + δ, hi − δ] (exactly the plant's input);
//! - `sat(u) = hi` for u ≥ hi + δ and `lo` for u ≤ lo − δ (exactly the plant's clip);
//! - in between a C² quartic: near hi, with `t = (u − hi + δ)/(2δ) ∈ (0, 1)`,
//!   `sat = hi − δ + 2δ (t − t³ + t⁴/2)`, `sat' = 1 − 3t² + 2t³` (a smoothstep from 1 to 0),
//!   `sat'' = −3t(1 − t)/δ`; mirrored near lo.
//!
//! Why this shape: value, slope and curvature are continuous (IPOPT differentiates twice), the
//! curvature is bounded by 3/(4δ), and away from the bounds the prediction is the plant's
//! exactly; the largest deviation from the hard clip is 3δ/16, at u = lo and u = hi.

use crate::{Error, Result};

/// The saturation of the n_u inputs.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Saturation {
    lo: Vec<f64>,
    hi: Vec<f64>,
    delta: Vec<f64>,
}

impl Saturation {
    /// Box `[lo, hi]` per input and half-widths δ (n_u each, n_u = `lo.len()`).
    ///
    /// # Errors
    /// [`Error::Shape`] on a δ of the wrong length, [`Error::InvalidArgument`] naming the
    /// input unless the box is finite and `0 < 2δ ≤ hi − lo`.
    pub fn new(lo: &[f64], hi: &[f64], delta: &[f64]) -> Result<Self> {
        let nu = lo.len();
        if delta.len() != nu || hi.len() != nu {
            return Err(Error::shape(
                "saturation",
                format!("({nu},) = (n_u,)"),
                format!("({},)", delta.len()),
            ));
        }
        for r in 0..nu {
            let (l, h, d) = (lo[r], hi[r], delta[r]);
            if !(l.is_finite() && h.is_finite()) {
                return Err(Error::InvalidArgument(format!(
                    "input saturation: input {r} needs a finite box, got [{l}, {h}]"
                )));
            }
            if !(d.is_finite() && d > 0.0 && 2.0 * d <= h - l) {
                return Err(Error::InvalidArgument(format!(
                    "input saturation: width of input {r} must satisfy 0 < 2 delta <= hi - lo \
                     = {}, got delta = {d}",
                    h - l
                )));
            }
        }
        Ok(Saturation {
            lo: lo.to_vec(),
            hi: hi.to_vec(),
            delta: delta.to_vec(),
        })
    }

    /// `(sat(u), sat'(u), sat''(u))` of input r.
    #[inline]
    pub fn eval(&self, r: usize, u: f64) -> (f64, f64, f64) {
        let (lo, hi, d) = (self.lo[r], self.hi[r], self.delta[r]);
        if u >= lo + d && u <= hi - d {
            (u, 1.0, 0.0)
        } else if u >= hi + d {
            (hi, 0.0, 0.0)
        } else if u <= lo - d {
            (lo, 0.0, 0.0)
        } else if u > hi - d {
            let t = (u - hi + d) / (2.0 * d);
            let (t2, t3) = (t * t, t * t * t);
            (
                hi - d + 2.0 * d * (t - t3 + 0.5 * t2 * t2),
                1.0 - 3.0 * t2 + 2.0 * t3,
                -3.0 * t * (1.0 - t) / d,
            )
        } else {
            let t = (lo + d - u) / (2.0 * d);
            let (t2, t3) = (t * t, t * t * t);
            (
                lo + d - 2.0 * d * (t - t3 + 0.5 * t2 * t2),
                1.0 - 3.0 * t2 + 2.0 * t3,
                3.0 * t * (1.0 - t) / d,
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sat() -> Saturation {
        Saturation::new(&[-1.0, 0.0, -3.0], &[2.0, 0.5, 3.0], &[0.2, 0.25, 0.05]).unwrap()
    }

    #[test]
    fn derivatives_match_finite_differences() {
        let s = sat();
        let h = 1e-6;
        for r in 0..3 {
            let (lo, hi) = (s.lo[r], s.hi[r]);
            let span = hi - lo;
            for k in 0..=2000 {
                let u = lo - 0.3 * span + 1.6 * span * k as f64 / 2000.0;
                let (_, d1, d2) = s.eval(r, u);
                let fd1 = (s.eval(r, u + h).0 - s.eval(r, u - h).0) / (2.0 * h);
                let fd2 = (s.eval(r, u + h).1 - s.eval(r, u - h).1) / (2.0 * h);
                assert!(
                    (d1 - fd1).abs() < 1e-7,
                    "input {r} at {u}: sat' {d1} vs FD {fd1}"
                );
                assert!(
                    (d2 - fd2).abs() < 1e-5,
                    "input {r} at {u}: sat'' {d2} vs FD {fd2}"
                );
            }
        }
    }

    #[test]
    fn identity_inside_clip_outside_and_continuous() {
        let s = sat();
        for r in 0..3 {
            let (lo, hi, d) = (s.lo[r], s.hi[r], s.delta[r]);
            assert_eq!(s.eval(r, lo + d), (lo + d, 1.0, 0.0));
            assert_eq!(s.eval(r, 0.5 * (lo + hi)).0, 0.5 * (lo + hi));
            assert_eq!(s.eval(r, hi + d + 1.0), (hi, 0.0, 0.0));
            assert_eq!(s.eval(r, lo - d - 1.0), (lo, 0.0, 0.0));
            // Continuity of value, slope and curvature at the four break points.
            for b in [lo - d, lo + d, hi - d, hi + d] {
                let (a, c) = (s.eval(r, b - 1e-12), s.eval(r, b + 1e-12));
                assert!((a.0 - c.0).abs() < 1e-10 && (a.1 - c.1).abs() < 1e-10);
                assert!((a.2 - c.2).abs() < 1e-8);
            }
            // Largest deviation from the hard clip: 3δ/16 at the bounds; monotone.
            assert!((s.eval(r, hi).0 - (hi - 3.0 * d / 16.0)).abs() < 1e-14);
            assert!((s.eval(r, lo).0 - (lo + 3.0 * d / 16.0)).abs() < 1e-14);
            let mut prev = f64::NEG_INFINITY;
            for k in 0..=400 {
                let u = lo - 2.0 * d + (hi - lo + 4.0 * d) * k as f64 / 400.0;
                let v = s.eval(r, u).0;
                assert!(v >= prev && (lo..=hi).contains(&v));
                prev = v;
            }
        }
    }

    #[test]
    fn bad_settings_are_errors() {
        let inf = f64::INFINITY;
        assert!(Saturation::new(&[0.0; 3], &[1.0, 1.0, inf], &[0.1; 3]).is_err());
        assert!(Saturation::new(&[0.0; 3], &[1.0; 3], &[0.1, 0.0, 0.1]).is_err());
        assert!(Saturation::new(&[0.0; 3], &[1.0; 3], &[0.1, 0.6, 0.1]).is_err());
        assert!(Saturation::new(&[0.0; 3], &[1.0; 3], &[0.1, f64::NAN, 0.1]).is_err());
        assert!(Saturation::new(&[0.0; 3], &[1.0; 3], &[0.5; 3]).is_ok());
    }
}
