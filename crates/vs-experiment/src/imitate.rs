//! The privileged teacher of `imitate` (issue 35, deliverable 3), composed here because the
//! algorithm (vs-fqi's [`vs_fqi::imitate`]) knows no simulator and the teacher's law is the
//! classical baselines' (vs-baselines): during training only, a controller that sees the
//! ground truth (IBVS on the ground-truth box by default, the baselines' gain 1.30) labels
//! the states the servo visits; the servo is fitted to reproduce it from images alone.

use serde::{Deserialize, Serialize};
use vs_baselines::law::{InteractionAt, QuadKinematics};
use vs_baselines::sources::{Controller, EpisodeGoal, SourceInput, Variant};
use vs_dynamics::servo::Theta;
use vs_fqi::imitate::{
    residuals, run, Actor, ImitateParams, ImitationResult, LabelledRollout, LabelledState,
    Residuals, TeacherSource,
};
use vs_fqi::rollout::{PolicySpec, Rollout, RolloutRequest, RolloutSource};
use vs_fqi::FqiError;
use vs_protocol::{CarSet, Episode, FromInput, Progress, Seeds};
use vs_sim::camera::CameraIntrinsics;
use vs_sim::vec_env::VecCarFollowing;

use crate::sim_source::{SimSource, StepTeacher};

/// The `[imitate]` table: the algorithm's parameters and the teacher.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ImitateConfig {
    #[serde(flatten)]
    pub params: ImitateParams,
    /// The teacher: a classical baseline on ground truth (`vs_baselines::Variant` ids:
    /// "ibvs-bbox", "ibvs-next-bbox", "pbvs-next-pose", ...).
    pub teacher: Variant,
    /// Its gain (the baselines' validation pick for IBVS on the box: 1.30).
    pub teacher_gain: f64,
    /// Held-out episodes per car set on which the residual is reported (diagnostic only:
    /// they select nothing and are reported apart from the method's trajectories); 0: none.
    pub residual_episodes: usize,
}

impl Default for ImitateConfig {
    fn default() -> Self {
        Self {
            params: ImitateParams::default(),
            teacher: Variant::IbvsBbox,
            teacher_gain: 1.30,
            residual_episodes: 10,
        }
    }
}

impl ImitateConfig {
    pub fn validate(&self) -> Result<(), FqiError> {
        self.params.validate()?;
        if self.teacher == Variant::Zero {
            return Err(FqiError::invalid(
                "teacher",
                self.teacher,
                "the zero action teaches nothing: a ground-truth law (ibvs-bbox, ...)",
            ));
        }
        if !(self.teacher_gain.is_finite() && self.teacher_gain > 0.0) {
            return Err(FqiError::invalid(
                "teacher_gain",
                self.teacher_gain,
                "must be finite and > 0",
            ));
        }
        if self.residual_episodes > Seeds::PER_ITER as usize {
            return Err(FqiError::invalid(
                "residual_episodes",
                self.residual_episodes,
                "at most 1000",
            ));
        }
        Ok(())
    }

    fn controller(&self) -> Controller {
        Controller {
            variant: self.teacher,
            gain: self.teacher_gain,
            interaction: InteractionAt::Mean,
        }
    }
}

fn teacher_err(e: impl std::fmt::Display) -> FqiError {
    FqiError::Source(format!("teacher: {e}"))
}

/// A classical controller on the simulator's ground truth as a [`StepTeacher`].
pub struct GroundTruthTeacher {
    controller: Controller,
    kin: QuadKinematics,
    intrinsics: CameraIntrinsics,
    dt: f32,
    goals: Vec<Option<EpisodeGoal>>,
}

impl GroundTruthTeacher {
    pub fn new(controller: Controller, env: &VecCarFollowing) -> Result<Self, FqiError> {
        controller.validate().map_err(teacher_err)?;
        let params = env.core(0).params();
        Ok(Self {
            controller,
            kin: QuadKinematics::from_task(params).map_err(teacher_err)?,
            intrinsics: params.intrinsics,
            dt: params.dt,
            goals: vec![None; env.len()],
        })
    }
}

impl StepTeacher for GroundTruthTeacher {
    fn begin(&mut self, env: &VecCarFollowing, slot: usize) -> Result<(), FqiError> {
        let state = env
            .core(slot)
            .state()
            .ok_or_else(|| teacher_err(format!("task {slot} has no state after its reset")))?;
        self.goals[slot] = Some(EpisodeGoal::new(state, env.goal(slot), &self.intrinsics));
        Ok(())
    }

    fn act(&mut self, env: &VecCarFollowing, slot: usize) -> Result<Option<[f64; 4]>, FqiError> {
        let goal = self.goals[slot]
            .as_ref()
            .ok_or_else(|| teacher_err(format!("task {slot} has no episode goal")))?;
        let core = env.core(slot);
        let (Some(state), Some(mut truth)) = (core.state(), env.results()[slot].truth) else {
            return Err(teacher_err(format!(
                "task {slot} lost its state or ground truth"
            )));
        };
        if self.controller.variant.uses_box() {
            // The visible box of the current frame, as the classical runner reads it.
            truth.bbox = env.observation(slot).car_bbox();
        }
        let input = SourceInput {
            truth: &truth,
            car: &state.car,
            driver: core.driver(),
            dt: self.dt,
        };
        let step = self
            .controller
            .act(&self.kin, &self.intrinsics, goal, &input)
            .map_err(teacher_err)?;
        Ok((!step.blind).then_some(step.u))
    }
}

/// The simulator with its ground-truth teacher: vs-fqi's [`TeacherSource`].
pub struct TaughtSource<'a> {
    pub src: &'a mut SimSource,
    pub teacher: GroundTruthTeacher,
}

impl<'a> TaughtSource<'a> {
    pub fn new(src: &'a mut SimSource, cfg: &ImitateConfig) -> Result<Self, FqiError> {
        let teacher = GroundTruthTeacher::new(cfg.controller(), src.env())?;
        Ok(Self { src, teacher })
    }
}

impl RolloutSource for TaughtSource<'_> {
    fn n_cl(&self) -> usize {
        self.src.n_cl()
    }

    fn run_rollouts(&mut self, req: RolloutRequest<'_>) -> Result<Vec<Rollout>, FqiError> {
        self.src.run_rollouts(req)
    }
}

impl TeacherSource for TaughtSource<'_> {
    fn labelled_rollouts(
        &mut self,
        actor: &Actor,
        episodes: &[Episode],
    ) -> Result<Vec<LabelledRollout>, FqiError> {
        // The terms are the servo's whatever its theta; theta = 1 when the teacher flies.
        let ones = PolicySpec::Servo {
            theta: Theta::ones(self.src.n_cl()),
            mode: vs_dynamics::servo::BoxMode::Clip,
        };
        let (policy, teacher_acts) = match actor {
            Actor::Teacher => (&ones, true),
            Actor::Student(p) => (p, false),
        };
        let (rollouts, labels) =
            self.src
                .rollouts_taught(&mut self.teacher, teacher_acts, policy, episodes)?;
        Ok(rollouts
            .into_iter()
            .zip(labels)
            .map(|(r, labels)| LabelledRollout {
                total_cost: r.total_cost,
                steps: r.costs.len(),
                states: r
                    .transitions
                    .into_iter()
                    .zip(labels)
                    .filter_map(|(t, label)| {
                        label.map(|u| LabelledState {
                            terms: t.state,
                            teacher: u,
                        })
                    })
                    .collect(),
            })
            .collect())
    }
}

/// The residual on held-out states of one car set: the student's own rollouts, labelled.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HeldOutResidual {
    pub car_set: CarSet,
    pub episodes: usize,
    #[serde(flatten)]
    pub residuals: Residuals,
}

/// What `imitate` records in results.json.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImitationRecord {
    pub teacher: Variant,
    pub teacher_gain: f64,
    pub result: ImitationResult,
    /// Held-out residuals, train and novel cars (diagnostic trajectories, not counted as
    /// the method's: they select nothing).
    pub held_out: Vec<HeldOutResidual>,
}

/// The held-out episodes of the residual: FQI training seeds of iteration 90 on (no method
/// of the pipeline flies them), on each car set.
fn residual_episodes(n: usize, car_set: CarSet) -> Result<Vec<Episode>, FqiError> {
    Ok(Seeds::training(90, n)?
        .into_iter()
        .map(|e| Episode::new(car_set, e.seed))
        .collect())
}

/// Run `imitate` on `src`: DAgger with the teacher, then the held-out residual of the best theta.
pub fn imitate(
    src: &mut SimSource,
    cfg: &ImitateConfig,
    mode: vs_dynamics::servo::BoxMode,
    progress: Progress,
) -> Result<ImitationRecord, FqiError> {
    cfg.validate()?;
    let params = ImitateParams {
        mode,
        ..cfg.params.clone()
    };
    let mut taught = TaughtSource::new(src, cfg)?;
    let result = run(&mut taught, &params, progress)?;
    let mut held_out = Vec::new();
    if cfg.residual_episodes > 0 {
        let policy = PolicySpec::Servo {
            theta: result.best_theta.clone(),
            mode,
        };
        for car_set in CarSet::ALL {
            let eps = residual_episodes(cfg.residual_episodes, car_set)?;
            let states: Vec<LabelledState> = taught
                .labelled_rollouts(&Actor::Student(policy.clone()), &eps)?
                .into_iter()
                .flat_map(|r| r.states)
                .collect();
            if states.is_empty() {
                continue;
            }
            held_out.push(HeldOutResidual {
                car_set,
                episodes: eps.len(),
                residuals: residuals(&states, &result.best_theta, params.reg, mode, params.passes)?,
            });
        }
    }
    Ok(ImitationRecord {
        teacher: cfg.teacher,
        teacher_gain: cfg.teacher_gain,
        result,
        held_out,
    })
}
