//! Rust errors -> Python exceptions, panics caught at the boundary, long work that releases the
//! GIL and stops on Ctrl-C.
//!
//! The exception classes live in `vservo/errors.py` (they need multiple inheritance, e.g.
//! `InvalidInputError(VservoError, ValueError)`); this module only picks the class.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use pyo3::exceptions::{PyException, PyKeyboardInterrupt};
use pyo3::prelude::*;
use pyo3::types::PyType;
use vs_baselines::BaselineError;
use vs_dynamics::cancel::{self, CancelToken};
use vs_dynamics::DynamicsError;
use vs_fqi::FqiError;
use vs_protocol::ProtocolError;
use vs_sim::episodes::{EpisodeError, RunError};
use vs_sim::task::TaskError;

/// Which Python exception class an error becomes (all in `vservo.errors`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// Bad shapes, values, dtypes, parameters: `InvalidInputError(VservoError, ValueError)`.
    Value,
    /// A file that does not exist: `VservoFileNotFoundError(VservoError, FileNotFoundError)`.
    NotFound,
    /// A file that exists but is not what it claims (truncated, corrupt, wrong format):
    /// `FileFormatError(VservoError, ValueError)`.
    Format,
    /// Other I/O: `VservoIOError(VservoError, OSError)`.
    Io,
    /// Everything else (simulator, renderer, solver): `VservoError`.
    Other,
    /// Cancelled by Ctrl-C: `KeyboardInterrupt`.
    Interrupted,
}

impl Kind {
    fn class_name(self) -> &'static str {
        match self {
            Kind::Value => "InvalidInputError",
            Kind::NotFound => "VservoFileNotFoundError",
            Kind::Format => "FileFormatError",
            Kind::Io => "VservoIOError",
            Kind::Other | Kind::Interrupted => "VservoError",
        }
    }
}

/// The Python exception of `kind` with `message`.
pub fn py_err(kind: Kind, message: impl Into<String>) -> PyErr {
    let message = message.into();
    if kind == Kind::Interrupted {
        return PyKeyboardInterrupt::new_err(message);
    }
    Python::attach(|py| {
        let class = py
            .import("vservo.errors")
            .and_then(|m| m.getattr(kind.class_name()))
            .and_then(|c| c.cast_into::<PyType>().map_err(PyErr::from));
        match class {
            Ok(c) => PyErr::from_type(c, message),
            // vservo.errors missing means a broken install: still raise, never panic.
            Err(_) => PyException::new_err(message),
        }
    })
}

/// A value-kind error (bad argument).
pub fn value_err(message: impl Into<String>) -> PyErr {
    py_err(Kind::Value, message)
}

fn io_kind(e: &std::io::Error) -> Kind {
    if e.kind() == std::io::ErrorKind::NotFound {
        Kind::NotFound
    } else {
        Kind::Io
    }
}

fn dynamics_kind(e: &DynamicsError) -> Kind {
    match e {
        DynamicsError::Shape { .. }
        | DynamicsError::Invalid { .. }
        | DynamicsError::InvalidParam { .. }
        | DynamicsError::Theta(_)
        | DynamicsError::Servo(_) => Kind::Value,
        DynamicsError::Io { source, .. } => io_kind(source),
        DynamicsError::Cancelled => Kind::Interrupted,
        DynamicsError::Write { .. } => Kind::Io,
        _ => Kind::Format,
    }
}

fn protocol_kind(e: &ProtocolError) -> Kind {
    match e {
        ProtocolError::Input(_) | ProtocolError::UnknownCarSet(_) => Kind::Value,
    }
}

fn fqi_kind(e: &FqiError) -> Kind {
    match e {
        FqiError::Input(_) | FqiError::Theta(_) => Kind::Value,
        FqiError::Protocol(p) => protocol_kind(p),
        FqiError::Cancelled => Kind::Interrupted,
        _ => Kind::Other,
    }
}

fn baseline_kind(e: &BaselineError) -> Kind {
    match e {
        BaselineError::Input(_) => Kind::Value,
        BaselineError::Protocol(p) => protocol_kind(p),
        BaselineError::Cancelled => Kind::Interrupted,
        BaselineError::Simulator(_) => Kind::Other,
    }
}

fn task_kind(e: &TaskError) -> Kind {
    match e {
        TaskError::NonFiniteAction { .. }
        | TaskError::ActionLength { .. }
        | TaskError::InvalidParam { .. }
        | TaskError::BatchSize { .. }
        | TaskError::BadCarModel(_)
        | TaskError::EpisodeDone { .. }
        | TaskError::NotReset => Kind::Value,
        _ => Kind::Other,
    }
}

/// Anything the bindings call returns one of these errors (or wraps them in anyhow).
pub enum AnyError {
    Dynamics(DynamicsError),
    Fqi(FqiError),
    Protocol(ProtocolError),
    Baseline(BaselineError),
    Task(TaskError),
    Features(vs_features::FeatureError),
    Anyhow(anyhow::Error),
    Py(PyErr),
    Theta(vs_dynamics::ThetaError),
    Episode(EpisodeError),
}

impl<E: Into<AnyError>> From<RunError<E>> for AnyError {
    fn from(e: RunError<E>) -> Self {
        match e {
            RunError::Episode(EpisodeError::Task(t)) => AnyError::Task(t),
            RunError::Episode(e) => AnyError::Episode(e),
            RunError::Agent(e) => e.into(),
        }
    }
}

macro_rules! from_err {
    ($t:ty, $v:ident) => {
        impl From<$t> for AnyError {
            fn from(e: $t) -> Self {
                AnyError::$v(e)
            }
        }
    };
}
from_err!(DynamicsError, Dynamics);
from_err!(FqiError, Fqi);
from_err!(ProtocolError, Protocol);
from_err!(BaselineError, Baseline);
from_err!(TaskError, Task);
from_err!(vs_features::FeatureError, Features);
from_err!(anyhow::Error, Anyhow);
from_err!(PyErr, Py);
from_err!(vs_dynamics::ThetaError, Theta);
from_err!(EpisodeError, Episode);

fn anyhow_kind(e: &anyhow::Error) -> Kind {
    for cause in e.chain() {
        if let Some(d) = cause.downcast_ref::<DynamicsError>() {
            return dynamics_kind(d);
        }
        if let Some(f) = cause.downcast_ref::<FqiError>() {
            return fqi_kind(f);
        }
        if let Some(p) = cause.downcast_ref::<ProtocolError>() {
            return protocol_kind(p);
        }
        if let Some(b) = cause.downcast_ref::<BaselineError>() {
            return baseline_kind(b);
        }
        if let Some(t) = cause.downcast_ref::<TaskError>() {
            return task_kind(t);
        }
        if cause.downcast_ref::<vs_features::FeatureError>().is_some() {
            return Kind::Other;
        }
        if let Some(io) = cause.downcast_ref::<std::io::Error>() {
            return io_kind(io);
        }
        if cause
            .downcast_ref::<vs_experiment::validate::ConfigError>()
            .is_some()
        {
            return Kind::Value;
        }
        if cause.downcast_ref::<toml::de::Error>().is_some()
            || cause.downcast_ref::<serde_json::Error>().is_some()
        {
            return Kind::Value;
        }
    }
    Kind::Other
}

impl From<AnyError> for PyErr {
    fn from(e: AnyError) -> PyErr {
        match e {
            AnyError::Dynamics(e) => py_err(dynamics_kind(&e), e.to_string()),
            AnyError::Fqi(e) => py_err(fqi_kind(&e), e.to_string()),
            AnyError::Protocol(e) => py_err(protocol_kind(&e), e.to_string()),
            AnyError::Baseline(e) => py_err(baseline_kind(&e), e.to_string()),
            AnyError::Task(e) => py_err(task_kind(&e), e.to_string()),
            AnyError::Features(e) => py_err(
                match &e {
                    vs_features::FeatureError::Spec { .. }
                    | vs_features::FeatureError::ModelMismatch { .. } => Kind::Value,
                    _ => Kind::Other,
                },
                e.to_string(),
            ),
            AnyError::Anyhow(e) => py_err(anyhow_kind(&e), format!("{e:#}")),
            AnyError::Py(e) => e,
            AnyError::Theta(e) => py_err(Kind::Value, e.to_string()),
            AnyError::Episode(e) => py_err(
                match &e {
                    EpisodeError::Task(t) => task_kind(t),
                    EpisodeError::Cancelled => Kind::Interrupted,
                    EpisodeError::Actions { .. } => Kind::Value,
                    EpisodeError::Stalled { .. } => Kind::Other,
                },
                e.to_string(),
            ),
        }
    }
}

/// `Result<T, AnyError>` as a Python result.
pub trait IntoPy<T> {
    fn py(self) -> PyResult<T>;
}

impl<T, E: Into<AnyError>> IntoPy<T> for Result<T, E> {
    fn py(self) -> PyResult<T> {
        self.map_err(|e| PyErr::from(e.into()))
    }
}

fn panic_message(payload: Box<dyn std::any::Any + Send>) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "unknown panic".to_string()
    }
}

fn panic_err(payload: Box<dyn std::any::Any + Send>) -> PyErr {
    py_err(
        Kind::Other,
        format!(
            "internal error in vservo's Rust core (a panic, caught at the Python boundary; \
             please report it): {}",
            panic_message(payload)
        ),
    )
}

/// Run short Rust work with the GIL held; a panic becomes a `VservoError`.
pub fn guard<T>(f: impl FnOnce() -> PyResult<T>) -> PyResult<T> {
    catch_unwind(AssertUnwindSafe(f)).unwrap_or_else(|p| Err(panic_err(p)))
}

/// Errors raised by Python code that Rust called back (feature callables) during long work:
/// the first one is kept and re-raised as is at the boundary.
#[derive(Clone, Default)]
pub struct PyErrSlot(Arc<Mutex<Option<PyErr>>>);

impl PyErrSlot {
    /// Keep `e` unless an earlier error is already kept.
    pub fn keep(&self, e: PyErr) {
        if let Ok(mut g) = self.0.lock() {
            if g.is_none() {
                *g = Some(e);
            }
        }
    }

    fn take(&self) -> Option<PyErr> {
        self.0.lock().ok().and_then(|mut g| g.take())
    }
}

/// Run long Rust work `f` on a worker thread with the GIL released; poll for signals every
/// 100 ms, and on Ctrl-C cancel the work (it stops at its next step or iteration, see
/// `vs_dynamics::cancel`) and raise KeyboardInterrupt. Panics become `VservoError`; a Python
/// exception kept in `slot` by a callback wins over the Rust error it caused.
pub fn run_long<T, E>(
    py: Python<'_>,
    slot: &PyErrSlot,
    f: impl FnOnce() -> Result<T, E> + Send,
) -> PyResult<T>
where
    T: Send,
    E: Into<AnyError> + Send,
{
    let token = CancelToken::new();
    let (tx, rx) = mpsc::channel::<()>();
    // A Mutex makes the receiver shareable with the detached (GIL-free) closure below.
    let rx = Mutex::new(rx);
    let mut interrupt: Option<PyErr> = None;
    let outcome = std::thread::scope(|s| {
        let worker = s.spawn(|| {
            let r = catch_unwind(AssertUnwindSafe(|| cancel::scope(&token, f)));
            let _ = tx.send(());
            r
        });
        loop {
            let finished = py.detach(|| {
                let Ok(rx) = rx.lock() else { return true };
                match rx.recv_timeout(Duration::from_millis(100)) {
                    Ok(()) | Err(mpsc::RecvTimeoutError::Disconnected) => true,
                    Err(mpsc::RecvTimeoutError::Timeout) => false,
                }
            });
            if finished {
                break;
            }
            if interrupt.is_none() {
                if let Err(e) = py.check_signals() {
                    token.cancel();
                    interrupt = Some(e);
                }
            }
        }
        py.detach(|| worker.join())
    });
    if let Some(e) = interrupt {
        return Err(e);
    }
    let result = match outcome {
        Ok(Ok(r)) => r,
        Ok(Err(p)) | Err(p) => return Err(panic_err(p)),
    };
    match result {
        Ok(v) => Ok(v),
        Err(e) => Err(slot.take().unwrap_or_else(|| PyErr::from(e.into()))),
    }
}
