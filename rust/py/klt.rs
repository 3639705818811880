//! Binding of `klt.rs`: the anchor refinement of the `klt` front end.

use super::validate::{float_rows, index_array, to_numpy, to_numpy_bool, to_py_err, u8_image};
use crate::klt::{refine_tracks, GrayImage, RefineParams};
use numpy::{PyArray1, PyArrayDyn};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyList;

/// The refined pixels, which rows succeeded, and each window's correlation and residual.
type Refined<'py> = (Bound<'py, PyArrayDyn<f64>>, Bound<'py, PyArray1<bool>>, Bound<'py, PyArrayDyn<f64>>, Bound<'py, PyArrayDyn<f64>>);

fn points(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Vec<[f64; 2]>> {
    let rows = float_rows(obj, name, &[2], false)?;
    Ok(rows.data.chunks_exact(2).map(|c| [c[0], c[1]]).collect())
}

/// _klt_refine_affine(anchors: list of (H, W) uint8, current (H, W) uint8, anchor_of (N,)
/// int64, anchor_uv (N, 2), guess (N, 2), neighbours=8, win=21, margin=6, max_iter=30,
/// eps=0.01, min_eig=0.01, homographies=None) -> (uv (N, 2) float64, ok (N,) bool,
/// zncc (N,) float64, residual (N,) float64).
///
/// Refines each track against its anchor image's patch warped by the local affine motion
/// of its `neighbours` nearest tracks of the same anchor (see `mambavo.frontends.klt`);
/// with `homographies` ((A, 3, 3), one per anchor image: current pixels to anchor pixels)
/// by that homography and the local affine correction of what it leaves. Rows that fail
/// keep their guess and have ok False, zncc and residual NaN; `zncc` is the zero-mean
/// normalised cross-correlation of the refined window with the warped anchor patch and
/// `residual` the RMS (grey levels) of what the patch's best gain and offset leave of the
/// window. The GIL is released.
#[pyfunction]
#[pyo3(signature = (anchors, current, anchor_of, anchor_uv, guess, neighbours=8, win=21, margin=6, max_iter=30, eps=0.01, min_eig=0.01, homographies=None))]
#[allow(clippy::too_many_arguments)]
fn _klt_refine_affine<'py>(
    py: Python<'py>,
    anchors: &Bound<'py, PyList>,
    current: &Bound<'py, PyAny>,
    anchor_of: &Bound<'py, PyAny>,
    anchor_uv: &Bound<'py, PyAny>,
    guess: &Bound<'py, PyAny>,
    neighbours: usize,
    win: usize,
    margin: usize,
    max_iter: usize,
    eps: f32,
    min_eig: f32,
    homographies: Option<&Bound<'py, PyAny>>,
) -> PyResult<Refined<'py>> {
    let (cur, h, w) = u8_image(current, "current")?;
    let mut images = Vec::with_capacity(anchors.len());
    for (k, a) in anchors.iter().enumerate() {
        let (data, ha, wa) = u8_image(&a, &format!("anchors[{k}]"))?;
        if (ha, wa) != (h, w) {
            return Err(PyValueError::new_err(format!(
                "anchors[{k}] must have the shape of current ({h}, {w}), got ({ha}, {wa})"
            )));
        }
        images.push(data);
    }
    let uv0 = points(anchor_uv, "anchor_uv")?;
    let g = points(guess, "guess")?;
    let idx = index_array(anchor_of, "anchor_of", Some(uv0.len()), images.len())?;
    let params = RefineParams { win, margin, max_iter, eps, min_eig };
    let hs: Option<Vec<[f64; 9]>> = match homographies {
        None => None,
        Some(obj) => {
            // Shape and finiteness here; one per anchor image is the core's check.
            let rows = float_rows(obj, "homographies", &[3, 3], false)?;
            Some(rows.data.chunks_exact(9).map(|c| std::array::from_fn(|k| c[k])).collect())
        }
    };
    let out = py
        .detach(|| {
            let current = GrayImage::new(&cur, w, h, "current")?;
            let views = images
                .iter()
                .enumerate()
                .map(|(k, d)| GrayImage::new(d, w, h, &format!("anchors[{k}]")))
                .collect::<crate::error::Result<Vec<_>>>()?;
            refine_tracks(&views, &current, &idx, &uv0, &g, neighbours, hs.as_deref(), &params)
        })
        .map_err(to_py_err)?;
    let ok: Vec<bool> = out.iter().map(|o| o.is_some()).collect();
    let uv: Vec<f64> = out.iter().zip(&g).flat_map(|(o, g)| o.map_or(*g, |r| r.uv)).collect();
    let zncc: Vec<f64> = out.iter().map(|o| o.map_or(f64::NAN, |r| r.zncc as f64)).collect();
    let residual: Vec<f64> = out.iter().map(|o| o.map_or(f64::NAN, |r| r.residual as f64)).collect();
    Ok((to_numpy(py, uv, vec![g.len(), 2])?, to_numpy_bool(py, ok), to_numpy(py, zncc, vec![g.len()])?, to_numpy(py, residual, vec![g.len()])?))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(_klt_refine_affine, m)?)
}
