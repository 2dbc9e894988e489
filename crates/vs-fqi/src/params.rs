//! FQI's hyperparameters (SPEC section 5 and the variants of issue 22), with their defaults
//! (the paper's) and their validation.

use serde::{Deserialize, Serialize};
use vs_dynamics::servo::BoxMode;

use crate::protocol::Seeds;
use crate::qp::QpSettings;
use crate::FqiError;

/// FQI hyperparameters, in one place (defaults: the paper and SPEC section 5).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct FqiParams {
    /// S, sampling iterations.
    pub sampling_iters: usize,
    /// Noisy training rollouts per sampling iteration.
    pub rollouts_per_iter: usize,
    /// Exploration noise std, normalized action units.
    pub noise_std: f64,
    /// K, FQI iterations per sampling iteration.
    pub fqi_iters: usize,
    /// Discount gamma in [0, 1).
    pub gamma: f64,
    /// Ridge weight nu on theta.
    pub nu: f64,
    /// How the servo (and so min_u Q) treats the action box.
    pub mode: BoxMode,
    /// Drop gamma min_u Q(s', u) on failure transitions (the car too close or out of view),
    /// whose successor has no value; the horizon T is a time limit and keeps its bootstrap.
    /// The authors mask nothing (false).
    pub mask_terminal: bool,
    /// Exploration-noise seed of sampling iteration 0; iteration s uses `noise_seed + s`.
    pub noise_seed: u64,
    /// The theta/b QP's formulation and tolerances.
    pub qp: QpSettings,
    /// Add a state-only baseline to the Q-function: `Q = phi(s, u) . theta + psi(s) . w + b`
    /// with psi(s) the n_cl feature errors at s before acting (`|z_k|^2 / |y_k|`), w free
    /// (ridge nu). The greedy servo is unchanged; theta then has to explain only how the cost
    /// depends on the action. The paper has none (false).
    pub state_baseline: bool,
    /// n of the n-step targets `sum_{j<n} gamma^j c_{t+j} + gamma^n min_u Q(s_{t+n}, u)`
    /// (cut at the episode's end); 1 is the paper's one-step bootstrap, >= the horizon the
    /// Monte-Carlo return (with the horizon's bootstrap).
    pub n_step: usize,
    /// Paired rollouts: each initial state of a sampling iteration is rolled out this many
    /// times with different exploration noise (`rollouts_per_iter / rollouts_per_state`
    /// initial states). 1 is the paper's (every rollout its own initial state).
    pub rollouts_per_state: usize,
    /// How the returned theta is chosen (see [`Selection`]).
    pub select: Selection,
    /// Every sampling iteration rolls out from the same initial states (iteration 0's seeds)
    /// instead of fresh ones (the paper: fresh, false); with `select = Rollouts` the
    /// iterations' costs are then compared on the same states.
    pub fixed_states: bool,
    /// Learn from every sampling iteration's samples so far instead of the current one's
    /// (the paper: the current one's only, false).
    pub replay: bool,
    /// Regularisation toward the theta the samples were gathered with:
    /// `+ prox |theta - theta_s|^2` in the theta/b QP (0: none, the paper's).
    pub prox: f64,
}

impl Default for FqiParams {
    fn default() -> Self {
        Self {
            sampling_iters: 2,
            rollouts_per_iter: 10,
            noise_std: 0.2,
            fqi_iters: 10,
            gamma: 0.9,
            nu: 0.1,
            mode: BoxMode::Clip,
            mask_terminal: false,
            noise_seed: Seeds::fqi_noise(0),
            qp: QpSettings::default(),
            state_baseline: false,
            n_step: 1,
            rollouts_per_state: 1,
            prox: 0.0,
            replay: false,
            select: Selection::Validation,
            fixed_states: false,
        }
    }
}

impl FqiParams {
    /// Check ranges; every entry point calls this.
    /// The most FQI iterations K per sampling iteration.
    pub const MAX_FQI_ITERS: usize = 10_000;
    /// The longest n of n-step targets (any n >= the horizon is the Monte-Carlo return).
    pub const MAX_N_STEP: usize = 100_000;

    pub fn validate(&self) -> Result<(), FqiError> {
        if !(self.gamma.is_finite() && (0.0..1.0).contains(&self.gamma)) {
            return Err(FqiError::InvalidParam {
                name: "gamma",
                value: self.gamma.to_string(),
                reason: "the discount must lie in [0, 1)",
            });
        }
        if !(self.nu.is_finite() && self.nu >= 0.0) {
            return Err(FqiError::InvalidParam {
                name: "nu",
                value: self.nu.to_string(),
                reason: "the ridge weight must be finite and >= 0",
            });
        }
        crate::rollout::validate_noise(self.noise_std)?;
        if !(1..=Self::MAX_FQI_ITERS).contains(&self.fqi_iters) {
            return Err(FqiError::InvalidParam {
                name: "fqi_iters",
                value: self.fqi_iters.to_string(),
                reason: "must lie in 1..=10000",
            });
        }
        if self.rollouts_per_iter == 0 || self.rollouts_per_iter as u64 > Seeds::PER_ITER {
            return Err(FqiError::InvalidParam {
                name: "rollouts_per_iter",
                value: self.rollouts_per_iter.to_string(),
                reason: "must lie in 1..=1000 (FQI needs samples; more would overlap the next iteration's seeds)",
            });
        }
        if !(1..=Self::MAX_N_STEP).contains(&self.n_step) {
            return Err(FqiError::InvalidParam {
                name: "n_step",
                value: self.n_step.to_string(),
                reason:
                    "must lie in 1..=100000 (1: one-step bootstrap; >= the horizon: Monte-Carlo)",
            });
        }
        if self.rollouts_per_state == 0
            || !self
                .rollouts_per_iter
                .is_multiple_of(self.rollouts_per_state)
        {
            return Err(FqiError::InvalidParam {
                name: "rollouts_per_state",
                value: self.rollouts_per_state.to_string(),
                reason: "must be >= 1 and divide rollouts_per_iter",
            });
        }
        if !(self.prox.is_finite() && self.prox >= 0.0) {
            return Err(FqiError::InvalidParam {
                name: "prox",
                value: self.prox.to_string(),
                reason: "the proximal weight must be finite and >= 0",
            });
        }
        if !(1..=Seeds::MAX_FQI_ITERS).contains(&self.sampling_iters) {
            return Err(FqiError::InvalidParam {
                name: "sampling_iters",
                value: self.sampling_iters.to_string(),
                reason: "must lie in 1..=100 (more would run into CEM's training seeds)",
            });
        }
        self.qp.validate()
    }
}

/// How FQI picks the theta it returns.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Selection {
    /// The paper's: the lowest noise-free cost on the validation episodes, evaluated before
    /// each sampling iteration and after the last (S + 1 validations of 10 trajectories).
    #[default]
    Validation,
    /// The lowest mean cost of a sampling iteration's own noisy training rollouts: no
    /// validation trajectories; the candidates are theta_0 .. theta_(S-1) (the last fit has
    /// no rollouts of its own and is not a candidate).
    Rollouts,
}
