use super::*;
use proptest::prelude::*;

/// Tiny deterministic generator (no rand dependency).
struct Lcg(u64);

impl Lcg {
    fn next_f64(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        ((self.0 >> 11) as f64) / ((1u64 << 53) as f64)
    }
    /// Uniform in [-a, a].
    fn sym(&mut self, a: f64) -> f64 {
        a * (2.0 * self.next_f64() - 1.0)
    }
    fn vec(&mut self, len: usize, a: f64) -> Vec<f64> {
        (0..len).map(|_| self.sym(a)).collect()
    }
}

fn random_mlp(dims: &[usize], acts: &[Activation], seed: u64) -> Mlp {
    let mut g = Lcg(seed);
    let mut w = Vec::new();
    let mut b = Vec::new();
    for l in 0..dims.len() - 1 {
        // Scale 1.5/sqrt(fan_in): pre-activations of order 1, all activations nonlinear.
        let s = 1.5 / (dims[l] as f64).sqrt();
        w.push(g.vec(dims[l + 1] * dims[l], s));
        b.push(g.vec(dims[l + 1], 0.5));
    }
    Mlp::new(dims, w, b, acts.to_vec()).unwrap()
}

/// Independent scalar reference: per-sample loops and libm.
fn reference_forward(m: &Mlp, x: &[f64]) -> Vec<f64> {
    let mut a = x.to_vec();
    for l in 0..m.n_layers() {
        let (din, dout) = (m.dims()[l], m.dims()[l + 1]);
        let w = &m.weights()[l];
        a = (0..dout)
            .map(|k| {
                let z = m.biases()[l][k] + (0..din).map(|i| w[k * din + i] * a[i]).sum::<f64>();
                match m.activations()[l] {
                    Activation::Identity => z,
                    Activation::Relu => z.max(0.0),
                    Activation::Tanh => z.tanh(),
                    Activation::Softplus => {
                        if z > 0.0 {
                            z + (-z).exp().ln_1p()
                        } else {
                            z.exp().ln_1p()
                        }
                    }
                    Activation::Silu => z / (1.0 + (-z).exp()),
                }
            })
            .collect();
    }
    a
}

fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0f64, |m, x| m.max(x.abs()))
}

fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()))
}

struct Eval {
    y: Vec<f64>,
    jac: Vec<f64>,
    hess: Vec<f64>,
}

fn eval_all(m: &Mlp, x: &[f64], n: usize, lam: &[f64]) -> Eval {
    let (ni, no) = (m.n_in(), m.n_out());
    let mut e = Eval {
        y: vec![0.0; n * no],
        jac: vec![0.0; n * no * ni],
        hess: vec![0.0; n * ni * ni],
    };
    m.forward(x, n, &mut e.y).unwrap();
    let mut y2 = vec![0.0; n * no];
    m.forward_jacobian(x, n, &mut y2, &mut e.jac).unwrap();
    assert_eq!(e.y, y2);
    m.hessian_contracted(x, n, lam, &mut e.hess).unwrap();
    e
}

/// Central-difference checks, relative to max(1, |derivative|_max):
/// - Jacobian against differences of `forward`,
/// - contracted Hessian against differences of λᵀ·Jacobian (the Jacobian being checked
///   against values first).
fn check_fd(m: &Mlp, x: &[f64], n: usize, lam: &[f64], tol: f64) {
    let (ni, no) = (m.n_in(), m.n_out());
    let e = eval_all(m, x, n, lam);
    let h = 1e-5;
    let mut jfd = vec![0.0; n * no * ni];
    let mut hfd = vec![0.0; n * ni * ni];
    let (mut yp, mut ym) = (vec![0.0; n * no], vec![0.0; n * no]);
    let (mut jp, mut jm) = (vec![0.0; n * no * ni], vec![0.0; n * no * ni]);
    for i in 0..ni {
        let mut xp = x.to_vec();
        let mut xm = x.to_vec();
        for j in 0..n {
            xp[j * ni + i] += h;
            xm[j * ni + i] -= h;
        }
        m.forward_jacobian(&xp, n, &mut yp, &mut jp).unwrap();
        m.forward_jacobian(&xm, n, &mut ym, &mut jm).unwrap();
        for j in 0..n {
            for o in 0..no {
                jfd[(j * no + o) * ni + i] = (yp[j * no + o] - ym[j * no + o]) / (2.0 * h);
                for i2 in 0..ni {
                    let idx = (j * no + o) * ni + i2;
                    hfd[(j * ni + i2) * ni + i] +=
                        lam[j * no + o] * (jp[idx] - jm[idx]) / (2.0 * h);
                }
            }
        }
    }
    let ej = max_diff(&e.jac, &jfd);
    assert!(
        ej <= tol * max_abs(&e.jac).max(1.0),
        "jacobian vs FD: err {ej}, dims {:?} acts {:?}",
        m.dims(),
        m.activations()
    );
    let eh = max_diff(&e.hess, &hfd);
    assert!(
        eh <= tol * max_abs(&e.hess).max(1.0),
        "hessian vs FD: err {eh}, dims {:?} acts {:?}",
        m.dims(),
        m.activations()
    );
    // Symmetry (both triangles filled).
    for j in 0..n {
        for a in 0..ni {
            for b in 0..ni {
                let (hab, hba) = (e.hess[(j * ni + a) * ni + b], e.hess[(j * ni + b) * ni + a]);
                assert_eq!(hab, hba);
            }
        }
    }
    // Combined pass agrees with the separate ones.
    let (mut y, mut jac, mut hess) = (
        vec![0.0; n * no],
        vec![0.0; n * no * ni],
        vec![0.0; n * ni * ni],
    );
    m.forward_jacobian_hessian(x, n, lam, &mut y, &mut jac, &mut hess)
        .unwrap();
    assert_eq!(y, e.y);
    let scale = max_abs(&e.jac).max(1.0);
    assert!(max_diff(&jac, &e.jac) <= 1e-13 * scale);
    assert!(max_diff(&hess, &e.hess) <= 1e-13 * max_abs(&e.hess).max(1.0));
    // Forward values against the independent libm reference.
    for j in 0..n {
        let r = reference_forward(m, &x[j * ni..(j + 1) * ni]);
        let got = &e.y[j * no..(j + 1) * no];
        assert!(
            max_diff(got, &r) <= 1e-13 * max_abs(&r).max(1.0),
            "forward {got:?} vs {r:?}"
        );
    }
}

#[test]
fn fd_every_activation() {
    for (s, &act) in Activation::ALL.iter().enumerate() {
        // Every hidden activation, and also as the output activation.
        for last in [Activation::Identity, act] {
            let m = random_mlp(&[4, 7, 5, 3], &[act, act, last], 11 + s as u64);
            let mut g = Lcg(99 + s as u64);
            let n = 5;
            let x = g.vec(n * 4, 1.5);
            let lam = g.vec(n * 3, 1.0);
            check_fd(&m, &x, n, &lam, 1e-6);
        }
    }
}

#[test]
fn fd_mixed_and_paper_shapes() {
    use Activation::*;
    let cases: Vec<(Vec<usize>, Vec<Activation>)> = vec![
        (vec![4, 30, 30, 30, 2], vec![Tanh, Tanh, Tanh, Identity]),
        (vec![4, 30, 30, 30, 2], vec![Softplus, Silu, Tanh, Identity]),
        (vec![6, 20, 20, 3], vec![Silu, Silu, Identity]),
        (vec![3, 1], vec![Tanh]),
        (vec![1, 1, 1], vec![Silu, Softplus]),
        (vec![2, 8, 8, 5], vec![Relu, Tanh, Identity]),
        (vec![5, 8, 2], vec![Tanh, Relu]),
    ];
    for (c, (dims, acts)) in cases.iter().enumerate() {
        let m = random_mlp(dims, acts, 7 + c as u64);
        let mut g = Lcg(3 + c as u64);
        let n = 6;
        let x = g.vec(n * dims[0], 1.0);
        let lam = g.vec(n * dims[dims.len() - 1], 1.0);
        check_fd(&m, &x, n, &lam, 1e-6);
    }
}

#[test]
fn forward_and_reverse_jacobians_agree() {
    use Activation::*;
    // n_in > n_out picks reverse mode in forward_jacobian; the combined pass is forward mode.
    for dims in [
        vec![6, 9, 9, 2],
        vec![2, 9, 9, 6],
        vec![5, 3],
        vec![3, 4, 3],
    ] {
        let acts: Vec<_> = (0..dims.len() - 1)
            .map(|l| [Silu, Tanh, Softplus][l % 3])
            .collect();
        let m = random_mlp(&dims, &acts, 5);
        let (ni, no) = (m.n_in(), m.n_out());
        let n = 7;
        let mut g = Lcg(1);
        let x = g.vec(n * ni, 1.0);
        let lam = g.vec(n * no, 1.0);
        let (mut y, mut j1) = (vec![0.0; n * no], vec![0.0; n * no * ni]);
        m.forward_jacobian(&x, n, &mut y, &mut j1).unwrap();
        let (mut j2, mut h) = (vec![0.0; n * no * ni], vec![0.0; n * ni * ni]);
        m.forward_jacobian_hessian(&x, n, &lam, &mut y, &mut j2, &mut h)
            .unwrap();
        assert!(
            max_diff(&j1, &j2) <= 1e-14 * max_abs(&j1).max(1.0),
            "{dims:?}"
        );
    }
}

#[test]
fn chunked_batches_match_single_samples() {
    use Activation::*;
    // 600 samples with n_in = 4 span three chunks of 256.
    let m = random_mlp(&[4, 10, 10, 2], &[Tanh, Silu, Identity], 21);
    let n = 600;
    let mut g = Lcg(8);
    let x = g.vec(n * 4, 1.0);
    let lam = g.vec(n * 2, 1.0);
    let all = eval_all(&m, &x, n, &lam);
    for j in [0, 1, 255, 256, 257, 511, 512, 599] {
        let one = eval_all(&m, &x[j * 4..(j + 1) * 4], 1, &lam[j * 2..(j + 1) * 2]);
        assert!(max_diff(&one.y, &all.y[j * 2..(j + 1) * 2]) <= 1e-14);
        assert!(max_diff(&one.jac, &all.jac[j * 8..(j + 1) * 8]) <= 1e-14);
        assert!(max_diff(&one.hess, &all.hess[j * 16..(j + 1) * 16]) <= 1e-14);
    }
}

#[test]
fn workspace_reuse_across_models_and_sizes() {
    use Activation::*;
    let a = random_mlp(&[4, 30, 30, 30, 2], &[Tanh, Tanh, Tanh, Identity], 1);
    let b = random_mlp(&[6, 12, 3], &[Softplus, Identity], 2);
    let mut ws = MlpWorkspace::new();
    let mut g = Lcg(4);
    for (m, n) in [(&a, 155), (&b, 3), (&a, 2), (&b, 40), (&a, 155)] {
        let (ni, no) = (m.n_in(), m.n_out());
        let x = g.vec(n * ni, 1.0);
        let lam = g.vec(n * no, 1.0);
        let fresh = eval_all(m, &x, n, &lam);
        let mut h = vec![0.0; n * ni * ni];
        m.hessian_contracted_with(&mut ws, &x, n, &lam, &mut h)
            .unwrap();
        assert_eq!(h, fresh.hess);
        let (mut y, mut jac) = (vec![0.0; n * no], vec![0.0; n * no * ni]);
        m.forward_jacobian_with(&mut ws, &x, n, &mut y, &mut jac)
            .unwrap();
        assert_eq!(jac, fresh.jac);
        m.forward_with(&mut ws, &x, n, &mut y).unwrap();
        assert_eq!(y, fresh.y);
    }
}

#[test]
fn piecewise_affine_has_zero_hessian() {
    use Activation::*;
    let m = random_mlp(&[3, 5, 2], &[Relu, Identity], 3);
    let x = [0.3, -0.2, 0.9, 0.1, 0.1, 0.1];
    let lam = [1.0, 2.0, -1.0, 0.5];
    let mut h = vec![7.0; 18];
    m.hessian_contracted(&x, 2, &lam, &mut h).unwrap();
    assert!(h.iter().all(|&v| v == 0.0));
    check_fd(&m, &x, 2, &lam, 1e-6);
}

#[test]
fn empty_batch_is_ok() {
    let m = random_mlp(&[2, 3, 1], &[Activation::Tanh, Activation::Identity], 1);
    m.forward(&[], 0, &mut []).unwrap();
    m.forward_jacobian(&[], 0, &mut [], &mut []).unwrap();
    m.hessian_contracted(&[], 0, &[], &mut []).unwrap();
}

#[test]
fn activation_names_and_scalar_derivatives() {
    for a in Activation::ALL {
        assert_eq!(a.as_str().parse::<Activation>().unwrap(), a);
        assert_eq!(a.to_string(), a.as_str());
        for z in [-3.1, -0.7, -1e-3, 0.2, 1.3, 4.0] {
            let h = 1e-5;
            let d = (a.value(z + h) - a.value(z - h)) / (2.0 * h);
            let d2 = (a.derivative(z + h) - a.derivative(z - h)) / (2.0 * h);
            assert!((d - a.derivative(z)).abs() < 1e-8, "{a} σ' at {z}");
            assert!((d2 - a.second_derivative(z)).abs() < 1e-8, "{a} σ'' at {z}");
        }
    }
    assert!(matches!(
        "gelu".parse::<Activation>(),
        Err(Error::InvalidArgument(_))
    ));
    assert!("Tanh".parse::<Activation>().is_err());
}

#[test]
fn constructor_errors() {
    use Activation::*;
    let ok_w = || vec![vec![0.0; 6], vec![0.0; 3]];
    let ok_b = || vec![vec![0.0; 3], vec![0.0; 1]];
    let acts = || vec![Tanh, Identity];
    assert!(Mlp::new(&[2, 3, 1], ok_w(), ok_b(), acts()).is_ok());
    assert!(matches!(
        Mlp::new(&[2], vec![], vec![], vec![]),
        Err(Error::InvalidArgument(_))
    ));
    assert!(matches!(
        Mlp::new(&[], vec![], vec![], vec![]),
        Err(Error::InvalidArgument(_))
    ));
    assert!(matches!(
        Mlp::new(&[2, 0, 1], ok_w(), ok_b(), acts()),
        Err(Error::InvalidArgument(_))
    ));
    assert!(matches!(
        Mlp::new(&[2, 3, 1], vec![vec![0.0; 6]], ok_b(), acts()),
        Err(Error::InvalidArgument(_))
    ));
    assert!(matches!(
        Mlp::new(&[2, 3, 1], ok_w(), ok_b(), vec![Tanh]),
        Err(Error::InvalidArgument(_))
    ));
    let e = Mlp::new(&[2, 3, 1], vec![vec![0.0; 5], vec![0.0; 3]], ok_b(), acts()).unwrap_err();
    assert!(
        matches!(&e, Error::Shape { what, .. } if what == "weights[0]"),
        "{e}"
    );
    let e = Mlp::new(&[2, 3, 1], ok_w(), vec![vec![0.0; 3], vec![0.0; 2]], acts()).unwrap_err();
    assert!(
        matches!(&e, Error::Shape { what, .. } if what == "biases[1]"),
        "{e}"
    );
    let mut w = ok_w();
    w[1][2] = f64::NAN;
    let e = Mlp::new(&[2, 3, 1], w, ok_b(), acts()).unwrap_err();
    assert!(matches!(&e, Error::NonFinite { what } if what == "weights[1]"));
    let mut b = ok_b();
    b[0][0] = f64::INFINITY;
    assert!(matches!(
        Mlp::new(&[2, 3, 1], ok_w(), b, acts()),
        Err(Error::NonFinite { .. })
    ));
    assert!(Mlp::new(&[usize::MAX, 2, 1], ok_w(), ok_b(), acts()).is_err());
}

#[test]
fn evaluation_errors() {
    let m = random_mlp(&[2, 3, 1], &[Activation::Tanh, Activation::Identity], 1);
    let x = [0.1, 0.2, 0.3, 0.4];
    let (mut y, mut jac, mut hess) = ([0.0; 2], [0.0; 4], [0.0; 8]);
    let shape_of = |r: Result<()>| match r {
        Err(Error::Shape { what, .. }) => what,
        other => panic!("expected a shape error, got {other:?}"),
    };
    assert_eq!(shape_of(m.forward(&x[..3], 2, &mut y)), "x");
    assert_eq!(shape_of(m.forward(&x, 2, &mut y[..1])), "y");
    assert_eq!(shape_of(m.forward(&x, 3, &mut y)), "x");
    assert_eq!(
        shape_of(m.forward_jacobian(&x, 2, &mut y, &mut jac[..3])),
        "jac"
    );
    assert_eq!(
        shape_of(m.hessian_contracted(&x, 2, &[1.0], &mut hess)),
        "lambda"
    );
    assert_eq!(
        shape_of(m.hessian_contracted(&x, 2, &[1.0, 1.0], &mut hess[..7])),
        "hess"
    );
    assert_eq!(shape_of(m.forward(&x, usize::MAX, &mut y)), "x");
    let bad = [0.1, f64::NAN, 0.3, 0.4];
    assert!(matches!(m.forward(&bad, 2, &mut y), Err(Error::NonFinite { what }) if what == "x"));
    assert!(matches!(
        m.hessian_contracted(&x, 2, &[1.0, f64::INFINITY], &mut hess),
        Err(Error::NonFinite { what }) if what == "lambda"
    ));
    let mut ws = MlpWorkspace::new();
    let out = MlpOutputs {
        hess: Some(&mut hess),
        ..Default::default()
    };
    assert!(matches!(
        m.evaluate_with(&mut ws, &x, 2, None, out),
        Err(Error::InvalidArgument(_))
    ));
}

#[test]
fn batch_model_is_object_safe_and_shareable() {
    let m: std::sync::Arc<dyn BatchModel> = std::sync::Arc::new(random_mlp(
        &[2, 4, 1],
        &[Activation::Silu, Activation::Identity],
        1,
    ));
    let handles: Vec<_> = (0..2)
        .map(|t| {
            let m = m.clone();
            std::thread::spawn(move || {
                let x = [0.1 * t as f64, 0.2];
                let mut y = [0.0];
                for _ in 0..50 {
                    m.forward(&x, 1, &mut y).unwrap();
                }
                y[0]
            })
        })
        .collect();
    for h in handles {
        assert!(h.join().unwrap().is_finite());
    }
}

fn arb_case() -> impl Strategy<Value = (Vec<usize>, Vec<Activation>, usize, u64)> {
    (
        prop::collection::vec(1usize..=12, 2..=5),
        prop::collection::vec(0usize..5, 4),
        1usize..=7,
        any::<u64>(),
    )
        .prop_map(|(dims, a, n, seed)| {
            let acts = (0..dims.len() - 1).map(|l| Activation::ALL[a[l]]).collect();
            (dims, acts, n, seed)
        })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn prop_fd_random_shapes((dims, acts, n, seed) in arb_case()) {
        let m = random_mlp(&dims, &acts, seed);
        let mut g = Lcg(seed ^ 0x9e37_79b9_7f4a_7c15);
        let x = g.vec(n * dims[0], 1.5);
        let lam = g.vec(n * dims[dims.len() - 1], 1.0);
        check_fd(&m, &x, n, &lam, 1e-6);
    }
}

/// The portable build (no SIMD multiversioning, no FMA) agrees with the dispatched one.
#[test]
fn portable_build_matches_dispatched() {
    use Activation::*;
    for (dims, acts) in [
        (vec![4, 30, 30, 30, 2], vec![Tanh, Softplus, Silu, Identity]),
        (vec![3, 7, 5], vec![Silu, Tanh]),
        (vec![10, 6, 2], vec![Softplus, Identity]),
        (vec![2, 9, 6], vec![Tanh, Identity]),
    ] {
        let m = random_mlp(&dims, &acts, 13);
        let (ni, no) = (m.n_in(), m.n_out());
        let n = 37;
        let mut g = Lcg(17);
        let x = g.vec(n * ni, 1.0);
        let lam = g.vec(n * no, 1.0);
        let fast = eval_all(&m, &x, n, &lam);
        let mut ws = MlpWorkspace::new();
        let (mut y, mut jac, mut hess) = (
            vec![0.0; n * no],
            vec![0.0; n * no * ni],
            vec![0.0; n * ni * ni],
        );
        let chunk = |y, jac, hess| Chunk {
            x: &x,
            n,
            lambda: Some(&lam),
            y,
            jac,
            hess,
        };
        m.eval_chunk_impl::<false, 4>(&mut ws, chunk(Some(&mut y), None, Some(&mut hess)));
        // Jacobian alone (reverse or forward mode, as dispatched).
        m.eval_chunk_impl::<false, 4>(&mut ws, chunk(None, Some(&mut jac), None));
        let tol = |v: &[f64]| 1e-13 * max_abs(v).max(1.0);
        assert!(max_diff(&y, &fast.y) <= tol(&y), "{dims:?}");
        assert!(max_diff(&jac, &fast.jac) <= tol(&jac), "{dims:?}");
        assert!(max_diff(&hess, &fast.hess) <= tol(&hess), "{dims:?}");
    }
}

/// Wide inputs take the unfused assembly and skip the precomputed first-layer product.
#[test]
fn fallback_paths_for_wide_inputs() {
    use Activation::*;
    let dims = [65, 128, 128, 2];
    let m = random_mlp(&dims, &[Tanh, Silu, Identity], 23);
    assert!(m.n_in() > MAX_FUSED_IN);
    assert!(m.m1.is_empty(), "65·128·128 exceeds MAX_M1_LEN");
    let mut g = Lcg(29);
    let n = 3;
    let x = g.vec(n * 65, 1.0);
    let lam = g.vec(n * 2, 1.0);
    check_fd(&m, &x, n, &lam, 1e-6);
}
