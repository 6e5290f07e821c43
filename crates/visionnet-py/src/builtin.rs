//! The weights compiled into the module (`weights/visionnet-compact.safetensors`, the
//! general model) and loading a model from a file or from them: the leaf every other module
//! may use.

use std::path::PathBuf;
use std::sync::OnceLock;

use pyo3::prelude::*;
use visionnet_core::model::VisionNet;
use visionnet_core::weights::WeightStore;
use visionnet_core::Config;

use crate::errors::value_error;

/// The `visionnet-compact` weights compiled into the module (`weights/` at the repo root).
pub static BUILTIN_WEIGHTS: &[u8] = include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../weights/visionnet-compact.safetensors"
));

/// Name of the built-in weights in messages.
pub const BUILTIN_NAME: &str = "<built-in visionnet-compact>";

/// The config of the built-in weights, read once.
pub fn builtin_config() -> PyResult<Config> {
    static CONFIG: OnceLock<Result<Config, String>> = OnceLock::new();
    CONFIG
        .get_or_init(|| {
            WeightStore::from_bytes(BUILTIN_WEIGHTS, BUILTIN_NAME)
                .map(|s| s.config().clone())
                .map_err(|e| e.to_string())
        })
        .clone()
        .map_err(value_error)
}

/// Loads weights from a file, or the built-in weights for `None`.
pub fn load_network(weights: Option<&PathBuf>) -> visionnet_core::Result<VisionNet> {
    match weights {
        Some(path) => VisionNet::from_file(path),
        None => VisionNet::from_bytes(BUILTIN_WEIGHTS, BUILTIN_NAME),
    }
}
