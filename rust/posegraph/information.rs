//! Checks and repairs of edge information matrices.
//!
//! An information matrix is *defective* when it is not symmetric (relative tolerance
//! `SYMMETRY_TOL` of its largest entry) or not positive definite (its Cholesky factorisation
//! fails). Policy `Reject` turns a defective matrix into an error; `Repair { floor }` applies
//! the documented rule, and only to defective matrices:
//!
//! 1. symmetrise: `Ω ← (Ω + Ωᵀ)/2`;
//! 2. eigen-decompose `Ω = V Λ Vᵀ`;
//! 3. clamp every eigenvalue to `floor · λ_max`: `λ_k ← max(λ_k, floor · λ_max)`;
//! 4. `Ω ← V Λ Vᵀ` (symmetrised again against rounding).
//!
//! A matrix with no positive eigenvalue (`λ_max ≤ 0`) carries no information and cannot be
//! repaired: it is an error under either policy.

use nalgebra::{DMatrix, DVector, SMatrix, SymmetricEigen};

/// Relative asymmetry above which a matrix counts as not symmetric.
pub const SYMMETRY_TOL: f64 = 1e-9;
/// Default relative eigenvalue floor of the repair rule.
pub const DEFAULT_REPAIR_FLOOR: f64 = 1e-6;

#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub enum InformationPolicy {
    /// Defective matrices are errors.
    #[default]
    Reject,
    /// Defective matrices are repaired by the eigenvalue-floor rule (`floor` in (0, 1]).
    Repair { floor: f64 },
}

/// Eigenvalues and eigenvectors of a symmetric matrix (dynamic storage: the generic `D` has
/// no static eigen-solver).
fn eigen<const D: usize>(m: &SMatrix<f64, D, D>) -> (DVector<f64>, DMatrix<f64>) {
    let e = SymmetricEigen::new(DMatrix::from_column_slice(D, D, m.as_slice()));
    (e.eigenvalues, e.eigenvectors)
}

/// What is wrong with a defective matrix, in words.
pub fn defect<const D: usize>(m: &SMatrix<f64, D, D>) -> Option<String> {
    if let Some(k) = m.iter().position(|v| !v.is_finite()) {
        return Some(format!("entry ({}, {}) is not finite", k % D, k / D));
    }
    let scale = m.abs().max();
    let asym = (m - m.transpose()).abs().max();
    if asym > SYMMETRY_TOL * scale {
        return Some(format!("not symmetric (largest asymmetry {asym:.3e})"));
    }
    if m.cholesky().is_none() {
        let lmin = eigen(&(0.5 * (m + m.transpose()))).0.min();
        return Some(format!("not positive definite (smallest eigenvalue {lmin:.6e})"));
    }
    None
}

/// The repair rule of the module doc; `Err` when the matrix has no positive eigenvalue.
pub fn repair<const D: usize>(m: &SMatrix<f64, D, D>, floor: f64) -> Result<SMatrix<f64, D, D>, String> {
    let sym = 0.5 * (m + m.transpose());
    let (values, vectors) = eigen(&sym);
    let lmax = values.max();
    if !(lmax > 0.0 && lmax.is_finite()) {
        return Err(format!("has no positive eigenvalue (largest {lmax:.6e}); cannot be repaired"));
    }
    let lo = floor * lmax;
    let clamped = values.map(|l| l.max(lo));
    let out = &vectors * DMatrix::from_diagonal(&clamped) * vectors.transpose();
    let out = SMatrix::<f64, D, D>::from_column_slice(out.as_slice());
    Ok(0.5 * (out + out.transpose()))
}

/// Applies `policy`: `Ok(None)` for a sound matrix, `Ok(Some(repaired))` for a repaired
/// one, `Err(reason)` for a rejected one.
pub fn apply<const D: usize>(
    m: &SMatrix<f64, D, D>,
    policy: InformationPolicy,
) -> Result<Option<SMatrix<f64, D, D>>, String> {
    match defect(m) {
        None => Ok(None),
        Some(why) => match policy {
            InformationPolicy::Reject => Err(why),
            InformationPolicy::Repair { floor } => {
                if m.iter().any(|v| !v.is_finite()) {
                    return Err(why);
                }
                repair(m, floor).map(Some).map_err(|e| format!("{why}; {e}"))
            }
        },
    }
}

/// Checks a repair floor.
pub fn check_floor(floor: f64) -> Result<(), String> {
    if floor > 0.0 && floor <= 1.0 {
        Ok(())
    } else {
        Err(format!("repair floor must be in (0, 1], got {floor}"))
    }
}
