//! FQI's hyperparameters (SPEC section 5 and the variants of issue 22), with their defaults
//! (the paper's) and their validation.

use serde::{Deserialize, Serialize};
use vs_dynamics::quality::ChannelFit;
use vs_dynamics::servo::{BoxMode, Theta};
use vs_protocol::{FromInput, Seeds};

use crate::qp::QpSettings;
use crate::FqiError;

/// FQI hyperparameters (defaults: the paper and method.md section 5): Algorithm 1's own
/// (S, N, sigma, K, gamma, nu, the QP), then each group of the variants of issue 22, all off
/// by default. The groups are flattened: in a config they are plain `[fqi]` keys.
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
    /// How the servo (and so min_u Q) treats the action box: the box mode of the servo FQI
    /// learns, which a run takes from its [`vs_dynamics::ServoSpec`] (the run config's
    /// `servo.mode`, Python's `servo=`), so it is not a key of its own in a config.
    #[serde(skip)]
    pub mode: BoxMode,
    /// Exploration-noise seed of sampling iteration 0; iteration s uses `noise_seed + s`.
    pub noise_seed: u64,
    /// The theta/b QP's formulation and tolerances.
    pub qp: QpSettings,
    /// How the regression targets and Q are formed (the paper: one-step
    /// bootstrap, no mask, no baseline).
    #[serde(flatten)]
    pub targets: FqiTargets,
    /// Which samples each sampling iteration learns from (the paper: fresh
    /// initial states, one rollout each, the current iteration's samples only).
    #[serde(flatten)]
    pub sampling: FqiSampling,
    /// Where FQI starts and how far a fit may move from it (the paper: theta = 1,
    /// every term free, no proximal term).
    #[serde(flatten)]
    pub start: FqiStart,
    /// Which theta is returned (the paper: the lowest validation cost on the
    /// protocol's 10 shared episodes, separate training rollouts).
    #[serde(flatten)]
    pub selection: FqiSelection,
}

/// How the regression targets and Q are formed (the paper: one-step
/// bootstrap, no mask, no baseline).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct FqiTargets {
    /// n of the n-step targets `sum_{j<n} gamma^j c_{t+j} + gamma^n min_u Q(s_{t+n}, u)`
    /// (cut at the episode's end); 1 is the paper's one-step bootstrap, >= the horizon the
    /// Monte-Carlo return (with the horizon's bootstrap).
    pub n_step: usize,
    /// Drop gamma min_u Q(s', u) on failure transitions (the car too close or out of view),
    /// whose successor has no value; the horizon T is a time limit and keeps its bootstrap.
    /// The authors mask nothing (false).
    pub mask_terminal: bool,
    /// Add a state-only baseline to the Q-function: `Q = phi(s, u) . theta + psi(s) . w + b`
    /// with psi(s) the n_cl feature errors at s before acting (`|z_k|^2 / |y_k|`), w free
    /// (ridge nu). The greedy servo is unchanged; theta then has to explain only how the cost
    /// depends on the action. The paper has none (false).
    pub state_baseline: bool,
}

impl Default for FqiTargets {
    fn default() -> Self {
        Self {
            n_step: 1,
            mask_terminal: false,
            state_baseline: false,
        }
    }
}

/// Which samples each sampling iteration learns from (the paper: fresh
/// initial states, one rollout each, the current iteration's samples only).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct FqiSampling {
    /// Paired rollouts: each initial state of a sampling iteration is rolled out this many
    /// times with different exploration noise (`rollouts_per_iter / rollouts_per_state`
    /// initial states). 1 is the paper's (every rollout its own initial state).
    pub rollouts_per_state: usize,
    /// Every sampling iteration rolls out from the same initial states (iteration 0's seeds)
    /// instead of fresh ones (the paper: fresh, false); with `select = Rollouts` the
    /// iterations' costs are then compared on the same states.
    pub fixed_states: bool,
    /// Learn from every sampling iteration's samples so far instead of the current one's
    /// (the paper: the current one's only, false).
    pub replay: bool,
    /// Sampling iteration s rolls out from the protocol's training episodes of iteration
    /// s + state_offset (0: the paper's schedule). Runs that differ only in
    /// `noise_seed` share their initial states; offsets 0, S, 2S, ... give disjoint ones, so
    /// replicates that vary both measure how much a result depends on the states drawn.
    pub state_offset: usize,
}

impl Default for FqiSampling {
    fn default() -> Self {
        Self {
            rollouts_per_state: 1,
            fixed_states: false,
            replay: false,
            state_offset: 0,
        }
    }
}

/// Where FQI starts and how far a fit may move from it (the paper: theta = 1,
/// every term free, no proximal term).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct FqiStart {
    /// The theta FQI starts from: the servo of its first rollouts and the first candidate
    /// validation sees (see [`ThetaInit`]; the paper's theta = 1 by default). The run
    /// pipeline (vs-experiment) computes it from the model and its data set; [`crate::fqi::Fqi::run`]
    /// itself starts from the theta0 it is given.
    pub init: ThetaInit,
    /// The terms FQI's start weights 0 stay at 0 in every fit (lambda stays free): FQI then
    /// re-weights only the start's support, e.g. [`ThetaInit::LowAction`]'s half of the
    /// terms. No effect from a start with every weight positive (the paper: false).
    pub fixed_support: bool,
    /// The share of the terms [`ThetaInit::LowAction`] keeps: the `ceil(share n_cl)` with
    /// the smallest action response (ties included). 0.5 by default; no effect on the other
    /// starts.
    pub low_action_share: f64,
    /// Regularisation toward the theta the samples were gathered with:
    /// `+ prox |theta - theta_s|^2` in the theta/b QP (0: none, the paper's).
    pub prox: f64,
}

impl Default for FqiStart {
    fn default() -> Self {
        Self {
            init: ThetaInit::Ones,
            fixed_support: false,
            low_action_share: ThetaInit::LOW_ACTION_SHARE,
            prox: 0.0,
        }
    }
}

/// Which theta is returned (the paper: the lowest validation cost on the
/// protocol's 10 shared episodes, separate training rollouts).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct FqiSelection {
    /// How the returned theta is chosen (see [`Selection`]).
    pub select: Selection,
    /// The validation episodes FQI's selection scores each candidate theta on: n of the
    /// protocol's validation seeds from `validation_offset` ([`Seeds::validation_from`]; the
    /// paper's first 10, shared by every method). More episodes make the choice among the
    /// S + 1 candidates less noisy and cost n trajectories per candidate. No effect with
    /// `select = Rollouts`.
    pub validation_episodes: usize,
    /// FQI's validation episodes start this many seeds into the validation range (0: the
    /// protocol's shared set, seeds 1,000..): replicates that move it draw other selection
    /// (and, with `learn_on_validation`, other training) states, never the test episodes.
    pub validation_offset: usize,
    /// Learn from the validation rollouts: with `noise_std = 0` a sampling iteration's
    /// rollouts of theta_s on the validation episodes are the very trajectories its
    /// validation flies (the simulator is deterministic), so FQI fits theta_(s+1) on them
    /// and a run needs only the trajectories of its (S + 1) validations (the simulator flies
    /// each of them twice, to the same result; a robot would record them once). Needs
    /// `rollouts_per_iter = validation_episodes`, one rollout per state, the default schedule
    /// and validation's selection (the paper: separate noisy training rollouts, false).
    pub learn_on_validation: bool,
}

impl Default for FqiSelection {
    fn default() -> Self {
        Self {
            select: Selection::Validation,
            validation_episodes: Seeds::N_VALIDATION,
            validation_offset: 0,
            learn_on_validation: false,
        }
    }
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
            noise_seed: Seeds::fqi_noise(0),
            qp: QpSettings::default(),
            targets: FqiTargets::default(),
            sampling: FqiSampling::default(),
            start: FqiStart::default(),
            selection: FqiSelection::default(),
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
            return Err(FqiError::invalid(
                "gamma",
                self.gamma,
                "the discount must lie in [0, 1)",
            ));
        }
        FqiError::check_nonnegative("nu", self.nu, "the ridge weight must be finite and >= 0")?;
        crate::rollout::validate_noise(self.noise_std)?;
        if !(1..=Self::MAX_FQI_ITERS).contains(&self.fqi_iters) {
            return Err(FqiError::invalid(
                "fqi_iters",
                self.fqi_iters,
                "must lie in 1..=10000",
            ));
        }
        if self.rollouts_per_iter == 0 || self.rollouts_per_iter as u64 > Seeds::PER_ITER {
            return Err(FqiError::invalid("rollouts_per_iter", self.rollouts_per_iter, "must lie in 1..=1000 (FQI needs samples; more would overlap the next iteration's seeds)"));
        }
        if !(1..=Self::MAX_N_STEP).contains(&self.targets.n_step) {
            return Err(FqiError::invalid(
                "n_step",
                self.targets.n_step,
                "must lie in 1..=100000 (1: one-step bootstrap; >= the horizon: Monte-Carlo)",
            ));
        }
        if self.sampling.rollouts_per_state == 0
            || !self
                .rollouts_per_iter
                .is_multiple_of(self.sampling.rollouts_per_state)
        {
            return Err(FqiError::invalid(
                "rollouts_per_state",
                self.sampling.rollouts_per_state,
                "must be >= 1 and divide rollouts_per_iter",
            ));
        }
        FqiError::check_nonnegative(
            "prox",
            self.start.prox,
            "the proximal weight must be finite and >= 0",
        )?;
        if !(1..=Seeds::MAX_FQI_ITERS).contains(&self.sampling_iters) {
            return Err(FqiError::invalid(
                "sampling_iters",
                self.sampling_iters,
                "must lie in 1..=100 (more would run into CEM's training seeds)",
            ));
        }
        if self.sampling.state_offset > Seeds::MAX_FQI_ITERS - self.sampling_iters {
            return Err(FqiError::invalid("state_offset", self.sampling.state_offset, "sampling_iters + state_offset must be at most 100 (the training seeds' iterations)"));
        }
        check_share(self.start.low_action_share)?;
        if !(1..=Seeds::MAX_VALIDATION).contains(&self.selection.validation_episodes) {
            return Err(FqiError::invalid(
                "validation_episodes",
                self.selection.validation_episodes,
                "must lie in 1..=99000 (more would run into the training seeds)",
            ));
        }
        if self.selection.validation_offset
            > Seeds::MAX_VALIDATION - self.selection.validation_episodes
        {
            return Err(FqiError::invalid("validation_offset", self.selection.validation_offset, "validation_offset + validation_episodes must be at most 99000 (the validation seeds)"));
        }
        if self.selection.learn_on_validation {
            let why = if self.noise_std != 0.0 {
                Some("needs noise_std = 0: only noise-free rollouts are the validation's own trajectories")
            } else if self.rollouts_per_iter != self.selection.validation_episodes {
                Some("needs rollouts_per_iter = validation_episodes: every validation episode is a training rollout")
            } else if self.sampling.rollouts_per_state != 1 {
                Some("needs rollouts_per_state = 1: noise-free rollouts of one state are all the same")
            } else if self.selection.select != Selection::Validation
                || self.sampling.fixed_states
                || self.sampling.state_offset != 0
            {
                Some("needs select = Validation, fixed_states = false and state_offset = 0 (the validation episodes are the schedule; move them with validation_offset)")
            } else {
                None
            };
            if let Some(reason) = why {
                return Err(FqiError::invalid("learn_on_validation", "true", reason));
            }
        }
        self.qp.validate()
    }

    /// FQI's start for `n_cl` terms: [`ThetaInit::theta`] of `init`, LowAction keeping
    /// `low_action_share` of the terms.
    pub fn theta0(&self, n_cl: usize, fit: &[ChannelFit]) -> Result<Theta, FqiError> {
        self.validate()?;
        self.start
            .init
            .theta_keeping(n_cl, fit, self.start.low_action_share)
    }
}

/// How FQI picks the theta it returns.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Selection {
    /// The paper's: the lowest noise-free cost on the validation episodes, evaluated before
    /// each sampling iteration and after the last (S + 1 validations of
    /// `validation_episodes` trajectories, 10 by default).
    #[default]
    Validation,
    /// The lowest mean cost of a sampling iteration's own noisy training rollouts: no
    /// validation trajectories; the candidates are theta_0 .. theta_(S-1) (the last fit has
    /// no rollouts of its own and is not a candidate).
    Rollouts,
}

/// FQI's initial theta: the paper's w = 1, or weights read off the dynamics model's
/// per-term prediction statistics on its held-out transitions ([`ChannelFit`]), each scaled
/// to a mean weight of 1 (lambda = 1 in every case). A model-derived start costs no
/// trajectories; FQI's later fits and its selection on validation proceed as usual.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum ThetaInit {
    /// w = 1 (the paper).
    #[default]
    Ones,
    /// w proportional to 1 / residual: the weighted least-squares servo that trusts each
    /// term by the inverse of its prediction error.
    InverseResidual,
    /// w proportional to action / residual: how far the action moves a term's prediction
    /// against how wrong it is (signal to noise of the part the servo steers).
    SignalToNoise,
    /// w proportional to max(0, 1 - residual / no_change): the share of each term's change
    /// the model explains.
    Explained,
    /// w proportional to 1 / action: every term's expected share of the servo's normal
    /// matrix made equal, so that the terms the model says respond most to the action do
    /// not dominate the step.
    InverseAction,
    /// w proportional to 1 / action^2: [`ThetaInit::InverseAction`], sharper.
    InverseActionSquared,
    /// w = 1 on the half of the terms with the smallest action response (ties at the median
    /// included; another share: `FqiParams::low_action_share`), 0 on the rest: a sparse
    /// start.
    LowAction,
}

/// Error unless `share` (of the terms LowAction keeps) lies in (0, 1].
fn check_share(share: f64) -> Result<(), FqiError> {
    if share > 0.0 && share <= 1.0 {
        return Ok(());
    }
    Err(FqiError::invalid(
        "low_action_share",
        share,
        "the share of terms LowAction keeps must lie in (0, 1]",
    ))
}

impl ThetaInit {
    /// The share of the terms [`ThetaInit::LowAction`] keeps unless told otherwise.
    pub const LOW_ACTION_SHARE: f64 = 0.5;

    /// Whether this start needs the model's [`ChannelFit`].
    pub fn needs_fit(self) -> bool {
        self != Self::Ones
    }

    /// The initial theta of `n_cl` terms; `fit` (one per term, the servo's order) is read
    /// unless this is [`ThetaInit::Ones`]. An error when the statistics are not finite or
    /// give no positive weight. LowAction keeps half of the terms.
    pub fn theta(self, n_cl: usize, fit: &[ChannelFit]) -> Result<Theta, FqiError> {
        self.theta_keeping(n_cl, fit, Self::LOW_ACTION_SHARE)
    }

    /// [`ThetaInit::theta`], LowAction keeping the `ceil(share n_cl)` terms with the
    /// smallest action response (and any tied with the last of them).
    pub fn theta_keeping(
        self,
        n_cl: usize,
        fit: &[ChannelFit],
        share: f64,
    ) -> Result<Theta, FqiError> {
        check_share(share)?;
        if self == Self::Ones {
            return Ok(Theta::ones(n_cl));
        }
        if fit.len() != n_cl {
            return Err(FqiError::shape(
                "FQI init: model statistics (one per term)",
                n_cl,
                fit.len(),
            ));
        }
        // A term the model predicts exactly would get an infinite weight; floor the error at
        // a millionth of the mean.
        let mean_res = fit.iter().map(|f| f.residual).sum::<f64>() / n_cl.max(1) as f64;
        let floor = 1e-6 * mean_res.max(f64::MIN_POSITIVE);
        let mean_act = fit.iter().map(|f| f.action).sum::<f64>() / n_cl.max(1) as f64;
        let floor_act = 1e-6 * mean_act.max(f64::MIN_POSITIVE);
        let kept_act = {
            let mut a: Vec<f64> = fit.iter().map(|f| f.action).collect();
            a.sort_by(f64::total_cmp);
            let k = ((share * a.len() as f64).ceil() as usize).max(1);
            // no terms: no weight, the error below
            a.get(k - 1).copied().unwrap_or(f64::NEG_INFINITY)
        };
        let raw: Vec<f64> = fit
            .iter()
            .map(|f| match self {
                Self::Ones => 1.0,
                Self::InverseResidual => 1.0 / f.residual.max(floor),
                Self::SignalToNoise => f.action / f.residual.max(floor),
                Self::Explained => f.explained().max(0.0),
                Self::InverseAction => 1.0 / f.action.max(floor_act),
                Self::InverseActionSquared => f.action.max(floor_act).powi(-2),
                Self::LowAction => f64::from(u8::from(f.action <= kept_act)),
            })
            .collect();
        let sum: f64 = raw.iter().sum();
        if !(sum.is_finite() && sum > 0.0) || raw.iter().any(|w| !w.is_finite() || *w < 0.0) {
            return Err(FqiError::invalid(
                "init",
                format!("{self:?}"),
                "the model's per-term statistics give no finite positive weights",
            ));
        }
        let scale = n_cl as f64 / sum;
        Ok(Theta {
            w: raw.iter().map(|w| w * scale).collect(),
            lambda: [1.0; 4],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fit(residual: f64, no_change: f64, action: f64) -> ChannelFit {
        ChannelFit {
            residual,
            no_change,
            action,
            zero_action: residual + action,
        }
    }

    #[test]
    fn model_derived_starts_weight_terms_by_their_statistics_with_mean_one() {
        let fits = [fit(1.0, 2.0, 3.0), fit(2.0, 2.0, 1.0), fit(0.5, 4.0, 0.5)];
        let near = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12);
        assert_eq!(ThetaInit::Ones.theta(3, &[]).unwrap(), Theta::ones(3));
        // 1 / residual = 1, 0.5, 2 (sum 3.5), scaled to a sum of 3
        let t = ThetaInit::InverseResidual.theta(3, &fits).unwrap();
        assert!(near(&t.w, &[3.0 / 3.5, 1.5 / 3.5, 6.0 / 3.5]), "{:?}", t.w);
        assert_eq!(t.lambda, [1.0; 4]);
        // action / residual = 3, 0.5, 1 (sum 4.5)
        let t = ThetaInit::SignalToNoise.theta(3, &fits).unwrap();
        assert!(near(&t.w, &[2.0, 1.0 / 3.0, 2.0 / 3.0]), "{:?}", t.w);
        // 1 / action = 1/3, 1, 2 (sum 10/3); squared 1/9, 1, 4 (sum 46/9)
        let t = ThetaInit::InverseAction.theta(3, &fits).unwrap();
        assert!(near(&t.w, &[0.3, 0.9, 1.8]), "{:?}", t.w);
        let t = ThetaInit::InverseActionSquared.theta(3, &fits).unwrap();
        assert!(
            near(&t.w, &[3.0 / 46.0, 27.0 / 46.0, 108.0 / 46.0]),
            "{:?}",
            t.w
        );
        // action 3, 1, 0.5: median 1, so the last two terms, 1.5 each
        let t = ThetaInit::LowAction.theta(3, &fits).unwrap();
        assert!(near(&t.w, &[0.0, 1.5, 1.5]), "{:?}", t.w);
        // a third keeps the least moving term alone; all keeps all; (0, 1] only
        let t = ThetaInit::LowAction.theta_keeping(3, &fits, 0.3).unwrap();
        assert!(near(&t.w, &[0.0, 0.0, 3.0]), "{:?}", t.w);
        let t = ThetaInit::LowAction.theta_keeping(3, &fits, 1.0).unwrap();
        assert!(near(&t.w, &[1.0, 1.0, 1.0]), "{:?}", t.w);
        for bad in [0.0, 1.5, f64::NAN] {
            assert!(ThetaInit::LowAction.theta_keeping(3, &fits, bad).is_err());
        }
        let p = FqiParams {
            start: FqiStart {
                init: ThetaInit::LowAction,
                low_action_share: 0.3,
                ..Default::default()
            },
            ..FqiParams::default()
        };
        assert_eq!(p.theta0(3, &fits).unwrap().w, vec![0.0, 0.0, 3.0]);
        // explained = 0.5, 0, 0.875 (sum 1.375)
        let t = ThetaInit::Explained.theta(3, &fits).unwrap();
        assert!(near(&t.w, &[1.5 / 1.375, 0.0, 2.625 / 1.375]), "{:?}", t.w);
    }

    #[test]
    fn model_derived_starts_reject_unusable_statistics() {
        let nothing_explained = [fit(2.0, 1.0, 1.0), fit(3.0, 3.0, 1.0)];
        assert!(ThetaInit::Explained.theta(2, &nothing_explained).is_err());
        assert!(ThetaInit::SignalToNoise
            .theta(2, &[fit(1.0, 1.0, 0.0), fit(1.0, 1.0, 0.0)])
            .is_err());
        assert!(ThetaInit::InverseResidual
            .theta(2, &[fit(f64::NAN, 1.0, 1.0), fit(1.0, 1.0, 1.0)])
            .is_err());
        assert!(ThetaInit::InverseResidual
            .theta(3, &nothing_explained)
            .is_err());
        // an exact term gets a large finite weight, not infinity
        let t = ThetaInit::InverseResidual
            .theta(2, &[fit(0.0, 1.0, 1.0), fit(1.0, 1.0, 1.0)])
            .unwrap();
        assert!(t.w.iter().all(|w| w.is_finite()) && t.w[0] > 1e3 * t.w[1]);
    }
}
