use criterion::{criterion_group, criterion_main, Criterion};
use mambavo_core::lie::{self, Sim3, Vector7, SE3};
use nalgebra::Vector6;
use std::hint::black_box;

fn bench_lie(c: &mut Criterion) {
    let xi = Vector6::new(0.1, -0.2, 0.3, 0.4, -0.5, 0.6);
    let zeta = Vector7::from_column_slice(&[0.1, -0.2, 0.3, 0.4, -0.5, 0.6, 0.2]);
    let t = SE3::exp(&xi);
    c.bench_function("se3_exp", |b| b.iter(|| SE3::exp(black_box(&xi))));
    c.bench_function("se3_log", |b| b.iter(|| black_box(&t).log()));
    c.bench_function("se3_left_jacobian", |b| b.iter(|| lie::se3_left_jacobian(black_box(&xi))));
    c.bench_function("sim3_exp", |b| b.iter(|| Sim3::exp(black_box(&zeta))));
    c.bench_function("sim3_left_jacobian", |b| {
        b.iter(|| lie::sim3_left_jacobian(black_box(&zeta)))
    });
}

criterion_group!(benches, bench_lie);
criterion_main!(benches);
