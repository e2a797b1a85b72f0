//! Golden outputs of the NLPs and MLPs at fixed deterministic points and networks: a guard
//! for refactors that must not move the numbers.
//!
//! Each record (one output of one evaluation) is reduced to its length, two weighted sums and
//! a hash of its bits; the reference is `tests/data/golden.txt`.
//!
//! - By default the weighted sums must agree to 1e-11 relative to `Σ|wᵢxᵢ|` (portable: other
//!   CPUs pick other SIMD kernels and libm, which move the last bits), integer records
//!   (sparsity patterns, layouts) and bounds exactly.
//! - `GEMSMPC_GOLDEN_EXACT=1`: every record bit for bit (on the machine that wrote the file).
//! - `GEMSMPC_GOLDEN_WRITE=1`: rewrites the reference instead of checking.
//! - `GEMSMPC_GOLDEN_DUMP=path`: also writes every value's bits to `path`, for a full diff.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::sync::Arc;

use gemsmpc_core::mlp::{Activation, Mlp, MlpOutputs};
use gemsmpc_core::model::BatchModel;
use gemsmpc_core::ocp::testing::{
    random_sample_point, random_sample_sets, random_sym as sym, test_boxes as boxes, Rng, TanhMlp,
};
use gemsmpc_core::ocp::{
    CovarianceMode, Evaluation, MeanOcp, MeanOcpConfig, Nlp, SampleKind, SampleOcp, SampleOcpConfig,
};
use gemsmpc_core::Result;

const REFERENCE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/golden.txt");

/// One output: floating-point values (compared with a tolerance) or exact ones.
struct Record {
    name: String,
    values: Vec<f64>,
    exact: bool,
}

#[derive(Default)]
struct Recorder(Vec<Record>);

impl Recorder {
    fn float(&mut self, name: impl Into<String>, values: &[f64]) {
        self.0.push(Record {
            name: name.into(),
            values: values.to_vec(),
            exact: false,
        });
    }

    fn exact(&mut self, name: impl Into<String>, values: &[f64]) {
        self.0.push(Record {
            name: name.into(),
            values: values.to_vec(),
            exact: true,
        });
    }

    fn ints(&mut self, name: impl Into<String>, values: &[usize]) {
        let v: Vec<f64> = values.iter().map(|&x| x as f64).collect();
        self.exact(name, &v);
    }

    /// Everything an [`Nlp`] exposes at v: structure, then the values by every entry point
    /// (the per-point cache makes the order of calls matter, so it is part of the record).
    fn nlp(
        &mut self,
        tag: &str,
        nlp: &mut dyn Nlp,
        v1: &[f64],
        v2: &[f64],
        seed: u64,
    ) -> Result<()> {
        let (nv, ng) = (nlp.n_vars(), nlp.n_cons());
        self.ints(format!("{tag}/sizes"), &[nv, ng]);
        for (what, sp) in [("jac", nlp.jac_sparsity()), ("hess", nlp.hess_sparsity())] {
            self.ints(format!("{tag}/{what}_rows"), &sp.rows);
            self.ints(format!("{tag}/{what}_cols"), &sp.cols);
            self.ints(format!("{tag}/{what}_colptr"), &sp.colptr);
        }
        let b = nlp.bounds();
        for (what, x) in [
            ("lbx", &b.lbx),
            ("ubx", &b.ubx),
            ("lbg", &b.lbg),
            ("ubg", &b.ubg),
        ] {
            self.exact(format!("{tag}/{what}"), x);
        }
        for (what, layout) in [("var", nlp.var_layout()), ("con", nlp.con_layout())] {
            let flat: Vec<usize> = layout.iter().flat_map(|(_, s, l)| [*s, *l]).collect();
            self.ints(format!("{tag}/{what}_layout"), &flat);
        }
        let mut rng = Rng::new(seed);
        let lam1 = rng.normals(ng, 1.0);
        let lam2 = rng.normals(ng, 0.5);
        let mut g = vec![0.0; ng];
        let mut grad = vec![0.0; nv];
        let mut jac = vec![0.0; nlp.jac_sparsity().nnz()];
        let mut hess = vec![0.0; nlp.hess_sparsity().nnz()];
        // Values first, then the Hessian on the value-level cache, then the first derivatives.
        let f = nlp.eval_f_g(v1, &mut g)?;
        self.float(format!("{tag}/v1/f"), &[f]);
        self.float(format!("{tag}/v1/g"), &g);
        nlp.eval_hess(v1, 0.7, &lam1, &mut hess)?;
        self.float(format!("{tag}/v1/hess"), &hess);
        nlp.eval_grad_jac(v1, &mut grad, &mut jac)?;
        self.float(format!("{tag}/v1/grad"), &grad);
        self.float(format!("{tag}/v1/jac"), &jac);
        nlp.eval_hess(v1, 1.3, &lam2, &mut hess)?;
        self.float(format!("{tag}/v1/hess2"), &hess);
        // A fresh point through eval_all, with σ = 1 and σ = 0 (the branches that skip terms).
        let mut out = Evaluation::new(&*nlp);
        for (k, sigma) in [(0, 1.0), (1, 0.0)] {
            nlp.eval_all(v2, sigma, &lam1, &mut out)?;
            self.float(format!("{tag}/v2/{k}/f"), &[out.f]);
            self.float(format!("{tag}/v2/{k}/g"), &out.g);
            self.float(format!("{tag}/v2/{k}/grad"), &out.grad);
            self.float(format!("{tag}/v2/{k}/jac"), &out.jac);
            self.float(format!("{tag}/v2/{k}/hess"), &out.hess);
        }
        // Zero multipliers: only the objective's Hessian.
        nlp.eval_hess(v2, 1.0, &vec![0.0; ng], &mut hess)?;
        self.float(format!("{tag}/v2/hess_objective"), &hess);
        Ok(())
    }

    fn sample_extras(&mut self, tag: &str, ocp: &mut SampleOcp, v: &[f64]) -> Result<()> {
        let (m, c) = ocp.terminal_moments(v)?;
        self.float(format!("{tag}/terminal_mean"), &m);
        self.float(format!("{tag}/terminal_cov"), &c);
        for (s, x) in ocp.samples(v)?.iter().enumerate() {
            self.float(format!("{tag}/samples_{s}"), x);
        }
        Ok(())
    }
}

/// An [`Mlp`] with the weights of [`TanhMlp::random`] and the given hidden activation.
fn mlp(sizes: &[usize], scale: f64, seed: u64, hidden: Activation) -> Result<Mlp> {
    let t = TanhMlp::random(sizes, scale, seed);
    let nl = sizes.len() - 1;
    let (w, b): (Vec<_>, Vec<_>) = (0..nl)
        .map(|l| {
            let (w, b) = t.layer(l);
            (w.to_vec(), b.to_vec())
        })
        .unzip();
    let mut acts = vec![hidden; nl];
    acts[nl - 1] = Activation::Identity;
    Mlp::new(sizes, w, b, acts)
}

type Models = (Arc<dyn BatchModel>, Arc<dyn BatchModel>);

fn small_tanh(seed: u64) -> Models {
    (
        Arc::new(TanhMlp::random(&[6, 5, 4, 3], 1.5, seed)),
        Arc::new(TanhMlp::random(&[4, 4, 2], 1.5, seed + 1)),
    )
}

fn paper_silu(seed: u64) -> Result<Models> {
    Ok((
        Arc::new(mlp(&[6, 32, 32, 3], 1.0, seed, Activation::Silu)?),
        Arc::new(mlp(&[4, 30, 30, 30, 2], 1.0, seed + 1, Activation::Silu)?),
    ))
}

fn sample_cases(rec: &mut Recorder) -> Result<()> {
    let kinds = [(SampleKind::Gem, "gem"), (SampleKind::Pc, "pc")];
    let covs = [
        (CovarianceMode::Equality, "eq"),
        (CovarianceMode::Frobenius { weight: 2.0 }, "frob"),
    ];
    // Small hand-coded networks, every option away from its default.
    for (kind, kn) in kinds {
        for (cov, cn) in covs {
            let (f, g) = small_tanh(10);
            let mut rng = Rng::new(17);
            let mut cfg = SampleOcpConfig::new(kind, boxes());
            cfg.covariance = cov;
            cfg.kappa_x = 0.7;
            cfg.kappa_u = 0.4;
            cfg.rho = 1.7;
            cfg.bandwidth = 1.3;
            cfg.q = sym(&mut rng, 2.0);
            cfg.r = sym(&mut rng, 1.0);
            cfg.q_t = sym(&mut rng, 3.0);
            let sets = random_sample_sets(3, 5, 3, 7, 4, 2, 13)?;
            let mut ocp = SampleOcp::new(cfg, f, g, sets)?;
            let p = rng.normals(9, 0.5);
            ocp.set_parameters(&p[0..3], &p[3..6], &p[6..9])?;
            let v1 = random_sample_point(&ocp, 0.5, 21);
            let v2 = random_sample_point(&ocp, 0.4, 22);
            let tag = format!("sample/small/{kn}/{cn}");
            rec.nlp(&tag, &mut ocp, &v1, &v2, 23)?;
            rec.sample_extras(&tag, &mut ocp, &v1)?;
        }
    }
    // The paper's sizes with real SiLU networks and the default settings.
    let sets = random_sample_sets(4, 20, 10, 45, 21, 2, 31)?;
    for (kind, kn) in kinds {
        for (cov, cn) in covs {
            let (f, g) = paper_silu(30)?;
            let mut cfg = SampleOcpConfig::new(kind, boxes());
            cfg.covariance = cov;
            let mut ocp = SampleOcp::new(cfg, f, g, sets.clone())?;
            ocp.set_parameters(&[0.2, -0.3, 0.1], &[0.0, 0.2, 0.0], &[0.1, 0.0, -0.1])?;
            let v1 = random_sample_point(&ocp, 0.3, 32);
            let v2 = random_sample_point(&ocp, 0.2, 33);
            let tag = format!("sample/paper/{kn}/{cn}");
            rec.nlp(&tag, &mut ocp, &v1, &v2, 34)?;
            rec.sample_extras(&tag, &mut ocp, &v1)?;
        }
    }
    Ok(())
}

fn mean_cases(rec: &mut Recorder) -> Result<()> {
    let small = small_tanh(40).0;
    let paper = paper_silu(41)?.0;
    for (name, f, horizon) in [
        ("small", small, 4),
        ("paper", paper, 4),
        ("one", small_tanh(42).0, 1),
    ] {
        let mut rng = Rng::new(43);
        let mut cfg = MeanOcpConfig::new(horizon, boxes());
        cfg.rho = 1.7;
        cfg.q = sym(&mut rng, 2.0);
        cfg.r = sym(&mut rng, 1.0);
        cfg.q_t = sym(&mut rng, 3.0);
        let a = rng.normals(6, 0.3);
        cfg.residual_a = vec![a[0], a[1]];
        cfg.residual_b = vec![a[2], a[3], a[4], a[5]];
        let mut ocp = MeanOcp::new(cfg, f)?;
        let p = rng.normals(9 + 12 * (horizon - 1), 0.5);
        ocp.set_parameters(&p[0..3], &p[3..6], &p[6..9], &p[9..])?;
        let v1 = rng.normals(ocp.n_vars(), 0.5);
        let v2 = rng.normals(ocp.n_vars(), 0.4);
        let tag = format!("mean/{name}");
        rec.nlp(&tag, &mut ocp, &v1, &v2, 44)?;
        // The residual setter invalidates the cache.
        ocp.set_residual(&[0.1, -0.2], &[0.3, 0.0, -0.1, 0.2])?;
        let mut out = Evaluation::new(&ocp);
        ocp.eval_all(&v1, 1.0, &vec![0.3; ocp.n_cons()], &mut out)?;
        rec.float(format!("{tag}/residual/f"), &[out.f]);
        rec.float(format!("{tag}/residual/g"), &out.g);
        rec.float(format!("{tag}/residual/grad"), &out.grad);
        rec.float(format!("{tag}/residual/jac"), &out.jac);
        rec.float(format!("{tag}/residual/hess"), &out.hess);
    }
    Ok(())
}

/// The MLP kernels directly: every activation, the fused (n_in ≤ 8) and the column-dot
/// (n_in > 8) tangent paths, batches below, at and above one chunk.
fn mlp_cases(rec: &mut Recorder) -> Result<()> {
    let nets: [(&str, &[usize]); 3] = [
        ("narrow", &[3, 8, 8, 2]),
        ("wide_in", &[10, 16, 12, 3]),
        ("one_layer", &[5, 4]),
    ];
    for (net, sizes) in nets {
        for act in Activation::ALL {
            let m = mlp(sizes, 1.2, 50, act)?;
            let (ni, no) = (m.n_in(), m.n_out());
            for n in [1, 37, 600] {
                let mut rng = Rng::new(51 + n as u64);
                let x = rng.normals(n * ni, 1.0);
                let lam = rng.normals(n * no, 1.0);
                let tag = format!("mlp/{net}/{act}/{n}");
                let mut y = vec![0.0; n * no];
                m.forward(&x, n, &mut y)?;
                rec.float(format!("{tag}/y"), &y);
                let mut jac = vec![0.0; n * no * ni];
                let out = MlpOutputs {
                    jac: Some(&mut jac),
                    ..MlpOutputs::default()
                };
                m.evaluate(&x, n, None, out)?;
                rec.float(format!("{tag}/jac_only"), &jac);
                m.forward_jacobian(&x, n, &mut y, &mut jac)?;
                rec.float(format!("{tag}/jac"), &jac);
                let mut hess = vec![0.0; n * ni * ni];
                m.hessian_contracted(&x, n, &lam, &mut hess)?;
                rec.float(format!("{tag}/hess"), &hess);
                m.forward_jacobian_hessian(&x, n, &lam, &mut y, &mut jac, &mut hess)?;
                rec.float(format!("{tag}/all_y"), &y);
                rec.float(format!("{tag}/all_jac"), &jac);
                rec.float(format!("{tag}/all_hess"), &hess);
            }
        }
    }
    Ok(())
}

/// Deterministic weights of the checksums: not orthogonal to any simple pattern.
fn weight(k: usize) -> f64 {
    1.0 + 0.5 * ((k as f64) * 0.618_033_988_749_895 + 0.3).sin()
}

/// FNV-1a over the bits.
fn hash(values: &[f64]) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for x in values {
        for b in x.to_bits().to_le_bytes() {
            h = (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        }
    }
    h
}

/// (length, Σ wₖxₖ, Σ |wₖxₖ|, hash); non-finite values only enter the hash.
fn summary(values: &[f64]) -> (usize, f64, f64, u64) {
    let (mut s, mut a) = (0.0, 0.0);
    for (k, &x) in values.iter().enumerate() {
        if x.is_finite() {
            s += weight(k) * x;
            a += (weight(k) * x).abs();
        }
    }
    (values.len(), s, a, hash(values))
}

fn render(records: &[Record]) -> String {
    let mut out = String::new();
    for r in records {
        let (n, s, a, h) = summary(&r.values);
        let kind = if r.exact { "exact" } else { "float" };
        writeln!(out, "{} {kind} {n} {s:e} {a:e} {h:016x}", r.name).unwrap();
    }
    out
}

type Reference = BTreeMap<String, (bool, usize, f64, f64, u64)>;

fn parse(text: &str) -> Reference {
    let mut m = BTreeMap::new();
    for line in text.lines().filter(|l| !l.is_empty()) {
        let f: Vec<&str> = line.split(' ').collect();
        assert_eq!(f.len(), 6, "bad reference line {line:?}");
        let h = u64::from_str_radix(f[5], 16).expect("hash");
        let parsed = (
            f[1] == "exact",
            f[2].parse().expect("length"),
            f[3].parse().expect("sum"),
            f[4].parse().expect("abs sum"),
            h,
        );
        m.insert(f[0].to_string(), parsed);
    }
    m
}

#[test]
fn golden_outputs() -> Result<()> {
    let mut rec = Recorder::default();
    sample_cases(&mut rec)?;
    mean_cases(&mut rec)?;
    mlp_cases(&mut rec)?;
    let records = rec.0;
    if let Ok(path) = std::env::var("GEMSMPC_GOLDEN_DUMP") {
        let mut out = String::new();
        for r in &records {
            for (k, x) in r.values.iter().enumerate() {
                writeln!(out, "{} {k} {:016x} {x:e}", r.name, x.to_bits()).unwrap();
            }
        }
        std::fs::write(path, out).expect("write the dump");
    }
    let text = render(&records);
    if std::env::var_os("GEMSMPC_GOLDEN_WRITE").is_some() {
        std::fs::write(REFERENCE, text).expect("write the reference");
        return Ok(());
    }
    let exact_mode = std::env::var_os("GEMSMPC_GOLDEN_EXACT").is_some();
    let reference = parse(&std::fs::read_to_string(REFERENCE).expect("read the reference"));
    let got = parse(&text);
    assert_eq!(
        got.keys().collect::<Vec<_>>(),
        reference.keys().collect::<Vec<_>>(),
        "the set of records changed"
    );
    let mut failures = Vec::new();
    for (name, &(exact, n, s, a, h)) in &got {
        let (_, rn, rs, ra, rh) = reference[name];
        let ok = if exact || exact_mode {
            (n, h) == (rn, rh)
        } else {
            n == rn && (s - rs).abs() <= 1e-11 * a.max(ra) + 1e-300
        };
        if !ok {
            failures.push(format!(
                "{name}: got ({n}, {s:e}, {h:016x}), want ({rn}, {rs:e}, {rh:016x})"
            ));
        }
    }
    assert!(
        failures.is_empty(),
        "{} records differ:\n{}",
        failures.len(),
        failures.join("\n")
    );
    Ok(())
}
