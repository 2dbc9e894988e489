//! The simulator adapter: real car-following rollouts as a [`RolloutSource`].
//!
//! Each step renders every live task in one batch (vs-sim's vectorised runner), extracts the
//! features of all those frames in one call of the [`FeatureExtractor`] (pixels, the torch
//! sidecar, ONNX: the source knows only the trait), turns each into a standardized feature
//! pyramid, and hands it to that task's [`ServoPolicy`] (the one servo of the project, the
//! one the onboard controller and Python run): its terms of SPEC section 4 against the
//! episode's goal are all the servo needs to act and all FQI needs to learn (SPEC section 5).

use std::sync::Arc;

use rayon::prelude::*;
use vs_dynamics::extractor::FeatureExtractor;
use vs_dynamics::features::{FeatureMaps, FeaturePyramid, Standardizer};
use vs_dynamics::model::ModelFile;
use vs_dynamics::servo::{BoxMode, ChannelTerms, Theta};
use vs_dynamics::ServoPolicy;
use vs_sim::cars::CarSet;
use vs_sim::task::{build_world, TaskParams, TaskState};
use vs_sim::vec_env::VecCarFollowing;

use vs_fqi::rollout::{
    episode_noise_rng, perturb_action, phi_into, validate_noise, validate_policy, Episode,
    PolicySpec, Rollout, RolloutSource, Transition,
};
use vs_fqi::{FqiError, Progress};

/// Map an episode's car-set tag to the simulator's car set.
pub fn car_set(tag: &str) -> Result<CarSet, FqiError> {
    tag.parse()
        .map_err(|_| FqiError::UnknownCarSet(tag.to_string()))
}

fn source_err(e: impl std::fmt::Display) -> FqiError {
    FqiError::Source(e.to_string())
}

/// The RGB observations of one episode, in order (the first is the goal image).
pub type Frames = Vec<Vec<u8>>;

/// Per-task state: the task's servo (goal, theta, the terms of its latest observation) and
/// scratch pyramids for the goal and the current observation.
struct Slot {
    servo: ServoPolicy,
    goal: FeaturePyramid,
    y: FeaturePyramid,
}

/// Servo rollouts in the simulator with a feature extractor and a trained bilinear model.
pub struct SimSource {
    env: VecCarFollowing,
    extractor: Box<dyn FeatureExtractor>,
    standardizer: Standardizer,
    n_cl: usize,
    slots: Vec<Slot>,
    /// Raw features of one step's frames (goals first on a reset), reused every step.
    raw: Vec<FeatureMaps>,
    /// When set, the RGB observations of every step are kept (for image strips).
    capture: bool,
    captured: Vec<Frames>,
    renderer_info: String,
    progress: Progress,
}

impl SimSource {
    /// `n_envs` parallel tasks with `params`, acting through `model` on the features of
    /// `extractor`, which must be the extractor the model was trained on (same kind and
    /// channel count).
    pub fn new(
        params: TaskParams,
        n_envs: usize,
        model: &ModelFile,
        extractor: Box<dyn FeatureExtractor>,
    ) -> Result<Self, FqiError> {
        if model.feature_kind != extractor.kind() {
            return Err(FqiError::Source(format!(
                "the model was trained on {:?} features, the extractor computes {:?}",
                model.feature_kind,
                extractor.kind()
            )));
        }
        if model.dynamics.channels != extractor.channels() {
            return Err(FqiError::Source(format!(
                "the model has {} channels, the {:?} extractor gives {}",
                model.dynamics.channels,
                extractor.kind(),
                extractor.channels()
            )));
        }
        let standardizer = model
            .standardizer
            .clone()
            .ok_or_else(|| FqiError::Source("the model has no standardizer".into()))?;
        let dynamics = Arc::new(model.dynamics.clone());
        let (city, renderer) = build_world(&params).map_err(source_err)?;
        let renderer_info = renderer
            .lock()
            .map(|r| r.adapter_info())
            .unwrap_or_default();
        let env =
            VecCarFollowing::with_renderer(params, n_envs, city, renderer).map_err(source_err)?;
        let k = env.observation(0);
        let (w, h) = (k.width as usize, k.height as usize);
        let (fh, fw) = extractor.map_size(w, h).map_err(source_err)?;
        let raw0 = FeatureMaps::zeros(extractor.channels(), fh, fw);
        let pyr0 =
            FeaturePyramid::build(&raw0, &standardizer, dynamics.n_levels()).map_err(source_err)?;
        if pyr0.level_sizes() != dynamics.level_sizes()
            || pyr0.channels() * pyr0.n_levels() != dynamics.n_cl()
        {
            return Err(FqiError::Source(format!(
                "model levels {:?} do not match {}x{} images ({} feature pyramid {:?})",
                dynamics.level_sizes(),
                w,
                h,
                extractor.kind(),
                pyr0.level_sizes()
            )));
        }
        let n_cl = dynamics.n_cl();
        let slots = (0..env.len())
            .map(|_| {
                Ok(Slot {
                    servo: ServoPolicy::new(dynamics.clone(), Theta::ones(n_cl), BoxMode::Clip)
                        .map_err(source_err)?,
                    goal: pyr0.clone(),
                    y: pyr0.clone(),
                })
            })
            .collect::<Result<_, FqiError>>()?;
        Ok(Self {
            env,
            extractor,
            standardizer,
            n_cl,
            slots,
            raw: Vec::new(),
            capture: false,
            captured: Vec::new(),
            renderer_info,
            progress: Progress::Hidden,
        })
    }

    /// The vectorised environment (for its city and parameters).
    pub fn env(&self) -> &VecCarFollowing {
        &self.env
    }

    /// Show a progress bar (episodes done) on every batch of rollouts.
    pub fn set_progress(&mut self, progress: Progress) {
        self.progress = progress;
    }

    /// Which GPU adapter renders (e.g. lavapipe).
    pub fn renderer_info(&self) -> &str {
        &self.renderer_info
    }

    /// Run `policy` noise-free from `episodes` and also return every observation (RGB,
    /// including the first = goal image) of each episode.
    pub fn rollouts_with_frames(
        &mut self,
        policy: &PolicySpec,
        episodes: &[Episode],
    ) -> Result<Vec<(Rollout, Frames)>, FqiError> {
        self.capture = true;
        let out = self.rollouts(policy, 0.0, 0, episodes, false);
        self.capture = false;
        let frames = std::mem::take(&mut self.captured);
        Ok(out?.into_iter().zip(frames).collect())
    }

    /// The feature extractor's kind (e.g. "pixels").
    pub fn feature_kind(&self) -> &str {
        self.extractor.kind()
    }

    /// Features and servo terms of the latest observations of the `live` tasks (and of their
    /// goals, when `goal`): one batched extractor call for all frames, then pyramids and
    /// each task's servo's observation, in parallel.
    fn refresh(&mut self, live: &[usize], goal: bool) -> Result<(), FqiError> {
        if live.is_empty() {
            return Ok(());
        }
        let env = &self.env;
        let (w, h) = (
            env.observation(0).width as usize,
            env.observation(0).height as usize,
        );
        let mut images: Vec<&[u8]> = Vec::with_capacity(live.len() * 2);
        if goal {
            images.extend(live.iter().map(|&i| env.goal(i).rgb.as_slice()));
        }
        images.extend(live.iter().map(|&i| env.observation(i).rgb.as_slice()));
        if self.raw.len() < images.len() {
            self.raw.resize(images.len(), FeatureMaps::zeros(1, 1, 1));
        }
        let raw = &mut self.raw[..images.len()];
        self.extractor
            .extract(&images, w, h, raw)
            .map_err(source_err)?;
        let (goal_raw, obs_raw) = raw.split_at(if goal { live.len() } else { 0 });
        let std = &self.standardizer;
        let mut picked: Vec<(usize, &mut Slot)> = self
            .slots
            .iter_mut()
            .enumerate()
            .filter(|(i, _)| live.contains(i))
            .collect();
        picked
            .par_iter_mut()
            .enumerate()
            .try_for_each(|(k, (_, s))| -> Result<(), FqiError> {
                if goal {
                    s.goal.rebuild(&goal_raw[k], std).map_err(source_err)?;
                    s.servo.set_goal(&s.goal).map_err(source_err)?;
                }
                s.y.rebuild(&obs_raw[k], std).map_err(source_err)?;
                s.servo.observe(&s.y).map_err(source_err)?;
                Ok(())
            })
    }

    fn run_chunk(
        &mut self,
        policy: &PolicySpec,
        noise_std: f64,
        noise_seed: u64,
        episodes: &[Episode],
        record: bool,
        out: &mut Vec<Rollout>,
    ) -> Result<(), FqiError> {
        let n = episodes.len();
        let mut states: Vec<(usize, TaskState)> = Vec::with_capacity(n);
        for (i, ep) in episodes.iter().enumerate() {
            states.push((
                i,
                self.env
                    .initial_state(car_set(&ep.car_set)?, ep.seed)
                    .map_err(source_err)?,
            ));
        }
        self.env.reset_at(states).map_err(source_err)?;
        // The zero action reads no features: unless its transitions are recorded, its rollouts
        // extract none (through a deep extractor that is most of a rollout's time).
        let needs_features = record || !matches!(policy, PolicySpec::Zero);
        let live: Vec<usize> = (0..n).collect();
        if needs_features {
            self.refresh(&live, true)?;
        }
        let mut rngs: Vec<_> = episodes
            .iter()
            .map(|ep| episode_noise_rng(noise_seed, ep))
            .collect();
        let mut rollouts = vec![Rollout::default(); n];
        let mut frames: Vec<Frames> = vec![Vec::new(); n];
        if self.capture {
            for (i, f) in frames.iter_mut().enumerate() {
                f.push(self.env.observation(i).rgb.clone());
            }
        }
        let mut done = vec![false; n];
        let mut actions = vec![[0.0f32; 4]; self.env.len()];
        // phi of the step being taken, per task (only when recording).
        let mut phis: Vec<Vec<f64>> = if record {
            vec![vec![0.0; self.n_cl + 4]; n]
        } else {
            Vec::new()
        };
        // ... and the servo terms of the state it is taken in.
        let mut states: Vec<Vec<ChannelTerms>> = vec![Vec::new(); if record { n } else { 0 }];
        while done.iter().any(|d| !d) {
            if vs_dynamics::cancel::cancelled() {
                return Err(FqiError::Cancelled);
            }
            for i in 0..n {
                if done[i] {
                    continue;
                }
                let u = match policy {
                    PolicySpec::Servo { .. } => self.slots[i].servo.action().map_err(source_err)?,
                    PolicySpec::Zero => [0.0; 4],
                };
                let u = perturb_action(&u, noise_std, &mut rngs[i]);
                actions[i] = u.map(|x| x as f32);
            }
            let steps = self.env.step(&actions).map_err(source_err)?.to_vec();
            let stepped: Vec<usize> = (0..n).filter(|&i| !done[i] && steps[i].active).collect();
            if record {
                for &i in &stepped {
                    // phi uses the action actually taken (as the simulator realised it).
                    let u = steps[i].info.action.map(|x| x as f64);
                    let terms = self.slots[i].servo.last_terms();
                    phi_into(terms, &u, &mut phis[i])?;
                    {
                        states[i].clear();
                        states[i].extend_from_slice(terms);
                    }
                }
            }
            if needs_features {
                self.refresh(&stepped, false)?;
            }
            for &i in &stepped {
                let info = &steps[i].info;
                let r = &mut rollouts[i];
                r.costs.push(info.cost as f64);
                r.total_cost += info.cost as f64;
                if record {
                    r.transitions.push(Transition {
                        phi: phis[i].clone(),
                        cost: info.cost as f64,
                        state: std::mem::take(&mut states[i]),
                        next: self.slots[i].servo.last_terms().to_vec(),
                        done: info.done,
                        failure: info.termination.is_some_and(|t| t.is_failure()),
                    });
                }
                if self.capture {
                    frames[i].push(self.env.observation(i).rgb.clone());
                }
                done[i] = info.done;
            }
            if stepped.is_empty() {
                return Err(FqiError::Source("no task advanced in a step".into()));
            }
        }
        out.extend(rollouts);
        if self.capture {
            self.captured.extend(frames);
        }
        Ok(())
    }
}

impl RolloutSource for SimSource {
    fn n_cl(&self) -> usize {
        self.n_cl
    }

    fn rollouts(
        &mut self,
        policy: &PolicySpec,
        noise_std: f64,
        noise_seed: u64,
        episodes: &[Episode],
        record: bool,
    ) -> Result<Vec<Rollout>, FqiError> {
        validate_policy(policy, self.n_cl)?;
        validate_noise(noise_std)?;
        if let PolicySpec::Servo { theta, mode } = policy {
            for s in &mut self.slots {
                s.servo.set_theta(theta.clone()).map_err(source_err)?;
                s.servo.set_mode(*mode);
            }
        }
        let mut out = Vec::with_capacity(episodes.len());
        let n_env = self.env.len();
        let bar = self.progress.bar(episodes.len() as u64, "rollouts");
        for chunk in episodes.chunks(n_env) {
            self.run_chunk(policy, noise_std, noise_seed, chunk, record, &mut out)?;
            bar.inc(chunk.len() as u64);
        }
        bar.finish_and_clear();
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use vs_fqi::protocol::{NOVEL_CARS, TRAIN_CARS};

    /// The protocol's car-set tags are the simulator's car-set names, parsed in one place.
    #[test]
    fn the_protocol_tags_are_the_simulators_car_set_names() {
        assert_eq!(car_set(TRAIN_CARS).unwrap(), CarSet::Train);
        assert_eq!(car_set(NOVEL_CARS).unwrap(), CarSet::Novel);
        for set in CarSet::ALL {
            assert_eq!(car_set(set.name()).unwrap(), set);
        }
        assert!(matches!(car_set("Train"), Err(FqiError::UnknownCarSet(t)) if t == "Train"));
    }
}
