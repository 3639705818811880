//! Thin pyo3 bindings: validated numpy in, numpy out, the GIL released around the work.
//! No algorithm lives here.

mod ba;
mod bow;
mod geometric;
mod keyframe;
mod klt;
mod lie;
mod posegraph;
pub mod validate;

use pyo3::prelude::*;

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    lie::register(m)?;
    geometric::register(m)?;
    ba::register(m)?;
    posegraph::register(m)?;
    keyframe::register(m)?;
    klt::register(m)?;
    bow::register(m)?;
    Ok(())
}
