//! Fitted Q-iteration for the servo weights (SPEC section 5; the paper's Algorithm 1).
//!
//! Q(s, u) = phi(s, u) . theta + b, whose greedy policy is the servo of SPEC section 4.
//!
//! ```text
//! for s in 0..S:                                   // sampling iterations
//!     validate theta (noise-free, fixed episodes)
//!     gather N samples with N(pi_theta, sigma^2)    // current iteration's data only
//!     for k in 1..=K:                              // FQI iterations
//!         V'_i = phi(s'_i, pi_theta(s'_i)) . theta   // min_u Q(s', u), closed-form servo
//!         fit alpha >= 0, b                        // eq. 5, qp::fit_alpha_bias
//!         theta <- alpha theta
//!         q_i = c_i + gamma (alpha V'_i + b)
//!         fit theta >= 0, b                        // eq. 6, qp::ThetaQp (clarabel)
//! validate theta; return the theta with the lowest validation cost of the S + 1 evaluations
//! ```
//!
//! Everything an FQI iteration needs is in the precomputed [`Transition`]s (phi of the action
//! taken and the servo terms of s'), so iterations do no feature or Jacobian work.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use vs_dynamics::servo::{servo_action, BoxMode, Theta, ACTION_DIM};

use crate::protocol::{evaluate, EvalStats, Seeds};
use crate::qp::{dot, fit_alpha_bias, QpReport, QpSettings, ThetaQp};
use crate::rollout::{phi_dot_theta, Episode, PolicySpec, Rollout, RolloutSource, Transition};
use crate::{check_finite, Checkpoints, FqiError, Progress};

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
    /// The authors' `opt_fit_bias`: the target Q uses the bias being fitted
    /// (q = c + gamma (alpha V' + b_new)) instead of the alpha/b step's bias.
    pub fit_bias: bool,
    /// Drop gamma min_u Q(s', u) on failure transitions (the car too close or out of view),
    /// whose successor has no value; the horizon T is a time limit and keeps its bootstrap.
    /// The authors mask nothing (false).
    pub mask_terminal: bool,
    /// Exploration-noise seed of sampling iteration 0; iteration s uses `noise_seed + s`.
    pub noise_seed: u64,
    /// The theta/b QP's formulation and tolerances.
    pub qp: QpSettings,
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
            fit_bias: false,
            mask_terminal: false,
            noise_seed: Seeds::fqi_noise(0),
            qp: QpSettings::default(),
        }
    }
}

impl FqiParams {
    /// Check ranges; every entry point calls this.
    /// The most FQI iterations K per sampling iteration.
    pub const MAX_FQI_ITERS: usize = 10_000;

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

/// The samples of one sampling iteration, validated once.
#[derive(Clone, Debug)]
pub struct SampleSet {
    n_cl: usize,
    transitions: Vec<Transition>,
}

impl SampleSet {
    /// Check every transition's sizes and values against `n_cl`.
    pub fn new(n_cl: usize, transitions: Vec<Transition>) -> Result<Self, FqiError> {
        if transitions.is_empty() {
            return Err(FqiError::Empty("FQI samples"));
        }
        for tr in &transitions {
            if tr.phi.len() != n_cl + ACTION_DIM {
                return Err(FqiError::Shape {
                    what: "transition phi (n_cl + 4)",
                    expected: n_cl + ACTION_DIM,
                    found: tr.phi.len(),
                });
            }
            if tr.next.len() != n_cl {
                return Err(FqiError::Shape {
                    what: "transition next-state terms (n_cl)",
                    expected: n_cl,
                    found: tr.next.len(),
                });
            }
            check_finite("transition phi", &tr.phi)?;
            check_finite("transition cost", &[tr.cost])?;
            for t in &tr.next {
                check_finite("transition next-state terms", &[t.zz])?;
                check_finite("transition next-state terms", &t.jz)?;
                check_finite("transition next-state terms", &t.jj)?;
            }
        }
        Ok(Self { n_cl, transitions })
    }

    /// All recorded transitions of `rollouts`, in order.
    pub fn from_rollouts(n_cl: usize, rollouts: Vec<Rollout>) -> Result<Self, FqiError> {
        let transitions: Vec<Transition> =
            rollouts.into_iter().flat_map(|r| r.transitions).collect();
        Self::new(n_cl, transitions)
    }

    pub fn len(&self) -> usize {
        self.transitions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.transitions.is_empty()
    }

    pub fn n_cl(&self) -> usize {
        self.n_cl
    }

    pub fn transitions(&self) -> &[Transition] {
        &self.transitions
    }

    /// Phi, row-major N x |theta|.
    pub fn phi_matrix(&self) -> Vec<f64> {
        let mut phi = Vec::with_capacity(self.len() * (self.n_cl + ACTION_DIM));
        for tr in &self.transitions {
            phi.extend_from_slice(&tr.phi);
        }
        phi
    }

    /// Error unless `theta` has |theta| = n_cl + 4 entries and `out` one slot per sample.
    fn check_lengths(&self, theta: &[f64], out: usize) -> Result<(), FqiError> {
        if theta.len() != self.n_cl + ACTION_DIM {
            return Err(FqiError::Shape {
                what: "FQI samples: theta (n_cl + 4)",
                expected: self.n_cl + ACTION_DIM,
                found: theta.len(),
            });
        }
        if out != self.len() {
            return Err(FqiError::Shape {
                what: "FQI samples: output buffer (one value per sample)",
                expected: self.len(),
                found: out,
            });
        }
        Ok(())
    }

    /// V'_i = min_u phi(s'_i, u) . theta (the servo's argmin, `mode` as the policy) into `out`.
    pub fn next_values(
        &self,
        theta: &[f64],
        mode: BoxMode,
        out: &mut [f64],
    ) -> Result<(), FqiError> {
        self.check_lengths(theta, out.len())?;
        let (w, lam) = theta.split_at(self.n_cl);
        let lambda: [f64; 4] = std::array::from_fn(|j| lam[j]);
        out.par_iter_mut()
            .zip(self.transitions.par_iter())
            .try_for_each(|(v, tr)| {
                let u = servo_action(&tr.next, w, &lambda, mode)?;
                *v = phi_dot_theta(&tr.next, w, &lambda, &u);
                Ok(())
            })
    }

    /// P_i = phi(s_i, u_i) . theta into `out`.
    pub fn predictions(&self, theta: &[f64], out: &mut [f64]) -> Result<(), FqiError> {
        self.check_lengths(theta, out.len())?;
        out.par_iter_mut()
            .zip(self.transitions.par_iter())
            .for_each(|(p, tr)| *p = dot(&tr.phi, theta));
        Ok(())
    }

    /// sqrt(1/N sum (Q(s,u) - c - g min_u Q(s', u))^2) of Q = phi . theta + b.
    pub fn bellman_rmse(&self, theta: &[f64], b: f64, params: &FqiParams) -> Result<f64, FqiError> {
        let n = self.len();
        let (mut p, mut v) = (vec![0.0; n], vec![0.0; n]);
        self.predictions(theta, &mut p)?;
        self.next_values(theta, params.mode, &mut v)?;
        let sq: f64 = self
            .transitions
            .iter()
            .enumerate()
            .map(|(i, tr)| {
                let g = discount(tr, params);
                (p[i] + b - tr.cost - g * (v[i] + b)).powi(2)
            })
            .sum();
        Ok((sq / n as f64).sqrt())
    }
}

fn discount(tr: &Transition, params: &FqiParams) -> f64 {
    if params.mask_terminal && tr.failure {
        0.0
    } else {
        params.gamma
    }
}

/// What one FQI iteration did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FqiStepRecord {
    /// alpha^(k-1/2) and b^(k-1/2) of the alpha/b step.
    pub alpha: f64,
    pub b_half: f64,
    pub alpha_clamped: bool,
    /// Bellman residual (RMS) of Q_{alpha theta, b} against its own target, before the QP.
    pub bellman_rmse: f64,
    /// b^(k) of the theta/b step.
    pub b: f64,
    /// RMS of Phi theta^(k) + b^(k) - q: how well the new Q fits the fixed targets.
    pub fit_rmse: f64,
    /// The clarabel solve.
    pub qp: QpReport,
}

/// The outcome of K FQI iterations on one sample set.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FqiIterations {
    pub theta: Theta,
    pub b: f64,
    pub steps: Vec<FqiStepRecord>,
    /// Bellman residual (RMS) of the final (theta, b), with min_u Q under the final theta.
    pub bellman_rmse: f64,
    /// Seconds spent building the QP (once per sample set).
    pub qp_setup_time: f64,
}

/// K FQI iterations (the paper's inner loop) on precomputed samples, starting from `theta0`.
pub fn fqi_iterations(
    samples: &SampleSet,
    theta0: &Theta,
    params: &FqiParams,
) -> Result<FqiIterations, FqiError> {
    params.validate()?;
    let n_cl = samples.n_cl();
    theta0.validate(n_cl)?;
    let n = samples.len();
    let n_params = n_cl + ACTION_DIM;
    let cost: Vec<f64> = samples.transitions.iter().map(|t| t.cost).collect();
    let g: Vec<f64> = samples
        .transitions
        .iter()
        .map(|t| discount(t, params))
        .collect();
    // fit_bias: Phi theta + b - (c + g (alpha V' + b)) = Phi theta + (1 - g) b - (c + g alpha V')
    let beta: Option<Vec<f64>> = params
        .fit_bias
        .then(|| g.iter().map(|gi| 1.0 - gi).collect());
    let phi = samples.phi_matrix();
    let mut qp = ThetaQp::new(&phi, n_params, beta.as_deref(), params.nu, &params.qp)?;
    drop(phi);

    let mut theta = theta0.to_vec();
    let mut b = 0.0;
    let (mut pred, mut vnext, mut q) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    let mut steps = Vec::with_capacity(params.fqi_iters);
    for _k in 0..params.fqi_iters {
        // min_u Q(s', u) under the current theta, in closed form through the servo
        samples.next_values(&theta, params.mode, &mut vnext)?;
        samples.predictions(&theta, &mut pred)?;
        // eq. 5: alpha >= 0 and b of both the current and the target Q
        let ab = fit_alpha_bias(&pred, &vnext, &cost, &g, params.nu * dot(&theta, &theta))?;
        theta.iter_mut().for_each(|t| *t *= ab.alpha);
        let target_bias = if params.fit_bias { 0.0 } else { ab.b };
        for i in 0..n {
            q[i] = cost[i] + g[i] * (ab.alpha * vnext[i] + target_bias);
        }
        // eq. 6: theta >= 0 and b of the current Q against the fixed targets
        let step = qp.solve(&q)?;
        let data_term = step.report.objective - params.nu * dot(&step.theta, &step.theta);
        theta = step.theta;
        b = step.b;
        steps.push(FqiStepRecord {
            alpha: ab.alpha,
            b_half: ab.b,
            alpha_clamped: ab.alpha_clamped,
            bellman_rmse: ab.bellman_rmse,
            b,
            fit_rmse: data_term.max(0.0).sqrt(),
            qp: step.report,
        });
    }
    let bellman_rmse = samples.bellman_rmse(&theta, b, params)?;
    Ok(FqiIterations {
        theta: Theta::from_slice(&theta)?,
        b,
        steps,
        bellman_rmse,
        qp_setup_time: qp.setup_time(),
    })
}

/// One validation of the S + 1, with the sampling iteration that followed it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct IterationRecord {
    /// 0..=S; record S is the final validation (no FQI after it).
    pub sampling_iter: usize,
    /// The theta that was validated (and then explored with).
    pub theta: Theta,
    /// Noise-free validation cost of `theta`.
    pub validation: EvalStats,
    /// Mean total cost of the noisy training rollouts (none for the final record).
    pub train_mean_cost: Option<f64>,
    /// Number of transitions FQI learned from.
    pub n_samples: usize,
    /// The K FQI iterations run on those samples (empty for the final record).
    pub fqi: Vec<FqiStepRecord>,
    /// Bellman residual of the theta FQI returned (none for the final record).
    pub bellman_rmse: Option<f64>,
}

/// Everything FQI produced.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FqiResult {
    /// The theta with the lowest validation mean cost over the S + 1 evaluations.
    pub best_theta: Theta,
    pub best_validation_cost: f64,
    /// Index into `history` of the best theta.
    pub best_index: usize,
    pub history: Vec<IterationRecord>,
}

/// FQI's state after a sampling iteration: enough to continue bitwise where it stopped (each
/// sampling iteration's rollouts depend only on theta and the fixed seeds).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FqiCheckpoint {
    /// The records of the sampling iterations done, 0..history.len().
    pub history: Vec<IterationRecord>,
    /// The theta FQI returned after the last of them: the next iteration's.
    pub theta: Theta,
}

impl FqiCheckpoint {
    /// Error unless this state can continue a run of `params` over `n_cl` features.
    fn check(&self, params: &FqiParams, n_cl: usize) -> Result<(), FqiError> {
        if self.history.len() > params.sampling_iters {
            return Err(FqiError::Checkpoint(format!(
                "FQI checkpoint holds {} sampling iterations, the run has {}",
                self.history.len(),
                params.sampling_iters
            )));
        }
        if let Some((i, _)) = self
            .history
            .iter()
            .enumerate()
            .find(|(i, r)| r.sampling_iter != *i || r.bellman_rmse.is_none())
        {
            return Err(FqiError::Checkpoint(format!(
                "FQI checkpoint record {i} is not sampling iteration {i}"
            )));
        }
        self.theta.validate(n_cl)?;
        for r in &self.history {
            r.theta.validate(n_cl)?;
        }
        Ok(())
    }
}

/// Fitted Q-iteration (see the module docs).
pub struct Fqi;

impl Fqi {
    /// Run S sampling iterations. `train_episodes_per_iter[s]` are the noisy rollouts of
    /// sampling iteration s (each list `rollouts_per_iter` long); `validation` the noise-free
    /// episodes that pick the returned theta.
    pub fn run(
        source: &mut dyn RolloutSource,
        params: &FqiParams,
        theta0: &Theta,
        train_episodes_per_iter: &[Vec<Episode>],
        validation: &[Episode],
        progress: Progress,
    ) -> Result<FqiResult, FqiError> {
        Self::run_checkpointed(
            source,
            params,
            theta0,
            train_episodes_per_iter,
            validation,
            progress,
            Checkpoints::none(),
        )
    }

    /// [`Fqi::run`], continuing from `ckpt.resume` if given and handing the state to
    /// `ckpt.save` after every sampling iteration.
    pub fn run_checkpointed(
        source: &mut dyn RolloutSource,
        params: &FqiParams,
        theta0: &Theta,
        train_episodes_per_iter: &[Vec<Episode>],
        validation: &[Episode],
        progress: Progress,
        mut ckpt: Checkpoints<'_, FqiCheckpoint>,
    ) -> Result<FqiResult, FqiError> {
        params.validate()?;
        let n_cl = source.n_cl();
        theta0.validate(n_cl)?;
        if train_episodes_per_iter.len() < params.sampling_iters {
            return Err(FqiError::Shape {
                what: "FQI: training episode lists (one per sampling iteration)",
                expected: params.sampling_iters,
                found: train_episodes_per_iter.len(),
            });
        }
        if let Some(bad) = train_episodes_per_iter[..params.sampling_iters]
            .iter()
            .find(|e| e.len() != params.rollouts_per_iter)
        {
            return Err(FqiError::Shape {
                what: "FQI: training episodes per sampling iteration",
                expected: params.rollouts_per_iter,
                found: bad.len(),
            });
        }
        let bar = progress.bar(params.sampling_iters as u64 + 1, "FQI sampling iterations");
        let policy = |theta: &Theta| PolicySpec::Servo {
            theta: theta.clone(),
            mode: params.mode,
        };
        let mut theta = theta0.clone();
        let mut history = Vec::with_capacity(params.sampling_iters + 1);
        if let Some(cp) = ckpt.resume.take() {
            cp.check(params, n_cl)?;
            bar.inc(cp.history.len() as u64);
            (history, theta) = (cp.history, cp.theta);
        }
        for (s, episodes) in train_episodes_per_iter
            .iter()
            .take(params.sampling_iters)
            .enumerate()
            .skip(history.len())
        {
            let validation_stats = evaluate(source, &policy(&theta), validation)?;
            tracing::info!(
                sampling_iter = s,
                validation_cost = validation_stats.mean,
                "FQI validation"
            );
            let rollouts = source.rollouts(
                &policy(&theta),
                params.noise_std,
                params.noise_seed.wrapping_add(s as u64),
                episodes,
                true,
            )?;
            if rollouts.len() != episodes.len() {
                return Err(FqiError::Shape {
                    what: "FQI: rollouts returned by the source",
                    expected: episodes.len(),
                    found: rollouts.len(),
                });
            }
            let train_mean_cost =
                rollouts.iter().map(|r| r.total_cost).sum::<f64>() / rollouts.len() as f64;
            let samples = SampleSet::from_rollouts(n_cl, rollouts)?;
            let inner = fqi_iterations(&samples, &theta, params)?;
            history.push(IterationRecord {
                sampling_iter: s,
                theta: theta.clone(),
                validation: validation_stats,
                train_mean_cost: Some(train_mean_cost),
                n_samples: samples.len(),
                fqi: inner.steps,
                bellman_rmse: Some(inner.bellman_rmse),
            });
            theta = inner.theta;
            ckpt.save(&FqiCheckpoint {
                history: history.clone(),
                theta: theta.clone(),
            })?;
            bar.inc(1);
        }
        let final_stats = evaluate(source, &policy(&theta), validation)?;
        history.push(IterationRecord {
            sampling_iter: params.sampling_iters,
            theta,
            validation: final_stats,
            train_mean_cost: None,
            n_samples: 0,
            fqi: Vec::new(),
            bellman_rmse: None,
        });
        bar.inc(1);
        bar.finish_and_clear();
        let best_index = history
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.validation.mean.total_cmp(&b.1.validation.mean))
            .map(|(i, _)| i)
            .unwrap_or(0);
        Ok(FqiResult {
            best_theta: history[best_index].theta.clone(),
            best_validation_cost: history[best_index].validation.mean,
            best_index,
            history,
        })
    }

    /// [`Fqi::run`] on the project's fixed seeds ([`Seeds::training_schedule`],
    /// [`Seeds::validation`]).
    pub fn run_protocol(
        source: &mut dyn RolloutSource,
        params: &FqiParams,
        theta0: &Theta,
        progress: Progress,
    ) -> Result<FqiResult, FqiError> {
        Self::run_protocol_checkpointed(source, params, theta0, progress, Checkpoints::none())
    }

    /// [`Fqi::run_protocol`] with [`Fqi::run_checkpointed`]'s resume and hook.
    pub fn run_protocol_checkpointed(
        source: &mut dyn RolloutSource,
        params: &FqiParams,
        theta0: &Theta,
        progress: Progress,
        ckpt: Checkpoints<'_, FqiCheckpoint>,
    ) -> Result<FqiResult, FqiError> {
        params.validate()?;
        let train = Seeds::training_schedule(params.sampling_iters, params.rollouts_per_iter)?;
        Self::run_checkpointed(
            source,
            params,
            theta0,
            &train,
            &Seeds::validation(),
            progress,
            ckpt,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rollout::{SyntheticParams, SyntheticSource};

    fn samples(src: &mut SyntheticSource, theta: &Theta, n_eps: u64) -> SampleSet {
        let eps: Vec<Episode> = (0..n_eps).map(|i| Episode::new("train", 50 + i)).collect();
        let policy = PolicySpec::Servo {
            theta: theta.clone(),
            mode: BoxMode::Clip,
        };
        let r = src.rollouts(&policy, 0.2, 3, &eps, true).unwrap();
        SampleSet::from_rollouts(src.n_cl(), r).unwrap()
    }

    #[test]
    fn fqi_puts_the_weight_on_the_target_channels_and_lowers_the_cost() {
        let mut src = SyntheticSource::new(SyntheticParams::default()).unwrap();
        let n_cl = src.n_cl();
        let params = FqiParams::default();
        let res =
            Fqi::run_protocol(&mut src, &params, &Theta::ones(n_cl), Progress::Hidden).unwrap();
        assert_eq!(res.history.len(), params.sampling_iters + 1);
        let initial = res.history[0].validation.mean;
        let best = &res.best_theta;
        let target: f64 = best.w[src.target_channels()].iter().sum();
        let distractor: f64 = best.w[src.params().n_target..].iter().sum();
        assert!(res.best_index > 0, "FQI never improved on theta = 1");
        assert!(
            target > 3.0 * distractor,
            "target weight {target} vs distractor weight {distractor}"
        );
        assert!(
            res.best_validation_cost < 0.7 * initial,
            "validation cost {} vs {initial} at theta = 1",
            res.best_validation_cost
        );
        for rec in &res.history[..params.sampling_iters] {
            assert_eq!(rec.fqi.len(), params.fqi_iters);
            assert!(rec.n_samples > 0);
            assert!(rec
                .fqi
                .iter()
                .all(|s| s.qp.status.is_solved() && s.alpha >= 0.0));
        }
        // The learned theta beats theta = 1 on held-out test episodes (not the validation
        // episodes that selected it), on both car sets, by a clear margin.
        let policy = |theta: &Theta| PolicySpec::Servo {
            theta: theta.clone(),
            mode: params.mode,
        };
        for set in ["train", "novel"] {
            let eps: Vec<Episode> = Seeds::test(set).into_iter().take(50).collect();
            let learned = evaluate(&mut src, &policy(best), &eps).unwrap().mean;
            let ones = evaluate(&mut src, &policy(&Theta::ones(n_cl)), &eps)
                .unwrap()
                .mean;
            assert!(
                learned < 0.7 * ones,
                "{set} cars: test cost {learned} with FQI's theta vs {ones} with theta = 1"
            );
        }
        // the selection is the argmin of the recorded validation costs
        let min = res
            .history
            .iter()
            .map(|r| r.validation.mean)
            .fold(f64::INFINITY, f64::min);
        assert_eq!(res.best_validation_cost, min);
    }

    /// `r` with the QP's wall-clock solve times zeroed (the only field a rerun may change).
    fn without_times(mut r: FqiResult) -> FqiResult {
        for rec in &mut r.history {
            for step in &mut rec.fqi {
                step.qp.solve_time = 0.0;
            }
        }
        r
    }

    #[test]
    fn a_run_resumed_after_any_sampling_iteration_equals_the_uninterrupted_run() {
        let mut src = SyntheticSource::new(SyntheticParams::default()).unwrap();
        let n_cl = src.n_cl();
        let params = FqiParams {
            sampling_iters: 3,
            fqi_iters: 3,
            ..FqiParams::default()
        };
        let theta0 = Theta::ones(n_cl);
        let plain = Fqi::run_protocol(&mut src, &params, &theta0, Progress::Hidden).unwrap();
        let mut saved = Vec::new();
        let mut save = |c: &FqiCheckpoint| {
            // Through JSON, as the pipeline stores it: theta and costs must round-trip bitwise.
            saved.push(serde_json::to_string(c).unwrap());
            Ok(())
        };
        let ckpt = Checkpoints {
            resume: None,
            save: Some(&mut save),
        };
        let full =
            Fqi::run_protocol_checkpointed(&mut src, &params, &theta0, Progress::Hidden, ckpt)
                .unwrap();
        assert_eq!(without_times(full.clone()), without_times(plain));
        assert_eq!(saved.len(), params.sampling_iters);
        // The run's theta changes every iteration, so resuming from the wrong state shows.
        assert!(full.history.windows(2).all(|w| w[0].theta != w[1].theta));
        for (k, json) in saved.iter().enumerate() {
            let cp: FqiCheckpoint = serde_json::from_str(json).unwrap();
            assert_eq!(cp.history.len(), k + 1);
            let ckpt = Checkpoints {
                resume: Some(cp),
                save: None,
            };
            let resumed =
                Fqi::run_protocol_checkpointed(&mut src, &params, &theta0, Progress::Hidden, ckpt)
                    .unwrap();
            assert_eq!(
                without_times(resumed),
                without_times(full.clone()),
                "resumed after sampling iteration {k}"
            );
        }
        // A state that does not fit the run is refused.
        let mut cp: FqiCheckpoint = serde_json::from_str(&saved[0]).unwrap();
        cp.theta = Theta::ones(n_cl + 1);
        let short = FqiParams {
            sampling_iters: 1,
            ..params.clone()
        };
        let two: FqiCheckpoint = serde_json::from_str(&saved[1]).unwrap();
        for (p, bad) in [(&params, cp), (&short, two)] {
            let ckpt = Checkpoints {
                resume: Some(bad),
                save: None,
            };
            assert!(
                Fqi::run_protocol_checkpointed(&mut src, p, &theta0, Progress::Hidden, ckpt)
                    .is_err()
            );
        }
        // A failing hook stops the run with its error.
        let mut fail = |_: &FqiCheckpoint| Err(FqiError::Checkpoint("disk full".into()));
        let ckpt = Checkpoints {
            resume: None,
            save: Some(&mut fail),
        };
        let e = Fqi::run_protocol_checkpointed(&mut src, &params, &theta0, Progress::Hidden, ckpt)
            .unwrap_err();
        assert!(e.to_string().contains("disk full"), "{e}");
    }

    #[test]
    fn with_gamma_zero_fqi_is_the_nonnegative_ridge_fit_of_costs_on_phi() {
        let mut src = SyntheticSource::new(SyntheticParams::default()).unwrap();
        let n_cl = src.n_cl();
        let s = samples(&mut src, &Theta::ones(n_cl), 4);
        let params = FqiParams {
            gamma: 0.0,
            fqi_iters: 2,
            ..FqiParams::default()
        };
        let res = fqi_iterations(&s, &Theta::ones(n_cl), &params).unwrap();
        let cost: Vec<f64> = s.transitions().iter().map(|t| t.cost).collect();
        let direct = ThetaQp::new(&s.phi_matrix(), n_cl + 4, None, params.nu, &params.qp)
            .unwrap()
            .solve(&cost)
            .unwrap();
        let theta = res.theta.to_vec();
        for j in 0..theta.len() {
            assert!(
                (theta[j] - direct.theta[j]).abs() < 1e-6,
                "{theta:?} vs {:?}",
                direct.theta
            );
        }
        assert!((res.b - direct.b).abs() < 1e-6);
    }

    /// One FQI iteration written out from the paper's equations, independently of
    /// fqi_iterations: min_u Q(s', u) by the servo, eq. 5, the targets, eq. 6.
    fn one_iteration_by_hand(s: &SampleSet, theta: &[f64], p: &FqiParams) -> (Vec<f64>, f64) {
        let n_cl = s.n_cl();
        let lambda: [f64; 4] = std::array::from_fn(|j| theta[n_cl + j]);
        let mut pred = Vec::new();
        let mut v = Vec::new();
        let mut g = Vec::new();
        let mut c = Vec::new();
        for tr in s.transitions() {
            pred.push(dot(&tr.phi, theta));
            let u = servo_action(&tr.next, &theta[..n_cl], &lambda, p.mode).unwrap();
            let mut phi_next = vec![0.0; n_cl + 4];
            crate::rollout::phi_into(&tr.next, &u, &mut phi_next).unwrap();
            v.push(dot(&phi_next, theta));
            g.push(if p.mask_terminal && tr.failure {
                0.0
            } else {
                p.gamma
            });
            c.push(tr.cost);
        }
        let ab = fit_alpha_bias(&pred, &v, &c, &g, p.nu * dot(theta, theta)).unwrap();
        let q: Vec<f64> = (0..c.len())
            .map(|i| c[i] + g[i] * (ab.alpha * v[i] + ab.b))
            .collect();
        let st = ThetaQp::new(&s.phi_matrix(), n_cl + 4, None, p.nu, &p.qp)
            .unwrap()
            .solve(&q)
            .unwrap();
        (st.theta, st.b)
    }

    #[test]
    fn one_iteration_matches_the_paper_equations_with_and_without_terminal_masking() {
        let mut src = SyntheticSource::new(SyntheticParams::default()).unwrap();
        let n_cl = src.n_cl();
        let base = samples(&mut src, &Theta::ones(n_cl), 6);
        assert!(base.transitions().iter().filter(|t| t.done).count() >= 6);
        // The same samples with the first `n` episode ends marked as failures, the others as
        // the horizon (a time limit).
        let with_failures = |n: usize| {
            let mut trs = base.transitions().to_vec();
            let mut ends = 0;
            for t in trs.iter_mut() {
                t.failure = t.done && ends < n;
                ends += t.done as usize;
            }
            SampleSet::new(n_cl, trs).unwrap()
        };
        let s = with_failures(3);
        let theta0 = Theta {
            w: vec![1.0, 0.5, 0.2, 2.0],
            lambda: [0.3, 1.0, 0.1, 0.5],
        };
        let mut thetas = Vec::new();
        for mask_terminal in [false, true] {
            let p = FqiParams {
                fqi_iters: 1,
                mask_terminal,
                ..FqiParams::default()
            };
            let res = fqi_iterations(&s, &theta0, &p).unwrap();
            let (theta, b) = one_iteration_by_hand(&s, &theta0.to_vec(), &p);
            let got = res.theta.to_vec();
            for j in 0..got.len() {
                assert!((got[j] - theta[j]).abs() < 1e-7, "{got:?} vs {theta:?}");
            }
            assert!((res.b - b).abs() < 1e-7);
            assert!(got.iter().all(|&t| t >= 0.0));
            thetas.push(got);
        }
        let diff: f64 = thetas[0]
            .iter()
            .zip(&thetas[1])
            .map(|(a, b)| (a - b).abs())
            .sum();
        assert!(
            diff > 1e-4,
            "masking terminal transitions should change the fit"
        );
        // Episodes that only reached the horizon keep their bootstrap: with no failure,
        // masking changes nothing (it used to drop gamma min_u Q(s', u) at t = T too).
        let horizon_only = with_failures(0);
        let fit = |mask_terminal| {
            let p = FqiParams {
                fqi_iters: 1,
                mask_terminal,
                ..FqiParams::default()
            };
            fqi_iterations(&horizon_only, &theta0, &p).unwrap().theta
        };
        assert_eq!(fit(true), fit(false));
    }

    #[test]
    fn fit_bias_variant_solves_with_the_bias_inside_the_target() {
        let mut src = SyntheticSource::new(SyntheticParams::default()).unwrap();
        let n_cl = src.n_cl();
        let s = samples(&mut src, &Theta::ones(n_cl), 4);
        let p = FqiParams {
            fqi_iters: 1,
            fit_bias: true,
            ..FqiParams::default()
        };
        let theta0 = Theta::ones(n_cl);
        let res = fqi_iterations(&s, &theta0, &p).unwrap();
        // by hand: Phi theta + b - (c + gamma (alpha V' + b)) = Phi theta + (1 - gamma) b - q0
        let t0 = theta0.to_vec();
        let lambda: [f64; 4] = std::array::from_fn(|j| t0[n_cl + j]);
        let (mut pred, mut v, mut c) = (Vec::new(), Vec::new(), Vec::new());
        for tr in s.transitions() {
            pred.push(dot(&tr.phi, &t0));
            let u = servo_action(&tr.next, &t0[..n_cl], &lambda, p.mode).unwrap();
            v.push(crate::rollout::phi_dot_theta(
                &tr.next,
                &t0[..n_cl],
                &lambda,
                &u,
            ));
            c.push(tr.cost);
        }
        let g = vec![p.gamma; c.len()];
        let ab = fit_alpha_bias(&pred, &v, &c, &g, p.nu * dot(&t0, &t0)).unwrap();
        let q0: Vec<f64> = (0..c.len())
            .map(|i| c[i] + p.gamma * ab.alpha * v[i])
            .collect();
        let beta = vec![1.0 - p.gamma; c.len()];
        let st = ThetaQp::new(&s.phi_matrix(), n_cl + 4, Some(&beta), p.nu, &p.qp)
            .unwrap()
            .solve(&q0)
            .unwrap();
        let got = res.theta.to_vec();
        for (g, t) in got.iter().zip(&st.theta) {
            assert!((g - t).abs() < 1e-7);
        }
        assert!((res.b - st.b).abs() < 1e-6);
        let plain = fqi_iterations(
            &s,
            &theta0,
            &FqiParams {
                fit_bias: false,
                ..p.clone()
            },
        )
        .unwrap();
        assert!(
            (plain.b - res.b).abs() > 1e-3,
            "fit_bias must change the fitted bias"
        );
    }

    #[test]
    fn sample_set_methods_reject_bad_lengths_and_values() {
        let mut src = SyntheticSource::new(SyntheticParams::default()).unwrap();
        let n_cl = src.n_cl();
        let s = samples(&mut src, &Theta::ones(n_cl), 2);
        let n = s.len();
        let theta = Theta::ones(n_cl).to_vec();
        let mut out = vec![0.0; n];
        s.next_values(&theta, BoxMode::Clip, &mut out).unwrap();
        s.predictions(&theta, &mut out).unwrap();
        let params = FqiParams::default();
        assert!(s.bellman_rmse(&theta, 0.0, &params).unwrap().is_finite());
        for bad in [&theta[..n_cl], &theta[..n_cl + 3], &[1.0; 2][..]] {
            assert!(matches!(
                s.next_values(bad, BoxMode::Clip, &mut out),
                Err(FqiError::Shape { .. })
            ));
            assert!(s.predictions(bad, &mut out).is_err());
            assert!(s.bellman_rmse(bad, 0.0, &params).is_err());
        }
        let mut long = vec![0.0; n + 1];
        assert!(s.next_values(&theta, BoxMode::Clip, &mut long).is_err());
        assert!(s.predictions(&theta, &mut out[..n - 1]).is_err());
        // A NaN weight reaches the servo's normal equations: an error, not V' from u = 0.
        let mut nan = theta.clone();
        nan[0] = f64::NAN;
        assert!(matches!(
            s.next_values(&nan, BoxMode::Clip, &mut out),
            Err(FqiError::Servo(_))
        ));
    }

    #[test]
    fn bad_samples_and_schedules_are_errors() {
        let mut src = SyntheticSource::new(SyntheticParams::default()).unwrap();
        let n_cl = src.n_cl();
        let s = samples(&mut src, &Theta::ones(n_cl), 1);
        let mut trs = s.transitions().to_vec();
        trs[0].phi.pop();
        assert!(SampleSet::new(4, trs.clone()).is_err());
        let mut trs = s.transitions().to_vec();
        trs[1].cost = f64::NAN;
        assert!(matches!(
            SampleSet::new(4, trs),
            Err(FqiError::NonFinite { .. })
        ));
        assert!(SampleSet::new(4, Vec::new()).is_err());
        assert!(fqi_iterations(&s, &Theta::ones(3), &FqiParams::default()).is_err());
        let bad_gamma = FqiParams {
            gamma: 1.0,
            ..FqiParams::default()
        };
        assert!(fqi_iterations(&s, &Theta::ones(4), &bad_gamma).is_err());
        let n = src.n_cl();
        let one_list = vec![Seeds::training(0, 10).unwrap()];
        assert!(Fqi::run(
            &mut src,
            &FqiParams::default(),
            &Theta::ones(n),
            &one_list,
            &Seeds::validation(),
            Progress::Hidden
        )
        .is_err());
        let short = vec![
            Seeds::training(0, 3).unwrap(),
            Seeds::training(1, 3).unwrap(),
        ];
        assert!(Fqi::run(
            &mut src,
            &FqiParams::default(),
            &Theta::ones(n),
            &short,
            &Seeds::validation(),
            Progress::Hidden
        )
        .is_err());
    }
}
