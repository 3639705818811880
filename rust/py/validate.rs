//! The one place that turns Python objects into validated Rust data and Rust results back
//! into numpy arrays. Every binding goes through it, so every binding gets the same checks:
//! type, dtype, shape, emptiness, C-contiguity and finiteness, each failure a `TypeError` or
//! `ValueError` that names the argument and says what was expected.

use crate::error::Error;
use numpy::ndarray::{ArrayD, IxDyn};
use numpy::{
    dtype, IntoPyArray, PyArrayDescrMethods, PyArrayDyn, PyArrayMethods, PyUntypedArray,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use rayon::prelude::*;

/// Batches at least this long are mapped in parallel.
const PARALLEL_ROWS: usize = 2048;

pub fn to_py_err(e: Error) -> PyErr {
    PyValueError::new_err(e.to_string())
}

fn shape_text(shape: &[usize]) -> String {
    let parts: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    if parts.len() == 1 {
        format!("({},)", parts[0])
    } else {
        format!("({})", parts.join(", "))
    }
}

fn expected_text(row_shape: &[usize], allow_single: bool) -> String {
    let mut batched = vec!["N".to_string()];
    batched.extend(row_shape.iter().map(|d| d.to_string()));
    let b = format!("({})", batched.join(", "));
    if allow_single {
        format!("{b} or {}", shape_text(row_shape))
    } else {
        b
    }
}

/// A validated float64 array copied out of Python: rows of `row_len` values.
///
/// The copy is deliberate: Python may write to a read-only view while Rust works with the
/// GIL released (rust-numpy #497).
#[derive(Clone, Debug)]
pub struct Rows {
    pub data: Vec<f64>,
    pub n: usize,
    pub row_len: usize,
    /// False when the input was a single row without the leading N dimension.
    pub batched: bool,
}

impl Rows {
    pub fn row(&self, i: usize) -> &[f64] {
        // Broadcasting: a single row serves every index.
        let i = if self.n == 1 { 0 } else { i };
        &self.data[i * self.row_len..(i + 1) * self.row_len]
    }
}

/// A validated float64 array borrowed from Python (read-only, with the GIL held): rows of
/// `row_len` values. Read it before releasing the GIL; `float_rows` copies it for that.
pub struct FloatView<'py> {
    view: numpy::PyReadonlyArrayDyn<'py, f64>,
    pub n: usize,
    pub row_len: usize,
    /// False when the input was a single row without the leading N dimension.
    pub batched: bool,
}

impl FloatView<'_> {
    pub fn as_slice(&self) -> &[f64] {
        // Contiguity was checked in `float_view`.
        self.view.as_slice().unwrap_or(&[])
    }
}

/// Validates a float64 array of shape `(N, *row_shape)` (or `row_shape` when
/// `allow_single`), non-empty, C-contiguous and finite, without copying it.
pub fn float_view<'py>(
    obj: &Bound<'py, PyAny>,
    name: &str,
    row_shape: &[usize],
    allow_single: bool,
) -> PyResult<FloatView<'py>> {
    let py = obj.py();
    let arr = obj.cast::<PyUntypedArray>().map_err(|_| {
        let ty = obj.get_type().name().map(|n| n.to_string()).unwrap_or_default();
        PyTypeError::new_err(format!("{name} must be a numpy.ndarray of float64, got {ty}"))
    })?;
    if !arr.dtype().is_equiv_to(&dtype::<f64>(py)) {
        return Err(PyTypeError::new_err(format!(
            "{name} must have dtype float64, got {}",
            arr.dtype()
        )));
    }
    let shape = arr.shape().to_vec();
    let (n, batched) = if shape.len() == row_shape.len() + 1 && shape[1..] == *row_shape {
        (shape[0], true)
    } else if allow_single && shape == row_shape {
        (1, false)
    } else {
        return Err(PyValueError::new_err(format!(
            "{name} must have shape {}, got {}",
            expected_text(row_shape, allow_single),
            shape_text(&shape)
        )));
    };
    if n == 0 || row_shape.contains(&0) {
        return Err(PyValueError::new_err(format!("{name} must not be empty")));
    }
    if !arr.is_c_contiguous() {
        return Err(PyValueError::new_err(format!(
            "{name} must be C-contiguous; pass numpy.ascontiguousarray({name})"
        )));
    }
    let view = arr.cast::<PyArrayDyn<f64>>()?.try_readonly()?;
    let data = view.as_slice().map_err(|e| PyValueError::new_err(format!("{name}: {e}")))?;
    let row_len: usize = row_shape.iter().product();
    // The branch-free check vectorises; the position is looked up only on failure.
    if !data.iter().fold(true, |ok, v| ok & v.is_finite()) {
        let bad = data.iter().position(|v| !v.is_finite()).unwrap_or(0);
        return Err(PyValueError::new_err(format!(
            "{name} must be finite; row {} contains NaN or inf",
            bad / row_len
        )));
    }
    Ok(FloatView { view, n, row_len, batched })
}

/// `float_view`, copied out of Python.
pub fn float_rows(
    obj: &Bound<'_, PyAny>,
    name: &str,
    row_shape: &[usize],
    allow_single: bool,
) -> PyResult<Rows> {
    let v = float_view(obj, name, row_shape, allow_single)?;
    Ok(Rows { data: v.as_slice().to_vec(), n: v.n, row_len: v.row_len, batched: v.batched })
}

/// Checks that every row holds a unit quaternion `[qx qy qz qw]` at `offset`.
pub fn check_unit_quaternions(rows: &Rows, name: &str, offset: usize) -> PyResult<()> {
    for i in 0..rows.n {
        let q = &rows.row(i)[offset..offset + 4];
        let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        if (norm - 1.0).abs() > 1e-6 {
            return Err(PyValueError::new_err(format!(
                "{name}: row {i} has a quaternion [qx qy qz qw] of norm {norm:.6}; \
                 expected a unit quaternion"
            )));
        }
    }
    Ok(())
}

/// Checks that the value at `offset` of every row is strictly positive.
pub fn check_positive(rows: &Rows, name: &str, offset: usize, what: &str) -> PyResult<()> {
    for i in 0..rows.n {
        let v = rows.row(i)[offset];
        if v <= 0.0 {
            return Err(PyValueError::new_err(format!(
                "{name}: row {i} has {what} {v}; expected > 0"
            )));
        }
    }
    Ok(())
}

/// The common row count of broadcast inputs (each has N rows or a single one).
pub fn broadcast_rows(inputs: &[(&Rows, &str)]) -> PyResult<(usize, bool)> {
    let n = inputs.iter().map(|(r, _)| r.n).max().unwrap_or(1);
    for (r, name) in inputs {
        if r.n != n && r.n != 1 {
            let names: Vec<&str> = inputs.iter().map(|(_, nm)| *nm).collect();
            return Err(PyValueError::new_err(format!(
                "{} must have matching lengths (or length 1); {name} has {} rows, expected {n}",
                names.join(", "),
                r.n
            )));
        }
    }
    Ok((n, inputs.iter().any(|(r, _)| r.batched)))
}

pub fn to_numpy<'py>(
    py: Python<'py>,
    data: Vec<f64>,
    shape: Vec<usize>,
) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
    let arr = ArrayD::from_shape_vec(IxDyn(&shape), data)
        .map_err(|e| PyValueError::new_err(format!("internal shape error: {e}")))?;
    Ok(arr.into_pyarray(py))
}

/// Computes `f(row_index, output_row)` for `n` rows of `width` values with the GIL
/// released, in parallel for long batches. The first error, by row, becomes a `ValueError`.
pub fn compute_rows<F>(py: Python<'_>, n: usize, width: usize, f: F) -> PyResult<Vec<f64>>
where
    F: Fn(usize, &mut [f64]) -> Result<(), Error> + Sync,
{
    let mut out = vec![0.0; n * width];
    let result: Result<(), Error> = py.detach(|| {
        if n >= PARALLEL_ROWS {
            out.par_chunks_mut(width).enumerate().try_for_each(|(i, o)| f(i, o))
        } else {
            out.chunks_mut(width).enumerate().try_for_each(|(i, o)| f(i, o))
        }
    });
    result.map_err(to_py_err)?;
    Ok(out)
}

fn batch_shape(n: usize, batched: bool, row: &[usize]) -> Vec<usize> {
    let mut shape = if batched { vec![n] } else { vec![] };
    shape.extend_from_slice(row);
    shape
}

/// Like `compute_rows`, returning an array of shape `(n, *out_row)` (or `out_row` when the
/// inputs were single rows).
pub fn map_rows<'py, F>(
    py: Python<'py>,
    n: usize,
    batched: bool,
    out_row: &[usize],
    f: F,
) -> PyResult<Bound<'py, PyArrayDyn<f64>>>
where
    F: Fn(usize, &mut [f64]) -> Result<(), Error> + Sync,
{
    let out = compute_rows(py, n, out_row.iter().product(), f)?;
    to_numpy(py, out, batch_shape(n, batched, out_row))
}

/// Splits packed rows into one array per part (each part has its own row shape).
pub fn split_rows<'py>(
    py: Python<'py>,
    packed: &[f64],
    n: usize,
    batched: bool,
    parts: &[&[usize]],
) -> PyResult<Vec<Bound<'py, PyArrayDyn<f64>>>> {
    let sizes: Vec<usize> = parts.iter().map(|p| p.iter().product()).collect();
    let width: usize = sizes.iter().sum();
    let mut offset = 0;
    let mut arrays = Vec::with_capacity(parts.len());
    for (part, size) in parts.iter().zip(&sizes) {
        let mut data = Vec::with_capacity(n * size);
        for row in packed.chunks(width) {
            data.extend_from_slice(&row[offset..offset + size]);
        }
        arrays.push(to_numpy(py, data, batch_shape(n, batched, part))?);
        offset += size;
    }
    Ok(arrays)
}

/// A validated int64 index array borrowed from Python (see `FloatView`).
pub struct IndexView<'py>(numpy::PyReadonlyArray1<'py, i64>);

impl IndexView<'_> {
    /// The indices, each checked to be in `[0, bound)`.
    pub fn as_slice(&self) -> &[i64] {
        self.0.as_slice().unwrap_or(&[])
    }
}

/// Validates a 1-D int64 array (of length `len` when given) of indices in `[0, bound)`,
/// without copying it.
pub fn index_view<'py>(
    obj: &Bound<'py, PyAny>,
    name: &str,
    len: Option<usize>,
    bound: usize,
) -> PyResult<IndexView<'py>> {
    let py = obj.py();
    let arr = obj.cast::<PyUntypedArray>().map_err(|_| {
        let ty = obj.get_type().name().map(|n| n.to_string()).unwrap_or_default();
        PyTypeError::new_err(format!("{name} must be a numpy.ndarray of int64, got {ty}"))
    })?;
    if !arr.dtype().is_equiv_to(&dtype::<i64>(py)) {
        return Err(PyTypeError::new_err(format!(
            "{name} must have dtype int64, got {}",
            arr.dtype()
        )));
    }
    let shape = arr.shape().to_vec();
    if shape.len() != 1 || len.is_some_and(|l| shape[0] != l) {
        let expected = len.map_or("(N,)".to_string(), |l| format!("({l},)"));
        return Err(PyValueError::new_err(format!(
            "{name} must have shape {expected}, got {}",
            shape_text(&shape)
        )));
    }
    if !arr.is_c_contiguous() {
        return Err(PyValueError::new_err(format!(
            "{name} must be C-contiguous; pass numpy.ascontiguousarray({name})"
        )));
    }
    let view = arr.cast::<numpy::PyArray1<i64>>()?.try_readonly()?;
    let data = view.as_slice().map_err(|e| PyValueError::new_err(format!("{name}: {e}")))?;
    // One branch-free pass (a per-entry `Result` while converting cost several times more on
    // the BA's 10⁴–10⁵ edges).
    if data.iter().fold(false, |bad, &v| bad | (v as u64 >= bound as u64)) {
        let i = data.iter().position(|&v| v as u64 >= bound as u64).unwrap_or(0);
        return Err(PyValueError::new_err(format!(
            "{name} must hold indices in [0, {bound}); entry {i} is {}",
            data[i]
        )));
    }
    Ok(IndexView(view))
}

/// `index_view`, converted to `usize`.
pub fn index_array(
    obj: &Bound<'_, PyAny>,
    name: &str,
    len: Option<usize>,
    bound: usize,
) -> PyResult<Vec<usize>> {
    Ok(index_view(obj, name, len, bound)?.as_slice().iter().map(|&v| v as usize).collect())
}

/// Validates a single row of `len` float64 values (shape `(len,)`, e.g. intrinsics or a
/// pose), with the checks of `float_rows`.
pub fn float_row(obj: &Bound<'_, PyAny>, name: &str, len: usize) -> PyResult<Vec<f64>> {
    let rows = float_rows(obj, name, &[len], true)?;
    if rows.batched {
        return Err(PyValueError::new_err(format!(
            "{name} must have shape ({len},), got ({}, {len})",
            rows.n
        )));
    }
    Ok(rows.data)
}

/// A boolean mask as a 1-D numpy array.
pub fn to_numpy_bool<'py>(py: Python<'py>, data: Vec<bool>) -> Bound<'py, numpy::PyArray1<bool>> {
    data.into_pyarray(py)
}

/// A C-contiguous uint8 array of any shape, copied out: its bytes and its shape.
fn u8_array(obj: &Bound<'_, PyAny>, name: &str, what: &str) -> PyResult<(Vec<u8>, Vec<usize>)> {
    let py = obj.py();
    let arr = obj.cast::<PyUntypedArray>().map_err(|_| {
        let ty = obj.get_type().name().map(|n| n.to_string()).unwrap_or_default();
        PyTypeError::new_err(format!("{name} must be a numpy.ndarray of uint8{what}, got {ty}"))
    })?;
    if !arr.dtype().is_equiv_to(&dtype::<u8>(py)) {
        return Err(PyTypeError::new_err(format!("{name} must have dtype uint8, got {}", arr.dtype())));
    }
    if !arr.is_c_contiguous() {
        return Err(PyValueError::new_err(format!(
            "{name} must be C-contiguous; pass numpy.ascontiguousarray({name})"
        )));
    }
    let shape = arr.shape().to_vec();
    let typed = arr.cast::<PyArrayDyn<u8>>()?;
    let view = typed.try_readonly()?;
    let data = view.as_slice().map_err(|e| PyValueError::new_err(format!("{name}: {e}")))?.to_vec();
    Ok((data, shape))
}

/// Validates a C-contiguous `(N, width)` uint8 array (N may be 0), e.g. ORB descriptors,
/// and copies its bytes out. Returns the bytes and N.
pub fn u8_rows(obj: &Bound<'_, PyAny>, name: &str, width: usize) -> PyResult<(Vec<u8>, usize)> {
    let (data, shape) = u8_array(obj, name, "")?;
    if shape.len() != 2 || shape[1] != width {
        return Err(PyValueError::new_err(format!(
            "{name} must have shape (N, {width}), got {}",
            shape_text(&shape)
        )));
    }
    Ok((data, shape[0]))
}

/// Validates a C-contiguous 2-D uint8 image (at least 2 x 2) and copies its bytes out.
/// Returns the bytes, the height and the width.
pub fn u8_image(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<(Vec<u8>, usize, usize)> {
    let (data, shape) = u8_array(obj, name, " (a grey image)")?;
    if shape.len() != 2 || shape[0] < 2 || shape[1] < 2 {
        return Err(PyValueError::new_err(format!(
            "{name} must be a grey image of shape (H, W) with H, W >= 2, got {}",
            shape_text(&shape)
        )));
    }
    Ok((data, shape[0], shape[1]))
}

/// Validates a C-contiguous 1-D array of element type `T` (it may be empty) and copies it
/// out; finiteness and ranges are the caller's to check.
pub fn vector_1d<T: numpy::Element + Copy>(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Vec<T>> {
    let py = obj.py();
    let want = dtype::<T>(py);
    let arr = obj.cast::<PyUntypedArray>().map_err(|_| {
        let ty = obj.get_type().name().map(|n| n.to_string()).unwrap_or_default();
        PyTypeError::new_err(format!("{name} must be a numpy.ndarray of {want}, got {ty}"))
    })?;
    if !arr.dtype().is_equiv_to(&want) {
        return Err(PyTypeError::new_err(format!("{name} must have dtype {want}, got {}", arr.dtype())));
    }
    let shape = arr.shape().to_vec();
    if shape.len() != 1 {
        return Err(PyValueError::new_err(format!("{name} must have shape (N,), got {}", shape_text(&shape))));
    }
    if !arr.is_c_contiguous() {
        return Err(PyValueError::new_err(format!(
            "{name} must be C-contiguous; pass numpy.ascontiguousarray({name})"
        )));
    }
    let typed = arr.cast::<numpy::PyArray1<T>>()?;
    let view = typed.try_readonly()?;
    Ok(view.as_slice().map_err(|e| PyValueError::new_err(format!("{name}: {e}")))?.to_vec())
}
