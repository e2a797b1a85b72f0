//! The evaluation machinery both NLPs share, written once: the per-point cache, the
//! assembly of sparse values from dense local blocks, the parameters of a solve and the
//! [`Nlp`] entry points (argument checks, then "evaluate up to the level this call needs").
//!
//! A problem implements [`Problem`] (its passes: values, first order, second order) and gets
//! [`Nlp`] from the blanket impl here. Why a cache: an IPOPT iteration asks for f, g, ∇f, J
//! and ∇²L at the same v in separate callbacks, and all of them share the model evaluations.

use super::{Bounds, Dims, Evaluation, Nlp, Slice, Sparsity};
use crate::error::check_finite;
use crate::{Error, Result};

/// How far the cached point has been evaluated; each level includes the ones below.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub(crate) enum Level {
    /// Nothing valid.
    None,
    /// f and g (and the model inputs and outputs behind them).
    Values,
    /// Also the model Jacobians behind them (what [`Problem::first_order`] needs).
    ValuesJac,
    /// Also ∇f and the Jacobian values.
    Derivs,
}

/// A sparse matrix filled from dense per-block buffers: a problem writes its derivatives
/// into [`Assembly::local`] with plain block indexing, and `values[k] = local[src[k]]` puts
/// them into the compressed-column order of [`Assembly::pattern`].
pub(crate) struct Assembly {
    /// The structural nonzeros.
    pub pattern: Sparsity,
    /// For each nonzero of `pattern`, its index in `local`.
    src: Vec<usize>,
    /// The dense local blocks, laid out by the problem.
    pub local: Vec<f64>,
}

impl Assembly {
    /// From `(row, col, index into local)` triplets; `local` gets `local_len` zeros.
    pub fn new(
        nrows: usize,
        ncols: usize,
        local_len: usize,
        triplets: Vec<(usize, usize, usize)>,
    ) -> Self {
        let (pattern, src) = Sparsity::from_triplets(nrows, ncols, triplets);
        Assembly {
            pattern,
            src,
            local: vec![0.0; local_len],
        }
    }

    /// `values` (nnz) in pattern order from the local blocks.
    fn gather(&self, values: &mut [f64]) {
        for (x, &s) in values.iter_mut().zip(&self.src) {
            *x = self.local[s];
        }
    }
}

/// The outputs of the last evaluation and the point they belong to.
pub(crate) struct EvalState {
    /// Objective value at the cached point.
    pub f: f64,
    /// Constraint values (n_cons).
    pub g: Vec<f64>,
    /// Objective gradient (n_vars).
    pub grad: Vec<f64>,
    /// The constraint Jacobian: pattern and local blocks.
    pub jac: Assembly,
    /// The Lagrangian Hessian (lower triangle): pattern and local blocks.
    pub hess: Assembly,
    /// Jacobian values in pattern order, gathered once per point.
    jac_values: Vec<f64>,
    /// The cached point (n_vars).
    v: Vec<f64>,
    /// How far `v` has been evaluated.
    level: Level,
}

impl EvalState {
    /// Zeroed outputs for `n_vars` variables, `n_cons` constraints and the given patterns.
    pub fn new(n_vars: usize, n_cons: usize, jac: Assembly, hess: Assembly) -> Self {
        EvalState {
            f: 0.0,
            g: vec![0.0; n_cons],
            grad: vec![0.0; n_vars],
            jac_values: vec![0.0; jac.pattern.nnz()],
            jac,
            hess,
            v: vec![0.0; n_vars],
            level: Level::None,
        }
    }

    /// Forgets the cached point (after a change of parameters).
    pub fn invalidate(&mut self) {
        self.level = Level::None;
    }

    fn n_vars(&self) -> usize {
        self.grad.len()
    }

    fn n_cons(&self) -> usize {
        self.g.len()
    }

    pub(crate) fn holds(&self, v: &[f64], level: Level) -> bool {
        self.level >= level && self.v == v
    }
}

/// The parameters of one solve (normalised): measured state x₀ (n_x), reference x_ref (n_x)
/// and trim input u_trim (n_u).
#[derive(Clone, Debug, Default, PartialEq)]
pub(crate) struct Parameters {
    /// Measured state x₀.
    pub x0: Vec<f64>,
    /// Reference state x_ref.
    pub x_ref: Vec<f64>,
    /// Trim input u_trim.
    pub u_trim: Vec<f64>,
}

impl Parameters {
    /// Zeros of the sizes of `dims`.
    pub fn zeros(dims: &Dims) -> Self {
        Parameters {
            x0: vec![0.0; dims.nx()],
            x_ref: vec![0.0; dims.nx()],
            u_trim: vec![0.0; dims.nu()],
        }
    }

    /// Checked parameters (finite, n_x, n_x and n_u values).
    ///
    /// # Errors
    /// Shape or non-finite errors naming the argument and the dimension.
    pub fn new(dims: &Dims, x0: &[f64], x_ref: &[f64], u_trim: &[f64]) -> Result<Self> {
        let (nx, nu) = (dims.nx(), dims.nu());
        for (what, x, n, sym) in [
            ("x0", x0, nx, "n_x"),
            ("x_ref", x_ref, nx, "n_x"),
            ("u_trim", u_trim, nu, "n_u"),
        ] {
            Dims::check_len(what, x.len(), n, sym)?;
            check_finite(what, x)?;
        }
        Ok(Parameters {
            x0: x0.to_vec(),
            x_ref: x_ref.to_vec(),
            u_trim: u_trim.to_vec(),
        })
    }
}

/// The passes of one NLP; [`Nlp`] follows from the blanket impl below.
pub(crate) trait Problem: Send {
    /// What [`Nlp::eval_hess`] needs cached before [`Problem::second_order`].
    const HESSIAN_NEEDS: Level;
    /// The shared evaluation state.
    fn state(&self) -> &EvalState;
    /// The shared evaluation state, mutably.
    fn state_mut(&mut self) -> &mut EvalState;
    /// Variable and constraint bounds.
    fn nlp_bounds(&self) -> Bounds;
    /// Named slices of v.
    fn variables(&self) -> Vec<Slice>;
    /// Named slices of g.
    fn constraints(&self) -> Vec<Slice>;
    /// f and g at v into the state (and the model Jacobians if `with_jac`).
    ///
    /// # Errors
    /// Model errors, non-finite model outputs.
    fn values(&mut self, v: &[f64], with_jac: bool) -> Result<()>;
    /// ∇f and the Jacobian's local blocks at v (after `values(v, true)`).
    ///
    /// # Errors
    /// A failed pass on a helper thread (a panic there comes back as an error).
    fn first_order(&mut self, v: &[f64]) -> Result<()>;
    /// The Hessian's local blocks at v (after what [`Problem::HESSIAN_NEEDS`] names).
    ///
    /// # Errors
    /// Model errors.
    fn second_order(&mut self, v: &[f64], sigma: f64, lambda: &[f64]) -> Result<()>;
}

/// Evaluates `p` at v up to `level` unless the cache holds it already (v is not checked).
///
/// # Errors
/// As the passes; the cache is left invalid on an error.
pub(crate) fn ensure<P: Problem>(p: &mut P, v: &[f64], level: Level) -> Result<()> {
    if p.state().holds(v, level) {
        return Ok(());
    }
    // What the cache holds at this very v already (its values with their Jacobians, say).
    let have = if p.state().v == v {
        p.state().level
    } else {
        Level::None
    };
    p.state_mut().level = Level::None;
    let reached = match level {
        Level::None => return Ok(()),
        Level::Values => {
            p.values(v, false)?;
            Level::Values
        }
        // `Nlp::eval_f_g_ahead`: the values with the model Jacobians, so that the derivatives
        // at this v then need only the first-order pass, not a second values pass (the
        // values are the same bits either way: tested)
        Level::ValuesJac => {
            p.values(v, true)?;
            Level::ValuesJac
        }
        Level::Derivs => {
            if have < Level::ValuesJac {
                p.values(v, true)?;
            }
            p.first_order(v)?;
            let s = p.state_mut();
            s.jac.gather(&mut s.jac_values);
            Level::Derivs
        }
    };
    let s = p.state_mut();
    s.v.copy_from_slice(v);
    s.level = reached;
    Ok(())
}

/// Checks that v has the problem's length and is finite.
///
/// # Errors
/// Shape or non-finite errors.
pub(crate) fn check_v<P: Problem>(p: &P, v: &[f64]) -> Result<()> {
    check_len("v", v.len(), p.state().n_vars())?;
    check_finite("v", v)
}

fn check_multipliers<P: Problem>(p: &P, sigma: f64, lambda: &[f64]) -> Result<()> {
    check_len("lambda", lambda.len(), p.state().n_cons())?;
    check_finite("lambda", lambda)?;
    check_finite("sigma", &[sigma])
}

/// A length check with a numpy-style shape in the message.
pub(crate) fn check_len(what: &str, got: usize, expected: usize) -> Result<()> {
    if got == expected {
        Ok(())
    } else {
        Err(Error::shape(
            what,
            format!("({expected},)"),
            format!("({got},)"),
        ))
    }
}

/// f (returned) and g (into `g`) at v, evaluated up to `level` (`Values` or `ValuesJac`).
fn f_g_at<P: Problem>(p: &mut P, v: &[f64], g: &mut [f64], level: Level) -> Result<f64> {
    check_v(p, v)?;
    check_len("g", g.len(), p.state().n_cons())?;
    ensure(p, v, level)?;
    g.copy_from_slice(&p.state().g);
    Ok(p.state().f)
}

impl<P: Problem> Nlp for P {
    fn n_vars(&self) -> usize {
        self.state().n_vars()
    }

    fn n_cons(&self) -> usize {
        self.state().n_cons()
    }

    fn bounds(&self) -> Bounds {
        self.nlp_bounds()
    }

    fn jac_sparsity(&self) -> &Sparsity {
        &self.state().jac.pattern
    }

    fn hess_sparsity(&self) -> &Sparsity {
        &self.state().hess.pattern
    }

    fn var_layout(&self) -> Vec<Slice> {
        self.variables()
    }

    fn con_layout(&self) -> Vec<Slice> {
        self.constraints()
    }

    fn eval_f_g(&mut self, v: &[f64], g: &mut [f64]) -> Result<f64> {
        f_g_at(self, v, g, Level::Values)
    }

    fn eval_f_g_ahead(&mut self, v: &[f64], g: &mut [f64]) -> Result<f64> {
        f_g_at(self, v, g, Level::ValuesJac)
    }

    fn eval_grad_jac(&mut self, v: &[f64], grad: &mut [f64], jac: &mut [f64]) -> Result<()> {
        check_v(self, v)?;
        check_len("grad", grad.len(), self.n_vars())?;
        check_len("jac", jac.len(), self.jac_sparsity().nnz())?;
        ensure(self, v, Level::Derivs)?;
        grad.copy_from_slice(&self.state().grad);
        jac.copy_from_slice(&self.state().jac_values);
        Ok(())
    }

    fn eval_hess(&mut self, v: &[f64], sigma: f64, lambda: &[f64], hess: &mut [f64]) -> Result<()> {
        check_v(self, v)?;
        check_multipliers(self, sigma, lambda)?;
        check_len("hess", hess.len(), self.hess_sparsity().nnz())?;
        ensure(self, v, P::HESSIAN_NEEDS)?;
        self.second_order(v, sigma, lambda)?;
        self.state().hess.gather(hess);
        Ok(())
    }

    fn eval_all(
        &mut self,
        v: &[f64],
        sigma: f64,
        lambda: &[f64],
        out: &mut Evaluation,
    ) -> Result<()> {
        check_v(self, v)?;
        check_multipliers(self, sigma, lambda)?;
        check_len("out.g", out.g.len(), self.n_cons())?;
        check_len("out.grad", out.grad.len(), self.n_vars())?;
        check_len("out.jac", out.jac.len(), self.jac_sparsity().nnz())?;
        check_len("out.hess", out.hess.len(), self.hess_sparsity().nnz())?;
        ensure(self, v, Level::Derivs)?;
        self.second_order(v, sigma, lambda)?;
        let s = self.state();
        out.f = s.f;
        out.g.copy_from_slice(&s.g);
        out.grad.copy_from_slice(&s.grad);
        out.jac.copy_from_slice(&s.jac_values);
        s.hess.gather(&mut out.hess);
        Ok(())
    }
}
