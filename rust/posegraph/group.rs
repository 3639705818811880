//! The two vertex groups, SE(3) and Sim(3), behind one trait, and the edge error with its
//! analytic Jacobians.
//!
//! Convention (docs/conventions.md, stated once for the whole module):
//! - vertices are poses `T_i` (g2o's `T_wi`, camera-to-world at the public boundary);
//! - an edge `(i, j)` measures `Z_ij ≈ T_i⁻¹ T_j`;
//! - its error is `e = log(Z⁻¹ T_i⁻¹ T_j)` in the tangent order of `lie.rs`
//!   (se(3) `[ρ, φ]`, sim(3) `[ρ, φ, σ]`);
//! - updates are right perturbations `T_i ← T_i exp(δ_i)` (the body frame; for the
//!   world-to-camera pose `T_iw = T_i⁻¹` this is the left perturbation `exp(−δ_i) T_iw` of the
//!   solvers' convention);
//! - then, exactly (no small-error approximation),
//!   `∂e/∂δ_j = Jr⁻¹(e)` and `∂e/∂δ_i = −Jr⁻¹(e) Ad(T_j⁻¹ T_i)`,
//!   from `Z⁻¹ (T_i e^{δ_i})⁻¹ T_j e^{δ_j} = E · exp(−Ad(T_j⁻¹T_i) δ_i) · exp(δ_j)` to first order.

use crate::error::{Error, Result};
use crate::lie::{se3_right_jacobian_inv, sim3_right_jacobian_inv, Sim3, Vector7, SE3, SO3};
use nalgebra::{SMatrix, SVector, Vector3, Vector6};

/// A Lie group usable as a pose-graph vertex, with tangent dimension `D`.
pub trait PoseGroup<const D: usize>: Copy + Send + Sync + std::fmt::Debug {
    /// Short name used in messages: "SE(3)" or "Sim(3)".
    const NAME: &'static str;
    /// Values per stored pose: 7 (`[t, q]`) or 8 (`[t, q, s]`).
    const STORAGE: usize;
    fn identity() -> Self;
    fn compose(&self, other: &Self) -> Self;
    fn inverse(&self) -> Self;
    fn exp(v: &SVector<f64, D>) -> Self;
    fn log(&self) -> SVector<f64, D>;
    fn adjoint(&self) -> SMatrix<f64, D, D>;
    /// `Jr⁻¹(v)`; `None` where it is singular.
    fn right_jacobian_inv(v: &SVector<f64, D>) -> Option<SMatrix<f64, D, D>>;
    /// From the storage layout (quaternion normalised).
    fn from_slice(v: &[f64]) -> Self;
    fn write(&self, out: &mut [f64]);
    /// Checks a stored pose (finite, unit quaternion, positive scale).
    fn check_slice(v: &[f64]) -> std::result::Result<(), String>;
    fn rotation(&self) -> SO3;
    fn translation(&self) -> Vector3<f64>;
    /// The scale (1 for SE(3)).
    fn scale(&self) -> f64;
    /// The same pose with its rotation and translation replaced (scale kept).
    fn with_rotation_translation(&self, rot: SO3, t: Vector3<f64>) -> Self;
}

fn check_common(v: &[f64]) -> std::result::Result<(), String> {
    if let Some(k) = v.iter().position(|x| !x.is_finite()) {
        return Err(format!("value {k} is not finite"));
    }
    let n = v[3..7].iter().map(|x| x * x).sum::<f64>().sqrt();
    if (n - 1.0).abs() > 1e-6 {
        return Err(format!("quaternion [qx qy qz qw] has norm {n:.6}; expected a unit quaternion"));
    }
    Ok(())
}

impl PoseGroup<6> for SE3 {
    const NAME: &'static str = "SE(3)";
    const STORAGE: usize = 7;
    fn identity() -> Self {
        SE3::identity()
    }
    fn compose(&self, other: &Self) -> Self {
        SE3::compose(self, other)
    }
    fn inverse(&self) -> Self {
        SE3::inverse(self)
    }
    fn exp(v: &Vector6<f64>) -> Self {
        SE3::exp(v)
    }
    fn log(&self) -> Vector6<f64> {
        SE3::log(self)
    }
    fn adjoint(&self) -> SMatrix<f64, 6, 6> {
        SE3::adjoint(self)
    }
    fn right_jacobian_inv(v: &Vector6<f64>) -> Option<SMatrix<f64, 6, 6>> {
        Some(se3_right_jacobian_inv(v))
    }
    fn from_slice(v: &[f64]) -> Self {
        SE3::from_slice(v)
    }
    fn write(&self, out: &mut [f64]) {
        SE3::write(self, out)
    }
    fn check_slice(v: &[f64]) -> std::result::Result<(), String> {
        check_common(v)
    }
    fn rotation(&self) -> SO3 {
        self.rot
    }
    fn translation(&self) -> Vector3<f64> {
        self.t
    }
    fn scale(&self) -> f64 {
        1.0
    }
    fn with_rotation_translation(&self, rot: SO3, t: Vector3<f64>) -> Self {
        SE3 { rot, t }
    }
}

impl PoseGroup<7> for Sim3 {
    const NAME: &'static str = "Sim(3)";
    const STORAGE: usize = 8;
    fn identity() -> Self {
        Sim3::identity()
    }
    fn compose(&self, other: &Self) -> Self {
        Sim3::compose(self, other)
    }
    fn inverse(&self) -> Self {
        Sim3::inverse(self)
    }
    fn exp(v: &Vector7) -> Self {
        Sim3::exp(v)
    }
    fn log(&self) -> Vector7 {
        Sim3::log(self)
    }
    fn adjoint(&self) -> SMatrix<f64, 7, 7> {
        Sim3::adjoint(self)
    }
    fn right_jacobian_inv(v: &Vector7) -> Option<SMatrix<f64, 7, 7>> {
        sim3_right_jacobian_inv(v)
    }
    fn from_slice(v: &[f64]) -> Self {
        Sim3::from_slice(v)
    }
    fn write(&self, out: &mut [f64]) {
        Sim3::write(self, out)
    }
    fn check_slice(v: &[f64]) -> std::result::Result<(), String> {
        check_common(v)?;
        if v[7] <= 0.0 {
            return Err(format!("scale s = {} must be > 0", v[7]));
        }
        Ok(())
    }
    fn rotation(&self) -> SO3 {
        self.rot
    }
    fn translation(&self) -> Vector3<f64> {
        self.t
    }
    fn scale(&self) -> f64 {
        self.s
    }
    fn with_rotation_translation(&self, rot: SO3, t: Vector3<f64>) -> Self {
        Sim3 { rot, t, s: self.s }
    }
}

/// `e = log(Z⁻¹ T_i⁻¹ T_j)`, given `Z⁻¹`.
pub fn edge_error<G: PoseGroup<D>, const D: usize>(z_inv: &G, ti: &G, tj: &G) -> SVector<f64, D> {
    z_inv.compose(&ti.inverse().compose(tj)).log()
}

/// The error with its Jacobians w.r.t. the right perturbations of `T_i` and `T_j`:
/// `(e, ∂e/∂δ_i, ∂e/∂δ_j)`.
#[allow(clippy::type_complexity)]
pub fn edge_jacobians<G: PoseGroup<D>, const D: usize>(
    z_inv: &G,
    ti: &G,
    tj: &G,
) -> Result<(SVector<f64, D>, SMatrix<f64, D, D>, SMatrix<f64, D, D>)> {
    let tj_inv_ti = tj.inverse().compose(ti);
    // E = Z⁻¹ T_i⁻¹ T_j = Z⁻¹ (T_j⁻¹ T_i)⁻¹.
    let e = z_inv.compose(&tj_inv_ti.inverse()).log();
    let jr_inv = G::right_jacobian_inv(&e).ok_or_else(|| {
        Error::Numerical(format!("the {} right Jacobian is singular at the edge error", G::NAME))
    })?;
    let jj = jr_inv;
    let ji = -(jr_inv * tj_inv_ti.adjoint());
    Ok((e, ji, jj))
}

/// Right-perturbation update `T ← T exp(δ)`.
pub fn retract<G: PoseGroup<D>, const D: usize>(t: &G, delta: &SVector<f64, D>) -> G {
    t.compose(&G::exp(delta))
}
