//! Derivative checks of every NLP against central finite differences of its value functions.

use std::sync::Arc;

use super::testing::{random_sym as sym, test_boxes as boxes, *};
use super::*;
use crate::model::BatchModel;

type R = crate::Result<()>;

fn sample_ocp(kind: SampleKind, cov: CovarianceMode, seed: u64) -> crate::Result<SampleOcp> {
    let (f, g) = small_models(seed);
    let mut rng = Rng::new(seed + 7);
    let mut cfg = SampleOcpConfig::new(kind, boxes());
    cfg.covariance = cov;
    cfg.kappa_x = 0.7;
    cfg.kappa_u = 0.4;
    // A small penalty keeps the error scale of the checks honest (ρ would dominate it).
    cfg.rho = 1.7;
    cfg.bandwidth = 1.3;
    cfg.q = sym(&mut rng, 2.0);
    cfg.r = sym(&mut rng, 1.0);
    cfg.q_t = sym(&mut rng, 3.0);
    let sets = random_sample_sets(3, 5, 3, 7, 4, 2, seed + 3)?;
    let mut ocp = SampleOcp::new(cfg, f, g, sets)?;
    let p = rng.normals(9, 0.5);
    ocp.set_parameters(&p[0..3], &p[3..6], &p[6..9])?;
    Ok(ocp)
}

fn mean_ocp(seed: u64) -> crate::Result<MeanOcp> {
    let (f, _) = small_models(seed);
    let mut rng = Rng::new(seed + 11);
    let mut cfg = MeanOcpConfig::new(4, boxes());
    cfg.rho = 1.7;
    cfg.q = sym(&mut rng, 2.0);
    cfg.r = sym(&mut rng, 1.0);
    cfg.q_t = sym(&mut rng, 3.0);
    let a = rng.normals(6, 0.3);
    cfg.residual_a = vec![a[0], a[1]];
    cfg.residual_b = vec![a[2], a[3], a[4], a[5]];
    let mut ocp = MeanOcp::new(cfg, f)?;
    let p = rng.normals(9 + 36, 0.5);
    ocp.set_parameters(&p[0..3], &p[3..6], &p[6..9], &p[9..])?;
    Ok(ocp)
}

fn dense_sym_from_lower(sp: &Sparsity, vals: &[f64]) -> Vec<f64> {
    let n = sp.ncols;
    let mut d = vec![0.0; n * n];
    for ((&r, &c), &x) in sp.rows.iter().zip(&sp.cols).zip(vals) {
        assert!(r >= c, "hessian entry ({r}, {c}) above the diagonal");
        d[r * n + c] = x;
        d[c * n + r] = x;
    }
    d
}

/// Full FD verification of one NLP at v.
pub(super) fn check_nlp(nlp: &mut dyn Nlp, v: &[f64], seed: u64, second_differences: bool) -> R {
    let (nv, ng) = (nlp.n_vars(), nlp.n_cons());
    let mut rng = Rng::new(seed);
    let sigma = 0.5 + rng.uniform();
    let lambda = rng.normals(ng, 1.0);

    // Gradient and Jacobian.
    let mut grad = vec![0.0; nv];
    let mut jac = vec![0.0; nlp.jac_sparsity().nnz()];
    nlp.eval_grad_jac(v, &mut grad, &mut jac)?;
    let fd_g = fd_gradient(
        &mut |x: &[f64]| {
            let mut g = vec![0.0; ng];
            nlp.eval_f_g(x, &mut g).unwrap_or(f64::NAN)
        },
        v,
        1e-6,
    );
    let eg = rel_err(&grad, &fd_g);
    assert!(eg < 1e-7, "gradient error {eg}");
    let fd_j = fd_jacobian(
        &mut |x: &[f64], g: &mut [f64]| {
            if nlp.eval_f_g(x, g).is_err() {
                g.fill(f64::NAN);
            }
        },
        v,
        ng,
        1e-6,
    );
    let sp = nlp.jac_sparsity().clone();
    let dj = sp.to_dense(&jac);
    let ej = rel_err(&dj, &fd_j);
    assert!(ej < 1e-7, "jacobian error {ej}");
    // Exact pattern: every FD nonzero is listed, every listed entry is nonzero.
    let mut listed = vec![false; ng * nv];
    for (&r, &c) in sp.rows.iter().zip(&sp.cols) {
        listed[r * nv + c] = true;
    }
    for k in 0..ng * nv {
        assert!(
            listed[k] || fd_j[k].abs() < 1e-9,
            "jacobian nonzero outside the pattern at {:?}",
            (k / nv, k % nv)
        );
        assert!(
            !listed[k] || fd_j[k].abs() > 1e-12,
            "structural zero in the pattern at {:?}",
            (k / nv, k % nv)
        );
    }

    // Hessian against FD of the analytic Lagrangian gradient.
    let hsp = nlp.hess_sparsity().clone();
    let mut hv = vec![0.0; hsp.nnz()];
    nlp.eval_hess(v, sigma, &lambda, &mut hv)?;
    let hd = dense_sym_from_lower(&hsp, &hv);
    let fd_h = fd_jacobian(
        &mut |x: &[f64], out: &mut [f64]| match lagrangian_gradient(nlp, x, sigma, &lambda) {
            Ok(g) => out.copy_from_slice(&g),
            Err(_) => out.fill(f64::NAN),
        },
        v,
        nv,
        1e-6,
    );
    let eh = rel_err(&hd, &fd_h);
    eprintln!("errors: grad {eg:.1e} jac {ej:.1e} hess {eh:.1e}");
    assert!(eh < 1e-6, "hessian error (vs FD of the gradient) {eh}");
    let mut hl = vec![false; nv * nv];
    for (&r, &c) in hsp.rows.iter().zip(&hsp.cols) {
        hl[r * nv + c] = true;
        hl[c * nv + r] = true;
    }
    for k in 0..nv * nv {
        assert!(
            hl[k] || fd_h[k].abs() < 1e-8,
            "hessian nonzero outside the pattern at {:?}: {}",
            (k / nv, k % nv),
            fd_h[k]
        );
    }
    if second_differences {
        let fd_h2 = fd_hessian(
            &mut |x: &[f64]| lagrangian(nlp, x, sigma, &lambda).unwrap_or(f64::NAN),
            v,
            1e-4,
        );
        let e2 = rel_err(&hd, &fd_h2);
        // Round-off of second differences: ≈ ε |L| / h² (the slack penalty makes |L| large).
        let l0 = lagrangian(nlp, v, sigma, &lambda)?.abs();
        let tol = 1e-6 + 1e-7 * l0;
        assert!(
            e2 < tol,
            "hessian error (vs second differences of values) {e2} > {tol}"
        );
    }

    // eval_all equals the separate calls; fresh point, then cached point.
    let mut out = Evaluation::new(&*nlp);
    let w: Vec<f64> = v.iter().map(|x| x * 1.01).collect();
    let mut g1 = vec![0.0; ng];
    let f1 = nlp.eval_f_g(&w, &mut g1)?;
    nlp.eval_all(v, sigma, &lambda, &mut out)?;
    let mut g0 = vec![0.0; ng];
    let f0 = nlp.eval_f_g(v, &mut g0)?;
    assert_eq!(out.f, f0);
    assert_eq!(out.g, g0);
    assert_eq!(out.grad, grad);
    assert_eq!(out.jac, jac);
    assert_eq!(out.hess, hv);
    nlp.eval_all(&w, sigma, &lambda, &mut out)?;
    assert_eq!(out.f, f1);
    assert_eq!(out.g, g1);
    Ok(())
}

#[test]
fn tanh_mlp_derivatives_match_fd() -> R {
    let m = TanhMlp::random(&[4, 5, 3, 2], 1.5, 3);
    let mut rng = Rng::new(1);
    let n = 3;
    let x = rng.normals(n * 4, 1.0);
    let lam = rng.normals(n * 2, 1.0);
    let mut y = vec![0.0; n * 2];
    let mut jac = vec![0.0; n * 8];
    let mut hess = vec![0.0; n * 16];
    m.forward_jacobian(&x, n, &mut y, &mut jac)?;
    m.hessian_contracted(&x, n, &lam, &mut hess)?;
    for s in 0..n {
        let xs = &x[4 * s..4 * s + 4];
        let fj = fd_jacobian(
            &mut |z: &[f64], out: &mut [f64]| {
                let _ = m.forward(z, 1, out);
            },
            xs,
            2,
            1e-6,
        );
        assert!(rel_err(&jac[8 * s..8 * s + 8], &fj) < 1e-8);
        let l = &lam[2 * s..2 * s + 2];
        let fh = fd_hessian(
            &mut |z: &[f64]| {
                let mut o = [0.0; 2];
                let _ = m.forward(z, 1, &mut o);
                o[0] * l[0] + o[1] * l[1]
            },
            xs,
            1e-4,
        );
        assert!(rel_err(&hess[16 * s..16 * s + 16], &fh) < 1e-6);
    }
    assert!(m.forward(&x[..3], 1, &mut y[..2]).is_err());
    Ok(())
}

#[test]
fn gem_equality_derivatives() -> R {
    let mut ocp = sample_ocp(SampleKind::Gem, CovarianceMode::Equality, 1)?;
    let v = random_sample_point(&ocp, 0.5, 2);
    check_nlp(&mut ocp, &v, 3, true)
}

#[test]
fn gem_frobenius_derivatives() -> R {
    let mut ocp = sample_ocp(
        SampleKind::Gem,
        CovarianceMode::Frobenius { weight: 3.0 },
        4,
    )?;
    let v = random_sample_point(&ocp, 0.5, 5);
    check_nlp(&mut ocp, &v, 6, true)
}

/// The GEM NLP's exact derivatives with the energy and Laplacian kernels, both pair terms
/// (the Gaussian's are checked above): central differences of values, gradients and the
/// Lagrangian's second differences. A smoothing ε = 0.05 away from the default.
#[test]
fn gem_kernel_derivatives() -> R {
    for (k, kernel) in [MmdKernel::Energy, MmdKernel::Laplacian]
        .into_iter()
        .enumerate()
    {
        for (p, pair) in [PairTerm::Paper, PairTerm::Product].into_iter().enumerate() {
            let seed = 130 + 10 * (2 * k + p) as u64;
            let mut ocp = sample_ocp(SampleKind::Gem, CovarianceMode::Equality, seed)?;
            let mut cfg = ocp.config().clone();
            cfg.kernel = kernel;
            cfg.kernel_smoothing = 0.05;
            cfg.pair_term = pair;
            let (x0, xr, ut) = ocp.parameters();
            let (x0, xr, ut) = (x0.to_vec(), xr.to_vec(), ut.to_vec());
            let (f, g) = small_models(seed);
            let sets = random_sample_sets(3, 5, 3, 7, 4, 2, seed + 3)?;
            ocp = SampleOcp::new(cfg, f, g, sets)?;
            ocp.set_parameters(&x0, &xr, &ut)?;
            let v = random_sample_point(&ocp, 0.5, seed + 1);
            eprintln!("{kernel:?} {pair:?}");
            check_nlp(&mut ocp, &v, seed + 2, true)?;
        }
    }
    Ok(())
}

/// The kernel reaches every stage with its parameters: the GEM objective with kernel k minus
/// the Gaussian one is Σ_stages (MMD²_k − MMD²_gauss) of the stages' samples, evaluated here
/// from the closed forms (h = 1.3, δ = ε h), product pair term and weights A[0, :].
#[test]
fn gem_kernel_value_matches_direct_formula() -> R {
    let (f, g) = small_models(150);
    let sets = random_sample_sets(3, 5, 3, 9, 4, 2, 151)?;
    let (h, eps) = (1.3, 0.07);
    let delta = eps * h;
    let phi = |kernel: MmdKernel, s: f64| {
        let r = (s + delta * delta).sqrt();
        match kernel {
            MmdKernel::Gaussian => (-s / (2.0 * h * h)).exp(),
            MmdKernel::Energy => (delta - r) / h,
            MmdKernel::Laplacian => (-(r - delta) / h).exp(),
        }
    };
    let eval = |kernel: MmdKernel| -> crate::Result<(f64, Vec<Vec<f64>>)> {
        let mut cfg = SampleOcpConfig::new(SampleKind::Gem, boxes());
        cfg.bandwidth = h;
        cfg.kernel = kernel;
        cfg.kernel_smoothing = eps;
        cfg.pair_term = PairTerm::Product;
        let mut ocp = SampleOcp::new(cfg, f.clone(), g.clone(), sets.clone())?;
        ocp.set_parameters(&[0.2, -0.1, 0.4], &[0.1, 0.0, 0.2], &[0.0, 0.1, -0.1])?;
        let v = random_sample_point(&ocp, 0.4, 152);
        let mut gv = vec![0.0; ocp.n_cons()];
        Ok((ocp.eval_f_g(&v, &mut gv)?, ocp.samples(&v)?))
    };
    let xr = [0.1, 0.0, 0.2];
    let (f_gauss, samples) = eval(MmdKernel::Gaussian)?;
    let all: Vec<&SampleSet> = std::iter::once(&sets.step0).chain(&sets.steps).collect();
    let mmd = |kernel: MmdKernel| {
        let mut total = 0.0;
        for (xs, set) in samples.iter().zip(&all) {
            let n = set.n_draws;
            let a = &set.projection[..n];
            let x = |j: usize| &xs[3 * j..3 * j + 3];
            let d2 = |p: &[f64], q: &[f64]| (0..3).map(|i| (p[i] - q[i]).powi(2)).sum::<f64>();
            total += phi(kernel, 0.0);
            for j in 0..n {
                for z in 0..n {
                    total += a[j] * a[z] * phi(kernel, d2(x(j), x(z)));
                }
                total -= 2.0 * a[j] * phi(kernel, d2(&xr, x(j)));
            }
        }
        total
    };
    for kernel in [MmdKernel::Energy, MmdKernel::Laplacian] {
        let (fk, sk) = eval(kernel)?;
        assert_eq!(sk, samples, "the kernel does not change the samples");
        let want = mmd(kernel) - mmd(MmdKernel::Gaussian);
        assert!(
            (fk - f_gauss - want).abs() <= 1e-12 * want.abs().max(1.0),
            "{kernel:?}: {} vs {want}",
            fk - f_gauss
        );
    }
    Ok(())
}

#[test]
fn pc_equality_derivatives() -> R {
    let mut ocp = sample_ocp(SampleKind::Pc, CovarianceMode::Equality, 7)?;
    let v = random_sample_point(&ocp, 0.5, 8);
    check_nlp(&mut ocp, &v, 9, true)
}

#[test]
fn pc_frobenius_derivatives() -> R {
    let mut ocp = sample_ocp(
        SampleKind::Pc,
        CovarianceMode::Frobenius { weight: 2.0 },
        10,
    )?;
    let v = random_sample_point(&ocp, 0.5, 11);
    check_nlp(&mut ocp, &v, 12, true)
}

#[test]
fn mean_ocp_derivatives() -> R {
    let mut ocp = mean_ocp(13)?;
    let v = Rng::new(14).normals(ocp.n_vars(), 0.5);
    check_nlp(&mut ocp, &v, 15, true)
}

#[test]
fn horizon_one_and_two() -> R {
    for (h, seed) in [(1usize, 20u64), (2, 21)] {
        let (f, g) = small_models(seed);
        let sets = random_sample_sets(h, 4, 3, 6, 3, 2, seed)?;
        for kind in [SampleKind::Gem, SampleKind::Pc] {
            let mut ocp = SampleOcp::new(
                SampleOcpConfig::new(kind, boxes()),
                f.clone(),
                g.clone(),
                sets.clone(),
            )?;
            ocp.set_parameters(&[0.1, -0.2, 0.3], &[0.0, 0.1, -0.1], &[0.2, 0.0, 0.1])?;
            let v = random_sample_point(&ocp, 0.5, seed + 1);
            check_nlp(&mut ocp, &v, seed + 2, false)?;
        }
        let mut m = MeanOcp::new(MeanOcpConfig::new(h, boxes()), f.clone())?;
        let v = Rng::new(seed).normals(m.n_vars(), 0.5);
        check_nlp(&mut m, &v, seed + 3, false)?;
    }
    Ok(())
}

#[test]
fn layout_sizes_and_bounds() -> R {
    let ocp = sample_ocp(SampleKind::Gem, CovarianceMode::Equality, 30)?;
    assert_eq!(ocp.n_vars(), 3 + 21 * 2 + 6);
    assert_eq!(ocp.n_cons(), 21 * 2);
    let b = ocp.bounds();
    assert_eq!(b.lbx.len(), ocp.n_vars());
    assert_eq!(&b.lbx[..3], &boxes().u_lo);
    // L diagonals and slacks are nonnegative.
    for (name, start, len) in ocp.var_layout() {
        if name.starts_with("L_") {
            assert_eq!([b.lbx[start], b.lbx[start + 2], b.lbx[start + 5]], [0.0; 3]);
            assert_eq!(b.lbx[start + 1], f64::NEG_INFINITY);
        }
        if name == "s" {
            assert!(b.lbx[start..start + len].iter().all(|&x| x == 0.0));
        }
    }
    let cons = ocp.con_layout();
    assert_eq!(cons[0], ("mean_1".to_string(), 0, 3));
    assert_eq!(cons[1], ("cov_1".to_string(), 3, 6));
    assert_eq!(cons[2], ("x_hi_1".to_string(), 9, 3));
    assert_eq!(&b.ubg[9..12], &boxes().x_hi);
    assert_eq!(b.ubg[12 + 2], f64::INFINITY);
    assert_eq!(&b.lbg[..9], &[0.0; 9]);
    let f = sample_ocp(
        SampleKind::Gem,
        CovarianceMode::Frobenius { weight: 1.0 },
        30,
    )?;
    assert_eq!(f.n_cons(), 15 * 2);
    let m = mean_ocp(31)?;
    assert_eq!(m.n_vars(), 30);
    assert_eq!(m.n_cons(), 3 + 15 * 3);
    Ok(())
}

#[test]
fn bad_inputs_are_errors() -> R {
    let mut ocp = sample_ocp(SampleKind::Gem, CovarianceMode::Equality, 40)?;
    let mut g = vec![0.0; ocp.n_cons()];
    assert!(ocp.eval_f_g(&[0.0; 3], &mut g).is_err());
    let mut v = random_sample_point(&ocp, 0.5, 41);
    v[4] = f64::NAN;
    assert!(matches!(
        ocp.eval_f_g(&v, &mut g),
        Err(crate::Error::NonFinite { .. })
    ));
    v[4] = 0.0;
    let mut h = vec![0.0; ocp.hess_sparsity().nnz()];
    assert!(ocp.eval_hess(&v, 1.0, &[0.0; 2], &mut h).is_err());
    assert!(ocp.set_parameters(&[0.0; 2], &[0.0; 3], &[0.0; 3]).is_err());
    let (f, dec) = small_models(1);
    let sets = random_sample_sets(3, 5, 3, 7, 4, 2, 1)?;
    let wrong: Arc<dyn BatchModel> = Arc::new(TanhMlp::random(&[5, 3, 3], 1.0, 1));
    assert!(SampleOcp::new(
        SampleOcpConfig::new(SampleKind::Gem, boxes()),
        wrong,
        dec.clone(),
        sets.clone()
    )
    .is_err());
    let mut cfg = SampleOcpConfig::new(SampleKind::Gem, boxes());
    cfg.bandwidth = 0.0;
    assert!(SampleOcp::new(cfg, f.clone(), dec.clone(), sets.clone()).is_err());
    let mut cfg = SampleOcpConfig::new(SampleKind::Pc, boxes());
    cfg.q[1] = 1.0;
    assert!(SampleOcp::new(cfg, f.clone(), dec, sets).is_err());
    let mut m = mean_ocp(42)?;
    assert!(m
        .set_parameters(&[0.0; 3], &[0.0; 3], &[0.0; 3], &[0.0; 5])
        .is_err());
    assert!(cantelli_kappa(0.0).is_err());
    assert!((cantelli_kappa(0.95)? - (0.05f64 / 0.95).sqrt()).abs() < 1e-15);
    // One formula: the default factors are κ(PAPER_EPS), bit for bit.
    let cfg = SampleOcpConfig::new(SampleKind::Gem, boxes());
    assert_eq!(paper_kappa(), cantelli_kappa(PAPER_EPS)?);
    assert_eq!((cfg.kappa_x, cfg.kappa_u), (paper_kappa(), paper_kappa()));
    Ok(())
}

#[test]
fn parameters_invalidate_the_cache() -> R {
    let mut ocp = sample_ocp(SampleKind::Gem, CovarianceMode::Equality, 50)?;
    let v = random_sample_point(&ocp, 0.5, 51);
    let mut g = vec![0.0; ocp.n_cons()];
    let f1 = ocp.eval_f_g(&v, &mut g)?;
    ocp.set_parameters(&[0.3, 0.3, 0.3], &[0.0; 3], &[0.0; 3])?;
    let f2 = ocp.eval_f_g(&v, &mut g)?;
    assert_ne!(f1, f2);
    // A fresh instance at the same parameters agrees with the cached one.
    let mut fresh = sample_ocp(SampleKind::Gem, CovarianceMode::Equality, 50)?;
    fresh.set_parameters(&[0.3, 0.3, 0.3], &[0.0; 3], &[0.0; 3])?;
    assert_eq!(fresh.eval_f_g(&v, &mut g)?, f2);
    Ok(())
}

/// The moments match their definitions: with L = 0, K̃ = 0 every step-i sample is the same,
/// so the step-(i+1) PCE covariance is (Σ_{p≥1} A_p·1)² f̂ f̂ᵀ-like and the mean A_0·1 x̄.
#[test]
fn gem_value_matches_direct_formula() -> R {
    let ocp_cfg = SampleOcpConfig::new(SampleKind::Gem, Boxes::unbounded(&Dims::engine()));
    let (f, g) = small_models(60);
    let sets = random_sample_sets(2, 4, 2, 5, 3, 2, 61)?;
    let mut ocp = SampleOcp::new(ocp_cfg.clone(), f.clone(), g.clone(), sets.clone())?;
    let x0 = [0.2, -0.1, 0.4];
    let xr = [0.1, 0.0, 0.2];
    let ut = [0.0, 0.1, -0.1];
    ocp.set_parameters(&x0, &xr, &ut)?;
    let v = random_sample_point(&ocp, 0.4, 62);
    let mut gv = vec![0.0; ocp.n_cons()];
    let fv = ocp.eval_f_g(&v, &mut gv)?;
    // Direct evaluation.
    let h2 = 2.0 * 2.5f64 * 2.5;
    let k = |a: &[f64], b: &[f64]| (-(0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>() / h2).exp();
    let mmd = |xs: &[Vec<f64>], a0: &[f64]| {
        let n = xs.len();
        let mut m = 1.0;
        for j in 0..n {
            let mut chi = 0.0;
            for z in 0..n {
                if z != j {
                    chi += k(&xs[j], &xs[z]) / (n as f64 - 1.0);
                }
            }
            chi -= 2.0 * k(&xr, &xs[j]);
            m += a0[j] * chi;
        }
        m
    };
    let mut fx = [0.0; 3];
    f.forward(&[x0[0], x0[1], x0[2], v[0], v[1], v[2]], 1, &mut fx)?;
    let s0 = &sets.step0;
    let x1: Vec<Vec<f64>> = (0..s0.n_draws)
        .map(|j| {
            let mut r = [0.0; 2];
            let _ = g.forward(
                &[s0.draws[2 * j], s0.draws[2 * j + 1], x0[0], x0[1]],
                1,
                &mut r,
            );
            vec![fx[0] + r[0], fx[1] + r[1], fx[2]]
        })
        .collect();
    let blk = &v[3..24];
    let l = [
        [blk[3], 0.0, 0.0],
        [blk[4], blk[5], 0.0],
        [blk[6], blk[7], blk[8]],
    ];
    let s1 = &sets.steps[0];
    let x2: Vec<Vec<f64>> = (0..s1.n_draws)
        .map(|j| {
            let d = &s1.draws[5 * j..5 * j + 5];
            let mut xu = [0.0; 6];
            for r in 0..3 {
                xu[r] = blk[r] + (0..3).map(|c| l[r][c] * d[c]).sum::<f64>();
                xu[3 + r] = blk[18 + r] + (0..3).map(|c| blk[9 + 3 * r + c] * d[c]).sum::<f64>();
            }
            let mut y = [0.0; 3];
            let mut rr = [0.0; 2];
            let _ = f.forward(&xu, 1, &mut y);
            let _ = g.forward(&[d[3], d[4], xu[0], xu[1]], 1, &mut rr);
            vec![y[0] + rr[0], y[1] + rr[1], y[2]]
        })
        .collect();
    let quad = |m: &[f64], d: &[f64]| {
        (0..3)
            .map(|a| (0..3).map(|b| d[a] * m[3 * a + b] * d[b]).sum::<f64>())
            .sum::<f64>()
    };
    let du0: Vec<f64> = (0..3).map(|i| v[i] - ut[i]).collect();
    let du1: Vec<f64> = (0..3).map(|i| blk[18 + i] - ut[i]).collect();
    let expect = mmd(&x1, &s0.projection[..s0.n_draws])
        + mmd(&x2, &s1.projection[..s1.n_draws])
        + quad(&ocp_cfg.r, &du0)
        + quad(&ocp_cfg.r, &du1)
        + 1e3 * v[24..30].iter().sum::<f64>();
    assert!(
        (fv - expect).abs() < 1e-12 * expect.abs().max(1.0),
        "{fv} vs {expect}"
    );
    // Accessors: samples and terminal moments at v.
    let smp = ocp.samples(&v)?;
    assert_eq!(smp.len(), 2);
    assert!(
        (smp[0][3 * 2] - x1[2][0]).abs() < 1e-14 && (smp[1][3 * 4 + 2] - x2[4][2]).abs() < 1e-14
    );
    let (tm, tc) = ocp.terminal_moments(&v)?;
    let m0: f64 = (0..s1.n_draws).map(|j| s1.projection[j] * x2[j][0]).sum();
    assert!((tm[0] - m0).abs() < 1e-14);
    assert!((tc[1] - tc[3]).abs() < 1e-15);
    // Mean constraint of step 1.
    for a in 0..3 {
        let m: f64 = (0..s0.n_draws).map(|j| s0.projection[j] * x1[j][a]).sum();
        assert!((gv[a] - (m - blk[a])).abs() < 1e-13);
    }
    // Covariance constraint (1, 0) of step 1.
    let xt = |p: usize, a: usize| {
        (0..s0.n_draws)
            .map(|j| s0.projection[p * s0.n_draws + j] * x1[j][a])
            .sum::<f64>()
    };
    let c10: f64 = (1..s0.n_basis).map(|p| xt(p, 1) * xt(p, 0)).sum();
    assert!((gv[4] - (c10 - l[1][0] * l[0][0])).abs() < 1e-13);
    // State upper chance constraint row 2: x̲_2 + κ sqrt(‖L_2‖² + δ²) − s_2.
    let sig = (l[2][0].powi(2) + l[2][1].powi(2) + l[2][2].powi(2) + 1e-12).sqrt();
    assert!((gv[9 + 2] - (blk[2] + ocp_cfg.kappa_x * sig - v[24 + 2])).abs() < 1e-13);
    Ok(())
}

/// At the paper's sizes (release-speed check in debug is too slow for full FD): directional
/// derivatives of f, g and of the Lagrangian gradient.
#[test]
fn paper_size_directional_derivatives() -> R {
    let (f, g) = paper_models(70);
    let sets = random_sample_sets(4, 20, 10, 45, 21, 2, 71)?;
    for kind in [SampleKind::Gem, SampleKind::Pc] {
        let mut ocp = SampleOcp::new(
            SampleOcpConfig::new(kind, boxes()),
            f.clone(),
            g.clone(),
            sets.clone(),
        )?;
        ocp.set_parameters(&[0.2, -0.3, 0.1], &[0.0, 0.2, 0.0], &[0.1, 0.0, -0.1])?;
        let v = random_sample_point(&ocp, 0.3, 72);
        let mut rng = Rng::new(73);
        let d = rng.normals(ocp.n_vars(), 1.0);
        let lambda = rng.normals(ocp.n_cons(), 1.0);
        let sigma = 0.8;
        let mut out = Evaluation::new(&ocp);
        ocp.eval_all(&v, sigma, &lambda, &mut out)?;
        let h = 1e-6;
        let vp: Vec<f64> = v.iter().zip(&d).map(|(a, b)| a + h * b).collect();
        let vm: Vec<f64> = v.iter().zip(&d).map(|(a, b)| a - h * b).collect();
        let (mut gp, mut gm) = (vec![0.0; ocp.n_cons()], vec![0.0; ocp.n_cons()]);
        let fp = ocp.eval_f_g(&vp, &mut gp)?;
        let fm = ocp.eval_f_g(&vm, &mut gm)?;
        let df: f64 = out.grad.iter().zip(&d).map(|(a, b)| a * b).sum();
        assert!(((fp - fm) / (2.0 * h) - df).abs() < 1e-6 * df.abs().max(1.0));
        let jd = ocp.jac_sparsity().to_dense(&out.jac);
        let nv = ocp.n_vars();
        for r in 0..ocp.n_cons() {
            let a: f64 = (0..nv).map(|c| jd[r * nv + c] * d[c]).sum();
            assert!(
                ((gp[r] - gm[r]) / (2.0 * h) - a).abs() < 1e-6 * a.abs().max(1.0),
                "row {r}"
            );
        }
        let hd = dense_sym_from_lower(ocp.hess_sparsity(), &out.hess);
        let lp = lagrangian_gradient(&mut ocp, &vp, sigma, &lambda)?;
        let lm = lagrangian_gradient(&mut ocp, &vm, sigma, &lambda)?;
        let hdv: Vec<f64> = (0..nv)
            .map(|r| (0..nv).map(|c| hd[r * nv + c] * d[c]).sum())
            .collect();
        let fdv: Vec<f64> = lp
            .iter()
            .zip(&lm)
            .map(|(a, b)| (a - b) / (2.0 * h))
            .collect();
        let e = rel_err(&hdv, &fdv);
        assert!(e < 1e-6, "{kind:?}: hessian-vector error {e}");
    }
    Ok(())
}

/// The real batched [`crate::mlp::Mlp`] through the same checks (and it agrees with the
/// hand-coded test network holding the same weights).
#[test]
fn real_mlp_models() -> R {
    let f = Arc::new(random_mlp(&[6, 5, 4, 3], 1.5, 80)?);
    let g = Arc::new(random_mlp(&[4, 4, 2], 1.5, 81)?);
    let (tf, tg) = (
        TanhMlp::random(&[6, 5, 4, 3], 1.5, 80),
        TanhMlp::random(&[4, 4, 2], 1.5, 81),
    );
    let x = Rng::new(82).normals(12, 1.0);
    let (mut y1, mut y2) = ([0.0; 6], [0.0; 6]);
    f.forward(&x, 2, &mut y1)?;
    tf.forward(&x, 2, &mut y2)?;
    assert!(rel_err(&y1, &y2) < 1e-14);
    let _ = tg;
    let sets = random_sample_sets(3, 5, 3, 7, 4, 2, 83)?;
    for (kind, cov) in [
        (SampleKind::Gem, CovarianceMode::Equality),
        (SampleKind::Pc, CovarianceMode::Frobenius { weight: 2.0 }),
    ] {
        let mut cfg = SampleOcpConfig::new(kind, boxes());
        cfg.covariance = cov;
        cfg.rho = 1.7;
        let mut ocp = SampleOcp::new(cfg, f.clone(), g.clone(), sets.clone())?;
        ocp.set_parameters(&[0.1, 0.2, -0.3], &[0.0, -0.1, 0.1], &[0.2, -0.2, 0.0])?;
        let v = random_sample_point(&ocp, 0.5, 84);
        check_nlp(&mut ocp, &v, 85, false)?;
    }
    let mut m = MeanOcp::new(MeanOcpConfig::new(3, boxes()), f)?;
    let v = Rng::new(86).normals(m.n_vars(), 0.5);
    check_nlp(&mut m, &v, 87, false)
}

/// The sound formulation's settings: product pair term, saturated sample inputs (δ = 0.5 on
/// the test box [−2, 2] of every input).
fn sound(cfg: &mut SampleOcpConfig) {
    cfg.pair_term = PairTerm::Product;
    cfg.saturation = Some(vec![0.5, 0.4, 0.6]);
}

/// Share of the sample inputs of `ocp` at v in the saturation's transitions and beyond (so
/// that a check at v exercises the saturation): (in a transition, clipped).
fn saturation_shares(ocp: &mut SampleOcp, v: &[f64]) -> crate::Result<(f64, f64)> {
    let d = ocp.config().saturation.clone().unwrap_or(vec![0.0; 3]);
    let (lo, hi) = (boxes().u_lo, boxes().u_hi);
    let (mut trans, mut clip, mut n) = (0usize, 0usize, 0usize);
    for st in ocp.sample_inputs(v)? {
        for row in st.chunks_exact(3) {
            for r in 0..3 {
                n += 1;
                assert!(
                    (lo[r]..=hi[r]).contains(&row[r]),
                    "sample input outside the box"
                );
                if row[r] == lo[r] || row[r] == hi[r] {
                    clip += 1;
                } else if row[r] < lo[r] + d[r] || row[r] > hi[r] - d[r] {
                    trans += 1;
                }
            }
        }
    }
    Ok((trans as f64 / n as f64, clip as f64 / n as f64))
}

#[test]
fn sound_formulation_derivatives() -> R {
    for (k, (kind, cov)) in [
        (SampleKind::Gem, CovarianceMode::Equality),
        (SampleKind::Gem, CovarianceMode::Frobenius { weight: 3.0 }),
        (SampleKind::Pc, CovarianceMode::Equality),
        (SampleKind::Pc, CovarianceMode::Frobenius { weight: 2.0 }),
    ]
    .into_iter()
    .enumerate()
    {
        let seed = 90 + 10 * k as u64;
        let (f, g) = small_models(seed);
        let mut cfg = SampleOcpConfig::new(kind, boxes());
        cfg.covariance = cov;
        cfg.rho = 1.7;
        cfg.bandwidth = 1.3;
        sound(&mut cfg);
        // Non-negative weights summing to 1 (the sound estimators' rows 0).
        let mut sets = random_sample_sets(3, 5, 3, 9, 4, 2, seed + 1)?;
        let all = std::iter::once(&mut sets.step0).chain(sets.steps.iter_mut());
        for set in all {
            let n = set.n_draws;
            let a: Vec<f64> = (0..n).map(|j| 1.0 + 0.5 * (j as f64).cos()).collect();
            let t: f64 = a.iter().sum();
            for j in 0..n {
                set.projection[j] = a[j] / t;
            }
        }
        let mut ocp = SampleOcp::new(cfg, f, g, sets)?;
        ocp.set_parameters(&[0.2, -0.3, 0.1], &[0.1, 0.0, -0.2], &[0.3, -0.1, 0.2])?;
        let mut v = random_sample_point(&ocp, 0.5, seed + 2);
        // Large gains and feed-forward inputs near the bounds: many samples saturate.
        for (name, start, len) in ocp.var_layout() {
            if name.starts_with("K_") || (name.starts_with("u_") && name != "u_0") {
                for x in &mut v[start..start + len] {
                    *x *= 3.0;
                }
            }
        }
        let (trans, clip) = saturation_shares(&mut ocp, &v)?;
        eprintln!("{kind:?} {cov:?}: transition {trans:.2}, clipped {clip:.2}");
        assert!(
            trans > 0.05 && clip > 0.05,
            "the check must exercise the saturation"
        );
        check_nlp(&mut ocp, &v, seed + 3, true)?;
    }
    Ok(())
}

/// The sound formulation's objective against a direct evaluation: the product-rule MMD² with
/// weights a, and the input terms through the saturated sample inputs (GEM: the input of the
/// expected applied input; PC: the expected input cost).
#[test]
fn sound_value_matches_direct_formula() -> R {
    let (f, g) = small_models(120);
    let sets = random_sample_sets(2, 4, 2, 6, 3, 2, 121)?;
    let x0 = [0.2, -0.1, 0.4];
    let xr = [0.1, 0.0, 0.2];
    let ut = [0.0, 0.1, -0.1];
    let delta = [0.5, 0.4, 0.6];
    let sat = sample::saturation::Saturation::new(&boxes().u_lo, &boxes().u_hi, &delta)?;
    for kind in [SampleKind::Gem, SampleKind::Pc] {
        let mut cfg = SampleOcpConfig::new(kind, boxes());
        sound(&mut cfg);
        let mut ocp = SampleOcp::new(cfg.clone(), f.clone(), g.clone(), sets.clone())?;
        ocp.set_parameters(&x0, &xr, &ut)?;
        let mut v = random_sample_point(&ocp, 0.4, 122);
        for x in &mut v[3 + 9..3 + 21] {
            *x *= 4.0;
        }
        let mut gv = vec![0.0; ocp.n_cons()];
        let fv = ocp.eval_f_g(&v, &mut gv)?;
        let h2 = 2.0 * 2.5f64 * 2.5;
        let k =
            |a: &[f64], b: &[f64]| (-(0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>() / h2).exp();
        let mmd = |xs: &[Vec<f64>], a: &[f64]| {
            let n = xs.len();
            let mut m = 1.0;
            for j in 0..n {
                for z in 0..n {
                    m += a[j] * a[z] * k(&xs[j], &xs[z]);
                }
                m -= 2.0 * a[j] * k(&xr, &xs[j]);
            }
            m
        };
        let quad = |m: &[f64], y: &[f64], r: &[f64]| {
            (0..3)
                .map(|a| {
                    (0..3)
                        .map(|b| (y[a] - r[a]) * m[3 * a + b] * (y[b] - r[b]))
                        .sum::<f64>()
                })
                .sum::<f64>()
        };
        let mut fx = [0.0; 3];
        f.forward(&[x0[0], x0[1], x0[2], v[0], v[1], v[2]], 1, &mut fx)?;
        let s0 = &sets.step0;
        let x1: Vec<Vec<f64>> = (0..s0.n_draws)
            .map(|j| {
                let mut r = [0.0; 2];
                let _ = g.forward(
                    &[s0.draws[2 * j], s0.draws[2 * j + 1], x0[0], x0[1]],
                    1,
                    &mut r,
                );
                vec![fx[0] + r[0], fx[1] + r[1], fx[2]]
            })
            .collect();
        let blk = &v[3..24];
        let l = [
            [blk[3], 0.0, 0.0],
            [blk[4], blk[5], 0.0],
            [blk[6], blk[7], blk[8]],
        ];
        let s1 = &sets.steps[0];
        let mut us = Vec::new();
        let x2: Vec<Vec<f64>> = (0..s1.n_draws)
            .map(|j| {
                let d = &s1.draws[5 * j..5 * j + 5];
                let mut xu = [0.0; 6];
                for r in 0..3 {
                    xu[r] = blk[r] + (0..3).map(|c| l[r][c] * d[c]).sum::<f64>();
                    let u = blk[18 + r] + (0..3).map(|c| blk[9 + 3 * r + c] * d[c]).sum::<f64>();
                    xu[3 + r] = sat.eval(r, u).0;
                }
                us.push(xu[3..6].to_vec());
                let mut y = [0.0; 3];
                let mut rr = [0.0; 2];
                let _ = f.forward(&xu, 1, &mut y);
                let _ = g.forward(&[d[3], d[4], xu[0], xu[1]], 1, &mut rr);
                vec![y[0] + rr[0], y[1] + rr[1], y[2]]
            })
            .collect();
        let a1 = &s1.projection[..s1.n_draws];
        let slack = 1e3 * v[24..30].iter().sum::<f64>();
        let expect = match kind {
            SampleKind::Gem => {
                let ubar: Vec<f64> = (0..3)
                    .map(|o| (0..us.len()).map(|j| a1[j] * us[j][o]).sum())
                    .collect();
                mmd(&x1, &s0.projection[..s0.n_draws])
                    + mmd(&x2, a1)
                    + quad(&cfg.r, &v[0..3], &ut)
                    + quad(&cfg.r, &ubar, &ut)
                    + slack
            }
            SampleKind::Pc => {
                let lm = [0, 1, 2]
                    .map(|a| [0, 1, 2].map(|b| (0..3).map(|c| l[a][c] * l[b][c]).sum::<f64>()));
                let tr_ql: f64 = (0..3)
                    .map(|a| (0..3).map(|b| cfg.q[3 * a + b] * lm[b][a]).sum::<f64>())
                    .sum();
                let eu: f64 = (0..us.len())
                    .map(|j| a1[j] * quad(&cfg.r, &us[j], &ut))
                    .sum();
                // Terminal PCE moments of the last stage.
                let xh = |p: usize, a: usize| {
                    (0..s1.n_draws)
                        .map(|j| s1.projection[p * s1.n_draws + j] * x2[j][a])
                        .sum::<f64>()
                };
                let mean: Vec<f64> = (0..3).map(|a| xh(0, a)).collect();
                let cov =
                    |a: usize, b: usize| (1..s1.n_basis).map(|p| xh(p, a) * xh(p, b)).sum::<f64>();
                let tr_qt: f64 = (0..3)
                    .map(|a| (0..3).map(|b| cfg.q_t[3 * a + b] * cov(b, a)).sum::<f64>())
                    .sum();
                quad(&cfg.q, &x0, &xr)
                    + quad(&cfg.r, &v[0..3], &ut)
                    + quad(&cfg.q, &blk[0..3], &xr)
                    + tr_ql
                    + eu
                    + quad(&cfg.q_t, &mean, &xr)
                    + tr_qt
                    + slack
            }
        };
        assert!(
            (fv - expect).abs() < 1e-12 * expect.abs().max(1.0),
            "{kind:?}: {fv} vs {expect}"
        );
        // Something saturates, so the check covers the saturation.
        assert!(us.iter().flatten().any(|&u| u == 2.0 || u == -2.0));
        let si = ocp.sample_inputs(&v)?;
        assert_eq!(si.len(), 1);
        assert_eq!(si[0].len(), 3 * s1.n_draws);
        assert_eq!(si[0][3..6], us[1][..]);
    }
    // The covariance jitter ε shifts the diagonal covariance rows by ε, nothing else; the
    // derivatives (constant shift) are those of the FD-checked formulation.
    let mut g0 = vec![0.0; 21];
    let mut g1 = vec![0.0; 21];
    let mut cfg = SampleOcpConfig::new(SampleKind::Gem, boxes());
    sound(&mut cfg);
    let mut a = SampleOcp::new(cfg.clone(), f.clone(), g.clone(), sets.clone())?;
    cfg.jitter = 0.25;
    let mut b = SampleOcp::new(cfg, f.clone(), g.clone(), sets.clone())?;
    for o in [&mut a, &mut b] {
        o.set_parameters(&x0, &xr, &ut)?;
    }
    let v = random_sample_point(&a, 0.4, 123);
    let fa = a.eval_f_g(&v, &mut g0)?;
    let fb = b.eval_f_g(&v, &mut g1)?;
    assert_eq!(fa, fb);
    for (r, (x, y)) in g0.iter().zip(&g1).enumerate() {
        // covariance rows 3..9 in TRI order: (0,0), (1,0), (1,1), (2,0), (2,1), (2,2)
        let shift = if [3, 5, 8].contains(&r) { 0.25 } else { 0.0 };
        assert!((y - x - shift).abs() < 1e-14, "row {r}: {x} vs {y}");
    }
    // Bad saturation widths are errors naming the problem.
    let mut cfg = SampleOcpConfig::new(SampleKind::Gem, boxes());
    cfg.saturation = Some(vec![0.5, 3.0, 0.5]);
    let err = SampleOcp::new(cfg, f.clone(), g.clone(), sets.clone()).err();
    assert!(matches!(err, Some(crate::Error::InvalidArgument(m)) if m.contains("input 1")));
    let mut cfg = SampleOcpConfig::new(SampleKind::Gem, Boxes::unbounded(&Dims::engine()));
    cfg.saturation = Some(vec![0.5; 3]);
    assert!(SampleOcp::new(cfg, f, g, sets).is_err());
    Ok(())
}

/// The stage passes on several threads give the one-thread evaluation bit for bit, for both
/// objectives, both covariance modes and the sound formulation, and bad thread counts are
/// errors.
#[test]
fn threads_give_the_same_bits() -> R {
    let cases = [
        (SampleKind::Gem, CovarianceMode::Equality, false),
        (
            SampleKind::Gem,
            CovarianceMode::Frobenius { weight: 3.0 },
            false,
        ),
        (SampleKind::Pc, CovarianceMode::Equality, true),
        (SampleKind::Gem, CovarianceMode::Equality, true),
        (
            SampleKind::Pc,
            CovarianceMode::Frobenius { weight: 2.0 },
            false,
        ),
    ];
    for (k, (kind, cov, snd)) in cases.into_iter().enumerate() {
        let seed = 300 + 10 * k as u64;
        let (f, g) = small_models(seed);
        let mut cfg = SampleOcpConfig::new(kind, boxes());
        cfg.covariance = cov;
        if snd {
            sound(&mut cfg);
        }
        let sets = random_sample_sets(5, 5, 3, 7, 4, 2, seed + 1)?;
        let mut one = SampleOcp::new(cfg.clone(), f.clone(), g.clone(), sets.clone())?;
        let p = Rng::new(seed + 2).normals(9, 0.5);
        one.set_parameters(&p[0..3], &p[3..6], &p[6..9])?;
        let v = random_sample_point(&one, 0.5, seed + 3);
        let lambda = Rng::new(seed + 4).normals(one.n_cons(), 1.0);
        let mut want = Evaluation::new(&one);
        one.eval_all(&v, 0.7, &lambda, &mut want)?;
        for n in [2, 3, 5] {
            let mut many = SampleOcp::new(cfg.clone(), f.clone(), g.clone(), sets.clone())?;
            many.set_parameters(&p[0..3], &p[3..6], &p[6..9])?;
            many.set_threads(n)?;
            assert_eq!(many.threads(), n);
            let mut got = Evaluation::new(&many);
            many.eval_all(&v, 0.7, &lambda, &mut got)?;
            let bits = |e: &Evaluation| -> Vec<u64> {
                std::iter::once(e.f)
                    .chain(e.g.iter().copied())
                    .chain(e.grad.iter().copied())
                    .chain(e.jac.iter().copied())
                    .chain(e.hess.iter().copied())
                    .map(f64::to_bits)
                    .collect()
            };
            assert_eq!(
                bits(&want),
                bits(&got),
                "{kind:?} {cov:?} sound={snd}, {n} threads"
            );
            let mut g = vec![0.0; many.n_cons()];
            let w: Vec<f64> = v.iter().map(|x| x + 1e-3).collect();
            let mut g1 = vec![0.0; one.n_cons()];
            assert_eq!(
                many.eval_f_g(&w, &mut g)?.to_bits(),
                one.eval_f_g(&w, &mut g1)?.to_bits()
            );
            assert_eq!(g, g1);
        }
        let mut bad = SampleOcp::new(cfg, f, g, sets)?;
        for n in [0, 6] {
            let err = bad.set_threads(n).expect_err("out of range");
            assert!(err.to_string().contains("threads"), "{err}");
        }
        assert_eq!(bad.threads(), 1);
    }
    Ok(())
}
