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

/// Everything that can go wrong in the protocol; each variant says where and why.
#[derive(Debug, thiserror::Error)]
pub enum ProtocolError {
    /// A request outside the protocol's ranges (too many episodes, an iteration past its room).
    #[error("invalid parameter `{name}` = {value}: {reason}")]
    InvalidParam {
        name: &'static str,
        value: String,
        reason: &'static str,
    },
    /// Statistics of no episodes.
    #[error("empty input: {0}")]
    Empty(&'static str),
    /// A NaN or infinite trajectory cost.
    #[error("non-finite value in {what} at index {index}: {value}")]
    NonFinite {
        what: &'static str,
        index: usize,
        value: f64,
    },
    /// A car-set name that is not one of [`CarSet::ALL`]'s.
    #[error("unknown car set {0:?} (valid: {valid})", valid = CarSet::valid_names())]
    UnknownCarSet(String),
}
