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
//! Everything an FQI iteration needs is in the precomputed [`crate::rollout::Transition`]s
//! (phi of the action taken and the servo terms of s and s'), so iterations do no feature or
//! Jacobian work.
//!
//! The variants of issue 22, each an [`FqiParams`] key that is off by default (the paper):
//! n-step or Monte-Carlo targets (`n_step`), a state-only baseline in Q (`state_baseline`,
//! [`crate::baseline`]), a proximal term toward the theta that gathered the samples (`prox`),
//! paired rollouts (`rollouts_per_state`), learning from all iterations' samples (`replay`),
//! the same initial states every iteration (`fixed_states`), selection on the rollouts'
//! own costs instead of validation (`select`) and fits held to the start's support
//! (`fixed_support`). Each sampling iteration records why FQI moved
//! theta ([`crate::diagnose`]).

use serde::{Deserialize, Serialize};
use vs_dynamics::servo::{BoxMode, Theta, ACTION_DIM};
use vs_protocol::{Episode, EvalStats, FromInput, Progress, Seeds};

use crate::baseline::FreeCoefficients;
use crate::diagnose::{diagnose, FqiDiagnostics};
use crate::learner::{self, Iteration, Learner};
pub use crate::params::{
    FqiParams, FqiSampling, FqiSelection, FqiStart, FqiTargets, Selection, ThetaInit,
};
use crate::qp::{dot, fit_alpha_bias, QpReport, ThetaQp};
use crate::rollout::{mix_seed, PolicySpec, Rollout, RolloutSource};
use crate::samples::{discount, rows_dot};
pub use crate::samples::{QFit, SampleSet};
use crate::{Checkpoints, FqiError};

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
    /// The state-only baseline's weights w (n_cl; empty without `state_baseline`).
    pub w: Vec<f64>,
    pub steps: Vec<FqiStepRecord>,
    /// Bellman residual (RMS) of the final (theta, b), with min_u Q under the final theta.
    pub bellman_rmse: f64,
    /// Seconds spent building the QP (once per sample set).
    pub qp_setup_time: f64,
}

impl FqiIterations {
    /// [`diagnose`] of this fit on the samples it was fitted to.
    pub fn diagnose(
        &self,
        samples: &SampleSet,
        params: &FqiParams,
    ) -> Result<FqiDiagnostics, FqiError> {
        let theta = self.theta.to_vec();
        let fit = QFit {
            theta: &theta,
            w: &self.w,
            b: self.b,
        };
        let alpha = self.steps.last().map_or(1.0, |s| s.alpha);
        diagnose(samples, &fit, alpha, params)
    }
}

/// The regression targets of one sample set: `q_t = cost_t + discount_t (alpha V_{boot_t} +
/// b)`, with `V_i = min_u Q(s'_i, u)` (one-step: cost c_t, discount g_t, boot t; n-step:
/// the discounted sum of the next n costs of the episode and the bootstrap at its last).
struct Targets {
    cost: Vec<f64>,
    discount: Vec<f64>,
    boot: Vec<usize>,
}

impl Targets {
    fn new(samples: &SampleSet, params: &FqiParams) -> Self {
        let trs = samples.transitions();
        let g: Vec<f64> = trs.iter().map(|t| discount(t, params)).collect();
        if params.targets.n_step == 1 {
            return Self {
                cost: trs.iter().map(|t| t.cost).collect(),
                discount: g,
                boot: (0..trs.len()).collect(),
            };
        }
        let ends = samples.episode_ends();
        let (mut cost, mut disc, mut boot) = (Vec::new(), Vec::new(), Vec::new());
        for (t, &end) in ends.iter().enumerate() {
            let last = end.min(t + params.targets.n_step - 1);
            // c = sum_{j=t..=last} gamma^(j-t) c_j; the bootstrap is discounted by
            // gamma^(last-t) times the last transition's own discount g (0 if masked)
            let (mut c, mut scale) = (0.0, 1.0);
            for (j, tr) in trs.iter().enumerate().take(last + 1).skip(t) {
                c += scale * tr.cost;
                if j < last {
                    scale *= params.gamma;
                }
            }
            cost.push(c);
            disc.push(scale * g[last]);
            boot.push(last);
        }
        Self {
            cost,
            discount: disc,
            boot,
        }
    }
}

/// K FQI iterations (the paper's inner loop) on precomputed samples, starting from `theta0`.
pub fn fqi_iterations(
    samples: &SampleSet,
    theta0: &Theta,
    params: &FqiParams,
) -> Result<FqiIterations, FqiError> {
    fqi_iterations_within(samples, theta0, None, params)
}

/// [`fqi_iterations`] with the feature weights outside `support` (one flag per term; `None`:
/// every term) held at 0 in every fit; lambda is always free.
pub fn fqi_iterations_within(
    samples: &SampleSet,
    theta0: &Theta,
    support: Option<&[bool]>,
    params: &FqiParams,
) -> Result<FqiIterations, FqiError> {
    params.validate()?;
    let n_cl = samples.n_cl();
    theta0.validate(n_cl)?;
    if let Some(sup) = support {
        if sup.len() != n_cl {
            return Err(FqiError::shape(
                "FQI: support (one flag per term)",
                n_cl,
                sup.len(),
            ));
        }
    }
    let frozen: Vec<usize> =
        support.map_or_else(Vec::new, |sup| (0..n_cl).filter(|&j| !sup[j]).collect());
    let n = samples.len();
    let n_params = n_cl + ACTION_DIM;
    let targets = Targets::new(samples, params);
    let mut phi = samples.phi_matrix();
    // A frozen term's column is 0, so the data cannot ask for its weight; the ridge (or, at
    // nu = 0, the explicit reset after each fit) keeps it at 0.
    for row in phi.chunks_exact_mut(n_params) {
        for &j in &frozen {
            row[j] = 0.0;
        }
    }
    let mut start = theta0.to_vec();
    for &j in &frozen {
        start[j] = 0.0;
    }
    // The bias alone is the QP's own; a baseline or a proximal term is eliminated / appended
    // around it (crate::baseline).
    let (psi, psi_next) = if params.targets.state_baseline {
        (samples.psi_matrix(false), samples.psi_matrix(true))
    } else {
        (Vec::new(), Vec::new())
    };
    let theta_prev = start.clone();
    let prox_rows = if params.start.prox > 0.0 { n_params } else { 0 };
    let free = if params.targets.state_baseline || prox_rows > 0 {
        Some(FreeCoefficients::new(&psi, n, params.nu)?)
    } else {
        None
    };
    let prox_scale = (n as f64 * params.start.prox).sqrt();
    let mut qp = match &free {
        None => ThetaQp::new(&phi, n_params, None, params.nu, &params.qp)?,
        Some(fc) => {
            let mut rows = fc.eliminate_columns(&phi, n_params);
            for j in 0..prox_rows {
                rows.extend((0..n_params).map(|k| if k == j { prox_scale } else { 0.0 }));
            }
            let total = fc.rows() + prox_rows;
            // The data rows keep their (already eliminated) bias column; the rest have none.
            let beta: Vec<f64> = (0..total).map(|i| if i < n { 1.0 } else { 0.0 }).collect();
            // 1/total |.|^2 + nu' |theta|^2 is (n / total) times the problem's objective
            let nu = params.nu * n as f64 / total as f64;
            ThetaQp::new(&rows, n_params, Some(&beta), nu, &params.qp)?
        }
    };
    drop(phi);

    let mut theta = start;
    let mut w = vec![0.0; psi.len() / n.max(1)];
    let mut b = 0.0;
    let (mut pred, mut vnext, mut q) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    let (mut base, mut base_next) = (vec![0.0; n], vec![0.0; n]);
    let mut vboot = vec![0.0; n];
    let mut steps = Vec::with_capacity(params.fqi_iters);
    for _k in 0..params.fqi_iters {
        // min_u Q(s', u) under the current theta, in closed form through the servo
        samples.next_values(&theta, params.mode, &mut vnext)?;
        samples.predictions(&theta, &mut pred)?;
        if !w.is_empty() {
            rows_dot(&psi, &w, &mut base);
            rows_dot(&psi_next, &w, &mut base_next);
            for i in 0..n {
                pred[i] += base[i];
                vnext[i] += base_next[i];
            }
        }
        for i in 0..n {
            vboot[i] = vnext[targets.boot[i]];
        }
        // eq. 5: alpha >= 0 and b of both the current and the target Q
        let reg = params.nu * (dot(&theta, &theta) + dot(&w, &w));
        let ab = fit_alpha_bias(&pred, &vboot, &targets.cost, &targets.discount, reg)?;
        theta.iter_mut().for_each(|t| *t *= ab.alpha);
        w.iter_mut().for_each(|t| *t *= ab.alpha);
        for i in 0..n {
            q[i] = targets.cost[i] + targets.discount[i] * (ab.alpha * vboot[i] + ab.b);
        }
        // eq. 6: theta >= 0 and b (and w) of the current Q against the fixed targets
        let (step, fit_rmse) = match &free {
            None => {
                let step = qp.solve(&q)?;
                let data_term = step.report.objective - params.nu * dot(&step.theta, &step.theta);
                (step, data_term.max(0.0).sqrt())
            }
            Some(fc) => {
                let mut qe = fc.eliminate(&q);
                qe.extend(theta_prev.iter().take(prox_rows).map(|t| prox_scale * t));
                let mut step = qp.solve(&qe)?;
                let mut r = q.clone();
                samples.predictions(&step.theta, &mut pred)?;
                for i in 0..n {
                    r[i] -= pred[i];
                }
                let (bias, weights) = fc.coefficients(&r);
                rows_dot(&psi, &weights, &mut base);
                let sq: f64 = (0..n).map(|i| (base[i] + bias - r[i]).powi(2)).sum();
                step.b = bias;
                w = weights;
                (step, (sq / n as f64).sqrt())
            }
        };
        theta = step.theta;
        for &j in &frozen {
            theta[j] = 0.0;
        }
        b = step.b;
        steps.push(FqiStepRecord {
            alpha: ab.alpha,
            b_half: ab.b,
            alpha_clamped: ab.alpha_clamped,
            bellman_rmse: ab.bellman_rmse,
            b,
            fit_rmse,
            qp: step.report,
        });
    }
    let q_fit = QFit {
        theta: &theta,
        w: &w,
        b,
    };
    let bellman_rmse = samples.bellman_rmse_of(&q_fit, params)?;
    Ok(FqiIterations {
        theta: Theta::from_slice(&theta)?,
        b,
        w,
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
    /// Noise-free validation cost of `theta` (none when FQI selects on its rollouts).
    #[serde(default)]
    pub validation: Option<EvalStats>,
    /// Mean total cost of the noisy training rollouts (none for the final record).
    pub train_mean_cost: Option<f64>,
    /// Number of transitions FQI learned from.
    pub n_samples: usize,
    /// The K FQI iterations run on those samples (empty for the final record).
    pub fqi: Vec<FqiStepRecord>,
    /// Bellman residual of the theta FQI returned (none for the final record).
    pub bellman_rmse: Option<f64>,
    /// Why FQI moved theta as it did, on these samples (none for the final record and in
    /// records written before the diagnostics existed).
    #[serde(default)]
    pub diagnostics: Option<FqiDiagnostics>,
}

/// What the selection compares for a record: its validation mean cost, or, without one, the
/// mean cost of its training rollouts (infinite for a record with neither).
pub fn selection_score(r: &IterationRecord) -> f64 {
    match &r.validation {
        Some(v) => v.mean,
        None => r.train_mean_cost.unwrap_or(f64::INFINITY),
    }
}

/// The protocol's choice among the recorded thetas: the lowest [`selection_score`] (the
/// first of equals).
pub fn best_index(history: &[IterationRecord]) -> usize {
    learner::best(history, selection_score)
}

/// Everything FQI produced.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FqiResult {
    /// The theta with the lowest validation mean cost over the S + 1 evaluations (or the
    /// lowest rollout cost, selecting on rollouts).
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

/// FQI's side of the shared outer loop ([`crate::learner`]): one sampling iteration is the
/// noisy rollouts of the current theta, then K FQI iterations on their samples (or on the
/// replay pool).
struct FqiLearner<'a> {
    params: &'a FqiParams,
    n_cl: usize,
    /// The theta the next sampling iteration gathers with.
    theta: Theta,
    /// Replay's sample pool (every iteration's samples so far).
    pool: Option<SampleSet>,
    /// With `fixed_support`, the terms the run's start weights above 0.
    support: Option<Vec<bool>>,
    bar: indicatif::ProgressBar,
}

impl Learner for FqiLearner<'_> {
    type Record = IterationRecord;
    type Checkpoint = FqiCheckpoint;
    const LISTS: &'static str = "FQI: training episode lists (one per sampling iteration)";
    const EPISODES: &'static str = "FQI: training episodes per sampling iteration";

    fn iterations(&self) -> usize {
        self.params.sampling_iters
    }

    fn episodes_per_iteration(&self) -> usize {
        self.params.rollouts_per_iter
    }

    fn validates(&self) -> bool {
        self.params.selection.select == Selection::Validation
    }

    fn mode(&self) -> BoxMode {
        self.params.mode
    }

    fn theta(&self) -> Result<Theta, FqiError> {
        Ok(self.theta.clone())
    }

    fn iterate(&mut self, it: Iteration<'_>) -> Result<IterationRecord, FqiError> {
        let (params, s, validation) = (self.params, it.index, it.validation);
        if let Some(v) = &validation {
            tracing::info!(
                sampling_iter = s,
                validation_cost = v.mean,
                "FQI validation"
            );
        }
        let rollouts = Fqi::sample(it.source, params, s, &self.theta, it.episodes)?;
        let train_mean_cost =
            rollouts.iter().map(|r| r.total_cost).sum::<f64>() / rollouts.len() as f64;
        // FQI learns from this iteration's samples (the paper), or from all so far (replay).
        let mut samples = SampleSet::from_rollouts(self.n_cl, rollouts)?;
        if params.sampling.replay {
            samples = samples.after(self.pool.take())?;
        }
        let inner = fqi_iterations_within(&samples, &self.theta, self.support.as_deref(), params)?;
        let diagnostics = inner.diagnose(&samples, params)?;
        let record = IterationRecord {
            sampling_iter: s,
            theta: std::mem::replace(&mut self.theta, inner.theta),
            validation,
            train_mean_cost: Some(train_mean_cost),
            n_samples: samples.len(),
            fqi: inner.steps,
            bellman_rmse: Some(inner.bellman_rmse),
            diagnostics: Some(diagnostics),
        };
        if params.sampling.replay {
            self.pool = Some(samples);
        }
        self.bar.inc(1);
        Ok(record)
    }

    fn checkpoint(&self, history: &[IterationRecord]) -> FqiCheckpoint {
        FqiCheckpoint {
            history: history.to_vec(),
            theta: self.theta.clone(),
        }
    }

    fn last(&mut self, validation: Option<EvalStats>) -> Result<IterationRecord, FqiError> {
        self.bar.inc(1);
        Ok(IterationRecord {
            sampling_iter: self.params.sampling_iters,
            theta: self.theta.clone(),
            validation,
            train_mean_cost: None,
            n_samples: 0,
            fqi: Vec::new(),
            bellman_rmse: None,
            diagnostics: None,
        })
    }

    fn score(record: &IterationRecord) -> f64 {
        selection_score(record)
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
        let mut learner = FqiLearner {
            params,
            n_cl,
            theta: theta0.clone(),
            pool: None,
            support: params
                .start
                .fixed_support
                .then(|| theta0.w.iter().map(|&w| w > 0.0).collect()),
            bar: progress.bar(params.sampling_iters as u64 + 1, "FQI sampling iterations"),
        };
        learner::check_schedule(&learner, train_episodes_per_iter)?;
        let mut history = Vec::with_capacity(params.sampling_iters + 1);
        if let Some(cp) = ckpt.resume.take() {
            cp.check(params, n_cl)?;
            learner.bar.inc(cp.history.len() as u64);
            (history, learner.theta) = (cp.history, cp.theta);
            // Replay's sample pool is gathered again from the recorded thetas (rollouts are
            // deterministic in theta and the fixed seeds).
            if params.sampling.replay {
                for (s, rec) in history.iter().enumerate() {
                    let rollouts =
                        Self::sample(source, params, s, &rec.theta, &train_episodes_per_iter[s])?;
                    learner.pool =
                        Some(SampleSet::from_rollouts(n_cl, rollouts)?.after(learner.pool)?);
                }
            }
        }
        let (history, best_index) = learner::run(
            &mut learner,
            source,
            train_episodes_per_iter,
            validation,
            history,
            &mut ckpt,
        )?;
        learner.bar.finish_and_clear();
        Ok(FqiResult {
            best_theta: history[best_index].theta.clone(),
            best_validation_cost: selection_score(&history[best_index]),
            best_index,
            history,
        })
    }

    /// The noisy rollouts of sampling iteration `s` from `theta`: with paired rollouts the
    /// first `rollouts_per_iter / k` initial states, each under k noise streams.
    fn sample(
        source: &mut dyn RolloutSource,
        params: &FqiParams,
        s: usize,
        theta: &Theta,
        episodes: &[Episode],
    ) -> Result<Vec<Rollout>, FqiError> {
        let policy = PolicySpec::Servo {
            theta: theta.clone(),
            mode: params.mode,
        };
        let k = params.sampling.rollouts_per_state;
        let states = &episodes[..episodes.len() / k];
        let noise_seed = params.noise_seed.wrapping_add(s as u64);
        let mut rollouts = Vec::with_capacity(episodes.len());
        for r in 0..k {
            let seed = if r == 0 {
                noise_seed
            } else {
                mix_seed(noise_seed, r as u64)
            };
            let batch = source.rollouts(&policy, params.noise_std, seed, states, true)?;
            if batch.len() != states.len() {
                return Err(FqiError::shape(
                    "FQI: rollouts returned by the source",
                    states.len(),
                    batch.len(),
                ));
            }
            rollouts.extend(batch);
        }
        Ok(rollouts)
    }

    /// [`Fqi::run`] on the project's fixed seeds ([`Seeds::training_schedule`],
    /// [`Seeds::validation_from`] of `validation_offset` and `validation_episodes`; with
    /// `learn_on_validation` the validation episodes are the training episodes too).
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
        let validation = Seeds::validation_from(
            params.selection.validation_offset,
            params.selection.validation_episodes,
        )?;
        let (off, n) = (params.sampling.state_offset, params.rollouts_per_iter);
        let train = if params.selection.learn_on_validation {
            // Noise-free rollouts of the validated theta on the validation episodes: the
            // validation's own trajectories (`FqiParams::learn_on_validation`).
            vec![validation.clone(); params.sampling_iters]
        } else if params.sampling.fixed_states {
            vec![Seeds::training(off, n)?; params.sampling_iters]
        } else {
            Seeds::training_schedule(off, params.sampling_iters, n)?
        };
        Self::run_checkpointed(source, params, theta0, &train, &validation, progress, ckpt)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rollout::{evaluate, SyntheticParams, SyntheticSource};
    use vs_dynamics::servo::{servo_action, BoxMode};
    use vs_protocol::CarSet;
    use vs_protocol::InputError;

    pub(super) fn samples(src: &mut SyntheticSource, theta: &Theta, n_eps: u64) -> SampleSet {
        let eps: Vec<Episode> = (0..n_eps)
            .map(|i| Episode::new(CarSet::Train, 50 + i))
            .collect();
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
        let initial = res.history[0].validation.as_ref().unwrap().mean;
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
        for set in CarSet::ALL {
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
            .map(|r| r.validation.as_ref().unwrap().mean)
            .fold(f64::INFINITY, f64::min);
        assert_eq!(res.best_validation_cost, min);
    }

    /// `validation_episodes` sets how many of the protocol's validation episodes score each
    /// candidate: the start's first 10 costs are the shared validation's, the selection is
    /// the argmin over the longer set, and an empty or overlong set is refused.
    #[test]
    fn fqi_validates_each_candidate_on_its_validation_episodes() {
        let mut src = SyntheticSource::new(SyntheticParams::default()).unwrap();
        let n_cl = src.n_cl();
        let params = FqiParams {
            selection: FqiSelection {
                validation_episodes: 25,
                ..Default::default()
            },
            ..FqiParams::default()
        };
        let ones = Theta::ones(n_cl);
        let res = Fqi::run_protocol(&mut src, &params, &ones, Progress::Hidden).unwrap();
        for rec in &res.history {
            assert_eq!(rec.validation.as_ref().unwrap().costs.len(), 25);
        }
        let shared = evaluate(
            &mut src,
            &PolicySpec::Servo {
                theta: ones.clone(),
                mode: params.mode,
            },
            &Seeds::validation(),
        )
        .unwrap();
        let start = res.history[0].validation.as_ref().unwrap();
        assert_eq!(start.costs[..Seeds::N_VALIDATION], shared.costs[..]);
        assert_ne!(start.mean, shared.mean);
        let min = res
            .history
            .iter()
            .map(|r| r.validation.as_ref().unwrap().mean)
            .fold(f64::INFINITY, f64::min);
        assert_eq!(res.best_validation_cost, min);
        for n in [0, Seeds::MAX_VALIDATION + 1] {
            let bad = FqiParams {
                selection: FqiSelection {
                    validation_episodes: n,
                    ..Default::default()
                },
                ..FqiParams::default()
            };
            let err = Fqi::run_protocol(&mut src, &bad, &ones, Progress::Hidden).unwrap_err();
            assert!(err.to_string().contains("validation_episodes"), "{err}");
        }
    }

    /// Learning on the validation rollouts: every sampling iteration's samples are the
    /// noise-free trajectories its validation flew (the same costs, episode by episode, on
    /// the offset validation episodes), and the settings that would break that are refused.
    #[test]
    fn fqi_learning_on_validation_fits_the_validation_trajectories() {
        let mut src = SyntheticSource::new(SyntheticParams::default()).unwrap();
        let n_cl = src.n_cl();
        let params = FqiParams {
            noise_std: 0.0,
            rollouts_per_iter: 12,
            selection: FqiSelection {
                learn_on_validation: true,
                validation_episodes: 12,
                validation_offset: 30,
                ..Default::default()
            },
            ..FqiParams::default()
        };
        let ones = Theta::ones(n_cl);
        let res = Fqi::run_protocol(&mut src, &params, &ones, Progress::Hidden).unwrap();
        let episodes = Seeds::validation_from(30, 12).unwrap();
        for rec in &res.history[..params.sampling_iters] {
            let v = rec.validation.as_ref().unwrap();
            let flown = src
                .rollouts(
                    &PolicySpec::Servo {
                        theta: rec.theta.clone(),
                        mode: params.mode,
                    },
                    0.0,
                    params.noise_seed,
                    &episodes,
                    true,
                )
                .unwrap();
            let costs: Vec<f64> = flown.iter().map(|r| r.total_cost).collect();
            assert_eq!(v.costs, costs);
            assert_eq!(rec.train_mean_cost, Some(v.mean));
            assert_eq!(
                rec.n_samples,
                flown.iter().map(|r| r.transitions.len()).sum::<usize>()
            );
        }
        assert_ne!(res.history[1].theta, ones, "FQI did not refit");
        let refused = [
            FqiParams {
                noise_std: 0.2,
                ..params.clone()
            },
            FqiParams {
                rollouts_per_iter: 10,
                ..params.clone()
            },
            FqiParams {
                rollouts_per_iter: 12,
                sampling: FqiSampling {
                    rollouts_per_state: 2,
                    ..params.sampling.clone()
                },
                ..params.clone()
            },
            FqiParams {
                selection: FqiSelection {
                    select: Selection::Rollouts,
                    ..params.selection.clone()
                },
                ..params.clone()
            },
            FqiParams {
                sampling: FqiSampling {
                    state_offset: 3,
                    ..params.sampling.clone()
                },
                ..params.clone()
            },
        ];
        for bad in refused {
            let err = Fqi::run_protocol(&mut src, &bad, &ones, Progress::Hidden).unwrap_err();
            assert!(err.to_string().contains("learn_on_validation"), "{err}");
        }
        let beyond = FqiParams {
            selection: FqiSelection {
                validation_offset: Seeds::MAX_VALIDATION - 11,
                ..params.selection.clone()
            },
            ..params
        };
        let err = Fqi::run_protocol(&mut src, &beyond, &ones, Progress::Hidden).unwrap_err();
        assert!(err.to_string().contains("validation_offset"), "{err}");
    }

    /// A protocol run that hands its checkpoints, as JSON (the pipeline stores them so), back.
    pub(super) fn run_saving(
        src: &mut dyn RolloutSource,
        params: &FqiParams,
        theta0: &Theta,
    ) -> (FqiResult, Vec<String>) {
        let (r, saved) = Checkpoints::collect_json(|ckpt| {
            Fqi::run_protocol_checkpointed(src, params, theta0, Progress::Hidden, ckpt)
        });
        (r.unwrap(), saved)
    }

    /// `r` with the QP's wall-clock solve times zeroed (the only field a rerun may change).
    pub(super) fn without_times(mut r: FqiResult) -> FqiResult {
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
        // Through JSON, as the pipeline stores it: theta and costs must round-trip bitwise.
        let (full, saved) = run_saving(&mut src, &params, &theta0);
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
            g.push(if p.targets.mask_terminal && tr.failure {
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
                targets: FqiTargets {
                    mask_terminal,
                    ..Default::default()
                },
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
                targets: FqiTargets {
                    mask_terminal,
                    ..Default::default()
                },
                ..FqiParams::default()
            };
            fqi_iterations(&horizon_only, &theta0, &p).unwrap().theta
        };
        assert_eq!(fit(true), fit(false));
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
                Err(FqiError::Input(InputError::Shape { .. }))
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
            Err(FqiError::Input(InputError::NonFinite { .. }))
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

#[cfg(test)]
mod variant_tests {
    //! The Q-function variants of issue 22: n-step targets, the state-only baseline, the
    //! proximal term, paired rollouts, a fixed support, and the diagnostics recorded per
    //! sampling iteration.
    use super::tests::{run_saving, samples, without_times};
    use super::*;
    use crate::diagnose::{correlation, discounted_returns};
    use crate::rollout::phi_dot_theta;
    use crate::rollout::{RolloutRequest, SyntheticParams, SyntheticSource, Transition};
    use vs_dynamics::servo::servo_action;

    #[test]
    fn n_step_targets_sum_the_episode_costs_and_bootstrap_at_the_cut() {
        let mut src = SyntheticSource::new(SyntheticParams::default()).unwrap();
        let n_cl = src.n_cl();
        let s = samples(&mut src, &Theta::ones(n_cl), 4);
        let trs = s.transitions();
        let ends = s.episode_ends();
        assert!(
            ends.windows(2).filter(|w| w[0] != w[1]).count() == 3,
            "4 episodes"
        );
        for (n_step, mask_terminal) in [(1, false), (3, false), (3, true), (1000, true)] {
            let p = FqiParams {
                targets: FqiTargets {
                    n_step,
                    mask_terminal,
                    ..Default::default()
                },
                ..FqiParams::default()
            };
            let t = Targets::new(&s, &p);
            for (i, &end) in ends.iter().enumerate() {
                let last = (i + n_step - 1).min(end);
                let c: f64 = (i..=last)
                    .map(|j| p.gamma.powi((j - i) as i32) * trs[j].cost)
                    .sum();
                let g_last = if mask_terminal && trs[last].failure {
                    0.0
                } else {
                    p.gamma
                };
                let g = p.gamma.powi((last - i) as i32) * g_last;
                assert_eq!(t.boot[i], last);
                assert!((t.cost[i] - c).abs() < 1e-9 * c.abs().max(1.0));
                assert!((t.discount[i] - g).abs() < 1e-12);
            }
        }
        // n >= the horizon: the Monte-Carlo return (plus the bootstrap at the episode's end)
        let mc = Targets::new(
            &s,
            &FqiParams {
                targets: FqiTargets {
                    n_step: 1000,
                    ..Default::default()
                },
                ..FqiParams::default()
            },
        );
        let ret = discounted_returns(&s, 0.9);
        for (c, r) in mc.cost.iter().zip(&ret) {
            assert!((c - r).abs() < 1e-9 * r.abs().max(1.0));
        }
    }

    /// The KKT conditions of `min_{theta >= 0, w, b} 1/N |Phi theta + Psi w + b - q|^2 +
    /// nu |theta|^2 + nu |w|^2 (+ prox |theta - theta0|^2)` at FQI's solution, with q the
    /// first iteration's targets written out by hand.
    #[test]
    fn the_state_baseline_and_prox_fits_are_the_optimum_of_their_qp() {
        let mut src = SyntheticSource::new(SyntheticParams::default()).unwrap();
        let n_cl = src.n_cl();
        let s = samples(&mut src, &Theta::ones(n_cl), 6);
        let theta0 = Theta {
            w: vec![1.0, 0.5, 0.2, 2.0],
            lambda: [0.3, 1.0, 0.1, 0.5],
        };
        for (state_baseline, prox) in [(true, 0.0), (false, 0.5), (true, 0.5)] {
            let p = FqiParams {
                fqi_iters: 1,
                targets: FqiTargets {
                    state_baseline,
                    ..Default::default()
                },
                start: FqiStart {
                    prox,
                    ..Default::default()
                },
                ..FqiParams::default()
            };
            let res = fqi_iterations(&s, &theta0, &p).unwrap();
            assert_eq!(res.w.len(), if state_baseline { n_cl } else { 0 });
            // targets of iteration 1 by hand (w = 0 at the start)
            let t0 = theta0.to_vec();
            let lambda: [f64; 4] = std::array::from_fn(|j| t0[n_cl + j]);
            let (mut pred, mut v, mut c) = (Vec::new(), Vec::new(), Vec::new());
            for tr in s.transitions() {
                pred.push(dot(&tr.phi, &t0));
                let u = servo_action(&tr.next, &t0[..n_cl], &lambda, p.mode).unwrap();
                v.push(phi_dot_theta(&tr.next, &t0[..n_cl], &lambda, &u));
                c.push(tr.cost);
            }
            let g = vec![p.gamma; c.len()];
            let ab = fit_alpha_bias(&pred, &v, &c, &g, p.nu * dot(&t0, &t0)).unwrap();
            let q: Vec<f64> = (0..c.len())
                .map(|i| c[i] + p.gamma * (ab.alpha * v[i] + ab.b))
                .collect();
            let theta = res.theta.to_vec();
            let psi = s.psi_matrix(false);
            let n = s.len() as f64;
            let r: Vec<f64> = s
                .transitions()
                .iter()
                .enumerate()
                .map(|(i, tr)| {
                    let base = if res.w.is_empty() {
                        0.0
                    } else {
                        dot(&psi[i * n_cl..(i + 1) * n_cl], &res.w)
                    };
                    dot(&tr.phi, &theta) + base + res.b - q[i]
                })
                .collect();
            let scale = q.iter().map(|x| x.abs()).fold(0.0, f64::max);
            assert!(r.iter().sum::<f64>().abs() / n < 1e-6 * scale, "d/db");
            for k in 0..res.w.len() {
                let gk: f64 = (0..r.len()).map(|i| psi[i * n_cl + k] * r[i]).sum::<f64>() / n
                    + p.nu * res.w[k];
                assert!(gk.abs() < 1e-5 * scale, "d/dw_{k} = {gk}");
            }
            for j in 0..theta.len() {
                let gj: f64 = s
                    .transitions()
                    .iter()
                    .zip(&r)
                    .map(|(tr, ri)| tr.phi[j] * ri)
                    .sum::<f64>()
                    / n
                    + p.nu * theta[j]
                    + p.start.prox * (theta[j] - t0[j]);
                assert!(gj > -1e-5 * scale, "d/dtheta_{j} = {gj} < 0");
                if theta[j] > 1e-6 {
                    assert!(gj.abs() < 1e-5 * scale, "theta_{j} > 0 but d/dtheta = {gj}");
                }
            }
        }
        // A huge proximal weight keeps theta where the samples were gathered.
        let p = FqiParams {
            fqi_iters: 1,
            start: FqiStart {
                prox: 1e8,
                ..Default::default()
            },
            ..FqiParams::default()
        };
        let res = fqi_iterations(&s, &theta0, &p).unwrap();
        for (a, b) in res.theta.to_vec().iter().zip(theta0.to_vec()) {
            assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        }
    }

    /// Holding terms at 0 is FQI on the sample set without those terms: the same weights on
    /// the rest, the same lambda and b (with and without the proximal term).
    #[test]
    fn fqi_within_a_support_is_fqi_on_the_samples_without_the_other_terms() {
        let mut src = SyntheticSource::new(SyntheticParams::default()).unwrap();
        let n_cl = src.n_cl();
        assert_eq!(n_cl, 4);
        let s = samples(&mut src, &Theta::ones(n_cl), 6);
        let support = [true, false, true, true];
        let keep = |v: &[f64]| -> Vec<f64> {
            v.iter()
                .enumerate()
                .filter(|(j, _)| *j >= n_cl || support[*j])
                .map(|(_, x)| *x)
                .collect()
        };
        let reduced: Vec<Transition> = s
            .transitions()
            .iter()
            .map(|t| Transition {
                phi: keep(&t.phi),
                state: [0, 2, 3].map(|k| t.state[k]).to_vec(),
                next: [0, 2, 3].map(|k| t.next[k]).to_vec(),
                ..t.clone()
            })
            .collect();
        let reduced = SampleSet::new(3, reduced).unwrap();
        let theta0 = Theta {
            w: vec![1.0, 0.5, 0.2, 2.0],
            lambda: [0.3, 1.0, 0.1, 0.5],
        };
        let theta0_reduced = Theta::from_slice(&keep(&theta0.to_vec())).unwrap();
        for prox in [0.0, 0.5] {
            let p = FqiParams {
                fqi_iters: 3,
                start: FqiStart {
                    prox,
                    ..Default::default()
                },
                ..FqiParams::default()
            };
            let full = fqi_iterations_within(&s, &theta0, Some(&support), &p).unwrap();
            let alone = fqi_iterations(&reduced, &theta0_reduced, &p).unwrap();
            assert_eq!(full.theta.w[1], 0.0);
            let (a, b) = (keep(&full.theta.to_vec()), alone.theta.to_vec());
            let scale = b.iter().fold(0.0_f64, |m, x| m.max(x.abs()));
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() < 1e-6 * scale, "{a:?} vs {b:?}");
            }
            assert!((full.b - alone.b).abs() < 1e-6 * alone.b.abs().max(1.0));
            // without the support the frozen term does get weight on these samples
            let free = fqi_iterations(&s, &theta0, &p).unwrap();
            assert!(free.theta.w[1] > 0.0, "{:?}", free.theta.w);
        }
        assert!(
            fqi_iterations_within(&s, &theta0, Some(&support[..3]), &FqiParams::default()).is_err()
        );
    }

    /// `fixed_support` keeps every theta of a run on the start's support, even when the
    /// terms left out are the ones FQI would weight.
    #[test]
    fn a_run_with_fixed_support_never_weights_the_terms_its_start_leaves_out() {
        let mut src = SyntheticSource::new(SyntheticParams::default()).unwrap();
        let n_cl = src.n_cl();
        let targets = src.target_channels();
        let mut theta0 = Theta::ones(n_cl);
        for k in targets.clone() {
            theta0.w[k] = 0.0;
        }
        for fixed_support in [false, true] {
            let params = FqiParams {
                start: FqiStart {
                    fixed_support,
                    ..Default::default()
                },
                ..FqiParams::default()
            };
            let res = Fqi::run_protocol(&mut src, &params, &theta0, Progress::Hidden).unwrap();
            let on_targets = res.history[1..]
                .iter()
                .map(|r| r.theta.w[targets.clone()].iter().sum::<f64>())
                .fold(0.0, f64::max);
            if fixed_support {
                assert_eq!(on_targets, 0.0);
            } else {
                assert!(
                    on_targets > 0.0,
                    "FQI left the target channels alone anyway"
                );
            }
        }
    }

    /// Records which episodes and noise seeds each rollout call got.
    struct Recording {
        inner: SyntheticSource,
        calls: Vec<(Vec<u64>, u64)>,
    }

    impl RolloutSource for Recording {
        fn n_cl(&self) -> usize {
            self.inner.n_cl()
        }
        fn run_rollouts(&mut self, req: RolloutRequest<'_>) -> Result<Vec<Rollout>, FqiError> {
            if req.record {
                self.calls.push((
                    req.episodes.iter().map(|e| e.seed).collect(),
                    req.noise_seed,
                ));
            }
            self.inner.run_rollouts(req)
        }
    }

    #[test]
    fn paired_rollouts_repeat_each_initial_state_with_fresh_noise() {
        let mut src = Recording {
            inner: SyntheticSource::new(SyntheticParams::default()).unwrap(),
            calls: Vec::new(),
        };
        let n_cl = src.n_cl();
        let p = FqiParams {
            fqi_iters: 2,
            sampling: FqiSampling {
                rollouts_per_state: 2,
                ..Default::default()
            },
            ..FqiParams::default()
        };
        let res = Fqi::run_protocol(&mut src, &p, &Theta::ones(n_cl), Progress::Hidden).unwrap();
        assert_eq!(src.calls.len(), 2 * p.sampling_iters);
        for (s, pair) in src.calls.chunks(2).enumerate() {
            let train: Vec<u64> = Seeds::training(s, 5)
                .unwrap()
                .iter()
                .map(|e| e.seed)
                .collect();
            assert_eq!(pair[0].0, train);
            assert_eq!(pair[1].0, train);
            assert_eq!(pair[0].1, p.noise_seed + s as u64);
            assert_ne!(pair[0].1, pair[1].1);
        }
        // The same initial states, other actions: the first transitions share their state.
        assert!(res.history[0].n_samples > 0);
        let bad = FqiParams {
            sampling: FqiSampling {
                rollouts_per_state: 3,
                ..Default::default()
            },
            ..FqiParams::default()
        };
        assert!(bad.validate().is_err(), "3 does not divide 10");
        // With one rollout per state the calls are the paper's: one per iteration, all seeds.
        src.calls.clear();
        Fqi::run_protocol(
            &mut src,
            &FqiParams::default(),
            &Theta::ones(n_cl),
            Progress::Hidden,
        )
        .unwrap();
        assert_eq!(src.calls.len(), 2);
        assert_eq!(src.calls[0].0.len(), 10);
        // An offset moves the schedule to later iterations' initial states, the noise stays.
        src.calls.clear();
        let shifted = FqiParams {
            sampling: FqiSampling {
                state_offset: 7,
                ..Default::default()
            },
            ..FqiParams::default()
        };
        Fqi::run_protocol(&mut src, &shifted, &Theta::ones(n_cl), Progress::Hidden).unwrap();
        for (s, call) in src.calls.iter().enumerate() {
            let want: Vec<u64> = Seeds::training(7 + s, 10)
                .unwrap()
                .iter()
                .map(|e| e.seed)
                .collect();
            assert_eq!(call.0, want);
            assert_eq!(call.1, shifted.noise_seed + s as u64);
        }
        let too_far = FqiParams {
            sampling: FqiSampling {
                state_offset: 99,
                ..Default::default()
            },
            ..FqiParams::default()
        };
        assert!(
            too_far.validate().is_err(),
            "iterations 99 and 100 of 0..100"
        );
        assert!(FqiParams {
            sampling: FqiSampling {
                state_offset: 98,
                ..Default::default()
            },
            ..FqiParams::default()
        }
        .validate()
        .is_ok());
    }

    #[test]
    fn selecting_on_rollouts_runs_no_validation_and_picks_the_cheapest_iteration() {
        let mut src = Recording {
            inner: SyntheticSource::new(SyntheticParams::default()).unwrap(),
            calls: Vec::new(),
        };
        let n_cl = src.n_cl();
        let p = FqiParams {
            sampling_iters: 4,
            fqi_iters: 2,
            selection: FqiSelection {
                select: Selection::Rollouts,
                ..Default::default()
            },
            sampling: FqiSampling {
                fixed_states: true,
                ..Default::default()
            },
            ..FqiParams::default()
        };
        let res = Fqi::run_protocol(&mut src, &p, &Theta::ones(n_cl), Progress::Hidden).unwrap();
        // Only the recorded training rollouts ran (no validation), all from iteration 0's
        // initial states, each iteration with its own noise.
        let first: Vec<u64> = Seeds::training(0, 10)
            .unwrap()
            .iter()
            .map(|e| e.seed)
            .collect();
        assert_eq!(src.calls.len(), 4);
        assert!(src.calls.iter().all(|c| c.0 == first));
        let seeds: Vec<u64> = src.calls.iter().map(|c| c.1).collect();
        assert_eq!(seeds, (0..4).map(|s| p.noise_seed + s).collect::<Vec<_>>());
        assert!(res.history.iter().all(|h| h.validation.is_none()));
        let last = res.history.last().unwrap();
        assert!(last.train_mean_cost.is_none());
        let costs: Vec<f64> = res.history[..4]
            .iter()
            .map(|h| h.train_mean_cost.unwrap())
            .collect();
        let best = (0..4)
            .min_by(|&a, &b| costs[a].total_cmp(&costs[b]))
            .unwrap();
        assert_eq!(res.best_index, best);
        assert_eq!(res.best_validation_cost, costs[best]);
        assert_eq!(res.best_theta, res.history[best].theta);
        // The default draws fresh initial states every iteration and validates S + 1 times.
        src.calls.clear();
        let d = Fqi::run_protocol(
            &mut src,
            &FqiParams::default(),
            &Theta::ones(n_cl),
            Progress::Hidden,
        )
        .unwrap();
        assert_ne!(src.calls[0].0, src.calls[1].0);
        assert!(d.history.iter().all(|h| h.validation.is_some()));
    }

    #[test]
    fn replay_learns_from_every_iteration_so_far_and_resumes_bitwise() {
        let mut src = SyntheticSource::new(SyntheticParams::default()).unwrap();
        let n_cl = src.n_cl();
        let p = FqiParams {
            sampling_iters: 3,
            fqi_iters: 2,
            sampling: FqiSampling {
                replay: true,
                ..Default::default()
            },
            ..FqiParams::default()
        };
        let theta0 = Theta::ones(n_cl);
        let plain = FqiParams {
            sampling: FqiSampling {
                replay: false,
                ..p.sampling.clone()
            },
            ..p.clone()
        };
        let alone = Fqi::run_protocol(&mut src, &plain, &theta0, Progress::Hidden).unwrap();
        let (full, saved) = run_saving(&mut src, &p, &theta0);
        // Iteration 0 sees the same samples either way; later ones see the pool.
        assert_eq!(full.history[0].n_samples, alone.history[0].n_samples);
        assert_eq!(full.history[0].fqi[0].alpha, alone.history[0].fqi[0].alpha);
        let n: Vec<usize> = full.history[..3].iter().map(|h| h.n_samples).collect();
        assert!(n[0] < n[1] && n[1] < n[2], "the pool grows: {n:?}");
        assert_ne!(full.history[2].theta, alone.history[2].theta);
        let resumed = Fqi::run_protocol_checkpointed(
            &mut src,
            &p,
            &theta0,
            Progress::Hidden,
            Checkpoints {
                resume: Some(serde_json::from_str(&saved[1]).unwrap()),
                save: None,
            },
        )
        .unwrap();
        assert_eq!(without_times(resumed), without_times(full));
    }

    #[test]
    fn every_sampling_iteration_records_its_diagnostics() {
        let mut src = SyntheticSource::new(SyntheticParams::default()).unwrap();
        let n_cl = src.n_cl();
        let params = FqiParams::default();
        let res =
            Fqi::run_protocol(&mut src, &params, &Theta::ones(n_cl), Progress::Hidden).unwrap();
        let last = res.history.last().unwrap();
        assert!(last.diagnostics.is_none());
        for rec in &res.history[..params.sampling_iters] {
            let d = rec.diagnostics.as_ref().unwrap();
            assert_eq!(d.n_samples, rec.n_samples);
            assert_eq!(d.alpha, rec.fqi.last().unwrap().alpha);
            assert!(d.action_share.is_finite() && d.action_share >= 0.0);
            assert!((-1.0..=1.0).contains(&d.mc_correlation));
            assert!((0.0..=1.0).contains(&d.bellman_failure_share));
        }
        // By hand on one sample set with failures marked: the split of the squared residual.
        let s = samples(&mut src, &Theta::ones(n_cl), 6);
        let mut trs = s.transitions().to_vec();
        let mut marked = 0;
        for t in trs.iter_mut() {
            t.failure = t.done && marked < 2;
            marked += t.failure as usize;
        }
        let s = SampleSet::new(n_cl, trs).unwrap();
        let fit = fqi_iterations(&s, &Theta::ones(n_cl), &params).unwrap();
        let d = fit.diagnose(&s, &params).unwrap();
        let theta = fit.theta.to_vec();
        let r = s
            .bellman_residuals(
                &QFit {
                    theta: &theta,
                    w: &[],
                    b: fit.b,
                },
                &params,
            )
            .unwrap();
        let fail: f64 = s
            .transitions()
            .iter()
            .zip(&r)
            .filter(|(t, _)| t.failure)
            .map(|(_, x)| x * x)
            .sum();
        let all: f64 = r.iter().map(|x| x * x).sum();
        assert_eq!(d.n_failures, 2);
        assert!((d.bellman_failure_share - fail / all).abs() < 1e-12);
        assert!((fit.bellman_rmse - (all / r.len() as f64).sqrt()).abs() < 1e-9);
        // The correlation helper against a known case.
        assert!((correlation(&[1.0, 2.0, 3.0], &[2.0, 4.0, 6.5]) - 0.9986).abs() < 1e-3);
        assert_eq!(correlation(&[1.0, 1.0], &[0.0, 5.0]), 0.0);
    }
}
