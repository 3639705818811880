//! The bundle-adjustment problem: poses, points, observation edges, options and results.

use crate::camera::Pinhole;
use crate::error::{Error, Result};
use crate::lie::SE3;
use nalgebra::{Matrix2, Vector2, Vector3};

/// The unknown points, in one of two parameterisations.
#[derive(Clone, Debug)]
pub enum Points {
    /// Anchored inverse depth (DPVO): host frame, host pixel and the unknown ρ = 1/z.
    InverseDepth { host: Vec<usize>, pixel: Vec<Vector2<f64>>, inverse_depth: Vec<f64> },
    /// 3-D world points.
    World(Vec<Vector3<f64>>),
}

impl Points {
    pub fn len(&self) -> usize {
        match self {
            Points::InverseDepth { inverse_depth, .. } => inverse_depth.len(),
            Points::World(x) => x.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// One observation: point `point` seen in frame `frame` at `target` (the paper's p + Δp),
/// with a diagonal information `weight` (w) and an optional Huber threshold in whitened px.
#[derive(Clone, Copy, Debug)]
pub struct Edge {
    pub point: usize,
    pub frame: usize,
    pub target: Vector2<f64>,
    pub weight: Vector2<f64>,
    /// A full 2×2 information Ω = LᵀL instead of the diagonal `weight`: its upper Cholesky
    /// factor L, which whitens the residual (r → L r). `None`: the diagonal `weight`.
    pub sqrt_info: Option<Matrix2<f64>>,
    /// Huber threshold on the whitened residual norm; `f64::INFINITY` for plain least squares.
    pub huber: f64,
}

/// The upper Cholesky factor L of the information `[[w_x, w_xy], [w_xy, w_y]]` (Ω = LᵀL),
/// for `Edge::sqrt_info`; `None` when it is not positive definite (or not finite).
pub fn information_sqrt(w_x: f64, w_y: f64, w_xy: f64) -> Option<Matrix2<f64>> {
    let det = w_x * w_y - w_xy * w_xy;
    if !(w_x > 0.0 && det > 0.0 && det.is_finite()) {
        return None;
    }
    let a = w_x.sqrt();
    let b = w_xy / a;
    Some(Matrix2::new(a, b, 0.0, (w_y - b * b).sqrt()))
}

#[derive(Clone, Debug)]
pub struct Problem {
    /// World-to-camera poses `T_cw`.
    pub poses: Vec<SE3>,
    /// The first `n_fixed` poses are held constant (the gauge).
    pub n_fixed: usize,
    /// Per-frame pinhole intrinsics.
    pub intrinsics: Vec<Pinhole>,
    pub points: Points,
    pub edges: Vec<Edge>,
    /// Inverse-depth priors (a depth sensor's measurement at the host pixel): one per point
    /// or none (empty). Only for anchored inverse-depth points; weight 0 leaves a point free.
    pub depth_prior: Vec<DepthPrior>,
}

/// A prior `½ w (ρ − ρ₀)²` on a point's inverse depth, added to the cost of eq. 8.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DepthPrior {
    pub inverse_depth: f64,
    /// Information `1/σ_ρ²` in the units of the pixel weights (`w = 1`: σ = 1 px).
    pub weight: f64,
}

/// Which linear solver handles the reduced camera system.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LinearSolver {
    /// Dense for at most `DENSE_LIMIT` free poses, sparse above.
    Auto,
    Dense,
    Sparse,
}

#[derive(Clone, Copy, Debug)]
pub struct Options {
    /// Levenberg–Marquardt iterations (each linear solve counts, accepted or not).
    pub max_iterations: usize,
    /// Initial damping λ (relative to the Hessian diagonal).
    pub initial_lambda: f64,
    /// Stop when the relative cost decrease of an accepted step is below this.
    pub function_tolerance: f64,
    /// Stop when the update's norm is below this.
    pub step_tolerance: f64,
    /// Edges whose point lies closer than this in front of the observing camera are masked.
    pub min_depth: f64,
    /// Edges with a residual norm above this many pixels are masked (`INFINITY`: never).
    pub max_residual: f64,
    pub linear_solver: LinearSolver,
    /// Also return the per-edge Jacobians at the final state.
    pub return_jacobians: bool,
    /// Chord steps (dense reduced system, Marquardt damping, λ ≤ 1e-2): when a step's
    /// predicted decrease is below this fraction of the cost and below 0.05 × the last
    /// actual decrease (fast convergence), its factorised reduced system is kept and the
    /// following steps only re-evaluate the cost and the gradient; a chord step that
    /// converges slower than that, is rejected or masks more edges goes back to full
    /// steps. 0 turns them off.
    pub chord_threshold: f64,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            max_iterations: 20,
            initial_lambda: 1e-4,
            function_tolerance: 1e-10,
            step_tolerance: 1e-12,
            min_depth: 1e-3,
            max_residual: f64::INFINITY,
            linear_solver: LinearSolver::Auto,
            return_jacobians: false,
            chord_threshold: 1e-2,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Status {
    /// The cost or the step fell below its tolerance.
    Converged,
    /// `max_iterations` ran out first.
    MaxIterations,
    /// Damping grew without finding a decrease: a local minimum or a degenerate geometry.
    NoProgress,
    /// Nothing to optimise: no active edge, or no free unknown.
    Degenerate,
}

impl Status {
    pub fn as_str(&self) -> &'static str {
        match self {
            Status::Converged => "converged",
            Status::MaxIterations => "max_iterations",
            Status::NoProgress => "no_progress",
            Status::Degenerate => "degenerate",
        }
    }
}

/// Per-edge Jacobians of the pixel residual `π(·) − target` at the final state.
/// `d_host` is zero for world points; `d_point` has `point_dim` columns.
#[derive(Clone, Debug, Default)]
pub struct EdgeJacobians {
    /// 2×6 row-major per edge, w.r.t. the left perturbation of the host pose.
    pub d_host: Vec<[f64; 12]>,
    /// 2×6 row-major per edge, w.r.t. the left perturbation of the observing pose.
    pub d_target: Vec<[f64; 12]>,
    /// 2×d row-major per edge (d = 1 inverse depth, 3 world point).
    pub d_point: Vec<f64>,
}

#[derive(Clone, Debug)]
pub struct Solution {
    pub poses: Vec<SE3>,
    pub points: Points,
    /// `π(·) − target` per edge at the final state.
    pub residuals: Vec<Vector2<f64>>,
    /// Whether each edge passed the masking rules at the final state.
    pub active: Vec<bool>,
    /// Robust (Huber) weight factor per edge at the final state (1 inside the threshold).
    pub robust_weight: Vec<f64>,
    pub initial_cost: f64,
    pub final_cost: f64,
    pub iterations: usize,
    /// How many of the iterations were chord steps (`Options::chord_threshold`).
    pub chord_steps: usize,
    pub status: Status,
    pub jacobians: Option<EdgeJacobians>,
}

impl Problem {
    /// Checks indices, lengths and values; every failure names the argument.
    pub fn validate(&self) -> Result<()> {
        let n = self.poses.len();
        if n == 0 {
            return Err(Error::invalid("poses", "at least one pose"));
        }
        if self.n_fixed > n {
            return Err(Error::invalid(
                "n_fixed",
                format!("n_fixed ≤ the number of poses ({n}), got {}", self.n_fixed),
            ));
        }
        if self.intrinsics.len() != n {
            return Err(Error::invalid(
                "intrinsics",
                format!("one row per pose ({n}), got {}", self.intrinsics.len()),
            ));
        }
        for (i, k) in self.intrinsics.iter().enumerate() {
            if !(k.fx > 0.0 && k.fy > 0.0 && [k.fx, k.fy, k.cx, k.cy].iter().all(|v| v.is_finite())) {
                return Err(Error::invalid("intrinsics", format!("fx, fy > 0 and finite (row {i})")));
            }
        }
        let m = self.points.len();
        if let Points::InverseDepth { host, pixel, inverse_depth } = &self.points {
            if host.len() != m || pixel.len() != m {
                return Err(Error::invalid(
                    "point_hosts",
                    format!("one host and pixel per point ({m}), got {} and {}", host.len(), pixel.len()),
                ));
            }
            if let Some(i) = host.iter().position(|&h| h >= n) {
                return Err(Error::invalid("point_hosts", format!("indices < {n}; point {i} has {}", host[i])));
            }
            if let Some(i) = inverse_depth.iter().position(|d| !d.is_finite()) {
                return Err(Error::invalid("inverse_depth", format!("finite values (point {i})")));
            }
        }
        if !self.depth_prior.is_empty() {
            if !matches!(self.points, Points::InverseDepth { .. }) {
                return Err(Error::invalid("depth_prior", "anchored inverse-depth points (not 3-D points)"));
            }
            if self.depth_prior.len() != m {
                return Err(Error::invalid(
                    "depth_prior",
                    format!("one prior per point ({m}), got {}", self.depth_prior.len()),
                ));
            }
            for (i, d) in self.depth_prior.iter().enumerate() {
                if !(d.weight >= 0.0 && d.weight.is_finite()) {
                    return Err(Error::invalid("depth_prior_weight", format!("finite values >= 0 (point {i})")));
                }
                if d.weight > 0.0 && !(d.inverse_depth > 0.0 && d.inverse_depth.is_finite()) {
                    return Err(Error::invalid("depth_prior", format!("finite inverse depths > 0 where weighted (point {i})")));
                }
            }
        }
        for (i, e) in self.edges.iter().enumerate() {
            if e.point >= m {
                return Err(Error::invalid("edge_points", format!("indices < {m}; edge {i} has {}", e.point)));
            }
            if e.frame >= n {
                return Err(Error::invalid("edge_frames", format!("indices < {n}; edge {i} has {}", e.frame)));
            }
            if !(e.target.x.is_finite() && e.target.y.is_finite()) {
                return Err(Error::invalid("targets", format!("finite values (edge {i})")));
            }
            if !(e.weight.x > 0.0 && e.weight.y > 0.0 && e.weight.x.is_finite() && e.weight.y.is_finite()) {
                return Err(Error::invalid("weights", format!("finite values > 0 (edge {i})")));
            }
            if e.huber.is_nan() || e.huber <= 0.0 {
                return Err(Error::invalid("huber", format!("a threshold > 0 (edge {i})")));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn information_sqrt_factors_positive_definite_informations_only() {
        let l = information_sqrt(2.0, 0.5, -0.7).expect("positive definite");
        let omega = l.transpose() * l;
        assert!((omega - Matrix2::new(2.0, -0.7, -0.7, 0.5)).abs().max() < 1e-14);
        assert_eq!(l[(1, 0)], 0.0);
        assert!(information_sqrt(1.0, 1.0, 1.0).is_none()); // singular
        assert!(information_sqrt(1.0, 1.0, 2.0).is_none()); // indefinite
        assert!(information_sqrt(-1.0, -1.0, 0.0).is_none()); // negative definite
        assert!(information_sqrt(f64::INFINITY, 1.0, 0.0).is_none());
    }
}
