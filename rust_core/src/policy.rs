//! A learned approximate control policy u = π(features) with a box-saturating output and an
//! out-of-distribution guard.
//!
//! The policy is an ensemble of `K` [`Mlp`]s (the existing kernels) on normalised features
//! `z = (f − mean) / scale`. Member `m` gives a raw output `y_m` (n_u), mapped into the input
//! box by construction, `u_m = lo + (hi − lo) ⊙ s(y_m)` with the logistic `s(y) = 1/(1+e^{−y})`,
//! so every `u_m` lies in the open box `(lo, hi)` for any finite input; the decision is the
//! ensemble mean `u = (1/K) Σ_m u_m`, which lies in the box by convexity.
//!
//! The guard measures two things of each evaluation:
//! - `distance`: the Euclidean distance of `z` to the nearest *anchor* (a stored subset of the
//!   normalised training features, row-major `(n_anchors, n_in)`), by brute force;
//! - `disagreement`: the largest over the inputs j of the ensemble's standard deviation
//!   (population, 1/K) of `u_{m,j}` divided by `hi_j − lo_j` (0 for K = 1).
//!
//! The state is *inside* the trained region when `distance ≤ max_distance` and
//! `disagreement ≤ max_disagreement`; the caller hands the decision to another controller
//! otherwise (the policy itself does not decide what the fallback is).

use std::sync::{Mutex, PoisonError};

use crate::error::check_finite;
use crate::mlp::{Activation, Mlp, MlpWorkspace};
use crate::model::BatchModel;
use crate::{Error, Result};

/// The guard's measurements of one evaluation (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GuardValues {
    /// Distance of the normalised features to the nearest anchor.
    pub distance: f64,
    /// Largest normalised ensemble standard deviation of an input.
    pub disagreement: f64,
    /// `distance <= max_distance && disagreement <= max_disagreement`.
    pub inside: bool,
}

/// Per-call scratch memory (grows once, then reused).
#[derive(Debug, Default)]
struct Scratch {
    ws: MlpWorkspace,
    z: Vec<f64>,
    y: Vec<f64>,
    u_members: Vec<f64>,
}

/// An ensemble policy with a saturating output and a guard (module doc).
#[derive(Debug)]
pub struct Policy {
    members: Vec<Mlp>,
    n_in: usize,
    n_u: usize,
    feat_mean: Vec<f64>,
    feat_scale: Vec<f64>,
    u_lo: Vec<f64>,
    u_hi: Vec<f64>,
    anchors: Vec<f64>,
    /// The anchors by coordinate, `(n_in, n_padded)` row-major, padding +inf.
    anchors_t: Vec<f64>,
    n_padded: usize,
    max_distance: f64,
    max_disagreement: f64,
    scratch: Mutex<Scratch>,
}

/// Anchors per lane of the distance loop.
const LANE: usize = 8;

/// Bound on the normalised features the networks see (see [`Policy::decide`]).
pub const Z_MAX: f64 = 1e6;

/// The logistic function, evaluated without overflow for any finite y.
#[inline]
pub fn logistic(y: f64) -> f64 {
    if y >= 0.0 {
        1.0 / (1.0 + (-y).exp())
    } else {
        let e = y.exp();
        e / (1.0 + e)
    }
}

impl Policy {
    /// Builds a policy (module doc): `members` (K ≥ 1 MLPs of equal input width `n_in` and
    /// output width `n_u`, each with an `Identity` last layer), feature normalisation
    /// `feat_mean`, `feat_scale` (n_in, scale > 0), the box `u_lo < u_hi` (n_u), `anchors`
    /// (row-major `(n_anchors, n_in)`, normalised units, n_anchors ≥ 1) and the thresholds
    /// `max_distance`, `max_disagreement` (≥ 0; `f64::INFINITY` switches a test off).
    ///
    /// # Errors
    /// [`Error::InvalidArgument`] naming the first inconsistent argument, [`Error::Shape`]
    /// for a wrong length, [`Error::NonFinite`] for NaN/inf where finite values are needed.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        members: Vec<Mlp>,
        feat_mean: Vec<f64>,
        feat_scale: Vec<f64>,
        u_lo: Vec<f64>,
        u_hi: Vec<f64>,
        anchors: Vec<f64>,
        max_distance: f64,
        max_disagreement: f64,
    ) -> Result<Policy> {
        let first = members.first().ok_or_else(|| {
            Error::InvalidArgument("a policy needs at least one member network".into())
        })?;
        let (n_in, n_u) = (first.n_in(), first.n_out());
        for (m, net) in members.iter().enumerate() {
            if net.n_in() != n_in || net.n_out() != n_u {
                return Err(Error::InvalidArgument(format!(
                    "member {m} maps {} -> {} values, member 0 maps {n_in} -> {n_u}",
                    net.n_in(),
                    net.n_out()
                )));
            }
            if net.activations().last() != Some(&Activation::Identity) {
                return Err(Error::InvalidArgument(format!(
                    "member {m}: the last layer must be linear (identity); the policy saturates it"
                )));
            }
        }
        for (what, v, len) in [
            ("feat_mean", &feat_mean, n_in),
            ("feat_scale", &feat_scale, n_in),
            ("u_lo", &u_lo, n_u),
            ("u_hi", &u_hi, n_u),
        ] {
            if v.len() != len {
                return Err(Error::shape(
                    what,
                    format!("({len},)"),
                    format!("({},)", v.len()),
                ));
            }
            check_finite(what, v)?;
        }
        if let Some(i) = feat_scale.iter().position(|&s| s <= 0.0) {
            return Err(Error::InvalidArgument(format!(
                "feat_scale[{i}] = {} must be positive",
                feat_scale[i]
            )));
        }
        if let Some(j) = (0..n_u).find(|&j| u_lo[j] >= u_hi[j]) {
            return Err(Error::InvalidArgument(format!(
                "input box: u_lo[{j}] = {} must be below u_hi[{j}] = {}",
                u_lo[j], u_hi[j]
            )));
        }
        if anchors.is_empty() || anchors.len() % n_in != 0 {
            return Err(Error::shape(
                "anchors",
                format!("(n_anchors >= 1, {n_in}) row-major"),
                format!("{} values", anchors.len()),
            ));
        }
        check_finite("anchors", &anchors)?;
        for (what, t) in [
            ("max_distance", max_distance),
            ("max_disagreement", max_disagreement),
        ] {
            if t.is_nan() || t < 0.0 {
                return Err(Error::InvalidArgument(format!(
                    "{what} = {t} must be >= 0 (inf switches the test off)"
                )));
            }
        }
        let n_anchors = anchors.len() / n_in;
        let n_padded = n_anchors.div_ceil(LANE) * LANE;
        let mut anchors_t = vec![f64::INFINITY; n_in * n_padded];
        for (a, row) in anchors.chunks_exact(n_in).enumerate() {
            for (i, &v) in row.iter().enumerate() {
                anchors_t[i * n_padded + a] = v;
            }
        }
        Ok(Policy {
            members,
            anchors_t,
            n_padded,
            n_in,
            n_u,
            feat_mean,
            feat_scale,
            u_lo,
            u_hi,
            anchors,
            max_distance,
            max_disagreement,
            scratch: Mutex::new(Scratch::default()),
        })
    }

    /// Feature width.
    pub fn n_in(&self) -> usize {
        self.n_in
    }

    /// Output (input-signal) width.
    pub fn n_u(&self) -> usize {
        self.n_u
    }

    /// Number of ensemble members K.
    pub fn n_members(&self) -> usize {
        self.members.len()
    }

    /// Number of stored anchors.
    pub fn n_anchors(&self) -> usize {
        self.anchors.len() / self.n_in
    }

    /// The thresholds (max_distance, max_disagreement).
    pub fn thresholds(&self) -> (f64, f64) {
        (self.max_distance, self.max_disagreement)
    }

    /// The decision `u` (n_u) for one feature vector `features` (n_in), and the guard values.
    /// The distance uses the normalised features as they are; the networks see them clamped
    /// to ±[`Z_MAX`] (a bound far outside any training region, where the guard fires), so the
    /// decision is finite and in the box for any finite features. No allocation once the scratch has grown (first call).
    ///
    /// # Errors
    /// [`Error::Shape`] on wrong lengths, [`Error::NonFinite`] for NaN/inf features.
    pub fn decide(&self, features: &[f64], u: &mut [f64]) -> Result<GuardValues> {
        if features.len() != self.n_in {
            return Err(Error::shape(
                "features",
                format!("({},)", self.n_in),
                format!("({},)", features.len()),
            ));
        }
        if u.len() != self.n_u {
            return Err(Error::shape(
                "u",
                format!("({},)", self.n_u),
                format!("({},)", u.len()),
            ));
        }
        check_finite("features", features)?;
        let mut guard = self.scratch.lock().unwrap_or_else(PoisonError::into_inner);
        let s = &mut *guard;
        let (n_in, n_u, k) = (self.n_in, self.n_u, self.members.len());
        s.z.resize(n_in, 0.0);
        s.y.resize(n_u, 0.0);
        s.u_members.resize(k * n_u, 0.0);
        for (i, zi) in s.z.iter_mut().enumerate() {
            *zi = (features[i] - self.feat_mean[i]) / self.feat_scale[i];
        }
        let distance = self.nearest_distance(&s.z);
        // The networks see z clamped to ±Z_MAX (far outside any training region, where the
        // guard fires anyway), so that their outputs stay finite for any finite feature.
        for zi in s.z.iter_mut() {
            *zi = zi.clamp(-Z_MAX, Z_MAX);
        }
        for (m, net) in self.members.iter().enumerate() {
            net.forward_with(&mut s.ws, &s.z, 1, &mut s.y)?;
            for j in 0..n_u {
                let span = self.u_hi[j] - self.u_lo[j];
                s.u_members[m * n_u + j] = self.u_lo[j] + span * logistic(s.y[j]);
            }
        }
        let kf = k as f64;
        let mut disagreement = 0.0f64;
        for (j, uj) in u.iter_mut().enumerate() {
            let mut mean = 0.0;
            for m in 0..k {
                mean += s.u_members[m * n_u + j];
            }
            mean /= kf;
            let mut var = 0.0;
            for m in 0..k {
                let d = s.u_members[m * n_u + j] - mean;
                var += d * d;
            }
            let sd = (var / kf).sqrt() / (self.u_hi[j] - self.u_lo[j]);
            disagreement = disagreement.max(sd);
            // The mean of points of the box stays in the box up to rounding; clamp that away.
            *uj = mean.clamp(self.u_lo[j], self.u_hi[j]);
        }
        if !u.iter().all(|v| v.is_finite()) {
            return Err(Error::Numerical(
                "the policy networks gave a non-finite output".into(),
            ));
        }
        Ok(GuardValues {
            distance,
            disagreement,
            inside: distance <= self.max_distance && disagreement <= self.max_disagreement,
        })
    }

    /// Distance of `z` (n_in) to the nearest anchor: brute force over the anchors stored by
    /// coordinate (`anchors_t`, padded with +inf to whole lanes), in lanes of `LANE` anchors
    /// so that the loop vectorises (≈ 1 ns per anchor and feature).
    fn nearest_distance(&self, z: &[f64]) -> f64 {
        let np = self.n_padded;
        let mut best = [f64::INFINITY; LANE];
        for c in (0..np).step_by(LANE) {
            let mut d2 = [0.0f64; LANE];
            for (i, &zi) in z.iter().enumerate() {
                let col = &self.anchors_t[i * np + c..i * np + c + LANE];
                for l in 0..LANE {
                    let d = zi - col[l];
                    d2[l] += d * d;
                }
            }
            for l in 0..LANE {
                best[l] = if d2[l] < best[l] { d2[l] } else { best[l] };
            }
        }
        best.iter()
            .fold(f64::INFINITY, |m, &v| if v < m { v } else { m })
            .sqrt()
    }

    /// [`Policy::decide`] for `n` feature rows (row-major `(n, n_in)`): decisions `u`
    /// (n, n_u), distances (n), disagreements (n).
    ///
    /// # Errors
    /// As [`Policy::decide`], naming the first bad row.
    pub fn decide_batch(
        &self,
        features: &[f64],
        n: usize,
        u: &mut [f64],
        distance: &mut [f64],
        disagreement: &mut [f64],
    ) -> Result<()> {
        let (n_in, n_u) = (self.n_in, self.n_u);
        if features.len() != n * n_in {
            return Err(Error::shape(
                "features",
                format!("({n}, {n_in})"),
                format!("{} values", features.len()),
            ));
        }
        if u.len() != n * n_u || distance.len() != n || disagreement.len() != n {
            return Err(Error::shape(
                "outputs",
                format!("u ({n}, {n_u}), distance ({n},), disagreement ({n},)"),
                format!("{}, {}, {}", u.len(), distance.len(), disagreement.len()),
            ));
        }
        for r in 0..n {
            let g = self
                .decide(
                    &features[r * n_in..(r + 1) * n_in],
                    &mut u[r * n_u..(r + 1) * n_u],
                )
                .map_err(|e| Error::InvalidArgument(format!("row {r}: {e}")))?;
            distance[r] = g.distance;
            disagreement[r] = g.disagreement;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn net(seed: u64, n_in: usize, h: usize, n_u: usize) -> Mlp {
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let mut r = move || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        };
        let w0: Vec<f64> = (0..h * n_in).map(|_| r()).collect();
        let b0: Vec<f64> = (0..h).map(|_| r()).collect();
        let w1: Vec<f64> = (0..n_u * h).map(|_| 3.0 * r()).collect();
        let b1: Vec<f64> = (0..n_u).map(|_| r()).collect();
        Mlp::new(
            &[n_in, h, n_u],
            vec![w0, w1],
            vec![b0, b1],
            vec![Activation::Silu, Activation::Identity],
        )
        .unwrap()
    }

    fn policy(k: usize) -> Policy {
        Policy::new(
            (0..k as u64).map(|m| net(m + 1, 2, 8, 3)).collect(),
            vec![1.0, -2.0],
            vec![2.0, 0.5],
            vec![-1.0, 0.0, 10.0],
            vec![1.0, 0.5, 20.0],
            vec![0.0, 0.0, 1.0, 1.0],
            1.0,
            0.1,
        )
        .unwrap()
    }

    #[test]
    fn saturation_holds_for_extreme_inputs() {
        let p = policy(3);
        let mut u = [0.0; 3];
        for f in [[1e300, -1e300], [0.0, 0.0], [-1e12, 1e12], [5.0, 7.0]] {
            p.decide(&f, &mut u).unwrap();
            for j in 0..3 {
                assert!(u[j] >= p.u_lo[j] && u[j] <= p.u_hi[j], "{f:?} -> {u:?}");
            }
        }
    }

    #[test]
    fn guard_distance_and_inside() {
        let p = policy(1);
        let mut u = [0.0; 3];
        // z = ((1 - 1)/2, (-2 + 2)/0.5) = (0, 0): on an anchor, K = 1 -> no disagreement
        let g = p.decide(&[1.0, -2.0], &mut u).unwrap();
        assert_eq!(g.distance, 0.0);
        assert_eq!(g.disagreement, 0.0);
        assert!(g.inside);
        // z = (10, 0): nearest anchor (1, 1), distance sqrt(81 + 1)
        let g = p.decide(&[21.0, -2.0], &mut u).unwrap();
        assert!((g.distance - 82f64.sqrt()).abs() < 1e-12);
        assert!(!g.inside);
    }

    #[test]
    fn bad_arguments_are_errors() {
        let p = policy(2);
        let mut u = [0.0; 3];
        assert!(matches!(
            p.decide(&[f64::NAN, 0.0], &mut u),
            Err(Error::NonFinite { .. })
        ));
        assert!(matches!(p.decide(&[0.0], &mut u), Err(Error::Shape { .. })));
        let bad_box = Policy::new(
            vec![net(1, 2, 4, 3)],
            vec![0.0; 2],
            vec![1.0; 2],
            vec![0.0; 3],
            vec![1.0, 0.0, 1.0],
            vec![0.0; 2],
            1.0,
            1.0,
        );
        assert!(matches!(bad_box, Err(Error::InvalidArgument(_))));
        assert!(Policy::new(vec![], vec![], vec![], vec![], vec![], vec![], 1.0, 1.0).is_err());
    }

    #[test]
    fn logistic_is_stable() {
        assert_eq!(logistic(-1000.0), 0.0);
        assert_eq!(logistic(1000.0), 1.0);
        assert!((logistic(0.3) - 1.0 / (1.0 + (-0.3f64).exp())).abs() < 1e-16);
    }
}
