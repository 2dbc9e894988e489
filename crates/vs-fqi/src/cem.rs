//! The cross-entropy method baseline for the servo weights (SPEC section 6; the authors'
//! `algorithms/cem.py`).
//!
//! ```text
//! mean = params(theta0), std = mean                       // authors: initial std = theta
//! for i in 0..iterations:
//!     validate theta(mean)
//!     draw 3 |params| candidates ~ N(mean, std^2) truncated to >= 0
//!     score each by the mean total cost of 10 noisy rollouts (same episodes and noise seed
//!         for every candidate of the iteration)
//!     mean, std <- mean and std of the best 20%
//! validate theta(mean); return the validated theta with the lowest cost
//! ```
//!
//! Two parameter spaces: [`CemSpace::Unweighted`], one weight shared by every feature plus
//! lambda (5 parameters), and [`CemSpace::Full`], all of theta.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Exp1, StandardNormal};
use serde::{Deserialize, Serialize};
use vs_dynamics::servo::{BoxMode, Theta, ACTION_DIM};

use vs_protocol::{Episode, EvalStats, FromInput, Progress, Seeds};

use crate::learner::{self, Iteration, Learner};
use crate::rollout::{PolicySpec, RolloutSource};
use crate::{check_finite, Checkpoints, FqiError};

/// Which parameters CEM searches.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum CemSpace {
    /// theta = (w 1, lambda): one shared feature weight and the 4 action weights.
    #[default]
    Unweighted,
    /// All of theta = (w, lambda).
    Full,
}

/// CEM hyperparameters (defaults: the authors' unweighted-feature run, cem_unweighted.yaml).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CemParams {
    /// CEM iterations (authors: 15 unweighted, 25 full).
    pub iterations: usize,
    /// Population = population_factor x |params| (authors: 3).
    pub population_factor: usize,
    /// Fraction of the population kept as elites (authors: 0.2).
    pub elite_frac: f64,
    /// Noisy rollouts that score each candidate (authors: 10).
    pub rollouts_per_candidate: usize,
    /// Exploration noise of the scoring rollouts.
    pub noise_std: f64,
    /// The box mode of the servo CEM searches: a run takes it from its
    /// [`vs_dynamics::ServoSpec`] (`servo.mode`), so it is not a key of its own in a config.
    #[serde(skip)]
    pub mode: BoxMode,
    pub space: CemSpace,
    /// Seeds the candidate draws.
    pub seed: u64,
    /// Noise seed of iteration 0's scoring rollouts; iteration i uses `noise_seed + i`.
    pub noise_seed: u64,
}

impl Default for CemParams {
    fn default() -> Self {
        Self {
            iterations: 15,
            population_factor: 3,
            elite_frac: 0.2,
            rollouts_per_candidate: 10,
            noise_std: 0.2,
            mode: BoxMode::Clip,
            space: CemSpace::Unweighted,
            seed: 0,
            noise_seed: Seeds::cem_noise(0),
        }
    }
}

impl CemParams {
    /// The largest population factor (population = factor x |searched parameters|).
    pub const MAX_POPULATION_FACTOR: usize = 1000;

    pub fn validate(&self) -> Result<(), FqiError> {
        if !(1..=Self::MAX_POPULATION_FACTOR).contains(&self.population_factor) {
            return Err(FqiError::invalid(
                "population_factor",
                self.population_factor,
                "must lie in 1..=1000 (population = factor x |searched parameters|)",
            ));
        }
        if self.rollouts_per_candidate == 0 || self.rollouts_per_candidate as u64 > Seeds::PER_ITER
        {
            return Err(FqiError::invalid(
                "rollouts_per_candidate",
                self.rollouts_per_candidate,
                "must lie in 1..=1000 (more would overlap the next iteration's seeds)",
            ));
        }
        if !(1..=Seeds::MAX_CEM_ITERS).contains(&self.iterations) {
            return Err(FqiError::invalid(
                "iterations",
                self.iterations,
                "must lie in 1..=800 (more would run into the test episodes' seeds)",
            ));
        }
        if !(self.elite_frac > 0.0 && self.elite_frac <= 1.0) {
            return Err(FqiError::invalid(
                "elite_frac",
                self.elite_frac,
                "must lie in (0, 1]",
            ));
        }
        crate::rollout::validate_noise(self.noise_std)
    }

    /// Number of parameters searched for `n_cl` features.
    pub fn dim(&self, n_cl: usize) -> usize {
        match self.space {
            CemSpace::Unweighted => 1 + ACTION_DIM,
            CemSpace::Full => n_cl + ACTION_DIM,
        }
    }

    /// Population size for `n_cl` features.
    pub fn population(&self, n_cl: usize) -> usize {
        self.population_factor * self.dim(n_cl)
    }

    /// Elites kept out of the population: round(elite_frac x population), at least 1.
    pub fn n_elite(&self, n_cl: usize) -> usize {
        ((self.elite_frac * self.population(n_cl) as f64).round() as usize).max(1)
    }

    /// The searched parameters of theta (Unweighted: mean feature weight, then lambda).
    pub fn params_of(&self, theta: &Theta) -> Vec<f64> {
        match self.space {
            CemSpace::Unweighted => {
                let w = theta.w.iter().sum::<f64>() / theta.w.len().max(1) as f64;
                std::iter::once(w).chain(theta.lambda).collect()
            }
            CemSpace::Full => theta.to_vec(),
        }
    }

    /// theta of searched parameters `p`.
    pub fn theta_of(&self, p: &[f64], n_cl: usize) -> Result<Theta, FqiError> {
        if p.len() != self.dim(n_cl) {
            return Err(FqiError::shape("CEM parameters", self.dim(n_cl), p.len()));
        }
        let theta = match self.space {
            CemSpace::Unweighted => Theta {
                w: vec![p[0]; n_cl],
                lambda: std::array::from_fn(|j| p[1 + j]),
            },
            CemSpace::Full => Theta::from_slice(p)?,
        };
        theta.validate(n_cl)?;
        Ok(theta)
    }
}

/// A draw from N(mean, std^2) truncated to [0, inf). Close to the bound it rejects plain
/// normal draws; far in the tail (mean < -std/2) it uses Robert's (1995) exponential proposal,
/// so the cost stays bounded for any mean.
/// A non-finite mean or std (which would make the rejection loops spin forever) is an error.
pub fn truncated_normal_nonneg(mean: f64, std: f64, rng: &mut impl Rng) -> Result<f64, FqiError> {
    check_finite("truncated normal: mean, std", &[mean, std])?;
    if std <= 0.0 {
        return Ok(mean.max(0.0));
    }
    let a = -mean / std; // standardized lower bound
    let z = if a < 0.5 {
        loop {
            let z: f64 = rng.sample(StandardNormal);
            if z >= a {
                break z;
            }
        }
    } else {
        let rate = 0.5 * (a + (a * a + 4.0).sqrt());
        loop {
            let e: f64 = rng.sample(Exp1);
            let z = a + e / rate;
            let u: f64 = rng.random();
            if u <= (-0.5 * (z - rate).powi(2)).exp() {
                break z;
            }
        }
    };
    Ok((mean + std * z).max(0.0))
}

/// One CEM iteration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CemIterationRecord {
    /// 0..=iterations; the last record is the final validation (no candidates).
    pub iteration: usize,
    /// theta of the distribution mean, validated.
    pub theta: Theta,
    pub validation: EvalStats,
    /// Distribution std of the searched parameters at this iteration.
    pub std: Vec<f64>,
    /// Mean score of all candidates / of the elites / the best candidate.
    pub population_mean_cost: Option<f64>,
    pub elite_mean_cost: Option<f64>,
    pub best_candidate_cost: Option<f64>,
}

/// Everything CEM produced.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CemResult {
    /// The validated theta with the lowest validation mean cost.
    pub best_theta: Theta,
    pub best_validation_cost: f64,
    pub best_index: usize,
    pub history: Vec<CemIterationRecord>,
    /// Rollouts spent scoring candidates (the paper's sample counts).
    pub scoring_rollouts: usize,
}

/// CEM's state after an iteration: the records so far, the updated distribution and the
/// position of the candidate stream, enough to continue bitwise where it stopped.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CemCheckpoint {
    /// The records of the iterations done, 0..history.len().
    pub history: Vec<CemIterationRecord>,
    /// Distribution mean and std of the searched parameters for the next iteration.
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    /// Position (in 32-bit words) of the ChaCha8 stream seeded with `CemParams::seed`.
    pub rng_word_pos: u128,
    /// Scoring rollouts spent so far.
    pub scoring_rollouts: usize,
}

impl CemCheckpoint {
    /// Error unless this state can continue a run of `params` over `n_cl` features.
    fn check(&self, params: &CemParams, n_cl: usize) -> Result<(), FqiError> {
        let dim = params.dim(n_cl);
        if self.history.len() > params.iterations {
            return Err(FqiError::Checkpoint(format!(
                "CEM checkpoint holds {} iterations, the run has {}",
                self.history.len(),
                params.iterations
            )));
        }
        if let Some((i, _)) = self
            .history
            .iter()
            .enumerate()
            .find(|(i, r)| r.iteration != *i || r.best_candidate_cost.is_none())
        {
            return Err(FqiError::Checkpoint(format!(
                "CEM checkpoint record {i} is not iteration {i}"
            )));
        }
        if self.mean.len() != dim || self.std.len() != dim {
            return Err(FqiError::shape(
                "CEM checkpoint: mean and std (searched parameters)",
                dim,
                self.mean.len().min(self.std.len()),
            ));
        }
        check_finite("CEM checkpoint: mean", &self.mean)?;
        check_finite("CEM checkpoint: std", &self.std)?;
        // The recorded thetas compete for the result: an invalid one would be returned as the
        // best (found by fuzz_config's cem_checkpoint_json_never_panics).
        for r in &self.history {
            r.theta.validate(n_cl)?;
        }
        Ok(())
    }
}

/// CEM's side of the shared outer loop ([`crate::learner`]): one iteration scores a
/// population drawn from the current distribution and refits it on the elites.
struct CemLearner<'a> {
    params: &'a CemParams,
    n_cl: usize,
    n_elite: usize,
    /// The candidate stream (seeded with `CemParams::seed`).
    rng: ChaCha8Rng,
    /// Distribution mean and std of the searched parameters.
    mean: Vec<f64>,
    std: Vec<f64>,
    candidates: Vec<Vec<f64>>,
    scores: Vec<f64>,
    scoring_rollouts: usize,
    bar: indicatif::ProgressBar,
}

impl Learner for CemLearner<'_> {
    type Record = CemIterationRecord;
    type Checkpoint = CemCheckpoint;
    const LISTS: &'static str = "CEM: episode lists (one per iteration)";
    const EPISODES: &'static str = "CEM: episodes per candidate";

    fn iterations(&self) -> usize {
        self.params.iterations
    }

    fn episodes_per_iteration(&self) -> usize {
        self.params.rollouts_per_candidate
    }

    fn validates(&self) -> bool {
        true
    }

    fn mode(&self) -> BoxMode {
        self.params.mode
    }

    fn theta(&self) -> Result<Theta, FqiError> {
        self.params.theta_of(&self.mean, self.n_cl)
    }

    fn iterate(&mut self, it: Iteration<'_>) -> Result<CemIterationRecord, FqiError> {
        let (params, n_cl, n_elite) = (self.params, self.n_cl, self.n_elite);
        let (i, episodes) = (it.index, it.episodes);
        let validation = it.validation.ok_or(FqiError::Source(
            "internal: CEM's outer loop skipped a validation".into(),
        ))?;
        let theta = self.theta()?;
        let noise_seed = params.noise_seed.wrapping_add(i as u64);
        for (cand, score) in self.candidates.iter_mut().zip(self.scores.iter_mut()) {
            for (x, (&m, &s)) in cand.iter_mut().zip(self.mean.iter().zip(&self.std)) {
                *x = truncated_normal_nonneg(m, s, &mut self.rng)?;
            }
            let candidate = PolicySpec::Servo {
                theta: params.theta_of(cand, n_cl)?,
                mode: params.mode,
            };
            let rollouts =
                it.source
                    .rollouts(&candidate, params.noise_std, noise_seed, episodes, false)?;
            self.scoring_rollouts += rollouts.len();
            *score =
                rollouts.iter().map(|r| r.total_cost).sum::<f64>() / rollouts.len().max(1) as f64;
            self.bar.inc(1);
        }
        let scores = &self.scores;
        check_finite("CEM: candidate scores", scores)?;
        let pop = scores.len();
        let mut order: Vec<usize> = (0..pop).collect();
        order.sort_by(|&a, &b| scores[a].total_cmp(&scores[b]));
        let elites = &order[..n_elite];
        // The record pairs theta(mean) with the std it was sampled with, before the update.
        let sampled_std = self.std.clone();
        for j in 0..self.mean.len() {
            let c = &self.candidates;
            let m = elites.iter().map(|&e| c[e][j]).sum::<f64>() / n_elite as f64;
            let v = elites.iter().map(|&e| (c[e][j] - m).powi(2)).sum::<f64>() / n_elite as f64;
            self.mean[j] = m;
            self.std[j] = v.sqrt();
        }
        tracing::info!(
            iteration = i,
            validation_cost = validation.mean,
            elite_cost = scores[order[0]],
            "CEM"
        );
        Ok(CemIterationRecord {
            iteration: i,
            theta,
            validation,
            std: sampled_std,
            population_mean_cost: Some(scores.iter().sum::<f64>() / pop as f64),
            elite_mean_cost: Some(elites.iter().map(|&e| scores[e]).sum::<f64>() / n_elite as f64),
            best_candidate_cost: Some(scores[order[0]]),
        })
    }

    fn checkpoint(&self, history: &[CemIterationRecord]) -> CemCheckpoint {
        CemCheckpoint {
            history: history.to_vec(),
            mean: self.mean.clone(),
            std: self.std.clone(),
            rng_word_pos: self.rng.get_word_pos(),
            scoring_rollouts: self.scoring_rollouts,
        }
    }

    fn last(&mut self, validation: Option<EvalStats>) -> Result<CemIterationRecord, FqiError> {
        self.bar.finish_and_clear();
        let validation = validation.ok_or(FqiError::Source(
            "internal: CEM's outer loop skipped a validation".into(),
        ))?;
        Ok(CemIterationRecord {
            iteration: self.params.iterations,
            theta: self.theta()?,
            validation,
            std: self.std.clone(),
            population_mean_cost: None,
            elite_mean_cost: None,
            best_candidate_cost: None,
        })
    }

    fn score(record: &CemIterationRecord) -> f64 {
        record.validation.mean
    }
}

/// The cross-entropy method (see the module docs).
pub struct Cem;

impl Cem {
    /// Run CEM from `theta0`. `episodes_per_iter[i]` score every candidate of iteration i
    /// (each `rollouts_per_candidate` long); `validation` picks the returned theta. Continues
    /// from `ckpt.resume` if given and hands the state to `ckpt.save` after every iteration
    /// ([`Checkpoints::none`] for neither).
    pub fn run(
        source: &mut dyn RolloutSource,
        params: &CemParams,
        theta0: &Theta,
        episodes_per_iter: &[Vec<Episode>],
        validation: &[Episode],
        progress: Progress,
        mut ckpt: Checkpoints<'_, CemCheckpoint>,
    ) -> Result<CemResult, FqiError> {
        params.validate()?;
        let n_cl = source.n_cl();
        theta0.validate(n_cl)?;
        let dim = params.dim(n_cl);
        let pop = params.population(n_cl);
        let mean = params.params_of(theta0);
        let mut learner = CemLearner {
            params,
            n_cl,
            n_elite: params.n_elite(n_cl).min(pop),
            rng: ChaCha8Rng::seed_from_u64(params.seed),
            std: mean.clone(),
            mean,
            candidates: vec![vec![0.0; dim]; pop],
            scores: vec![0.0; pop],
            scoring_rollouts: 0,
            bar: progress.bar((params.iterations * pop) as u64, "CEM candidates"),
        };
        learner::check_schedule(&learner, episodes_per_iter)?;
        let mut history = Vec::with_capacity(params.iterations + 1);
        if let Some(cp) = ckpt.resume.take() {
            cp.check(params, n_cl)?;
            learner.bar.inc((cp.history.len() * pop) as u64);
            learner.rng.set_word_pos(cp.rng_word_pos);
            (history, learner.mean, learner.std, learner.scoring_rollouts) =
                (cp.history, cp.mean, cp.std, cp.scoring_rollouts);
        }
        let (history, best_index) = learner::run(
            &mut learner,
            source,
            episodes_per_iter,
            validation,
            history,
            &mut ckpt,
        )?;
        Ok(CemResult {
            best_theta: history[best_index].theta.clone(),
            best_validation_cost: history[best_index].validation.mean,
            best_index,
            history,
            scoring_rollouts: learner.scoring_rollouts,
        })
    }

    /// [`Cem::run`] on the project's fixed seeds ([`Seeds::cem_schedule`], [`Seeds::validation`]).
    pub fn run_protocol(
        source: &mut dyn RolloutSource,
        params: &CemParams,
        theta0: &Theta,
        progress: Progress,
    ) -> Result<CemResult, FqiError> {
        Self::run_protocol_checkpointed(source, params, theta0, progress, Checkpoints::none())
    }

    /// [`Cem::run_protocol`] with [`Cem::run`]'s resume and hook.
    pub fn run_protocol_checkpointed(
        source: &mut dyn RolloutSource,
        params: &CemParams,
        theta0: &Theta,
        progress: Progress,
        ckpt: Checkpoints<'_, CemCheckpoint>,
    ) -> Result<CemResult, FqiError> {
        params.validate()?;
        let eps = Seeds::cem_schedule(params.iterations, params.rollouts_per_candidate)?;
        Self::run(
            source,
            params,
            theta0,
            &eps,
            &Seeds::validation(),
            progress,
            ckpt,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rollout::{Rollout, RolloutRequest, SyntheticParams, SyntheticSource};
    use vs_protocol::InputError;

    /// A source whose trajectory cost is a known function of theta: |theta - theta*|^2 plus a
    /// little noise that depends on the episode seed and noise seed (like real rollouts).
    struct QuadraticSource {
        n_cl: usize,
        target: Vec<f64>,
    }

    impl QuadraticSource {
        /// Two channels (|theta| = 6), the optimum at `target`.
        fn two_channels(target: &[f64]) -> Self {
            Self {
                n_cl: 2,
                target: target.to_vec(),
            }
        }
    }

    /// CEM over the full theta for `iterations` iterations, the other settings the defaults.
    fn full_space(iterations: usize) -> CemParams {
        CemParams {
            iterations,
            space: CemSpace::Full,
            ..CemParams::default()
        }
    }

    impl RolloutSource for QuadraticSource {
        fn n_cl(&self) -> usize {
            self.n_cl
        }
        fn run_rollouts(&mut self, req: RolloutRequest<'_>) -> Result<Vec<Rollout>, FqiError> {
            let RolloutRequest {
                policy,
                noise_std,
                noise_seed,
                episodes,
                ..
            } = req;
            let PolicySpec::Servo { theta, .. } = policy else {
                return Err(FqiError::Source("servo policies only".into()));
            };
            let t = theta.to_vec();
            let base: f64 = t
                .iter()
                .zip(&self.target)
                .map(|(a, b)| (a - b).powi(2))
                .sum();
            Ok(episodes
                .iter()
                .map(|ep| {
                    let mut rng = crate::rollout::episode_noise_rng(noise_seed, ep);
                    let c = base + noise_std * 0.1 * rng.random::<f64>();
                    Rollout {
                        costs: vec![c],
                        total_cost: c,
                        transitions: Vec::new(),
                    }
                })
                .collect())
        }
    }

    #[test]
    fn truncated_normal_has_the_right_mean_in_both_regimes() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let n = 40_000;
        // bound at the mean: E = mean + std sqrt(2 / pi)
        let m0: f64 = (0..n)
            .map(|_| truncated_normal_nonneg(0.0, 1.0, &mut rng).unwrap())
            .sum::<f64>()
            / n as f64;
        assert!(
            (m0 - (2.0 / std::f64::consts::PI).sqrt()).abs() < 0.02,
            "{m0}"
        );
        // deep tail (exponential proposal): E = -3 + phi(3) / (1 - Phi(3)) = 0.28310
        let samples: Vec<f64> = (0..n)
            .map(|_| truncated_normal_nonneg(-3.0, 1.0, &mut rng).unwrap())
            .collect();
        assert!(samples.iter().all(|&x| x >= 0.0));
        let m3 = samples.iter().sum::<f64>() / n as f64;
        assert!((m3 - 0.28310).abs() < 0.01, "{m3}");
        assert_eq!(truncated_normal_nonneg(-2.0, 0.0, &mut rng).unwrap(), 0.0);
        for (m, s) in [(f64::NAN, 1.0), (0.0, f64::NAN), (0.0, f64::INFINITY)] {
            assert!(matches!(
                truncated_normal_nonneg(m, s, &mut rng),
                Err(FqiError::Input(InputError::NonFinite { .. }))
            ));
        }
    }

    #[test]
    fn cem_improves_a_simple_objective() {
        let target = vec![0.2, 3.0, 0.5, 0.05, 1.5, 0.1];
        let mut src = QuadraticSource::two_channels(&target);
        let params = full_space(12);
        let theta0 = Theta::ones(2);
        let res = Cem::run_protocol(&mut src, &params, &theta0, Progress::Hidden).unwrap();
        let start = res.history[0].validation.mean;
        assert!(start > 4.0);
        assert!(
            res.best_validation_cost < 0.1 * start,
            "{} vs {start}",
            res.best_validation_cost
        );
        // it moved toward the optimum from theta = 1: the large target coordinate rose
        assert!(res.best_theta.w[1] > 1.8, "{:?}", res.best_theta);
        assert_eq!(res.history.len(), params.iterations + 1);
        assert_eq!(
            res.scoring_rollouts,
            params.iterations * params.population(2) * 10
        );
        assert!(res
            .history
            .iter()
            .all(|r| r.theta.to_vec().iter().all(|&x| x >= 0.0)));
    }

    /// Distance of the searched parameters of `theta` from `target` (in the searched space).
    fn distance(p: &CemParams, theta: &Theta, target: &[f64]) -> f64 {
        p.params_of(theta)
            .iter()
            .zip(target)
            .map(|(a, b)| (a - b).powi(2))
            .sum::<f64>()
            .sqrt()
    }

    #[test]
    fn unweighted_cem_shares_one_feature_weight_and_its_mean_moves_to_the_optimum() {
        // The optimum (w = 2.5 for every feature, lambda = (0.3, 2, 0.05, 1)) lies in the
        // unweighted space, 2.3 away from theta = 1 there.
        let optimum = [2.5, 0.3, 2.0, 0.05, 1.0];
        let mut src = QuadraticSource::two_channels(&[2.5, 2.5, 0.3, 2.0, 0.05, 1.0]);
        let params = CemParams {
            iterations: 8,
            ..CemParams::default()
        };
        assert_eq!(params.population(2), 15);
        assert_eq!(params.n_elite(2), 3);
        let res = Cem::run_protocol(&mut src, &params, &Theta::ones(2), Progress::Hidden).unwrap();
        for r in &res.history {
            assert!(r.theta.w.iter().all(|&w| w == r.theta.w[0]));
        }
        let d: Vec<f64> = res
            .history
            .iter()
            .map(|r| distance(&params, &r.theta, &optimum))
            .collect();
        assert!(d[0] > 2.0, "{d:?}");
        // The distribution mean closes in on the optimum: a CEM that ignored the scores, or
        // kept the worst candidates, would not.
        assert!(*d.last().unwrap() < 0.45 * d[0], "distances {d:?}");
        assert!(d[d.len() / 2] < d[0], "distances {d:?}");
        let final_w = res.history.last().unwrap().theta.w[0];
        assert!((final_w - 2.5).abs() < 0.5, "shared weight {final_w}");
        // and its std shrinks as it concentrates
        let s0: f64 = res.history[0].std.iter().sum();
        let s_end: f64 = res.history.last().unwrap().std.iter().sum();
        assert!(s_end < 0.5 * s0, "std {s0} -> {s_end}");
    }

    #[test]
    fn history_pairs_each_theta_with_the_std_it_was_sampled_with() {
        let mut src = QuadraticSource::two_channels(&[0.2, 3.0, 0.5, 0.05, 1.5, 0.1]);
        let theta0 = Theta {
            w: vec![1.0, 2.0],
            lambda: [0.5, 1.0, 1.5, 0.25],
        };
        let run = |iterations: usize, src: &mut QuadraticSource| {
            let p = CemParams {
                iterations,
                space: CemSpace::Full,
                ..CemParams::default()
            };
            Cem::run_protocol(src, &p, &theta0, Progress::Hidden).unwrap()
        };
        let short = run(3, &mut src);
        let long = run(4, &mut src);
        // Iteration 0 samples around theta0 with the authors' initial std = theta0.
        assert_eq!(short.history[0].theta, theta0);
        assert_eq!(short.history[0].std, theta0.to_vec());
        // A run one iteration longer repeats the shorter one; the shorter run's final record
        // (its last mean and std) is exactly the distribution the longer run samples from at
        // that iteration.
        assert_eq!(short.history[..3], long.history[..3]);
        let (end, same) = (&short.history[3], &long.history[3]);
        assert_eq!(end.theta, same.theta);
        assert_eq!(end.std, same.std);
        // consecutive records hold different stds (each the one of its own iteration)
        assert!(long.history.windows(2).all(|w| w[0].std != w[1].std));
    }

    #[test]
    fn a_run_resumed_after_any_iteration_equals_the_uninterrupted_run() {
        let mut src = QuadraticSource::two_channels(&[0.2, 3.0, 0.5, 0.05, 1.5, 0.1]);
        let params = full_space(4);
        let theta0 = Theta::ones(2);
        let plain = Cem::run_protocol(&mut src, &params, &theta0, Progress::Hidden).unwrap();
        // Through JSON, as the pipeline stores it (the stream position is a u128).
        let (full, saved) = Checkpoints::collect_json(|ckpt| {
            Cem::run_protocol_checkpointed(&mut src, &params, &theta0, Progress::Hidden, ckpt)
        });
        let full = full.unwrap();
        assert_eq!(full, plain);
        assert_eq!(saved.len(), params.iterations);
        for (k, json) in saved.iter().enumerate() {
            let cp: CemCheckpoint = serde_json::from_str(json).unwrap();
            assert_eq!(cp.history.len(), k + 1);
            // The candidate stream has moved on (a resume that restarted it would differ).
            assert!(cp.rng_word_pos > 0);
            let ckpt = Checkpoints {
                resume: Some(cp),
                save: None,
            };
            let resumed =
                Cem::run_protocol_checkpointed(&mut src, &params, &theta0, Progress::Hidden, ckpt)
                    .unwrap();
            assert_eq!(resumed, full, "resumed after iteration {k}");
        }
        let mut bad: CemCheckpoint = serde_json::from_str(&saved[1]).unwrap();
        bad.mean.pop();
        let ckpt = Checkpoints {
            resume: Some(bad),
            save: None,
        };
        assert!(
            Cem::run_protocol_checkpointed(&mut src, &params, &theta0, Progress::Hidden, ckpt)
                .is_err()
        );
    }

    #[test]
    fn full_cem_improves_the_synthetic_servo() {
        let mut src = SyntheticSource::new(SyntheticParams::default()).unwrap();
        let n_cl = src.n_cl();
        let params = full_space(5);
        let res =
            Cem::run_protocol(&mut src, &params, &Theta::ones(n_cl), Progress::Hidden).unwrap();
        assert!(
            res.best_validation_cost < 0.8 * res.history[0].validation.mean,
            "{} vs {}",
            res.best_validation_cost,
            res.history[0].validation.mean
        );
    }

    #[test]
    fn bad_parameters_are_errors() {
        let mut src = QuadraticSource::two_channels(&[0.0; 6]);
        let theta0 = Theta::ones(2);
        let bad = CemParams {
            elite_frac: 0.0,
            ..CemParams::default()
        };
        assert!(Cem::run_protocol(&mut src, &bad, &theta0, Progress::Hidden).is_err());
        let p = CemParams::default();
        assert!(Cem::run(
            &mut src,
            &p,
            &theta0,
            &[],
            &Seeds::validation(),
            Progress::Hidden,
            Checkpoints::none(),
        )
        .is_err());
        assert!(Cem::run_protocol(&mut src, &p, &Theta::ones(3), Progress::Hidden).is_err());
        assert!(p.theta_of(&[1.0, 2.0], 2).is_err());
        assert!(p.theta_of(&[1.0, -1.0, 1.0, 1.0, 1.0], 2).is_err());
    }
}
