//! Bindings of `pnp` and `twoview`. Strict like every binding (float64, C-contiguous,
//! finite arrays through `validate`); `mambavo.solvers.geometric` converts and documents.
//! The names start with an underscore: the public API is the Python module.

use super::validate::{
    check_positive, check_unit_quaternions, float_row, float_rows, to_numpy, to_numpy_bool,
    to_py_err, Rows,
};
use crate::camera::Pinhole;
use crate::lie::SE3;
use crate::pnp::{pnp_ransac, PnpOptions};
use crate::twoview::{relative_pose, triangulate, TriangulationOptions, TwoViewOptions};
use nalgebra::{SVector, Vector2, Vector3};
use pyo3::prelude::*;
use pyo3::types::PyDict;

fn parse_intrinsics(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Pinhole> {
    let row = float_row(obj, name, 4)?;
    let rows = Rows { data: row, n: 1, row_len: 4, batched: false };
    check_positive(&rows, name, 0, "fx")?;
    check_positive(&rows, name, 1, "fy")?;
    Ok(Pinhole::from_slice(&rows.data))
}

fn optional_intrinsics(obj: Option<&Bound<'_, PyAny>>, name: &str, default: Pinhole) -> PyResult<Pinhole> {
    match obj {
        Some(o) if !o.is_none() => parse_intrinsics(o, name),
        _ => Ok(default),
    }
}

fn pose(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<SE3> {
    let row = float_row(obj, name, 7)?;
    let rows = Rows { data: row, n: 1, row_len: 7, batched: false };
    check_unit_quaternions(&rows, name, 3)?;
    Ok(SE3::from_slice(&rows.data))
}

fn vectors<const D: usize>(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Vec<SVector<f64, D>>> {
    let rows = float_rows(obj, name, &[D], false)?;
    Ok(rows.data.chunks(D).map(SVector::<f64, D>::from_column_slice).collect())
}

fn pose_array(p: Option<SE3>) -> Vec<f64> {
    let mut out = vec![f64::NAN; 7];
    if let Some(p) = p {
        p.write(&mut out);
    }
    out
}

fn flatten(points: &[Vector3<f64>]) -> Vec<f64> {
    points.iter().flat_map(|p| [p.x, p.y, p.z]).collect()
}

/// _pnp_ransac(points3d (N,3), points2d (N,2), intrinsics (4,), threshold_px, confidence,
/// max_iterations, min_iterations, min_inliers, seed, refine) -> dict.
#[pyfunction(name = "_pnp_ransac")]
#[allow(clippy::too_many_arguments)]
fn pnp_ransac_py<'py>(
    py: Python<'py>,
    points3d: &Bound<'py, PyAny>,
    points2d: &Bound<'py, PyAny>,
    intrinsics: &Bound<'py, PyAny>,
    threshold_px: f64,
    confidence: f64,
    max_iterations: usize,
    min_iterations: usize,
    min_inliers: Option<usize>,
    seed: u64,
    refine: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let x: Vec<Vector3<f64>> = vectors(points3d, "points3d")?;
    let uv: Vec<Vector2<f64>> = vectors(points2d, "points2d")?;
    let k = parse_intrinsics(intrinsics, "intrinsics")?;
    let opts = PnpOptions { threshold_px, confidence, max_iterations, min_iterations, min_inliers, seed, refine };
    let r = py.detach(|| pnp_ransac(&x, &uv, &k, &opts)).map_err(to_py_err)?;
    let d = PyDict::new(py);
    d.set_item("pose_cw", to_numpy(py, pose_array(r.pose_cw), vec![7])?)?;
    d.set_item("inliers", to_numpy_bool(py, r.inliers))?;
    d.set_item("num_inliers", r.num_inliers)?;
    d.set_item("iterations", r.iterations)?;
    d.set_item("score", r.score)?;
    d.set_item("status", r.status.as_str())?;
    Ok(d)
}

/// _relative_pose(points1 (N,2), points2 (N,2), intrinsics (4,), intrinsics2 (4,) | None,
/// threshold_px, confidence, max_iterations, min_iterations, min_inliers, seed, refine,
/// homography_ratio, min_parallax_deg, min_point_parallax_deg, min_triangulated,
/// max_reprojection_px | None) -> dict.
#[pyfunction(name = "_relative_pose")]
#[allow(clippy::too_many_arguments)]
#[pyo3(signature = (points1, points2, intrinsics, intrinsics2, threshold_px, confidence,
    max_iterations, min_iterations, min_inliers, seed, refine, homography_ratio,
    min_parallax_deg, min_point_parallax_deg, min_triangulated, max_reprojection_px))]
fn relative_pose_py<'py>(
    py: Python<'py>,
    points1: &Bound<'py, PyAny>,
    points2: &Bound<'py, PyAny>,
    intrinsics: &Bound<'py, PyAny>,
    intrinsics2: Option<&Bound<'py, PyAny>>,
    threshold_px: f64,
    confidence: f64,
    max_iterations: usize,
    min_iterations: usize,
    min_inliers: Option<usize>,
    seed: u64,
    refine: bool,
    homography_ratio: f64,
    min_parallax_deg: f64,
    min_point_parallax_deg: f64,
    min_triangulated: usize,
    max_reprojection_px: Option<f64>,
) -> PyResult<Bound<'py, PyDict>> {
    let p1: Vec<Vector2<f64>> = vectors(points1, "points1")?;
    let p2: Vec<Vector2<f64>> = vectors(points2, "points2")?;
    let k1 = parse_intrinsics(intrinsics, "intrinsics")?;
    let k2 = optional_intrinsics(intrinsics2, "intrinsics2", k1)?;
    let opts = TwoViewOptions {
        threshold_px,
        confidence,
        max_iterations,
        min_iterations,
        min_inliers,
        seed,
        refine,
        homography_ratio,
        min_parallax_deg,
        min_point_parallax_deg,
        min_triangulated,
        max_reprojection_px,
    };
    let r = py.detach(|| relative_pose(&p1, &p2, &k1, &k2, &opts)).map_err(to_py_err)?;
    let n = r.points.len();
    let d = PyDict::new(py);
    d.set_item("pose_21", to_numpy(py, pose_array(r.pose_21), vec![7])?)?;
    d.set_item("model", r.model.as_str())?;
    d.set_item("inliers", to_numpy_bool(py, r.inliers))?;
    d.set_item("num_inliers", r.num_inliers)?;
    d.set_item("points3d", to_numpy(py, flatten(&r.points), vec![n, 3])?)?;
    d.set_item("triangulated", to_numpy_bool(py, r.triangulated))?;
    d.set_item("num_triangulated", r.num_triangulated)?;
    d.set_item("parallax_deg", r.parallax_deg)?;
    d.set_item("enough_parallax", r.enough_parallax)?;
    d.set_item("ambiguous", r.ambiguous)?;
    d.set_item("score_essential", r.score_essential)?;
    d.set_item("score_homography", r.score_homography)?;
    d.set_item("homography_ratio", r.homography_ratio)?;
    d.set_item("iterations", r.iterations)?;
    d.set_item("status", r.status.as_str())?;
    Ok(d)
}

/// _triangulate(points1 (N,2), points2 (N,2), pose1_cw (7,), pose2_cw (7,), intrinsics (4,),
/// intrinsics2 (4,) | None, max_reprojection_px, min_parallax_deg, refine) -> dict.
#[pyfunction(name = "_triangulate")]
#[allow(clippy::too_many_arguments)]
#[pyo3(signature = (points1, points2, pose1_cw, pose2_cw, intrinsics, intrinsics2,
    max_reprojection_px, min_parallax_deg, refine))]
fn triangulate_py<'py>(
    py: Python<'py>,
    points1: &Bound<'py, PyAny>,
    points2: &Bound<'py, PyAny>,
    pose1_cw: &Bound<'py, PyAny>,
    pose2_cw: &Bound<'py, PyAny>,
    intrinsics: &Bound<'py, PyAny>,
    intrinsics2: Option<&Bound<'py, PyAny>>,
    max_reprojection_px: f64,
    min_parallax_deg: f64,
    refine: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let p1: Vec<Vector2<f64>> = vectors(points1, "points1")?;
    let p2: Vec<Vector2<f64>> = vectors(points2, "points2")?;
    let t1 = pose(pose1_cw, "pose1_cw")?;
    let t2 = pose(pose2_cw, "pose2_cw")?;
    let k1 = parse_intrinsics(intrinsics, "intrinsics")?;
    let k2 = optional_intrinsics(intrinsics2, "intrinsics2", k1)?;
    let opts = TriangulationOptions { max_reprojection_px, min_parallax_deg, refine };
    let r = py.detach(|| triangulate(&p1, &p2, &t1, &t2, &k1, &k2, &opts)).map_err(to_py_err)?;
    let n = r.points.len();
    let d = PyDict::new(py);
    d.set_item("points3d", to_numpy(py, flatten(&r.points), vec![n, 3])?)?;
    d.set_item("valid", to_numpy_bool(py, r.valid))?;
    d.set_item("parallax_deg", to_numpy(py, r.parallax_deg, vec![n])?)?;
    d.set_item("depth1", to_numpy(py, r.depth1, vec![n])?)?;
    d.set_item("depth2", to_numpy(py, r.depth2, vec![n])?)?;
    d.set_item("reprojection_px", to_numpy(py, r.reprojection_px, vec![n])?)?;
    Ok(d)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(pnp_ransac_py, m)?)?;
    m.add_function(wrap_pyfunction!(relative_pose_py, m)?)?;
    m.add_function(wrap_pyfunction!(triangulate_py, m)?)?;
    Ok(())
}
