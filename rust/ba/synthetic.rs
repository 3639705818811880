//! Seeded synthetic BA problems with known answers, shared by the tests and benches
//! (the Python twin is `mambavo.solvers.problems`).

use super::problem::{Edge, Points, Problem};
use crate::camera::Pinhole;
use crate::lie::SE3;
use nalgebra::{Vector2, Vector3, Vector6};

/// xorshift64*: a small deterministic generator, so no random-number crate is needed.
pub struct Rng(pub u64);

impl Rng {
    pub fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545F4914F6CDD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
    pub fn normal(&mut self) -> f64 {
        let (u, v) = (self.uniform().max(1e-300), self.uniform());
        (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
    }
    pub fn v6(&mut self, t: f64, r: f64) -> Vector6<f64> {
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

pub const INTRINSICS: Pinhole = Pinhole { fx: 320.0, fy: 320.0, cx: 320.0, cy: 240.0 };

/// World-to-camera poses of a forward-moving camera along a gently curving path.
pub fn trajectory(n: usize, rng: &mut Rng) -> Vec<SE3> {
    (0..n)
        .map(|i| {
            let t = i as f64;
            let c2w = SE3::exp(&Vector6::new(0.15 * t, 0.02 * t, 0.25 * t, 0.01 * t, 0.02 * t, 0.005 * t));
            SE3::exp(&rng.v6(0.01, 0.005)).compose(&c2w).inverse()
        })
        .collect()
}

fn project(pose: &SE3, x: &Vector3<f64>) -> Option<Vector2<f64>> {
    let k = INTRINSICS;
    let pc = pose.act(x);
    (pc.z > 0.5).then(|| Vector2::new(k.fx * pc.x / pc.z + k.cx, k.fy * pc.y / pc.z + k.cy))
}

/// An inverse-depth window: `per_frame` points hosted in each frame and observed by every
/// other frame; returns (ground truth, perturbed start).
pub fn window(n: usize, per_frame: usize, n_fixed: usize, noise_px: f64, outliers: f64, seed: u64) -> (Problem, Problem) {
    let mut rng = Rng(seed);
    let k = INTRINSICS;
    let poses = trajectory(n, &mut rng);
    let (mut host, mut pixel, mut inv, mut edges) = (vec![], vec![], vec![], vec![]);
    for h in 0..n {
        for _ in 0..per_frame {
            let uv = Vector2::new(40.0 + 560.0 * rng.uniform(), 40.0 + 400.0 * rng.uniform());
            let depth = 3.0 + 5.0 * rng.uniform();
            let pt = inv.len();
            host.push(h);
            pixel.push(uv);
            inv.push(1.0 / depth);
            let xw = poses[h].inverse().act(&(k.bearing(uv.x, uv.y) * depth));
            for (f, pose) in poses.iter().enumerate() {
                let Some(mut target) = project(pose, &xw).filter(|_| f != h) else { continue };
                target += Vector2::new(noise_px * rng.normal(), noise_px * rng.normal());
                if rng.uniform() < outliers {
                    target += Vector2::new(30.0 * rng.normal(), 30.0 * rng.normal());
                }
                edges.push(Edge { point: pt, frame: f, target, weight: Vector2::new(1.0, 1.0), sqrt_info: None, huber: f64::INFINITY });
            }
        }
    }
    let gt = Problem {
        poses,
        n_fixed,
        intrinsics: vec![k; n],
        points: Points::InverseDepth { host, pixel, inverse_depth: inv },
        edges,
        depth_prior: vec![],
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
    (gt, start)
}

/// A long trajectory with world points seen by up to 7 nearby frames.
pub fn global(n: usize, m: usize, noise_px: f64, seed: u64) -> (Problem, Problem) {
    let mut rng = Rng(seed);
    let k = INTRINSICS;
    let poses = trajectory(n, &mut rng);
    let (mut points, mut edges) = (vec![], vec![]);
    for j in 0..m {
        let anchor = (j * n) / m;
        let uv = Vector2::new(40.0 + 560.0 * rng.uniform(), 40.0 + 400.0 * rng.uniform());
        let xw = poses[anchor].inverse().act(&(k.bearing(uv.x, uv.y) * (3.0 + 5.0 * rng.uniform())));
        points.push(xw);
        for (f, pose) in poses.iter().enumerate().skip(anchor.saturating_sub(3)).take(7) {
            if let Some(mut target) = project(pose, &xw) {
                target += Vector2::new(noise_px * rng.normal(), noise_px * rng.normal());
                edges.push(Edge { point: j, frame: f, target, weight: Vector2::new(1.0, 1.0), sqrt_info: None, huber: f64::INFINITY });
            }
        }
    }
    let gt = Problem { poses, n_fixed: 2, intrinsics: vec![k; n], points: Points::World(points), edges, depth_prior: vec![] };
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

/// The world-point twin of an inverse-depth problem (as `benches/compare_ba.py` builds it):
/// each point becomes `T_hw⁻¹ (bearing / ρ)`, and its host observation becomes one more edge
/// (unit weight, no Huber); edges are sorted by (point, frame).
pub fn to_world(p: &Problem) -> Problem {
    let Points::InverseDepth { host, pixel, inverse_depth } = &p.points else { return p.clone() };
    let points = (0..inverse_depth.len())
        .map(|i| {
            let k = &p.intrinsics[host[i]];
            p.poses[host[i]].inverse().act(&(k.bearing(pixel[i].x, pixel[i].y) / inverse_depth[i]))
        })
        .collect();
    let mut edges = p.edges.clone();
    for i in 0..inverse_depth.len() {
        edges.push(Edge { point: i, frame: host[i], target: pixel[i], weight: Vector2::new(1.0, 1.0), sqrt_info: None, huber: f64::INFINITY });
    }
    edges.sort_by_key(|e| (e.point, e.frame));
    Problem { poses: p.poses.clone(), n_fixed: p.n_fixed, intrinsics: p.intrinsics.clone(), points: Points::World(points), edges, depth_prior: vec![] }
}
