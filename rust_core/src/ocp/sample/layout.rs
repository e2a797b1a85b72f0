//! Where everything of the sample NLP sits: the decision blocks in v, the constraint rows in
//! g, and the dense local buffers the derivatives are written into before they are gathered
//! into the sparse patterns (see [`Assembly`]).
//!
//! Stage s = 0..N−1 propagates the samples from step s to s+1 and depends on decision block s:
//! ũ₀ (n_u entries) for s = 0, `[x̲_s (n_x), L_s (n_x (n_x+1)/2), K̃_s (n_u n_x), ũ_s (n_u)]`
//! ([`Blk::nb`]) for s ≥ 1. The
//! constraints of step i = 1..N−1 involve the samples of stage i−1 (the mean and covariance
//! of x_i), block i itself and the slacks, so the Jacobian is one dense group per step over
//! the columns (block i−1, block i, s).

use super::super::eval::Assembly;
use super::super::Dims;
use super::super::{base_bounds, box_layout, set_box_rows, set_equalities, Bounds, Boxes, Slice};

/// The index arithmetic of one decision block and its pieces, from the dimensions: a block of
/// steps i ≥ 1 is `[x̲ (n_x), L (n_x (n_x + 1)/2, rows of the triangle in order), K̃ (n_u × n_x
/// row-major), ũ (n_u)]` ([`Blk::nb`] entries); block 0 is ũ₀ (n_u).
#[derive(Clone, Copy, Debug)]
pub(super) struct Blk {
    /// States n_x.
    pub nx: usize,
    /// Inputs n_u.
    pub nu: usize,
    /// Lower-triangle entries n_x (n_x + 1)/2 (of L and of the covariance equality rows).
    pub nt: usize,
    /// Length of a block of steps i ≥ 1.
    pub nb: usize,
    /// Slacks n_s = n_x + n_u.
    pub ns: usize,
}

impl Blk {
    pub fn new(d: &Dims) -> Self {
        Blk {
            nx: d.nx(),
            nu: d.nu(),
            nt: d.ntri(),
            nb: d.nb(),
            ns: d.ns(),
        }
    }

    /// Offset of x̲ in a block.
    pub const XM: usize = 0;

    /// The block at n_x = n_u = 3 (the virtual engine's size). The hottest stage loops are
    /// compiled twice: once with these bounds as constants (unrolled and vectorised, as
    /// before the dimensions were runtime values) and once for any size; `is_small` picks.
    pub const SMALL: Blk = Blk {
        nx: 3,
        nu: 3,
        nt: 6,
        nb: 21,
        ns: 6,
    };

    /// Whether this block has the dimensions of [`Blk::SMALL`].
    #[inline(always)]
    pub fn is_small(&self) -> bool {
        self.nx == 3 && self.nu == 3
    }

    /// Offset of L in a block.
    pub fn lo(&self) -> usize {
        self.nx
    }

    /// Offset of K̃ in a block.
    pub fn ko(&self) -> usize {
        self.nx + self.nt
    }

    /// Offset of ũ in a block.
    pub fn uo(&self) -> usize {
        self.nx + self.nt + self.nu * self.nx
    }

    /// Model inputs n_x + n_u (rows of Θ).
    pub fn nxu(&self) -> usize {
        self.nx + self.nu
    }

    /// Length of ζ = (1, ξ), 1 + n_x (columns of Θ).
    pub fn nz(&self) -> usize {
        1 + self.nx
    }

    /// Block-local index of L_ac (c ≤ a).
    pub fn lidx(&self, a: usize, c: usize) -> usize {
        self.nx + a * (a + 1) / 2 + c
    }

    /// Block-local index of K̃_oc.
    pub fn kidx(&self, o: usize, c: usize) -> usize {
        self.ko() + self.nx * o + c
    }

    /// Length of decision block s (ũ₀ at s = 0).
    pub fn block_len(&self, s: usize) -> usize {
        if s == 0 {
            self.nu
        } else {
            self.nb
        }
    }

    /// Offset of decision block s in v.
    pub fn block_off(&self, s: usize) -> usize {
        if s == 0 {
            0
        } else {
            self.nu + self.nb * (s - 1)
        }
    }

    /// Lower-triangle index pairs (a, b), a ≥ b, in storage order: of L and of the covariance
    /// equality rows ((0,0), (1,0), (1,1), (2,0), …).
    pub fn tri(&self) -> Vec<(usize, usize)> {
        (0..self.nx)
            .flat_map(|a| (0..=a).map(move |b| (a, b)))
            .collect()
    }

    /// For each block entry: (row of Θ = model input index, column of Θ = index into
    /// ζ = (1, ξ)). The model input of sample j at a stage s ≥ 1 is `Θ ζ_j` with
    /// `Θ = [x̲ L; ũ K̃]` ((n_x + n_u) × (1 + n_x)), so the block enters every sample linearly.
    pub fn entry(&self) -> Vec<(usize, usize)> {
        let mut e: Vec<(usize, usize)> = (0..self.nx).map(|a| (a, 0)).collect();
        e.extend(self.tri().into_iter().map(|(a, c)| (a, 1 + c)));
        for o in 0..self.nu {
            e.extend((0..self.nx).map(|c| (self.nx + o, 1 + c)));
        }
        e.extend((0..self.nu).map(|o| (self.nx + o, 0)));
        e
    }
}

/// The dense Jacobian group of one step i ≥ 1: its rows × (block i−1, block i, s), row-major.
pub(super) struct Group<'a> {
    /// The group's slice of the local Jacobian buffer.
    pub loc: &'a mut [f64],
    /// Columns: `nbp + nb + n_s`.
    pub ncl: usize,
    /// Length of block i−1 (its columns come first).
    pub nbp: usize,
}

/// The layout of one horizon and covariance mode.
pub(super) struct Layout {
    /// The block arithmetic.
    pub b: Blk,
    /// The dimensions.
    pub dims: Dims,
    /// Horizon N.
    pub horizon: usize,
    /// Covariance match by equality rows (else by the Frobenius penalty, no rows).
    pub eq: bool,
    /// Per step i = 1..N−1 (index i−1): offset of its dense Jacobian group in the local
    /// buffer, `rows × (nb_{i−1} + nb + n_s)` row-major.
    pub jac_group: Vec<usize>,
    /// Per stage s: offset of its dense diagonal Hessian block, `nb_s × nb_s` row-major.
    pub hess_diag: Vec<usize>,
    /// Frobenius mode, per step i (index i−1): offset of the cross block coupling block i
    /// (rows, nb) with block i−1 (columns, nb_{i−1}); only the L rows are nonzero.
    pub hess_cross: Vec<usize>,
}

impl Layout {
    /// The layout and the Jacobian and Hessian patterns.
    pub fn new(dims: &Dims, horizon: usize, eq: bool) -> (Self, Assembly, Assembly) {
        let mut lay = Layout {
            b: Blk::new(dims),
            dims: dims.clone(),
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
        self.b.nx + self.cov_rows() + self.dims.box_rows()
    }

    /// Covariance equality rows per step (0 in Frobenius mode).
    pub fn cov_rows(&self) -> usize {
        if self.eq {
            self.b.nt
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
        self.b.nx + self.cov_rows()
    }

    /// Number of variables.
    pub fn n_vars(&self) -> usize {
        self.slack_off() + self.b.ns
    }

    /// Number of constraints.
    pub fn n_cons(&self) -> usize {
        self.rows_per_step() * (self.horizon - 1)
    }

    /// Offset of the slacks in v.
    pub fn slack_off(&self) -> usize {
        self.b.block_off(self.horizon)
    }

    /// Columns of the Jacobian group of step i: block i−1, block i, slacks.
    fn group_cols(&self, i: usize) -> usize {
        self.b.block_len(i - 1) + self.b.nb + self.b.ns
    }

    /// The Jacobian group of step i ≥ 1 in the local Jacobian buffer `jloc`.
    pub fn group<'a>(&self, jloc: &'a mut [f64], i: usize) -> Group<'a> {
        let ncl = self.group_cols(i);
        let off = self.jac_group[i - 1];
        Group {
            loc: &mut jloc[off..off + self.rows_per_step() * ncl],
            ncl,
            nbp: self.b.block_len(i - 1),
        }
    }

    /// The Jacobian groups of steps 1..N−1, in step order, cut from `jloc` (they lie one after
    /// the other from offset 0).
    pub fn groups<'a>(&self, jloc: &'a mut [f64]) -> Vec<Group<'a>> {
        let m = self.rows_per_step();
        let lens: Vec<usize> = (1..self.horizon).map(|i| m * self.group_cols(i)).collect();
        debug_assert!(lens
            .iter()
            .scan(0, |off, l| {
                let at = *off;
                *off += l;
                Some(at)
            })
            .eq(self.jac_group.iter().copied()));
        super::lanes::chop(jloc, lens)
            .into_iter()
            .enumerate()
            .map(|(k, loc)| Group {
                loc,
                ncl: self.group_cols(k + 1),
                nbp: self.b.block_len(k),
            })
            .collect()
    }

    /// Per step i, a dense local buffer `rows × group_cols(i)`; listed entries are exactly the
    /// structural nonzeros of each row.
    fn jacobian_pattern(&mut self) -> Assembly {
        let bk = self.b;
        let (nx, nu, nb) = (bk.nx, bk.nu, bk.nb);
        let m = self.rows_per_step();
        let sl = self.slack_off();
        let tri = bk.tri();
        let mut trip = Vec::new();
        let mut off = 0usize;
        for i in 1..self.horizon {
            self.jac_group.push(off);
            let nbp = bk.block_len(i - 1);
            let ncl = self.group_cols(i);
            let r0 = self.step_row(i);
            let (pb, cb) = (bk.block_off(i - 1), bk.block_off(i));
            let mut push = |lr: usize, lc: usize| {
                let gc = if lc < nbp {
                    pb + lc
                } else if lc < nbp + nb {
                    cb + lc - nbp
                } else {
                    sl + lc - nbp - nb
                };
                trip.push((r0 + lr, gc, off + lr * ncl + lc));
            };
            // Mean rows: all of block i−1 (through the samples), x̲_i.
            for a in 0..nx {
                for k in 0..nbp {
                    push(a, k);
                }
                push(a, nbp + Blk::XM + a);
            }
            // Covariance rows: all of block i−1, the L entries of (LLᵀ)_ab.
            if self.eq {
                for (t, &(a, b)) in tri.iter().enumerate() {
                    for k in 0..nbp {
                        push(nx + t, k);
                    }
                    let mut ls: Vec<usize> = (0..=b)
                        .flat_map(|c| [bk.lidx(a, c), bk.lidx(b, c)])
                        .collect();
                    ls.sort_unstable();
                    ls.dedup();
                    for e in ls {
                        push(nx + t, nbp + e);
                    }
                }
            }
            // Box rows: x̲_r and row r of L (state), row r of K̃ and ũ_r (input), a slack.
            let row = self.box_row();
            for side in 0..2 {
                for r in 0..nx {
                    let lr = row + nx * side + r;
                    push(lr, nbp + Blk::XM + r);
                    for c in 0..=r {
                        push(lr, nbp + bk.lidx(r, c));
                    }
                    push(lr, nbp + nb + r);
                }
            }
            for side in 0..2 {
                for r in 0..nu {
                    let lr = row + 2 * nx + nu * side + r;
                    for c in 0..nx {
                        push(lr, nbp + bk.kidx(r, c));
                    }
                    push(lr, nbp + bk.uo() + r);
                    push(lr, nbp + nb + nx + r);
                }
            }
            off += m * ncl;
        }
        Assembly::new(self.n_cons(), self.n_vars(), off, trip)
    }

    /// Dense lower triangles of the diagonal blocks (every entry of a block couples through
    /// the networks), plus the Frobenius cross blocks (rows: L of block i, cols: block i−1).
    fn hessian_pattern(&mut self) -> Assembly {
        let bk = self.b;
        let mut trip = Vec::new();
        let mut off = 0usize;
        for b in 0..self.horizon {
            self.hess_diag.push(off);
            let nb = bk.block_len(b);
            let bo = bk.block_off(b);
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
                let nbp = bk.block_len(i - 1);
                let (cb, pb) = (bk.block_off(i), bk.block_off(i - 1));
                for e in bk.lo()..bk.lo() + bk.nt {
                    for k in 0..nbp {
                        trip.push((cb + e, pb + k, off + e * nbp + k));
                    }
                }
                off += bk.nb * nbp;
            }
        }
        Assembly::new(self.n_vars(), self.n_vars(), off, trip)
    }

    /// Bounds: the hard box on ũ₀, diag(L_i) ≥ 0, s ≥ 0; mean and covariance rows = 0, box
    /// rows ≤ their bound.
    pub fn bounds(&self, boxes: &Boxes) -> Bounds {
        let bk = self.b;
        let mut b = base_bounds(&self.dims, self.n_vars(), self.n_cons(), boxes);
        for i in 1..self.horizon {
            let o = bk.block_off(i);
            for a in 0..bk.nx {
                b.lbx[o + bk.lidx(a, a)] = 0.0;
            }
            let r0 = self.step_row(i);
            set_equalities(&mut b, r0, self.box_row());
            set_box_rows(&self.dims, &mut b, r0 + self.box_row(), boxes);
        }
        b
    }

    /// Named slices of v.
    pub fn variables(&self) -> Vec<Slice> {
        let bk = self.b;
        let mut out = vec![("u_0".to_string(), 0, bk.nu)];
        for i in 1..self.horizon {
            let o = bk.block_off(i);
            out.push((format!("xbar_{i}"), o + Blk::XM, bk.nx));
            out.push((format!("L_{i}"), o + bk.lo(), bk.nt));
            out.push((format!("K_{i}"), o + bk.ko(), bk.nu * bk.nx));
            out.push((format!("u_{i}"), o + bk.uo(), bk.nu));
        }
        out.push(("s".to_string(), self.slack_off(), bk.ns));
        out
    }

    /// Named slices of g.
    pub fn constraints(&self) -> Vec<Slice> {
        let nx = self.b.nx;
        let mut out = Vec::new();
        for i in 1..self.horizon {
            let mut r = self.step_row(i);
            out.push((format!("mean_{i}"), r, nx));
            r += nx;
            if self.eq {
                out.push((format!("cov_{i}"), r, self.b.nt));
                r += self.b.nt;
            }
            box_layout(&self.dims, &mut out, i, r);
        }
        out
    }
}
