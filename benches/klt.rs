//! The KLT anchor refinement (`klt`, the `anchored` preset's front end) on a synthetic
//! 640×480 texture: the local affine fits (k nearest tracks by a uniform grid, against a
//! brute-force O(n²) search in the same run) and the whole per-frame refinement.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use mambavo_core::klt::{local_affines, refine_tracks, GrayImage, RefineParams};
use mambavo_core::rng::SplitMix64;
use std::hint::black_box;

fn uniform(rng: &mut SplitMix64) -> f64 {
    (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64
}

const W: usize = 640;
const H: usize = 480;

fn tracks(n: usize, shift: [f64; 2]) -> (Vec<[f64; 2]>, Vec<[f64; 2]>) {
    let mut rng = SplitMix64::new(11);
    let src: Vec<[f64; 2]> = (0..n).map(|_| [20.0 + 600.0 * uniform(&mut rng), 20.0 + 440.0 * uniform(&mut rng)]).collect();
    let dst = src.iter().map(|p| [p[0] + shift[0] + 0.01 * (p[1] - 240.0), p[1] + shift[1]]).collect();
    (src, dst)
}

/// The k nearest by sorting all distances: what `local_affines` did before the grid.
fn brute_force_neighbours(src: &[[f64; 2]], k: usize) -> usize {
    let mut order: Vec<(f64, usize)> = Vec::with_capacity(src.len());
    let mut checksum = 0;
    for q in src {
        order.clear();
        order.extend(src.iter().enumerate().map(|(j, p)| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2), j)));
        order.select_nth_unstable_by(k - 1, |a, b| a.0.total_cmp(&b.0));
        checksum += order[..k].iter().map(|o| o.1).sum::<usize>();
    }
    checksum
}

fn texture(shift: [f64; 2]) -> Vec<u8> {
    (0..W * H)
        .map(|i| {
            let (x, y) = ((i % W) as f64 - shift[0], (i / W) as f64 - shift[1]);
            let v = 128.0 + 50.0 * (0.21 * x + 0.05 * y).sin() + 40.0 * (0.17 * y - 0.03 * x).cos() + 20.0 * (0.05 * (x + y)).sin();
            v.clamp(0.0, 255.0) as u8
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("klt_neighbours");
    for n in [250usize, 1000, 2000] {
        let (src, dst) = tracks(n, [1.5, -0.7]);
        g.bench_with_input(BenchmarkId::new("local_affines_grid", n), &n, |b, _| {
            b.iter(|| black_box(local_affines(black_box(&src), black_box(&dst), 8)))
        });
        g.bench_with_input(BenchmarkId::new("brute_force_knn_only", n), &n, |b, _| {
            b.iter(|| black_box(brute_force_neighbours(black_box(&src), 8)))
        });
    }
    g.finish();

    let shift = [1.3, -0.6];
    let (anchor_img, current_img) = (texture([0.0, 0.0]), texture(shift));
    let anchor = GrayImage::new(&anchor_img, W, H, "anchor").unwrap();
    let current = GrayImage::new(&current_img, W, H, "current").unwrap();
    let mut g = c.benchmark_group("klt_refine");
    for (n, groups) in [(1000usize, 1usize), (1000, 6)] {
        let (src, _) = tracks(n, shift);
        // Chained estimates 0.4 px off the true motion.
        let guess: Vec<[f64; 2]> = src.iter().map(|p| [p[0] + shift[0] + 0.4, p[1] + shift[1] - 0.3]).collect();
        let anchor_of: Vec<usize> = (0..n).map(|i| i % groups).collect();
        let anchors = vec![anchor; groups];
        let params = RefineParams::default();
        g.bench_with_input(BenchmarkId::new(format!("refine_tracks_{groups}_anchors"), n), &n, |b, _| {
            b.iter(|| black_box(refine_tracks(&anchors, &current, &anchor_of, &src, &guess, 8, None, &params).unwrap()))
        });
        // With a homography per anchor (frontend.anchor_rotation): a slight turn, so that the
        // projective part is not zero (the patches' sampling is what it costs).
        let turn = [1.0, 0.0, 2.0, 0.0, 1.0, 0.0, 1.0e-5, 0.0, 1.0];
        let homographies = vec![turn; groups];
        g.bench_with_input(BenchmarkId::new(format!("refine_tracks_{groups}_anchors_projective"), n), &n, |b, _| {
            b.iter(|| black_box(refine_tracks(&anchors, &current, &anchor_of, &src, &guess, 8, Some(&homographies), &params).unwrap()))
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
