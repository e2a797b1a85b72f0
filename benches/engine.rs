//! Virtual engine throughput: f and the plant step over a batch of 10 000 samples.
//!
//! `cargo bench -p gemsmpc-core --bench engine`; time per iteration / 10 000 = ns per sample.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use gemsmpc_core::engine;

const N: usize = 10_000;

/// Deterministic pseudo-random batch (xorshift) covering the state and input boxes.
fn batch() -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let mut s: u64 = 0x9E37_79B9_7F4A_7C15;
    let mut uni = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut x = Vec::with_capacity(3 * N);
    let mut u = Vec::with_capacity(3 * N);
    let mut w = Vec::with_capacity(2 * N);
    for _ in 0..N {
        for i in 0..3 {
            x.push(engine::STATE_LOW[i] + uni() * (engine::STATE_HIGH[i] - engine::STATE_LOW[i]));
            u.push(engine::INPUT_LOW[i] + uni() * (engine::INPUT_HIGH[i] - engine::INPUT_LOW[i]));
        }
        // Box–Muller.
        let (a, b) = (uni().max(1e-300), uni());
        let r = (-2.0 * a.ln()).sqrt();
        let t = 2.0 * std::f64::consts::PI * b;
        w.push(r * t.cos());
        w.push(r * t.sin());
    }
    (x, u, w)
}

fn bench_engine(c: &mut Criterion) {
    let (x, u, w) = batch();
    // Build the centring table outside the measurement.
    let _ = engine::centring(0.5);
    let mut g = c.benchmark_group("engine_batch_10k");
    g.throughput(Throughput::Elements(N as u64));
    let mut out = vec![0.0; 3 * N];
    g.bench_function("f", |bch| {
        bch.iter(|| engine::f_batch(black_box(&x), black_box(&u), N, &mut out))
    });
    let mut r = vec![0.0; 2 * N];
    let x2: Vec<f64> = x.chunks_exact(3).flat_map(|c| [c[0], c[1]]).collect();
    g.bench_function("residual", |bch| {
        bch.iter(|| engine::residual_batch(black_box(&x2), black_box(&w), N, &mut r))
    });
    let mut mf = vec![false; N];
    g.bench_function("step", |bch| {
        bch.iter(|| {
            engine::step_batch(
                black_box(&x),
                black_box(&u),
                black_box(&w),
                N,
                &mut out,
                &mut mf,
            )
        })
    });
    g.finish();
}

criterion_group!(benches, bench_engine);
criterion_main!(benches);
