//! Binding of `keyframe.rs`: the keyframe policy and the sliding window of keyframe ids.

use super::validate::{float_rows, to_py_err};
use crate::keyframe::{self, Policy, Window};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

/// KeyframeWindow(capacity=10, parallax_px=30.0, max_skipped=3, min_tracked_ratio=0.0)
///
/// The keyframe policy (parallax > parallax_px, or none of the last max_skipped frames is a
/// keyframe, or optionally tracked fraction < min_tracked_ratio) and the window of the
/// newest `capacity` keyframe ids, plus the history of every keyframe.
#[pyclass(name = "KeyframeWindow", module = "mambavo._core")]
struct PyKeyframeWindow {
    inner: Window,
}

#[pymethods]
impl PyKeyframeWindow {
    #[new]
    #[pyo3(signature = (capacity=10, parallax_px=30.0, max_skipped=3, min_tracked_ratio=0.0))]
    fn new(capacity: usize, parallax_px: f64, max_skipped: usize, min_tracked_ratio: f64) -> PyResult<Self> {
        let policy = Policy { parallax_px, max_skipped, min_tracked_ratio };
        Ok(PyKeyframeWindow { inner: Window::new(capacity, policy).map_err(to_py_err)? })
    }

    /// decide(parallax_px, tracked_ratio=1.0) -> (is_keyframe, reason); records nothing.
    /// parallax_px may be NaN (unknown).
    #[pyo3(signature = (parallax_px, tracked_ratio=1.0))]
    fn decide(&self, parallax_px: f64, tracked_ratio: f64) -> (bool, &'static str) {
        let d = self.inner.decide(parallax_px, tracked_ratio);
        (d.is_keyframe, d.reason.as_str())
    }

    /// push(frame, is_keyframe) -> evicted keyframe id or None. Frame ids must increase.
    fn push(&mut self, frame: u64, is_keyframe: bool) -> PyResult<Option<u64>> {
        self.inner.push(frame, is_keyframe).map_err(to_py_err)
    }

    /// step(frame, parallax_px, tracked_ratio=1.0) -> (is_keyframe, reason, evicted).
    #[pyo3(signature = (frame, parallax_px, tracked_ratio=1.0))]
    fn step(&mut self, frame: u64, parallax_px: f64, tracked_ratio: f64) -> PyResult<(bool, &'static str, Option<u64>)> {
        let s = self.inner.step(frame, parallax_px, tracked_ratio).map_err(to_py_err)?;
        Ok((s.decision.is_keyframe, s.decision.reason.as_str(), s.evicted))
    }

    /// remove(frame) -> whether the keyframe was in the window (it stays in the history).
    fn remove(&mut self, frame: u64) -> bool {
        self.inner.remove(frame)
    }

    /// Empties the window (re-initialisation); the history is kept.
    fn reset(&mut self) {
        self.inner.reset()
    }

    /// slot(frame) -> position in the window (0 = oldest) or None.
    fn slot(&self, frame: u64) -> Option<usize> {
        self.inner.slot(frame)
    }

    #[getter]
    fn keyframes(&self) -> Vec<u64> {
        self.inner.keyframes()
    }

    #[getter]
    fn history(&self) -> Vec<u64> {
        self.inner.history().to_vec()
    }

    #[getter]
    fn reference(&self) -> Option<u64> {
        self.inner.reference()
    }

    #[getter]
    fn skipped(&self) -> usize {
        self.inner.skipped()
    }

    #[getter]
    fn capacity(&self) -> usize {
        self.inner.capacity()
    }

    fn __len__(&self) -> usize {
        self.inner.len()
    }

    fn __repr__(&self) -> String {
        let p = self.inner.policy();
        format!(
            "KeyframeWindow(capacity={}, parallax_px={}, max_skipped={}, min_tracked_ratio={}, keyframes={:?})",
            self.inner.capacity(),
            p.parallax_px,
            p.max_skipped,
            p.min_tracked_ratio,
            self.inner.keyframes()
        )
    }
}

/// median_parallax(pixels_a, pixels_b) -> float: median of ‖b_i − a_i‖ over (N, 2) arrays.
#[pyfunction]
fn median_parallax(pixels_a: &Bound<'_, PyAny>, pixels_b: &Bound<'_, PyAny>) -> PyResult<f64> {
    let a = float_rows(pixels_a, "pixels_a", &[2], false)?;
    let b = float_rows(pixels_b, "pixels_b", &[2], false)?;
    if a.n != b.n {
        return Err(PyValueError::new_err(format!(
            "pixels_a and pixels_b must have the same number of rows, got {} and {}",
            a.n, b.n
        )));
    }
    let m = keyframe::median_parallax(&a.data, &b.data).map_err(to_py_err)?;
    Ok(m.unwrap_or(f64::NAN))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyKeyframeWindow>()?;
    m.add_function(wrap_pyfunction!(median_parallax, m)?)
}
