//! Bundle adjustment recovers known poses and points from noisy starts.

use mambavo_core::ba::{self, Edge, LinearSolver, Options, Points, Problem, Status};
use mambavo_core::camera::Pinhole;
use mambavo_core::lie::SE3;
use nalgebra::{Vector2, Vector3, Vector6};

struct Rng(u64);
impl Rng {
    fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545F4914F6CDD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn normal(&mut self) -> f64 {
        let (u, v) = (self.uniform().max(1e-300), self.uniform());
        (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
    }
    fn v6(&mut self, t: f64, r: f64) -> Vector6<f64> {
        Vector6::new(
            t * self.normal(),
            t * self.normal(),
            t * self.normal(),
            r * self.normal(),
            r * self.normal(),
            r * self.normal(),
        )
    }
}

const K: Pinhole = Pinhole { fx: 320.0, fy: 320.0, cx: 320.0, cy: 240.0 };

/// A forward-moving camera (T_cw) along a gently curving path.
fn trajectory(n: usize, rng: &mut Rng) -> Vec<SE3> {
    (0..n)
        .map(|i| {
            let t = i as f64;
            let c2w = SE3::exp(&Vector6::new(0.15 * t, 0.02 * t, 0.25 * t, 0.01 * t, 0.02 * t, 0.005 * t));
            let jitter = SE3::exp(&rng.v6(0.01, 0.005));
            jitter.compose(&c2w).inverse()
        })
        .collect()
}

struct Scene {
    gt: Problem,
    start: Problem,
}

/// An inverse-depth window: `per_frame` points hosted in each frame, observed by all frames.
fn window(n: usize, per_frame: usize, n_fixed: usize, noise_px: f64, outliers: f64, seed: u64) -> Scene {
    let mut rng = Rng(seed);
    let poses = trajectory(n, &mut rng);
    let (mut host, mut pixel, mut inv) = (vec![], vec![], vec![]);
    let mut edges = vec![];
    for h in 0..n {
        for _ in 0..per_frame {
            let uv = Vector2::new(40.0 + 560.0 * rng.uniform(), 40.0 + 400.0 * rng.uniform());
            let depth = 3.0 + 5.0 * rng.uniform();
            let pt = inv.len();
            host.push(h);
            pixel.push(uv);
            inv.push(1.0 / depth);
            let xw = poses[h].inverse().act(&(K.bearing(uv.x, uv.y) * depth));
            for (f, pose) in poses.iter().enumerate() {
                if f == h {
                    continue;
                }
                let pc = pose.act(&xw);
                let mut target = Vector2::new(K.fx * pc.x / pc.z + K.cx, K.fy * pc.y / pc.z + K.cy);
                target += Vector2::new(noise_px * rng.normal(), noise_px * rng.normal());
                if rng.uniform() < outliers {
                    target += Vector2::new(30.0 * rng.normal(), 30.0 * rng.normal());
                }
                edges.push(Edge { point: pt, frame: f, target, weight: Vector2::new(1.0, 1.0), huber: f64::INFINITY });
            }
        }
    }
    let gt = Problem {
        poses: poses.clone(),
        n_fixed,
        intrinsics: vec![K; n],
        points: Points::InverseDepth { host: host.clone(), pixel: pixel.clone(), inverse_depth: inv.clone() },
        edges,
    };
    let mut start = gt.clone();
    for p in start.poses.iter_mut().skip(n_fixed) {
        *p = SE3::exp(&rng.v6(0.07, 0.025)).compose(p);
    }
    if let Points::InverseDepth { inverse_depth, .. } = &mut start.points {
        for z in inverse_depth.iter_mut() {
            *z *= 1.0 + 0.1 * rng.normal();
        }
    }
    Scene { gt, start }
}

fn pose_errors(a: &[SE3], b: &[SE3]) -> (f64, f64) {
    let mut rot: f64 = 0.0;
    let mut trans: f64 = 0.0;
    for (x, y) in a.iter().zip(b) {
        let d = x.compose(&y.inverse()).log();
        trans = trans.max(Vector3::new(d[0], d[1], d[2]).norm());
        rot = rot.max(Vector3::new(d[3], d[4], d[5]).norm());
    }
    (rot, trans)
}

fn depths(p: &Points) -> Vec<f64> {
    match p {
        Points::InverseDepth { inverse_depth, .. } => inverse_depth.clone(),
        Points::World(_) => vec![],
    }
}

#[test]
fn exact_targets_recover_ground_truth() {
    let scene = window(8, 30, 2, 0.0, 0.0, 1);
    let opts = Options { max_iterations: 50, function_tolerance: 0.0, step_tolerance: 1e-14, ..Default::default() };
    let sol = ba::solve(&scene.start, &opts).unwrap();
    let (rot, trans) = pose_errors(&sol.poses, &scene.gt.poses);
    assert!(rot < 1e-8 && trans < 1e-8, "rot {rot} trans {trans} status {:?}", sol.status);
    let d_err = depths(&sol.points)
        .iter()
        .zip(depths(&scene.gt.points))
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(d_err < 1e-8, "{d_err}");
    assert!(sol.final_cost < 1e-12 && sol.initial_cost > 1e3);
}

#[test]
fn pixel_noise_stays_within_bounds_and_beats_ground_truth_cost() {
    let scene = window(10, 40, 2, 1.0, 0.0, 2);
    let sol = ba::solve(&scene.start, &Options::default()).unwrap();
    let (rot, trans) = pose_errors(&sol.poses, &scene.gt.poses);
    // 1 px noise: below 0.1° and 2 cm on a 2.5 m path whose gauge (two fixed poses 0.3 m
    // apart) lets the scale error grow along the window.
    assert!(rot < 0.1f64.to_radians() && trans < 0.02, "rot {rot} trans {trans}");
    let at_gt = ba::solve(&scene.gt, &Options { max_iterations: 0, ..Default::default() }).unwrap();
    assert!(sol.final_cost <= at_gt.initial_cost, "{} vs {}", sol.final_cost, at_gt.initial_cost);
    assert!(matches!(sol.status, Status::Converged));
}

#[test]
fn huber_rejects_gross_outliers() {
    let mut scene = window(10, 40, 2, 1.0, 0.2, 3);
    for e in scene.start.edges.iter_mut() {
        e.huber = 2.0;
    }
    let sol = ba::solve(&scene.start, &Options { max_iterations: 40, ..Default::default() }).unwrap();
    let (rot, trans) = pose_errors(&sol.poses, &scene.gt.poses);
    assert!(rot < 0.15f64.to_radians() && trans < 0.015, "rot {rot} trans {trans}");
    // Without the robust kernel the same data does visibly worse.
    let mut plain = scene.start.clone();
    for e in plain.edges.iter_mut() {
        e.huber = f64::INFINITY;
    }
    let sol_plain = ba::solve(&plain, &Options { max_iterations: 40, ..Default::default() }).unwrap();
    let (_, trans_plain) = pose_errors(&sol_plain.poses, &scene.gt.poses);
    assert!(trans_plain > 2.0 * trans, "{trans_plain} vs {trans}");
}

/// A global problem with 3-D points, solved by the sparse solver.
fn global(n: usize, m: usize, seed: u64) -> (Problem, Problem) {
    let mut rng = Rng(seed);
    let poses = trajectory(n, &mut rng);
    let mut points = vec![];
    let mut edges = vec![];
    for j in 0..m {
        let anchor = (j * n) / m;
        let uv = Vector2::new(40.0 + 560.0 * rng.uniform(), 40.0 + 400.0 * rng.uniform());
        let xw = poses[anchor].inverse().act(&(K.bearing(uv.x, uv.y) * (3.0 + 5.0 * rng.uniform())));
        points.push(xw);
        for (f, pose) in poses.iter().enumerate().skip(anchor.saturating_sub(3)).take(7) {
            let pc = pose.act(&xw);
            if pc.z < 0.5 {
                continue;
            }
            let target = Vector2::new(K.fx * pc.x / pc.z + K.cx, K.fy * pc.y / pc.z + K.cy);
            edges.push(Edge { point: j, frame: f, target, weight: Vector2::new(1.0, 1.0), huber: f64::INFINITY });
        }
    }
    let gt = Problem { poses, n_fixed: 2, intrinsics: vec![K; n], points: Points::World(points), edges };
    let mut start = gt.clone();
    for p in start.poses.iter_mut().skip(2) {
        *p = SE3::exp(&rng.v6(0.02, 0.005)).compose(p);
    }
    if let Points::World(x) = &mut start.points {
        for p in x.iter_mut() {
            *p += Vector3::new(0.05 * rng.normal(), 0.05 * rng.normal(), 0.05 * rng.normal());
        }
    }
    (gt, start)
}

#[test]
fn sparse_and_dense_solvers_agree_on_world_points() {
    let (gt, start) = global(20, 600, 4);
    let opts = Options { max_iterations: 30, function_tolerance: 0.0, step_tolerance: 1e-13, ..Default::default() };
    let dense = ba::solve(&start, &Options { linear_solver: LinearSolver::Dense, ..opts }).unwrap();
    let sparse = ba::solve(&start, &Options { linear_solver: LinearSolver::Sparse, ..opts }).unwrap();
    let (rot, trans) = pose_errors(&sparse.poses, &gt.poses);
    assert!(rot < 1e-8 && trans < 1e-8, "rot {rot} trans {trans}");
    let (rot, trans) = pose_errors(&dense.poses, &sparse.poses);
    assert!(rot < 1e-9 && trans < 1e-9);
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let scene = window(10, 40, 2, 1.0, 0.1, 5);
    let run = |threads| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| ba::solve(&scene.start, &Options::default()).unwrap())
    };
    let (a, b) = (run(1), run(2));
    assert_eq!(a.iterations, b.iterations);
    let (rot, trans) = pose_errors(&a.poses, &b.poses);
    assert!(rot <= 1e-12 && trans <= 1e-12);
    assert!((a.final_cost - b.final_cost).abs() <= 1e-12 * a.final_cost);
}

#[test]
fn degenerate_inputs_give_a_status_not_nan() {
    // A pose without edges, and points at infinity (ρ = 0, no parallax information).
    let mut scene = window(6, 10, 2, 0.5, 0.0, 6);
    scene.start.edges.retain(|e| e.frame != 5);
    if let Points::InverseDepth { host, .. } = &scene.start.points {
        let host = host.clone();
        scene.start.edges.retain(|e| host[e.point] != 5);
    }
    let sol = ba::solve(&scene.start, &Options::default()).unwrap();
    assert!(sol.poses.iter().all(|p| p.t.iter().all(|v| v.is_finite())));
    assert_eq!(sol.poses[5], scene.start.poses[5]);

    // No edges at all.
    let mut empty = scene.start.clone();
    empty.edges.clear();
    let sol = ba::solve(&empty, &Options::default()).unwrap();
    assert_eq!(sol.status, Status::Degenerate);

    // Every point behind the cameras: all edges masked.
    let mut behind = scene.start.clone();
    if let Points::InverseDepth { inverse_depth, .. } = &mut behind.points {
        inverse_depth.iter_mut().for_each(|z| *z = -*z);
    }
    let sol = ba::solve(&behind, &Options::default()).unwrap();
    assert_eq!(sol.status, Status::Degenerate);
    assert!(sol.residuals.iter().all(|r| r.x.is_finite() && r.y.is_finite()));
}

#[test]
fn invalid_problems_are_rejected() {
    let scene = window(4, 5, 1, 0.0, 0.0, 7);
    let mut p = scene.start.clone();
    p.n_fixed = 5;
    assert!(ba::solve(&p, &Options::default()).unwrap_err().to_string().contains("n_fixed"));
    let mut p = scene.start.clone();
    p.edges[0].frame = 9;
    assert!(ba::solve(&p, &Options::default()).unwrap_err().to_string().contains("edge_frames"));
    let mut p = scene.start.clone();
    p.edges[0].weight.x = 0.0;
    assert!(ba::solve(&p, &Options::default()).unwrap_err().to_string().contains("weights"));
    let mut p = scene.start.clone();
    p.edges[1].target.y = f64::NAN;
    assert!(ba::solve(&p, &Options::default()).unwrap_err().to_string().contains("targets"));
    let mut p = scene.start.clone();
    p.intrinsics[2].fx = -1.0;
    assert!(ba::solve(&p, &Options::default()).unwrap_err().to_string().contains("intrinsics"));
}
