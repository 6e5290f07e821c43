//! Python bindings of the VisionNet engine: `import visionnet_py`.
//!
//! The native module `visionnet_py._native` holds [`model::Model`], [`data::Tracks`] and the
//! module functions; `python/visionnet_py/__init__.py` re-exports them with the stubs in
//! `__init__.pyi`. Each wrapper converts its arguments ([`convert`]), runs the engine with the
//! GIL released, and converts the result; engine errors become Python exceptions in one place
//! ([`errors::to_py`]). The modules depend one way: [`errors`] and [`builtin`] (the weights
//! compiled in) below [`convert`], [`scoring`] (what the methods and functions share) above
//! it, then [`model`], then [`functions`] and [`data`].

use pyo3::prelude::*;

/// mimalloc, keeping freed pages for the next forward pass (`visionnet_alloc`; docs/DESIGN.md,
/// *Batching and memory*).
#[global_allocator]
static GLOBAL: visionnet_alloc::Allocator = visionnet_alloc::Allocator;

pub mod builtin;
pub mod convert;
pub mod data;
pub mod errors;
pub mod functions;
pub mod model;
pub mod scoring;

/// The native half of `visionnet_py`.
#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<model::Model>()?;
    m.add_class::<data::Tracks>()?;
    m.add_function(wrap_pyfunction!(data::read_tracks, m)?)?;
    m.add_function(wrap_pyfunction!(data::windows, m)?)?;
    m.add_function(wrap_pyfunction!(functions::rasterize, m)?)?;
    m.add_function(wrap_pyfunction!(functions::decode, m)?)?;
    m.add_function(wrap_pyfunction!(functions::evaluate, m)?)?;
    m.add_function(wrap_pyfunction!(functions::ade_fde, m)?)?;
    m.add_function(wrap_pyfunction!(functions::keep_apart, m)?)?;
    m.add_function(wrap_pyfunction!(functions::collisions, m)?)?;
    Ok(())
}
