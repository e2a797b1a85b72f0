//! Numerics of GEM-SMPC, free of Python.
//!
//! - [`engine`]: the virtual HCCI engine (the plant and the data source).
//! - [`mlp`]: batched multilayer perceptrons with analytic first and second derivatives.
//! - [`pce`]: Hermite polynomial chaos: multi-indices, basis, ridge projection.
//! - [`model`]: the batched twice-differentiable map the OCP consumes ([`model::BatchModel`]).
//! - [`policy`]: a learned approximate policy (ensemble MLP, saturated output, guard).
//! - [`ocp`]: the NLPs of the four controllers with exact first and second derivatives.
//! - [`simd`]: the instruction-set level of the run-time dispatched kernels (`GEMSMPC_SIMD`).
//!
//! Every fallible function returns [`Result`]; nothing here panics on bad input.

pub mod engine;
pub mod error;
pub mod mlp;
pub mod model;
pub mod ocp;
pub mod pce;
pub mod policy;
pub mod simd;
mod vmath;

pub use error::{Error, Result};
