//! The interface between learned models and the OCP: a batched, twice-differentiable map.

use crate::Result;

/// A batched vector map y = m(x), R^n_in → R^n_out, with analytic first and second
/// derivatives. Arrays are row-major and flat.
///
/// Implemented by [`crate::mlp::Mlp`]; tests implement it with closed-form maps.
pub trait BatchModel: Send + Sync {
    /// Input dimension n_in.
    fn n_in(&self) -> usize;
    /// Output dimension n_out.
    fn n_out(&self) -> usize;
    /// Outputs for `n` inputs: `x` is (n, n_in), `y` is (n, n_out).
    ///
    /// # Errors
    /// [`crate::Error::Shape`] if a slice length does not match `n`.
    fn forward(&self, x: &[f64], n: usize, y: &mut [f64]) -> Result<()>;
    /// Outputs and input Jacobians: `jac` is (n, n_out, n_in), `jac[j, o, i] = ∂y_o/∂x_i` at x_j.
    ///
    /// # Errors
    /// [`crate::Error::Shape`] if a slice length does not match `n`.
    fn forward_jacobian(&self, x: &[f64], n: usize, y: &mut [f64], jac: &mut [f64]) -> Result<()>;
    /// Contracted second derivatives: `lambda` is (n, n_out), `hess` is (n, n_in, n_in) with
    /// `hess[j] = Σ_o lambda[j, o] ∇²y_o(x_j)` (symmetric, both triangles filled).
    ///
    /// # Errors
    /// [`crate::Error::Shape`] if a slice length does not match `n`.
    fn hessian_contracted(
        &self,
        x: &[f64],
        n: usize,
        lambda: &[f64],
        hess: &mut [f64],
    ) -> Result<()>;
}
