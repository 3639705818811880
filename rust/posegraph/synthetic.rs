//! Seeded synthetic pose graphs with known answers, shared by the tests and benches.

use super::{Edge, PoseGraph, Se3Graph, Sim3Graph};
use crate::ba::synthetic::Rng;
use crate::lie::{Sim3, SE3, SO3};
use nalgebra::{Matrix6, SMatrix, Vector3, Vector6};
use std::f64::consts::PI;

/// Information `diag(1/σ_t², 1/σ_r²)` (σ_t, σ_r > 0).
pub fn diagonal_information(sigma_t: f64, sigma_r: f64) -> Matrix6<f64> {
    let (a, b) = (1.0 / (sigma_t * sigma_t), 1.0 / (sigma_r * sigma_r));
    Matrix6::from_diagonal(&Vector6::new(a, a, a, b, b, b))
}

/// Ground-truth poses `T_wi` of `laps` laps around a circle of radius `radius`, `per_lap`
/// vertices each, rising `climb` per lap and looking along the direction of travel.
pub fn helix(per_lap: usize, laps: usize, radius: f64, climb: f64) -> Vec<SE3> {
    (0..per_lap * laps)
        .map(|k| {
            let a = 2.0 * PI * k as f64 / per_lap as f64;
            let t = Vector3::new(radius * a.cos(), radius * a.sin(), climb * a / (2.0 * PI));
            SE3 { rot: SO3::exp(&Vector3::new(0.0, 0.0, a + 0.5 * PI)), t }
        })
        .collect()
}

/// A noisy SE(3) graph on `truth`: odometry edges `k → k+1` and loop edges `k → k + per_lap`
/// (each vertex meets itself one lap later), every measurement perturbed by
/// `exp(noise)` with `σ_t`, `σ_r`, and information `diag(1/σ²)`. The initial poses chain the
/// noisy odometry from the true first pose, which is the fixed vertex.
pub fn noisy_graph(truth: &[SE3], per_lap: usize, sigma_t: f64, sigma_r: f64, seed: u64) -> Se3Graph {
    let mut rng = Rng(seed.wrapping_mul(0x9E3779B97F4A7C15) | 1);
    let info = diagonal_information(sigma_t, sigma_r);
    let n = truth.len();
    let mut edges = Vec::new();
    let measure = |i: usize, j: usize, rng: &mut Rng| {
        let z = truth[i].inverse().compose(&truth[j]).compose(&SE3::exp(&rng.v6(sigma_t, sigma_r)));
        Edge { i, j, measurement: z, information: info }
    };
    for k in 0..n.saturating_sub(1) {
        edges.push(measure(k, k + 1, &mut rng));
    }
    for k in 0..n.saturating_sub(per_lap) {
        edges.push(measure(k, k + per_lap, &mut rng));
    }
    let mut poses = vec![truth[0]];
    for e in edges.iter().take(n.saturating_sub(1)) {
        let next = poses[e.i].compose(&e.measurement);
        poses.push(next);
    }
    PoseGraph { poses, edges, fixed: vec![0] }
}

/// A monocular odometry loop with scale drift (Strasdat et al. 2010): `n` keyframes on a
/// circle of radius `radius`, the odometry's local scale growing by `(1 + drift)` per step,
/// odometry edges `k → k+1` taken from the drifting estimate (relative scale 1, so they do
/// not see the drift) and one loop edge `n−1 → 0` with the true relative similarity,
/// scale ratio included. Returns the true positions and the Sim(3) graph whose initial poses
/// are the drifting odometry (scale 1).
pub fn scale_drift_loop(n: usize, radius: f64, drift: f64) -> (Vec<Vector3<f64>>, Sim3Graph) {
    let truth = helix(n, 1, radius, 0.0);
    let mut scale = 1.0;
    let mut est = vec![Sim3 { rot: truth[0].rot, t: truth[0].t, s: 1.0 }];
    // The true local frames: keyframe k's map is `scale_k` times too large, i.e. the similarity
    // that maps its odometry units to the world scales by 1/scale_k.
    let mut true_frames = vec![Sim3 { rot: truth[0].rot, t: truth[0].t, s: 1.0 }];
    for k in 1..n {
        let step = truth[k].t - truth[k - 1].t;
        let prev = est[k - 1];
        est.push(Sim3 { rot: truth[k].rot, t: prev.t + scale * step, s: 1.0 });
        scale *= 1.0 + drift;
        true_frames.push(Sim3 { rot: truth[k].rot, t: truth[k].t, s: 1.0 / scale });
    }
    let info = SMatrix::<f64, 7, 7>::identity();
    let mut edges: Vec<Edge<Sim3, 7>> = (0..n - 1)
        .map(|k| Edge { i: k, j: k + 1, measurement: est[k].inverse().compose(&est[k + 1]), information: info })
        .collect();
    edges.push(Edge {
        i: n - 1,
        j: 0,
        measurement: true_frames[n - 1].inverse().compose(&true_frames[0]),
        information: info * 100.0,
    });
    let positions = truth.iter().map(|t| t.t).collect();
    (positions, PoseGraph { poses: est, edges, fixed: vec![0] })
}
