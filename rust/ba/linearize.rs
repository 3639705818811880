//! Per-edge residuals, masks, robust weights and analytic Jacobians (`linearize_edge`): the
//! reference form, used to export the Jacobians at the final state. The solver itself uses
//! the fused per-point pass in `schur::Linearization`, which follows the same masking rules.

use super::problem::{Edge, Options, Points, Problem};
use super::schur::Structure;
use crate::camera::{pose_jacobian, project_inverse_depth_target, RelativePose};
use crate::lie::SE3;
use nalgebra::{SMatrix, Vector2};
use rayon::prelude::*;

pub type Mat2x6 = SMatrix<f64, 2, 6>;

/// The linearisation of one edge. `d_point` holds 2×D values (D = 1 or 3), row-major.
/// The host Jacobian of an inverse-depth edge is `−d_target Ad(T_th)` of its pair.
#[derive(Clone, Copy, Debug, Default)]
pub struct EdgeLin {
    pub active: bool,
    pub residual: Vector2<f64>,
    /// Information weights times the robust (Huber) factor: the IRLS weights.
    pub w: Vector2<f64>,
    pub robust: f64,
    /// Robustified cost of this edge, ½ρ(s) with s = Σ w r².
    pub cost: f64,
    pub d_target: Mat2x6,
    pub d_point: [f64; 6],
    /// Pose indices (host, target); host == target for world points.
    pub host: usize,
    pub target: usize,
}

/// Huber on the whitened squared norm s: returns (ρ(s), ρ'(s)).
fn huber(s: f64, delta: f64) -> (f64, f64) {
    let r = s.sqrt();
    if r <= delta {
        (s, 1.0)
    } else {
        (2.0 * delta * r - delta * delta, delta / r)
    }
}

/// Masking rules (documented in the README):
/// 1. the point is at or behind `min_depth` in the observing camera (for inverse depth also
///    the host's own ρ ≤ 0 or a non-positive homogeneous depth), or projects to a non-finite
///    pixel;
/// 2. an inverse-depth edge observed in its own host frame (it carries no information);
/// 3. the residual norm exceeds `max_residual`.
///
/// An edge with a full information (`Edge::sqrt_info` = L) is returned whitened: residual
/// L r, Jacobians L J and unit information weights.
pub fn linearize_edge(
    problem_poses: &[SE3],
    problem: &Problem,
    points: &Points,
    e: &Edge,
    rel: Option<&RelativePose>,
    opts: &Options,
) -> EdgeLin {
    let k = &problem.intrinsics[e.frame];
    let mut lin = EdgeLin {
        active: false,
        residual: Vector2::zeros(),
        w: Vector2::zeros(),
        robust: 0.0,
        cost: 0.0,
        d_target: Mat2x6::zeros(),
        d_point: [0.0; 6],
        host: e.frame,
        target: e.frame,
    };
    let depth_ok;
    match points {
        Points::InverseDepth { host, pixel, inverse_depth } => {
            let h = host[e.point];
            let rho = inverse_depth[e.point];
            lin.host = h;
            let computed;
            let rel = match rel {
                Some(r) => r,
                None => {
                    computed = RelativePose::new(&problem_poses[h], &problem_poses[e.frame]);
                    &computed
                }
            };
            let p = project_inverse_depth_target(rel, &problem.intrinsics[h], k, &pixel[e.point], rho);
            lin.residual = p.pixel - e.target;
            lin.d_target = p.d_target;
            lin.d_point[0] = p.d_inverse_depth.x;
            lin.d_point[1] = p.d_inverse_depth.y;
            depth_ok = h != e.frame && rho > 0.0 && p.homogeneous_z > 0.0 && p.depth > opts.min_depth;
        }
        Points::World(x) => {
            let (r, t) = match rel {
                Some(c) => (c.rotation, c.translation),
                None => (problem_poses[e.frame].rot.matrix(), problem_poses[e.frame].t),
            };
            let pc = r * x[e.point] + t;
            let (pixel, dpi) = k.project(&pc);
            lin.residual = pixel - e.target;
            lin.d_target = pose_jacobian(k, &pc, 1.0);
            let d_point = dpi * r;
            for row in 0..2 {
                for c in 0..3 {
                    lin.d_point[row * 3 + c] = d_point[(row, c)];
                }
            }
            depth_ok = pc.z > opts.min_depth;
        }
    }
    let finite = lin.residual.x.is_finite() && lin.residual.y.is_finite();
    if !(depth_ok && finite) || lin.residual.norm() > opts.max_residual {
        lin.residual = if finite { lin.residual } else { Vector2::zeros() };
        return lin;
    }
    if let Some(l) = e.sqrt_info {
        // Full information: the whitened edge (L r, L J) with unit weights.
        let d = if matches!(points, Points::World(_)) { 3 } else { 1 };
        lin.residual = l * lin.residual;
        lin.d_target = l * lin.d_target;
        for c in 0..d {
            let (j0, j1) = (lin.d_point[c], lin.d_point[d + c]);
            lin.d_point[c] = l[(0, 0)] * j0 + l[(0, 1)] * j1;
            lin.d_point[d + c] = l[(1, 0)] * j0 + l[(1, 1)] * j1;
        }
    }
    let w = if e.sqrt_info.is_some() { Vector2::new(1.0, 1.0) } else { e.weight };
    let s = w.x * lin.residual.x.powi(2) + w.y * lin.residual.y.powi(2);
    let (rho_s, drho) = huber(s, e.huber);
    lin.active = true;
    lin.robust = drho;
    lin.w = w * drho;
    lin.cost = 0.5 * rho_s;
    lin
}

/// Adjoints `Ad(T_th)` of each (host, target) pair of an inverse-depth problem (empty for
/// world points), at the poses the edges were linearised at.
pub fn pair_adjoints(poses: &[SE3], points: &Points, st: &Structure) -> Vec<RelativePose> {
    match points {
        Points::InverseDepth { .. } => {
            st.pairs.par_iter().map(|&(h, t)| RelativePose::new(&poses[h], &poses[t])).collect()
        }
        // World points: the pair (t, t) carries the camera's own rotation matrix and
        // translation (its adjoint is unused).
        Points::World(_) => st
            .pairs
            .par_iter()
            .map(|&(_, t)| RelativePose {
                rotation: poses[t].rot.matrix(),
                translation: poses[t].t,
                adjoint: nalgebra::Matrix6::zeros(),
            })
            .collect(),
    }
}

/// Linearises every edge into `out` (reused between iterations to avoid reallocation) and
/// returns the pairs' relative poses.
pub fn linearize_into(
    out: &mut Vec<EdgeLin>,
    poses: &[SE3],
    problem: &Problem,
    points: &Points,
    st: &Structure,
    opts: &Options,
) -> Vec<RelativePose> {
    let rel = pair_adjoints(poses, points, st);
    // Written in place: an EdgeLin is a few hundred bytes, and moving each into a fresh
    // vector showed up as memmove and page faults in profiles.
    out.resize(problem.edges.len(), EdgeLin::default());
    out.par_iter_mut().zip(problem.edges.par_iter()).enumerate().for_each(|(i, (o, e))| {
        *o = linearize_edge(poses, problem, points, e, rel.get(st.edge_pair[i]), opts);
    });
    rel
}

pub fn linearize_all(poses: &[SE3], problem: &Problem, points: &Points, st: &Structure, opts: &Options) -> Vec<EdgeLin> {
    let mut out = Vec::with_capacity(problem.edges.len());
    linearize_into(&mut out, poses, problem, points, st, opts);
    out
}

/// Total robust cost, summed in edge order (deterministic for any thread count).
pub fn total_cost(lins: &[EdgeLin]) -> f64 {
    lins.iter().map(|l| l.cost).sum()
}
