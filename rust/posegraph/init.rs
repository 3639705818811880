//! Chordal initialisation (Martinec & Pajdla 2007; Carlone et al. 2015): rotations from the
//! linear least-squares relaxation `min Σ κ ‖R_j − R_i R_ij‖²_F` projected onto SO(3), then
//! translations from the linear least squares `min Σ ‖(1/s_i) R_iᵀ (t_j − t_i) − t_ij‖²_{Ω_t}`
//! with those rotations (scales held at their given values). The constant vertices keep their
//! poses and anchor both problems. Each problem is one sparse (or dense) Cholesky solve on
//! 3×3 blocks with the pose graph's own pattern.

use super::linear::{LinearSolver, Normal, Solver, Structure};
use super::{Edge, PoseGroup};
use crate::error::{Error, Result};
use crate::lie::SO3;
use nalgebra::{Matrix3, SMatrix, Vector3};

/// Relative damping that keeps a component without a constant vertex solvable.
const TINY_DAMPING: f64 = 1e-12;

fn accumulate(sys: &mut Normal<3>, st: &Structure, k: usize, ji: &Matrix3<f64>, jj: &Matrix3<f64>, w: &Matrix3<f64>) {
    let slot = st.slots[k];
    if let Some(a) = slot.ki {
        sys.diag[a] += ji.transpose() * w * ji;
    }
    if let Some(b) = slot.kj {
        sys.diag[b] += jj.transpose() * w * jj;
    }
    if let Some((idx, i_is_row)) = slot.off {
        if i_is_row {
            sys.off[idx] += ji.transpose() * w * jj;
        } else {
            sys.off[idx] += jj.transpose() * w * ji;
        }
    }
}

/// Nearest rotation (Frobenius) to `m`.
fn project(m: &Matrix3<f64>) -> SO3 {
    let svd = m.svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let mut d = Matrix3::identity();
    if (u * vt).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    SO3::from_matrix(&(u * d * vt))
}

/// Chordal rotations, then translations; vertices that are constant or touch no edge keep
/// their poses.
pub fn chordal<G: PoseGroup<D>, const D: usize>(
    poses: &[G],
    edges: &[Edge<G, D>],
    st: &Structure,
    kind: LinearSolver,
) -> Result<Vec<G>> {
    let nf = st.n_free;
    let mut solver =
        Solver::new::<3>(st, kind).ok_or_else(|| Error::Numerical("symbolic Cholesky factorisation failed".into()))?;
    let fixed_rot: Vec<Matrix3<f64>> = poses.iter().map(|p| p.rotation().matrix()).collect();

    // Rotations: for each row k of R, x_j − R_ijᵀ x_i = 0 with x = (row k of R)ᵀ.
    let mut sys = Normal::<3>::zeros(st);
    let mut rhs = vec![0.0; 9 * nf];
    for (k, e) in edges.iter().enumerate() {
        let z = e.measurement.rotation().matrix();
        let info_r = e.information.fixed_view::<3, 3>(3, 3);
        let kappa = (info_r.trace() / 3.0).max(f64::MIN_POSITIVE);
        let w = Matrix3::identity() * kappa;
        let ji = -z.transpose();
        let jj = Matrix3::identity();
        accumulate(&mut sys, st, k, &ji, &jj, &w);
        // Right-hand side −Jᵀ κ r(0), r(0) from the constant vertices only.
        let slot = st.slots[k];
        for row in 0..3 {
            let xi = if slot.ki.is_none() { fixed_rot[e.i].row(row).transpose() } else { Vector3::zeros() };
            let xj = if slot.kj.is_none() { fixed_rot[e.j].row(row).transpose() } else { Vector3::zeros() };
            let r0 = xj - z.transpose() * xi;
            if let Some(a) = slot.ki {
                let g = ji.transpose() * (kappa * r0);
                for c in 0..3 {
                    rhs[row * 3 * nf + 3 * a + c] -= g[c];
                }
            }
            if let Some(b) = slot.kj {
                let g = jj.transpose() * (kappa * r0);
                for c in 0..3 {
                    rhs[row * 3 * nf + 3 * b + c] -= g[c];
                }
            }
        }
    }
    if !solver.solve_in_place(st, &sys.diag, &sys.off, TINY_DAMPING, &mut rhs, 3) {
        return Err(Error::Numerical("the chordal rotation system is singular".into()));
    }
    let mut rot: Vec<SO3> = poses.iter().map(|p| p.rotation()).collect();
    for (v, var) in st.var.iter().enumerate() {
        if let Some(a) = *var {
            let mut m = Matrix3::zeros();
            for row in 0..3 {
                for c in 0..3 {
                    m[(row, c)] = rhs[row * 3 * nf + 3 * a + c];
                }
            }
            rot[v] = project(&m);
        }
    }

    // Translations: (1/s_i) R_iᵀ (t_j − t_i) − t_ij = 0, weighted by the translation block.
    sys.clear();
    let mut rhs = vec![0.0; 3 * nf];
    for (k, e) in edges.iter().enumerate() {
        let a_mat = rot[e.i].matrix().transpose() / poses[e.i].scale();
        let w: Matrix3<f64> = {
            let b: SMatrix<f64, 3, 3> = e.information.fixed_view::<3, 3>(0, 0).into_owned();
            0.5 * (b + b.transpose())
        };
        let ji = -a_mat;
        let jj = a_mat;
        accumulate(&mut sys, st, k, &ji, &jj, &w);
        let slot = st.slots[k];
        let ti = if slot.ki.is_none() { poses[e.i].translation() } else { Vector3::zeros() };
        let tj = if slot.kj.is_none() { poses[e.j].translation() } else { Vector3::zeros() };
        let r0 = a_mat * (tj - ti) - e.measurement.translation();
        if let Some(a) = slot.ki {
            let g = ji.transpose() * (w * r0);
            for c in 0..3 {
                rhs[3 * a + c] -= g[c];
            }
        }
        if let Some(b) = slot.kj {
            let g = jj.transpose() * (w * r0);
            for c in 0..3 {
                rhs[3 * b + c] -= g[c];
            }
        }
    }
    if !solver.solve_in_place(st, &sys.diag, &sys.off, TINY_DAMPING, &mut rhs, 1) {
        return Err(Error::Numerical("the chordal translation system is singular".into()));
    }
    Ok(poses
        .iter()
        .enumerate()
        .map(|(v, p)| match st.var[v] {
            Some(a) => p.with_rotation_translation(rot[v], Vector3::new(rhs[3 * a], rhs[3 * a + 1], rhs[3 * a + 2])),
            None => *p,
        })
        .collect())
}
