//! PnP-RANSAC and two-view initialisation on synthetic problems with known answers.

// The checks walk several parallel arrays by index.
#![allow(clippy::needless_range_loop)]

use mambavo_core::camera::Pinhole;
use mambavo_core::lie::{hat, SE3, SO3};
use mambavo_core::pnp::p3p::p3p;
use mambavo_core::pnp::{pnp_ransac, PnpOptions, Status};
use mambavo_core::twoview::{relative_pose, triangulate, Model, TriangulationOptions, TwoViewOptions};
use nalgebra::{Vector2, Vector3, Vector6};

/// Small deterministic generator (xorshift64*), so the tests need no extra crate.
struct Rng(u64);

impl Rng {
    fn new(seed: u64) -> Self {
        Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }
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
        let v = self.uniform();
        (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
    }
    fn pose(&mut self) -> SE3 {
        let xi = Vector6::from_fn(|i, _| if i < 3 { self.range(-2.0, 2.0) } else { self.range(-1.5, 1.5) });
        SE3::exp(&xi)
    }
}

const K: Pinhole = Pinhole { fx: 500.0, fy: 480.0, cx: 320.0, cy: 240.0 };
const W: f64 = 640.0;
const H: f64 = 480.0;

struct Problem {
    pose_cw: SE3,
    points: Vec<Vector3<f64>>,
    pixels: Vec<Vector2<f64>>,
    outlier: Vec<bool>,
}

/// Points seen at uniform pixels and depths in [2, 8], `outliers` of them with their pixel
/// replaced by a uniform one, Gaussian pixel noise of `sigma`.
fn problem(rng: &mut Rng, n: usize, outliers: f64, sigma: f64) -> Problem {
    let pose_cw = rng.pose();
    let pose_wc = pose_cw.inverse();
    let mut points = Vec::new();
    let mut pixels = Vec::new();
    let mut outlier = Vec::new();
    for i in 0..n {
        let (u, v) = (rng.range(0.0, W), rng.range(0.0, H));
        let z = rng.range(2.0, 8.0);
        let pc = K.bearing(u, v) * z;
        points.push(pose_wc.act(&pc));
        let out = (i as f64) < outliers * n as f64;
        outlier.push(out);
        if out {
            pixels.push(Vector2::new(rng.range(0.0, W), rng.range(0.0, H)));
        } else {
            pixels.push(Vector2::new(u + sigma * rng.normal(), v + sigma * rng.normal()));
        }
    }
    Problem { pose_cw, points, pixels, outlier }
}

fn pose_errors(a: &SE3, b: &SE3) -> (f64, f64) {
    let rot = a.rot.inverse().compose(&b.rot).log().norm();
    // Camera centres.
    let (ca, cb) = (a.inverse().t, b.inverse().t);
    (rot, (ca - cb).norm())
}

#[test]
fn p3p_recovers_random_poses_exactly() {
    let mut rng = Rng::new(1);
    let mut out = Vec::new();
    for _ in 0..1000 {
        let p = problem(&mut rng, 3, 0.0, 0.0);
        let y = [0, 1, 2].map(|i| K.bearing(p.pixels[i].x, p.pixels[i].y));
        let x = [p.points[0], p.points[1], p.points[2]];
        p3p(&y, &x, &mut out);
        let r = p.pose_cw.rot.matrix();
        let best = out
            .iter()
            .map(|(rr, tt)| (rr - r).abs().max() + (tt - p.pose_cw.t).abs().max())
            .fold(f64::INFINITY, f64::min);
        assert!(best < 1e-7, "best candidate is off by {best}");
        for (rr, tt) in &out {
            for i in 0..3 {
                let pc = rr * x[i] + tt;
                assert!(pc.z > 0.0);
                assert!((pc.normalize() - y[i].normalize()).norm() < 1e-7);
            }
        }
    }
}

#[test]
fn noise_free_problems_are_recovered_to_1e9() {
    let mut rng = Rng::new(2);
    for (n, outliers) in [(4, 0.0), (10, 0.0), (100, 0.3), (200, 0.5)] {
        for trial in 0..20 {
            let p = problem(&mut rng, n, outliers, 0.0);
            let opts = PnpOptions { seed: trial, threshold_px: 2.0, ..Default::default() };
            let r = pnp_ransac(&p.points, &p.pixels, &K, &opts).unwrap();
            assert_eq!(r.status, Status::Success, "n={n} trial={trial}");
            let pose = r.pose_cw.unwrap();
            let dr = (pose.rot.matrix() - p.pose_cw.rot.matrix()).abs().max();
            let dt = (pose.t - p.pose_cw.t).abs().max();
            assert!(dr < 1e-9 && dt < 1e-9, "n={n} trial={trial}: {dr:e} {dt:e}");
            for i in 0..n {
                if !p.outlier[i] {
                    assert!(r.inliers[i]);
                }
            }
        }
    }
}

#[test]
fn noisy_problems_stay_within_bounds() {
    // 1 px noise, N = 200, depths 2–8: rotation within 0.5°, camera centre within 5 cm
    // (typical errors are ~0.05° and ~1 cm).
    let mut rng = Rng::new(3);
    let (mut worst_r, mut worst_t) = (0.0f64, 0.0f64);
    for trial in 0..50 {
        let p = problem(&mut rng, 200, 0.3, 1.0);
        let opts = PnpOptions { seed: trial, threshold_px: 4.0, ..Default::default() };
        let r = pnp_ransac(&p.points, &p.pixels, &K, &opts).unwrap();
        assert_eq!(r.status, Status::Success);
        let (er, et) = pose_errors(&r.pose_cw.unwrap(), &p.pose_cw);
        worst_r = worst_r.max(er);
        worst_t = worst_t.max(et);
    }
    assert!(worst_r < 0.5f64.to_radians() && worst_t < 0.05, "{worst_r} {worst_t}");
}

#[test]
fn succeeds_at_50_percent_outliers_in_99_percent_of_trials() {
    let mut rng = Rng::new(4);
    let trials = 200;
    let mut ok = 0;
    for trial in 0..trials {
        let p = problem(&mut rng, 200, 0.5, 1.0);
        let opts = PnpOptions { seed: trial, threshold_px: 4.0, ..Default::default() };
        let r = pnp_ransac(&p.points, &p.pixels, &K, &opts).unwrap();
        if r.status == Status::Success {
            let (er, et) = pose_errors(&r.pose_cw.unwrap(), &p.pose_cw);
            if er < 1f64.to_radians() && et < 0.1 {
                ok += 1;
            }
        }
    }
    assert!(ok as f64 >= 0.99 * trials as f64, "{ok}/{trials}");
}

#[test]
fn seeds_make_results_reproducible() {
    let mut rng = Rng::new(5);
    let p = problem(&mut rng, 150, 0.6, 1.0);
    let opts = PnpOptions { seed: 42, ..Default::default() };
    let a = pnp_ransac(&p.points, &p.pixels, &K, &opts).unwrap();
    let b = pnp_ransac(&p.points, &p.pixels, &K, &opts).unwrap();
    assert_eq!(a.pose_cw, b.pose_cw);
    assert_eq!(a.inliers, b.inliers);
    assert_eq!(a.iterations, b.iterations);
}

#[test]
fn degenerate_inputs_give_a_failure_status() {
    let mut rng = Rng::new(6);
    let opts = PnpOptions::default();
    // Fewer than the minimal set (and exactly three: up to four poses).
    for n in 0..4 {
        let p = problem(&mut rng, n, 0.0, 0.0);
        let r = pnp_ransac(&p.points, &p.pixels, &K, &opts).unwrap();
        assert_eq!(r.status, Status::TooFewPoints);
        assert!(r.pose_cw.is_none());
    }
    // All outliers.
    for trial in 0..5 {
        let p = problem(&mut rng, 200, 1.0, 0.0);
        let r = pnp_ransac(&p.points, &p.pixels, &K, &PnpOptions { seed: trial, ..opts.clone() }).unwrap();
        assert_eq!(r.status, Status::NoConsensus, "trial {trial}: {} inliers", r.num_inliers);
        assert!(r.pose_cw.is_none() && r.inliers.iter().all(|m| !m));
    }
    // All points coplanar with the camera centre (the plane y_c = 0.1 x_c), and collinear.
    for (trial, collinear) in [(0, false), (1, false), (2, true)] {
        let pose_cw = rng.pose();
        let pose_wc = pose_cw.inverse();
        let mut points = Vec::new();
        let mut pixels = Vec::new();
        for i in 0..100 {
            let z = rng.range(2.0, 8.0);
            let x = if collinear { 0.2 * z - 0.5 } else { rng.range(-0.6, 0.6) * z };
            let pc = Vector3::new(x, 0.1 * x, z);
            points.push(pose_wc.act(&pc));
            let noise = if i % 2 == 0 { 0.5 } else { -0.5 };
            pixels.push(Vector2::new(K.fx * x / z + K.cx, K.fy * 0.1 * x / z + K.cy + noise));
        }
        let r = pnp_ransac(&points, &pixels, &K, &PnpOptions { seed: trial, ..opts.clone() }).unwrap();
        assert_eq!(r.status, Status::Degenerate, "trial {trial}");
        assert!(r.pose_cw.is_none());
    }
}

#[test]
fn invalid_arguments_are_errors() {
    let mut rng = Rng::new(7);
    let p = problem(&mut rng, 20, 0.0, 0.0);
    let opts = PnpOptions::default();
    assert!(pnp_ransac(&p.points, &p.pixels[..19], &K, &opts).is_err());
    let mut nan = p.points.clone();
    nan[3].y = f64::NAN;
    assert!(pnp_ransac(&nan, &p.pixels, &K, &opts).is_err());
    let bad_k = Pinhole { fx: 0.0, ..K };
    assert!(pnp_ransac(&p.points, &p.pixels, &bad_k, &opts).is_err());
    for bad in [
        PnpOptions { threshold_px: 0.0, ..opts.clone() },
        PnpOptions { threshold_px: -1.0, ..opts.clone() },
        PnpOptions { confidence: 1.0, ..opts.clone() },
        PnpOptions { max_iterations: 0, ..opts.clone() },
        PnpOptions { min_iterations: 20_000, ..opts.clone() },
    ] {
        assert!(pnp_ransac(&p.points, &p.pixels, &K, &bad).is_err());
    }
}

// ---------------------------------------------------------------- two views

struct TwoView {
    pose_21: SE3,
    points1: Vec<Vector3<f64>>,
    pixels1: Vec<Vector2<f64>>,
    pixels2: Vec<Vector2<f64>>,
    outlier: Vec<bool>,
}

fn in_image(p: &Vector2<f64>) -> bool {
    p.x >= 0.0 && p.x < W && p.y >= 0.0 && p.y < H
}

fn project(k: &Pinhole, p: &Vector3<f64>) -> Vector2<f64> {
    Vector2::new(k.fx * p.x / p.z + k.cx, k.fy * p.y / p.z + k.cy)
}

/// Camera 2 rotated by up to ~15° and moved by `baseline` in a random direction; points at
/// depths 2–8 in camera 1 (on the plane z = 4 + 0.3 x when `planar`), seen in both images.
fn two_view(rng: &mut Rng, n: usize, outliers: f64, sigma: f64, baseline: f64, planar: bool) -> TwoView {
    let rot = SO3::exp(&Vector3::new(rng.range(-0.15, 0.15), rng.range(-0.25, 0.25), rng.range(-0.1, 0.1)));
    let dir = if planar {
        // Along the plane: a motion towards it would leave two motions with every point in
        // front (the planar two-fold ambiguity), which the tests check separately.
        let side = if rng.uniform() < 0.5 { -1.0 } else { 1.0 };
        Vector3::new(side, rng.range(-0.3, 0.3), rng.range(-0.1, 0.1)).normalize()
    } else {
        Vector3::new(rng.range(-1.0, 1.0), rng.range(-0.5, 0.5), rng.range(-0.5, 0.5)).normalize()
    };
    let pose_21 = SE3 { rot, t: dir * baseline };
    let (mut points1, mut pixels1, mut pixels2, mut outlier) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    while points1.len() < n {
        let (u, v) = (rng.range(0.0, W), rng.range(0.0, H));
        let b = K.bearing(u, v);
        let z = if planar { 4.0 / (1.0 - 0.3 * b.x) } else { rng.range(2.0, 8.0) };
        let p1 = b * z;
        let p2 = pose_21.act(&p1);
        if p2.z <= 0.1 || !in_image(&project(&K, &p2)) {
            continue;
        }
        let i = points1.len();
        let out = (i as f64) < outliers * n as f64;
        let mut q2 = project(&K, &p2);
        if out {
            // A true outlier: at least 10 px from its epipolar line.
            let e = hat(&pose_21.t) * pose_21.rot.matrix();
            let line = e * b;
            loop {
                q2 = Vector2::new(rng.range(0.0, W), rng.range(0.0, H));
                let x2 = K.bearing(q2.x, q2.y);
                let d = x2.dot(&line).abs() / (line.x * line.x / (K.fx * K.fx) + line.y * line.y / (K.fy * K.fy)).sqrt();
                if d > 10.0 {
                    break;
                }
            }
        }
        points1.push(p1);
        pixels1.push(Vector2::new(u + sigma * rng.normal(), v + sigma * rng.normal()));
        pixels2.push(Vector2::new(q2.x + sigma * rng.normal(), q2.y + sigma * rng.normal()));
        outlier.push(out);
    }
    TwoView { pose_21, points1, pixels1, pixels2, outlier }
}

/// Rotation error (rad) and angle between the translation directions (rad).
fn motion_errors(est: &SE3, truth: &SE3) -> (f64, f64) {
    let rot = est.rot.inverse().compose(&truth.rot).log().norm();
    let c = est.t.normalize().dot(&truth.t.normalize()).clamp(-1.0, 1.0);
    (rot, c.acos())
}

#[test]
fn relative_pose_recovers_noise_free_motion_to_1e9() {
    let mut rng = Rng::new(11);
    for (n, outliers, planar) in [(20, 0.0, false), (100, 0.0, false), (200, 0.4, false), (100, 0.0, true), (200, 0.3, true)] {
        let mut unambiguous = 0;
        for trial in 0..10 {
            let s = two_view(&mut rng, n, outliers, 0.0, 0.5, planar);
            let opts = TwoViewOptions { seed: trial, min_triangulated: 10, ..Default::default() };
            let r = relative_pose(&s.pixels1, &s.pixels2, &K, &K, &opts).unwrap();
            let label = format!("n={n} outliers={outliers} planar={planar} trial={trial}");
            assert_eq!(r.status, Status::Success, "{label}");
            assert_eq!(r.model, if planar { Model::Homography } else { Model::Essential }, "{label}");
            for i in 0..n {
                assert_eq!(r.inliers[i], !s.outlier[i], "{label}");
            }
            if r.ambiguous {
                // A plane seen from two views can have two motions with every point in
                // front (Faugeras & Lustman); the verdict then waits for more parallax.
                assert!(planar && !r.enough_parallax, "{label}");
                continue;
            }
            unambiguous += 1;
            let pose = r.pose_21.unwrap();
            let dr = (pose.rot.matrix() - s.pose_21.rot.matrix()).abs().max();
            let dt = (pose.t - s.pose_21.t.normalize()).abs().max();
            assert!(dr < 1e-9 && dt < 1e-9, "{label}: {dr:e} {dt:e}");
            assert!(r.enough_parallax, "{label}");
            let scale = s.pose_21.t.norm();
            for i in 0..n {
                if r.triangulated[i] {
                    assert!((r.points[i] * scale - s.points1[i]).norm() < 1e-7 * s.points1[i].norm());
                }
            }
            assert!(r.num_triangulated as f64 >= 0.9 * r.num_inliers as f64, "{label}");
        }
        assert!(unambiguous >= if planar { 5 } else { 10 }, "n={n} planar={planar}: {unambiguous}");
    }
}

#[test]
fn relative_pose_is_accurate_and_robust_with_noise() {
    // N = 200, 50 % outliers, 1 px noise, baseline 0.5 at depths 2–8 (parallax ≈ 4°):
    // rotation within 1.5° and translation direction within 10° in at least 99 % of the
    // trials, with medians below 0.3° and 2° (typical: 0.15° and 1°).
    let mut rng = Rng::new(12);
    let trials = 100;
    let mut ok = 0;
    let (mut rot, mut dir) = (Vec::new(), Vec::new());
    for trial in 0..trials {
        let s = two_view(&mut rng, 200, 0.5, 1.0, 0.5, false);
        let opts = TwoViewOptions { seed: trial, threshold_px: 3.0, ..Default::default() };
        let r = relative_pose(&s.pixels1, &s.pixels2, &K, &K, &opts).unwrap();
        if r.status != Status::Success {
            continue;
        }
        let (er, et) = motion_errors(&r.pose_21.unwrap(), &s.pose_21);
        rot.push(er.to_degrees());
        dir.push(et.to_degrees());
        if er < 1.5f64.to_radians() && et < 10f64.to_radians() && r.model == Model::Essential {
            ok += 1;
        }
    }
    rot.sort_by(f64::total_cmp);
    dir.sort_by(f64::total_cmp);
    assert!(ok as f64 >= 0.99 * trials as f64, "{ok}/{trials}");
    let (mr, md) = (rot[rot.len() / 2], dir[dir.len() / 2]);
    assert!(mr < 0.3 && md < 2.0, "medians {mr}° {md}°");
}

#[test]
fn low_parallax_and_pure_rotation_are_not_enough() {
    let mut rng = Rng::new(13);
    for trial in 0..5 {
        for baseline in [0.0, 0.005] {
            let s = two_view(&mut rng, 200, 0.0, 0.5, baseline, false);
            let opts = TwoViewOptions { seed: trial, ..Default::default() };
            let r = relative_pose(&s.pixels1, &s.pixels2, &K, &K, &opts).unwrap();
            assert!(!r.enough_parallax, "baseline {baseline} trial {trial}: {:?}", r.status);
            assert_eq!(r.model, Model::Homography, "baseline {baseline}");
            if r.status == Status::Success {
                let (er, _) = motion_errors(&r.pose_21.unwrap(), &s.pose_21);
                assert!(er < 0.5f64.to_radians());
            }
        }
    }
}

#[test]
fn relative_pose_failures_are_statuses() {
    let mut rng = Rng::new(14);
    let opts = TwoViewOptions::default();
    for n in 0..5 {
        let s = two_view(&mut rng, n, 0.0, 0.0, 0.5, false);
        let r = relative_pose(&s.pixels1, &s.pixels2, &K, &K, &opts).unwrap();
        assert_eq!(r.status, Status::TooFewPoints);
        assert!(r.pose_21.is_none() && !r.enough_parallax);
    }
    for trial in 0..3 {
        let s = two_view(&mut rng, 200, 1.0, 0.0, 0.5, false);
        let r = relative_pose(&s.pixels1, &s.pixels2, &K, &K, &TwoViewOptions { seed: trial, ..opts.clone() }).unwrap();
        assert_eq!(r.status, Status::NoConsensus, "trial {trial}");
        assert!(r.pose_21.is_none() && !r.enough_parallax);
    }
    let s = two_view(&mut rng, 30, 0.0, 0.0, 0.5, false);
    assert!(relative_pose(&s.pixels1, &s.pixels2[..29], &K, &K, &opts).is_err());
    let bad = TwoViewOptions { threshold_px: 0.0, ..opts.clone() };
    assert!(relative_pose(&s.pixels1, &s.pixels2, &K, &K, &bad).is_err());
    assert!(relative_pose(&s.pixels1, &s.pixels2, &Pinhole { fy: -1.0, ..K }, &K, &opts).is_err());
}

#[test]
fn triangulation_is_exact_and_checks_parallax_and_depth() {
    let mut rng = Rng::new(15);
    let s = two_view(&mut rng, 100, 0.0, 0.0, 0.5, false);
    let pose1_cw = rng.pose();
    let pose2_cw = s.pose_21.compose(&pose1_cw);
    let world: Vec<Vector3<f64>> = s.points1.iter().map(|p| pose1_cw.inverse().act(p)).collect();
    let opts = TriangulationOptions { min_parallax_deg: 0.5, ..Default::default() };
    let t = triangulate(&s.pixels1, &s.pixels2, &pose1_cw, &pose2_cw, &K, &K, &opts).unwrap();
    for i in 0..100 {
        assert!((t.points[i] - world[i]).norm() < 1e-9 * (1.0 + world[i].norm()));
        assert!(t.reprojection_px[i] < 1e-6);
        assert_eq!(t.valid[i], t.parallax_deg[i] >= 0.5);
        assert!((t.depth1[i] - s.points1[i].z).abs() < 1e-9);
    }
    assert!(t.valid.iter().filter(|v| **v).count() > 80);
    // Swapping the views' pixels puts points behind the cameras or off their rays.
    let swapped = triangulate(&s.pixels2, &s.pixels1, &pose1_cw, &pose2_cw, &K, &K, &opts).unwrap();
    assert!(swapped.valid.iter().filter(|v| **v).count() < 20);
    // No baseline: nothing is valid.
    let same = triangulate(&s.pixels1, &s.pixels1, &pose1_cw, &pose1_cw, &K, &K, &opts).unwrap();
    assert!(same.valid.iter().all(|v| !v));
}
