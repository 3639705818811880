//! mambavo-core: the Rust half of mambavo.
//!
//! Pure-Rust modules hold the algorithms; `py` (feature `python`) holds the thin pyo3
//! bindings that maturin builds into `mambavo._core`.

pub mod ba;
pub mod bow;
pub mod camera;
pub mod error;
pub mod keyframe;
pub mod klt;
pub mod lie;
pub mod pnp;
pub mod posegraph;
pub mod rng;
pub mod sampling;
pub mod simd;
pub mod twoview;

#[cfg(feature = "python")]
mod py;

#[cfg(feature = "python")]
use pyo3::prelude::*;

#[cfg(feature = "python")]
#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    py::register(m)
}
