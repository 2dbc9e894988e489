//! The one error type of this crate: every failure says which file, tensor, shape or value.

use std::path::PathBuf;

/// Everything that can go wrong in vs-dynamics.
#[derive(Debug, thiserror::Error)]
pub enum DynamicsError {
    /// Input data with the wrong size or shape (what, expected, found).
    #[error("{what}: expected {expected}, found {found}")]
    Shape {
        what: String,
        expected: String,
        found: String,
    },
    /// An input value that cannot be used (NaN, negative size, ...).
    #[error("invalid {what}: {why}")]
    Invalid { what: String, why: String },
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The file is not a readable safetensors file (truncated, corrupt header, bad offsets).
    #[error("{path}: not a valid safetensors file (truncated or corrupt?): {source}")]
    Corrupt {
        path: PathBuf,
        #[source]
        source: safetensors::SafeTensorError,
    },
    /// Writing a safetensors file failed.
    #[error("{path}: cannot write safetensors file: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: safetensors::SafeTensorError,
    },
    /// A tensor the format requires is absent.
    #[error("{path}: missing tensor `{tensor}`")]
    MissingTensor { path: PathBuf, tensor: String },
    /// A tensor has the wrong shape.
    #[error("{path}: tensor `{tensor}` has shape {found:?}, expected {expected:?}")]
    TensorShape {
        path: PathBuf,
        tensor: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    /// A tensor has the wrong element type.
    #[error("{path}: tensor `{tensor}` has dtype {found}, expected {expected}")]
    TensorDtype {
        path: PathBuf,
        tensor: String,
        expected: String,
        found: String,
    },
    /// The `__metadata__` header is missing a key or holds an unreadable value.
    #[error("{path}: bad header: {why}")]
    Header { path: PathBuf, why: String },
    /// The file was written by an incompatible format version.
    #[error(
        "{path}: format version {found} is not supported (this build reads version {supported})"
    )]
    Version {
        path: PathBuf,
        found: u32,
        supported: u32,
    },
    /// A tensor read from a file holds NaN or infinity.
    #[error("{path}: tensor `{tensor}` value #{index} is {value} (every value must be finite)")]
    NonFinite {
        path: PathBuf,
        tensor: String,
        index: usize,
        value: f32,
    },
    /// A servo parameter vector that cannot be used.
    #[error(transparent)]
    Theta(#[from] crate::servo::ThetaError),
    /// A theta file that cannot be read (unparsable, or a value out of range).
    #[error("{path}: {source}")]
    ThetaFile {
        path: PathBuf,
        #[source]
        source: crate::servo::ThetaError,
    },
    /// The servo's normal equations cannot be formed or solved (lengths, NaN/inf).
    #[error(transparent)]
    Servo(#[from] crate::servo::ServoError),
    /// The work was cancelled through [`crate::cancel`] (e.g. Ctrl-C from Python).
    #[error("cancelled")]
    Cancelled,
}

/// Result alias of this crate.
pub type Result<T, E = DynamicsError> = std::result::Result<T, E>;

/// Shorthand for a [`DynamicsError::Shape`].
pub(crate) fn shape_err(
    what: impl Into<String>,
    expected: impl ToString,
    found: impl ToString,
) -> DynamicsError {
    DynamicsError::Shape {
        what: what.into(),
        expected: expected.to_string(),
        found: found.to_string(),
    }
}

/// Shorthand for a [`DynamicsError::Invalid`].
pub(crate) fn invalid(what: impl Into<String>, why: impl Into<String>) -> DynamicsError {
    DynamicsError::Invalid {
        what: what.into(),
        why: why.into(),
    }
}
