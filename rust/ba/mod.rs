//! Window and global bundle adjustment: Levenberg–Marquardt on the Schur-reduced system
//! (paper §3.2, eq. 8: min Σ ‖Π(T_τ, P_i) − (p_τ^i + Δp_τ^i)‖²_w).

pub mod linear;
pub mod linearize;
pub mod problem;
pub mod schur;
pub mod synthetic;
pub mod workspace;

pub use problem::{information_sqrt, DepthPrior, Edge, EdgeJacobians, LinearSolver, Options, Points, Problem, Solution, Status};

use crate::camera::RelativePose;
use crate::error::{Error, Result};
use crate::lie::SE3;
use linear::{use_dense, SparseSystem};
use linearize::EdgeLin;
use nalgebra::{SVector, Vector3, Vector6};
use schur::{model_terms, Context, DenseStep, SparseStep, Structure};
use workspace::Workspace;

/// Absolute damping added to every diagonal entry: keeps S positive definite for poses and
/// points without active edges (their update is then exactly zero).
const ABSOLUTE_DAMPING: f64 = 1e-9;
const MAX_LAMBDA: f64 = 1e12;
const MIN_LAMBDA: f64 = 1e-12;
/// Chord steps start at a step whose predicted decrease, and continue after a chord step
/// whose actual decrease, is at most this fraction of the accepted step's before it.
const CHORD_MIN_GAIN: f64 = 0.05;
/// ... and only at light damping (Gauss–Newton-like steps): under heavy damping a small
/// predicted decrease says "short step", not "converging".
const CHORD_MAX_LAMBDA: f64 = 1e-2;

/// How λ (relative to the Hessian diagonal) changes after each step.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Damping {
    /// λ ← λ/3 on an accepted step, λ ← max(10 λ, 1e-6) on a rejected one.
    Marquardt,
    /// Nielsen's gain-ratio rule: with ρ = actual / predicted decrease,
    /// λ ← λ·max(1/3, 1 − (2ρ − 1)³) and ν ← 2 on acceptance; λ ← max(ν λ, 1e-6) and
    /// ν ← 2ν on rejection.
    Nielsen,
}

/// The damping rule `solve` uses (see `benches/results/compare_ba.md` for the comparison).
pub const DEFAULT_DAMPING: Damping = Damping::Marquardt;

/// Solves the problem; `Err` only for invalid input. Degenerate geometry gives a status.
pub fn solve(problem: &Problem, opts: &Options) -> Result<Solution> {
    solve_with(problem, opts, DEFAULT_DAMPING)
}

/// `solve` with an explicit damping rule.
pub fn solve_with(problem: &Problem, opts: &Options, damping: Damping) -> Result<Solution> {
    problem.validate()?;
    if opts.max_iterations > 10_000 {
        return Err(Error::invalid("max_iterations", "at most 10000"));
    }
    let solve = || match problem.points {
        Points::InverseDepth { .. } => run::<1>(problem, opts, damping),
        Points::World(_) => run::<3>(problem, opts, damping),
    };
    if schur::runs_parallel(problem.edges.len()) {
        // One hop into the rayon pool for the whole solve, instead of one per parallel step.
        rayon::scope(|_| solve())
    } else {
        // Serial solves stay on the caller's thread (and its caches: the binding has just
        // written the problem there).
        solve()
    }
}

/// The problem's structure (the edges as (point, host pose, target pose)).
pub(crate) fn structure(problem: &Problem) -> Structure {
    Structure::new(problem.poses.len(), problem.n_fixed, problem.points.len(), &edge_poses(problem))
}

/// Inverse-depth points' hosts and host pixels (empty for world points) and the points as
/// D-vectors at the problem's start.
pub(crate) type StartState<'a, const D: usize> = (&'a [usize], &'a [nalgebra::Vector2<f64>], Vec<SVector<f64, D>>);

pub(crate) fn start_state<const D: usize>(problem: &Problem) -> StartState<'_, D> {
    match &problem.points {
        Points::InverseDepth { host, pixel, inverse_depth } => {
            (host, pixel, inverse_depth.iter().map(|&z| SVector::from_element(z)).collect())
        }
        Points::World(p) => (&[], &[], p.iter().map(|p| SVector::from_fn(|i, _| p[i])).collect()),
    }
}

/// Each edge as (point, host pose, target pose); host == target for world points.
pub(crate) fn edge_poses(problem: &Problem) -> Vec<(usize, usize, usize)> {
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

enum Reduced<'a, const D: usize> {
    Dense(&'a mut DenseStep<D>),
    Sparse(Box<(SparseStep<D>, SparseSystem)>),
}

struct Lambda {
    lambda: f64,
    nu: f64,
    rule: Damping,
}

impl Lambda {
    /// Returns false when λ ran past its limit.
    fn reject(&mut self) -> bool {
        match self.rule {
            Damping::Marquardt => self.lambda = (self.lambda * 10.0).max(1e-6),
            Damping::Nielsen => {
                self.lambda = (self.lambda * self.nu).max(1e-6);
                self.nu *= 2.0;
            }
        }
        self.lambda <= MAX_LAMBDA
    }

    fn accept(&mut self, gain_ratio: f64) {
        let factor = match self.rule {
            Damping::Marquardt => 1.0 / 3.0,
            Damping::Nielsen => {
                self.nu = 2.0;
                if gain_ratio.is_finite() {
                    (1.0 - (2.0 * gain_ratio - 1.0).powi(3)).max(1.0 / 3.0)
                } else {
                    1.0 / 3.0
                }
            }
        };
        self.lambda = (self.lambda * factor).max(MIN_LAMBDA);
    }
}

fn run<const D: usize>(problem: &Problem, opts: &Options, damping: Damping) -> Result<Solution> {
    let st = structure(problem);
    let (host, pixel, mut x) = start_state::<D>(problem);
    let ctx = Context { st: &st, problem, opts, host, pixel };
    let mut poses = problem.poses.clone();
    let mut ws = Workspace::<D>::take(&st, use_dense(&st, opts.linear_solver));
    let Workspace { lin, cand: cand_lin, dense } = &mut ws;
    lin.compute(&ctx, &poses, &x);
    let initial_cost = lin.cost;
    let mut cost = initial_cost;
    let mut lambda = Lambda { lambda: opts.initial_lambda.max(0.0), nu: 2.0, rule: damping };
    let mut iterations = 0;
    let mut status = Status::MaxIterations;

    let nothing_to_do = lin.n_active == 0 || (st.n_free == 0 && problem.points.is_empty());
    let mut reduced = if nothing_to_do {
        status = Status::Degenerate;
        None
    } else if let Some(d) = dense.as_mut() {
        Some(Reduced::Dense(d))
    } else {
        let sys = SparseSystem::new(&st).ok_or_else(|| {
            Error::Numerical("symbolic factorisation of the reduced camera system failed".into())
        })?;
        Some(Reduced::Sparse(Box::new((SparseStep::<D>::new(&st), sys))))
    };
    let mut cand = reduced.as_ref().map(|_| (poses.clone(), x.clone()));
    let mut dpose = vec![0.0; 6 * st.n_free];
    let mut dpoint = vec![SVector::<f64, D>::zeros(); x.len()];
    let chord_allowed =
        opts.chord_threshold > 0.0 && damping == Damping::Marquardt && matches!(reduced, Some(Reduced::Dense(_)));
    let mut chording = false;
    let mut last_decrease: Option<f64> = None;
    let mut chord_steps = 0;

    while let (Some(red), Some((cand_poses, cand_x))) = (reduced.as_mut(), cand.as_mut()) {
        if iterations >= opts.max_iterations {
            break;
        }
        iterations += 1;
        let reused = chording;
        chord_steps += usize::from(reused);
        if !reused {
            // Full steps after chord steps start from a full linearisation of this state.
            lin.refresh(&ctx, &poses, &x);
        }
        let solved = match red {
            Reduced::Dense(d) if reused => d.resolve(&st, lin, &mut dpose),
            Reduced::Dense(d) => d.solve(&st, lin, lambda.lambda, ABSOLUTE_DAMPING, &mut dpose),
            Reduced::Sparse(b) => {
                let (step, sys) = &mut **b;
                step.reduce(&st, lin, lambda.lambda, ABSOLUTE_DAMPING);
                sys.solve(&step.columns, &step.rhs, &mut dpose)
            }
        };
        if solved.is_none() {
            chording = false;
            if reused {
                continue;
            }
            if !lambda.reject() {
                status = Status::NoProgress;
                break;
            }
            continue;
        }
        match red {
            Reduced::Dense(d) => d.back_substitute(&dpose, &mut dpoint),
            Reduced::Sparse(b) => b.0.back_substitute(&st, lin, &dpose, &mut dpoint),
        }
        let step2: f64 = dpose.iter().map(|v| v * v).sum::<f64>()
            + dpoint.iter().map(|d| d.norm_squared()).sum::<f64>();
        for (s, (cp, p)) in cand_poses.iter_mut().zip(&poses).enumerate().skip(problem.n_fixed) {
            let s = s - problem.n_fixed;
            *cp = SE3::exp(&Vector6::from_column_slice(&dpose[6 * s..6 * s + 6])).compose(p);
        }
        for ((c, p), d) in cand_x.iter_mut().zip(&x).zip(&dpoint) {
            *c = p + d;
        }
        if !chording && chord_allowed {
            // Chord steps pay only where the iteration converges fast (the Hessian then
            // hardly changes). When this step's predicted decrease is a CHORD_MIN_GAIN
            // fraction of the last actual one, its reduced system is frozen: the candidate
            // gets only a gradient pass and the next steps reuse the factorisation.
            if let Some(last) = last_decrease {
                let (gd, dd) = model_terms(lin, &st, lambda.lambda, ABSOLUTE_DAMPING, &dpose, &dpoint);
                let predicted = 0.5 * (dd - gd);
                chording = lambda.lambda <= CHORD_MAX_LAMBDA
                    && predicted <= CHORD_MIN_GAIN * last
                    && predicted < opts.chord_threshold * cost;
            }
        }
        if !chording {
            cand_lin.compute(&ctx, cand_poses, cand_x);
        } else {
            cand_lin.compute_gradient(&ctx, cand_poses, cand_x);
        }
        let new_cost = cand_lin.cost;
        // A chord step that lowers the cost by masking edges is not trusted (its frozen
        // system did not see them go): it ends the chord steps like a rejected one.
        let masks_more = reused && cand_lin.n_active < lin.n_active;
        let masks_changed = cand_lin.n_active != lin.n_active;
        if new_cost.is_finite() && new_cost <= cost && !masks_more {
            let decrease = cost - new_cost;
            let gain_ratio = if damping == Damping::Nielsen {
                let (gd, dd) = model_terms(lin, &st, lambda.lambda, ABSOLUTE_DAMPING, &dpose, &dpoint);
                let predicted = 0.5 * (dd - gd);
                if predicted > 0.0 { decrease / predicted } else { f64::NAN }
            } else {
                f64::NAN
            };
            std::mem::swap(&mut poses, cand_poses);
            std::mem::swap(&mut x, cand_x);
            if !chording {
                std::mem::swap(lin, cand_lin);
            } else {
                lin.swap_gradient(cand_lin);
            }
            if !reused {
                // (A chord step keeps the frozen system's λ: full steps resume from it.)
                lambda.accept(gain_ratio);
            }
            let converged = decrease <= opts.function_tolerance * cost || step2.sqrt() <= opts.step_tolerance;
            let fast = last_decrease.is_some_and(|last| decrease <= CHORD_MIN_GAIN * last);
            if chording && !converged && ((reused && !fast) || masks_changed) {
                // The frozen system is stale (slow decrease, or the step that froze it
                // changed the masks): back to full steps.
                chording = false;
            }
            last_decrease = Some(decrease);
            cost = new_cost;
            if converged {
                status = Status::Converged;
                break;
            }
        } else if reused {
            // The frozen system no longer gives a decrease: full steps again (λ unchanged:
            // the next full step decides).
            chording = false;
        } else {
            chording = false;
            if !lambda.reject() {
                status = Status::NoProgress;
                break;
            }
        }
    }

    let points = match &problem.points {
        Points::InverseDepth { host, pixel, .. } => {
            Points::InverseDepth { host: host.clone(), pixel: pixel.clone(), inverse_depth: x.iter().map(|v| v[0]).collect() }
        }
        Points::World(_) => Points::World(x.iter().map(|v| Vector3::new(v[0], v[1 % D], v[2 % D])).collect()),
    };
    let n_edges = problem.edges.len();
    let mut residuals = vec![nalgebra::Vector2::zeros(); n_edges];
    let mut active = vec![false; n_edges];
    let mut robust_weight = vec![0.0; n_edges];
    for (pe, er) in st.point_edge_refs.iter().enumerate() {
        let e = er.edge as usize;
        residuals[e] = lin.residual[pe];
        active[e] = lin.active[pe];
        robust_weight[e] = lin.robust[pe];
    }
    drop(reduced);
    ws.give_back();
    let jacobians = opts.return_jacobians.then(|| {
        let lins = linearize::linearize_all(&poses, problem, &points, &st, opts);
        let rel = linearize::pair_adjoints(&poses, &points, &st);
        export_jacobians::<D>(&st, &lins, &rel)
    });
    Ok(Solution {
        poses,
        points,
        residuals,
        active,
        robust_weight,
        initial_cost,
        final_cost: cost,
        iterations,
        chord_steps,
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

/// Runs the fused linearisation pass `repeats` times at the problem's start (the per-pass
/// cost the criterion bench `*_linearize` measures); returns the cost of the last pass.
#[doc(hidden)]
pub fn repeat_linearization(problem: &Problem, repeats: usize) -> f64 {
    fn go<const D: usize>(problem: &Problem, repeats: usize) -> f64 {
        let st = structure(problem);
        let (host, pixel, x) = start_state::<D>(problem);
        let opts = Options::default();
        let ctx = Context { st: &st, problem, opts: &opts, host, pixel };
        let mut lin = schur::Linearization::<D>::new(&st);
        for _ in 0..repeats {
            lin.compute(&ctx, &problem.poses, &x);
        }
        lin.cost
    }
    match problem.points {
        Points::InverseDepth { .. } => go::<1>(problem, repeats),
        Points::World(_) => go::<3>(problem, repeats),
    }
}
