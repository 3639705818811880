//! SE(3) and Sim(3) pose-graph optimisation: Levenberg–Marquardt with analytic Jacobians,
//! faer sparse Cholesky (symbolic factorisation reused), Huber / Cauchy kernels, the gauge
//! fixed by constant vertices, and a g2o reader / writer (`g2o`).
//!
//! # Objective
//! For vertices `T_i` and edges `(i, j, Z_ij, Ω_ij)` the error is `e = log(Z⁻¹ T_i⁻¹ T_j)`
//! (se(3) `[ρ, φ]` or sim(3) `[ρ, φ, σ]`, see `group`) and the cost is
//!
//! `F = ½ Σ_edges ρ(s),  s = eᵀ Ω e`,
//!
//! with `ρ(s) = s` (no kernel), Huber `ρ(s) = s` for `s ≤ c²`, `2c√s − c²` above, or Cauchy
//! `ρ(s) = c² ln(1 + s/c²)`, where `c` is the kernel threshold on the whitened error norm
//! `√s`. Without a kernel this is GTSAM's `BetweenFactor<Pose3>` error (its Logmap chart,
//! with g2o's `[t, q]`-ordered information mapped to `[ρ, φ]`).
//!
//! # Solver
//! Levenberg–Marquardt on the Gauss–Newton normal equations (robust kernels by iteratively
//! reweighted least squares, weight `ρ'(s)`), Marquardt damping `H + λ diag(H)`, Nielsen's
//! update of λ from the gain ratio. Deterministic: a single thread, a fixed ordering.
//! Optionally started from a chordal initialisation (`init`, `Initialization::Chordal`).
//!
//! Stopping: an accepted step lowers the cost by less than `function_tolerance` relatively,
//! or the model predicts less than that, or (after two consecutive steps whose gain ratio is
//! within [0.75, 1.25]) the extrapolated next decrease `d_k²/d_{k−1}` is below it; the largest gradient entry is below
//! `gradient_tolerance`; the largest step entry is below `step_tolerance`; λ exceeds 1e16
//! (`NoProgress`); or `max_iterations` linear solves have run.

pub mod g2o;
pub mod group;
pub mod information;
pub mod init;
pub mod linear;
pub mod synthetic;

pub use group::{edge_error, edge_jacobians, retract, PoseGroup};
pub use information::{InformationPolicy, DEFAULT_REPAIR_FLOOR};
pub use linear::LinearSolver;

use crate::error::{Error, Result};
use crate::lie::{Sim3, SE3};
use linear::{Normal, Solver, Structure};
use nalgebra::{SMatrix, SVector};

/// One relative-pose constraint: `Z ≈ T_i⁻¹ T_j` with information `Ω` (tangent order).
#[derive(Clone, Copy, Debug)]
pub struct Edge<G, const D: usize> {
    pub i: usize,
    pub j: usize,
    pub measurement: G,
    pub information: SMatrix<f64, D, D>,
}

/// Vertices, edges and the constant vertices that fix the gauge.
#[derive(Clone, Debug)]
pub struct PoseGraph<G, const D: usize> {
    pub poses: Vec<G>,
    pub edges: Vec<Edge<G, D>>,
    /// Vertices held constant (at least one: the gauge).
    pub fixed: Vec<usize>,
}

pub type Se3Graph = PoseGraph<SE3, 6>;
pub type Sim3Graph = PoseGraph<Sim3, 7>;

/// Robust kernel with its threshold `c` on the whitened error norm `√(eᵀΩe)`.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub enum Robust {
    #[default]
    None,
    Huber(f64),
    Cauchy(f64),
}

impl Robust {
    /// `(ρ(s), ρ'(s))`.
    pub fn eval(&self, s: f64) -> (f64, f64) {
        match *self {
            Robust::None => (s, 1.0),
            Robust::Huber(c) => {
                let c2 = c * c;
                if s <= c2 {
                    (s, 1.0)
                } else {
                    let r = s.sqrt();
                    (2.0 * c * r - c2, c / r)
                }
            }
            Robust::Cauchy(c) => {
                let c2 = c * c;
                (c2 * (s / c2).ln_1p(), 1.0 / (1.0 + s / c2))
            }
        }
    }

    /// The threshold `c`, if any.
    pub fn threshold(&self) -> Option<f64> {
        match *self {
            Robust::None => None,
            Robust::Huber(c) | Robust::Cauchy(c) => Some(c),
        }
    }
}

#[derive(Clone, Copy, Debug)]
pub struct Options {
    /// Levenberg–Marquardt iterations; each linear solve counts, accepted or not.
    pub max_iterations: usize,
    /// Initial damping λ, relative to the Hessian diagonal.
    pub initial_lambda: f64,
    /// Converged when an accepted step lowers the cost by less than this, relatively.
    pub function_tolerance: f64,
    /// Converged when the largest gradient entry falls below this.
    pub gradient_tolerance: f64,
    /// Converged when the largest update entry falls below this.
    pub step_tolerance: f64,
    pub robust: Robust,
    pub linear_solver: LinearSolver,
    /// Where Levenberg–Marquardt starts.
    pub initialization: Initialization,
}

/// The starting point of the optimisation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Initialization {
    /// The graph's poses as given.
    #[default]
    Given,
    /// Chordal rotations and least-squares translations (`init`), computed from the edges and
    /// the constant vertices alone; robust to a poor initial guess but not to false edges.
    Chordal,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            max_iterations: 100,
            initial_lambda: 1e-8,
            function_tolerance: 1e-10,
            gradient_tolerance: 0.0,
            step_tolerance: 1e-12,
            robust: Robust::None,
            linear_solver: LinearSolver::Auto,
            initialization: Initialization::Given,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Status {
    /// A tolerance was met.
    Converged,
    /// `max_iterations` ran out first.
    MaxIterations,
    /// Damping grew without finding a decrease (a minimum to rounding precision).
    NoProgress,
}

impl Status {
    pub fn as_str(&self) -> &'static str {
        match self {
            Status::Converged => "converged",
            Status::MaxIterations => "max_iterations",
            Status::NoProgress => "no_progress",
        }
    }
}

#[derive(Clone, Debug)]
pub struct Solution<G> {
    pub poses: Vec<G>,
    /// `½ Σ ρ(eᵀΩe)` at the given poses and at the end.
    pub initial_cost: f64,
    pub final_cost: f64,
    /// Linear solves (accepted or rejected steps).
    pub iterations: usize,
    /// Accepted steps.
    pub accepted: usize,
    pub status: Status,
    /// `eᵀΩe` per edge at the final state.
    pub edge_chi2: Vec<f64>,
    /// `ρ'(eᵀΩe)` per edge at the final state (1 without a kernel).
    pub robust_weight: Vec<f64>,
    /// Per edge: whitened error above the kernel threshold (`eᵀΩe > c²`); all false without
    /// a kernel.
    pub outlier: Vec<bool>,
}

impl<G: PoseGroup<D>, const D: usize> PoseGraph<G, D> {
    /// Checks indices and values; every failure names the argument and the entry.
    pub fn validate(&self) -> Result<()> {
        let n = self.poses.len();
        if n == 0 {
            return Err(Error::invalid("poses", "at least one vertex"));
        }
        let mut buf = vec![0.0; G::STORAGE];
        for (k, p) in self.poses.iter().enumerate() {
            p.write(&mut buf);
            G::check_slice(&buf).map_err(|e| Error::invalid("poses", format!("vertex {k}: {e}")))?;
        }
        if self.fixed.is_empty() {
            return Err(Error::invalid("fixed", "at least one constant vertex (the gauge)"));
        }
        if let Some(&f) = self.fixed.iter().find(|&&f| f >= n) {
            return Err(Error::invalid("fixed", format!("vertex indices in [0, {n}); got {f}")));
        }
        for (k, e) in self.edges.iter().enumerate() {
            if e.i >= n || e.j >= n {
                return Err(Error::invalid(
                    "edges",
                    format!("vertex indices in [0, {n}); edge {k} joins {} and {}", e.i, e.j),
                ));
            }
            if e.i == e.j {
                return Err(Error::invalid("edges", format!("two distinct vertices; edge {k} joins {} to itself", e.i)));
            }
            e.measurement.write(&mut buf);
            G::check_slice(&buf).map_err(|m| Error::invalid("measurements", format!("edge {k}: {m}")))?;
            if let Some(why) = information::defect(&e.information) {
                return Err(Error::invalid(
                    "information",
                    format!("symmetric positive definite matrices; edge {k} ({}–{}) is {why}", e.i, e.j),
                ));
            }
        }
        Ok(())
    }

    /// Applies `policy` to every information matrix: returns the repaired edges' indices, or
    /// the first rejected edge as an error.
    pub fn check_information(&mut self, policy: InformationPolicy) -> Result<Vec<usize>> {
        if let InformationPolicy::Repair { floor } = policy {
            information::check_floor(floor).map_err(|e| Error::invalid("repair_floor", e))?;
        }
        let mut repaired = Vec::new();
        for (k, e) in self.edges.iter_mut().enumerate() {
            match information::apply(&e.information, policy) {
                Ok(None) => {}
                Ok(Some(m)) => {
                    e.information = m;
                    repaired.push(k);
                }
                Err(why) => {
                    return Err(Error::invalid(
                        "information",
                        format!("symmetric positive definite matrices; edge {k} ({}–{}) is {why}", e.i, e.j),
                    ))
                }
            }
        }
        Ok(repaired)
    }
}

fn check_options(opts: &Options) -> Result<()> {
    if opts.max_iterations > 100_000 {
        return Err(Error::invalid("max_iterations", "at most 100000"));
    }
    for (name, v) in [
        ("initial_lambda", opts.initial_lambda),
        ("function_tolerance", opts.function_tolerance),
        ("gradient_tolerance", opts.gradient_tolerance),
        ("step_tolerance", opts.step_tolerance),
    ] {
        if !(v >= 0.0 && v.is_finite()) {
            return Err(Error::invalid(name, format!("finite and >= 0, got {v}")));
        }
    }
    if let Some(c) = opts.robust.threshold() {
        if !(c > 0.0 && c.is_finite()) {
            return Err(Error::invalid("robust_threshold", format!("finite and > 0, got {c}")));
        }
    }
    Ok(())
}

/// Per-edge linearisation: error, Jacobians, `s = eᵀΩe`.
struct Lin<const D: usize> {
    e: SVector<f64, D>,
    ji: SMatrix<f64, D, D>,
    jj: SMatrix<f64, D, D>,
    s: f64,
}

fn linearize<G: PoseGroup<D>, const D: usize>(
    poses: &[G],
    edges: &[Edge<G, D>],
    z_inv: &[G],
    robust: Robust,
    out: &mut Vec<Lin<D>>,
) -> Result<f64> {
    out.clear();
    let mut cost = 0.0;
    for (e, zi) in edges.iter().zip(z_inv) {
        let (r, ji, jj) = edge_jacobians(zi, &poses[e.i], &poses[e.j])?;
        let s = r.dot(&(e.information * r));
        cost += robust.eval(s).0;
        out.push(Lin { e: r, ji, jj, s });
    }
    Ok(0.5 * cost)
}

fn assemble<G, const D: usize>(
    st: &Structure,
    edges: &[Edge<G, D>],
    lins: &[Lin<D>],
    robust: Robust,
    sys: &mut Normal<D>,
) {
    sys.clear();
    for ((edge, lin), slot) in edges.iter().zip(lins).zip(&st.slots) {
        let w = robust.eval(lin.s).1;
        let omega = edge.information * w;
        let oe = omega * lin.e;
        let oji = omega * lin.ji;
        let ojj = omega * lin.jj;
        if let Some(a) = slot.ki {
            sys.diag[a] += lin.ji.transpose() * oji;
            sys.grad[a] += lin.ji.transpose() * oe;
        }
        if let Some(b) = slot.kj {
            sys.diag[b] += lin.jj.transpose() * ojj;
            sys.grad[b] += lin.jj.transpose() * oe;
        }
        if let Some((idx, i_is_row)) = slot.off {
            if i_is_row {
                sys.off[idx] += lin.ji.transpose() * ojj;
            } else {
                sys.off[idx] += lin.jj.transpose() * oji;
            }
        }
    }
}

/// `½ Σ ρ(eᵀΩe)` and the per-edge `eᵀΩe` at `poses`.
pub fn evaluate<G: PoseGroup<D>, const D: usize>(
    poses: &[G],
    edges: &[Edge<G, D>],
    robust: Robust,
) -> (f64, Vec<f64>) {
    let chi2: Vec<f64> = edges
        .iter()
        .map(|e| {
            let r = edge_error(&e.measurement.inverse(), &poses[e.i], &poses[e.j]);
            r.dot(&(e.information * r))
        })
        .collect();
    let cost = 0.5 * chi2.iter().map(|&s| robust.eval(s).0).sum::<f64>();
    (cost, chi2)
}

/// The objective `½ Σ ρ(eᵀΩe)` of a graph at its current poses (validated first).
pub fn cost<G: PoseGroup<D>, const D: usize>(graph: &PoseGraph<G, D>, robust: Robust) -> Result<f64> {
    graph.validate()?;
    Ok(evaluate(&graph.poses, &graph.edges, robust).0)
}

const MAX_LAMBDA: f64 = 1e16;
/// Smallest factor by which an accepted step lowers λ: Nielsen's `max(1/3, 1 − (2ρ − 1)³)`
/// with its floor lowered to 1/10, which lets λ fall faster on the well-modelled steps that
/// dominate pose graphs started from odometry.
const MIN_DECREASE: f64 = 0.1;
const MIN_LAMBDA: f64 = 1e-16;

/// Optimises the graph; `Err` for invalid input (or a failed numerical step).
pub fn optimize<G: PoseGroup<D>, const D: usize>(graph: &PoseGraph<G, D>, opts: &Options) -> Result<Solution<G>> {
    graph.validate()?;
    check_options(opts)?;
    let n = graph.poses.len();
    let mut free = vec![false; n];
    for e in &graph.edges {
        free[e.i] = true;
        free[e.j] = true;
    }
    for &f in &graph.fixed {
        free[f] = false;
    }
    let pairs: Vec<(usize, usize)> = graph.edges.iter().map(|e| (e.i, e.j)).collect();
    let st = Structure::new(&free, &pairs);
    let mut solver = Solver::new::<D>(&st, opts.linear_solver)
        .ok_or_else(|| Error::Numerical("symbolic Cholesky factorisation failed".into()))?;
    let z_inv: Vec<G> = graph.edges.iter().map(|e| e.measurement.inverse()).collect();
    let robust = opts.robust;

    let initial_cost = evaluate(&graph.poses, &graph.edges, robust).0;
    let mut poses = match opts.initialization {
        Initialization::Given => graph.poses.clone(),
        Initialization::Chordal => init::chordal(&graph.poses, &graph.edges, &st, opts.linear_solver)?,
    };
    let mut lins = Vec::with_capacity(graph.edges.len());
    let mut cand_lins = Vec::with_capacity(graph.edges.len());
    let mut cost = linearize(&poses, &graph.edges, &z_inv, robust, &mut lins)?;
    let mut sys = Normal::<D>::zeros(&st);
    assemble(&st, &graph.edges, &lins, robust, &mut sys);

    let mut lambda = opts.initial_lambda.max(MIN_LAMBDA);
    let mut nu = 2.0;
    let mut iterations = 0;
    let mut accepted = 0;
    let mut status = Status::MaxIterations;
    let mut candidate = poses.clone();
    // Relative decrease of the last accepted, well-modelled step.
    let mut previous: Option<f64> = None;
    if st.n_free == 0 {
        status = Status::Converged;
    }
    while status == Status::MaxIterations && iterations < opts.max_iterations {
        let gmax = sys.grad.iter().map(|g| g.amax()).fold(0.0, f64::max);
        if gmax <= opts.gradient_tolerance {
            status = Status::Converged;
            break;
        }
        iterations += 1;
        let Some(dx) = solver.solve(&st, &sys, lambda) else {
            // Not positive definite at this damping: damp more.
            lambda *= nu;
            nu *= 2.0;
            if lambda > MAX_LAMBDA {
                status = Status::NoProgress;
            }
            continue;
        };
        let step_max = dx.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        // Predicted decrease of the quadratic model: −gᵀδ − ½δᵀHδ = ½δᵀ(λDδ − g).
        let mut predicted = 0.0;
        for (k, g) in sys.grad.iter().enumerate() {
            let d = SVector::<f64, D>::from_column_slice(&dx[D * k..D * k + D]);
            let hd = &sys.diag[k];
            for c in 0..D {
                predicted += d[c] * (lambda * hd[(c, c)].clamp(linear::MIN_DIAGONAL, linear::MAX_DIAGONAL) * d[c] - g[c]);
            }
        }
        predicted *= 0.5;
        if predicted <= opts.function_tolerance * cost {
            // The model promises no decrease worth a step: a minimum to the tolerance.
            status = Status::Converged;
            break;
        }
        for (v, p) in candidate.iter_mut().enumerate() {
            *p = match st.var[v] {
                Some(k) => retract(&poses[v], &SVector::<f64, D>::from_column_slice(&dx[D * k..D * k + D])),
                None => poses[v],
            };
        }
        // A candidate where a Jacobian is singular is rejected like one that raises the cost.
        let new_cost = linearize(&candidate, &graph.edges, &z_inv, robust, &mut cand_lins).unwrap_or(f64::INFINITY);
        let actual = cost - new_cost;
        if new_cost.is_finite() && actual > 0.0 {
            let rho = if predicted > 0.0 { actual / predicted } else { 1.0 };
            lambda = (lambda * MIN_DECREASE.max(1.0 - (2.0 * rho - 1.0).powi(3))).max(MIN_LAMBDA);
            nu = 2.0;
            std::mem::swap(&mut poses, &mut candidate);
            std::mem::swap(&mut lins, &mut cand_lins);
            let rel = actual / cost.max(f64::MIN_POSITIVE);
            cost = new_cost;
            accepted += 1;
            assemble(&st, &graph.edges, &lins, robust, &mut sys);
            // Two consecutive well-modelled steps: the next decrease is about rel²/rel_prev
            // (exact for linear convergence, an overestimate for faster), so stop when that
            // is below the tolerance instead of paying a solve to find out.
            let well_modelled = (0.75..=1.25).contains(&rho);
            let extrapolated = match previous {
                Some(prev) if well_modelled && prev > rel => rel * rel / prev,
                _ => f64::INFINITY,
            };
            previous = well_modelled.then_some(rel);
            if rel < opts.function_tolerance || extrapolated < opts.function_tolerance || step_max < opts.step_tolerance {
                status = Status::Converged;
            }
        } else {
            previous = None;
            if step_max < opts.step_tolerance {
                status = Status::Converged;
                break;
            }
            lambda *= nu;
            nu *= 2.0;
            if lambda > MAX_LAMBDA {
                status = Status::NoProgress;
            }
        }
    }
    let (final_cost, edge_chi2) = evaluate(&poses, &graph.edges, robust);
    let robust_weight = edge_chi2.iter().map(|&s| robust.eval(s).1).collect();
    let outlier = match robust.threshold() {
        Some(c) => edge_chi2.iter().map(|&s| s > c * c).collect(),
        None => vec![false; edge_chi2.len()],
    };
    Ok(Solution {
        poses,
        initial_cost,
        final_cost,
        iterations,
        accepted,
        status,
        edge_chi2,
        robust_weight,
        outlier,
    })
}
