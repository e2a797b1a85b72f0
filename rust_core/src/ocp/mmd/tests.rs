//! The MMD of every kernel and pair term: values against a direct double sum, exact
//! derivatives against central differences, the generic loops against the Gaussian's own,
//! and MMD² ≥ 0 where the theory says so.

use super::super::kernel::{KernelSpec, MmdKernel};
use super::super::testing::{fd_gradient, fd_jacobian, Rng};
use super::{gauss_gradient, gauss_hessian, gauss_kernel, radial, Derivs, Samples};

const SPEC_H: f64 = 1.3;
const SPEC_DELTA: f64 = 0.06;

fn spec(kind: MmdKernel) -> KernelSpec {
    KernelSpec {
        kind,
        h: SPEC_H,
        delta: SPEC_DELTA,
    }
}

/// A random sample set: n samples, component-major, spread `scale`; random weights (signed
/// if `signed`, else ≥ 0 and summing to one); x_ref near the samples.
struct Set {
    n: usize,
    xs: Vec<f64>,
    a: Vec<f64>,
    x_ref: [f64; 3],
}

impl Set {
    fn random(n: usize, scale: f64, signed: bool, seed: u64) -> Self {
        let mut rng = Rng::new(seed);
        let xs = rng.normals(3 * n, scale);
        let a: Vec<f64> = if signed {
            rng.normals(n, 1.0 / n as f64)
        } else {
            let w: Vec<f64> = (0..n).map(|_| rng.uniform()).collect();
            let t: f64 = w.iter().sum();
            w.iter().map(|x| x / t).collect()
        };
        let r = rng.normals(3, 0.5 * scale);
        Set {
            n,
            xs,
            a,
            x_ref: [r[0], r[1], r[2]],
        }
    }

    fn samples<'a>(&'a self, xs: &'a [f64], kernel: KernelSpec, product: bool) -> Samples<'a> {
        Samples {
            n: self.n,
            d: 3,
            xs,
            a: &self.a,
            x_ref: &self.x_ref,
            kernel,
            product,
        }
    }
}

/// Value, gradient and σ-scaled Hessian through the public dispatchers (the Gaussian's own
/// loops for the Gaussian), or through the generic loops for every kernel (`generic`).
fn evaluate(
    set: &Set,
    xs: &[f64],
    k: KernelSpec,
    product: bool,
    sigma: f64,
    generic: bool,
) -> (f64, Vec<f64>, Vec<f64>) {
    let n = set.n;
    let s = set.samples(xs, k, product);
    let (mut kmat, mut kref) = (vec![0.0; n * n], vec![0.0; n]);
    let mut dv = Derivs::new(n);
    let (mut grad, mut hess) = (vec![0.0; 3 * n], vec![f64::NAN; 9 * n * n]);
    let value;
    if generic {
        value = radial::kernel(s, &mut kmat, &mut kref);
        radial::gradient(s, &kmat, &kref, &mut dv, &mut grad);
        radial::hessian(s, &dv, sigma, &mut hess);
    } else {
        value = super::kernel(s, &mut kmat, &mut kref);
        super::gradient(s, &kmat, &kref, &mut dv, &mut grad);
        super::hessian(s, &kmat, &kref, &dv, sigma, &mut hess);
    }
    (value, grad, hess)
}

/// The MMD² by its definition, one kernel evaluation per pair (KernelSpec::eval).
fn direct(set: &Set, k: KernelSpec, product: bool) -> f64 {
    let n = set.n;
    let x = |j: usize| [set.xs[j], set.xs[n + j], set.xs[2 * n + j]];
    let kf = |p: [f64; 3], q: [f64; 3]| k.eval((0..3).map(|i| (p[i] - q[i]).powi(2)).sum()).0;
    let mut total = kf(set.x_ref, set.x_ref);
    for j in 0..n {
        for z in 0..n {
            if product {
                total += set.a[j] * set.a[z] * kf(x(j), x(z));
            } else if z != j {
                total += set.a[j] * kf(x(j), x(z)) / (n as f64 - 1.0);
            }
        }
        total -= 2.0 * set.a[j] * kf(set.x_ref, x(j));
    }
    total
}

/// `max |a − b| / max |b|` (no floor: the MMD's derivatives are small numbers).
fn rel(a: &[f64], b: &[f64]) -> f64 {
    let scale = b.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    let err = a
        .iter()
        .zip(b)
        .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
    err / scale
}

const KINDS: [MmdKernel; 3] = MmdKernel::ALL;

/// Values against the direct double sum (the constants φ(0) included; signed weights that do
/// not sum to one, so that every constant counts), through the dispatchers and the generic
/// loops, for n below and above one vector chunk (8).
#[test]
fn values_match_the_definition() {
    for kind in KINDS {
        for product in [false, true] {
            for (n, seed) in [(5, 1), (13, 2)] {
                let set = Set::random(n, 0.8, true, seed);
                let k = spec(kind);
                let want = direct(&set, k, product);
                for generic in [false, true] {
                    let (v, _, _) = evaluate(&set, &set.xs, k, product, 1.0, generic);
                    assert!(
                        (v - want).abs() <= 1e-14 * want.abs().max(1.0),
                        "{kind:?} product={product} n={n} generic={generic}: {v} vs {want}"
                    );
                }
            }
        }
    }
}

/// Exact gradient against central differences of the value, exact (σ-scaled) Hessian against
/// central differences of the gradient: every kernel, both pair terms, two spreads (samples
/// within the smoothing δ of each other and far apart) and a sample at x_ref.
#[test]
fn derivatives_match_central_differences() {
    for kind in KINDS {
        for product in [false, true] {
            for (n, scale, seed) in [(6, 0.9, 3), (11, 0.08, 4), (9, 2.5, 5)] {
                let mut set = Set::random(n, scale, true, seed);
                // One sample exactly at x_ref (where the unsmoothed kernels have no Hessian).
                for o in 0..3 {
                    set.xs[o * n + 1] = set.x_ref[o];
                }
                let k = spec(kind);
                let sigma = 0.7;
                let (_, grad, hess) = evaluate(&set, &set.xs, k, product, sigma, false);
                // Large enough that the rounding of the O(1) values stays small (≈ ε/step),
                // small against δ (the truncation ≈ (step/δ)² at a sample on x_ref).
                let step = 2e-6;
                let fd_g = fd_gradient(
                    &mut |x: &[f64]| evaluate(&set, x, k, product, sigma, false).0,
                    &set.xs,
                    step,
                );
                let eg = rel(&grad, &fd_g);
                let fd_h = fd_jacobian(
                    &mut |x: &[f64], out: &mut [f64]| {
                        let g = evaluate(&set, x, k, product, sigma, false).1;
                        for (o, gi) in out.iter_mut().zip(g) {
                            *o = sigma * gi;
                        }
                    },
                    &set.xs,
                    3 * n,
                    step,
                );
                let eh = rel(&hess, &fd_h);
                let tag = format!("{kind:?} product={product} n={n} scale={scale}");
                eprintln!("{tag}: gradient error {eg:.1e}, hessian error {eh:.1e}");
                assert!(eg < 1e-7, "{tag}: gradient error {eg}");
                assert!(eh < 1e-6, "{tag}: hessian error {eh}");
                // Every entry written (NaN before), symmetric to rounding (the pair weights
                // 2 a_j a_z and 2 a_z a_j may round differently).
                let n3 = 3 * n;
                let hmax = hess.iter().fold(0.0f64, |m, x| m.max(x.abs()));
                for r in 0..n3 {
                    for c in 0..n3 {
                        let (x, y) = (hess[r * n3 + c], hess[c * n3 + r]);
                        assert!((x - y).abs() <= 1e-15 * hmax, "{tag}: ({r}, {c}) {x} {y}");
                    }
                }
            }
        }
    }
}

/// The generic loops reproduce the Gaussian's own loops (to rounding: the generic path stores
/// 2φ' and 4φ'' instead of scaling K, a different order of the same products).
#[test]
fn generic_loops_reproduce_the_gaussian_path() {
    for product in [false, true] {
        for (n, seed) in [(7, 6), (20, 7)] {
            let set = Set::random(n, 1.1, false, seed);
            let k = spec(MmdKernel::Gaussian);
            let (v0, g0, h0) = evaluate(&set, &set.xs, k, product, 0.9, false);
            let (v1, g1, h1) = evaluate(&set, &set.xs, k, product, 0.9, true);
            assert!((v0 - v1).abs() <= 1e-15, "product={product}: {v0} vs {v1}");
            assert!(rel(&g1, &g0) < 1e-13, "product={product}: gradient");
            assert!(rel(&h1, &h0) < 1e-13, "product={product}: hessian");
        }
    }
    // The dispatchers take the Gaussian's own loops for the Gaussian (a different function).
    let set = Set::random(9, 1.0, false, 8);
    let s = set.samples(&set.xs, spec(MmdKernel::Gaussian), true);
    let (mut kmat, mut kref) = (vec![0.0; 81], vec![0.0; 9]);
    let v = gauss_kernel(s, &mut kmat, &mut kref);
    let mut g = vec![0.0; 27];
    gauss_gradient(s, &kmat, &kref, &mut g);
    let mut h = vec![0.0; 729];
    gauss_hessian(s, &kmat, &kref, 0.9, &mut h);
    let (v2, g2, h2) = evaluate(&set, &set.xs, spec(MmdKernel::Gaussian), true, 0.9, false);
    assert_eq!((v, &g, &h), (v2, &g2, &h2));
}

/// With weights ≥ 0 summing to one the product rule's MMD² is a squared distance of the
/// embedded measures (positive definite kernels) or an energy distance (the conditionally
/// positive definite energy kernel), so never negative: random sets of every spread, sets
/// clustered on x_ref, x_ref at the weighted mean; and exactly 0 when every sample is x_ref.
#[test]
fn product_rule_mmd_is_nonnegative() {
    let mut min = [f64::INFINITY; 3];
    for (ki, kind) in KINDS.into_iter().enumerate() {
        let k = spec(kind);
        for seed in 0..300u64 {
            let n = 2 + (seed as usize % 17);
            let scale = [0.01, 0.05, 0.3, 1.0, 4.0][seed as usize % 5];
            let mut set = Set::random(n, scale, false, 100 + seed);
            match seed % 3 {
                0 => {}
                1 => {
                    for o in 0..3 {
                        set.x_ref[o] = (0..n).map(|j| set.a[j] * set.xs[o * n + j]).sum();
                    }
                }
                _ => set.x_ref = [set.xs[0], set.xs[n], set.xs[2 * n]],
            }
            let (v, _, _) = evaluate(&set, &set.xs, k, true, 1.0, false);
            // Rounding of the sums of O(1) terms: a few ulp below zero is still zero.
            assert!(v >= -1e-14, "{kind:?} seed {seed}: MMD² = {v}");
            min[ki] = min[ki].min(v);
        }
        let mut set = Set::random(6, 1.0, false, 9);
        for o in 0..3 {
            for j in 0..6 {
                set.xs[o * 6 + j] = set.x_ref[o];
            }
        }
        let (v, g, _) = evaluate(&set, &set.xs, k, true, 1.0, false);
        assert!(
            v.abs() <= 1e-15 && g.iter().all(|x| x.abs() <= 1e-15),
            "{kind:?}: {v}"
        );
    }
    eprintln!("smallest product-rule MMD² per kernel: {min:?}");
}
