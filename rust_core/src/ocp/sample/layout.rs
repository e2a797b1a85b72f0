//! Where everything of the sample NLP sits: the decision blocks in v, the constraint rows in
//! g, and the dense local buffers the derivatives are written into before they are gathered
//! into the sparse patterns (see [`Assembly`]).
//!
//! Stage s = 0..N−1 propagates the samples from step s to s+1 and depends on decision block s:
//! ũ₀ (3 entries) for s = 0, `[x̲_s (3), L_s (6), K̃_s (9), ũ_s (3)]` ([`NB`]) for s ≥ 1. The
//! constraints of step i = 1..N−1 involve the samples of stage i−1 (the mean and covariance
//! of x_i), block i itself and the slacks, so the Jacobian is one dense group per step over
//! the columns (block i−1, block i, s).

use super::super::eval::Assembly;
use super::super::{base_bounds, box_layout, set_box_rows, set_equalities, Bounds, Boxes, Slice};
use super::super::{BOX_ROWS, NS, NU};

/// Length of a decision block of steps i ≥ 1.
pub(super) const NB: usize = 21;
/// Offset of x̲ in a block.
pub(super) const XM: usize = 0;
/// Offset of L (6 lower-triangle entries, row by row) in a block.
pub(super) const LO: usize = 3;
/// Offset of K̃ (3×3 row-major) in a block.
pub(super) const KO: usize = 9;
/// Offset of ũ in a block.
pub(super) const UO: usize = 18;
/// Lower-triangle index pairs (a, b), a ≥ b, in storage order: of L and of the covariance
/// equality rows.
pub(super) const TRI: [(usize, usize); 6] = [(0, 0), (1, 0), (1, 1), (2, 0), (2, 1), (2, 2)];
/// Mean rows per step.
pub(super) const MEAN_ROWS: usize = 3;
/// Covariance equality rows per step (equality mode only).
pub(super) const COV_ROWS: usize = 6;

/// For each block entry: (row of Θ = model input index, column of Θ = index into
/// ζ = (1, ξ)). The model input of sample j at a stage s ≥ 1 is `Θ ζ_j` with
/// `Θ = [x̲ L; ũ K̃]` (6 × 4), so the block enters every sample linearly.
pub(super) const ENTRY: [(usize, usize); NB] = [
    (0, 0),
    (1, 0),
    (2, 0),
    (0, 1),
    (1, 1),
    (1, 2),
    (2, 1),
    (2, 2),
    (2, 3),
    (3, 1),
    (3, 2),
    (3, 3),
    (4, 1),
    (4, 2),
    (4, 3),
    (5, 1),
    (5, 2),
    (5, 3),
    (3, 0),
    (4, 0),
    (5, 0),
];

/// Block-local index of L_ac (c ≤ a).
pub(super) const fn lidx(a: usize, c: usize) -> usize {
    LO + a * (a + 1) / 2 + c
}

/// Length of decision block s (ũ₀ at s = 0).
pub(super) const fn block_len(s: usize) -> usize {
    if s == 0 {
        NU
    } else {
        NB
    }
}

/// Offset of decision block s in v.
pub(super) const fn block_off(s: usize) -> usize {
    if s == 0 {
        0
    } else {
        NU + NB * (s - 1)
    }
}

/// The dense Jacobian group of one step i ≥ 1: its rows × (block i−1, block i, s), row-major.
pub(super) struct Group<'a> {
    /// The group's slice of the local Jacobian buffer.
    pub loc: &'a mut [f64],
    /// Columns: `nbp + NB + NS`.
    pub ncl: usize,
    /// Length of block i−1 (its columns come first).
    pub nbp: usize,
}

/// The layout of one horizon and covariance mode.
pub(super) struct Layout {
    /// Horizon N.
    pub horizon: usize,
    /// Covariance match by equality rows (else by the Frobenius penalty, no rows).
    pub eq: bool,
    /// Per step i = 1..N−1 (index i−1): offset of its dense Jacobian group in the local
    /// buffer, `rows × (nb_{i−1} + NB + NS)` row-major.
    pub jac_group: Vec<usize>,
    /// Per stage s: offset of its dense diagonal Hessian block, `nb_s × nb_s` row-major.
    pub hess_diag: Vec<usize>,
    /// Frobenius mode, per step i (index i−1): offset of the cross block coupling block i
    /// (rows, NB) with block i−1 (columns, nb_{i−1}); only the L rows are nonzero.
    pub hess_cross: Vec<usize>,
}

impl Layout {
    /// The layout and the Jacobian and Hessian patterns.
    pub fn new(horizon: usize, eq: bool) -> (Self, Assembly, Assembly) {
        let mut lay = Layout {
            horizon,
            eq,
            jac_group: Vec::new(),
            hess_diag: Vec::new(),
            hess_cross: Vec::new(),
        };
        let jac = lay.jacobian_pattern();
        let hess = lay.hessian_pattern();
        (lay, jac, hess)
    }

    /// Constraint rows per step i ≥ 1: mean, covariance (equality mode), boxes.
    pub fn rows_per_step(&self) -> usize {
        MEAN_ROWS + self.cov_rows() + BOX_ROWS
    }

    /// Covariance equality rows per step (0 in Frobenius mode).
    pub fn cov_rows(&self) -> usize {
        if self.eq {
            COV_ROWS
        } else {
            0
        }
    }

    /// First row of step i ≥ 1.
    pub fn step_row(&self, i: usize) -> usize {
        (i - 1) * self.rows_per_step()
    }

    /// First box row of step i ≥ 1, within its group (add `step_row(i)` for g).
    pub fn box_row(&self) -> usize {
        MEAN_ROWS + self.cov_rows()
    }

    /// Number of variables.
    pub fn n_vars(&self) -> usize {
        self.slack_off() + NS
    }

    /// Number of constraints.
    pub fn n_cons(&self) -> usize {
        self.rows_per_step() * (self.horizon - 1)
    }

    /// Offset of the slacks in v.
    pub fn slack_off(&self) -> usize {
        block_off(self.horizon)
    }

    /// Columns of the Jacobian group of step i: block i−1, block i, slacks.
    fn group_cols(i: usize) -> usize {
        block_len(i - 1) + NB + NS
    }

    /// The Jacobian group of step i ≥ 1 in the local Jacobian buffer `jloc`.
    pub fn group<'a>(&self, jloc: &'a mut [f64], i: usize) -> Group<'a> {
        let ncl = Self::group_cols(i);
        let off = self.jac_group[i - 1];
        Group {
            loc: &mut jloc[off..off + self.rows_per_step() * ncl],
            ncl,
            nbp: block_len(i - 1),
        }
    }

    /// Per step i, a dense local buffer `rows × group_cols(i)`; listed entries are exactly the
    /// structural nonzeros of each row.
    fn jacobian_pattern(&mut self) -> Assembly {
        let m = self.rows_per_step();
        let sl = self.slack_off();
        let mut trip = Vec::new();
        let mut off = 0usize;
        for i in 1..self.horizon {
            self.jac_group.push(off);
            let nbp = block_len(i - 1);
            let ncl = Self::group_cols(i);
            let r0 = self.step_row(i);
            let (pb, cb) = (block_off(i - 1), block_off(i));
            let mut push = |lr: usize, lc: usize| {
                let gc = if lc < nbp {
                    pb + lc
                } else if lc < nbp + NB {
                    cb + lc - nbp
                } else {
                    sl + lc - nbp - NB
                };
                trip.push((r0 + lr, gc, off + lr * ncl + lc));
            };
            // Mean rows: all of block i−1 (through the samples), x̲_i.
            for a in 0..3 {
                for k in 0..nbp {
                    push(a, k);
                }
                push(a, nbp + XM + a);
            }
            // Covariance rows: all of block i−1, the L entries of (LLᵀ)_ab.
            if self.eq {
                for (t, &(a, b)) in TRI.iter().enumerate() {
                    for k in 0..nbp {
                        push(3 + t, k);
                    }
                    let mut ls: Vec<usize> =
                        (0..=b).flat_map(|c| [lidx(a, c), lidx(b, c)]).collect();
                    ls.sort_unstable();
                    ls.dedup();
                    for e in ls {
                        push(3 + t, nbp + e);
                    }
                }
            }
            // Box rows: x̲_r and row r of L (state), row r of K̃ and ũ_r (input), a slack.
            let row = self.box_row();
            for side in 0..2 {
                for r in 0..3 {
                    let lr = row + 3 * side + r;
                    push(lr, nbp + XM + r);
                    for c in 0..=r {
                        push(lr, nbp + lidx(r, c));
                    }
                    push(lr, nbp + NB + r);
                }
            }
            for side in 0..2 {
                for r in 0..3 {
                    let lr = row + 6 + 3 * side + r;
                    for c in 0..3 {
                        push(lr, nbp + KO + 3 * r + c);
                    }
                    push(lr, nbp + UO + r);
                    push(lr, nbp + NB + 3 + r);
                }
            }
            off += m * ncl;
        }
        Assembly::new(self.n_cons(), self.n_vars(), off, trip)
    }

    /// Dense lower triangles of the diagonal blocks (every entry of a block couples through
    /// the networks), plus the Frobenius cross blocks (rows: L of block i, cols: block i−1).
    fn hessian_pattern(&mut self) -> Assembly {
        let mut trip = Vec::new();
        let mut off = 0usize;
        for b in 0..self.horizon {
            self.hess_diag.push(off);
            let nb = block_len(b);
            let bo = block_off(b);
            for r in 0..nb {
                for c in 0..=r {
                    trip.push((bo + r, bo + c, off + r * nb + c));
                }
            }
            off += nb * nb;
        }
        if !self.eq {
            for i in 1..self.horizon {
                self.hess_cross.push(off);
                let nbp = block_len(i - 1);
                let (cb, pb) = (block_off(i), block_off(i - 1));
                for e in LO..LO + 6 {
                    for k in 0..nbp {
                        trip.push((cb + e, pb + k, off + e * nbp + k));
                    }
                }
                off += NB * nbp;
            }
        }
        Assembly::new(self.n_vars(), self.n_vars(), off, trip)
    }

    /// Bounds: the hard box on ũ₀, diag(L_i) ≥ 0, s ≥ 0; mean and covariance rows = 0, box
    /// rows ≤ their bound.
    pub fn bounds(&self, boxes: &Boxes) -> Bounds {
        let mut b = base_bounds(self.n_vars(), self.n_cons(), boxes);
        for i in 1..self.horizon {
            let o = block_off(i);
            for a in 0..3 {
                b.lbx[o + lidx(a, a)] = 0.0;
            }
            let r0 = self.step_row(i);
            set_equalities(&mut b, r0, self.box_row());
            set_box_rows(&mut b, r0 + self.box_row(), boxes);
        }
        b
    }

    /// Named slices of v.
    pub fn variables(&self) -> Vec<Slice> {
        let mut out = vec![("u_0".to_string(), 0, 3)];
        for i in 1..self.horizon {
            let o = block_off(i);
            out.push((format!("xbar_{i}"), o + XM, 3));
            out.push((format!("L_{i}"), o + LO, 6));
            out.push((format!("K_{i}"), o + KO, 9));
            out.push((format!("u_{i}"), o + UO, 3));
        }
        out.push(("s".to_string(), self.slack_off(), NS));
        out
    }

    /// Named slices of g.
    pub fn constraints(&self) -> Vec<Slice> {
        let mut out = Vec::new();
        for i in 1..self.horizon {
            let mut r = self.step_row(i);
            out.push((format!("mean_{i}"), r, MEAN_ROWS));
            r += MEAN_ROWS;
            if self.eq {
                out.push((format!("cov_{i}"), r, COV_ROWS));
                r += COV_ROWS;
            }
            box_layout(&mut out, i, r);
        }
        out
    }
}
