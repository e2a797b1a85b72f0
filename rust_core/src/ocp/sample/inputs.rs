//! The input terms of the objectives through the saturated sample inputs (with an input
//! saturation only): the expectations of what the plant applies, with the stage's expectation
//! weights a = A[0, :].
//!
//! At a stage s ≥ 1 the applied input of sample j is `s_j = sat(ũ + K̃ ξ_j)`, linear in the
//! block before the saturation: `∂u_jo/∂θ_oc = ζ_jc` for the block entries θ_oc of input o
//! (`θ_o0 = ũ_o`, `θ_oc = K̃_{o,c−1}`, c = 1..=n_x; [`uidx`]).
//!
//! - GEM: `(ū − u_trim)ᵀ R (ū − u_trim)` with the expected applied input `ū = Σ_j a_j s_j`
//!   (the paper's `‖E[u_i] − u_trim‖²_R`).
//! - PC: `Σ_j a_j (s_j − u_trim)ᵀ R (s_j − u_trim)`, the expected input cost (it replaces
//!   `(ũ − u_trim)ᵀR(·) + tr(R K̃K̃ᵀ)`, its value for unsaturated inputs under an exact rule).
//!
//! Without saturation and with a rule exact for quadratics in ξ both reduce to the unsaturated
//! forms; they are used only with a saturation (the paper's formulation keeps its own).

use super::super::linalg::{quad, sum_first};
use super::layout::Blk;
use super::propagation::Stage;
use super::SampleKind;

/// Block index of θ_oc: ũ_o for c = 0, K̃_{o,c−1} for c = 1..=n_x.
fn uidx(b: &Blk, o: usize, c: usize) -> usize {
    if c == 0 {
        b.uo() + o
    } else {
        b.kidx(o, c - 1)
    }
}

/// The applied input of sample j (the f̂ input columns n_x..n_x + n_u).
fn applied(st: &Stage, j: usize) -> &[f64] {
    let (nx, nxu) = (st.b.nx, st.b.nxu());
    &st.xin[nxu * j + nx..nxu * (j + 1)]
}

/// The stage's weights a (row 0 of its projection).
fn weights(st: &Stage) -> &[f64] {
    &st.a[..st.n]
}

/// The expected applied input ū = Σ_j a_j s_j.
fn mean_input(st: &Stage) -> Vec<f64> {
    let mut m = vec![0.0; st.b.nu];
    for (j, &aj) in weights(st).iter().enumerate() {
        let s = applied(st, j);
        for o in 0..st.b.nu {
            m[o] += aj * s[o];
        }
    }
    m
}

/// `R (y − r)` for symmetric R (n × n row-major).
fn r_times_diff(r: &[f64], y: &[f64], t: &[f64]) -> Vec<f64> {
    let n = y.len();
    (0..n)
        .map(|o| sum_first(n, |c| r[n * o + c] * (y[c] - t[c])))
        .collect()
}

/// The input term's value at stage `st` (block of the stage).
pub(super) fn value(kind: SampleKind, r: &[f64], u_trim: &[f64], st: &Stage) -> f64 {
    match kind {
        SampleKind::Gem => quad(r, &mean_input(st), u_trim, None),
        SampleKind::Pc => weights(st)
            .iter()
            .enumerate()
            .map(|(j, &aj)| aj * quad(r, applied(st, j), u_trim, None))
            .sum(),
    }
}

/// `g +=` the input term's gradient in the block (g: the block's slice of ∇f).
pub(super) fn gradient(kind: SampleKind, r: &[f64], u_trim: &[f64], st: &Stage, g: &mut [f64]) {
    let a = weights(st);
    let (nu, nz, b) = (st.b.nu, st.b.nz(), st.b);
    match kind {
        SampleKind::Gem => {
            let rd = r_times_diff(r, &mean_input(st), u_trim);
            for (j, &aj) in a.iter().enumerate() {
                let zt = &st.zeta[nz * j..nz * (j + 1)];
                for o in 0..nu {
                    let w = 2.0 * rd[o] * aj * st.sd1[nu * j + o];
                    for c in 0..nz {
                        g[uidx(&b, o, c)] += w * zt[c];
                    }
                }
            }
        }
        SampleKind::Pc => {
            for (j, &aj) in a.iter().enumerate() {
                let re = r_times_diff(r, applied(st, j), u_trim);
                let zt = &st.zeta[nz * j..nz * (j + 1)];
                for o in 0..nu {
                    let w = 2.0 * aj * re[o] * st.sd1[nu * j + o];
                    for c in 0..nz {
                        g[uidx(&b, o, c)] += w * zt[c];
                    }
                }
            }
        }
    }
}

/// `hb += σ ∇²` of the input term in the block (hb: nb × nb row-major).
pub(super) fn hessian(
    kind: SampleKind,
    r: &[f64],
    u_trim: &[f64],
    st: &mut Stage,
    sigma: f64,
    hb: &mut [f64],
) {
    if sigma == 0.0 {
        return;
    }
    // The workspaces leave the stage for the call, which reads the stage (no allocation).
    let mut curv = std::mem::take(&mut st.in_curv);
    let mut gm = std::mem::take(&mut st.in_gm);
    curv.fill(0.0);
    gm.fill(0.0);
    by_size!(st.b, |b| hessian_b(
        b, kind, r, u_trim, st, sigma, hb, &mut curv, &mut gm
    ));
    st.in_curv = curv;
    st.in_gm = gm;
}

// The arguments of `hessian` plus its two workspaces: a struct would only rename them.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn hessian_b(
    b: Blk,
    kind: SampleKind,
    r: &[f64],
    u_trim: &[f64],
    st: &Stage,
    sigma: f64,
    hb: &mut [f64],
    curv: &mut [f64],
    gm: &mut [f64],
) {
    let a = weights(st);
    let (nu, nz, nb) = (b.nu, b.nz(), b.nb);
    let nzz = nz * nz;
    // Per input o: the curvature weights Σ_j c_jo ζ_j ζ_jᵀ (c_jo: the sat'' terms) and, for
    // the Gauss–Newton part, GEM's G[o] = ∂ū_o/∂θ_o· or PC's per-sample products
    // (`curv`, `gm`: zeroed workspaces of (n_u, nz²) and (n_u, nz)).
    match kind {
        SampleKind::Gem => {
            let rd = r_times_diff(r, &mean_input(st), u_trim);
            for (j, &aj) in a.iter().enumerate() {
                let zt = &st.zeta[nz * j..nz * (j + 1)];
                for o in 0..nu {
                    let d1 = aj * st.sd1[nu * j + o];
                    let d2 = 2.0 * rd[o] * aj * st.sd2[nu * j + o];
                    for c in 0..nz {
                        gm[nz * o + c] += d1 * zt[c];
                        for c2 in 0..nz {
                            curv[nzz * o + nz * c + c2] += d2 * zt[c] * zt[c2];
                        }
                    }
                }
            }
            for o in 0..nu {
                for o2 in 0..nu {
                    let w = 2.0 * sigma * r[nu * o + o2];
                    for c in 0..nz {
                        for c2 in 0..nz {
                            hb[nb * uidx(&b, o, c) + uidx(&b, o2, c2)] +=
                                w * gm[nz * o + c] * gm[nz * o2 + c2];
                        }
                    }
                }
            }
        }
        SampleKind::Pc => {
            for (j, &aj) in a.iter().enumerate() {
                let re = r_times_diff(r, applied(st, j), u_trim);
                let zt = &st.zeta[nz * j..nz * (j + 1)];
                let d1 = &st.sd1[nu * j..nu * (j + 1)];
                for o in 0..nu {
                    let d2 = 2.0 * aj * re[o] * st.sd2[nu * j + o];
                    for o2 in 0..nu {
                        let w = 2.0 * sigma * aj * r[nu * o + o2] * d1[o] * d1[o2];
                        if w == 0.0 {
                            continue;
                        }
                        for c in 0..nz {
                            for c2 in 0..nz {
                                hb[nb * uidx(&b, o, c) + uidx(&b, o2, c2)] += w * zt[c] * zt[c2];
                            }
                        }
                    }
                    for c in 0..nz {
                        for c2 in 0..nz {
                            curv[nzz * o + nz * c + c2] += d2 * zt[c] * zt[c2];
                        }
                    }
                }
            }
        }
    }
    for o in 0..nu {
        for c in 0..nz {
            for c2 in 0..nz {
                hb[nb * uidx(&b, o, c) + uidx(&b, o, c2)] += sigma * curv[nzz * o + nz * c + c2];
            }
        }
    }
}
