//! Bundle adjustment on a VO window (10 keyframes × 96 points, every point seen by every
//! frame), a DPVO-sized window (22) and a global problem (200 poses, 20,000 world points).
//! `*_world_*` are the 3-D-point twins of the windows (host observation as one more edge),
//! the problems `benches/compare_ba.py` gives Ceres. Each `*_10_iterations` runs exactly 10
//! full LM iterations (function tolerance 0, no chord steps), so ms / iteration = time / 10;
//! `*_solve` is a whole solve with the default options (stopping at 1e-10 relative decrease,
//! chord steps on), the figure `compare_ba.py` times.
//! Run with RAYON_NUM_THREADS=1 for the one-core figures quoted in the README.

use criterion::{criterion_group, criterion_main, Criterion};
use mambavo_core::ba::{self, synthetic, Options};
use std::hint::black_box;

fn bench_ba(c: &mut Criterion) {
    let ten = Options { max_iterations: 10, function_tolerance: 0.0, chord_threshold: 0.0, ..Default::default() };
    for n in [10, 22] {
        let (_, start) = synthetic::window(n, 96, 2, 1.0, 0.0, 1);
        let world = synthetic::to_world(&start);
        c.bench_function(&format!("window{n}_10_iterations"), |b| {
            b.iter(|| ba::solve(black_box(&start), &ten).unwrap())
        });
        c.bench_function(&format!("window{n}_world_10_iterations"), |b| {
            b.iter(|| ba::solve(black_box(&world), &ten).unwrap())
        });
        c.bench_function(&format!("window{n}_solve"), |b| {
            b.iter(|| ba::solve(black_box(&start), &Options { max_iterations: 200, ..Default::default() }).unwrap())
        });
        c.bench_function(&format!("window{n}_world_solve"), |b| {
            b.iter(|| ba::solve(black_box(&world), &Options { max_iterations: 200, ..Default::default() }).unwrap())
        });
        // Ten fused linearisation passes (residuals, Jacobians, point and pair sums) and the set-up.
        c.bench_function(&format!("window{n}_linearize"), |b| {
            b.iter(|| ba::repeat_linearization(black_box(&start), 10))
        });
        let world_edges: Vec<_> = world.edges.iter().map(|e| (e.point, e.frame, e.frame)).collect();
        c.bench_function(&format!("window{n}_world_structure"), |b| {
            b.iter(|| ba::schur::Structure::new(n, 2, world.points.len(), black_box(&world_edges)))
        });
        c.bench_function(&format!("window{n}_world_linearize"), |b| {
            b.iter(|| ba::repeat_linearization(black_box(&world), 10))
        });
    }
    let (_, start) = synthetic::global(200, 20000, 1.0, 2);
    let mut group = c.benchmark_group("global");
    group.sample_size(10);
    group.bench_function("global200_solve", |b| b.iter(|| ba::solve(black_box(&start), &Options::default()).unwrap()));
    group.finish();
}

criterion_group!(benches, bench_ba);
criterion_main!(benches);
