//! The one error type of the engine. Every failure on user-controlled input (a tracks file,
//! a weights file, an array handed in from Python) becomes one of these variants, naming the
//! place: the file and line, the tensor, the argument.

use std::path::PathBuf;

/// Result alias used across the crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An I/O failure, with the path it concerned.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    /// A malformed tracks file: `file:line: column: reason`.
    #[error("{file}:{line}: {column}: {reason}")]
    Csv {
        file: String,
        line: usize,
        column: String,
        reason: String,
    },

    /// The tracks as a whole cannot be used (empty file, too few frames, ...).
    #[error("{file}: {reason}")]
    Tracks { file: String, reason: String },

    /// A weights file that is not a readable safetensors file.
    #[error("weights {file}: {reason}")]
    WeightsFormat { file: String, reason: String },

    /// A missing or unusable `__metadata__` entry in a weights file.
    #[error("weights {file}: metadata `{key}`: {reason}")]
    Metadata {
        file: String,
        key: String,
        reason: String,
    },

    /// A tensor the model needs is absent from the weights.
    #[error("weights {file}: missing tensor `{name}`")]
    MissingTensor { file: String, name: String },

    /// The weights hold tensors the model does not use.
    #[error("weights {file}: unexpected tensor(s) {names:?}")]
    ExtraTensors { file: String, names: Vec<String> },

    /// A tensor or array of the wrong shape.
    #[error("{name}: expected shape {expected:?}, got {got:?}")]
    ShapeMismatch {
        name: String,
        expected: Vec<usize>,
        got: Vec<usize>,
    },

    /// A tensor of the wrong dtype.
    #[error("{name}: expected dtype {expected}, got {got}")]
    DtypeMismatch {
        name: String,
        expected: String,
        got: String,
    },

    /// A value that is NaN, infinite, or otherwise out of its domain.
    #[error("{name}: {reason}")]
    InvalidValue { name: String, reason: String },

    /// A configuration the engine does not support.
    #[error("config: {0}")]
    Config(String),
}

impl Error {
    /// Shorthand for [`Error::InvalidValue`].
    pub fn invalid(name: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::InvalidValue {
            name: name.into(),
            reason: reason.into(),
        }
    }

    /// Shorthand for [`Error::ShapeMismatch`].
    pub fn shape(name: impl Into<String>, expected: &[usize], got: &[usize]) -> Self {
        Error::ShapeMismatch {
            name: name.into(),
            expected: expected.to_vec(),
            got: got.to_vec(),
        }
    }
}
