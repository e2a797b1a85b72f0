//! The activation functions of the MLP layers, their first and second derivatives, and the
//! per-layer loops over a whole column-major layer (one loop per activation, so that each is
//! a straight-line body LLVM vectorizes).

use std::fmt;
use std::str::FromStr;

use crate::vmath;
use crate::{Error, Result};

/// Elementwise activation function, applied after an affine layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Activation {
    /// σ(z) = z.
    Identity,
    /// σ(z) = max(z, 0); σ'(0) = 0 as in torch.
    Relu,
    /// σ(z) = tanh z.
    Tanh,
    /// σ(z) = ln(1 + e^z) (torch's `Softplus(beta=1)` without its linear cut-off above 20,
    /// which differs by at most 2.1e-9).
    Softplus,
    /// σ(z) = z / (1 + e^{-z}) (SiLU, swish).
    Silu,
}

impl Activation {
    /// All activations, in declaration order.
    pub const ALL: [Activation; 5] = [
        Activation::Identity,
        Activation::Relu,
        Activation::Tanh,
        Activation::Softplus,
        Activation::Silu,
    ];

    /// The lowercase name: `"identity"`, `"relu"`, `"tanh"`, `"softplus"`, `"silu"`.
    pub fn as_str(self) -> &'static str {
        match self {
            Activation::Identity => "identity",
            Activation::Relu => "relu",
            Activation::Tanh => "tanh",
            Activation::Softplus => "softplus",
            Activation::Silu => "silu",
        }
    }

    /// Whether σ'' is not identically zero (Identity and ReLU have no curvature).
    pub fn has_curvature(self) -> bool {
        !matches!(self, Activation::Identity | Activation::Relu)
    }

    /// σ(z).
    pub fn value(self, z: f64) -> f64 {
        self.eval0::<false>(z)
    }

    /// σ'(z).
    pub fn derivative(self, z: f64) -> f64 {
        self.eval1::<false>(z).1
    }

    /// σ''(z).
    pub fn second_derivative(self, z: f64) -> f64 {
        self.eval2::<false>(z).2
    }

    #[inline(always)]
    fn eval0<const F: bool>(self, z: f64) -> f64 {
        match self {
            Activation::Identity => z,
            Activation::Relu => relu(z),
            Activation::Tanh => vmath::tanh::<F>(z),
            Activation::Softplus => vmath::softplus::<F>(z),
            Activation::Silu => z * vmath::sigmoid_pair::<F>(z).0,
        }
    }

    #[inline(always)]
    fn eval1<const F: bool>(self, z: f64) -> (f64, f64) {
        match self {
            Activation::Identity => (z, 1.0),
            Activation::Relu => (relu(z), step(z)),
            Activation::Tanh => {
                let t = vmath::tanh::<F>(z);
                (t, 1.0 - t * t)
            }
            Activation::Softplus => {
                let (v, s, _) = vmath::softplus_sigmoid::<F>(z);
                (v, s)
            }
            Activation::Silu => {
                let (s, c) = vmath::sigmoid_pair::<F>(z);
                (z * s, s * (1.0 + z * c))
            }
        }
    }

    #[inline(always)]
    fn eval2<const F: bool>(self, z: f64) -> (f64, f64, f64) {
        match self {
            Activation::Identity => (z, 1.0, 0.0),
            Activation::Relu => (relu(z), step(z), 0.0),
            Activation::Tanh => {
                let t = vmath::tanh::<F>(z);
                let d = 1.0 - t * t;
                (t, d, -2.0 * t * d)
            }
            Activation::Softplus => {
                let (v, s, c) = vmath::softplus_sigmoid::<F>(z);
                (v, s, s * c)
            }
            Activation::Silu => {
                let (s, c) = vmath::sigmoid_pair::<F>(z);
                (z * s, s * (1.0 + z * c), s * c * (2.0 + z * (c - s)))
            }
        }
    }
}

#[inline(always)]
fn relu(z: f64) -> f64 {
    if z > 0.0 {
        z
    } else {
        0.0
    }
}

#[inline(always)]
fn step(z: f64) -> f64 {
    if z > 0.0 {
        1.0
    } else {
        0.0
    }
}

impl FromStr for Activation {
    type Err = Error;

    /// Parses the lowercase name (see [`Activation::as_str`]).
    ///
    /// # Errors
    /// [`Error::InvalidArgument`] for an unknown name.
    fn from_str(s: &str) -> Result<Self> {
        Activation::ALL
            .into_iter()
            .find(|a| a.as_str() == s)
            .ok_or_else(|| {
                Error::InvalidArgument(format!(
                    "unknown activation {s:?}; expected one of identity, relu, tanh, softplus, silu"
                ))
            })
    }
}

impl fmt::Display for Activation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

#[inline(always)]
pub(super) fn act_slice0<const F: bool>(act: Activation, za: &mut [f64]) {
    // One loop per activation so that each is a straight-line vectorizable body.
    macro_rules! run {
        ($a:expr) => {
            for v in za.iter_mut() {
                *v = $a.eval0::<F>(*v);
            }
        };
    }
    match act {
        Activation::Identity => {}
        Activation::Relu => run!(Activation::Relu),
        Activation::Tanh => run!(Activation::Tanh),
        Activation::Softplus => run!(Activation::Softplus),
        Activation::Silu => run!(Activation::Silu),
    }
}

#[inline(always)]
pub(super) fn act_slice1<const F: bool>(act: Activation, za: &mut [f64], d1: &mut [f64]) {
    macro_rules! run {
        ($a:expr) => {
            for (v, g) in za.iter_mut().zip(d1.iter_mut()) {
                (*v, *g) = $a.eval1::<F>(*v);
            }
        };
    }
    match act {
        Activation::Identity => d1.fill(1.0),
        Activation::Relu => run!(Activation::Relu),
        Activation::Tanh => run!(Activation::Tanh),
        Activation::Softplus => run!(Activation::Softplus),
        Activation::Silu => run!(Activation::Silu),
    }
}

#[inline(always)]
pub(super) fn act_slice2<const F: bool>(
    act: Activation,
    za: &mut [f64],
    d1: &mut [f64],
    d2: &mut [f64],
) {
    macro_rules! run {
        ($a:expr) => {
            for ((v, g), h) in za.iter_mut().zip(d1.iter_mut()).zip(d2.iter_mut()) {
                (*v, *g, *h) = $a.eval2::<F>(*v);
            }
        };
    }
    match act {
        Activation::Identity => {
            d1.fill(1.0);
            d2.fill(0.0);
        }
        Activation::Relu => run!(Activation::Relu),
        Activation::Tanh => run!(Activation::Tanh),
        Activation::Softplus => run!(Activation::Softplus),
        Activation::Silu => run!(Activation::Silu),
    }
}
