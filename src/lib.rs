//! Test-and-bench package of the VisionNet workspace: the integration tests under `tests/`
//! and the criterion benches under `benches/` link against the engine through this re-export.
pub use visionnet_core::*;
