//! Levenberg–Marquardt refinement of a world-to-camera pose on reprojection errors in
//! pixels, with the left perturbation `T_cw ← exp(δ) T_cw` (docs/conventions.md).

use crate::lie::SE3;
use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};

/// Correspondences prepared for scoring: world points and normalised image coordinates
/// `[(u − cx)/fx, (v − cy)/fy]`, with the focal lengths that turn their errors into pixels.
pub struct Correspondences {
    pub points: Vec<[f64; 3]>,
    pub normalized: Vec<[f64; 2]>,
    pub fx: f64,
    pub fy: f64,
}

/// Which points enter the cost.
#[derive(Clone, Copy)]
pub enum Loss<'a> {
    /// `Σ min(‖r‖², τ²)` over all points (τ² given); behind-camera points cost τ².
    Truncated(f64),
    /// `Σ ‖r‖²` over the masked points.
    Subset(&'a [bool]),
}

/// Cost of a point behind the camera under `Loss::Subset`: rejects steps that cause it.
const BEHIND: f64 = 1e18;

impl Correspondences {
    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Camera point and pixel residual of point `i`, or `None` behind the camera.
    #[inline(always)]
    pub fn residual(&self, r: &Matrix3<f64>, t: &Vector3<f64>, i: usize) -> Option<(Vector3<f64>, f64, f64)> {
        let x = &self.points[i];
        let p = Vector3::new(
            r[(0, 0)] * x[0] + r[(0, 1)] * x[1] + r[(0, 2)] * x[2] + t.x,
            r[(1, 0)] * x[0] + r[(1, 1)] * x[1] + r[(1, 2)] * x[2] + t.y,
            r[(2, 0)] * x[0] + r[(2, 1)] * x[1] + r[(2, 2)] * x[2] + t.z,
        );
        if p.z <= 0.0 {
            return None;
        }
        let iz = 1.0 / p.z;
        let n = &self.normalized[i];
        Some((p, self.fx * (p.x * iz - n[0]), self.fy * (p.y * iz - n[1])))
    }

    pub fn cost(&self, pose: &SE3, loss: Loss) -> f64 {
        let r = pose.rot.matrix();
        let t = pose.t;
        let mut total = 0.0;
        match loss {
            Loss::Truncated(th2) => {
                for i in 0..self.len() {
                    total += match self.residual(&r, &t, i) {
                        Some((_, du, dv)) => (du * du + dv * dv).min(th2),
                        None => th2,
                    };
                }
            }
            Loss::Subset(mask) => {
                for (i, _) in mask.iter().enumerate().filter(|(_, m)| **m) {
                    total += match self.residual(&r, &t, i) {
                        Some((_, du, dv)) => du * du + dv * dv,
                        None => BEHIND,
                    };
                }
            }
        }
        total
    }

    /// Gauss–Newton system `(JᵀJ, Jᵀr)` of the active points at `pose`.
    fn normal_equations(&self, pose: &SE3, loss: Loss) -> (Matrix6<f64>, Vector6<f64>, usize) {
        let r = pose.rot.matrix();
        let t = pose.t;
        let mut h = Matrix6::zeros();
        let mut g = Vector6::zeros();
        let mut active = 0;
        let (fx, fy) = (self.fx, self.fy);
        for i in 0..self.len() {
            let th2 = match loss {
                Loss::Truncated(th2) => th2,
                Loss::Subset(mask) => {
                    if !mask[i] {
                        continue;
                    }
                    f64::INFINITY
                }
            };
            let Some((p, du, dv)) = self.residual(&r, &t, i) else { continue };
            if du * du + dv * dv >= th2 {
                continue;
            }
            active += 1;
            let iz = 1.0 / p.z;
            let x = p.x * iz;
            let y = p.y * iz;
            let ju = Vector6::new(fx * iz, 0.0, -fx * x * iz, -fx * x * y, fx * (1.0 + x * x), -fx * y);
            let jv = Vector6::new(0.0, fy * iz, -fy * y * iz, -fy * (1.0 + y * y), fy * x * y, fy * x);
            h.syger(1.0, &ju, &ju, 1.0);
            h.syger(1.0, &jv, &jv, 1.0);
            g += ju * du + jv * dv;
        }
        h.fill_upper_triangle_with_lower_triangle();
        (h, g, active)
    }

    /// Levenberg–Marquardt from `pose`: at most `max_iterations` accepted steps; stops when
    /// the step or the relative cost decrease becomes negligible. Never returns a pose with a
    /// higher cost than `pose`.
    pub fn refine(&self, pose: &SE3, loss: Loss, max_iterations: usize) -> SE3 {
        let mut pose = *pose;
        let mut cost = self.cost(&pose, loss);
        let mut lambda = 1e-4;
        for _ in 0..max_iterations {
            let (h, g, active) = self.normal_equations(&pose, loss);
            if active < 3 || cost == 0.0 {
                break;
            }
            let mut accepted = false;
            let mut small_step = false;
            for _ in 0..8 {
                let mut a = h;
                for k in 0..6 {
                    a[(k, k)] += lambda * h[(k, k)] + 1e-12;
                }
                let Some(chol) = a.cholesky() else {
                    lambda *= 10.0;
                    continue;
                };
                let delta = -chol.solve(&g);
                let candidate = SE3::exp(&delta).compose(&pose);
                let new_cost = self.cost(&candidate, loss);
                small_step = delta.norm() < 1e-15 * (1.0 + pose.t.norm());
                if new_cost <= cost {
                    let decrease = cost - new_cost;
                    pose = candidate;
                    cost = new_cost;
                    lambda = (lambda * 0.1).max(1e-10);
                    accepted = true;
                    small_step |= decrease <= 1e-16 * cost;
                    break;
                }
                lambda *= 10.0;
                if small_step {
                    break;
                }
            }
            if !accepted || small_step {
                break;
            }
        }
        pose
    }
}
