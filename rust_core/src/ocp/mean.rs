//! Nominal NMPC and Gaussian SMPC: the mean-only multiple-shooting NLP (layout in [`super`]).

use std::sync::Arc;

use super::eval::{Assembly, EvalState, Level, Parameters, Problem};
use super::linalg::quad3;
use super::{
    base_bounds, box_layout, check_common, check_prediction_model, set_box_rows, set_equalities,
    Bounds, Boxes, Slice, BOX_ROWS, DEFAULT_Q, DEFAULT_R, DEFAULT_RHO, NS,
};
use crate::error::check_finite;
use crate::model::BatchModel;
use crate::{Error, Result};

/// Settings of a [`MeanOcp`]. Matrices are 3×3 row-major and symmetric.
#[derive(Clone, Debug, PartialEq)]
pub struct MeanOcpConfig {
    /// Horizon N ≥ 1.
    pub horizon: usize,
    /// Box constraints (normalised).
    pub boxes: Boxes,
    /// Exact-penalty weight ρ of the slacks.
    pub rho: f64,
    /// State weight Q.
    pub q: [f64; 9],
    /// Input weight R.
    pub r: [f64; 9],
    /// Terminal weight Q_T.
    pub q_t: [f64; 9],
    /// Constant of the linear residual mean on (CA50, IMEP) (zeros for NMPC).
    pub residual_a: [f64; 2],
    /// Slope of the residual mean on (x₀, x₁), 2×2 row-major (zeros for NMPC).
    pub residual_b: [f64; 4],
}

impl MeanOcpConfig {
    /// Defaults: ρ = 1e3, Q = Q_T = diag(10, 10, 0.1), R = diag(0.2, 1, 0.5), zero residual.
    pub fn new(horizon: usize, boxes: Boxes) -> Self {
        MeanOcpConfig {
            horizon,
            boxes,
            rho: DEFAULT_RHO,
            q: DEFAULT_Q,
            r: DEFAULT_R,
            q_t: DEFAULT_Q,
            residual_a: [0.0; 2],
            residual_b: [0.0; 4],
        }
    }

    fn validate(&self) -> Result<()> {
        if self.horizon == 0 {
            return Err(Error::InvalidArgument("horizon must be >= 1".into()));
        }
        check_common(&self.boxes, self.rho, &self.q, &self.r, &self.q_t)?;
        check_finite("residual_a", &self.residual_a)?;
        check_finite("residual_b", &self.residual_b)
    }
}

/// The mean-only NLP of NMPC and Gaussian SMPC. See the [module docs](super).
pub struct MeanOcp {
    cfg: MeanOcpConfig,
    fhat: Arc<dyn BatchModel>,
    /// Horizon N (= `cfg.horizon`, kept for the index formulas).
    n: usize,
    params: Parameters,
    /// (N−1) × 12: per step [x_hi (3), x_lo (3), u_hi (3), u_lo (3)].
    backoffs: Vec<f64>,
    /// Model inputs `[x_i, u_i]` of steps i = 0..N−1, (N, 6) row-major.
    xin: Vec<f64>,
    /// Predictions `F(x_i, u_i)`, (N, 3).
    fy: Vec<f64>,
    /// Model Jacobians (N, 3, 6): of f̂ after `values`, of F (with the residual slope) after
    /// `first_order`.
    fj: Vec<f64>,
    /// Per-step multipliers of the dynamics rows (negated: they enter as −F), (N, 3).
    lam: Vec<f64>,
    /// Contracted model Hessians, (N, 6, 6).
    hf: Vec<f64>,
    out: EvalState,
}

// Local Jacobian buffers: group 0 is 3 × 6 (u₀, x₁); group i ≥ 1 is 15 × 15
// (x_i, u_i, x_{i+1}, s). Local Hessian buffers: u₀ 3×3, (x_i, u_i) 6×6, x_N 3×3.
const G0: usize = 18;
const GI: usize = 225;

impl MeanOcp {
    /// Builds the NLP; `fhat`: R⁶ → R³. Parameters start at zero, backoffs at zero.
    ///
    /// # Errors
    /// [`Error::Shape`] on a model of the wrong dimensions, [`Error::InvalidArgument`] on
    /// invalid settings.
    pub fn new(cfg: MeanOcpConfig, fhat: Arc<dyn BatchModel>) -> Result<Self> {
        cfg.validate()?;
        check_prediction_model(&*fhat)?;
        let n = cfg.horizon;
        let n_v = 6 * n + NS;
        let n_g = 3 + 15 * (n - 1);
        let (jac, hess) = patterns(n, n_v, n_g);
        Ok(MeanOcp {
            cfg,
            fhat,
            n,
            params: Parameters::default(),
            backoffs: vec![0.0; BOX_ROWS * (n - 1)],
            xin: vec![0.0; 6 * n],
            fy: vec![0.0; 3 * n],
            fj: vec![0.0; 18 * n],
            lam: vec![0.0; 3 * n],
            hf: vec![0.0; 36 * n],
            out: EvalState::new(n_v, n_g, jac, hess),
        })
    }

    /// Horizon N.
    pub fn horizon(&self) -> usize {
        self.n
    }

    /// The settings.
    pub fn config(&self) -> &MeanOcpConfig {
        &self.cfg
    }

    /// Sets x₀, x_ref, u_trim (3 each) and the backoffs, (N−1) × 12 row-major: row i−1 holds
    /// the backoffs of step i in constraint order [x_hi (3), x_lo (3), u_hi (3), u_lo (3)]
    /// (each is added to its constraint row; zeros for NMPC, κ·σ for the Gaussian SMPC).
    ///
    /// # Errors
    /// Shape or non-finite errors.
    pub fn set_parameters(
        &mut self,
        x0: &[f64],
        x_ref: &[f64],
        u_trim: &[f64],
        backoffs: &[f64],
    ) -> Result<()> {
        let params = Parameters::new(x0, x_ref, u_trim)?;
        if backoffs.len() != BOX_ROWS * (self.n - 1) {
            return Err(Error::shape(
                "backoffs",
                format!("({}, {BOX_ROWS})", self.n - 1),
                format!("{} values", backoffs.len()),
            ));
        }
        check_finite("backoffs", backoffs)?;
        self.params = params;
        self.backoffs.copy_from_slice(backoffs);
        self.out.invalidate();
        Ok(())
    }

    /// Replaces the linear residual mean `a + B x₀₁` (a: 2, B: 2×2 row-major).
    ///
    /// # Errors
    /// Non-finite values.
    pub fn set_residual(&mut self, a: [f64; 2], b: [f64; 4]) -> Result<()> {
        check_finite("residual_a", &a)?;
        check_finite("residual_b", &b)?;
        self.cfg.residual_a = a;
        self.cfg.residual_b = b;
        self.out.invalidate();
        Ok(())
    }

    /// Current parameters (x₀, x_ref, u_trim, backoffs).
    pub fn parameters(&self) -> ([f64; 3], [f64; 3], [f64; 3], &[f64]) {
        let p = &self.params;
        (p.x0, p.x_ref, p.u_trim, &self.backoffs)
    }

    /// Offset of the slacks in v.
    fn slack_off(&self) -> usize {
        6 * self.n
    }
}

/// Offset of x_i in v (i = 1..N); u_i follows it.
fn x_off(i: usize) -> usize {
    3 + 6 * (i - 1)
}

/// First row of the constraints of step i: dynamics of step 0 at 0, then 15 per step.
fn step_row(i: usize) -> usize {
    if i == 0 {
        0
    } else {
        3 + 15 * (i - 1)
    }
}

/// The Jacobian and Hessian patterns of horizon `n` (layout in the constants above).
fn patterns(n: usize, n_v: usize, n_g: usize) -> (Assembly, Assembly) {
    let sl = 6 * n;
    let mut trip = Vec::new();
    // Group 0: dyn_0 on (u₀, x₁).
    for a in 0..3 {
        for k in 0..3 {
            trip.push((a, k, 6 * a + k));
        }
        trip.push((a, 3 + a, 6 * a + 3 + a));
    }
    for i in 1..n {
        let r0 = step_row(i);
        let xo = x_off(i);
        let base = G0 + GI * (i - 1);
        let gcol = |lc: usize| if lc < 9 { xo + lc } else { sl + lc - 9 };
        let mut push = |lr: usize, lc: usize| trip.push((r0 + lr, gcol(lc), base + 15 * lr + lc));
        for a in 0..3 {
            for k in 0..6 {
                push(a, k);
            }
            push(a, 6 + a);
        }
        for side in 0..2 {
            for r in 0..3 {
                push(3 + 3 * side + r, r);
                push(3 + 3 * side + r, 9 + r);
                push(9 + 3 * side + r, 3 + r);
                push(9 + 3 * side + r, 12 + r);
            }
        }
    }
    let jac = Assembly::new(n_g, n_v, G0 + GI * (n - 1), trip);

    let mut trip = Vec::new();
    for r in 0..3 {
        for c in 0..=r {
            trip.push((r, c, 3 * r + c));
        }
    }
    for i in 1..n {
        let xo = x_off(i);
        let base = 9 + 36 * (i - 1);
        for r in 0..6 {
            for c in 0..=r {
                trip.push((xo + r, xo + c, base + 6 * r + c));
            }
        }
    }
    let xn = x_off(n);
    let base = 9 + 36 * (n - 1);
    for r in 0..3 {
        for c in 0..=r {
            trip.push((xn + r, xn + c, base + 3 * r + c));
        }
    }
    let hess = Assembly::new(n_v, n_v, base + 9, trip);
    (jac, hess)
}

impl Problem for MeanOcp {
    // The Hessian needs only the model inputs of v, not its Jacobians.
    const HESSIAN_NEEDS: Level = Level::Values;

    fn state(&self) -> &EvalState {
        &self.out
    }

    fn state_mut(&mut self) -> &mut EvalState {
        &mut self.out
    }

    fn nlp_bounds(&self) -> Bounds {
        let boxes = &self.cfg.boxes;
        let mut b = base_bounds(self.out.grad.len(), self.out.g.len(), boxes);
        set_equalities(&mut b, 0, 3);
        for i in 1..self.n {
            let r0 = step_row(i);
            set_equalities(&mut b, r0, 3);
            set_box_rows(&mut b, r0 + 3, boxes);
        }
        b
    }

    fn variables(&self) -> Vec<Slice> {
        let mut out = vec![("u_0".to_string(), 0, 3)];
        for i in 1..self.n {
            let xo = x_off(i);
            out.push((format!("x_{i}"), xo, 3));
            out.push((format!("u_{i}"), xo + 3, 3));
        }
        out.push((format!("x_{}", self.n), x_off(self.n), 3));
        out.push(("s".to_string(), self.slack_off(), NS));
        out
    }

    fn constraints(&self) -> Vec<Slice> {
        let mut out = vec![("dyn_0".to_string(), 0, 3)];
        for i in 1..self.n {
            let r = step_row(i);
            out.push((format!("dyn_{i}"), r, 3));
            box_layout(&mut out, i, r + 3);
        }
        out
    }

    fn values(&mut self, v: &[f64], with_jac: bool) -> Result<()> {
        let n = self.n;
        let p = self.params;
        for i in 0..n {
            let (x, u) = if i == 0 {
                (&p.x0[..], &v[0..3])
            } else {
                let xo = x_off(i);
                (&v[xo..xo + 3], &v[xo + 3..xo + 6])
            };
            self.xin[6 * i..6 * i + 3].copy_from_slice(x);
            self.xin[6 * i + 3..6 * i + 6].copy_from_slice(u);
        }
        if with_jac {
            self.fhat
                .forward_jacobian(&self.xin, n, &mut self.fy, &mut self.fj)?;
        } else {
            self.fhat.forward(&self.xin, n, &mut self.fy)?;
        }
        let (ra, rb) = (self.cfg.residual_a, self.cfg.residual_b);
        for i in 0..n {
            let x = &self.xin[6 * i..6 * i + 3];
            self.fy[3 * i] += ra[0] + rb[0] * x[0] + rb[1] * x[1];
            self.fy[3 * i + 1] += ra[1] + rb[2] * x[0] + rb[3] * x[1];
        }
        check_finite("predicted states", &self.fy)?;
        let sl = self.slack_off();
        let s = &v[sl..sl + NS];
        let g = &mut self.out.g;
        let mut f = quad3(&self.cfg.q, &p.x0, &p.x_ref, None);
        for i in 0..n {
            let xn = &v[x_off(i + 1)..x_off(i + 1) + 3];
            let r0 = step_row(i);
            for a in 0..3 {
                g[r0 + a] = xn[a] - self.fy[3 * i + a];
            }
            let u = &self.xin[6 * i + 3..6 * i + 6];
            f += quad3(&self.cfg.r, u, &p.u_trim, None);
            if i > 0 {
                let x = &self.xin[6 * i..6 * i + 3];
                f += quad3(&self.cfg.q, x, &p.x_ref, None);
                let bo = &self.backoffs[BOX_ROWS * (i - 1)..BOX_ROWS * i];
                for r in 0..3 {
                    g[r0 + 3 + r] = x[r] + bo[r] - s[r];
                    g[r0 + 6 + r] = -x[r] + bo[3 + r] - s[r];
                    g[r0 + 9 + r] = u[r] + bo[6 + r] - s[3 + r];
                    g[r0 + 12 + r] = -u[r] + bo[9 + r] - s[3 + r];
                }
            }
        }
        let xn = x_off(n);
        f += quad3(&self.cfg.q_t, &v[xn..xn + 3], &p.x_ref, None);
        f += self.cfg.rho * s.iter().sum::<f64>();
        self.out.f = f;
        Ok(())
    }

    fn first_order(&mut self, v: &[f64]) {
        let n = self.n;
        let rb = self.cfg.residual_b;
        let p = self.params;
        let sl = self.slack_off();
        let grad = &mut self.out.grad;
        let jloc = &mut self.out.jac.local;
        grad.fill(0.0);
        // ∂F/∂(x, u) with the residual slope on x₀₁.
        for i in 0..n {
            let jf = &mut self.fj[18 * i..18 * i + 18];
            jf[0] += rb[0];
            jf[1] += rb[1];
            jf[6] += rb[2];
            jf[7] += rb[3];
        }
        quad3(&self.cfg.r, &v[0..3], &p.u_trim, Some(&mut grad[0..3]));
        for a in 0..3 {
            for k in 0..3 {
                jloc[6 * a + k] = -self.fj[6 * a + 3 + k];
            }
            jloc[6 * a + 3 + a] = 1.0;
        }
        for i in 1..n {
            let xo = x_off(i);
            let base = G0 + GI * (i - 1);
            let loc = &mut jloc[base..base + GI];
            for a in 0..3 {
                for k in 0..6 {
                    loc[15 * a + k] = -self.fj[18 * i + 6 * a + k];
                }
                loc[15 * a + 6 + a] = 1.0;
            }
            for (side, sgn) in [(0usize, 1.0), (1, -1.0)] {
                for r in 0..3 {
                    loc[15 * (3 + 3 * side + r) + r] = sgn;
                    loc[15 * (3 + 3 * side + r) + 9 + r] = -1.0;
                    loc[15 * (9 + 3 * side + r) + 3 + r] = sgn;
                    loc[15 * (9 + 3 * side + r) + 12 + r] = -1.0;
                }
            }
            let (gx, gu) = grad[xo..xo + 6].split_at_mut(3);
            quad3(&self.cfg.q, &v[xo..xo + 3], &p.x_ref, Some(gx));
            quad3(&self.cfg.r, &v[xo + 3..xo + 6], &p.u_trim, Some(gu));
        }
        let xn = x_off(n);
        quad3(
            &self.cfg.q_t,
            &v[xn..xn + 3],
            &p.x_ref,
            Some(&mut grad[xn..xn + 3]),
        );
        grad[sl..sl + NS].fill(self.cfg.rho);
    }

    fn second_order(&mut self, _v: &[f64], sigma: f64, lambda: &[f64]) -> Result<()> {
        let n = self.n;
        for i in 0..n {
            let r0 = step_row(i);
            for a in 0..3 {
                self.lam[3 * i + a] = -lambda[r0 + a];
            }
        }
        self.fhat
            .hessian_contracted(&self.xin, n, &self.lam, &mut self.hf)?;
        let hloc = &mut self.out.hess.local;
        hloc.fill(0.0);
        let (q, r, qt) = (&self.cfg.q, &self.cfg.r, &self.cfg.q_t);
        for a in 0..3 {
            for b in 0..3 {
                hloc[3 * a + b] = self.hf[6 * (3 + a) + 3 + b] + 2.0 * sigma * r[3 * a + b];
            }
        }
        for i in 1..n {
            let blk = &mut hloc[9 + 36 * (i - 1)..9 + 36 * i];
            blk.copy_from_slice(&self.hf[36 * i..36 * i + 36]);
            for a in 0..3 {
                for b in 0..3 {
                    blk[6 * a + b] += 2.0 * sigma * q[3 * a + b];
                    blk[6 * (3 + a) + 3 + b] += 2.0 * sigma * r[3 * a + b];
                }
            }
        }
        let base = 9 + 36 * (n - 1);
        for k in 0..9 {
            hloc[base + k] = 2.0 * sigma * qt[k];
        }
        Ok(())
    }
}
