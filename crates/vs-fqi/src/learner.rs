//! The outer loop FQI and CEM share (SPEC sections 5-7).
//!
//! ```text
//! for i in 0..iterations (continuing after a resumed history):
//!     validate theta (noise-free, the fixed validation episodes), if the learner selects so
//!     learn from iteration i's own episodes          // Learner::iterate
//!     hand the state to the checkpoint hook
//! validate the final theta; the result is the record with the lowest score (the first of equals)
//! ```
//!
//! A [`Learner`] says what one iteration does (FQI: noisy rollouts and K FQI iterations;
//! CEM: score a population, refit the distribution) and what its records and checkpoints
//! hold; [`run`] is the loop around it, the same for both.

use vs_dynamics::servo::{BoxMode, Theta};
use vs_protocol::{Episode, EvalStats, FromInput};

use crate::rollout::{evaluate, PolicySpec, RolloutSource};
use crate::{Checkpoints, FqiError};

/// One iteration of the outer loop: where its rollouts come from, its index, its episodes,
/// and the validation of the theta it starts from (`None` when the learner does not validate).
pub(crate) struct Iteration<'a> {
    pub source: &'a mut dyn RolloutSource,
    pub index: usize,
    pub episodes: &'a [Episode],
    pub validation: Option<EvalStats>,
}

/// One iterative theta learner, driven by [`run`].
pub(crate) trait Learner {
    /// What one iteration (and the final validation) records.
    type Record;
    /// The state a resumed run continues from.
    type Checkpoint;
    /// How errors name the schedule: its episode lists, and the episodes of one list.
    const LISTS: &'static str;
    const EPISODES: &'static str;

    /// Iterations to run (the schedule may hold more lists).
    fn iterations(&self) -> usize;
    /// Episodes in each iteration's list.
    fn episodes_per_iteration(&self) -> usize;
    /// Whether theta is validated before every iteration and after the last.
    fn validates(&self) -> bool;
    /// How the servo's action meets the box.
    fn mode(&self) -> BoxMode;
    /// The policy that acts with `theta`: the servo.
    fn policy(&self, theta: Theta) -> PolicySpec {
        PolicySpec::Servo {
            theta,
            mode: self.mode(),
        }
    }
    /// The theta the next iteration starts from (and the final one, after the last).
    fn theta(&self) -> Result<Theta, FqiError>;
    /// Iteration `it.index` on its episodes, from [`Learner::theta`].
    fn iterate(&mut self, it: Iteration<'_>) -> Result<Self::Record, FqiError>;
    /// The state after the iterations of `history`.
    fn checkpoint(&self, history: &[Self::Record]) -> Self::Checkpoint;
    /// The record of the final theta (validated as `validation`).
    fn last(&mut self, validation: Option<EvalStats>) -> Result<Self::Record, FqiError>;
    /// What the selection compares (lower is better).
    fn score(record: &Self::Record) -> f64;
}

/// Error unless `lists` holds at least [`Learner::iterations`] lists of
/// [`Learner::episodes_per_iteration`] episodes each.
pub(crate) fn check_schedule<L: Learner>(
    learner: &L,
    lists: &[Vec<Episode>],
) -> Result<(), FqiError> {
    let n = learner.iterations();
    if lists.len() < n {
        return Err(FqiError::shape(L::LISTS, n, lists.len()));
    }
    let per = learner.episodes_per_iteration();
    if let Some(bad) = lists[..n].iter().find(|e| e.len() != per) {
        return Err(FqiError::shape(L::EPISODES, per, bad.len()));
    }
    Ok(())
}

/// The index of the lowest score (the first of equals; 0 for an empty history).
pub(crate) fn best<R>(history: &[R], score: impl Fn(&R) -> f64) -> usize {
    history
        .iter()
        .enumerate()
        .min_by(|a, b| score(a.1).total_cmp(&score(b.1)))
        .map(|(i, _)| i)
        .unwrap_or(0)
}

/// The outer loop (module docs) from `history` (empty, or a resumed checkpoint's) to the
/// end, on a schedule [`check_schedule`] accepted: the whole history, the final
/// validation's record last, and the best index.
pub(crate) fn run<L: Learner>(
    learner: &mut L,
    source: &mut dyn RolloutSource,
    lists: &[Vec<Episode>],
    validation: &[Episode],
    mut history: Vec<L::Record>,
    ckpt: &mut Checkpoints<'_, L::Checkpoint>,
) -> Result<(Vec<L::Record>, usize), FqiError> {
    let validate = |learner: &L, source: &mut dyn RolloutSource| -> Result<_, FqiError> {
        if !learner.validates() {
            return Ok(None);
        }
        let policy = learner.policy(learner.theta()?);
        Ok(Some(evaluate(source, &policy, validation)?))
    };
    for (i, episodes) in lists
        .iter()
        .take(learner.iterations())
        .enumerate()
        .skip(history.len())
    {
        let v = validate(learner, source)?;
        let record = learner.iterate(Iteration {
            source,
            index: i,
            episodes,
            validation: v,
        })?;
        history.push(record);
        ckpt.save(&learner.checkpoint(&history))?;
    }
    let v = validate(learner, source)?;
    let record = learner.last(v)?;
    history.push(record);
    let best = best(&history, L::score);
    Ok((history, best))
}
