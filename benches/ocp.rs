//! eval_all of the three NLPs at the paper's sizes (N = 4, 20 + 3×45 samples, P = 10 / 21,
//! f̂ 6→32→32→3 and decoder 4→30→30→30→2 tanh, fixed pseudo-random weights), plus a
//! split into model time and OCP time, and a flop estimate of one eval_all.
//!
//! Run: `cargo bench -p gemsmpc-core --bench ocp`.

use std::hint::black_box;
use std::sync::Arc;

use criterion::{criterion_group, criterion_main, Criterion};
use gemsmpc_core::model::BatchModel;
use gemsmpc_core::ocp::testing::{
    paper_mlps, random_mlp, random_sample_point, random_sample_sets, Rng,
};
use gemsmpc_core::ocp::{
    Boxes, Evaluation, MeanOcp, MeanOcpConfig, Nlp, SampleKind, SampleOcp, SampleOcpConfig,
};

const N: usize = 4;
const N0: usize = 20;
const P0: usize = 10;
const NS: usize = 45;
const P: usize = 21;

fn boxes() -> Boxes {
    Boxes {
        x_lo: vec![-2.0, -2.0, -3.0],
        x_hi: vec![2.0, 2.0, 2.0],
        u_lo: vec![-2.0; 3],
        u_hi: vec![2.0; 3],
    }
}

type Models = (Arc<dyn BatchModel>, Arc<dyn BatchModel>);

fn models() -> Models {
    let (f, g) = paper_mlps(1).expect("paper models");
    (f, g)
}

fn sample_ocp(kind: SampleKind, m: &Models) -> SampleOcp {
    let sets = random_sample_sets(N, N0, P0, NS, P, 2, 2).expect("sample sets");
    let mut ocp = SampleOcp::new(
        SampleOcpConfig::new(kind, boxes()),
        m.0.clone(),
        m.1.clone(),
        sets,
    )
    .expect("ocp");
    ocp.set_parameters(&[0.2, -0.1, 0.3], &[0.0, 0.1, 0.0], &[0.1, 0.0, -0.1])
        .expect("params");
    ocp
}

/// Flop estimate (a multiply and an add count 2) of one GEM / PC eval_all at these sizes:
/// `(models, GEM OCP kernels, PC OCP kernels)`.
///
/// Models, per sample: forward `2 Σ n_l n_{l+1}`, forward-mode Jacobian
/// `2 Σ n_l n_{l+1} n_in`, contracted Hessian (backward sweep plus
/// `Σ_hidden 2 n_l n_in²`). OCP per stage (n samples, nb = 21 block entries, P basis):
/// sample Jacobians `3 n nb`, Z = A𝒥 `2 P n 3nb`, adjoint `2 P n 3`, gradient `2·3n nb`,
/// model-Hessian map `2·36·16 n`, Σ_p Z_pᵀ S Z_p `2·3P nb² + 18 P nb`; GEM adds the kernel
/// matrix `n² (8 + ~30 for exp)`, its gradient `3 n² · 5`, the sample Hessian `6 n² · 7`,
/// W𝒥 `2 (3n)² nb` and 𝒥ᵀ(W𝒥) `2·3n nb²`.
fn flop_estimate(f_sizes: &[usize], g_sizes: &[usize]) -> (f64, f64, f64) {
    let mlp = |s: &[usize], n: f64| {
        let n_in = s[0] as f64;
        let lin: f64 = s.windows(2).map(|w| (w[0] * w[1]) as f64).sum();
        let hid: f64 = s[1..s.len() - 1].iter().map(|&w| w as f64).sum();
        n * (2.0 * lin + 2.0 * lin * n_in + 2.0 * lin + 2.0 * hid * n_in * n_in)
    };
    let samples = (NS * (N - 1)) as f64;
    let model = mlp(f_sizes, samples + 1.0) + mlp(g_sizes, samples);
    let (n, nb, p) = (NS as f64, 21.0, P as f64);
    let common = 3.0 * n * nb
        + 2.0 * p * n * 3.0 * nb
        + 2.0 * p * n * 3.0
        + 2.0 * 3.0 * n * nb
        + 2.0 * 36.0 * 16.0 * n
        + 2.0 * 3.0 * p * nb * nb
        + 18.0 * p * nb;
    let mmd = 38.0 * n * n
        + 15.0 * n * n
        + 42.0 * n * n
        + 2.0 * (3.0 * n).powi(2) * nb
        + 2.0 * 3.0 * n * nb * nb;
    let st = (N - 1) as f64;
    (model, st * (common + mmd), st * common)
}

#[repr(C)]
struct Timespec {
    tv_sec: i64,
    tv_nsec: i64,
}

extern "C" {
    fn clock_gettime(clk: i32, ts: *mut Timespec) -> i32;
}

/// CPU time of this thread in ns (Linux CLOCK_THREAD_CPUTIME_ID; the machine is shared, so
/// wall time is noisy).
fn thread_cpu_ns() -> Option<u64> {
    let mut ts = Timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec to a valid pointer.
    let rc = unsafe { clock_gettime(3, &mut ts) };
    (rc == 0).then(|| ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64)
}

/// Median CPU µs per call of `f` over `rounds` rounds of `reps` calls.
fn cpu_median_us(mut f: impl FnMut(), reps: usize, rounds: usize) -> Option<f64> {
    let mut t = Vec::with_capacity(rounds);
    for _ in 0..rounds {
        let a = thread_cpu_ns()?;
        for _ in 0..reps {
            f();
        }
        let b = thread_cpu_ns()?;
        t.push((b - a) as f64 / reps as f64 / 1e3);
    }
    t.sort_by(|a, b| a.total_cmp(b));
    Some(t[rounds / 2])
}

/// `v` with its first entry moved by one of seven tiny steps (the `k`-th call's), so that the
/// NLP's per-point cache never hits.
fn fresh_point(v: &[f64], k: &mut u64) -> Vec<f64> {
    *k += 1;
    let mut w = v.to_vec();
    w[0] += 1e-9 * (*k % 7) as f64;
    w
}

/// The phase report and the criterion benchmark `eval_all_{name}` of one NLP at (perturbed)
/// `v`; `k` counts the perturbations.
fn bench_eval_all(
    c: &mut Criterion,
    name: &str,
    ocp: &mut dyn Nlp,
    v: &[f64],
    lambda: &[f64],
    k: &mut u64,
) {
    let mut out = Evaluation::new(&*ocp);
    report_phases(name, ocp, v, lambda);
    c.bench_function(&format!("eval_all_{name}"), |b| {
        b.iter(|| {
            let w = fresh_point(v, k);
            ocp.eval_all(black_box(&w), 1.0, lambda, &mut out)
                .expect("eval");
            black_box(out.f)
        })
    });
}

/// CPU medians of the phases of one NLP: f/g at a fresh point, gradient/Jacobian at a fresh
/// point, the Hessian at a cached point, and eval_all at a fresh point.
fn report_phases(name: &str, ocp: &mut dyn Nlp, v: &[f64], lambda: &[f64]) {
    let mut out = Evaluation::new(&*ocp);
    let mut g = vec![0.0; ocp.n_cons()];
    let mut k = 0u64;
    report_cpu(&format!("{name}: eval_f_g"), || {
        let w = fresh_point(v, &mut k);
        ocp.eval_f_g(&w, &mut g).expect("eval");
    });
    report_cpu(&format!("{name}: eval_grad_jac"), || {
        let w = fresh_point(v, &mut k);
        ocp.eval_grad_jac(&w, &mut out.grad, &mut out.jac)
            .expect("eval");
    });
    report_cpu(&format!("{name}: eval_hess (cached point)"), || {
        ocp.eval_hess(v, 1.0, lambda, &mut out.hess).expect("eval");
    });
    report_cpu(&format!("{name}: eval_hess sigma=0 (cached point)"), || {
        ocp.eval_hess(v, 0.0, lambda, &mut out.hess).expect("eval");
    });
    report_cpu(&format!("{name}: eval_all"), || {
        let w = fresh_point(v, &mut k);
        ocp.eval_all(&w, 1.0, lambda, &mut out).expect("eval");
    });
}

/// With `OCP_BENCH_CPU=1` (or a substring of the name), prints the median thread CPU time.
fn report_cpu(name: &str, f: impl FnMut()) {
    let Ok(sel) = std::env::var("OCP_BENCH_CPU") else {
        return;
    };
    if sel != "1" && !name.contains(&sel) {
        return;
    }
    if let Some(us) = cpu_median_us(f, 10, 31) {
        eprintln!("cpu-time median {name}: {us:.1} µs");
    }
}

fn bench(c: &mut Criterion) {
    let m = models();
    let (fm, gm, pm) = flop_estimate(&[6, 32, 32, 3], &[4, 30, 30, 30, 2]);
    eprintln!(
        "flop estimate of eval_all: models {:.2} Mflop; OCP kernels GEM {:.2} / PC {:.2} Mflop; total GEM {:.2}, PC {:.2} Mflop",
        fm / 1e6,
        gm / 1e6,
        pm / 1e6,
        (fm + gm) / 1e6,
        (fm + pm) / 1e6
    );
    for (name, kind) in [("gem", SampleKind::Gem), ("pc", SampleKind::Pc)] {
        let mut ocp = sample_ocp(kind, &m);
        let v = random_sample_point(&ocp, 0.3, 3);
        let lambda = Rng::new(4).normals(ocp.n_cons(), 1.0);
        let mut k = 0u64;
        bench_eval_all(c, name, &mut ocp, &v, &lambda, &mut k);
        let mut g = vec![0.0; ocp.n_cons()];
        c.bench_function(&format!("eval_f_g_{name}"), |b| {
            b.iter(|| {
                let w = fresh_point(&v, &mut k);
                black_box(ocp.eval_f_g(black_box(&w), &mut g).expect("eval"))
            })
        });
        // The same evaluation with the stage passes on two threads (wall time; needs two free
        // cores to mean anything).
        let mut two = sample_ocp(kind, &m);
        two.set_threads(2).expect("threads");
        c.bench_function(&format!("eval_all_{name}_2_threads"), |b| {
            let mut out = Evaluation::new(&two);
            b.iter(|| {
                let w = fresh_point(&v, &mut k);
                two.eval_all(black_box(&w), 1.0, &lambda, &mut out)
                    .expect("eval");
                black_box(out.f)
            })
        });
    }
    {
        let mut ocp = MeanOcp::new(MeanOcpConfig::new(N, boxes()), m.0.clone()).expect("mean ocp");
        ocp.set_parameters(
            &[0.2, -0.1, 0.3],
            &[0.0, 0.1, 0.0],
            &[0.1, 0.0, -0.1],
            &[0.05; 36],
        )
        .expect("params");
        let v = Rng::new(5).normals(ocp.n_vars(), 0.3);
        let lambda = Rng::new(6).normals(ocp.n_cons(), 1.0);
        bench_eval_all(c, "mean", &mut ocp, &v, &lambda, &mut 0);
    }
    // The model share: the batched calls eval_all makes at the sample stages.
    {
        let mut rng = Rng::new(7);
        let xf = rng.normals(NS * 6, 0.5);
        let xg = rng.normals(NS * 4, 0.5);
        let lf = rng.normals(NS * 3, 1.0);
        let lg = rng.normals(NS * 2, 1.0);
        let (mut y, mut j, mut h) = (vec![0.0; NS * 3], vec![0.0; NS * 18], vec![0.0; NS * 36]);
        let (mut yg, mut jg, mut hg) = (vec![0.0; NS * 2], vec![0.0; NS * 8], vec![0.0; NS * 16]);
        report_cpu("models_one_stage_45", || {
            m.0.forward_jacobian(&xf, NS, &mut y, &mut j).expect("f");
            m.0.hessian_contracted(&xf, NS, &lf, &mut h).expect("f");
            m.1.forward_jacobian(&xg, NS, &mut yg, &mut jg).expect("g");
            m.1.hessian_contracted(&xg, NS, &lg, &mut hg).expect("g");
        });
        c.bench_function("models_one_stage_45", |b| {
            b.iter(|| {
                m.0.forward_jacobian(&xf, NS, &mut y, &mut j).expect("f");
                m.0.hessian_contracted(&xf, NS, &lf, &mut h).expect("f");
                m.1.forward_jacobian(&xg, NS, &mut yg, &mut jg).expect("g");
                m.1.hessian_contracted(&xg, NS, &lg, &mut hg).expect("g");
                black_box(h[0] + hg[0])
            })
        });
    }
    // The two MMD-Hessian GEMMs of one stage: W (135×135) · 𝒥 (135×21), then 𝒥ᵀ (W𝒥).
    {
        use faer::{Accum, MatMut, MatRef, Par};
        let mut rng = Rng::new(10);
        let w = rng.normals(135 * 135, 1.0);
        let jc = rng.normals(135 * 21, 1.0);
        let mut wj = vec![0.0; 135 * 21];
        let mut hb = vec![0.0; 21 * 21];
        report_cpu("gemm_w_jcal_135x135x21", || {
            let dst = MatMut::from_row_major_slice_mut(&mut wj, 135, 21);
            let a = MatRef::from_row_major_slice(&w, 135, 135);
            let b = MatRef::from_row_major_slice(&jc, 135, 21);
            faer::linalg::matmul::matmul(dst, Accum::Replace, a, b, 1.0, Par::Seq);
            black_box(&wj);
        });
        report_cpu("gemm_jcalT_wj_21x135x21", || {
            let dst = MatMut::from_row_major_slice_mut(&mut hb, 21, 21);
            let a = MatRef::from_row_major_slice(&jc, 135, 21).transpose();
            let b = MatRef::from_row_major_slice(&wj, 135, 21);
            faer::linalg::matmul::matmul(dst, Accum::Add, a, b, 1.0, Par::Seq);
            black_box(&hb);
        });
    }
    // OCP share: the same NLP with tiny networks (6→2→3, 4→2→2), so the model cost is small.
    {
        let f: Arc<dyn BatchModel> = Arc::new(random_mlp(&[6, 2, 3], 1.0, 8).expect("mlp"));
        let g: Arc<dyn BatchModel> = Arc::new(random_mlp(&[4, 2, 2], 1.0, 9).expect("mlp"));
        let mut ocp = sample_ocp(SampleKind::Gem, &(f, g));
        let v = random_sample_point(&ocp, 0.3, 3);
        let lambda = Rng::new(4).normals(ocp.n_cons(), 1.0);
        bench_eval_all(c, "gem_tiny_models", &mut ocp, &v, &lambda, &mut 0);
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
