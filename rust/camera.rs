//! Pinhole projection of 3-D points and of anchored inverse-depth points, with analytic
//! Jacobians with respect to left perturbations of world-to-camera poses
//! (`T_cw ← exp(δ) T_cw`, δ = [ρ, φ]; docs/conventions.md).

use crate::lie::SE3;
use nalgebra::{Matrix2x3, Matrix3, SMatrix, Vector2, Vector3};

pub type Matrix2x6 = SMatrix<f64, 2, 6>;

/// Pinhole intrinsics `[fx fy cx cy]`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pinhole {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Pinhole {
    pub fn from_slice(k: &[f64]) -> Self {
        Pinhole { fx: k[0], fy: k[1], cx: k[2], cy: k[3] }
    }

    /// Pixel of a camera-frame point and `dπ/dP` (2×3). The caller checks `P.z > 0`.
    pub fn project(&self, p: &Vector3<f64>) -> (Vector2<f64>, Matrix2x3<f64>) {
        let iz = 1.0 / p.z;
        let (x, y) = (p.x * iz, p.y * iz);
        let uv = Vector2::new(self.fx * x + self.cx, self.fy * y + self.cy);
        let j = Matrix2x3::new(
            self.fx * iz,
            0.0,
            -self.fx * x * iz,
            0.0,
            self.fy * iz,
            -self.fy * y * iz,
        );
        (uv, j)
    }

    /// Normalised bearing `[(u − cx)/fx, (v − cy)/fy, 1]`.
    pub fn bearing(&self, u: f64, v: f64) -> Vector3<f64> {
        Vector3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0)
    }
}

/// Projection of a world point `X` into camera `T_cw`.
#[derive(Clone, Copy, Debug)]
pub struct PointProjection {
    pub pixel: Vector2<f64>,
    /// Depth `P.z` in the camera; the pixel is meaningless where it is ≤ 0.
    pub depth: f64,
    pub d_pose: Matrix2x6,
    pub d_point: Matrix2x3<f64>,
}

pub fn project_point(pose_cw: &SE3, k: &Pinhole, x: &Vector3<f64>) -> PointProjection {
    let p = pose_cw.act(x);
    let (pixel, dpi) = k.project(&p);
    PointProjection {
        pixel,
        depth: p.z,
        d_pose: pose_jacobian(k, &p, 1.0),
        d_point: dpi * pose_cw.rot.matrix(),
    }
}

/// Projection of an anchored inverse-depth point (host pixel, ρ = 1/z in the host) into a
/// target frame: `P = R_th b + ρ t_th` with `T_th = T_tw T_hw⁻¹` (DPVO's parameterisation).
#[derive(Clone, Copy, Debug)]
pub struct InverseDepthProjection {
    pub pixel: Vector2<f64>,
    /// Depth in the target camera, `P.z / ρ`; ≤ 0 means behind the target.
    pub depth: f64,
    /// `P.z` itself: its sign is the cheirality test that also holds at ρ = 0 (infinity).
    pub homogeneous_z: f64,
    pub d_host: Matrix2x6,
    pub d_target: Matrix2x6,
    pub d_inverse_depth: Vector2<f64>,
}

/// `T_th = T_tw T_hw⁻¹` with its rotation matrix and adjoint, shared by every edge of a
/// (host, target) pair.
#[derive(Clone, Copy, Debug)]
pub struct RelativePose {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
    pub adjoint: SMatrix<f64, 6, 6>,
}

impl RelativePose {
    pub fn new(host_cw: &SE3, target_cw: &SE3) -> Self {
        let t_th = target_cw.compose(&host_cw.inverse());
        RelativePose { rotation: t_th.rot.matrix(), translation: t_th.t, adjoint: t_th.adjoint() }
    }
}

pub fn project_inverse_depth(
    host_cw: &SE3,
    target_cw: &SE3,
    k_host: &Pinhole,
    k_target: &Pinhole,
    host_pixel: &Vector2<f64>,
    inverse_depth: f64,
) -> InverseDepthProjection {
    let rel = RelativePose::new(host_cw, target_cw);
    project_inverse_depth_relative(&rel, k_host, k_target, host_pixel, inverse_depth)
}

/// `project_inverse_depth` with the relative pose precomputed.
pub fn project_inverse_depth_relative(
    rel: &RelativePose,
    k_host: &Pinhole,
    k_target: &Pinhole,
    host_pixel: &Vector2<f64>,
    inverse_depth: f64,
) -> InverseDepthProjection {
    let p = project_inverse_depth_target(rel, k_host, k_target, host_pixel, inverse_depth);
    InverseDepthProjection {
        pixel: p.pixel,
        depth: p.depth,
        homogeneous_z: p.homogeneous_z,
        d_host: -(p.d_target * rel.adjoint),
        d_target: p.d_target,
        d_inverse_depth: p.d_inverse_depth,
    }
}

/// The target-side part of an inverse-depth projection: the solvers derive the host
/// Jacobian as `d_host = −d_target Ad(T_th)` once per (host, target) pair.
#[derive(Clone, Copy, Debug)]
pub struct TargetProjection {
    pub pixel: Vector2<f64>,
    pub depth: f64,
    pub homogeneous_z: f64,
    pub d_target: Matrix2x6,
    pub d_inverse_depth: Vector2<f64>,
}

pub fn project_inverse_depth_target(
    rel: &RelativePose,
    k_host: &Pinhole,
    k_target: &Pinhole,
    host_pixel: &Vector2<f64>,
    inverse_depth: f64,
) -> TargetProjection {
    let b = k_host.bearing(host_pixel.x, host_pixel.y);
    let p = rel.rotation * b + inverse_depth * rel.translation;
    let (pixel, dpi) = k_target.project(&p);
    TargetProjection {
        pixel,
        depth: p.z / inverse_depth,
        homogeneous_z: p.z,
        d_target: pose_jacobian(k_target, &p, inverse_depth),
        d_inverse_depth: dpi * rel.translation,
    }
}

/// `dπ/dP · [w I, −[P]×]` in closed form (the hot path of every solver): with
/// `x = Px/Pz`, `y = Py/Pz`, rows `fx [w/Pz (1, 0, −x), −xy, 1 + x², −y]` and
/// `fy [w/Pz (0, 1, −y), −(1 + y²), xy, x]`.
pub fn pose_jacobian(k: &Pinhole, p: &Vector3<f64>, w: f64) -> Matrix2x6 {
    let iz = 1.0 / p.z;
    let (x, y) = (p.x * iz, p.y * iz);
    let (a, b) = (k.fx * w * iz, k.fy * w * iz);
    Matrix2x6::new(
        a,
        0.0,
        -a * x,
        -k.fx * x * y,
        k.fx * (1.0 + x * x),
        -k.fx * y,
        0.0,
        b,
        -b * y,
        -k.fy * (1.0 + y * y),
        k.fy * x * y,
        k.fy * x,
    )
}
