//! MLP kernels at the OCP's sizes: 155 samples (20 + 3×45) through the paper's decoder
//! 4 → 30 → 30 → 30 → 2 and a 6 → 30 → 30 → 3 prediction model, plus the raw faer GEMM
//! rate at the same shapes (the arithmetic bound).
//!
//! Run: `cargo bench -p gemsmpc-core --bench mlp`. The flop counts per sample of each
//! kernel are printed first; divide by the median time for the achieved rate. Throughput
//! is in samples (155 per call); ns/sample = median time / 155.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use gemsmpc_core::mlp::{Activation, Mlp, MlpWorkspace};
use gemsmpc_core::model::BatchModel;

const N: usize = 155;

struct Lcg(u64);

impl Lcg {
    fn sym(&mut self, a: f64) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        a * (2.0 * ((self.0 >> 11) as f64) / ((1u64 << 53) as f64) - 1.0)
    }
    fn vec(&mut self, len: usize, a: f64) -> Vec<f64> {
        (0..len).map(|_| self.sym(a)).collect()
    }
}

fn model(dims: &[usize], hidden: Activation, seed: u64) -> Mlp {
    let mut g = Lcg(seed);
    let nl = dims.len() - 1;
    let w = (0..nl)
        .map(|l| g.vec(dims[l] * dims[l + 1], 1.5 / (dims[l] as f64).sqrt()))
        .collect();
    let b = (0..nl).map(|l| g.vec(dims[l + 1], 0.3)).collect();
    let mut acts = vec![hidden; nl];
    acts[nl - 1] = Activation::Identity;
    Mlp::new(dims, w, b, acts).expect("valid model")
}

/// Flops (a multiply-add = 2) of the GEMM-like work of each kernel as implemented, for
/// hidden layers with curvature and an Identity output; activations excluded.
fn flops(dims: &[usize], n: usize) -> (f64, f64, f64) {
    let nl = dims.len() - 1;
    let (ni, no) = (dims[0], dims[nl]);
    let np = ni * (ni + 1) / 2;
    let prod = |a: usize, b: usize| -> usize { (a..b).map(|l| dims[l] * dims[l + 1]).sum() };
    let fwd = 2 * prod(0, nl);
    // Reverse mode: n_out adjoint rows per sample through W_{L-1}·W_{L-2} (one precomputed
    // wide product) and then W_{L-3..0}.
    let jac = fwd + 2 * no * prod(0, nl - 1);
    // Hessian: forward; vector adjoints through W_{L-1..1}; tangents ∇z_1..∇z_{L-2}
    // (n_in rows per sample); the first layer's term as a GEMM with the d_1 × n_in(n_in+1)/2
    // pair products; the fused pass (n_in products + n_in(n_in+1)/2 FMAs per hidden unit of
    // layers 1..L-2, plus the σ' scaling of the tangents that feed a GEMM).
    let hidden_after_first: usize = dims[2..nl].iter().sum();
    let scaled: usize = dims[2..nl.saturating_sub(1)].iter().sum();
    let hess = fwd
        + 2 * prod(1, nl)
        + 2 * ni * prod(1, nl - 1)
        + 2 * dims[1] * np
        + hidden_after_first * (ni + 2 * np)
        + ni * scaled;
    ((fwd * n) as f64, (jac * n) as f64, (hess * n) as f64)
}

fn bench_model(c: &mut Criterion, name: &str, dims: &[usize], acts: &[Activation]) {
    let (f, j, h) = flops(dims, N);
    eprintln!(
        "{name} {dims:?}: flops/sample forward {:.0}, jacobian {:.0}, hessian {:.0}",
        f / N as f64,
        j / N as f64,
        h / N as f64
    );
    let mut group = c.benchmark_group(format!("mlp_{name}"));
    group.throughput(Throughput::Elements(N as u64));
    let mut g = Lcg(7);
    let (ni, no) = (dims[0], dims[dims.len() - 1]);
    let x = g.vec(N * ni, 1.0);
    let lam = g.vec(N * no, 1.0);
    let (mut y, mut jac, mut hess) = (
        vec![0.0; N * no],
        vec![0.0; N * no * ni],
        vec![0.0; N * ni * ni],
    );
    for &act in acts {
        let m = model(dims, act, 42);
        let mut ws = MlpWorkspace::new();
        let a = act.as_str();
        if act == acts[0] {
            group.bench_function(BenchmarkId::new("forward", a), |b| {
                b.iter(|| m.forward_with(&mut ws, black_box(&x), N, &mut y))
            });
            group.bench_function(BenchmarkId::new("forward_jacobian", a), |b| {
                b.iter(|| m.forward_jacobian_with(&mut ws, black_box(&x), N, &mut y, &mut jac))
            });
            // The trait path borrows a pooled workspace (a mutex lock per call).
            group.bench_function(BenchmarkId::new("hessian_contracted_pooled", a), |b| {
                b.iter(|| m.hessian_contracted(black_box(&x), N, &lam, &mut hess))
            });
            group.bench_function(BenchmarkId::new("forward_jacobian_hessian", a), |b| {
                b.iter(|| {
                    m.forward_jacobian_hessian(black_box(&x), N, &lam, &mut y, &mut jac, &mut hess)
                })
            });
        }
        group.bench_function(BenchmarkId::new("hessian_contracted", a), |b| {
            b.iter(|| m.hessian_contracted_with(&mut ws, black_box(&x), N, &lam, &mut hess))
        });
    }
    group.finish();
}

fn mlp_benches(c: &mut Criterion) {
    use Activation::*;
    bench_model(c, "decoder", &[4, 30, 30, 30, 2], &[Tanh, Softplus, Silu]);
    bench_model(c, "predictor", &[6, 30, 30, 3], &[Tanh, Silu]);
}

/// faer's rate at the products the kernels run (rows padded to 160 for 155 samples),
/// column-major operands as in the kernels: `(m, k) · (k, n)`.
fn gemm_benches(c: &mut Criterion) {
    let mut group = c.benchmark_group("gemm");
    let shapes = [
        (160, 4, 30),   // forward, first layer (left factor: x row-major)
        (160, 30, 30),  // forward and vector adjoints, hidden layers
        (160, 30, 2),   // forward, output layer
        (160, 2, 30),   // vector adjoints through the output layer
        (160, 30, 10),  // first-layer Hessian term (n_in(n_in+1)/2 = 10 pairs)
        (160, 30, 120), // ∇z_1 = σ'(z_0) · (W_0 ⊙ W_1), 4 directions × 30
        (640, 30, 30),  // ∇z_2, 4 direction rows per sample
        (160, 30, 60),  // reverse Jacobian: adjoints of a_2 = σ'(z_2) · (W_3 ⊙ W_2)
        (320, 30, 30),  // reverse Jacobian, 2 output rows per sample
        (320, 30, 4),   // reverse Jacobian, last product
    ];
    let mut g = Lcg(3);
    for (m, k, n) in shapes {
        let a = g.vec(m * k, 1.0);
        let w = g.vec(k * n, 1.0);
        let mut d = vec![0.0; m * n];
        group.throughput(Throughput::Elements((2 * m * n * k) as u64));
        group.bench_function(format!("{m}x{k}x{n}"), |b| {
            b.iter(|| {
                matmul(
                    MatMut::from_column_major_slice_mut(&mut d, m, n),
                    Accum::Replace,
                    MatRef::from_column_major_slice(black_box(&a), m, k),
                    MatRef::from_row_major_slice(&w, k, n),
                    1.0,
                    Par::Seq,
                )
            })
        });
    }
    group.finish();
}

fn config() -> Criterion {
    Criterion::default()
        .warm_up_time(std::time::Duration::from_secs(1))
        .measurement_time(std::time::Duration::from_secs(3))
}

criterion_group! {
    name = benches;
    config = config();
    targets = mlp_benches, gemm_benches
}
criterion_main!(benches);
