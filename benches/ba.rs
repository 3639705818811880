//! Bundle adjustment on a VO window (10 keyframes × 96 points, every point seen by every
//! frame), a DPVO-sized window (22) and a global problem (200 poses, 20,000 world points).
//! Run with RAYON_NUM_THREADS=1 for the one-core figures quoted in the README.

use criterion::{criterion_group, criterion_main, Criterion};
use mambavo_core::ba::{self, linearize, schur, synthetic, Options};
use std::hint::black_box;

fn bench_ba(c: &mut Criterion) {
    let ten = Options { max_iterations: 10, function_tolerance: 0.0, ..Default::default() };
    for n in [10, 22] {
        let (_, start) = synthetic::window(n, 96, 2, 1.0, 0.0, 1);
        c.bench_function(&format!("window{n}_10_iterations"), |b| {
            b.iter(|| ba::solve(black_box(&start), &ten).unwrap())
        });
        let edges: Vec<_> = start.edges.iter().map(|e| {
            let h = match &start.points { ba::Points::InverseDepth { host, .. } => host[e.point], _ => e.frame };
            (e.point, h, e.frame)
        }).collect();
        let st = schur::Structure::new(n, 2, start.points.len(), &edges);
        c.bench_function(&format!("window{n}_linearize"), |b| {
            b.iter(|| linearize::linearize_all(&start.poses, &start, &start.points, &st, &ten))
        });
        let lins = linearize::linearize_all(&start.poses, &start, &start.points, &st, &ten);
        let rel = linearize::pair_adjoints(&start.poses, &start.points, &st);
        c.bench_function(&format!("window{n}_point_systems"), |b| {
            b.iter(|| schur::point_systems::<1>(&st, &lins, &rel, 1e-4, 1e-9))
        });
        let pts = schur::point_systems::<1>(&st, &lins, &rel, 1e-4, 1e-9);
        c.bench_function(&format!("window{n}_assemble_poses"), |b| {
            b.iter(|| schur::assemble_poses(&st, &lins, &rel))
        });
        c.bench_function(&format!("window{n}_reduce_dense"), |b| {
            b.iter(|| schur::reduce_dense::<1>(&st, schur::assemble_poses(&st, &lins, &rel), &pts, 1e-4, 1e-9))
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
