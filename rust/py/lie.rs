//! Bindings of `lie.rs` and `camera.rs`: batched over rows, broadcasting length-1 inputs.

use super::validate::{
    broadcast_rows, check_positive, check_unit_quaternions, compute_rows, float_rows, map_rows,
    split_rows, Rows,
};
use crate::camera::{project_inverse_depth as core_project_inverse_depth, project_point, Pinhole};
use crate::error::Error;
use crate::lie::{self, Sim3, Vector7, SE3, SO3};
use nalgebra::{Matrix3, SMatrix, Vector2, Vector3, Vector6};
use numpy::PyArrayDyn;
use pyo3::prelude::*;

type Out<'py> = PyResult<Bound<'py, PyArrayDyn<f64>>>;

/// Writes a matrix row-major (numpy order; nalgebra is column-major).
fn write_matrix<const R: usize, const C: usize>(m: &SMatrix<f64, R, C>, out: &mut [f64]) {
    for r in 0..R {
        for c in 0..C {
            out[r * C + c] = m[(r, c)];
        }
    }
}

fn vectors(obj: &Bound<'_, PyAny>, name: &str, len: usize) -> PyResult<Rows> {
    float_rows(obj, name, &[len], true)
}

fn so3_rows(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Rows> {
    let r = float_rows(obj, name, &[4], true)?;
    check_unit_quaternions(&r, name, 0)?;
    Ok(r)
}

fn se3_rows(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Rows> {
    let r = float_rows(obj, name, &[7], true)?;
    check_unit_quaternions(&r, name, 3)?;
    Ok(r)
}

fn sim3_rows(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Rows> {
    let r = float_rows(obj, name, &[8], true)?;
    check_unit_quaternions(&r, name, 3)?;
    check_positive(&r, name, 7, "scale")?;
    Ok(r)
}

fn intrinsics_rows(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Rows> {
    let r = float_rows(obj, name, &[4], true)?;
    check_positive(&r, name, 0, "fx")?;
    check_positive(&r, name, 1, "fy")?;
    Ok(r)
}

fn so3(r: &[f64]) -> SO3 {
    SO3::from_xyzw(r[0], r[1], r[2], r[3])
}

fn v3(r: &[f64]) -> Vector3<f64> {
    Vector3::new(r[0], r[1], r[2])
}

fn v6(r: &[f64]) -> Vector6<f64> {
    Vector6::from_column_slice(r)
}

fn v7(r: &[f64]) -> Vector7 {
    Vector7::from_column_slice(r)
}

fn unary<'py>(
    py: Python<'py>,
    x: &Rows,
    out_row: &[usize],
    f: impl Fn(&[f64], &mut [f64]) -> Result<(), Error> + Sync,
) -> Out<'py> {
    map_rows(py, x.n, x.batched, out_row, |i, o| f(x.row(i), o))
}

fn binary<'py>(
    py: Python<'py>,
    (a, an): (&Rows, &str),
    (b, bn): (&Rows, &str),
    out_row: &[usize],
    f: impl Fn(&[f64], &[f64], &mut [f64]) -> Result<(), Error> + Sync,
) -> Out<'py> {
    let (n, batched) = broadcast_rows(&[(a, an), (b, bn)])?;
    map_rows(py, n, batched, out_row, |i, o| f(a.row(i), b.row(i), o))
}

// ---------------------------------------------------------------- SO(3)

/// so3_exp(phi: (N,3)) -> (N,4) quaternions [qx qy qz qw].
#[pyfunction]
fn so3_exp<'py>(py: Python<'py>, phi: &Bound<'py, PyAny>) -> Out<'py> {
    let x = vectors(phi, "phi", 3)?;
    unary(py, &x, &[4], |r, o| {
        o.copy_from_slice(&SO3::exp(&v3(r)).to_xyzw());
        Ok(())
    })
}

#[pyfunction]
fn so3_log<'py>(py: Python<'py>, q: &Bound<'py, PyAny>) -> Out<'py> {
    let x = so3_rows(q, "q")?;
    unary(py, &x, &[3], |r, o| {
        o.copy_from_slice(so3(r).log().as_slice());
        Ok(())
    })
}

#[pyfunction]
fn so3_compose<'py>(py: Python<'py>, a: &Bound<'py, PyAny>, b: &Bound<'py, PyAny>) -> Out<'py> {
    let (a, b) = (so3_rows(a, "a")?, so3_rows(b, "b")?);
    binary(py, (&a, "a"), (&b, "b"), &[4], |x, y, o| {
        o.copy_from_slice(&so3(x).compose(&so3(y)).to_xyzw());
        Ok(())
    })
}

#[pyfunction]
fn so3_inverse<'py>(py: Python<'py>, q: &Bound<'py, PyAny>) -> Out<'py> {
    let x = so3_rows(q, "q")?;
    unary(py, &x, &[4], |r, o| {
        o.copy_from_slice(&so3(r).inverse().to_xyzw());
        Ok(())
    })
}

#[pyfunction]
fn so3_act<'py>(py: Python<'py>, q: &Bound<'py, PyAny>, points: &Bound<'py, PyAny>) -> Out<'py> {
    let (a, b) = (so3_rows(q, "q")?, vectors(points, "points", 3)?);
    binary(py, (&a, "q"), (&b, "points"), &[3], |x, p, o| {
        o.copy_from_slice(so3(x).act(&v3(p)).as_slice());
        Ok(())
    })
}

#[pyfunction]
fn so3_matrix<'py>(py: Python<'py>, q: &Bound<'py, PyAny>) -> Out<'py> {
    let x = so3_rows(q, "q")?;
    unary(py, &x, &[3, 3], |r, o| {
        write_matrix(&so3(r).matrix(), o);
        Ok(())
    })
}

/// Quaternions of (nearly) orthonormal matrices; rejects |RᵀR − I| > 1e-2 or det ≤ 0.
#[pyfunction]
fn so3_from_matrix<'py>(py: Python<'py>, matrices: &Bound<'py, PyAny>) -> Out<'py> {
    let x = float_rows(matrices, "matrices", &[3, 3], true)?;
    unary(py, &x, &[4], |r, o| {
        let m = Matrix3::from_row_slice(r);
        let ortho = (m.transpose() * m - Matrix3::identity()).abs().max();
        if ortho > 1e-2 || m.determinant() <= 0.0 {
            return Err(Error::invalid("matrices", "rotation matrices (orthonormal, det = +1)"));
        }
        o.copy_from_slice(&SO3::from_matrix(&m).to_xyzw());
        Ok(())
    })
}

#[pyfunction]
fn so3_adjoint<'py>(py: Python<'py>, q: &Bound<'py, PyAny>) -> Out<'py> {
    let x = so3_rows(q, "q")?;
    unary(py, &x, &[3, 3], |r, o| {
        write_matrix(&so3(r).adjoint(), o);
        Ok(())
    })
}

macro_rules! jacobian_binding {
    ($name:ident, $len:expr, $parse:ident, $f:expr) => {
        #[pyfunction]
        fn $name<'py>(py: Python<'py>, tangent: &Bound<'py, PyAny>) -> Out<'py> {
            let x = vectors(tangent, "tangent", $len)?;
            unary(py, &x, &[$len, $len], |r, o| {
                let j = ($f)(&$parse(r))?;
                write_matrix(&j, o);
                Ok(())
            })
        }
    };
}

fn ok<T>(v: T) -> Result<T, Error> {
    Ok(v)
}

fn singular<T>(v: Option<T>) -> Result<T, Error> {
    v.ok_or_else(|| Error::Numerical("the Jacobian is singular at this tangent (θ = 2π)".into()))
}

jacobian_binding!(so3_left_jacobian, 3, v3, |v: &Vector3<f64>| ok(lie::so3_left_jacobian(v)));
jacobian_binding!(so3_right_jacobian, 3, v3, |v: &Vector3<f64>| ok(lie::so3_right_jacobian(v)));
jacobian_binding!(so3_left_jacobian_inv, 3, v3, |v: &Vector3<f64>| ok(
    lie::so3_left_jacobian_inv(v)
));
jacobian_binding!(so3_right_jacobian_inv, 3, v3, |v: &Vector3<f64>| ok(
    lie::so3_right_jacobian_inv(v)
));

// ---------------------------------------------------------------- SE(3)

#[pyfunction]
fn se3_exp<'py>(py: Python<'py>, xi: &Bound<'py, PyAny>) -> Out<'py> {
    let x = vectors(xi, "xi", 6)?;
    unary(py, &x, &[7], |r, o| {
        SE3::exp(&v6(r)).write(o);
        Ok(())
    })
}

#[pyfunction]
fn se3_log<'py>(py: Python<'py>, pose: &Bound<'py, PyAny>) -> Out<'py> {
    let x = se3_rows(pose, "pose")?;
    unary(py, &x, &[6], |r, o| {
        o.copy_from_slice(SE3::from_slice(r).log().as_slice());
        Ok(())
    })
}

#[pyfunction]
fn se3_compose<'py>(py: Python<'py>, a: &Bound<'py, PyAny>, b: &Bound<'py, PyAny>) -> Out<'py> {
    let (a, b) = (se3_rows(a, "a")?, se3_rows(b, "b")?);
    binary(py, (&a, "a"), (&b, "b"), &[7], |x, y, o| {
        SE3::from_slice(x).compose(&SE3::from_slice(y)).write(o);
        Ok(())
    })
}

#[pyfunction]
fn se3_inverse<'py>(py: Python<'py>, pose: &Bound<'py, PyAny>) -> Out<'py> {
    let x = se3_rows(pose, "pose")?;
    unary(py, &x, &[7], |r, o| {
        SE3::from_slice(r).inverse().write(o);
        Ok(())
    })
}

#[pyfunction]
fn se3_act<'py>(
    py: Python<'py>,
    pose: &Bound<'py, PyAny>,
    points: &Bound<'py, PyAny>,
) -> Out<'py> {
    let (a, b) = (se3_rows(pose, "pose")?, vectors(points, "points", 3)?);
    binary(py, (&a, "pose"), (&b, "points"), &[3], |x, p, o| {
        o.copy_from_slice(SE3::from_slice(x).act(&v3(p)).as_slice());
        Ok(())
    })
}

#[pyfunction]
fn se3_matrix<'py>(py: Python<'py>, pose: &Bound<'py, PyAny>) -> Out<'py> {
    let x = se3_rows(pose, "pose")?;
    unary(py, &x, &[4, 4], |r, o| {
        write_matrix(&SE3::from_slice(r).matrix(), o);
        Ok(())
    })
}

#[pyfunction]
fn se3_adjoint<'py>(py: Python<'py>, pose: &Bound<'py, PyAny>) -> Out<'py> {
    let x = se3_rows(pose, "pose")?;
    unary(py, &x, &[6, 6], |r, o| {
        write_matrix(&SE3::from_slice(r).adjoint(), o);
        Ok(())
    })
}

jacobian_binding!(se3_left_jacobian, 6, v6, |v: &Vector6<f64>| ok(lie::se3_left_jacobian(v)));
jacobian_binding!(se3_right_jacobian, 6, v6, |v: &Vector6<f64>| ok(lie::se3_right_jacobian(v)));
jacobian_binding!(se3_left_jacobian_inv, 6, v6, |v: &Vector6<f64>| ok(
    lie::se3_left_jacobian_inv(v)
));
jacobian_binding!(se3_right_jacobian_inv, 6, v6, |v: &Vector6<f64>| ok(
    lie::se3_right_jacobian_inv(v)
));

// ---------------------------------------------------------------- Sim(3)

#[pyfunction]
fn sim3_exp<'py>(py: Python<'py>, zeta: &Bound<'py, PyAny>) -> Out<'py> {
    let x = vectors(zeta, "zeta", 7)?;
    unary(py, &x, &[8], |r, o| {
        if r[6].abs() > 700.0 {
            return Err(Error::invalid("zeta", "a log-scale |σ| ≤ 700 (e^σ must be finite)"));
        }
        Sim3::exp(&v7(r)).write(o);
        Ok(())
    })
}

#[pyfunction]
fn sim3_log<'py>(py: Python<'py>, pose: &Bound<'py, PyAny>) -> Out<'py> {
    let x = sim3_rows(pose, "pose")?;
    unary(py, &x, &[7], |r, o| {
        o.copy_from_slice(Sim3::from_slice(r).log().as_slice());
        Ok(())
    })
}

#[pyfunction]
fn sim3_compose<'py>(py: Python<'py>, a: &Bound<'py, PyAny>, b: &Bound<'py, PyAny>) -> Out<'py> {
    let (a, b) = (sim3_rows(a, "a")?, sim3_rows(b, "b")?);
    binary(py, (&a, "a"), (&b, "b"), &[8], |x, y, o| {
        Sim3::from_slice(x).compose(&Sim3::from_slice(y)).write(o);
        Ok(())
    })
}

#[pyfunction]
fn sim3_inverse<'py>(py: Python<'py>, pose: &Bound<'py, PyAny>) -> Out<'py> {
    let x = sim3_rows(pose, "pose")?;
    unary(py, &x, &[8], |r, o| {
        Sim3::from_slice(r).inverse().write(o);
        Ok(())
    })
}

#[pyfunction]
fn sim3_act<'py>(
    py: Python<'py>,
    pose: &Bound<'py, PyAny>,
    points: &Bound<'py, PyAny>,
) -> Out<'py> {
    let (a, b) = (sim3_rows(pose, "pose")?, vectors(points, "points", 3)?);
    binary(py, (&a, "pose"), (&b, "points"), &[3], |x, p, o| {
        o.copy_from_slice(Sim3::from_slice(x).act(&v3(p)).as_slice());
        Ok(())
    })
}

#[pyfunction]
fn sim3_adjoint<'py>(py: Python<'py>, pose: &Bound<'py, PyAny>) -> Out<'py> {
    let x = sim3_rows(pose, "pose")?;
    unary(py, &x, &[7, 7], |r, o| {
        write_matrix(&Sim3::from_slice(r).adjoint(), o);
        Ok(())
    })
}

jacobian_binding!(sim3_left_jacobian, 7, v7, |v: &Vector7| ok(lie::sim3_left_jacobian(v)));
jacobian_binding!(sim3_right_jacobian, 7, v7, |v: &Vector7| ok(lie::sim3_right_jacobian(v)));
jacobian_binding!(sim3_left_jacobian_inv, 7, v7, |v: &Vector7| singular(
    lie::sim3_left_jacobian_inv(v)
));
jacobian_binding!(sim3_right_jacobian_inv, 7, v7, |v: &Vector7| singular(
    lie::sim3_right_jacobian_inv(v)
));

// ---------------------------------------------------------------- projection

type Arrays<'py> = PyResult<Vec<Bound<'py, PyArrayDyn<f64>>>>;

/// project_points(pose_cw, intrinsics, points) -> [pixels (N,2), depth (N,),
/// d_pose (N,2,6), d_point (N,2,3)]; pose and intrinsics broadcast against the points.
#[pyfunction]
fn project_points<'py>(
    py: Python<'py>,
    pose_cw: &Bound<'py, PyAny>,
    intrinsics: &Bound<'py, PyAny>,
    points: &Bound<'py, PyAny>,
) -> Arrays<'py> {
    let pose = se3_rows(pose_cw, "pose_cw")?;
    let k = intrinsics_rows(intrinsics, "intrinsics")?;
    let x = vectors(points, "points", 3)?;
    let (n, batched) = broadcast_rows(&[(&pose, "pose_cw"), (&k, "intrinsics"), (&x, "points")])?;
    let packed = compute_rows(py, n, 21, |i, o| {
        let p = project_point(
            &SE3::from_slice(pose.row(i)),
            &Pinhole::from_slice(k.row(i)),
            &v3(x.row(i)),
        );
        o[..2].copy_from_slice(p.pixel.as_slice());
        o[2] = p.depth;
        write_matrix(&p.d_pose, &mut o[3..15]);
        write_matrix(&p.d_point, &mut o[15..21]);
        Ok(())
    })?;
    split_rows(py, &packed, n, batched, &[&[2], &[], &[2, 6], &[2, 3]])
}

/// project_inverse_depth(host_pose_cw, target_pose_cw, host_intrinsics, target_intrinsics,
/// host_pixels, inverse_depth) -> [pixels (N,2), depth (N,), homogeneous_z (N,),
/// d_host (N,2,6), d_target (N,2,6), d_inverse_depth (N,2)].
#[pyfunction]
fn project_inverse_depth<'py>(
    py: Python<'py>,
    host_pose_cw: &Bound<'py, PyAny>,
    target_pose_cw: &Bound<'py, PyAny>,
    host_intrinsics: &Bound<'py, PyAny>,
    target_intrinsics: &Bound<'py, PyAny>,
    host_pixels: &Bound<'py, PyAny>,
    inverse_depth: &Bound<'py, PyAny>,
) -> Arrays<'py> {
    let th = se3_rows(host_pose_cw, "host_pose_cw")?;
    let tt = se3_rows(target_pose_cw, "target_pose_cw")?;
    let kh = intrinsics_rows(host_intrinsics, "host_intrinsics")?;
    let kt = intrinsics_rows(target_intrinsics, "target_intrinsics")?;
    let uv = vectors(host_pixels, "host_pixels", 2)?;
    let rho = float_rows(inverse_depth, "inverse_depth", &[], false)?;
    let (n, batched) = broadcast_rows(&[
        (&th, "host_pose_cw"),
        (&tt, "target_pose_cw"),
        (&kh, "host_intrinsics"),
        (&kt, "target_intrinsics"),
        (&uv, "host_pixels"),
        (&rho, "inverse_depth"),
    ])?;
    let packed = compute_rows(py, n, 30, |i, o| {
        let r = core_project_inverse_depth(
            &SE3::from_slice(th.row(i)),
            &SE3::from_slice(tt.row(i)),
            &Pinhole::from_slice(kh.row(i)),
            &Pinhole::from_slice(kt.row(i)),
            &Vector2::new(uv.row(i)[0], uv.row(i)[1]),
            rho.row(i)[0],
        );
        o[..2].copy_from_slice(r.pixel.as_slice());
        o[2] = r.depth;
        o[3] = r.homogeneous_z;
        write_matrix(&r.d_host, &mut o[4..16]);
        write_matrix(&r.d_target, &mut o[16..28]);
        o[28..30].copy_from_slice(r.d_inverse_depth.as_slice());
        Ok(())
    })?;
    split_rows(py, &packed, n, batched, &[&[2], &[], &[], &[2, 6], &[2, 6], &[2]])
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    macro_rules! add {
        ($($f:ident),* $(,)?) => { $( m.add_function(wrap_pyfunction!($f, m)?)?; )* };
    }
    add!(
        so3_exp, so3_log, so3_compose, so3_inverse, so3_act, so3_matrix, so3_from_matrix,
        so3_adjoint, so3_left_jacobian, so3_right_jacobian, so3_left_jacobian_inv,
        so3_right_jacobian_inv, se3_exp, se3_log, se3_compose, se3_inverse, se3_act, se3_matrix,
        se3_adjoint, se3_left_jacobian, se3_right_jacobian, se3_left_jacobian_inv,
        se3_right_jacobian_inv, sim3_exp, sim3_log, sim3_compose, sim3_inverse, sim3_act,
        sim3_adjoint, sim3_left_jacobian, sim3_right_jacobian, sim3_left_jacobian_inv,
        sim3_right_jacobian_inv, project_points, project_inverse_depth,
    );
    Ok(())
}
