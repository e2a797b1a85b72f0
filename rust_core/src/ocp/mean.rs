//! Nominal NMPC and Gaussian SMPC: the mean-only multiple-shooting NLP (layout in [`super`]).

use std::sync::Arc;

use super::{
    check_len, check_sym3, quad3, Bounds, Boxes, Evaluation, Nlp, Slice, Sparsity, NS, NU, NX,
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
        let q = [10.0, 0.0, 0.0, 0.0, 10.0, 0.0, 0.0, 0.0, 0.1];
        MeanOcpConfig {
            horizon,
            boxes,
            rho: 1e3,
            q,
            r: [0.2, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.5],
            q_t: q,
            residual_a: [0.0; 2],
            residual_b: [0.0; 4],
        }
    }

    fn validate(&self) -> Result<()> {
        if self.horizon == 0 {
            return Err(Error::InvalidArgument("horizon must be >= 1".into()));
        }
        self.boxes.validate()?;
        if !(self.rho.is_finite() && self.rho >= 0.0) {
            return Err(Error::InvalidArgument(format!(
                "rho must be finite and >= 0, got {}",
                self.rho
            )));
        }
        check_sym3("Q", &self.q)?;
        check_sym3("R", &self.r)?;
        check_sym3("Q_T", &self.q_t)?;
        check_finite("residual_a", &self.residual_a)?;
        check_finite("residual_b", &self.residual_b)
    }
}

#[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Level {
    None,
    Values,
    Derivs,
}

/// The mean-only NLP of NMPC and Gaussian SMPC. See the [module docs](super).
pub struct MeanOcp {
    cfg: MeanOcpConfig,
    fhat: Arc<dyn BatchModel>,
    n: usize,
    x0: [f64; 3],
    x_ref: [f64; 3],
    u_trim: [f64; 3],
    /// (N−1) × 12: per step [x_hi (3), x_lo (3), u_hi (3), u_lo (3)].
    backoffs: Vec<f64>,
    n_v: usize,
    n_g: usize,
    xin: Vec<f64>,
    fy: Vec<f64>,
    fj: Vec<f64>,
    lam: Vec<f64>,
    hf: Vec<f64>,
    jac_sp: Sparsity,
    jac_src: Vec<usize>,
    jloc: Vec<f64>,
    hess_sp: Sparsity,
    hess_src: Vec<usize>,
    hloc: Vec<f64>,
    f_val: f64,
    g_val: Vec<f64>,
    grad_val: Vec<f64>,
    jac_val: Vec<f64>,
    cache_v: Vec<f64>,
    level: Level,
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
        if fhat.n_in() != NX + NU || fhat.n_out() != NX {
            return Err(Error::shape(
                "prediction model (n_in, n_out)",
                "(6, 3)",
                format!("({}, {})", fhat.n_in(), fhat.n_out()),
            ));
        }
        let n = cfg.horizon;
        let n_v = 6 * n + NS;
        let n_g = 3 + 15 * (n - 1);
        let mut ocp = MeanOcp {
            cfg,
            fhat,
            n,
            x0: [0.0; 3],
            x_ref: [0.0; 3],
            u_trim: [0.0; 3],
            backoffs: vec![0.0; 12 * (n - 1)],
            n_v,
            n_g,
            xin: vec![0.0; 6 * n],
            fy: vec![0.0; 3 * n],
            fj: vec![0.0; 18 * n],
            lam: vec![0.0; 3 * n],
            hf: vec![0.0; 36 * n],
            jac_sp: Sparsity::from_triplets(0, 0, vec![]).0,
            jac_src: vec![],
            jloc: vec![0.0; G0 + GI * (n - 1)],
            hess_sp: Sparsity::from_triplets(0, 0, vec![]).0,
            hess_src: vec![],
            hloc: vec![0.0; 9 + 36 * (n - 1) + 9],
            f_val: 0.0,
            g_val: vec![0.0; n_g],
            grad_val: vec![0.0; n_v],
            jac_val: vec![],
            cache_v: vec![0.0; n_v],
            level: Level::None,
        };
        ocp.build_patterns();
        Ok(ocp)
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
        for (what, x) in [("x0", x0), ("x_ref", x_ref), ("u_trim", u_trim)] {
            check_len(what, x.len(), 3)?;
            check_finite(what, x)?;
        }
        if backoffs.len() != 12 * (self.n - 1) {
            return Err(Error::shape(
                "backoffs",
                format!("({}, 12)", self.n - 1),
                format!("{} values", backoffs.len()),
            ));
        }
        check_finite("backoffs", backoffs)?;
        self.x0.copy_from_slice(x0);
        self.x_ref.copy_from_slice(x_ref);
        self.u_trim.copy_from_slice(u_trim);
        self.backoffs.copy_from_slice(backoffs);
        self.level = Level::None;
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
        self.level = Level::None;
        Ok(())
    }

    /// Current parameters (x₀, x_ref, u_trim, backoffs).
    pub fn parameters(&self) -> ([f64; 3], [f64; 3], [f64; 3], &[f64]) {
        (self.x0, self.x_ref, self.u_trim, &self.backoffs)
    }

    fn x_off(&self, i: usize) -> usize {
        3 + 6 * (i - 1)
    }

    fn slack_off(&self) -> usize {
        6 * self.n
    }

    fn build_patterns(&mut self) {
        let sl = self.slack_off();
        let mut trip = Vec::new();
        // Group 0: dyn_0 on (u₀, x₁).
        for a in 0..3 {
            for k in 0..3 {
                trip.push((a, k, 6 * a + k));
            }
            trip.push((a, 3 + a, 6 * a + 3 + a));
        }
        for i in 1..self.n {
            let r0 = 3 + 15 * (i - 1);
            let xo = self.x_off(i);
            let base = G0 + GI * (i - 1);
            let gcol = |lc: usize| if lc < 9 { xo + lc } else { sl + lc - 9 };
            let mut push =
                |lr: usize, lc: usize| trip.push((r0 + lr, gcol(lc), base + 15 * lr + lc));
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
        let (sp, src) = Sparsity::from_triplets(self.n_g, self.n_v, trip);
        self.jac_val = vec![0.0; sp.nnz()];
        self.jac_sp = sp;
        self.jac_src = src;

        let mut trip = Vec::new();
        for r in 0..3 {
            for c in 0..=r {
                trip.push((r, c, 3 * r + c));
            }
        }
        for i in 1..self.n {
            let xo = self.x_off(i);
            let base = 9 + 36 * (i - 1);
            for r in 0..6 {
                for c in 0..=r {
                    trip.push((xo + r, xo + c, base + 6 * r + c));
                }
            }
        }
        let xn = self.x_off(self.n);
        let base = 9 + 36 * (self.n - 1);
        for r in 0..3 {
            for c in 0..=r {
                trip.push((xn + r, xn + c, base + 3 * r + c));
            }
        }
        let (sp, src) = Sparsity::from_triplets(self.n_v, self.n_v, trip);
        self.hess_sp = sp;
        self.hess_src = src;
    }

    fn check_v(&self, v: &[f64]) -> Result<()> {
        check_len("v", v.len(), self.n_v)?;
        check_finite("v", v)
    }

    fn cached(&self, v: &[f64], level: Level) -> bool {
        self.level >= level && self.cache_v == v
    }

    fn forward(&mut self, v: &[f64], with_jac: bool) -> Result<()> {
        let n = self.n;
        for i in 0..n {
            let (x, u) = if i == 0 {
                (&self.x0[..], &v[0..3])
            } else {
                let xo = self.x_off(i);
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
        let mut f = quad3(&self.cfg.q, &self.x0, &self.x_ref, None);
        for i in 0..n {
            let xn = &v[self.x_off(i + 1)..self.x_off(i + 1) + 3];
            let r0 = if i == 0 { 0 } else { 3 + 15 * (i - 1) };
            for a in 0..3 {
                self.g_val[r0 + a] = xn[a] - self.fy[3 * i + a];
            }
            let u = &self.xin[6 * i + 3..6 * i + 6];
            f += quad3(&self.cfg.r, u, &self.u_trim, None);
            if i > 0 {
                let x = &self.xin[6 * i..6 * i + 3];
                f += quad3(&self.cfg.q, x, &self.x_ref, None);
                let bo = &self.backoffs[12 * (i - 1)..12 * i];
                for r in 0..3 {
                    self.g_val[r0 + 3 + r] = x[r] + bo[r] - s[r];
                    self.g_val[r0 + 6 + r] = -x[r] + bo[3 + r] - s[r];
                    self.g_val[r0 + 9 + r] = u[r] + bo[6 + r] - s[3 + r];
                    self.g_val[r0 + 12 + r] = -u[r] + bo[9 + r] - s[3 + r];
                }
            }
        }
        let xn = self.x_off(n);
        f += quad3(&self.cfg.q_t, &v[xn..xn + 3], &self.x_ref, None);
        f += self.cfg.rho * s.iter().sum::<f64>();
        self.f_val = f;
        Ok(())
    }

    fn first_order(&mut self, v: &[f64]) {
        let n = self.n;
        let rb = self.cfg.residual_b;
        self.grad_val.fill(0.0);
        // ∂F/∂(x, u) with the residual slope on x₀₁.
        for i in 0..n {
            let jf = &mut self.fj[18 * i..18 * i + 18];
            jf[0] += rb[0];
            jf[1] += rb[1];
            jf[6] += rb[2];
            jf[7] += rb[3];
        }
        quad3(
            &self.cfg.r,
            &v[0..3],
            &self.u_trim,
            Some(&mut self.grad_val[0..3]),
        );
        for a in 0..3 {
            for k in 0..3 {
                self.jloc[6 * a + k] = -self.fj[6 * a + 3 + k];
            }
            self.jloc[6 * a + 3 + a] = 1.0;
        }
        for i in 1..n {
            let xo = self.x_off(i);
            let base = G0 + GI * (i - 1);
            let loc = &mut self.jloc[base..base + GI];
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
            let (gx, gu) = self.grad_val[xo..xo + 6].split_at_mut(3);
            quad3(&self.cfg.q, &v[xo..xo + 3], &self.x_ref, Some(gx));
            quad3(&self.cfg.r, &v[xo + 3..xo + 6], &self.u_trim, Some(gu));
        }
        let xn = self.x_off(n);
        quad3(
            &self.cfg.q_t,
            &v[xn..xn + 3],
            &self.x_ref,
            Some(&mut self.grad_val[xn..xn + 3]),
        );
        let sl = self.slack_off();
        for k in 0..NS {
            self.grad_val[sl + k] = self.cfg.rho;
        }
        for (val, &src) in self.jac_val.iter_mut().zip(&self.jac_src) {
            *val = self.jloc[src];
        }
    }

    fn second_order(&mut self, sigma: f64, lambda: &[f64]) -> Result<()> {
        let n = self.n;
        for i in 0..n {
            let r0 = if i == 0 { 0 } else { 3 + 15 * (i - 1) };
            for a in 0..3 {
                self.lam[3 * i + a] = -lambda[r0 + a];
            }
        }
        self.fhat
            .hessian_contracted(&self.xin, n, &self.lam, &mut self.hf)?;
        self.hloc.fill(0.0);
        let (q, r, qt) = (&self.cfg.q, &self.cfg.r, &self.cfg.q_t);
        for a in 0..3 {
            for b in 0..3 {
                self.hloc[3 * a + b] = self.hf[6 * (3 + a) + 3 + b] + 2.0 * sigma * r[3 * a + b];
            }
        }
        for i in 1..n {
            let blk = &mut self.hloc[9 + 36 * (i - 1)..9 + 36 * i];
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
            self.hloc[base + k] = 2.0 * sigma * qt[k];
        }
        Ok(())
    }

    fn ensure_derivs(&mut self, v: &[f64]) -> Result<()> {
        if !self.cached(v, Level::Derivs) {
            self.level = Level::None;
            self.forward(v, true)?;
            self.first_order(v);
            self.cache_v.copy_from_slice(v);
            self.level = Level::Derivs;
        }
        Ok(())
    }

    fn check_multipliers(&self, sigma: f64, lambda: &[f64]) -> Result<()> {
        check_len("lambda", lambda.len(), self.n_g)?;
        check_finite("lambda", lambda)?;
        check_finite("sigma", &[sigma])
    }

    fn gather_hess(&self, hess: &mut [f64]) {
        for (h, &src) in hess.iter_mut().zip(&self.hess_src) {
            *h = self.hloc[src];
        }
    }
}

impl Nlp for MeanOcp {
    fn n_vars(&self) -> usize {
        self.n_v
    }

    fn n_cons(&self) -> usize {
        self.n_g
    }

    fn bounds(&self) -> Bounds {
        let inf = f64::INFINITY;
        let b = &self.cfg.boxes;
        let mut lbx = vec![-inf; self.n_v];
        let mut ubx = vec![inf; self.n_v];
        lbx[..3].copy_from_slice(&b.u_lo);
        ubx[..3].copy_from_slice(&b.u_hi);
        let sl = self.slack_off();
        for k in 0..NS {
            lbx[sl + k] = 0.0;
        }
        let mut lbg = vec![-inf; self.n_g];
        let mut ubg = vec![inf; self.n_g];
        for k in 0..3 {
            lbg[k] = 0.0;
            ubg[k] = 0.0;
        }
        for i in 1..self.n {
            let r0 = 3 + 15 * (i - 1);
            for k in 0..3 {
                lbg[r0 + k] = 0.0;
                ubg[r0 + k] = 0.0;
            }
            for r in 0..3 {
                ubg[r0 + 3 + r] = b.x_hi[r];
                ubg[r0 + 6 + r] = -b.x_lo[r];
                ubg[r0 + 9 + r] = b.u_hi[r];
                ubg[r0 + 12 + r] = -b.u_lo[r];
            }
        }
        Bounds { lbx, ubx, lbg, ubg }
    }

    fn jac_sparsity(&self) -> &Sparsity {
        &self.jac_sp
    }

    fn hess_sparsity(&self) -> &Sparsity {
        &self.hess_sp
    }

    fn var_layout(&self) -> Vec<Slice> {
        let mut out = vec![("u_0".to_string(), 0, 3)];
        for i in 1..self.n {
            let xo = self.x_off(i);
            out.push((format!("x_{i}"), xo, 3));
            out.push((format!("u_{i}"), xo + 3, 3));
        }
        out.push((format!("x_{}", self.n), self.x_off(self.n), 3));
        out.push(("s".to_string(), self.slack_off(), NS));
        out
    }

    fn con_layout(&self) -> Vec<Slice> {
        let mut out = vec![("dyn_0".to_string(), 0, 3)];
        for i in 1..self.n {
            let mut r = 3 + 15 * (i - 1);
            out.push((format!("dyn_{i}"), r, 3));
            r += 3;
            for name in ["x_hi", "x_lo", "u_hi", "u_lo"] {
                out.push((format!("{name}_{i}"), r, 3));
                r += 3;
            }
        }
        out
    }

    fn eval_f_g(&mut self, v: &[f64], g: &mut [f64]) -> Result<f64> {
        self.check_v(v)?;
        check_len("g", g.len(), self.n_g)?;
        if !self.cached(v, Level::Values) {
            self.level = Level::None;
            self.forward(v, false)?;
            self.cache_v.copy_from_slice(v);
            self.level = Level::Values;
        }
        g.copy_from_slice(&self.g_val);
        Ok(self.f_val)
    }

    fn eval_grad_jac(&mut self, v: &[f64], grad: &mut [f64], jac: &mut [f64]) -> Result<()> {
        self.check_v(v)?;
        check_len("grad", grad.len(), self.n_v)?;
        check_len("jac", jac.len(), self.jac_sp.nnz())?;
        self.ensure_derivs(v)?;
        grad.copy_from_slice(&self.grad_val);
        jac.copy_from_slice(&self.jac_val);
        Ok(())
    }

    fn eval_hess(&mut self, v: &[f64], sigma: f64, lambda: &[f64], hess: &mut [f64]) -> Result<()> {
        self.check_v(v)?;
        self.check_multipliers(sigma, lambda)?;
        check_len("hess", hess.len(), self.hess_sp.nnz())?;
        // The Hessian needs only the model inputs of v, not its Jacobians.
        if !self.cached(v, Level::Values) {
            self.level = Level::None;
            self.forward(v, false)?;
            self.cache_v.copy_from_slice(v);
            self.level = Level::Values;
        }
        self.second_order(sigma, lambda)?;
        self.gather_hess(hess);
        Ok(())
    }

    fn eval_all(
        &mut self,
        v: &[f64],
        sigma: f64,
        lambda: &[f64],
        out: &mut Evaluation,
    ) -> Result<()> {
        self.check_v(v)?;
        self.check_multipliers(sigma, lambda)?;
        check_len("out.g", out.g.len(), self.n_g)?;
        check_len("out.grad", out.grad.len(), self.n_v)?;
        check_len("out.jac", out.jac.len(), self.jac_sp.nnz())?;
        check_len("out.hess", out.hess.len(), self.hess_sp.nnz())?;
        self.ensure_derivs(v)?;
        self.second_order(sigma, lambda)?;
        out.f = self.f_val;
        out.g.copy_from_slice(&self.g_val);
        out.grad.copy_from_slice(&self.grad_val);
        out.jac.copy_from_slice(&self.jac_val);
        self.gather_hess(&mut out.hess);
        Ok(())
    }
}
