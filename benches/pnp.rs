//! PnP-RANSAC, P3P, the five-point solver and two-view initialisation on synthetic problems
//! (640×480 pinhole, 1 px noise, fixed seeds). The side-by-side comparison with PoseLib and
//! OpenCV is benches/compare_pnp.py.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use mambavo_core::camera::Pinhole;
use mambavo_core::lie::{SE3, SO3};
use mambavo_core::pnp::p3p::p3p;
use mambavo_core::pnp::{pnp_ransac, PnpOptions};
use mambavo_core::twoview::{five_point, relative_pose, TwoViewOptions};
use nalgebra::{Vector2, Vector3, Vector6};
use std::hint::black_box;

struct Rng(u64);

impl Rng {
    fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545F4914F6CDD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }
    fn normal(&mut self) -> f64 {
        let u = self.uniform().max(1e-300);
        (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * self.uniform()).cos()
    }
}

const K: Pinhole = Pinhole { fx: 500.0, fy: 500.0, cx: 320.0, cy: 240.0 };

fn pnp_problem(rng: &mut Rng, n: usize, outliers: f64) -> (Vec<Vector3<f64>>, Vec<Vector2<f64>>) {
    let xi = Vector6::new(0.3, -0.2, 0.5, 0.2, -0.4, 0.1);
    let pose_wc = SE3::exp(&xi).inverse();
    let mut pts = Vec::new();
    let mut pix = Vec::new();
    for i in 0..n {
        let (u, v) = (rng.range(0.0, 640.0), rng.range(0.0, 480.0));
        pts.push(pose_wc.act(&(K.bearing(u, v) * rng.range(2.0, 8.0))));
        if (i as f64) < outliers * n as f64 {
            pix.push(Vector2::new(rng.range(0.0, 640.0), rng.range(0.0, 480.0)));
        } else {
            pix.push(Vector2::new(u + rng.normal(), v + rng.normal()));
        }
    }
    (pts, pix)
}

fn two_view(rng: &mut Rng, n: usize, outliers: f64) -> (Vec<Vector2<f64>>, Vec<Vector2<f64>>) {
    let rot = SO3::exp(&Vector3::new(0.05, -0.1, 0.02));
    let pose_21 = SE3 { rot, t: Vector3::new(0.5, 0.05, 0.1) };
    let (mut p1, mut p2) = (Vec::new(), Vec::new());
    while p1.len() < n {
        let (u, v) = (rng.range(0.0, 640.0), rng.range(0.0, 480.0));
        let x2 = pose_21.act(&(K.bearing(u, v) * rng.range(2.0, 8.0)));
        let q = Vector2::new(K.fx * x2.x / x2.z + K.cx, K.fy * x2.y / x2.z + K.cy);
        if !(0.0..640.0).contains(&q.x) || !(0.0..480.0).contains(&q.y) {
            continue;
        }
        let q = if (p1.len() as f64) < outliers * n as f64 {
            Vector2::new(rng.range(0.0, 640.0), rng.range(0.0, 480.0))
        } else {
            q
        };
        p1.push(Vector2::new(u + rng.normal(), v + rng.normal()));
        p2.push(Vector2::new(q.x + rng.normal(), q.y + rng.normal()));
    }
    (p1, p2)
}

fn bench_minimal(c: &mut Criterion) {
    let mut rng = Rng(7);
    let (pts, pix) = pnp_problem(&mut rng, 3, 0.0);
    let y = [0, 1, 2].map(|i| K.bearing(pix[i].x, pix[i].y));
    let x = [pts[0], pts[1], pts[2]];
    let mut out = Vec::with_capacity(4);
    c.bench_function("p3p", |b| b.iter(|| p3p(black_box(&y), black_box(&x), &mut out)));
    let (p1, p2) = two_view(&mut rng, 5, 0.0);
    let q1 = [0, 1, 2, 3, 4].map(|i| K.bearing(p1[i].x, p1[i].y));
    let q2 = [0, 1, 2, 3, 4].map(|i| K.bearing(p2[i].x, p2[i].y));
    let mut es = Vec::with_capacity(10);
    c.bench_function("five_point", |b| b.iter(|| five_point(black_box(&q1), black_box(&q2), &mut es)));
}

fn bench_pnp_ransac(c: &mut Criterion) {
    let mut group = c.benchmark_group("pnp_ransac");
    for (n, outliers) in [(100, 0.3), (100, 0.7), (200, 0.5), (1000, 0.3), (1000, 0.7)] {
        let mut rng = Rng(11);
        let (pts, pix) = pnp_problem(&mut rng, n, outliers);
        let opts = PnpOptions { threshold_px: 4.0, ..Default::default() };
        let id = BenchmarkId::from_parameter(format!("N{n}_out{}", (outliers * 100.0) as u32));
        group.bench_function(id, |b| b.iter(|| pnp_ransac(black_box(&pts), black_box(&pix), &K, &opts).unwrap()));
    }
    group.finish();
}

fn bench_relative_pose(c: &mut Criterion) {
    let mut group = c.benchmark_group("relative_pose");
    group.sample_size(20);
    // The last: the learned front end's bootstrap pairs (15-20 % inliers), where both
    // RANSACs run to their 10,000-sample limit.
    for (n, outliers) in [(200, 0.3), (200, 0.5), (1000, 0.82)] {
        let mut rng = Rng(13);
        let (p1, p2) = two_view(&mut rng, n, outliers);
        let opts = TwoViewOptions { threshold_px: 2.0, ..Default::default() };
        let id = BenchmarkId::from_parameter(format!("N{n}_out{}", (outliers * 100.0) as u32));
        group.bench_function(id, |b| b.iter(|| relative_pose(black_box(&p1), black_box(&p2), &K, &K, &opts).unwrap()));
    }
    group.finish();
}

criterion_group!(benches, bench_minimal, bench_pnp_ransac, bench_relative_pose);
criterion_main!(benches);
