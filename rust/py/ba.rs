//! Binding of `ba::solve`: validated numpy in, a dict of numpy arrays out.

use super::validate::{
    check_positive, check_unit_quaternions, float_rows, float_view, index_array, index_view, split_rows, to_numpy, to_py_err,
    FloatView,
};
use crate::ba::{self, DepthPrior, Edge, LinearSolver, Options, Points, Problem};
use crate::camera::Pinhole;
use crate::lie::SE3;
use nalgebra::{Matrix2, Vector2, Vector3};
use numpy::IntoPyArray;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

fn rows_of<'py>(obj: &Bound<'py, PyAny>, name: &str, len: usize, expected: usize) -> PyResult<FloatView<'py>> {
    let r = float_view(obj, name, &[len], false)?;
    if r.n != expected {
        return Err(PyValueError::new_err(format!("{name} must have {expected} rows, got {}", r.n)));
    }
    Ok(r)
}

/// bundle_adjust(poses_cw, intrinsics, n_fixed, edge_points, edge_frames, targets, weights,
/// huber=None, *, inverse_depth=None, point_hosts=None, host_pixels=None, points=None, ...)
/// -> dict. Exactly one point parameterisation must be given.
#[pyfunction]
#[pyo3(signature = (
    poses_cw, intrinsics, n_fixed, edge_points, edge_frames, targets, weights, huber=None, *,
    inverse_depth=None, point_hosts=None, host_pixels=None, points=None,
    depth_prior=None, depth_prior_weight=None, max_iterations=20, initial_lambda=1e-4, function_tolerance=1e-10, step_tolerance=1e-12,
    min_depth=1e-3, max_residual=f64::INFINITY, linear_solver="auto", return_jacobians=false,
    chord_threshold=1e-2, weights_xy=None
))]
#[allow(clippy::too_many_arguments)]
fn bundle_adjust<'py>(
    py: Python<'py>,
    poses_cw: &Bound<'py, PyAny>,
    intrinsics: &Bound<'py, PyAny>,
    n_fixed: usize,
    edge_points: &Bound<'py, PyAny>,
    edge_frames: &Bound<'py, PyAny>,
    targets: &Bound<'py, PyAny>,
    weights: &Bound<'py, PyAny>,
    huber: Option<&Bound<'py, PyAny>>,
    inverse_depth: Option<&Bound<'py, PyAny>>,
    point_hosts: Option<&Bound<'py, PyAny>>,
    host_pixels: Option<&Bound<'py, PyAny>>,
    points: Option<&Bound<'py, PyAny>>,
    depth_prior: Option<&Bound<'py, PyAny>>,
    depth_prior_weight: Option<&Bound<'py, PyAny>>,
    max_iterations: usize,
    initial_lambda: f64,
    function_tolerance: f64,
    step_tolerance: f64,
    min_depth: f64,
    max_residual: f64,
    linear_solver: &str,
    return_jacobians: bool,
    chord_threshold: f64,
    weights_xy: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyDict>> {
    let poses = float_rows(poses_cw, "poses_cw", &[7], false)?;
    check_unit_quaternions(&poses, "poses_cw", 3)?;
    let n = poses.n;
    let k = float_rows(intrinsics, "intrinsics", &[4], false)?;
    if k.n != n {
        return Err(PyValueError::new_err(format!("intrinsics must have one row per pose ({n}), got {}", k.n)));
    }
    check_positive(&k, "intrinsics", 0, "fx")?;
    check_positive(&k, "intrinsics", 1, "fy")?;
    // Edge arrays are read in place and copied once, into the problem's edges.
    let tg = float_view(targets, "targets", &[2], false)?;
    let n_edges = tg.n;
    let w = rows_of(weights, "weights", 2, n_edges)?;
    if !w.as_slice().iter().fold(true, |ok, v| ok & (*v > 0.0)) {
        let i = w.as_slice().iter().position(|v| *v <= 0.0).unwrap_or(0);
        return Err(PyValueError::new_err(format!("weights must be > 0; edge {} has {}", i / 2, w.as_slice()[i])));
    }
    // A full information [[w_x, w_xy], [w_xy, w_y]] per edge: its upper Cholesky factor,
    // only where w_xy != 0 (the others keep the solver's diagonal path).
    let sqrt_info: Vec<Option<Matrix2<f64>>> = match weights_xy {
        None => vec![None; n_edges],
        Some(o) => {
            let xy = float_view(o, "weights_xy", &[], false)?;
            if xy.n != n_edges {
                return Err(PyValueError::new_err(format!("weights_xy must have {n_edges} entries, got {}", xy.n)));
            }
            if return_jacobians {
                return Err(PyValueError::new_err("return_jacobians is not available with weights_xy"));
            }
            let (w, xy) = (w.as_slice(), xy.as_slice());
            let mut out = Vec::with_capacity(n_edges);
            for i in 0..n_edges {
                let (wx, wy, wxy) = (w[2 * i], w[2 * i + 1], xy[i]);
                let Some(l) = ba::information_sqrt(wx, wy, wxy) else {
                    return Err(PyValueError::new_err(format!(
                        "weights and weights_xy must form positive-definite 2x2 informations; edge {i} has \
                         [[{wx}, {wxy}], [{wxy}, {wy}]]"
                    )));
                };
                out.push((wxy != 0.0).then_some(l));
            }
            out
        }
    };
    let hub = match huber {
        None => None,
        Some(h) => {
            let r = float_view(h, "huber", &[], false)?;
            if r.n != n_edges {
                return Err(PyValueError::new_err(format!("huber must have {n_edges} entries, got {}", r.n)));
            }
            Some(r)
        }
    };
    let frames = index_view(edge_frames, "edge_frames", Some(n_edges), n)?;
    for (name, v) in [("initial_lambda", initial_lambda), ("min_depth", min_depth), ("chord_threshold", chord_threshold)] {
        if !(v >= 0.0 && v.is_finite()) {
            return Err(PyValueError::new_err(format!("{name} must be finite and >= 0, got {v}")));
        }
    }
    if max_residual.is_nan() || max_residual <= 0.0 {
        return Err(PyValueError::new_err(format!("max_residual must be > 0, got {max_residual}")));
    }
    let solver = match linear_solver {
        "auto" => LinearSolver::Auto,
        "dense" => LinearSolver::Dense,
        "sparse" => LinearSolver::Sparse,
        other => {
            return Err(PyValueError::new_err(format!(
                "linear_solver must be 'auto', 'dense' or 'sparse', got {other:?}"
            )))
        }
    };
    let pts = match (inverse_depth, point_hosts, host_pixels, points) {
        (Some(z), Some(hosts), Some(uv), None) => {
            let z = float_rows(z, "inverse_depth", &[], false)?;
            let m = z.n;
            let hosts = index_array(hosts, "point_hosts", Some(m), n)?;
            let uv = rows_of(uv, "host_pixels", 2, m)?;
            Points::InverseDepth {
                host: hosts,
                pixel: uv.as_slice().chunks(2).map(|c| Vector2::new(c[0], c[1])).collect(),
                inverse_depth: z.data,
            }
        }
        (None, None, None, Some(x)) => {
            let x = float_rows(x, "points", &[3], false)?;
            Points::World(x.data.chunks(3).map(|c| Vector3::new(c[0], c[1], c[2])).collect())
        }
        _ => {
            return Err(PyValueError::new_err(
                "give either inverse_depth, point_hosts and host_pixels (anchored inverse depth) \
                 or points (3-D world points), not both",
            ))
        }
    };
    let point_dim = if matches!(pts, Points::InverseDepth { .. }) { 1 } else { 3 };
    let pt_idx = index_view(edge_points, "edge_points", Some(n_edges), pts.len())?;
    let depth_prior = match (depth_prior, depth_prior_weight) {
        (None, None) => vec![],
        (Some(v), Some(w)) => {
            let v = float_rows(v, "depth_prior", &[], false)?;
            let w = float_rows(w, "depth_prior_weight", &[], false)?;
            if v.n != pts.len() || w.n != pts.len() {
                return Err(PyValueError::new_err(format!(
                    "depth_prior and depth_prior_weight must have one entry per point ({}), got {} and {}",
                    pts.len(),
                    v.n,
                    w.n
                )));
            }
            v.data.iter().zip(&w.data).map(|(&inverse_depth, &weight)| DepthPrior { inverse_depth, weight }).collect()
        }
        _ => return Err(PyValueError::new_err("depth_prior and depth_prior_weight must be given together")),
    };
    let problem = Problem {
        depth_prior,
        poses: poses.data.chunks(7).map(SE3::from_slice).collect(),
        n_fixed,
        intrinsics: k.data.chunks(4).map(Pinhole::from_slice).collect(),
        points: pts,
        edges: {
            let (pt_idx, frames, tg, w) = (pt_idx.as_slice(), frames.as_slice(), tg.as_slice(), w.as_slice());
            let hub = hub.as_ref().map(|h| h.as_slice());
            (0..n_edges)
                .map(|i| Edge {
                    point: pt_idx[i] as usize,
                    frame: frames[i] as usize,
                    target: Vector2::new(tg[2 * i], tg[2 * i + 1]),
                    weight: Vector2::new(w[2 * i], w[2 * i + 1]),
                    sqrt_info: sqrt_info[i],
                    huber: hub.map_or(f64::INFINITY, |h| h[i]),
                })
                .collect()
        },
    };
    let opts = Options {
        max_iterations,
        initial_lambda,
        function_tolerance,
        step_tolerance,
        min_depth,
        max_residual,
        linear_solver: solver,
        return_jacobians,
        chord_threshold,
    };
    let sol = py.detach(|| ba::solve(&problem, &opts)).map_err(to_py_err)?;

    let out = PyDict::new(py);
    let mut pose_data = vec![0.0; 7 * n];
    for (p, o) in sol.poses.iter().zip(pose_data.chunks_mut(7)) {
        p.write(o);
    }
    out.set_item("poses_cw", to_numpy(py, pose_data, vec![n, 7])?)?;
    match &sol.points {
        Points::InverseDepth { inverse_depth, .. } => {
            out.set_item("inverse_depth", inverse_depth.clone().into_pyarray(py))?
        }
        Points::World(x) => {
            let data: Vec<f64> = x.iter().flat_map(|p| [p.x, p.y, p.z]).collect();
            out.set_item("points", to_numpy(py, data, vec![x.len(), 3])?)?
        }
    }
    let res: Vec<f64> = sol.residuals.iter().flat_map(|r| [r.x, r.y]).collect();
    out.set_item("residuals", to_numpy(py, res, vec![n_edges, 2])?)?;
    out.set_item("active", sol.active.clone().into_pyarray(py))?;
    out.set_item("robust_weight", sol.robust_weight.clone().into_pyarray(py))?;
    out.set_item("initial_cost", sol.initial_cost)?;
    out.set_item("final_cost", sol.final_cost)?;
    out.set_item("iterations", sol.iterations)?;
    out.set_item("chord_steps", sol.chord_steps)?;
    out.set_item("status", sol.status.as_str())?;
    if let Some(j) = &sol.jacobians {
        let mut packed = Vec::with_capacity(n_edges * (24 + 2 * point_dim));
        for i in 0..n_edges {
            packed.extend_from_slice(&j.d_host[i]);
            packed.extend_from_slice(&j.d_target[i]);
            packed.extend_from_slice(&j.d_point[i * 2 * point_dim..(i + 1) * 2 * point_dim]);
        }
        let parts = split_rows(py, &packed, n_edges, true, &[&[2, 6], &[2, 6], &[2, point_dim]])?;
        for (name, arr) in ["d_host", "d_target", "d_point"].iter().zip(parts) {
            out.set_item(*name, arr)?;
        }
    }
    Ok(out)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(bundle_adjust, m)?)
}
