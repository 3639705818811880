//! Window and global bundle adjustment: Levenberg–Marquardt on the Schur-reduced system
//! (paper §3.2, eq. 8: min Σ ‖Π(T_τ, P_i) − (p_τ^i + Δp_τ^i)‖²_w).

pub mod linear;
pub mod linearize;
pub mod problem;
pub mod schur;
pub mod synthetic;

pub use problem::{Edge, EdgeJacobians, LinearSolver, Options, Points, Problem, Solution, Status};

use crate::error::{Error, Result};
use crate::lie::SE3;
use linear::ReducedSolver;
use crate::camera::RelativePose;
use linearize::{linearize_into, total_cost, EdgeLin};
use nalgebra::{Vector3, Vector6};
use schur::{assemble_poses, back_substitute, point_systems, reduce_blocks, reduce_dense, Structure};

/// Absolute damping added to every diagonal entry: keeps S positive definite for poses and
/// points without active edges (their update is then exactly zero).
const ABSOLUTE_DAMPING: f64 = 1e-9;
const MAX_LAMBDA: f64 = 1e12;
const MIN_LAMBDA: f64 = 1e-12;

/// Solves the problem; `Err` only for invalid input. Degenerate geometry gives a status.
pub fn solve(problem: &Problem, opts: &Options) -> Result<Solution> {
    problem.validate()?;
    if opts.max_iterations > 10_000 {
        return Err(Error::invalid("max_iterations", "at most 10000"));
    }
    // One hop into the rayon pool for the whole solve, instead of one per parallel step.
    rayon::scope(|_| match problem.points {
        Points::InverseDepth { .. } => run::<1>(problem, opts),
        Points::World(_) => run::<3>(problem, opts),
    })
}

fn edge_poses(problem: &Problem) -> Vec<(usize, usize, usize)> {
    problem
        .edges
        .iter()
        .map(|e| {
            let host = match &problem.points {
                Points::InverseDepth { host, .. } => host[e.point],
                Points::World(_) => e.frame,
            };
            (e.point, host, e.frame)
        })
        .collect()
}

fn apply_update<const D: usize>(
    poses: &[SE3],
    points: &Points,
    n_fixed: usize,
    dpose: &[f64],
    dpoint: &[nalgebra::SVector<f64, D>],
) -> (Vec<SE3>, Points) {
    let mut new_poses = poses.to_vec();
    for (s, pose) in new_poses.iter_mut().skip(n_fixed).enumerate() {
        let d = Vector6::from_column_slice(&dpose[6 * s..6 * s + 6]);
        *pose = SE3::exp(&d).compose(pose);
    }
    let new_points = match points {
        Points::InverseDepth { host, pixel, inverse_depth } => Points::InverseDepth {
            host: host.clone(),
            pixel: pixel.clone(),
            inverse_depth: inverse_depth.iter().zip(dpoint).map(|(z, d)| z + d[0]).collect(),
        },
        Points::World(x) => Points::World(
            x.iter().zip(dpoint).map(|(p, d)| p + Vector3::new(d[0], d[1], d[2])).collect(),
        ),
    };
    (new_poses, new_points)
}

fn run<const D: usize>(problem: &Problem, opts: &Options) -> Result<Solution> {
    let st = Structure::new(problem.poses.len(), problem.n_fixed, problem.points.len(), &edge_poses(problem));
    let mut poses = problem.poses.clone();
    let mut points = problem.points.clone();
    let mut lins = Vec::with_capacity(problem.edges.len());
    let mut rel = linearize_into(&mut lins, &poses, problem, &points, &st, opts);
    let mut cand_lins = Vec::with_capacity(lins.len());
    let initial_cost = total_cost(&lins);
    let mut cost = initial_cost;
    let mut lambda = opts.initial_lambda.max(0.0);
    let mut iterations = 0;
    let mut status = Status::MaxIterations;

    let nothing_to_do = !lins.iter().any(|l| l.active) || (st.n_free == 0 && problem.points.is_empty());
    let mut solver = if nothing_to_do {
        None
    } else {
        Some(ReducedSolver::new(&st, opts.linear_solver).ok_or_else(|| {
            Error::Numerical("symbolic factorisation of the reduced camera system failed".into())
        })?)
    };
    if nothing_to_do {
        status = Status::Degenerate;
    }

    while let Some(solver) = solver.as_mut() {
        if iterations >= opts.max_iterations {
            break;
        }
        iterations += 1;
        let pts = point_systems::<D>(&st, &lins, &rel, lambda, ABSOLUTE_DAMPING);
        let pose_system = assemble_poses(&st, &lins, &rel);
        let solved = match solver {
            ReducedSolver::Dense => {
                let (s, v) = reduce_dense::<D>(&st, pose_system, &pts, lambda, ABSOLUTE_DAMPING);
                ReducedSolver::solve_dense(s, &v)
            }
            ReducedSolver::Sparse(_) => {
                let red = reduce_blocks::<D>(&st, pose_system, &pts, lambda, ABSOLUTE_DAMPING);
                solver.solve_blocks(&st, &red)
            }
        };
        let Some(dpose) = solved else {
            lambda = (lambda * 10.0).max(1e-6);
            if lambda > MAX_LAMBDA {
                status = Status::NoProgress;
                break;
            }
            continue;
        };
        let dpoint = back_substitute::<D>(&st, &pts, &dpose);
        let step2: f64 = dpose.iter().map(|v| v * v).sum::<f64>()
            + dpoint.iter().map(|d| d.norm_squared()).sum::<f64>();
        let (cand_poses, cand_points) = apply_update::<D>(&poses, &points, problem.n_fixed, &dpose, &dpoint);
        let cand_rel = linearize_into(&mut cand_lins, &cand_poses, problem, &cand_points, &st, opts);
        let new_cost = total_cost(&cand_lins);
        if new_cost.is_finite() && new_cost <= cost {
            let decrease = cost - new_cost;
            poses = cand_poses;
            points = cand_points;
            std::mem::swap(&mut lins, &mut cand_lins);
            rel = cand_rel;
            lambda = (lambda / 3.0).max(MIN_LAMBDA);
            let converged = decrease <= opts.function_tolerance * cost || step2.sqrt() <= opts.step_tolerance;
            cost = new_cost;
            if converged {
                status = Status::Converged;
                break;
            }
        } else {
            lambda = (lambda * 10.0).max(1e-6);
            if lambda > MAX_LAMBDA {
                status = Status::NoProgress;
                break;
            }
        }
    }

    let jacobians = opts.return_jacobians.then(|| export_jacobians::<D>(&st, &lins, &rel));
    Ok(Solution {
        poses,
        points,
        residuals: lins.iter().map(|l| l.residual).collect(),
        active: lins.iter().map(|l| l.active).collect(),
        robust_weight: lins.iter().map(|l| l.robust).collect(),
        initial_cost,
        final_cost: cost,
        iterations,
        status,
        jacobians,
    })
}

fn export_jacobians<const D: usize>(st: &Structure, lins: &[EdgeLin], rel: &[RelativePose]) -> EdgeJacobians {
    let row_major = |m: &linearize::Mat2x6| {
        let mut out = [0.0; 12];
        for r in 0..2 {
            for c in 0..6 {
                out[r * 6 + c] = m[(r, c)];
            }
        }
        out
    };
    let d_host = lins
        .iter()
        .enumerate()
        .map(|(i, l)| match rel.get(st.edge_pair[i]) {
            Some(r) if l.host != l.target => row_major(&-(l.d_target * r.adjoint)),
            _ => [0.0; 12],
        })
        .collect();
    EdgeJacobians {
        d_host,
        d_target: lins.iter().map(|l| row_major(&l.d_target)).collect(),
        d_point: lins.iter().flat_map(|l| l.d_point[..2 * D].to_vec()).collect(),
    }
}
