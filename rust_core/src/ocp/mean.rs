//! Nominal NMPC and Gaussian SMPC: the mean-only multiple-shooting NLP (layout in [`super`]).

use std::sync::Arc;

use super::eval::{Assembly, EvalState, Level, Parameters, Problem};
use super::linalg::quad;
use super::{
    base_bounds, box_layout, check_common, check_prediction_model, identity, set_box_rows,
    set_equalities, Bounds, Boxes, Dims, Slice, DEFAULT_Q, DEFAULT_R, DEFAULT_RHO,
};
use crate::error::check_finite;
use crate::model::BatchModel;
use crate::{Error, Result};

/// Settings of a [`MeanOcp`]. Matrices are row-major and symmetric: Q, Q_T n_x × n_x, R
/// n_u × n_u.
#[derive(Clone, Debug, PartialEq)]
pub struct MeanOcpConfig {
    /// The plant's dimensions (states, inputs, residual states).
    pub dims: Dims,
    /// Horizon N ≥ 1.
    pub horizon: usize,
    /// Box constraints (normalised).
    pub boxes: Boxes,
    /// Exact-penalty weight ρ of the slacks.
    pub rho: f64,
    /// State weight Q (n_x × n_x).
    pub q: Vec<f64>,
    /// Input weight R (n_u × n_u).
    pub r: Vec<f64>,
    /// Terminal weight Q_T (n_x × n_x).
    pub q_t: Vec<f64>,
    /// Constant a of the linear residual mean on the residual states (n_r; zeros for NMPC).
    pub residual_a: Vec<f64>,
    /// Slope B of the residual mean on the residual states, n_r × n_r row-major (zeros for
    /// NMPC).
    pub residual_b: Vec<f64>,
}

impl MeanOcpConfig {
    /// The paper's settings for the engine ([`Dims::engine`]): ρ = 1e3, Q = Q_T =
    /// diag(10, 10, 0.1), R = diag(0.2, 1, 0.5), zero residual.
    pub fn new(horizon: usize, boxes: Boxes) -> Self {
        let mut cfg = Self::with_dims(Dims::engine(), horizon, boxes);
        cfg.q = DEFAULT_Q.to_vec();
        cfg.r = DEFAULT_R.to_vec();
        cfg.q_t = DEFAULT_Q.to_vec();
        cfg
    }

    /// Settings for any dimensions: ρ = 1e3, Q = Q_T = I, R = I, zero residual.
    pub fn with_dims(dims: Dims, horizon: usize, boxes: Boxes) -> Self {
        let (nx, nu, nr) = (dims.nx(), dims.nu(), dims.nr());
        MeanOcpConfig {
            dims,
            horizon,
            boxes,
            rho: DEFAULT_RHO,
            q: identity(nx),
            r: identity(nu),
            q_t: identity(nx),
            residual_a: vec![0.0; nr],
            residual_b: vec![0.0; nr * nr],
        }
    }

    fn validate(&self) -> Result<()> {
        if self.horizon == 0 {
            return Err(Error::InvalidArgument("horizon must be >= 1".into()));
        }
        let d = &self.dims;
        check_common(d, &self.boxes, self.rho, &self.q, &self.r, &self.q_t)?;
        check_residual(d, &self.residual_a, &self.residual_b)
    }
}

/// The residual mean's a (n_r) and B (n_r × n_r): sizes and finiteness.
fn check_residual(dims: &Dims, a: &[f64], b: &[f64]) -> Result<()> {
    Dims::check_len("residual_a", a.len(), dims.nr(), "n_r")?;
    Dims::check_square("residual_b", b.len(), dims.nr(), "n_r")?;
    check_finite("residual_a", a)?;
    check_finite("residual_b", b)
}

/// The mean-only NLP of NMPC and Gaussian SMPC. See the [module docs](super).
pub struct MeanOcp {
    cfg: MeanOcpConfig,
    fhat: Arc<dyn BatchModel>,
    /// Horizon N (= `cfg.horizon`, kept for the index formulas).
    n: usize,
    /// Where everything sits (from the dimensions).
    lay: MeanLayout,
    params: Parameters,
    /// (N−1) × box rows: per step [x_hi (n_x), x_lo (n_x), u_hi (n_u), u_lo (n_u)].
    backoffs: Vec<f64>,
    /// Model inputs `[x_i, u_i]` of steps i = 0..N−1, (N, n_x + n_u) row-major.
    xin: Vec<f64>,
    /// Predictions `F(x_i, u_i)`, (N, n_x).
    fy: Vec<f64>,
    /// Model Jacobians (N, n_x, n_x + n_u): of f̂ after `values`, of F (with the residual
    /// slope) after `first_order`.
    fj: Vec<f64>,
    /// Per-step multipliers of the dynamics rows (negated: they enter as −F), (N, n_x).
    lam: Vec<f64>,
    /// Contracted model Hessians, (N, n_x + n_u, n_x + n_u).
    hf: Vec<f64>,
    out: EvalState,
}

/// The index arithmetic of the mean NLP. Local Jacobian buffers: group 0 is
/// n_x × (n_u + n_x) (u₀, x₁); group i ≥ 1 is (3 n_x + 2 n_u) × (2 n_x + n_u + n_s)
/// (rows: dynamics, boxes; columns: x_i, u_i, x_{i+1}, s). Local Hessian buffers: u₀
/// n_u × n_u, (x_i, u_i) (n_x + n_u)², x_N n_x × n_x.
#[derive(Clone, Copy, Debug)]
struct MeanLayout {
    nx: usize,
    nu: usize,
    ns: usize,
}

impl MeanLayout {
    fn nxu(&self) -> usize {
        self.nx + self.nu
    }

    /// Size of the Jacobian group of step 0.
    fn g0(&self) -> usize {
        self.nx * self.nxu()
    }

    /// Rows of a group i ≥ 1.
    fn gi_rows(&self) -> usize {
        3 * self.nx + 2 * self.nu
    }

    /// Columns of a group i ≥ 1.
    fn gi_cols(&self) -> usize {
        2 * self.nx + self.nu + self.ns
    }

    /// Size of a group i ≥ 1.
    fn gi(&self) -> usize {
        self.gi_rows() * self.gi_cols()
    }

    /// Offset of x_i in v (i = 1..N); u_i follows it.
    fn x_off(&self, i: usize) -> usize {
        self.nu + self.nxu() * (i - 1)
    }

    /// First row of the constraints of step i: dynamics of step 0 at 0, then
    /// `3 n_x + 2 n_u` per step.
    fn step_row(&self, i: usize) -> usize {
        if i == 0 {
            0
        } else {
            self.nx + self.gi_rows() * (i - 1)
        }
    }

    /// Offset of the Hessian block (x_i, u_i) of step i ≥ 1 (and of x_N for i = N).
    fn hess_off(&self, i: usize) -> usize {
        self.nu * self.nu + self.nxu() * self.nxu() * (i - 1)
    }
}

// Defined on the layout and the dims (used by `new`, before the struct exists).
impl MeanOcp {
    /// Builds the NLP; `fhat`: R^{n_x + n_u} → R^{n_x}. Parameters start at zero, backoffs at
    /// zero.
    ///
    /// # Errors
    /// [`Error::Shape`] on a model of the wrong dimensions or settings of the wrong sizes,
    /// [`Error::InvalidArgument`] on invalid settings.
    pub fn new(cfg: MeanOcpConfig, fhat: Arc<dyn BatchModel>) -> Result<Self> {
        cfg.validate()?;
        check_prediction_model(&cfg.dims, &*fhat)?;
        let d = &cfg.dims;
        let lay = MeanLayout {
            nx: d.nx(),
            nu: d.nu(),
            ns: d.ns(),
        };
        let (nx, nxu) = (lay.nx, lay.nxu());
        let n = cfg.horizon;
        let n_v = lay.x_off(n) + nx + lay.ns;
        let n_g = nx + lay.gi_rows() * (n - 1);
        let (jac, hess) = patterns(&lay, n, n_v, n_g);
        Ok(MeanOcp {
            n,
            lay,
            params: Parameters::zeros(d),
            backoffs: vec![0.0; d.box_rows() * (n - 1)],
            xin: vec![0.0; nxu * n],
            fy: vec![0.0; nx * n],
            fj: vec![0.0; nx * nxu * n],
            lam: vec![0.0; nx * n],
            hf: vec![0.0; nxu * nxu * n],
            out: EvalState::new(n_v, n_g, jac, hess),
            cfg,
            fhat,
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

    /// The dimensions.
    pub fn dims(&self) -> &Dims {
        &self.cfg.dims
    }

    /// Sets x₀, x_ref (n_x each), u_trim (n_u) and the backoffs, (N−1) × (2 n_x + 2 n_u)
    /// row-major: row i−1 holds the backoffs of step i in constraint order [x_hi (n_x),
    /// x_lo (n_x), u_hi (n_u), u_lo (n_u)] (each is added to its constraint row; zeros for
    /// NMPC, κ·σ for the Gaussian SMPC).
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
        let params = Parameters::new(&self.cfg.dims, x0, x_ref, u_trim)?;
        let rows = self.cfg.dims.box_rows();
        if backoffs.len() != rows * (self.n - 1) {
            return Err(Error::shape(
                "backoffs",
                format!("({}, {rows}) = (N - 1, 2 n_x + 2 n_u)", self.n - 1),
                format!("{} values", backoffs.len()),
            ));
        }
        check_finite("backoffs", backoffs)?;
        self.params = params;
        self.backoffs.copy_from_slice(backoffs);
        self.out.invalidate();
        Ok(())
    }

    /// Replaces the linear residual mean `a + B x_res` (a: n_r, B: n_r × n_r row-major).
    ///
    /// # Errors
    /// Shape or non-finite values.
    pub fn set_residual(&mut self, a: &[f64], b: &[f64]) -> Result<()> {
        check_residual(&self.cfg.dims, a, b)?;
        self.cfg.residual_a = a.to_vec();
        self.cfg.residual_b = b.to_vec();
        self.out.invalidate();
        Ok(())
    }

    /// Current parameters (x₀, x_ref, u_trim, backoffs).
    pub fn parameters(&self) -> (&[f64], &[f64], &[f64], &[f64]) {
        let p = &self.params;
        (&p.x0, &p.x_ref, &p.u_trim, &self.backoffs)
    }

    /// Offset of the slacks in v.
    fn slack_off(&self) -> usize {
        self.lay.x_off(self.n) + self.lay.nx
    }
}

/// The Jacobian and Hessian patterns of horizon `n` (layout in [`MeanLayout`]).
fn patterns(lay: &MeanLayout, n: usize, n_v: usize, n_g: usize) -> (Assembly, Assembly) {
    let (nx, nu, ns, nxu) = (lay.nx, lay.nu, lay.ns, lay.nxu());
    let sl = n_v - ns;
    let mut trip = Vec::new();
    // Group 0: dyn_0 on (u₀, x₁).
    for a in 0..nx {
        for k in 0..nu {
            trip.push((a, k, nxu * a + k));
        }
        trip.push((a, nu + a, nxu * a + nu + a));
    }
    let (g0, gi, ncl) = (lay.g0(), lay.gi(), lay.gi_cols());
    let nvar = 2 * nx + nu;
    for i in 1..n {
        let r0 = lay.step_row(i);
        let xo = lay.x_off(i);
        let base = g0 + gi * (i - 1);
        let gcol = |lc: usize| if lc < nvar { xo + lc } else { sl + lc - nvar };
        let mut push = |lr: usize, lc: usize| trip.push((r0 + lr, gcol(lc), base + ncl * lr + lc));
        for a in 0..nx {
            for k in 0..nxu {
                push(a, k);
            }
            push(a, nxu + a);
        }
        for side in 0..2 {
            for r in 0..nx {
                push(nx + nx * side + r, r);
                push(nx + nx * side + r, nvar + r);
            }
            for r in 0..nu {
                push(3 * nx + nu * side + r, nx + r);
                push(3 * nx + nu * side + r, nvar + nx + r);
            }
        }
    }
    let jac = Assembly::new(n_g, n_v, g0 + gi * (n - 1), trip);

    let mut trip = Vec::new();
    for r in 0..nu {
        for c in 0..=r {
            trip.push((r, c, nu * r + c));
        }
    }
    for i in 1..n {
        let xo = lay.x_off(i);
        let base = lay.hess_off(i);
        for r in 0..nxu {
            for c in 0..=r {
                trip.push((xo + r, xo + c, base + nxu * r + c));
            }
        }
    }
    let xn = lay.x_off(n);
    let base = lay.hess_off(n);
    for r in 0..nx {
        for c in 0..=r {
            trip.push((xn + r, xn + c, base + nx * r + c));
        }
    }
    let hess = Assembly::new(n_v, n_v, base + nx * nx, trip);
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
        let (d, boxes, nx) = (&self.cfg.dims, &self.cfg.boxes, self.lay.nx);
        let mut b = base_bounds(d, self.out.grad.len(), self.out.g.len(), boxes);
        set_equalities(&mut b, 0, nx);
        for i in 1..self.n {
            let r0 = self.lay.step_row(i);
            set_equalities(&mut b, r0, nx);
            set_box_rows(d, &mut b, r0 + nx, boxes);
        }
        b
    }

    fn variables(&self) -> Vec<Slice> {
        let (nx, nu) = (self.lay.nx, self.lay.nu);
        let mut out = vec![("u_0".to_string(), 0, nu)];
        for i in 1..self.n {
            let xo = self.lay.x_off(i);
            out.push((format!("x_{i}"), xo, nx));
            out.push((format!("u_{i}"), xo + nx, nu));
        }
        out.push((format!("x_{}", self.n), self.lay.x_off(self.n), nx));
        out.push(("s".to_string(), self.slack_off(), self.lay.ns));
        out
    }

    fn constraints(&self) -> Vec<Slice> {
        let nx = self.lay.nx;
        let mut out = vec![("dyn_0".to_string(), 0, nx)];
        for i in 1..self.n {
            let r = self.lay.step_row(i);
            out.push((format!("dyn_{i}"), r, nx));
            box_layout(&self.cfg.dims, &mut out, i, r + nx);
        }
        out
    }

    fn values(&mut self, v: &[f64], with_jac: bool) -> Result<()> {
        let n = self.n;
        let lay = self.lay;
        let (nx, nu, nxu) = (lay.nx, lay.nu, lay.nxu());
        let p = &self.params;
        for i in 0..n {
            let (x, u) = if i == 0 {
                (&p.x0[..], &v[0..nu])
            } else {
                let xo = lay.x_off(i);
                (&v[xo..xo + nx], &v[xo + nx..xo + nxu])
            };
            self.xin[nxu * i..nxu * i + nx].copy_from_slice(x);
            self.xin[nxu * i + nx..nxu * (i + 1)].copy_from_slice(u);
        }
        if with_jac {
            self.fhat
                .forward_jacobian(&self.xin, n, &mut self.fy, &mut self.fj)?;
        } else {
            self.fhat.forward(&self.xin, n, &mut self.fy)?;
        }
        // F = f̂ + E_res (a + B x_res), each residual row summed as a + Σ_l B_kl x_l.
        let (ra, rb) = (&self.cfg.residual_a, &self.cfg.residual_b);
        let res = self.cfg.dims.residual();
        let nr = res.len();
        for i in 0..n {
            let x = &self.xin[nxu * i..nxu * i + nx];
            for (k, &rk) in res.iter().enumerate() {
                let mut t = ra[k];
                for (l, &rl) in res.iter().enumerate() {
                    t += rb[nr * k + l] * x[rl];
                }
                self.fy[nx * i + rk] += t;
            }
        }
        check_finite("predicted states", &self.fy)?;
        let sl = self.slack_off();
        let s = &v[sl..sl + lay.ns];
        let g = &mut self.out.g;
        let mut f = quad(&self.cfg.q, &p.x0, &p.x_ref, None);
        let br = self.cfg.dims.box_rows();
        for i in 0..n {
            let xn = &v[lay.x_off(i + 1)..lay.x_off(i + 1) + nx];
            let r0 = lay.step_row(i);
            for a in 0..nx {
                g[r0 + a] = xn[a] - self.fy[nx * i + a];
            }
            let u = &self.xin[nxu * i + nx..nxu * (i + 1)];
            f += quad(&self.cfg.r, u, &p.u_trim, None);
            if i > 0 {
                let x = &self.xin[nxu * i..nxu * i + nx];
                f += quad(&self.cfg.q, x, &p.x_ref, None);
                let bo = &self.backoffs[br * (i - 1)..br * i];
                for r in 0..nx {
                    g[r0 + nx + r] = x[r] + bo[r] - s[r];
                    g[r0 + 2 * nx + r] = -x[r] + bo[nx + r] - s[r];
                }
                for r in 0..nu {
                    g[r0 + 3 * nx + r] = u[r] + bo[2 * nx + r] - s[nx + r];
                    g[r0 + 3 * nx + nu + r] = -u[r] + bo[2 * nx + nu + r] - s[nx + r];
                }
            }
        }
        let xn = lay.x_off(n);
        f += quad(&self.cfg.q_t, &v[xn..xn + nx], &p.x_ref, None);
        f += self.cfg.rho * s.iter().sum::<f64>();
        self.out.f = f;
        Ok(())
    }

    fn first_order(&mut self, v: &[f64]) -> Result<()> {
        let n = self.n;
        let lay = self.lay;
        let (nx, nu, nxu, ncl) = (lay.nx, lay.nu, lay.nxu(), lay.gi_cols());
        let rb = &self.cfg.residual_b;
        let res = self.cfg.dims.residual();
        let nr = res.len();
        let p = &self.params;
        let sl = self.slack_off();
        let grad = &mut self.out.grad;
        let jloc = &mut self.out.jac.local;
        grad.fill(0.0);
        // ∂F/∂(x, u) with the residual slope on x_res.
        let fjn = nx * nxu;
        for i in 0..n {
            let jf = &mut self.fj[fjn * i..fjn * (i + 1)];
            for (k, &rk) in res.iter().enumerate() {
                for (l, &rl) in res.iter().enumerate() {
                    jf[nxu * rk + rl] += rb[nr * k + l];
                }
            }
        }
        quad(&self.cfg.r, &v[0..nu], &p.u_trim, Some(&mut grad[0..nu]));
        for a in 0..nx {
            for k in 0..nu {
                jloc[nxu * a + k] = -self.fj[nxu * a + nx + k];
            }
            jloc[nxu * a + nu + a] = 1.0;
        }
        let nvar = 2 * nx + nu;
        for i in 1..n {
            let xo = lay.x_off(i);
            let base = lay.g0() + lay.gi() * (i - 1);
            let loc = &mut jloc[base..base + lay.gi()];
            for a in 0..nx {
                for k in 0..nxu {
                    loc[ncl * a + k] = -self.fj[fjn * i + nxu * a + k];
                }
                loc[ncl * a + nxu + a] = 1.0;
            }
            for (side, sgn) in [(0usize, 1.0), (1, -1.0)] {
                for r in 0..nx {
                    loc[ncl * (nx + nx * side + r) + r] = sgn;
                    loc[ncl * (nx + nx * side + r) + nvar + r] = -1.0;
                }
                for r in 0..nu {
                    loc[ncl * (3 * nx + nu * side + r) + nx + r] = sgn;
                    loc[ncl * (3 * nx + nu * side + r) + nvar + nx + r] = -1.0;
                }
            }
            let (gx, gu) = grad[xo..xo + nxu].split_at_mut(nx);
            quad(&self.cfg.q, &v[xo..xo + nx], &p.x_ref, Some(gx));
            quad(&self.cfg.r, &v[xo + nx..xo + nxu], &p.u_trim, Some(gu));
        }
        let xn = lay.x_off(n);
        quad(
            &self.cfg.q_t,
            &v[xn..xn + nx],
            &p.x_ref,
            Some(&mut grad[xn..xn + nx]),
        );
        grad[sl..sl + lay.ns].fill(self.cfg.rho);
        Ok(())
    }

    fn second_order(&mut self, _v: &[f64], sigma: f64, lambda: &[f64]) -> Result<()> {
        let n = self.n;
        let lay = self.lay;
        let (nx, nu, nxu) = (lay.nx, lay.nu, lay.nxu());
        for i in 0..n {
            let r0 = lay.step_row(i);
            for a in 0..nx {
                self.lam[nx * i + a] = -lambda[r0 + a];
            }
        }
        self.fhat
            .hessian_contracted(&self.xin, n, &self.lam, &mut self.hf)?;
        let hloc = &mut self.out.hess.local;
        hloc.fill(0.0);
        let (q, r, qt) = (&self.cfg.q, &self.cfg.r, &self.cfg.q_t);
        for a in 0..nu {
            for b in 0..nu {
                hloc[nu * a + b] = self.hf[nxu * (nx + a) + nx + b] + 2.0 * sigma * r[nu * a + b];
            }
        }
        let hn = nxu * nxu;
        for i in 1..n {
            let o = lay.hess_off(i);
            let blk = &mut hloc[o..o + hn];
            blk.copy_from_slice(&self.hf[hn * i..hn * (i + 1)]);
            for a in 0..nx {
                for b in 0..nx {
                    blk[nxu * a + b] += 2.0 * sigma * q[nx * a + b];
                }
            }
            for a in 0..nu {
                for b in 0..nu {
                    blk[nxu * (nx + a) + nx + b] += 2.0 * sigma * r[nu * a + b];
                }
            }
        }
        let base = lay.hess_off(n);
        for k in 0..nx * nx {
            hloc[base + k] = 2.0 * sigma * qt[k];
        }
        Ok(())
    }
}
