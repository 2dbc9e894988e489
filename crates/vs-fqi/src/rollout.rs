//! The interface between the learning algorithms and the world they act in.
//!
//! A [`RolloutSource`] runs a [`PolicySpec`] from a list of the protocol's [`Episode`]s (a
//! seed and a car set) and returns one [`Rollout`] per episode: per-step costs and, when
//! recorded, the [`Transition`]s FQI learns from, with everything phi and min_u Q need
//! precomputed (SPEC section 5), so that no feature or Jacobian work happens inside FQI
//! iterations. [`evaluate`] is the protocol's test of a servo on such a source (SPEC 7).
//!
//! [`SyntheticSource`] is a toy world whose "features" are exact linear functions of a hidden
//! state: some channels see the target, the others a distractor that drifts away from it.
//! The right weighting is known (all weight on the target channels), which is what the tests
//! and the FQI benchmark need.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use vs_dynamics::servo::{servo_action, BoxMode, ChannelTerms, Theta, ACTION_DIM};
use vs_protocol::{CarSet, Episode, EvalStats, FromInput};

use crate::FqiError;

/// One step of experience, `(s, u, c, s')` in the form FQI uses.
#[derive(Clone, Debug, PartialEq)]
pub struct Transition {
    /// phi(s, u_taken): the n_cl feature errors `|z_k - J_k u|^2 / |y_k|` then `u_j^2`
    /// (length |theta| = n_cl + 4, the order of [`Theta::to_vec`]).
    pub phi: Vec<f64>,
    /// Cost c_t of the transition (SPEC section 1).
    pub cost: f64,
    /// The servo terms of s, where the action was taken (the layout of `next`): the
    /// state-only baseline psi(s) and the diagnostics' min_u Q(s, u) follow from them.
    pub state: Vec<ChannelTerms>,
    /// The servo terms of s' (one per (channel, level), flat index k = l * C + c), from which
    /// min_u Q(s', u) and phi(s', u*) follow in closed form.
    pub next: Vec<ChannelTerms>,
    /// The episode ended with this transition (failure or horizon).
    pub done: bool,
    /// It ended by failure (the car too close or out of view), not by the horizon T: the
    /// only transitions without a successor state's value (a time limit keeps its bootstrap).
    pub failure: bool,
}

/// The outcome of one episode.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Rollout {
    /// Cost of every step, in order.
    pub costs: Vec<f64>,
    /// Undiscounted sum of `costs`: the trajectory cost of SPEC section 1.
    pub total_cost: f64,
    /// The transitions, one per step; empty unless recording was asked for.
    pub transitions: Vec<Transition>,
}

/// Which policy a rollout runs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum PolicySpec {
    /// The weighted feature servo of SPEC section 4 with parameters theta.
    Servo { theta: Theta, mode: BoxMode },
    /// u = 0 (plus exploration noise, if any): a reference point for costs.
    Zero,
}

/// One batch of rollouts asked of a [`RolloutSource`]: which policy, its exploration noise,
/// from which episodes, and whether every step is recorded.
#[derive(Clone, Copy, Debug)]
pub struct RolloutRequest<'a> {
    pub policy: &'a PolicySpec,
    /// Std of the Gaussian exploration noise (normalized action units); 0 for none.
    pub noise_std: f64,
    /// Seed of the noise streams, one per episode ([`episode_noise_rng`]).
    pub noise_seed: u64,
    pub episodes: &'a [Episode],
    /// Return every step's [`Transition`].
    pub record: bool,
}

/// Anything that can run servo rollouts: the simulator adapter, or [`SyntheticSource`].
pub trait RolloutSource {
    /// Number of (channel, level) terms, n_cl; |theta| = n_cl + 4.
    fn n_cl(&self) -> usize;

    /// Run `req.policy` once from each episode's initial state, in order.
    ///
    /// Exploration: with `noise_std > 0`, each action is the policy's action plus Gaussian
    /// noise of std `noise_std` (normalized action units) truncated to [-1, 1] (see
    /// [`perturb_action`]), drawn from [`episode_noise_rng`]`(noise_seed, episode)`; the
    /// recorded phi uses the action actually taken. With `record`, every step's
    /// [`Transition`] is returned.
    fn run_rollouts(&mut self, req: RolloutRequest<'_>) -> Result<Vec<Rollout>, FqiError>;

    /// [`RolloutSource::run_rollouts`] with the request's fields as arguments.
    fn rollouts(
        &mut self,
        policy: &PolicySpec,
        noise_std: f64,
        noise_seed: u64,
        episodes: &[Episode],
        record: bool,
    ) -> Result<Vec<Rollout>, FqiError> {
        self.run_rollouts(RolloutRequest {
            policy,
            noise_std,
            noise_seed,
            episodes,
            record,
        })
    }
}

/// Run `policy` without exploration noise from each episode and summarize the trajectory
/// costs: mean ± standard error (SPEC 7).
pub fn evaluate(
    source: &mut dyn RolloutSource,
    policy: &PolicySpec,
    episodes: &[Episode],
) -> Result<EvalStats, FqiError> {
    if episodes.is_empty() {
        return Err(FqiError::empty("evaluation: no episodes"));
    }
    let rollouts = source.rollouts(policy, 0.0, 0, episodes, false)?;
    if rollouts.len() != episodes.len() {
        return Err(FqiError::shape(
            "evaluation: rollouts returned by the source",
            episodes.len(),
            rollouts.len(),
        ));
    }
    Ok(EvalStats::from_costs(
        rollouts.iter().map(|r| r.total_cost).collect(),
    )?)
}

/// phi(s, u) of SPEC section 5 into `out` (length n_cl + 4): `terms[k].error(u)` then u_j^2.
pub fn phi_into(terms: &[ChannelTerms], u: &[f64; 4], out: &mut [f64]) -> Result<(), FqiError> {
    if out.len() != terms.len() + ACTION_DIM {
        return Err(FqiError::shape(
            "phi output (n_cl + 4)",
            terms.len() + ACTION_DIM,
            out.len(),
        ));
    }
    for (o, t) in out.iter_mut().zip(terms) {
        *o = t.error(u);
    }
    for j in 0..ACTION_DIM {
        out[terms.len() + j] = u[j] * u[j];
    }
    Ok(())
}

/// phi(s, u) . theta without building phi: `sum_k w_k e_k(u) + sum_j lambda_j u_j^2`.
/// `w.len()` must equal `terms.len()` (checked by callers once, not per sample).
pub(crate) fn phi_dot_theta(
    terms: &[ChannelTerms],
    w: &[f64],
    lambda: &[f64; 4],
    u: &[f64; 4],
) -> f64 {
    let mut v: f64 = terms.iter().zip(w).map(|(t, &wk)| wk * t.error(u)).sum();
    for j in 0..ACTION_DIM {
        v += lambda[j] * u[j] * u[j];
    }
    v
}

/// The policy's action for one state, before exploration noise. A servo whose system holds
/// NaN or infinity (corrupt model or features) is an error, not a silent u = 0.
pub fn policy_action(policy: &PolicySpec, terms: &[ChannelTerms]) -> Result<[f64; 4], FqiError> {
    match policy {
        PolicySpec::Servo { theta, mode } => {
            Ok(servo_action(terms, &theta.w, &theta.lambda, *mode)?)
        }
        PolicySpec::Zero => Ok([0.0; 4]),
    }
}

/// Check a policy against a source's n_cl before rolling it out.
pub fn validate_policy(policy: &PolicySpec, n_cl: usize) -> Result<(), FqiError> {
    if let PolicySpec::Servo { theta, .. } = policy {
        theta.validate(n_cl)?;
    }
    Ok(())
}

/// Check exploration noise before rolling out.
pub fn validate_noise(noise_std: f64) -> Result<(), FqiError> {
    if !noise_std.is_finite() || noise_std < 0.0 {
        return Err(FqiError::invalid(
            "noise_std",
            noise_std,
            "exploration noise std must be finite and >= 0",
        ));
    }
    Ok(())
}

/// SplitMix64 finalizer: decorrelates nearby seeds before they seed ChaCha.
pub fn mix_seed(a: u64, b: u64) -> u64 {
    let mut z = a ^ b.wrapping_mul(0x9E37_79B9_7F4A_7C15).rotate_left(17);
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The generator of an episode's exploration noise.
pub type NoiseRng = ChaCha8Rng;

/// The exploration-noise stream of one episode: depends on the noise seed and the episode
/// seed only, so it is the same whichever batch or order the episode runs in.
pub fn episode_noise_rng(noise_seed: u64, episode: &Episode) -> NoiseRng {
    ChaCha8Rng::seed_from_u64(mix_seed(noise_seed, episode.seed))
}

/// The policy action plus Gaussian noise of std `noise_std`, each coordinate drawn from the
/// normal truncated to [-1, 1] (the authors' truncated-normal exploration), by rejection; after
/// 64 rejections in a row (only possible for a huge std) the last draw is clipped.
pub fn perturb_action(u: &[f64; 4], noise_std: f64, rng: &mut impl Rng) -> [f64; 4] {
    if noise_std == 0.0 {
        return std::array::from_fn(|j| u[j].clamp(-1.0, 1.0));
    }
    std::array::from_fn(|j| {
        let mean = u[j].clamp(-1.0, 1.0);
        let mut x = mean;
        for _ in 0..64 {
            let e: f64 = rng.sample(StandardNormal);
            x = mean + noise_std * e;
            if (-1.0..=1.0).contains(&x) {
                return x;
            }
        }
        x.clamp(-1.0, 1.0)
    })
}

/// Parameters of [`SyntheticSource`]. All lengths are in arbitrary "error units".
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SyntheticParams {
    /// Channels that observe the target's error e (the ones that should be weighted).
    pub n_target: usize,
    /// Channels that observe a distractor's error d.
    pub n_distractor: usize,
    /// Values per channel, |y_k| (the servo's normalizer).
    pub feature_dim: usize,
    /// Episode length T.
    pub horizon: usize,
    /// One step of action u changes both errors by -control_gain * u.
    pub control_gain: f64,
    /// Per-step drift of the target (random direction per episode).
    pub target_speed: f64,
    /// Per-step drift of the distractor (random direction per episode).
    pub distractor_speed: f64,
    /// Std of the per-step random walk of the target's error.
    pub target_noise: f64,
    /// Std of the per-step random walk of the distractor's error: a distractor that moves
    /// unpredictably, so weighting it makes the servo chase noise.
    pub distractor_noise: f64,
    /// rho in [0, 1]: how much of its error the distractor keeps from one step to the next
    /// (`d' = rho (d - g u) + v_d + n_d`): 1 is a random walk, 0 a distractor that flickers.
    pub distractor_persistence: f64,
    /// The episode fails when |e| exceeds this; the failing step's cost is multiplied by
    /// (T - t + 1), as in SPEC section 1.
    pub fail_radius: f64,
    /// Seeds the observation matrices (the "appearance" of the world).
    pub structure_seed: u64,
}

impl Default for SyntheticParams {
    fn default() -> Self {
        Self {
            n_target: 2,
            n_distractor: 2,
            feature_dim: 6,
            horizon: 20,
            control_gain: 0.5,
            target_speed: 0.1,
            distractor_speed: 0.05,
            target_noise: 0.02,
            distractor_noise: 0.3,
            distractor_persistence: 0.5,
            fail_radius: 2.0,
            structure_seed: 7,
        }
    }
}

/// A toy servoing world with exactly known features and Jacobians.
///
/// Hidden state: the target's error e and a distractor's error d, both in R^4, both 0 at reset
/// (the goal image matches the first frame, as in the real task). Each step
/// `e' = e + v_e - g u + n_e`, `d' = rho (d - g u) + v_d + n_d` with per-episode drift
/// directions v_e, v_d, random-walk noise n_e (small) and n_d (large: the distractor moves
/// erratically) and persistence rho. Channel k sees `y_k = M_k x_k` (x = e for target channels, d for distractor
/// channels; M_k a fixed random `feature_dim x 4` matrix), its goal is `y*_k = 0`, and the
/// dynamics model `f_k(y, u) = y - g M_k u` is exact up to the unmodelled drift, so
/// `z_k = -M_k x_k` and `J_k = -g M_k`. The cost is |e| at the state reached: only the target
/// matters, so the best servo puts all weight on the target channels.
///
/// Car sets: [`CarSet::Novel`] uses other target observation matrices than
/// [`CarSet::Train`] (a new appearance of the same target). Initial state and drifts depend on the episode seed only.
#[derive(Clone, Debug)]
pub struct SyntheticSource {
    params: SyntheticParams,
    /// Row-major feature_dim x 4 observation matrices, per channel, for the train cars.
    obs_train: Vec<Vec<f64>>,
    /// The same for the novel cars (target channels differ, distractor channels are shared).
    obs_novel: Vec<Vec<f64>>,
}

impl SyntheticSource {
    /// Build the world; fails on zero channels, zero horizon or non-positive scales.
    pub fn new(params: SyntheticParams) -> Result<Self, FqiError> {
        if params.n_target == 0 {
            return Err(FqiError::invalid(
                "n_target",
                "0",
                "at least one channel must see the target",
            ));
        }
        if params.feature_dim == 0 || params.horizon == 0 {
            return Err(FqiError::invalid(
                "feature_dim/horizon",
                format!("{}/{}", params.feature_dim, params.horizon),
                "must be > 0",
            ));
        }
        for (name, v) in [
            ("control_gain", params.control_gain),
            ("fail_radius", params.fail_radius),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(FqiError::invalid(name, v, "must be finite and > 0"));
            }
        }
        if !(0.0..=1.0).contains(&params.distractor_persistence) {
            return Err(FqiError::invalid(
                "distractor_persistence",
                params.distractor_persistence,
                "must lie in [0, 1]",
            ));
        }
        for (name, v) in [
            ("target_speed", params.target_speed),
            ("distractor_speed", params.distractor_speed),
            ("target_noise", params.target_noise),
            ("distractor_noise", params.distractor_noise),
        ] {
            FqiError::check_nonnegative(name, v, "must be finite and >= 0")?;
        }
        let n_cl = params.n_target + params.n_distractor;
        let mut rng = ChaCha8Rng::seed_from_u64(params.structure_seed);
        let random_matrix = |rng: &mut ChaCha8Rng| -> Vec<f64> {
            (0..params.feature_dim * 4)
                .map(|_| rng.sample::<f64, _>(StandardNormal))
                .collect()
        };
        let obs_train: Vec<Vec<f64>> = (0..n_cl).map(|_| random_matrix(&mut rng)).collect();
        let mut obs_novel = obs_train.clone();
        for m in obs_novel.iter_mut().take(params.n_target) {
            *m = random_matrix(&mut rng);
        }
        Ok(Self {
            params,
            obs_train,
            obs_novel,
        })
    }

    pub fn params(&self) -> &SyntheticParams {
        &self.params
    }

    /// Flat indices of the channels that see the target (the ones FQI should weight).
    pub fn target_channels(&self) -> std::ops::Range<usize> {
        0..self.params.n_target
    }

    fn observation(&self, car_set: CarSet) -> &[Vec<f64>] {
        match car_set {
            CarSet::Train => &self.obs_train,
            CarSet::Novel => &self.obs_novel,
        }
    }

    /// ChannelTerms of every channel for hidden state (e, d).
    fn terms_into(&self, obs: &[Vec<f64>], e: &[f64; 4], d: &[f64; 4], out: &mut [ChannelTerms]) {
        let p = &self.params;
        let inv = 1.0 / p.feature_dim as f64;
        let g = p.control_gain;
        for (k, (m, t)) in obs.iter().zip(out.iter_mut()).enumerate() {
            let x = if k < p.n_target { e } else { d };
            *t = ChannelTerms::default();
            for r in 0..p.feature_dim {
                let row = &m[r * 4..r * 4 + 4];
                // z_r = -(M x)_r, J_r = -g M_r
                let z = -(row[0] * x[0] + row[1] * x[1] + row[2] * x[2] + row[3] * x[3]);
                t.zz += z * z * inv;
                for i in 0..4 {
                    let ji = -g * row[i];
                    t.jz[i] += ji * z * inv;
                    for (j, &mj) in row.iter().enumerate().skip(i) {
                        t.jj[vs_dynamics::servo::sym4_index(i, j)] += ji * (-g * mj) * inv;
                    }
                }
            }
        }
    }

    fn run_episode(
        &self,
        policy: &PolicySpec,
        noise_std: f64,
        noise_seed: u64,
        episode: &Episode,
        record: bool,
    ) -> Result<Rollout, FqiError> {
        let p = &self.params;
        let obs = self.observation(episode.car_set);
        let n_cl = self.n_cl();
        let mut world = ChaCha8Rng::seed_from_u64(mix_seed(episode.seed, 0x5EED));
        let mut noise = episode_noise_rng(noise_seed, episode);
        let v_e = random_direction(&mut world, p.target_speed);
        let v_d = random_direction(&mut world, p.distractor_speed);
        let (mut e, mut d) = ([0.0f64; 4], [0.0f64; 4]);
        let mut terms = vec![ChannelTerms::default(); n_cl];
        self.terms_into(obs, &e, &d, &mut terms);
        let mut rollout = Rollout {
            costs: Vec::with_capacity(p.horizon),
            total_cost: 0.0,
            transitions: Vec::with_capacity(if record { p.horizon } else { 0 }),
        };
        for t in 1..=p.horizon {
            let u = perturb_action(&policy_action(policy, &terms)?, noise_std, &mut noise);
            let (phi, state) = if record {
                let mut phi = vec![0.0; n_cl + ACTION_DIM];
                phi_into(&terms, &u, &mut phi)?;
                (phi, terms.clone())
            } else {
                (Vec::new(), Vec::new())
            };
            for j in 0..4 {
                let we: f64 = world.sample(StandardNormal);
                let wd: f64 = world.sample(StandardNormal);
                e[j] += v_e[j] - p.control_gain * u[j] + p.target_noise * we;
                d[j] = p.distractor_persistence * (d[j] - p.control_gain * u[j])
                    + v_d[j]
                    + p.distractor_noise * wd;
            }
            let err = e.iter().map(|x| x * x).sum::<f64>().sqrt();
            let failed = err > p.fail_radius;
            let cost = if failed {
                err * (p.horizon - t + 1) as f64
            } else {
                err
            };
            let done = failed || t == p.horizon;
            self.terms_into(obs, &e, &d, &mut terms);
            rollout.costs.push(cost);
            rollout.total_cost += cost;
            if record {
                rollout.transitions.push(Transition {
                    phi,
                    cost,
                    state,
                    next: terms.clone(),
                    done,
                    failure: failed,
                });
            }
            if done {
                break;
            }
        }
        Ok(rollout)
    }
}

fn random_direction(rng: &mut ChaCha8Rng, speed: f64) -> [f64; 4] {
    let v: [f64; 4] = std::array::from_fn(|_| rng.sample(StandardNormal));
    let n = v.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
    std::array::from_fn(|j| speed * v[j] / n)
}

impl RolloutSource for SyntheticSource {
    fn n_cl(&self) -> usize {
        self.params.n_target + self.params.n_distractor
    }

    fn run_rollouts(&mut self, req: RolloutRequest<'_>) -> Result<Vec<Rollout>, FqiError> {
        validate_policy(req.policy, self.n_cl())?;
        validate_noise(req.noise_std)?;
        let this = &*self;
        req.episodes
            .par_iter()
            .map(|ep| this.run_episode(req.policy, req.noise_std, req.noise_seed, ep, req.record))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use vs_dynamics::servo::ServoError;

    fn source() -> SyntheticSource {
        SyntheticSource::new(SyntheticParams::default()).unwrap()
    }

    #[test]
    fn recorded_phi_matches_action_taken_and_next_terms_chain() {
        let mut src = source();
        let policy = PolicySpec::Servo {
            theta: Theta::ones(src.n_cl()),
            mode: BoxMode::Clip,
        };
        let eps = [Episode::new(CarSet::Train, 3)];
        let r = &src.rollouts(&policy, 0.2, 11, &eps, true).unwrap()[0];
        assert_eq!(r.transitions.len(), r.costs.len());
        assert!((r.total_cost - r.costs.iter().sum::<f64>()).abs() < 1e-12);
        // the u_j^2 entries are those of a noisy action: not all equal to the noise-free servo's
        let clean = &src.rollouts(&policy, 0.0, 11, &eps, true).unwrap()[0];
        assert_ne!(r.transitions[0].phi, clean.transitions[0].phi);
        // initial state has zero error: phi's error terms at step 0 are |J u|^2/|y| >= 0, and
        // the noise-free servo's first action is 0 (z = 0), so its first phi is all zeros.
        assert!(clean.transitions[0].phi.iter().all(|&x| x.abs() < 1e-15));
        for tr in &r.transitions {
            assert_eq!(tr.phi.len(), src.n_cl() + 4);
            assert_eq!(tr.next.len(), src.n_cl());
            assert!(tr.phi[src.n_cl()..]
                .iter()
                .all(|&u2| (0.0..=1.0).contains(&u2)));
        }
        assert!(r.transitions.last().unwrap().done);
        assert!(r.transitions[..r.transitions.len() - 1]
            .iter()
            .all(|t| !t.done));
    }

    #[test]
    fn rollouts_are_deterministic_per_seed_and_differ_across_seeds() {
        let mut src = source();
        let policy = PolicySpec::Zero;
        let eps = [
            Episode::new(CarSet::Train, 1),
            Episode::new(CarSet::Train, 2),
        ];
        let a = src.rollouts(&policy, 0.2, 5, &eps, false).unwrap();
        let b = src.rollouts(&policy, 0.2, 5, &eps, false).unwrap();
        assert_eq!(a, b);
        assert_ne!(a[0].costs, a[1].costs);
        let c = src.rollouts(&policy, 0.2, 6, &eps, false).unwrap();
        assert_ne!(a[0].costs, c[0].costs);
    }

    #[test]
    fn zero_policy_fails_early_with_multiplied_cost() {
        // with no control the target drifts away at 0.1/step: |e| passes 1.5 well before T
        let mut src = SyntheticSource::new(SyntheticParams {
            horizon: 40,
            target_noise: 0.0,
            ..SyntheticParams::default()
        })
        .unwrap();
        let r = &src
            .rollouts(
                &PolicySpec::Zero,
                0.0,
                0,
                &[Episode::new(CarSet::Train, 9)],
                false,
            )
            .unwrap()[0];
        let t = r.costs.len();
        assert!(t < 40, "episode should end early, ran {t} steps");
        let last = *r.costs.last().unwrap();
        let prev = r.costs[t - 2];
        assert!(last > 1.5 * (40 - t + 1) as f64 - 1e-9 && last > 10.0 * prev);
    }

    #[test]
    fn synthetic_terms_match_explicit_z_and_j() {
        let src = source();
        let e = [0.3, -0.2, 0.1, 0.05];
        let d = [-0.4, 0.2, 0.0, 0.3];
        let mut terms = vec![ChannelTerms::default(); src.n_cl()];
        src.terms_into(&src.obs_train, &e, &d, &mut terms);
        let u = [0.2, -0.5, 0.7, 0.1];
        let g = src.params.control_gain;
        for (k, t) in terms.iter().enumerate() {
            let x = if k < 2 { e } else { d };
            let m = &src.obs_train[k];
            // |z - J u|^2 / |y| = |M (g u - x)|^2 / |y|
            let mut direct = 0.0;
            for r in 0..src.params.feature_dim {
                let v: f64 = (0..4).map(|i| m[r * 4 + i] * (g * u[i] - x[i])).sum();
                direct += v * v;
            }
            direct /= src.params.feature_dim as f64;
            assert!((t.error(&u) - direct).abs() < 1e-12);
        }
    }

    #[test]
    fn truncated_noise_stays_in_bounds_and_has_the_right_spread() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut sum = [0.0; 4];
        let mut sq = [0.0; 4];
        let n = 20_000;
        for _ in 0..n {
            let u = perturb_action(&[0.0, 0.0, 0.99, -3.0], 0.2, &mut rng);
            assert!(u.iter().all(|x| (-1.0..=1.0).contains(x)));
            for j in 0..4 {
                sum[j] += u[j];
                sq[j] += u[j] * u[j];
            }
        }
        let std0 = (sq[0] / n as f64 - (sum[0] / n as f64).powi(2)).sqrt();
        assert!((std0 - 0.2).abs() < 0.01, "std {std0}");
        // a mean on the bound gives samples on one side only
        assert!(sum[3] / (n as f64) < -0.8);
    }

    #[test]
    fn a_non_finite_servo_system_is_an_error_not_a_zero_action() {
        let policy = PolicySpec::Servo {
            theta: Theta::ones(2),
            mode: BoxMode::Clip,
        };
        let mut jj = [0.0; 10];
        for i in 0..4 {
            jj[vs_dynamics::servo::sym4_index(i, i)] = 1.0;
        }
        let ok = ChannelTerms {
            zz: 1.0,
            jz: [0.4, -0.2, 0.1, 0.3],
            jj,
        };
        let mut terms = vec![ok; 2];
        let u = policy_action(&policy, &terms).unwrap();
        assert!(u.iter().any(|&x| x != 0.0));
        for bad in [f64::NAN, f64::INFINITY] {
            terms[1].jz[2] = bad;
            assert!(
                matches!(
                    policy_action(&policy, &terms),
                    Err(FqiError::Servo(ServoError::NonFinite { .. }))
                ),
                "{bad}"
            );
        }
        // A finite singular system keeps the documented u = 0.
        let singular = PolicySpec::Servo {
            theta: Theta {
                w: vec![1.0; 2],
                lambda: [0.0; 4],
            },
            mode: BoxMode::Exact,
        };
        let flat = vec![
            ChannelTerms {
                zz: 1.0,
                jz: [0.5, 0.0, 0.0, 0.0],
                jj: [0.0; 10],
            };
            2
        ];
        assert_eq!(policy_action(&singular, &flat).unwrap(), [0.0; 4]);
        // One weight per term.
        assert!(matches!(
            policy_action(&policy, &flat[..1]),
            Err(FqiError::Servo(ServoError::Length { .. }))
        ));
        assert_eq!(policy_action(&PolicySpec::Zero, &terms).unwrap(), [0.0; 4]);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let mut src = source();
        let bad = PolicySpec::Servo {
            theta: Theta::ones(3),
            mode: BoxMode::Clip,
        };
        let eps = [Episode::new(CarSet::Train, 0)];
        assert!(matches!(
            src.rollouts(&bad, 0.0, 0, &eps, false),
            Err(FqiError::Theta(_))
        ));
        assert!(src
            .rollouts(&PolicySpec::Zero, -1.0, 0, &eps, false)
            .is_err());
        assert!(SyntheticSource::new(SyntheticParams {
            n_target: 0,
            ..SyntheticParams::default()
        })
        .is_err());
    }

    #[test]
    fn evaluation_is_deterministic_and_uses_the_same_initial_states_for_every_method() {
        let mut src = source();
        let n_cl = src.n_cl();
        let eps = vs_protocol::Seeds::validation();
        let ones = PolicySpec::Servo {
            theta: Theta::ones(n_cl),
            mode: BoxMode::Clip,
        };
        let mut w = vec![0.0; n_cl];
        w[0] = 1.0;
        let target_only = PolicySpec::Servo {
            theta: Theta {
                w,
                lambda: [0.1; 4],
            },
            mode: BoxMode::Clip,
        };
        let a = evaluate(&mut src, &ones, &eps).unwrap();
        let b = evaluate(&mut src, &ones, &eps).unwrap();
        assert_eq!(a, b);
        let c = evaluate(&mut src, &target_only, &eps).unwrap();
        assert_ne!(a.costs, c.costs);
        // Same initial states: the first transition of the zero-error reset state has the same
        // next-state terms whichever policy acts, when the first action is the same (u = 0 for
        // any servo at zero error), so the recorded s_1 must coincide across methods.
        let ra = src.rollouts(&ones, 0.0, 0, &eps, true).unwrap();
        let rc = src.rollouts(&target_only, 0.0, 0, &eps, true).unwrap();
        let rz = src.rollouts(&PolicySpec::Zero, 0.0, 0, &eps, true).unwrap();
        for ((x, y), z) in ra.iter().zip(&rc).zip(&rz) {
            assert_eq!(x.transitions[0].next, y.transitions[0].next);
            assert_eq!(x.transitions[0].next, z.transitions[0].next);
        }
        // different seeds give different initial conditions (drift directions)
        assert_ne!(ra[0].transitions[0].next, ra[1].transitions[0].next);
        // novel cars: same seeds, same dynamics (target error identical under u = 0), but a
        // different appearance of the target channels
        let novel: Vec<Episode> = eps
            .iter()
            .map(|e| Episode::new(CarSet::Novel, e.seed))
            .collect();
        let zt = src
            .rollouts(&PolicySpec::Zero, 0.0, 0, &eps, false)
            .unwrap();
        let zn = src
            .rollouts(&PolicySpec::Zero, 0.0, 0, &novel, false)
            .unwrap();
        assert_eq!(zt, zn);
        assert!(evaluate(&mut src, &ones, &[]).is_err());
    }
}
