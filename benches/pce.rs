//! Offline build of the default PCE projection matrices (online, only `A @ samples` runs).
//!
//! `cargo bench -p gemsmpc-core --bench pce`

use criterion::{criterion_group, criterion_main, Criterion};
use gemsmpc_core::pce::{hermite_basis, multi_indices, projection_matrix, ProjectionMethod};
use std::hint::black_box;

/// Deterministic standard-normal draws (Box–Muller on an LCG); values do not matter here.
fn normals(n: usize, seed: u64) -> Vec<f64> {
    let mut s = seed;
    let mut next = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((s >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    };
    (0..n)
        .map(|_| {
            let (u1, u2) = (next(), next());
            (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let idx0 = multi_indices(2, 3).expect("valid settings");
    let idx = multi_indices(5, 2).expect("valid settings");
    let z0 = normals(20 * 2, 1);
    let z = normals(45 * 5, 2);
    let w0 = [1.0, 0.3, 0.1, 0.03];
    let w = [1.0, 0.3, 0.1];
    // A0 of step 0 and A of a step >= 1, as the default sets build them.
    let a0 = || {
        projection_matrix(
            black_box(&z0),
            20,
            2,
            &idx0,
            200.0,
            &w0,
            ProjectionMethod::Auto,
        )
    };
    let a_step = |method| projection_matrix(black_box(&z), 45, 5, &idx, 2000.0, &w, method);

    c.bench_function("pce/A0 step0 (P=10, n=20)", |b| b.iter(a0));
    for (name, method) in [
        (
            "pce/A step>=1 direct (P=21, n=45)",
            ProjectionMethod::Direct,
        ),
        (
            "pce/A step>=1 woodbury (P=21, n=45)",
            ProjectionMethod::Woodbury,
        ),
    ] {
        c.bench_function(name, |b| b.iter(|| a_step(method)));
    }
    c.bench_function("pce/all default sets (horizon 4)", |b| {
        b.iter(|| {
            let a: Vec<_> = (0..3).map(|_| a_step(ProjectionMethod::Auto)).collect();
            (a0(), a)
        })
    });
    c.bench_function("pce/basis (n=45, P=21)", |b| {
        b.iter(|| hermite_basis(black_box(&z), 45, 5, &idx))
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
