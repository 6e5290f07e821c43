//! Where the ETH/UCY folds are: the project ships them in `data/eth_ucy/` (see its README).

use std::path::{Path, PathBuf};

/// The project's copy of the folds, where this crate was built from a checkout.
pub const PROJECT_DATA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../data/eth_ucy");

/// The default data folder: `$VISIONNET_DATA` when set; else `data/eth_ucy` in the current
/// directory or one of its ancestors (a checkout of the project); else the copy of the
/// checkout this crate was built from. `None` when none of them exists.
pub fn default_data_dir() -> Option<PathBuf> {
    if let Some(dir) = std::env::var_os("VISIONNET_DATA") {
        return Some(PathBuf::from(dir));
    }
    let rel = Path::new("data").join("eth_ucy");
    if let Ok(cwd) = std::env::current_dir() {
        if let Some(dir) = cwd.ancestors().map(|d| d.join(&rel)).find(|d| d.is_dir()) {
            return Some(dir);
        }
    }
    let built = Path::new(PROJECT_DATA);
    built
        .is_dir()
        .then(|| built.canonicalize().unwrap_or_else(|_| built.to_path_buf()))
}
