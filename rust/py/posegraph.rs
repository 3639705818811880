//! Bindings of `posegraph`: `optimize_pose_graph`, `pose_graph_cost`, `read_g2o`,
//! `write_g2o`. Validated numpy in (through `validate`), dicts of numpy arrays out, the GIL
//! released around the work.

use super::validate::{check_positive, check_unit_quaternions, float_rows, index_array, to_numpy, to_py_err, Rows};
use crate::lie::{Sim3, SE3};
use crate::posegraph::g2o::{self, G2oGraph, G2oKind};
use crate::posegraph::{
    self, Edge, InformationPolicy, Initialization, LinearSolver, Options, PoseGraph, PoseGroup, Robust, Solution,
};
use nalgebra::SMatrix;
use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray1};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

fn policy(name: &str, floor: f64) -> PyResult<InformationPolicy> {
    match name {
        "reject" => Ok(InformationPolicy::Reject),
        "repair" => Ok(InformationPolicy::Repair { floor }),
        other => Err(PyValueError::new_err(format!(
            "information_policy must be 'reject' or 'repair', got {other:?}"
        ))),
    }
}

fn robust_kernel(name: Option<&str>, threshold: f64) -> PyResult<Robust> {
    let r = match name {
        None | Some("none") => Robust::None,
        Some("huber") => Robust::Huber(threshold),
        Some("cauchy") => Robust::Cauchy(threshold),
        Some(other) => {
            return Err(PyValueError::new_err(format!(
                "robust must be None, 'huber' or 'cauchy', got {other:?}"
            )))
        }
    };
    if r != Robust::None && !(threshold > 0.0 && threshold.is_finite()) {
        return Err(PyValueError::new_err(format!("robust_threshold must be finite and > 0, got {threshold}")));
    }
    Ok(r)
}

fn linear_solver(name: &str) -> PyResult<LinearSolver> {
    match name {
        "auto" => Ok(LinearSolver::Auto),
        "dense" => Ok(LinearSolver::Dense),
        "sparse" => Ok(LinearSolver::Sparse),
        other => Err(PyValueError::new_err(format!(
            "linear_solver must be 'auto', 'dense' or 'sparse', got {other:?}"
        ))),
    }
}

/// The validated arrays of a graph of kind `G` (storage `L`, tangent `D`).
struct Arrays {
    poses: Rows,
    edges_i: Vec<usize>,
    edges_j: Vec<usize>,
    measurements: Rows,
    information: Rows,
}

fn arrays<'py>(
    poses: &Bound<'py, PyAny>,
    edges_i: &Bound<'py, PyAny>,
    edges_j: &Bound<'py, PyAny>,
    measurements: &Bound<'py, PyAny>,
    information: &Bound<'py, PyAny>,
    storage: usize,
    dim: usize,
) -> PyResult<Arrays> {
    let p = float_rows(poses, "poses", &[storage], false)?;
    check_unit_quaternions(&p, "poses", 3)?;
    let z = float_rows(measurements, "measurements", &[storage], false)?;
    check_unit_quaternions(&z, "measurements", 3)?;
    if storage == 8 {
        check_positive(&p, "poses", 7, "scale")?;
        check_positive(&z, "measurements", 7, "scale")?;
    }
    let m = z.n;
    let ei = index_array(edges_i, "edges_i", Some(m), p.n)?;
    let ej = index_array(edges_j, "edges_j", Some(m), p.n)?;
    let info = float_rows(information, "information", &[dim, dim], true)?;
    if info.batched && info.n != m {
        return Err(PyValueError::new_err(format!(
            "information must have one {dim}×{dim} matrix per edge ({m}) or a single one, got {}",
            info.n
        )));
    }
    Ok(Arrays { poses: p, edges_i: ei, edges_j: ej, measurements: z, information: info })
}

fn build<G: PoseGroup<D>, const D: usize>(a: &Arrays, fixed: Vec<usize>) -> PoseGraph<G, D> {
    let poses = (0..a.poses.n).map(|k| G::from_slice(a.poses.row(k))).collect();
    let edges = (0..a.edges_i.len())
        .map(|k| Edge {
            i: a.edges_i[k],
            j: a.edges_j[k],
            measurement: G::from_slice(a.measurements.row(k)),
            information: SMatrix::<f64, D, D>::from_row_slice(a.information.row(k)),
        })
        .collect();
    PoseGraph { poses, edges, fixed }
}

fn solution_dict<'py, G: PoseGroup<D>, const D: usize>(
    py: Python<'py>,
    sol: &Solution<G>,
    repaired: Vec<usize>,
) -> PyResult<Bound<'py, PyDict>> {
    let out = PyDict::new(py);
    let n = sol.poses.len();
    let mut data = vec![0.0; G::STORAGE * n];
    for (p, o) in sol.poses.iter().zip(data.chunks_mut(G::STORAGE)) {
        p.write(o);
    }
    out.set_item("poses", to_numpy(py, data, vec![n, G::STORAGE])?)?;
    out.set_item("initial_cost", sol.initial_cost)?;
    out.set_item("final_cost", sol.final_cost)?;
    out.set_item("iterations", sol.iterations)?;
    out.set_item("accepted", sol.accepted)?;
    out.set_item("status", sol.status.as_str())?;
    out.set_item("edge_chi2", sol.edge_chi2.clone().into_pyarray(py))?;
    out.set_item("robust_weight", sol.robust_weight.clone().into_pyarray(py))?;
    out.set_item("outliers", sol.outlier.clone().into_pyarray(py))?;
    let rep: Vec<i64> = repaired.iter().map(|&k| k as i64).collect();
    out.set_item("repaired", rep.into_pyarray(py))?;
    Ok(out)
}

fn run<'py, G: PoseGroup<D>, const D: usize>(
    py: Python<'py>,
    a: &Arrays,
    fixed: Vec<usize>,
    opts: Options,
    pol: InformationPolicy,
) -> PyResult<Bound<'py, PyDict>> {
    let mut graph = build::<G, D>(a, fixed);
    let (sol, repaired) = py
        .detach(|| -> crate::error::Result<_> {
            let repaired = graph.check_information(pol)?;
            Ok((posegraph::optimize(&graph, &opts)?, repaired))
        })
        .map_err(to_py_err)?;
    solution_dict(py, &sol, repaired)
}

/// optimize_pose_graph(poses, edges_i, edges_j, measurements, information, fixed, *,
/// kind="se3", robust=None, robust_threshold=1.0, ...) -> dict
#[pyfunction]
#[pyo3(signature = (
    poses, edges_i, edges_j, measurements, information, fixed, *, kind="se3", robust=None,
    robust_threshold=1.0, max_iterations=100, initial_lambda=1e-8, function_tolerance=1e-10,
    gradient_tolerance=0.0, step_tolerance=1e-12, linear_solver="auto", initialization="given",
    information_policy="reject", repair_floor=posegraph::DEFAULT_REPAIR_FLOOR
))]
#[allow(clippy::too_many_arguments)]
fn optimize_pose_graph<'py>(
    py: Python<'py>,
    poses: &Bound<'py, PyAny>,
    edges_i: &Bound<'py, PyAny>,
    edges_j: &Bound<'py, PyAny>,
    measurements: &Bound<'py, PyAny>,
    information: &Bound<'py, PyAny>,
    fixed: &Bound<'py, PyAny>,
    kind: &str,
    robust: Option<&str>,
    robust_threshold: f64,
    max_iterations: usize,
    initial_lambda: f64,
    function_tolerance: f64,
    gradient_tolerance: f64,
    step_tolerance: f64,
    linear_solver: &str,
    initialization: &str,
    information_policy: &str,
    repair_floor: f64,
) -> PyResult<Bound<'py, PyDict>> {
    let (storage, dim) = kind_dims(kind)?;
    let initialization = match initialization {
        "given" => Initialization::Given,
        "chordal" => Initialization::Chordal,
        other => {
            return Err(PyValueError::new_err(format!(
                "initialization must be 'given' or 'chordal', got {other:?}"
            )))
        }
    };
    let a = arrays(poses, edges_i, edges_j, measurements, information, storage, dim)?;
    let fixed = index_array(fixed, "fixed", None, a.poses.n)?;
    let opts = Options {
        max_iterations,
        initial_lambda,
        function_tolerance,
        gradient_tolerance,
        step_tolerance,
        robust: robust_kernel(robust, robust_threshold)?,
        linear_solver: self::linear_solver(linear_solver)?,
        initialization,
    };
    let pol = policy(information_policy, repair_floor)?;
    if dim == 6 {
        run::<SE3, 6>(py, &a, fixed, opts, pol)
    } else {
        run::<Sim3, 7>(py, &a, fixed, opts, pol)
    }
}

fn kind_dims(kind: &str) -> PyResult<(usize, usize)> {
    match kind {
        "se3" => Ok((7, 6)),
        "sim3" => Ok((8, 7)),
        other => Err(PyValueError::new_err(format!("kind must be 'se3' or 'sim3', got {other:?}"))),
    }
}

fn cost_of<G: PoseGroup<D>, const D: usize>(a: &Arrays, robust: Robust) -> crate::error::Result<(f64, Vec<f64>)> {
    let graph = build::<G, D>(a, vec![0]);
    graph.validate()?;
    Ok(posegraph::evaluate(&graph.poses, &graph.edges, robust))
}

/// pose_graph_cost(poses, edges_i, edges_j, measurements, information, *, kind="se3",
/// robust=None, robust_threshold=1.0) -> (cost, edge_chi2)
#[pyfunction]
#[pyo3(signature = (poses, edges_i, edges_j, measurements, information, *, kind="se3", robust=None, robust_threshold=1.0))]
#[allow(clippy::too_many_arguments)]
fn pose_graph_cost<'py>(
    py: Python<'py>,
    poses: &Bound<'py, PyAny>,
    edges_i: &Bound<'py, PyAny>,
    edges_j: &Bound<'py, PyAny>,
    measurements: &Bound<'py, PyAny>,
    information: &Bound<'py, PyAny>,
    kind: &str,
    robust: Option<&str>,
    robust_threshold: f64,
) -> PyResult<(f64, Bound<'py, PyArray1<f64>>)> {
    let (storage, dim) = kind_dims(kind)?;
    let a = arrays(poses, edges_i, edges_j, measurements, information, storage, dim)?;
    let r = robust_kernel(robust, robust_threshold)?;
    let (c, chi2) = py
        .detach(|| if dim == 6 { cost_of::<SE3, 6>(&a, r) } else { cost_of::<Sim3, 7>(&a, r) })
        .map_err(to_py_err)?;
    Ok((c, chi2.into_pyarray(py)))
}

fn int_array<'py>(py: Python<'py>, v: Vec<i64>, cols: Option<usize>) -> PyResult<Bound<'py, PyAny>> {
    match cols {
        None => Ok(v.into_pyarray(py).into_any()),
        Some(c) => {
            let rows = v.len() / c;
            let arr = Array2::from_shape_vec((rows, c), v)
                .map_err(|e| PyValueError::new_err(format!("internal shape error: {e}")))?;
            Ok(arr.into_pyarray(py).into_any())
        }
    }
}

/// read_g2o(path, *, information_policy="reject", repair_floor=1e-6) -> dict
#[pyfunction]
#[pyo3(signature = (path, *, information_policy="reject", repair_floor=posegraph::DEFAULT_REPAIR_FLOOR))]
fn read_g2o<'py>(
    py: Python<'py>,
    path: &str,
    information_policy: &str,
    repair_floor: f64,
) -> PyResult<Bound<'py, PyDict>> {
    let pol = policy(information_policy, repair_floor)?;
    let path = path.to_string();
    let g = py.detach(|| g2o::read_g2o(&path, pol)).map_err(to_py_err)?;
    let (pl, d) = (g.kind.pose_len(), g.kind.info_dim());
    let (n, m) = (g.ids.len(), g.edges.len());
    let out = PyDict::new(py);
    out.set_item("kind", g.kind.as_str())?;
    out.set_item("ids", int_array(py, g.ids, None)?)?;
    out.set_item("poses", to_numpy(py, g.poses, vec![n, pl])?)?;
    let e: Vec<i64> = g.edges.iter().flat_map(|&(i, j)| [i as i64, j as i64]).collect();
    out.set_item("edges_ij", int_array(py, e, Some(2))?)?;
    out.set_item("measurements", to_numpy(py, g.measurements, vec![m, pl])?)?;
    out.set_item("information", to_numpy(py, g.information, vec![m, d, d])?)?;
    out.set_item("fixed", int_array(py, g.fixed.iter().map(|&f| f as i64).collect(), None)?)?;
    out.set_item("repaired", int_array(py, g.repaired.iter().map(|&f| f as i64).collect(), None)?)?;
    Ok(out)
}

/// write_g2o(path, kind, ids, poses, edges_i, edges_j, measurements, information, fixed)
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn write_g2o<'py>(
    py: Python<'py>,
    path: &str,
    kind: &str,
    ids: &Bound<'py, PyAny>,
    poses: &Bound<'py, PyAny>,
    edges_i: &Bound<'py, PyAny>,
    edges_j: &Bound<'py, PyAny>,
    measurements: &Bound<'py, PyAny>,
    information: &Bound<'py, PyAny>,
    fixed: &Bound<'py, PyAny>,
) -> PyResult<()> {
    let kind = match kind {
        "se3" => G2oKind::Se3,
        "se2" => G2oKind::Se2,
        other => return Err(PyValueError::new_err(format!("kind must be 'se3' or 'se2', got {other:?}"))),
    };
    let (pl, d) = (kind.pose_len(), kind.info_dim());
    let p = float_rows(poses, "poses", &[pl], false)?;
    let z = float_rows(measurements, "measurements", &[pl], false)?;
    if kind == G2oKind::Se3 {
        check_unit_quaternions(&p, "poses", 3)?;
        check_unit_quaternions(&z, "measurements", 3)?;
    }
    let info = float_rows(information, "information", &[d, d], false)?;
    if info.n != z.n {
        return Err(PyValueError::new_err(format!(
            "information must have one {d}×{d} matrix per edge ({}), got {}",
            z.n, info.n
        )));
    }
    let ids: Vec<i64> = index_array(ids, "ids", Some(p.n), usize::MAX)?.into_iter().map(|v| v as i64).collect();
    let ei = index_array(edges_i, "edges_i", Some(z.n), p.n)?;
    let ej = index_array(edges_j, "edges_j", Some(z.n), p.n)?;
    let fixed = index_array(fixed, "fixed", None, p.n)?;
    let g = G2oGraph {
        kind,
        ids,
        poses: p.data,
        edges: ei.into_iter().zip(ej).collect(),
        measurements: z.data,
        information: info.data,
        fixed,
        repaired: Vec::new(),
    };
    let path = path.to_string();
    py.detach(|| g.write(&path)).map_err(to_py_err)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(optimize_pose_graph, m)?)?;
    m.add_function(wrap_pyfunction!(pose_graph_cost, m)?)?;
    m.add_function(wrap_pyfunction!(read_g2o, m)?)?;
    m.add_function(wrap_pyfunction!(write_g2o, m)?)
}
