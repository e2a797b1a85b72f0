//! Both NLPs at dimensions other than the engine's: derivatives against central finite
//! differences (exact patterns), sizes as formulas of the dimensions, and shape errors.

use std::sync::Arc;

use super::testing::*;
use super::tests::check_nlp;
use super::*;
use crate::Error;

type R = crate::Result<()>;

/// The two test plants: (n_x, n_u, residual).
fn test_dims() -> Vec<Dims> {
    vec![
        Dims::new(2, 1, vec![0]).unwrap(),
        Dims::new(4, 2, vec![0, 2, 3]).unwrap(),
    ]
}

/// Small random networks for `dims`: f̂ (n_x + n_u)→5→4→n_x, decoder (n_w + n_r)→4→n_r.
fn models(dims: &Dims, n_w: usize, seed: u64) -> (Arc<TanhMlp>, Arc<TanhMlp>) {
    let (nx, nu, nr) = (dims.nx(), dims.nu(), dims.nr());
    (
        Arc::new(TanhMlp::random(&[nx + nu, 5, 4, nx], 1.5, seed)),
        Arc::new(TanhMlp::random(&[n_w + nr, 4, nr], 1.5, seed + 1)),
    )
}

/// Random parameters (x₀, x_ref, u_trim) for `dims`.
fn params(dims: &Dims, rng: &mut Rng) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let (nx, nu) = (dims.nx(), dims.nu());
    (
        rng.normals(nx, 0.5),
        rng.normals(nx, 0.5),
        rng.normals(nu, 0.5),
    )
}

/// Ones of the sound estimators: non-negative weights summing to one in row 0.
fn positive_weights(sets: &mut SampleSets) {
    let all = std::iter::once(&mut sets.step0).chain(sets.steps.iter_mut());
    for set in all {
        let n = set.n_draws;
        let a: Vec<f64> = (0..n).map(|j| 1.0 + 0.5 * (j as f64).cos()).collect();
        let t: f64 = a.iter().sum();
        for j in 0..n {
            set.projection[j] = a[j] / t;
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn sample_ocp(
    dims: &Dims,
    kind: SampleKind,
    cov: CovarianceMode,
    saturate: bool,
    horizon: usize,
    n_w: usize,
    seed: u64,
) -> crate::Result<SampleOcp> {
    let (f, g) = models(dims, n_w, seed);
    let mut rng = Rng::new(seed + 7);
    let (nx, nu) = (dims.nx(), dims.nu());
    let mut cfg = SampleOcpConfig::with_dims(kind, dims.clone(), test_boxes_for(dims));
    cfg.covariance = cov;
    cfg.kappa_x = 0.7;
    cfg.kappa_u = 0.4;
    cfg.rho = 1.7;
    cfg.bandwidth = 1.3;
    cfg.q = random_sym_n(&mut rng, nx, 2.0);
    cfg.r = random_sym_n(&mut rng, nu, 1.0);
    cfg.q_t = random_sym_n(&mut rng, nx, 3.0);
    let mut sets = random_sample_sets_nx(nx, horizon, 5, 3, 9, 4, n_w, seed + 3)?;
    if saturate {
        cfg.pair_term = PairTerm::Product;
        cfg.saturation = Some((0..nu).map(|r| 0.4 + 0.1 * r as f64).collect());
        positive_weights(&mut sets);
    }
    let mut ocp = SampleOcp::new(cfg, f, g, sets)?;
    let (x0, xr, ut) = params(dims, &mut rng);
    ocp.set_parameters(&x0, &xr, &ut)?;
    Ok(ocp)
}

/// A point of `ocp`; with `saturate`, gains and feed-forward inputs scaled up so that many
/// sample inputs saturate (checked).
fn point(ocp: &mut SampleOcp, saturate: bool, seed: u64) -> crate::Result<Vec<f64>> {
    let mut v = random_sample_point(ocp, 0.5, seed);
    if saturate {
        for (name, start, len) in ocp.var_layout() {
            if name.starts_with("K_") || (name.starts_with("u_") && name != "u_0") {
                for x in &mut v[start..start + len] {
                    *x *= 3.0;
                }
            }
        }
        let b = ocp.config().boxes.clone();
        let (mut edge, mut n) = (0usize, 0usize);
        let nu = ocp.dims().nu();
        for st in ocp.sample_inputs(&v)? {
            for row in st.chunks_exact(nu) {
                for r in 0..nu {
                    n += 1;
                    assert!((b.u_lo[r]..=b.u_hi[r]).contains(&row[r]));
                    if row[r] < b.u_lo[r] + 0.4 || row[r] > b.u_hi[r] - 0.4 {
                        edge += 1;
                    }
                }
            }
        }
        assert!(
            edge as f64 > 0.1 * n as f64,
            "the check must exercise the saturation ({edge} of {n})"
        );
    }
    Ok(v)
}

#[test]
fn sample_ocp_derivatives_at_other_dims() -> R {
    let modes = [
        (SampleKind::Gem, CovarianceMode::Equality),
        (SampleKind::Gem, CovarianceMode::Frobenius { weight: 3.0 }),
        (SampleKind::Pc, CovarianceMode::Equality),
        (SampleKind::Pc, CovarianceMode::Frobenius { weight: 2.0 }),
    ];
    for (d, dims) in test_dims().iter().enumerate() {
        for (k, &(kind, cov)) in modes.iter().enumerate() {
            for saturate in [false, true] {
                let seed = 500 + 100 * d as u64 + 10 * k as u64 + saturate as u64;
                let n_w = 1 + d;
                let mut ocp = sample_ocp(dims, kind, cov, saturate, 3, n_w, seed)?;
                assert_eq!(ocp.n_w(), n_w);
                let v = point(&mut ocp, saturate, seed + 1)?;
                eprintln!("{dims:?} {kind:?} {cov:?} saturation {saturate}");
                check_nlp(&mut ocp, &v, seed + 2, true)?;
            }
        }
    }
    Ok(())
}

#[test]
fn mean_ocp_derivatives_at_other_dims() -> R {
    for (d, dims) in test_dims().iter().enumerate() {
        let seed = 700 + 10 * d as u64;
        let (f, _) = models(dims, 1, seed);
        let mut rng = Rng::new(seed + 1);
        let (nx, nu, nr) = (dims.nx(), dims.nu(), dims.nr());
        let h = 4;
        let mut cfg = MeanOcpConfig::with_dims(dims.clone(), h, test_boxes_for(dims));
        cfg.rho = 1.7;
        cfg.q = random_sym_n(&mut rng, nx, 2.0);
        cfg.r = random_sym_n(&mut rng, nu, 1.0);
        cfg.q_t = random_sym_n(&mut rng, nx, 3.0);
        cfg.residual_a = rng.normals(nr, 0.3);
        cfg.residual_b = rng.normals(nr * nr, 0.3);
        let mut ocp = MeanOcp::new(cfg, f)?;
        let (x0, xr, ut) = params(dims, &mut rng);
        let bo = rng.normals(dims.box_rows() * (h - 1), 0.2);
        ocp.set_parameters(&x0, &xr, &ut, &bo)?;
        let mut v = rng.normals(ocp.n_vars(), 0.5);
        let ns = dims.ns();
        let nv = v.len();
        for x in &mut v[nv - ns..] {
            *x = x.abs();
        }
        check_nlp(&mut ocp, &v, seed + 2, true)?;
    }
    Ok(())
}

/// A residual mean on some states only moves those states: F = f̂ + E_res (a + B x_res).
#[test]
fn mean_ocp_residual_acts_on_its_states() -> R {
    let dims = Dims::new(4, 2, vec![0, 2, 3])?;
    let (f, _) = models(&dims, 1, 3);
    let cfg = MeanOcpConfig::with_dims(dims.clone(), 1, Boxes::unbounded(&dims));
    let mut plain = MeanOcp::new(cfg.clone(), f.clone())?;
    let mut with = MeanOcp::new(cfg, f)?;
    let a = [0.3, -0.2, 0.1];
    let b = [0.5, 0.0, 0.1, 0.0, -0.4, 0.2, 0.3, 0.0, 0.1];
    with.set_residual(&a, &b)?;
    let x0 = [0.2, -0.1, 0.4, 0.3];
    for o in [&mut plain, &mut with] {
        o.set_parameters(&x0, &[0.0; 4], &[0.0; 2], &[])?;
    }
    let v = Rng::new(4).normals(plain.n_vars(), 0.3);
    let (mut g0, mut g1) = (vec![0.0; plain.n_cons()], vec![0.0; with.n_cons()]);
    plain.eval_f_g(&v, &mut g0)?;
    with.eval_f_g(&v, &mut g1)?;
    // Rows of dyn_0: x₁ − F(x₀, u₀); the residual lowers them by a + B x₀,res.
    let xr = [x0[0], x0[2], x0[3]];
    for (k, &state) in [0usize, 2, 3].iter().enumerate() {
        let m = a[k] + (0..3).map(|l| b[3 * k + l] * xr[l]).sum::<f64>();
        assert!((g0[state] - g1[state] - m).abs() < 1e-14);
    }
    assert_eq!(g0[1], g1[1]);
    Ok(())
}

#[test]
fn sizes_are_formulas_of_the_dims() -> R {
    for dims in test_dims() {
        let (nx, nu, nt, ns) = (dims.nx(), dims.nu(), dims.ntri(), dims.ns());
        let nb = nx + nt + nu * nx + nu;
        assert_eq!(dims.nb(), nb);
        for h in [1usize, 2, 4] {
            for eq in [true, false] {
                let cov = if eq {
                    CovarianceMode::Equality
                } else {
                    CovarianceMode::Frobenius { weight: 1.0 }
                };
                let ocp = sample_ocp(&dims, SampleKind::Gem, cov, false, h, 2, 3)?;
                assert_eq!(ocp.n_vars(), nu + nb * (h - 1) + ns);
                let rows = nx + if eq { nt } else { 0 } + 2 * nx + 2 * nu;
                assert_eq!(ocp.n_cons(), rows * (h - 1));
                let total: usize = ocp.var_layout().iter().map(|s| s.2).sum();
                assert_eq!(total, ocp.n_vars());
                let total: usize = ocp.con_layout().iter().map(|s| s.2).sum();
                assert_eq!(total, ocp.n_cons());
                let b = ocp.bounds();
                assert_eq!(b.lbx[..nu], test_boxes_for(&dims).u_lo[..]);
            }
            let (f, _) = models(&dims, 1, 5);
            let m = MeanOcp::new(
                MeanOcpConfig::with_dims(dims.clone(), h, test_boxes_for(&dims)),
                f,
            )?;
            assert_eq!(m.n_vars(), nu + (nx + nu) * (h - 1) + nx + ns);
            assert_eq!(m.n_cons(), nx + (3 * nx + 2 * nu) * (h - 1));
            let total: usize = m.var_layout().iter().map(|s| s.2).sum();
            assert_eq!(total, m.n_vars());
            let total: usize = m.con_layout().iter().map(|s| s.2).sum();
            assert_eq!(total, m.n_cons());
        }
    }
    Ok(())
}

/// `r` is a shape (or argument) error whose message names `needle`.
fn assert_err<T>(r: crate::Result<T>, needle: &str) {
    match r {
        Ok(_) => panic!("expected an error naming {needle:?}"),
        Err(e) => {
            let msg = e.to_string();
            assert!(
                matches!(e, Error::Shape { .. } | Error::InvalidArgument(_)),
                "{msg}"
            );
            assert!(msg.contains(needle), "{msg:?} does not name {needle:?}");
        }
    }
}

#[test]
fn dimension_errors_are_errors() -> R {
    // Dims themselves.
    assert_err(Dims::new(0, 1, vec![0]), "n_x");
    assert_err(Dims::new(2, 0, vec![0]), "n_u");
    assert_err(Dims::new(2, 1, vec![]), "residual");
    assert_err(Dims::new(2, 1, vec![2]), "out of range");
    assert_err(Dims::new(4, 1, vec![2, 1]), "sorted");
    assert_err(Dims::new(4, 1, vec![1, 1]), "unique");

    let dims = Dims::new(4, 2, vec![0, 2, 3])?;
    let (f, g) = models(&dims, 2, 9);
    let sets = || random_sample_sets_nx(4, 3, 5, 3, 9, 4, 2, 10);
    let cfg = || SampleOcpConfig::with_dims(SampleKind::Gem, dims.clone(), test_boxes_for(&dims));
    // Wrong f̂: the engine's 6 → 3 for a 4-state, 2-input plant.
    let wrong_f = Arc::new(TanhMlp::random(&[6, 4, 3], 1.0, 1));
    assert_err(
        SampleOcp::new(cfg(), wrong_f.clone(), g.clone(), sets()?),
        "n_x + n_u",
    );
    assert_err(
        MeanOcp::new(
            MeanOcpConfig::with_dims(dims.clone(), 3, test_boxes_for(&dims)),
            wrong_f,
        ),
        "n_x + n_u",
    );
    // Decoder too narrow (no latent input) and of the wrong output width.
    let narrow = Arc::new(TanhMlp::random(&[3, 4, 3], 1.0, 2));
    assert_err(
        SampleOcp::new(cfg(), f.clone(), narrow, sets()?),
        "n_w >= 1",
    );
    let wide_out = Arc::new(TanhMlp::random(&[4, 4, 2], 1.0, 2));
    assert_err(SampleOcp::new(cfg(), f.clone(), wide_out, sets()?), "n_r");
    // Draws of the wrong width for this n_x.
    let engine_sets = random_sample_sets(3, 5, 3, 9, 4, 2, 10)?;
    assert_err(
        SampleOcp::new(cfg(), f.clone(), g.clone(), engine_sets),
        "n_x + n_w",
    );
    // A box of the wrong length.
    let mut c = cfg();
    c.boxes.x_hi = vec![1.0; 3];
    assert_err(
        SampleOcp::new(c, f.clone(), g.clone(), sets()?),
        "(4,) = (n_x,)",
    );
    let mut c = cfg();
    c.boxes.u_lo = vec![-1.0; 3];
    assert_err(
        SampleOcp::new(c, f.clone(), g.clone(), sets()?),
        "(2,) = (n_u,)",
    );
    // Weights and saturation of the wrong size.
    let mut c = cfg();
    c.q = identity(3);
    assert_err(SampleOcp::new(c, f.clone(), g.clone(), sets()?), "n_x");
    let mut c = cfg();
    c.saturation = Some(vec![0.5; 3]);
    assert_err(SampleOcp::new(c, f.clone(), g.clone(), sets()?), "n_u");
    // The engine's constructor with this plant's models: an error, not a panic.
    assert_err(
        SampleOcp::new(
            SampleOcpConfig::new(SampleKind::Pc, test_boxes()),
            f.clone(),
            g.clone(),
            sets()?,
        ),
        "n_x + n_u",
    );
    // Parameters.
    let mut ocp = SampleOcp::new(cfg(), f.clone(), g, sets()?)?;
    assert_err(
        ocp.set_parameters(&[0.0; 3], &[0.0; 4], &[0.0; 2]),
        "x0: expected shape (4,) = (n_x,), got (3,)",
    );
    assert_err(
        ocp.set_parameters(&[0.0; 4], &[0.0; 4], &[0.0; 3]),
        "u_trim: expected shape (2,) = (n_u,), got (3,)",
    );
    let mut m = MeanOcp::new(
        MeanOcpConfig::with_dims(dims.clone(), 3, test_boxes_for(&dims)),
        f,
    )?;
    assert_err(m.set_residual(&[0.0; 2], &[0.0; 9]), "n_r");
    assert_err(m.set_residual(&[0.0; 3], &[0.0; 4]), "n_r");
    assert_err(
        m.set_parameters(&[0.0; 4], &[0.0; 4], &[0.0; 2], &[0.0; 12]),
        "2 n_x + 2 n_u",
    );
    Ok(())
}
