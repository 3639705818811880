//! Two-view triangulation in the frame of camera 1 (camera 2 at `x₂ = R x₁ + t`): linear
//! (DLT, inhomogeneous least squares) and optionally Gauss–Newton on the reprojection errors
//! in pixels of both views.

use super::essential::Motion;
use super::Views;
use nalgebra::{Matrix3, SMatrix, Vector3, Vector4};

/// A triangulated point and the quantities its checks use.
#[derive(Clone, Copy, Debug)]
pub struct PointEstimate {
    /// In the frame of camera 1.
    pub x: Vector3<f64>,
    pub depth1: f64,
    pub depth2: f64,
    /// Angle between the two viewing rays at the point, in degrees.
    pub parallax_deg: f64,
    /// Squared reprojection errors in pixels² in views 1 and 2.
    pub err1: f64,
    pub err2: f64,
}

fn linear(m: &Motion, x1: &Vector3<f64>, x2: &Vector3<f64>) -> Option<Vector3<f64>> {
    let r = &m.r;
    let t = &m.t;
    let rows = [
        (Vector3::new(-1.0, 0.0, x1.x), 0.0),
        (Vector3::new(0.0, -1.0, x1.y), 0.0),
        (
            Vector3::new(x2.x * r[(2, 0)] - r[(0, 0)], x2.x * r[(2, 1)] - r[(0, 1)], x2.x * r[(2, 2)] - r[(0, 2)]),
            t.x - x2.x * t.z,
        ),
        (
            Vector3::new(x2.y * r[(2, 0)] - r[(1, 0)], x2.y * r[(2, 1)] - r[(1, 1)], x2.y * r[(2, 2)] - r[(1, 2)]),
            t.y - x2.y * t.z,
        ),
    ];
    let mut ata = Matrix3::zeros();
    let mut atb = Vector3::zeros();
    for (a, b) in &rows {
        ata += a * a.transpose();
        atb += a * *b;
    }
    let x = ata.cholesky()?.solve(&atb);
    x.iter().all(|v| v.is_finite()).then_some(x)
}

fn residuals(m: &Motion, v: &Views, i: usize, x: &Vector3<f64>) -> Option<Vector4<f64>> {
    let p2 = m.r * x + m.t;
    if x.z == 0.0 || p2.z == 0.0 {
        return None;
    }
    let (x1, x2) = (&v.x1[i], &v.x2[i]);
    Some(Vector4::new(
        v.f1.0 * (x.x / x.z - x1.x),
        v.f1.1 * (x.y / x.z - x1.y),
        v.f2.0 * (p2.x / p2.z - x2.x),
        v.f2.1 * (p2.y / p2.z - x2.y),
    ))
}

fn gauss_newton(m: &Motion, v: &Views, i: usize, x0: Vector3<f64>) -> Vector3<f64> {
    let mut x = x0;
    let Some(mut r) = residuals(m, v, i, &x) else { return x };
    let mut cost = r.norm_squared();
    for _ in 0..5 {
        let p2 = m.r * x + m.t;
        let (iz1, iz2) = (1.0 / x.z, 1.0 / p2.z);
        let j1 = SMatrix::<f64, 2, 3>::new(
            v.f1.0 * iz1,
            0.0,
            -v.f1.0 * x.x * iz1 * iz1,
            0.0,
            v.f1.1 * iz1,
            -v.f1.1 * x.y * iz1 * iz1,
        );
        let j2 = SMatrix::<f64, 2, 3>::new(
            v.f2.0 * iz2,
            0.0,
            -v.f2.0 * p2.x * iz2 * iz2,
            0.0,
            v.f2.1 * iz2,
            -v.f2.1 * p2.y * iz2 * iz2,
        ) * m.r;
        let mut j = SMatrix::<f64, 4, 3>::zeros();
        j.fixed_view_mut::<2, 3>(0, 0).copy_from(&j1);
        j.fixed_view_mut::<2, 3>(2, 0).copy_from(&j2);
        let Some(ch) = (j.transpose() * j).cholesky() else { break };
        let cand = x - ch.solve(&(j.transpose() * r));
        match residuals(m, v, i, &cand) {
            Some(rc) if rc.norm_squared() < cost => {
                let done = cost - rc.norm_squared() <= 1e-14 * cost;
                x = cand;
                r = rc;
                cost = rc.norm_squared();
                if done {
                    break;
                }
            }
            _ => break,
        }
    }
    x
}

/// Triangulates correspondence `i` of `v` under motion `m`.
pub fn triangulate_one(m: &Motion, v: &Views, i: usize, refine: bool) -> Option<PointEstimate> {
    let mut x = linear(m, &v.x1[i], &v.x2[i])?;
    if refine {
        x = gauss_newton(m, v, i, x);
    }
    let p2 = m.r * x + m.t;
    let c2 = -m.r.tr_mul(&m.t);
    let (a, b) = (x, x - c2);
    let denom = a.norm() * b.norm();
    let parallax_deg = if denom > 0.0 { (a.dot(&b) / denom).clamp(-1.0, 1.0).acos().to_degrees() } else { 0.0 };
    let r = residuals(m, v, i, &x)?;
    Some(PointEstimate {
        x,
        depth1: x.z,
        depth2: p2.z,
        parallax_deg,
        err1: r[0] * r[0] + r[1] * r[1],
        err2: r[2] * r[2] + r[3] * r[3],
    })
}

/// The checks every initial map point must pass.
#[derive(Clone, Copy, Debug)]
pub struct PointChecks {
    /// Maximum reprojection error in pixels in each view.
    pub max_reprojection_px: f64,
    /// Minimum parallax of a triangulated point, degrees.
    pub min_parallax_deg: f64,
}

/// Below this parallax (degrees) the sign of a depth says nothing (ORB-SLAM's 0.99998
/// bound on the cosine).
pub const UNDECIDABLE_PARALLAX_DEG: f64 = 0.36;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    /// In front of both cameras, reprojects well, and has enough parallax.
    Triangulated,
    /// Reprojects well, and is in front of both cameras or too far to tell.
    Consistent,
    Rejected,
}

impl PointChecks {
    pub fn judge(&self, p: &Option<PointEstimate>) -> Verdict {
        let Some(p) = p else { return Verdict::Rejected };
        let e2 = self.max_reprojection_px * self.max_reprojection_px;
        if !(p.err1 <= e2 && p.err2 <= e2 && p.x.iter().all(|v| v.is_finite())) {
            return Verdict::Rejected;
        }
        let in_front = p.depth1 > 0.0 && p.depth2 > 0.0;
        if in_front && p.parallax_deg >= self.min_parallax_deg {
            Verdict::Triangulated
        } else if in_front || p.parallax_deg < UNDECIDABLE_PARALLAX_DEG {
            Verdict::Consistent
        } else {
            Verdict::Rejected
        }
    }
}
