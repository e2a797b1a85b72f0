//! The input terms of the objectives through the saturated sample inputs (with an input
//! saturation only): the expectations of what the plant applies, with the stage's expectation
//! weights a = A[0, :].
//!
//! At a stage s ≥ 1 the applied input of sample j is `s_j = sat(ũ + K̃ ξ_j)`, linear in the
//! block before the saturation: `∂u_jo/∂θ_oc = ζ_jc` for the block entries θ_oc of input o
//! (`θ_o0 = ũ_o`, `θ_oc = K̃_{o,c−1}`; [`uidx`]).
//!
//! - GEM: `(ū − u_trim)ᵀ R (ū − u_trim)` with the expected applied input `ū = Σ_j a_j s_j`
//!   (the paper's `‖E[u_i] − u_trim‖²_R`).
//! - PC: `Σ_j a_j (s_j − u_trim)ᵀ R (s_j − u_trim)`, the expected input cost (it replaces
//!   `(ũ − u_trim)ᵀR(·) + tr(R K̃K̃ᵀ)`, its value for unsaturated inputs under an exact rule).
//!
//! Without saturation and with a rule exact for quadratics in ξ both reduce to the unsaturated
//! forms; they are used only with a saturation (the paper's formulation keeps its own).

use super::super::linalg::quad3;
use super::layout::{KO, NB, UO};
use super::propagation::Stage;
use super::SampleKind;

/// Block index of θ_oc: ũ_o for c = 0, K̃_{o,c−1} for c = 1..3.
const fn uidx(o: usize, c: usize) -> usize {
    if c == 0 {
        UO + o
    } else {
        KO + 3 * o + c - 1
    }
}

/// The applied input of sample j (the f̂ input columns 3..6).
fn applied(st: &Stage, j: usize) -> [f64; 3] {
    let x = &st.xin[6 * j + 3..6 * j + 6];
    [x[0], x[1], x[2]]
}

/// The stage's weights a (row 0 of its projection).
fn weights(st: &Stage) -> &[f64] {
    &st.a[..st.n]
}

/// The expected applied input ū = Σ_j a_j s_j.
fn mean_input(st: &Stage) -> [f64; 3] {
    let mut m = [0.0; 3];
    for (j, &aj) in weights(st).iter().enumerate() {
        let s = applied(st, j);
        for o in 0..3 {
            m[o] += aj * s[o];
        }
    }
    m
}

/// `R d` for symmetric R (3×3 row-major).
fn r_times(r: &[f64; 9], d: &[f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|o| r[3 * o] * d[0] + r[3 * o + 1] * d[1] + r[3 * o + 2] * d[2])
}

/// The input term's value at stage `st` (block of the stage).
pub(super) fn value(kind: SampleKind, r: &[f64; 9], u_trim: &[f64; 3], st: &Stage) -> f64 {
    match kind {
        SampleKind::Gem => quad3(r, &mean_input(st), u_trim, None),
        SampleKind::Pc => weights(st)
            .iter()
            .enumerate()
            .map(|(j, &aj)| aj * quad3(r, &applied(st, j), u_trim, None))
            .sum(),
    }
}

/// `g +=` the input term's gradient in the block (g: the block's slice of ∇f).
pub(super) fn gradient(
    kind: SampleKind,
    r: &[f64; 9],
    u_trim: &[f64; 3],
    st: &Stage,
    g: &mut [f64],
) {
    let a = weights(st);
    match kind {
        SampleKind::Gem => {
            let m = mean_input(st);
            let rd = r_times(r, &[0, 1, 2].map(|o| m[o] - u_trim[o]));
            for (j, &aj) in a.iter().enumerate() {
                let zt = &st.zeta[4 * j..4 * j + 4];
                for o in 0..3 {
                    let w = 2.0 * rd[o] * aj * st.sd1[3 * j + o];
                    for c in 0..4 {
                        g[uidx(o, c)] += w * zt[c];
                    }
                }
            }
        }
        SampleKind::Pc => {
            for (j, &aj) in a.iter().enumerate() {
                let s = applied(st, j);
                let re = r_times(r, &[0, 1, 2].map(|o| s[o] - u_trim[o]));
                let zt = &st.zeta[4 * j..4 * j + 4];
                for o in 0..3 {
                    let w = 2.0 * aj * re[o] * st.sd1[3 * j + o];
                    for c in 0..4 {
                        g[uidx(o, c)] += w * zt[c];
                    }
                }
            }
        }
    }
}

/// `hb += σ ∇²` of the input term in the block (hb: NB × NB row-major).
pub(super) fn hessian(
    kind: SampleKind,
    r: &[f64; 9],
    u_trim: &[f64; 3],
    st: &Stage,
    sigma: f64,
    hb: &mut [f64],
) {
    if sigma == 0.0 {
        return;
    }
    let a = weights(st);
    // Per input o: the curvature weights Σ_j c_jo ζ_j ζ_jᵀ (c_jo: the sat'' terms) and, for
    // the Gauss–Newton part, GEM's G[o] = ∂ū_o/∂θ_o· or PC's per-sample products.
    let mut curv = [[0.0f64; 16]; 3];
    match kind {
        SampleKind::Gem => {
            let m = mean_input(st);
            let rd = r_times(r, &[0, 1, 2].map(|o| m[o] - u_trim[o]));
            let mut gm = [[0.0f64; 4]; 3];
            for (j, &aj) in a.iter().enumerate() {
                let zt = &st.zeta[4 * j..4 * j + 4];
                for o in 0..3 {
                    let d1 = aj * st.sd1[3 * j + o];
                    let d2 = 2.0 * rd[o] * aj * st.sd2[3 * j + o];
                    for c in 0..4 {
                        gm[o][c] += d1 * zt[c];
                        for c2 in 0..4 {
                            curv[o][4 * c + c2] += d2 * zt[c] * zt[c2];
                        }
                    }
                }
            }
            for o in 0..3 {
                for o2 in 0..3 {
                    let w = 2.0 * sigma * r[3 * o + o2];
                    for c in 0..4 {
                        for c2 in 0..4 {
                            hb[NB * uidx(o, c) + uidx(o2, c2)] += w * gm[o][c] * gm[o2][c2];
                        }
                    }
                }
            }
        }
        SampleKind::Pc => {
            for (j, &aj) in a.iter().enumerate() {
                let s = applied(st, j);
                let re = r_times(r, &[0, 1, 2].map(|o| s[o] - u_trim[o]));
                let zt = &st.zeta[4 * j..4 * j + 4];
                let d1 = &st.sd1[3 * j..3 * j + 3];
                for o in 0..3 {
                    let d2 = 2.0 * aj * re[o] * st.sd2[3 * j + o];
                    for o2 in 0..3 {
                        let w = 2.0 * sigma * aj * r[3 * o + o2] * d1[o] * d1[o2];
                        if w == 0.0 {
                            continue;
                        }
                        for c in 0..4 {
                            for c2 in 0..4 {
                                hb[NB * uidx(o, c) + uidx(o2, c2)] += w * zt[c] * zt[c2];
                            }
                        }
                    }
                    for c in 0..4 {
                        for c2 in 0..4 {
                            curv[o][4 * c + c2] += d2 * zt[c] * zt[c2];
                        }
                    }
                }
            }
        }
    }
    for o in 0..3 {
        for c in 0..4 {
            for c2 in 0..4 {
                hb[NB * uidx(o, c) + uidx(o, c2)] += sigma * curv[o][4 * c + c2];
            }
        }
    }
}
