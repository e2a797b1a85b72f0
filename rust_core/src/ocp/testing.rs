//! Test and bench support (not a stable API): a hand-coded tanh MLP implementing
//! [`BatchModel`], a seeded generator, random sample sets and points, and central finite
//! differences.

use std::sync::Arc;

use super::sample::{SampleOcp, SampleSet, SampleSets};
use super::{Boxes, Dims, Nlp};
use crate::error::check_rows;
use crate::mlp::{Activation, Mlp};
use crate::model::BatchModel;
use crate::Result;

/// SplitMix64 with Box–Muller normals: reproducible without dependencies.
#[derive(Clone, Debug)]
pub struct Rng(u64);

impl Rng {
    /// Seeded generator.
    pub fn new(seed: u64) -> Self {
        Rng(seed ^ 0x9E37_79B9_7F4A_7C15)
    }

    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform on (0, 1).
    pub fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    /// Standard normal.
    pub fn normal(&mut self) -> f64 {
        let (u1, u2) = (self.uniform(), self.uniform());
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }

    /// `n` standard normals times `scale`.
    pub fn normals(&mut self, n: usize, scale: f64) -> Vec<f64> {
        (0..n).map(|_| scale * self.normal()).collect()
    }
}

/// A dense MLP: tanh hidden layers, linear output, with hand-coded derivatives
/// (forward-mode input Jacobians; the contracted Hessian as
/// `Σ_l ∂z_lᵀ diag(ā_l ⊙ tanh''(z_l)) ∂z_l`, exact for this architecture).
#[derive(Clone, Debug)]
pub struct TanhMlp {
    sizes: Vec<usize>,
    /// Weights, (out, in) row-major per layer.
    w: Vec<Vec<f64>>,
    b: Vec<Vec<f64>>,
}

impl TanhMlp {
    /// Layer sizes `[n_in, hidden..., n_out]`, weights N(0, scale²/fan_in), biases N(0, 0.1²).
    pub fn random(sizes: &[usize], scale: f64, seed: u64) -> Self {
        let mut rng = Rng::new(seed);
        let mut w = Vec::new();
        let mut b = Vec::new();
        for l in 0..sizes.len() - 1 {
            let (i, o) = (sizes[l], sizes[l + 1]);
            w.push(rng.normals(i * o, scale / (i as f64).sqrt()));
            b.push(rng.normals(o, 0.1));
        }
        TanhMlp {
            sizes: sizes.to_vec(),
            w,
            b,
        }
    }

    /// Layer sizes.
    pub fn sizes(&self) -> &[usize] {
        &self.sizes
    }

    /// Weights (out, in) row-major and biases of layer l.
    pub fn layer(&self, l: usize) -> (&[f64], &[f64]) {
        (&self.w[l], &self.b[l])
    }

    fn nl(&self) -> usize {
        self.w.len()
    }

    /// Outputs (n, n_out) and, if given, Jacobians (n, n_out, n_in) of a batch.
    fn run(&self, x: &[f64], n: usize, y: &mut [f64], mut jac: Option<&mut [f64]>) -> Result<()> {
        let (ni, no) = (self.n_in(), self.n_out());
        check_rows("x", x.len(), n, ni)?;
        check_rows("y", y.len(), n, no)?;
        if let Some(j) = &jac {
            check_rows("jac", j.len(), n, no * ni)?;
        }
        let (mut a, mut j) = (Vec::new(), Vec::new());
        for s in 0..n {
            self.sample(
                &x[s * ni..(s + 1) * ni],
                &mut a,
                &mut j,
                &mut y[s * no..(s + 1) * no],
                jac.as_deref_mut()
                    .map(|jac| &mut jac[s * no * ni..(s + 1) * no * ni]),
            );
        }
        Ok(())
    }

    /// One sample: activations and ∂z/∂x of every hidden layer, output and its Jacobian.
    fn sample(
        &self,
        x: &[f64],
        acts: &mut Vec<Vec<f64>>,
        jz: &mut Vec<Vec<f64>>,
        y: &mut [f64],
        jac: Option<&mut [f64]>,
    ) {
        let n_in = self.sizes[0];
        acts.clear();
        jz.clear();
        let mut a = x.to_vec();
        let mut ja: Vec<f64> = (0..n_in * n_in)
            .map(|k| if k / n_in == k % n_in { 1.0 } else { 0.0 })
            .collect();
        for l in 0..self.nl() {
            let (i, o) = (self.sizes[l], self.sizes[l + 1]);
            let mut z = self.b[l].clone();
            let mut jzl = vec![0.0; o * n_in];
            for r in 0..o {
                for c in 0..i {
                    let wrc = self.w[l][r * i + c];
                    z[r] += wrc * a[c];
                    for k in 0..n_in {
                        jzl[r * n_in + k] += wrc * ja[c * n_in + k];
                    }
                }
            }
            if l + 1 == self.nl() {
                y.copy_from_slice(&z);
                if let Some(j) = jac {
                    j.copy_from_slice(&jzl);
                }
                return;
            }
            let an: Vec<f64> = z.iter().map(|v| v.tanh()).collect();
            ja = (0..o * n_in)
                .map(|k| (1.0 - an[k / n_in].powi(2)) * jzl[k])
                .collect();
            acts.push(an.clone());
            jz.push(jzl);
            a = an;
        }
    }
}

impl BatchModel for TanhMlp {
    fn n_in(&self) -> usize {
        self.sizes[0]
    }

    fn n_out(&self) -> usize {
        self.sizes[self.sizes.len() - 1]
    }

    fn forward(&self, x: &[f64], n: usize, y: &mut [f64]) -> Result<()> {
        self.run(x, n, y, None)
    }

    fn forward_jacobian(&self, x: &[f64], n: usize, y: &mut [f64], jac: &mut [f64]) -> Result<()> {
        self.run(x, n, y, Some(jac))
    }

    fn hessian_contracted(
        &self,
        x: &[f64],
        n: usize,
        lambda: &[f64],
        hess: &mut [f64],
    ) -> Result<()> {
        let (ni, no) = (self.n_in(), self.n_out());
        check_rows("x", x.len(), n, ni)?;
        check_rows("lambda", lambda.len(), n, no)?;
        check_rows("hess", hess.len(), n, ni * ni)?;
        let (mut acts, mut jz) = (Vec::new(), Vec::new());
        let mut y = vec![0.0; no];
        for s in 0..n {
            self.sample(&x[s * ni..(s + 1) * ni], &mut acts, &mut jz, &mut y, None);
            let h = &mut hess[s * ni * ni..(s + 1) * ni * ni];
            h.fill(0.0);
            // ā of the last hidden layer = W_Lᵀ λ.
            let last = self.nl() - 1;
            let lam = &lambda[s * no..(s + 1) * no];
            let wi = self.sizes[last];
            let mut abar = vec![0.0; wi];
            for r in 0..no {
                for c in 0..wi {
                    abar[c] += self.w[last][r * wi + c] * lam[r];
                }
            }
            for l in (0..last).rev() {
                let a = &acts[l];
                let o = self.sizes[l + 1];
                for r in 0..o {
                    let d2 = abar[r] * (-2.0 * a[r] * (1.0 - a[r] * a[r]));
                    let jr = &jz[l][r * ni..(r + 1) * ni];
                    for p in 0..ni {
                        for q in 0..ni {
                            h[p * ni + q] += d2 * jr[p] * jr[q];
                        }
                    }
                }
                let i = self.sizes[l];
                let mut prev = vec![0.0; i];
                for r in 0..o {
                    let zb = abar[r] * (1.0 - a[r] * a[r]);
                    for c in 0..i {
                        prev[c] += self.w[l][r * i + c] * zb;
                    }
                }
                abar = prev;
            }
        }
        Ok(())
    }
}

/// The boxes of the derivative tests: finite and infinite entries, loose enough that random
/// points are mostly inside.
pub fn test_boxes() -> Boxes {
    Boxes {
        x_lo: vec![-1.0, -1.5, f64::NEG_INFINITY],
        x_hi: vec![1.0, 1.5, 2.0],
        u_lo: vec![-2.0, -2.0, -2.0],
        u_hi: vec![2.0, 2.0, 2.0],
    }
}

/// Boxes in the manner of [`test_boxes`] for any dimensions: states within ±(1 + 0.5 r) with
/// the last lower bound infinite, inputs within ±2.
pub fn test_boxes_for(dims: &Dims) -> Boxes {
    let (nx, nu) = (dims.nx(), dims.nu());
    let mut x_lo: Vec<f64> = (0..nx).map(|r| -1.0 - 0.5 * r as f64).collect();
    x_lo[nx - 1] = f64::NEG_INFINITY;
    Boxes {
        x_lo,
        x_hi: (0..nx).map(|r| 1.0 + 0.5 * r as f64).collect(),
        u_lo: vec![-2.0; nu],
        u_hi: vec![2.0; nu],
    }
}

/// A random symmetric 3×3 matrix (row-major): `A + Aᵀ + diag·I`, A with N(0, 0.3²) entries.
pub fn random_sym(rng: &mut Rng, diag: f64) -> Vec<f64> {
    random_sym_n(rng, 3, diag)
}

/// A random symmetric n×n matrix (row-major): `A + Aᵀ + diag·I`, A with N(0, 0.3²) entries.
pub fn random_sym_n(rng: &mut Rng, n: usize, diag: f64) -> Vec<f64> {
    let a = rng.normals(n * n, 0.3);
    let mut m = vec![0.0; n * n];
    for r in 0..n {
        for c in 0..n {
            m[n * r + c] = a[n * r + c] + a[n * c + r] + if r == c { diag } else { 0.0 };
        }
    }
    m
}

/// Random sample sets: step 0 with (n0 draws, p0 basis), steps 1..N−1 with (n, p); draws
/// standard normal, projection rows: row 0 ≈ 1/n (a mean), others ~ N(0, 1/n).
///
/// # Errors
/// As [`SampleSet::new`] (e.g. fewer than 2 draws).
pub fn random_sample_sets(
    horizon: usize,
    n0: usize,
    p0: usize,
    n: usize,
    p: usize,
    n_w: usize,
    seed: u64,
) -> Result<SampleSets> {
    random_sample_sets_nx(3, horizon, n0, p0, n, p, n_w, seed)
}

/// [`random_sample_sets`] for `nx` states: the draws of steps ≥ 1 are (ξ (nx), w (n_w)).
///
/// # Errors
/// As [`SampleSet::new`].
#[allow(clippy::too_many_arguments)]
pub fn random_sample_sets_nx(
    nx: usize,
    horizon: usize,
    n0: usize,
    p0: usize,
    n: usize,
    p: usize,
    n_w: usize,
    seed: u64,
) -> Result<SampleSets> {
    let mut rng = Rng::new(seed);
    let mut make = |nd: usize, np: usize, dim: usize, what: &str| {
        let draws = rng.normals(nd * dim, 1.0);
        let mut a = rng.normals(np * nd, 1.0 / nd as f64);
        for (j, x) in a[..nd].iter_mut().enumerate() {
            *x = (1.0 + 0.2 * ((j as f64) * 0.7).sin()) / nd as f64;
        }
        SampleSet::new(what, draws, nd, dim, a, np)
    };
    let step0 = make(n0, p0, n_w, "step 0")?;
    let steps = (1..horizon)
        .map(|_| make(n, p, nx + n_w, "step"))
        .collect::<Result<Vec<_>>>()?;
    Ok(SampleSets { step0, steps })
}

/// Small networks for derivative tests: f̂ 6→5→4→3, decoder (n_w+2)→4→2.
pub fn small_models(seed: u64) -> (Arc<TanhMlp>, Arc<TanhMlp>) {
    (
        Arc::new(TanhMlp::random(&[6, 5, 4, 3], 1.5, seed)),
        Arc::new(TanhMlp::random(&[4, 4, 2], 1.5, seed + 1)),
    )
}

/// The paper's sizes: f̂ 6→32→32→3, decoder 4→30→30→30→2.
pub fn paper_models(seed: u64) -> (Arc<TanhMlp>, Arc<TanhMlp>) {
    (
        Arc::new(TanhMlp::random(&[6, 32, 32, 3], 1.0, seed)),
        Arc::new(TanhMlp::random(&[4, 30, 30, 30, 2], 1.0, seed + 1)),
    )
}

/// A real [`Mlp`] with tanh hidden layers, linear output and the weights of
/// [`TanhMlp::random`] with the same arguments.
///
/// # Errors
/// As [`Mlp::new`].
pub fn random_mlp(sizes: &[usize], scale: f64, seed: u64) -> Result<Mlp> {
    let t = TanhMlp::random(sizes, scale, seed);
    let nl = sizes.len() - 1;
    let mut acts = vec![Activation::Tanh; nl];
    acts[nl - 1] = Activation::Identity;
    Mlp::new(sizes, t.w, t.b, acts)
}

/// The paper's sizes as real [`Mlp`]s: f̂ 6→32→32→3, decoder 4→30→30→30→2 (tanh).
///
/// # Errors
/// As [`Mlp::new`].
pub fn paper_mlps(seed: u64) -> Result<(Arc<Mlp>, Arc<Mlp>)> {
    Ok((
        Arc::new(random_mlp(&[6, 32, 32, 3], 1.0, seed)?),
        Arc::new(random_mlp(&[4, 30, 30, 30, 2], 1.0, seed + 1)?),
    ))
}

/// A random interior point of a [`SampleOcp`]: entries N(0, scale²), L diagonals and slacks
/// positive.
pub fn random_sample_point(ocp: &SampleOcp, scale: f64, seed: u64) -> Vec<f64> {
    let mut rng = Rng::new(seed);
    let mut v = rng.normals(ocp.n_vars(), scale);
    for (name, start, len) in ocp.var_layout() {
        if name.starts_with("L_") {
            for a in 0..ocp.dims().nx() {
                let d = a * (a + 1) / 2 + a;
                v[start + d] = v[start + d].abs() + 0.1;
            }
        } else if name == "s" {
            for x in &mut v[start..start + len] {
                *x = x.abs();
            }
        }
    }
    v
}

/// Central differences of `f: R^n → R^m`, (m × n) row-major.
pub fn fd_jacobian(f: &mut dyn FnMut(&[f64], &mut [f64]), v: &[f64], m: usize, h: f64) -> Vec<f64> {
    let n = v.len();
    let mut jac = vec![0.0; m * n];
    let (mut gp, mut gm) = (vec![0.0; m], vec![0.0; m]);
    let mut x = v.to_vec();
    for k in 0..n {
        x[k] = v[k] + h;
        f(&x, &mut gp);
        x[k] = v[k] - h;
        f(&x, &mut gm);
        x[k] = v[k];
        for r in 0..m {
            jac[r * n + k] = (gp[r] - gm[r]) / (2.0 * h);
        }
    }
    jac
}

/// Central differences of a scalar function.
pub fn fd_gradient(f: &mut dyn FnMut(&[f64]) -> f64, v: &[f64], h: f64) -> Vec<f64> {
    let mut g = |x: &[f64], out: &mut [f64]| out[0] = f(x);
    fd_jacobian(&mut g, v, 1, h)
}

/// Second central differences of a scalar function: the full (n × n) Hessian.
pub fn fd_hessian(f: &mut dyn FnMut(&[f64]) -> f64, v: &[f64], h: f64) -> Vec<f64> {
    let n = v.len();
    let mut hs = vec![0.0; n * n];
    let mut x = v.to_vec();
    let f0 = f(&x);
    for k in 0..n {
        x[k] = v[k] + h;
        let fp = f(&x);
        x[k] = v[k] - h;
        let fm = f(&x);
        x[k] = v[k];
        hs[k * n + k] = (fp - 2.0 * f0 + fm) / (h * h);
        for l in 0..k {
            let mut e = |dk: f64, dl: f64| {
                x[k] = v[k] + dk;
                x[l] = v[l] + dl;
                let r = f(&x);
                x[k] = v[k];
                x[l] = v[l];
                r
            };
            let val = (e(h, h) - e(h, -h) - e(-h, h) + e(-h, -h)) / (4.0 * h * h);
            hs[k * n + l] = val;
            hs[l * n + k] = val;
        }
    }
    hs
}

/// `max |a − b| / max(1, max |b|)`: the error relative to the scale of the reference.
pub fn rel_err(a: &[f64], b: &[f64]) -> f64 {
    let scale = b.iter().fold(1.0f64, |m, x| m.max(x.abs()));
    a.iter()
        .zip(b)
        .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()))
        / scale
}

/// Lagrangian value `σ f + λᵀ g`.
pub fn lagrangian(nlp: &mut dyn Nlp, v: &[f64], sigma: f64, lambda: &[f64]) -> Result<f64> {
    let mut g = vec![0.0; nlp.n_cons()];
    let f = nlp.eval_f_g(v, &mut g)?;
    Ok(sigma * f + g.iter().zip(lambda).map(|(a, b)| a * b).sum::<f64>())
}

/// Analytic Lagrangian gradient `σ ∇f + Jᵀ λ`.
pub fn lagrangian_gradient(
    nlp: &mut dyn Nlp,
    v: &[f64],
    sigma: f64,
    lambda: &[f64],
) -> Result<Vec<f64>> {
    let mut grad = vec![0.0; nlp.n_vars()];
    let mut jac = vec![0.0; nlp.jac_sparsity().nnz()];
    nlp.eval_grad_jac(v, &mut grad, &mut jac)?;
    let sp = nlp.jac_sparsity();
    let mut out: Vec<f64> = grad.iter().map(|g| sigma * g).collect();
    for ((&r, &c), &x) in sp.rows.iter().zip(&sp.cols).zip(&jac) {
        out[c] += lambda[r] * x;
    }
    Ok(out)
}
