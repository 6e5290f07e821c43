//! The one mapping from [`visionnet_core::Error`] to Python exceptions: I/O failures become
//! `OSError` (with `errno` and `filename`, so a missing file is a `FileNotFoundError`), every
//! other error `ValueError`, with the engine's message that names the file, line or tensor.

use pyo3::exceptions::{PyOSError, PyValueError};
use pyo3::PyErr;
use visionnet_core::Error;

/// Converts an engine error into the Python exception it stands for.
pub fn to_py(error: Error) -> PyErr {
    match error {
        Error::Io { path, source } => {
            let filename = path.display().to_string();
            match source.raw_os_error() {
                Some(code) => {
                    let text = source.to_string();
                    let reason = match text.rfind(" (os error") {
                        Some(cut) => text[..cut].to_string(),
                        None => text,
                    };
                    PyOSError::new_err((code, reason, filename))
                }
                None => PyOSError::new_err(format!("{filename}: {source}")),
            }
        }
        other => PyValueError::new_err(other.to_string()),
    }
}

/// Shorthand: a `ValueError` with `message`.
pub fn value_error(message: impl Into<String>) -> PyErr {
    PyValueError::new_err(message.into())
}

/// `Result<T, visionnet_core::Error>` to `PyResult<T>`.
pub trait IntoPyResult<T> {
    fn py_err(self) -> pyo3::PyResult<T>;
}

impl<T> IntoPyResult<T> for visionnet_core::Result<T> {
    fn py_err(self) -> pyo3::PyResult<T> {
        self.map_err(to_py)
    }
}
