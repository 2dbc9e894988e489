//! vs-protocol: the evaluation protocol of SPEC section 7, what every method is judged by.
//!
//! * [`episode`]: an [`Episode`] is a seed and the [`CarSet`] it runs on (train or novel
//!   cars); the car-set names are spelled once, by [`CarSet::name`].
//! * [`seeds`]: the fixed, disjoint seed ranges ([`Seeds`]): validation, FQI training, CEM,
//!   test, data aggregation, TRPO's stream, and the exploration-noise streams.
//! * [`stats`]: mean ± standard error of trajectory cost ([`EvalStats`]).
//! * [`progress`]: the progress-bar switch ([`Progress`]) every long stage takes.
//!
//! The crate knows no simulator, servo or learning algorithm (it depends on serde, thiserror
//! and indicatif only), so both the learning algorithms (vs-fqi) and the classical baselines
//! (vs-baselines) sit on it without knowing each other. Running a policy over episodes is the
//! rollout sources' business: vs-fqi's `RolloutSource` and `rollout::evaluate` for the servo,
//! vs-baselines' `ClassicalRunner::evaluate` for IBVS/PBVS; both summarize with
//! [`EvalStats::from_costs`].

pub mod episode;
pub mod progress;
pub mod seeds;
pub mod stats;

pub use episode::{CarSet, Episode};
pub use progress::Progress;
pub use seeds::Seeds;
pub use stats::EvalStats;

/// Bad input, the same four cases in every crate that checks its arguments (the protocol,
/// vs-fqi's `FqiError`, vs-baselines' `BaselineError`); each of those errors holds it as its
/// `Input` variant, with these messages as they are.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InputError {
    /// A parameter is out of its valid range.
    #[error("invalid parameter `{name}` = {value}: {reason}")]
    InvalidParam {
        name: &'static str,
        value: String,
        reason: &'static str,
    },
    /// Two pieces of data that must agree in size do not.
    #[error("shape mismatch in {what}: expected {expected}, found {found}")]
    Shape {
        what: &'static str,
        expected: usize,
        found: usize,
    },
    /// A required collection is empty.
    #[error("empty input: {0}")]
    Empty(&'static str),
    /// A NaN or infinity in input data.
    #[error("non-finite value in {what} at index {index}: {value}")]
    NonFinite {
        what: &'static str,
        index: usize,
        value: f64,
    },
}

/// The constructors of bad input for every error that holds an [`InputError`] (the
/// protocol's, vs-fqi's, vs-baselines' and `InputError` itself): `FqiError::invalid(...)`
/// is `FqiError::Input(InputError::InvalidParam { ... })`.
pub trait FromInput: From<InputError> {
    /// An [`InputError::InvalidParam`]: `name` = `value` breaks the rule `reason`.
    fn invalid(name: &'static str, value: impl ToString, reason: &'static str) -> Self {
        InputError::InvalidParam {
            name,
            value: value.to_string(),
            reason,
        }
        .into()
    }

    /// An [`InputError::Shape`]: `what` has `found` entries where `expected` are needed.
    fn shape(what: &'static str, expected: usize, found: usize) -> Self {
        InputError::Shape {
            what,
            expected,
            found,
        }
        .into()
    }

    /// An [`InputError::Empty`]: `what` has no entries.
    fn empty(what: &'static str) -> Self {
        InputError::Empty(what).into()
    }

    /// An [`InputError::NonFinite`]: `value`, entry `index` of `what`, is NaN or infinite.
    fn non_finite(what: &'static str, index: usize, value: f64) -> Self {
        InputError::NonFinite { what, index, value }.into()
    }

    /// `Ok` when `value` is finite and >= 0, else [`FromInput::invalid`] with `reason`.
    fn check_nonnegative(name: &'static str, value: f64, reason: &'static str) -> Result<(), Self>
    where
        Self: Sized,
    {
        if value.is_finite() && value >= 0.0 {
            Ok(())
        } else {
            Err(Self::invalid(name, value, reason))
        }
    }
}

impl<E: From<InputError>> FromInput for E {}

/// Everything that can go wrong in the protocol; each variant says where and why.
#[derive(Debug, thiserror::Error)]
pub enum ProtocolError {
    /// A request outside the protocol's ranges (too many episodes, an iteration past its
    /// room), statistics of no episodes, or a NaN or infinite trajectory cost.
    #[error(transparent)]
    Input(#[from] InputError),
    /// A car-set name that is not one of [`CarSet::ALL`]'s.
    #[error("unknown car set {0:?} (valid: {valid})", valid = CarSet::valid_names())]
    UnknownCarSet(String),
}
