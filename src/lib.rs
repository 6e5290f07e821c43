//! Test-and-bench package of the VisionNet workspace: the integration tests under `tests/`,
//! the criterion benches under `benches/` and the harness's timing program under
//! `examples/` link against `visionnet_core` (a dependency of this package); the library
//! itself is empty.
