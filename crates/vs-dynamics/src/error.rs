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
    /// A parameter out of its valid range (e.g. a [`crate::train::TrainParams`] field).
    #[error("invalid parameter {name} = {value}: valid {valid}")]
    InvalidParam {
        /// The field's name (e.g. `batch_size`).
        name: &'static str,
        /// The value found, as text.
        value: String,
        /// The valid range, or the rule the value breaks.
        valid: String,
    },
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
    Theta(#[from] ThetaError),
    /// A theta file that cannot be read (unparsable, or a value out of range).
    #[error("{path}: {source}")]
    ThetaFile {
        path: PathBuf,
        #[source]
        source: ThetaError,
    },
    /// The servo's normal equations cannot be formed or solved (lengths, NaN/inf).
    #[error(transparent)]
    Servo(#[from] ServoError),
    /// The work was cancelled through [`crate::cancel`] (e.g. Ctrl-C from Python).
    #[error("cancelled")]
    Cancelled,
}

/// Why the servo's normal equations could not give an action (re-exported by
/// [`crate::servo`]).
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum ServoError {
    /// Inputs whose lengths disagree.
    #[error("servo: {what} has length {found}, expected {expected}")]
    Length {
        what: &'static str,
        expected: usize,
        found: usize,
    },
    /// The normal equations hold NaN or infinity.
    #[error(
        "servo: normal equations {what}[{index}] = {value}: the model, the features or theta \
         hold NaN or infinity"
    )]
    NonFinite {
        what: &'static str,
        index: usize,
        value: f64,
    },
    /// A spatial window that cannot weigh a feature map.
    #[error("servo window: {what} = {value}: valid {valid}")]
    Window {
        what: &'static str,
        value: f64,
        valid: &'static str,
    },
    /// A feedforward of the prediction residual that cannot be used.
    #[error("servo feedforward: {what} = {value}: valid {valid}")]
    Feedforward {
        what: &'static str,
        value: f64,
        valid: &'static str,
    },
    /// A servo spec ([`crate::ServoSpec`]) that cannot be read: an unknown key, a value of
    /// the wrong form, or an unknown box mode.
    #[error("servo spec: {0}")]
    Spec(String),
}

/// A theta that cannot be used (re-exported by [`crate::servo`]).
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ThetaError {
    #[error("theta has {found} weights, expected {expected_at_least}")]
    Length {
        expected_at_least: usize,
        found: usize,
    },
    #[error("theta[{index}] = {value}: every entry must be finite and >= 0")]
    Value { index: usize, value: f64 },
    /// Theta text that is not the JSON of a theta.
    #[error("theta is not valid JSON of {{\"w\": [...], \"lambda\": [4 values]}}: {0}")]
    Parse(String),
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
