//! What the subcommands share: the failure type and its exit code, weights loading, the
//! default data folder, the thread pool, atomic output.

use std::io::Write;
use std::path::{Path, PathBuf};

use visionnet_core::model::VisionNet;

/// The built-in weights (see `--help`).
pub const BUILTIN_WEIGHTS: &[u8] = include_bytes!("../../../weights/visionnet-compact.safetensors");
pub const BUILTIN_NAME: &str = "<built-in visionnet-compact>";

/// An error with the exit code it maps to: 2 for bad input or usage, 1 otherwise.
pub struct Failure {
    pub error: anyhow::Error,
    pub code: u8,
}

impl Failure {
    pub fn input(error: impl Into<anyhow::Error>) -> Self {
        Self {
            error: error.into(),
            code: 2,
        }
    }
}

impl From<anyhow::Error> for Failure {
    fn from(error: anyhow::Error) -> Self {
        Self { error, code: 1 }
    }
}

/// Marks an error as bad input (exit code 2).
pub trait InputContext<T> {
    fn bad_input(self) -> Result<T, Failure>;
}

impl<T, E: Into<anyhow::Error>> InputContext<T> for Result<T, E> {
    fn bad_input(self) -> Result<T, Failure> {
        self.map_err(Failure::input)
    }
}

/// Loads the given weights file, or the built-in weights.
pub fn load_model(path: Option<&Path>) -> Result<VisionNet, Failure> {
    match path {
        Some(p) => VisionNet::from_file(p).bad_input(),
        None => VisionNet::from_bytes(BUILTIN_WEIGHTS, BUILTIN_NAME)
            .map_err(|e| Failure::from(anyhow::Error::new(e).context("built-in weights"))),
    }
}

/// The default data folder: `$VISIONNET_DATA`, else `../shared/data/eth_ucy` from the current
/// directory or any of its ancestors, else from the executable's folders upwards.
pub fn default_data_dir() -> Option<PathBuf> {
    if let Some(dir) = std::env::var_os("VISIONNET_DATA") {
        return Some(PathBuf::from(dir));
    }
    let rel = Path::new("shared").join("data").join("eth_ucy");
    let mut starts = Vec::new();
    if let Ok(cwd) = std::env::current_dir() {
        starts.push(cwd);
    }
    if let Ok(exe) = std::env::current_exe() {
        starts.push(exe);
    }
    for start in starts {
        for dir in start.ancestors() {
            for candidate in [dir.join(&rel), dir.join("..").join(&rel)] {
                if candidate.is_dir() {
                    return Some(candidate);
                }
            }
        }
    }
    None
}

/// Writes `bytes` to `path` through a temporary file in the same folder, then renames it,
/// so that a reader never sees a half-written file and a failure leaves `path` as it was
/// (the temporary file is removed).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    use anyhow::Context;
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = path
        .file_name()
        .with_context(|| format!("{}: not a file name", path.display()))?;
    let tmp = dir.join(format!(
        ".{}.tmp{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let result = (|| -> anyhow::Result<()> {
        let mut file = std::fs::File::create(&tmp)
            .with_context(|| format!("{}: cannot create", tmp.display()))?;
        // A replaced file keeps its permissions.
        if let Ok(meta) = std::fs::metadata(path) {
            let _ = file.set_permissions(meta.permissions());
        }
        file.write_all(bytes)
            .and_then(|()| file.sync_all())
            .with_context(|| format!("{}: cannot write", tmp.display()))?;
        std::fs::rename(&tmp, path)
            .with_context(|| format!("{}: cannot rename into place", path.display()))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}
