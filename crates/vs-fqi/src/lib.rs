//! vs-fqi: the learning algorithms: fitted Q-iteration and CEM (SPEC sections 5-6), judged
//! by the evaluation protocol of vs-protocol (SPEC 7).
//!
//! The algorithms here are generic over a [`rollout::RolloutSource`]: anything that can run a
//! servo policy from a list of seeded episodes and report per-step costs and, when asked, the
//! transitions FQI learns from. They know no simulator, renderer or ONNX runtime: the adapter
//! that drives real simulator rollouts is `vs_experiment::sim_source`, and
//! [`rollout::SyntheticSource`] is a small, exactly known toy world for tests and benchmarks.
//!
//! * [`fqi`]: fitted Q-iteration for the servo weights theta (SPEC 5, the paper's Algorithm 1).
//! * [`qp`]: the two FQI solves: the closed-form alpha/b step and the theta/b QP (clarabel).
//! * [`cem`]: the cross-entropy method baseline (SPEC 6).
//! * [`imitate`]: a privileged teacher distilled into theta by inverse optimal control, DAgger.
//! * [`search`]: the action weights lambda by a coordinate search in log space, on a budget.
//! * [`rollout`]: the rollout seam, the servo's [`rollout::evaluate`] on a list of episodes.
//!
//! Episodes, seeds, mean ± standard error and the progress switch are vs-protocol's
//! (`vs_protocol::{Episode, Seeds, EvalStats, Progress}`); this crate re-exports none of them.

pub mod baseline;
pub mod cem;
pub mod diagnose;
pub mod fqi;
pub mod imitate;
mod learner;
pub mod params;
pub mod qp;
pub mod rollout;
pub mod samples;
pub mod search;

use vs_dynamics::servo::ThetaError;
use vs_protocol::{FromInput, InputError, ProtocolError};

/// Everything that can go wrong in vs-fqi's algorithms; each variant says where and why.
#[derive(Debug, thiserror::Error)]
pub enum FqiError {
    /// Bad input: a parameter out of its range, mismatched sizes, an empty collection, a NaN
    /// or infinity in input data.
    #[error(transparent)]
    Input(#[from] InputError),
    /// theta has the wrong length or a negative / non-finite entry.
    #[error("invalid theta: {0}")]
    Theta(#[from] ThetaError),
    /// The servo could not act: mismatched lengths, or NaN / infinity in its system (a corrupt
    /// model, features or theta; never silently replaced by u = 0).
    #[error("{0}")]
    Servo(#[from] vs_dynamics::servo::ServoError),
    /// clarabel rejected the problem data or settings.
    #[error("QP setup failed ({context}): {message}")]
    QpSetup {
        context: &'static str,
        message: String,
    },
    /// clarabel ran but did not reach a solution.
    #[error("QP solve failed ({context}): status {status:?} after {iterations} iterations")]
    QpFailed {
        context: &'static str,
        status: qp::QpStatus,
        iterations: u32,
    },
    /// The evaluation protocol refused a request (a seed range overrun, statistics of no
    /// episodes or of a non-finite cost); its message as is.
    #[error(transparent)]
    Protocol(#[from] ProtocolError),
    /// The rollout source failed (simulator, renderer, features...).
    #[error("rollout source failed: {0}")]
    Source(String),
    /// The work was cancelled through `vs_dynamics::cancel` (e.g. Ctrl-C from Python).
    #[error("cancelled")]
    Cancelled,
    /// A checkpoint could not be written, or does not fit the run it should resume.
    #[error("checkpoint: {0}")]
    Checkpoint(String),
}

/// Receives an algorithm's state after each of its iterations (e.g. to write it to disk).
pub type SaveState<'a, C> = dyn FnMut(&C) -> Result<(), FqiError> + 'a;

/// Resuming an iterative algorithm ([`fqi::Fqi`], [`cem::Cem`]): the state to continue from
/// (what the hook received after the last completed iteration), and the hook. A resumed run
/// returns bitwise what an uninterrupted one would.
pub struct Checkpoints<'a, C> {
    pub resume: Option<C>,
    pub save: Option<&'a mut SaveState<'a, C>>,
}

impl<C> Checkpoints<'_, C> {
    /// Start from scratch, save nothing.
    pub fn none() -> Self {
        Self {
            resume: None,
            save: None,
        }
    }

    pub(crate) fn save(&mut self, state: &C) -> Result<(), FqiError> {
        match self.save.as_mut() {
            Some(f) => f(state),
            None => Ok(()),
        }
    }
}

impl<C: serde::Serialize> Checkpoints<'_, C> {
    /// Run `run` from scratch with a hook that keeps every checkpoint as JSON (as the
    /// pipeline stores them; the stream positions are u128s): `run`'s result and the
    /// checkpoints, in order.
    pub fn collect_json<R>(run: impl FnOnce(Checkpoints<'_, C>) -> R) -> (R, Vec<String>) {
        let mut saved = Vec::new();
        let mut save = |c: &C| {
            saved.push(serde_json::to_string(c).map_err(|e| FqiError::Checkpoint(e.to_string()))?);
            Ok(())
        };
        let r = run(Checkpoints {
            resume: None,
            save: Some(&mut save),
        });
        (r, saved)
    }
}

/// Check that every value is finite; `what` names the data in the error.
pub(crate) fn check_finite(what: &'static str, values: &[f64]) -> Result<(), FqiError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(FqiError::non_finite(what, index, values[index])),
        None => Ok(()),
    }
}
