//! The simulator adapter: real car-following rollouts as a [`RolloutSource`].
//!
//! The rollouts run in vs-sim's one episode loop ([`vs_sim::episodes`]): each step renders
//! every live task in one batch, extracts the features of all those frames in one call of
//! the [`FeatureExtractor`] (pixels, the torch sidecar, ONNX: the source knows only the
//! trait), turns each into a standardized feature pyramid, and hands it to that task's
//! [`ServoPolicy`] (the one servo of the project, the one the onboard controller and Python
//! run): its terms of SPEC section 4 against the episode's goal are all the servo needs to
//! act and all FQI needs to learn (SPEC section 5). A task whose episode ends starts the next
//! one at once, so the batch stays full.

use std::sync::Arc;

use rayon::prelude::*;
use vs_dynamics::extractor::FeatureExtractor;
use vs_dynamics::features::{FeatureMaps, FeaturePyramid, Standardizer};
use vs_dynamics::model::ModelFile;
use vs_dynamics::servo::{BoxMode, ChannelTerms, Theta};
use vs_dynamics::ServoPolicy;
use vs_protocol::{Episode, Progress};
use vs_sim::episodes::{self, ActStep, Agent, EpisodeError, RunError, Running, Start, Stepped};
use vs_sim::task::{build_world, TaskParams, TaskState};
use vs_sim::vec_env::VecCarFollowing;

use vs_fqi::rollout::{
    episode_noise_rng, perturb_action, phi_into, validate_noise, validate_policy, NoiseRng,
    PolicySpec, Rollout, RolloutRequest, RolloutSource, Transition,
};
use vs_fqi::FqiError;

pub use vs_baselines::sim_cars;

fn source_err(e: impl std::fmt::Display) -> FqiError {
    FqiError::Source(e.to_string())
}

/// An error of vs-sim's episode loop as the rollout source's.
pub fn episode_err(e: RunError<FqiError>) -> FqiError {
    match e {
        RunError::Agent(e) => e,
        RunError::Episode(EpisodeError::Cancelled) => FqiError::Cancelled,
        RunError::Episode(e) => source_err(e),
    }
}

/// The RGB observations of one episode, in order (the first is the goal image).
pub type Frames = Vec<Vec<u8>>;

/// One episode as [`SimSource::rollouts_captured`] keeps it.
#[derive(Clone, Debug, Default)]
pub struct Captured {
    /// Every observation, the first one's included.
    pub frames: Frames,
    /// The normalized actions the simulator realised, one per step.
    pub actions: Vec<[f32; 4]>,
    /// Whether the episode ended in a failure (the car lost or too close), not at the horizon.
    pub failed: bool,
    /// The quad's body pose and the car's pose of every observation's state, from the
    /// ground truth ([`crate::episode_bag::truth_poses`]; empty where the task has none).
    pub poses: Vec<([f32; 7], [f32; 7])>,
}

/// A teacher that acts on the simulator's ground truth, supplied by the composing layer
/// ([`crate::imitate`]'s IBVS on the ground-truth box): it labels every state a rollout
/// visits, and may fly the rollout itself.
pub trait StepTeacher {
    /// An episode starts in task `slot` (its goal image and state are set).
    fn begin(&mut self, env: &VecCarFollowing, slot: usize) -> Result<(), FqiError>;
    /// Its normalized action in task `slot`'s current state, or None where it sees nothing.
    fn act(&mut self, env: &VecCarFollowing, slot: usize) -> Result<Option<[f64; 4]>, FqiError>;
}

/// A teacher's labels, per episode one per step (None where it saw nothing).
pub type Labels = Vec<Vec<Option<[f64; 4]>>>;

/// Per-task state: the task's servo (goal, theta, the terms of its latest observation) and
/// scratch pyramids for the goal and the current observation.
struct Slot {
    servo: ServoPolicy,
    goal: FeaturePyramid,
    y: FeaturePyramid,
}

/// The per-task servos and the extractor that feeds them.
struct Servos {
    extractor: Box<dyn FeatureExtractor>,
    standardizer: Standardizer,
    slots: Vec<Slot>,
    /// Raw features of one step's frames (goals first on a reset), reused every step.
    raw: Vec<FeatureMaps>,
}

/// Servo rollouts in the simulator with a feature extractor and a trained bilinear model.
pub struct SimSource {
    env: VecCarFollowing,
    servos: Servos,
    n_cl: usize,
    /// When set, the RGB observations of every step are kept (for image strips).
    capture: bool,
    captured: Vec<Captured>,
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
            servos: Servos {
                extractor,
                standardizer,
                slots,
                raw: Vec::new(),
            },
            n_cl,
            capture: false,
            captured: Vec::new(),
            renderer_info,
            progress: Progress::Hidden,
        })
    }

    /// Every task's servo acts as `spec` says: its window and feedforward (the box mode is
    /// each rollout's policy's, [`PolicySpec::Servo`]).
    pub fn set_servo(&mut self, spec: vs_dynamics::ServoSpec) -> Result<(), FqiError> {
        for slot in &mut self.servos.slots {
            let mode = slot.servo.mode();
            slot.servo
                .set_spec(vs_dynamics::ServoSpec { mode, ..spec })
                .map_err(source_err)?;
        }
        Ok(())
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
        Ok(self
            .rollouts_captured(policy, 0.0, 0, episodes)?
            .into_iter()
            .map(|(r, c)| (r, c.frames))
            .collect())
    }

    /// Run `policy` from `episodes` with exploration noise (as [`RolloutSource::rollouts`]
    /// does) and also return each episode's observations, actions and how it ended.
    pub fn rollouts_captured(
        &mut self,
        policy: &PolicySpec,
        noise_std: f64,
        noise_seed: u64,
        episodes: &[Episode],
    ) -> Result<Vec<(Rollout, Captured)>, FqiError> {
        self.capture = true;
        let out = self.rollouts(policy, noise_std, noise_seed, episodes, false);
        self.capture = false;
        let captured = std::mem::take(&mut self.captured);
        Ok(out?.into_iter().zip(captured).collect())
    }

    /// Noise-free rollouts from `episodes` with every step recorded and labelled by
    /// `teacher`; the teacher flies them when `teacher_acts`, else `policy` does (the servo
    /// terms recorded are `policy`'s servo's either way: window, feedforward on the actions
    /// realised).
    pub fn rollouts_taught(
        &mut self,
        teacher: &mut dyn StepTeacher,
        teacher_acts: bool,
        policy: &PolicySpec,
        episodes: &[Episode],
    ) -> Result<(Vec<Rollout>, Labels), FqiError> {
        let req = RolloutRequest {
            policy,
            noise_std: 0.0,
            noise_seed: 0,
            episodes,
            record: true,
        };
        self.run(req, Some((teacher, teacher_acts)))
    }

    /// The feature extractor back (the source is done).
    pub fn into_extractor(self) -> Box<dyn FeatureExtractor> {
        self.servos.extractor
    }

    /// The feature extractor's kind (e.g. "pixels").
    pub fn feature_kind(&self) -> &str {
        self.servos.extractor.kind()
    }
}

impl Servos {
    /// Features and servo terms of the latest observations of the `live` tasks (and of their
    /// goals, when `goal`): one batched extractor call for all frames, then pyramids and
    /// each task's servo's observation, in parallel.
    fn refresh(
        &mut self,
        env: &VecCarFollowing,
        live: &[usize],
        goal: bool,
    ) -> Result<(), FqiError> {
        if live.is_empty() {
            return Ok(());
        }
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
}

/// One call of [`RolloutSource::rollouts`]: the servos as the agent of vs-sim's episode loop,
/// recording what the call asks for.
struct RolloutRun<'a> {
    servos: &'a mut Servos,
    episodes: &'a [Episode],
    policy: &'a PolicySpec,
    noise_std: f64,
    /// Exploration noise, one generator per episode (SPEC 5: seeded by the episode).
    rngs: Vec<NoiseRng>,
    record: bool,
    /// The zero action reads no features: unless its transitions are recorded, its rollouts
    /// extract none (through a deep extractor that is most of a rollout's time).
    needs_features: bool,
    /// Transitions per episode (when recording).
    transitions: Vec<Vec<Transition>>,
    /// Observations, actions and endings per episode (when capturing).
    captured: Option<Vec<Captured>>,
    /// phi of the step being taken and the servo terms of the state it is taken in, per task
    /// (when recording).
    phis: Vec<Vec<f64>>,
    states: Vec<Vec<ChannelTerms>>,
    ended: &'a dyn Fn(),
    /// The teacher labelling every step, and whether it flies ([`SimSource::rollouts_taught`]).
    teacher: Option<(&'a mut dyn StepTeacher, bool)>,
    /// Its label of the step being taken, per task, and the labels per episode.
    pending: Vec<Option<[f64; 4]>>,
    labels: Labels,
}

/// The poses of task `slot`'s current state, where its task keeps a ground truth.
fn truth_poses_of(env: &VecCarFollowing, slot: usize) -> Option<([f32; 7], [f32; 7])> {
    let mount = env.core(slot).params().mount.mount();
    env.results()[slot]
        .truth
        .as_ref()
        .map(|t| crate::episode_bag::truth_poses(t, &mount))
}

impl Agent for RolloutRun<'_> {
    type Error = FqiError;

    fn start(&mut self, at: Start<'_>) -> Result<Option<TaskState>, FqiError> {
        let Some(ep) = self.episodes.get(at.episode) else {
            return Ok(None);
        };
        let state = at
            .env
            .initial_state(sim_cars(ep.car_set), ep.seed)
            .map_err(source_err)?;
        Ok(Some(state))
    }

    fn begin(&mut self, env: &VecCarFollowing, fresh: &[Running]) -> Result<(), FqiError> {
        if let Some(captured) = &mut self.captured {
            for r in fresh {
                let c = &mut captured[r.episode];
                c.frames.push(env.observation(r.slot).rgb.clone());
                c.poses.extend(truth_poses_of(env, r.slot));
            }
        }
        if self.needs_features {
            let live: Vec<usize> = fresh.iter().map(|r| r.slot).collect();
            self.servos.refresh(env, &live, true)?;
        }
        if let Some((teacher, _)) = &mut self.teacher {
            for r in fresh {
                teacher.begin(env, r.slot)?;
            }
        }
        Ok(())
    }

    fn act(&mut self, step: ActStep<'_>) -> Result<(), FqiError> {
        let env = step.env;
        for r in step.running {
            if let Some((teacher, flies)) = &mut self.teacher {
                let label = teacher.act(env, r.slot)?;
                self.pending[r.slot] = label;
                if *flies {
                    // A blind teacher holds still (the classical runner's rule).
                    step.actions[r.slot] = label.unwrap_or([0.0; 4]).map(|x| x as f32);
                    continue;
                }
            }
            let u = match self.policy {
                PolicySpec::Servo { .. } => self.servos.slots[r.slot]
                    .servo
                    .action()
                    .map_err(source_err)?,
                PolicySpec::Zero => [0.0; 4],
            };
            let u = perturb_action(&u, self.noise_std, &mut self.rngs[r.episode]);
            step.actions[r.slot] = u.map(|x| x as f32);
        }
        Ok(())
    }

    fn stepped(&mut self, env: &VecCarFollowing, steps: &[Stepped]) -> Result<(), FqiError> {
        if self.record {
            for s in steps {
                // phi uses the action actually taken (as the simulator realised it).
                let u = s.step.info.action.map(|x| x as f64);
                let i = s.run.slot;
                let terms = self.servos.slots[i].servo.last_terms();
                phi_into(terms, &u, &mut self.phis[i])?;
                self.states[i].clear();
                self.states[i].extend_from_slice(terms);
            }
        }
        if self.needs_features {
            // The servo learns the action the simulator realised (its feedforward predicts
            // from it), then observes where it led.
            for s in steps {
                let u = s.step.info.action.map(|x| x as f64);
                self.servos.slots[s.run.slot]
                    .servo
                    .applied(&u)
                    .map_err(source_err)?;
            }
            let live: Vec<usize> = steps.iter().map(|s| s.run.slot).collect();
            self.servos.refresh(env, &live, false)?;
        }
        for s in steps {
            let (i, info) = (s.run.slot, &s.step.info);
            if self.record {
                self.transitions[s.run.episode].push(Transition {
                    phi: self.phis[i].clone(),
                    cost: info.cost as f64,
                    state: std::mem::take(&mut self.states[i]),
                    next: self.servos.slots[i].servo.last_terms().to_vec(),
                    done: info.done,
                    failure: info.termination.is_some_and(|t| t.is_failure()),
                });
            }
            if self.teacher.is_some() {
                self.labels[s.run.episode].push(self.pending[i].take());
            }
            if let Some(captured) = &mut self.captured {
                let c = &mut captured[s.run.episode];
                c.frames.push(env.observation(i).rgb.clone());
                c.poses.extend(truth_poses_of(env, i));
                c.actions.push(info.action);
                c.failed = info.termination.is_some_and(|t| t.is_failure());
            }
            if s.ended {
                (self.ended)();
            }
        }
        Ok(())
    }

    fn cancelled(&self) -> bool {
        vs_dynamics::cancel::cancelled()
    }
}

impl RolloutSource for SimSource {
    fn n_cl(&self) -> usize {
        self.n_cl
    }

    fn run_rollouts(&mut self, req: RolloutRequest<'_>) -> Result<Vec<Rollout>, FqiError> {
        Ok(self.run(req, None)?.0)
    }
}

impl SimSource {
    /// [`RolloutSource::run_rollouts`], labelled by a teacher when one is given.
    fn run(
        &mut self,
        req: RolloutRequest<'_>,
        teacher: Option<(&mut dyn StepTeacher, bool)>,
    ) -> Result<(Vec<Rollout>, Labels), FqiError> {
        let RolloutRequest {
            policy,
            noise_std,
            noise_seed,
            episodes,
            record,
        } = req;
        validate_policy(policy, self.n_cl)?;
        validate_noise(noise_std)?;
        if let PolicySpec::Servo { theta, mode } = policy {
            for s in &mut self.servos.slots {
                s.servo.set_theta(theta.clone()).map_err(source_err)?;
                s.servo.set_mode(*mode);
            }
        }
        let bar = self.progress.bar(episodes.len() as u64, "rollouts");
        let n_slots = self.env.len();
        let width = if record { self.n_cl + 4 } else { 0 };
        let mut run = RolloutRun {
            servos: &mut self.servos,
            episodes,
            policy,
            noise_std,
            rngs: episodes
                .iter()
                .map(|ep| episode_noise_rng(noise_seed, ep))
                .collect(),
            record,
            needs_features: record || !matches!(policy, PolicySpec::Zero),
            transitions: vec![Vec::new(); episodes.len()],
            captured: self
                .capture
                .then(|| vec![Captured::default(); episodes.len()]),
            phis: vec![vec![0.0; width]; n_slots],
            states: vec![Vec::new(); n_slots],
            ended: &|| bar.inc(1),
            labels: vec![Vec::new(); if teacher.is_some() { episodes.len() } else { 0 }],
            pending: vec![None; n_slots],
            teacher: teacher.map(|(t, flies)| (t as &mut dyn StepTeacher, flies)),
        };
        let outcomes = episodes::run(&mut self.env, &mut run, None).map_err(episode_err)?;
        bar.finish_and_clear();
        if let Some(captured) = run.captured.take() {
            self.captured.extend(captured);
        }
        let rollouts = outcomes
            .into_iter()
            .zip(run.transitions)
            .map(|(o, transitions)| Rollout {
                costs: o.costs.iter().map(|&c| c as f64).collect(),
                total_cost: o.total_cost,
                transitions,
            })
            .collect();
        Ok((rollouts, run.labels))
    }
}
