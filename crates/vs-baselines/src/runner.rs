//! Rollouts of the classical baselines in the simulator: N tasks stepped in parallel and
//! rendered in one batch (vs-sim's [`VecCarFollowing`]), fed from a queue of jobs
//! (episode + controller) in vs-sim's one episode loop ([`vs_sim::episodes`]): a task that
//! finishes is reset at once with the next job, so the batch stays full when episodes end
//! early.

use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use vs_sim::camera::CameraIntrinsics;
use vs_sim::cars::CarSet as SimCars;
use vs_sim::episodes::{self, ActStep, Agent, EpisodeError, RunError, Running, Start, Stepped};
use vs_sim::task::{build_world, SharedRenderer, TaskParams, TaskState, Termination};
use vs_sim::vec_env::VecCarFollowing;

use crate::law::QuadKinematics;
use crate::sources::{Controller, EpisodeGoal, SourceInput};
use crate::BaselineError;
use vs_protocol::{CarSet, Episode, EvalStats, Progress};

fn sim_err(e: impl std::fmt::Display) -> BaselineError {
    BaselineError::Simulator(e.to_string())
}

/// The simulator's cars for the protocol's car set (the same names: see the tests); every
/// simulator adapter (this runner, vs-experiment's rollout source) maps through it.
pub fn sim_cars(set: CarSet) -> SimCars {
    match set {
        CarSet::Train => SimCars::Train,
        CarSet::Novel => SimCars::Novel,
    }
}

/// One rollout to run: which episode, with which controller.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Job {
    pub episode: Episode,
    pub controller: Controller,
}

/// The outcome of one job.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ClassicalRollout {
    /// Undiscounted trajectory cost (SPEC section 1).
    pub total_cost: f64,
    /// Steps taken.
    pub steps: usize,
    /// Why the episode ended.
    pub termination: Option<Termination>,
    /// Steps on which the source saw no car pixel (zero action).
    pub blind_steps: usize,
    /// Steps on which the law's action was clipped to the box.
    pub clipped_steps: usize,
}

/// Timing of one batch of jobs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct BatchTiming {
    /// Wall time of the whole batch: simulation, rendering, ground truth and control.
    pub wall_seconds: f64,
    /// Time spent in the controllers alone (sources, including the box from the instance-id
    /// image for IBVS, and laws), summed over calls.
    pub controller_seconds: f64,
    /// Environment steps taken, all tasks together.
    pub steps: usize,
}

impl BatchTiming {
    /// Steps per second of the controller alone (one thread).
    pub fn controller_rate(&self) -> f64 {
        self.steps as f64 / self.controller_seconds.max(1e-12)
    }

    /// Steps per second of the whole loop, rendering included, all parallel tasks together.
    pub fn rate_with_rendering(&self) -> f64 {
        self.steps as f64 / self.wall_seconds.max(1e-12)
    }
}

/// The jobs' controllers as the agent of vs-sim's episode loop.
struct Controllers<'a> {
    jobs: &'a [Job],
    kin: &'a QuadKinematics,
    intrinsics: &'a CameraIntrinsics,
    dt: f32,
    /// The running episode's goal, per task.
    goals: Vec<Option<EpisodeGoal>>,
    /// (blind, clipped) steps per job.
    counts: Vec<(usize, usize)>,
    /// Time in the controllers alone (sources and laws).
    controller_time: Duration,
    ended: &'a dyn Fn(),
}

impl Agent for Controllers<'_> {
    type Error = BaselineError;

    fn start(&mut self, at: Start<'_>) -> Result<Option<TaskState>, BaselineError> {
        let Some(job) = self.jobs.get(at.episode) else {
            return Ok(None);
        };
        let ep = &job.episode;
        Ok(Some(
            at.env
                .initial_state(sim_cars(ep.car_set), ep.seed)
                .map_err(sim_err)?,
        ))
    }

    fn begin(&mut self, env: &VecCarFollowing, fresh: &[Running]) -> Result<(), BaselineError> {
        for r in fresh {
            let state = env.core(r.slot).state().ok_or_else(|| {
                BaselineError::Simulator(format!("task {} has no state after its reset", r.slot))
            })?;
            self.goals[r.slot] = Some(EpisodeGoal::new(state, env.goal(r.slot), self.intrinsics));
        }
        Ok(())
    }

    fn act(&mut self, at: ActStep<'_>) -> Result<(), BaselineError> {
        let env = at.env;
        for &Running {
            slot: i,
            episode: j,
        } in at.running
        {
            let goal = self.goals[i].as_ref().ok_or_else(|| {
                BaselineError::Simulator(format!("task {i} (job {j}) has no episode goal"))
            })?;
            let core = env.core(i);
            let (Some(state), Some(mut truth)) = (core.state(), env.results()[i].truth) else {
                return Err(BaselineError::Simulator(format!(
                    "task {i} lost its state or ground truth mid-episode"
                )));
            };
            let controller = &self.jobs[j].controller;
            let t0 = Instant::now();
            if controller.variant.uses_box() {
                // The box source's own work, timed with the controller: the visible box
                // from the instance-id image (the same box as the ground truth's).
                truth.bbox = env.observation(i).car_bbox();
            }
            let input = SourceInput {
                truth: &truth,
                car: &state.car,
                driver: core.driver(),
                dt: self.dt,
            };
            let step = controller.act(self.kin, self.intrinsics, goal, &input)?;
            self.controller_time += t0.elapsed();
            self.counts[j].0 += usize::from(step.blind);
            self.counts[j].1 += usize::from(step.clipped);
            at.actions[i] = step.u.map(|x| x as f32);
        }
        Ok(())
    }

    fn stepped(&mut self, _env: &VecCarFollowing, steps: &[Stepped]) -> Result<(), BaselineError> {
        for s in steps.iter().filter(|s| s.ended) {
            self.goals[s.run.slot] = None;
            (self.ended)();
        }
        Ok(())
    }

    fn cancelled(&self) -> bool {
        // Ctrl-C from the Python bindings (`vs_dynamics::cancel`): stop at the next step.
        vs_dynamics::cancel::cancelled()
    }
}

/// Runs classical controllers in the simulator.
pub struct ClassicalRunner {
    env: VecCarFollowing,
    kin: QuadKinematics,
    intrinsics: CameraIntrinsics,
    dt: f32,
    progress: Progress,
    renderer_info: String,
}

impl ClassicalRunner {
    /// `parallel` tasks with `params`, with their own city and renderer.
    pub fn new(params: TaskParams, parallel: usize) -> Result<Self, BaselineError> {
        let (city, renderer) = build_world(&params).map_err(sim_err)?;
        Self::with_world(params, parallel, city, renderer)
    }

    /// `parallel` tasks drawing with a shared renderer (`city` must be the renderer's).
    pub fn with_world(
        params: TaskParams,
        parallel: usize,
        city: std::sync::Arc<vs_sim::city::City>,
        renderer: SharedRenderer,
    ) -> Result<Self, BaselineError> {
        let kin = QuadKinematics::from_task(&params)?;
        let (intrinsics, dt) = (params.intrinsics, params.dt);
        let renderer_info = renderer
            .lock()
            .map(|r| r.adapter_info())
            .unwrap_or_default();
        let env =
            VecCarFollowing::with_renderer(params, parallel, city, renderer).map_err(sim_err)?;
        Ok(Self {
            env,
            kin,
            intrinsics,
            dt,
            progress: Progress::Hidden,
            renderer_info,
        })
    }

    /// Show a progress bar (jobs done) on every batch.
    pub fn set_progress(&mut self, progress: Progress) {
        self.progress = progress;
    }

    /// Which GPU adapter renders.
    pub fn renderer_info(&self) -> &str {
        &self.renderer_info
    }

    /// Number of tasks stepped together.
    pub fn parallel(&self) -> usize {
        self.env.len()
    }

    /// The kinematics the laws use.
    pub fn kinematics(&self) -> &QuadKinematics {
        &self.kin
    }

    /// Run every job to the end of its episode; results in job order.
    pub fn run(
        &mut self,
        jobs: &[Job],
        msg: &'static str,
    ) -> Result<(Vec<ClassicalRollout>, BatchTiming), BaselineError> {
        for j in jobs {
            j.controller.validate()?;
        }
        let n = self.env.len();
        let start = Instant::now();
        let bar = self.progress.bar(jobs.len() as u64, msg);
        let mut agent = Controllers {
            jobs,
            kin: &self.kin,
            intrinsics: &self.intrinsics,
            dt: self.dt,
            goals: vec![None; n],
            counts: vec![(0, 0); jobs.len()],
            controller_time: Duration::ZERO,
            ended: &|| bar.inc(1),
        };
        let outcomes = episodes::run(&mut self.env, &mut agent, None).map_err(|e| match e {
            RunError::Agent(e) => e,
            RunError::Episode(EpisodeError::Cancelled) => BaselineError::Cancelled,
            RunError::Episode(e) => sim_err(e),
        })?;
        bar.finish_and_clear();
        if outcomes.len() != jobs.len() {
            return Err(BaselineError::Simulator(format!(
                "{} of {} jobs finished",
                outcomes.len(),
                jobs.len()
            )));
        }
        let timing = BatchTiming {
            wall_seconds: start.elapsed().as_secs_f64(),
            controller_seconds: agent.controller_time.as_secs_f64(),
            steps: outcomes.iter().map(|o| o.steps()).sum(),
        };
        let out = outcomes
            .into_iter()
            .zip(&agent.counts)
            .map(|(o, &(blind_steps, clipped_steps))| ClassicalRollout {
                total_cost: o.total_cost,
                steps: o.steps(),
                termination: o.termination,
                blind_steps,
                clipped_steps,
            })
            .collect();
        Ok((out, timing))
    }

    /// Run one controller from each episode: mean +- standard error of the trajectory costs
    /// (SPEC section 7), the rollouts and the timing.
    pub fn evaluate(
        &mut self,
        controller: &Controller,
        episodes: &[Episode],
        msg: &'static str,
    ) -> Result<(EvalStats, Vec<ClassicalRollout>, BatchTiming), BaselineError> {
        let jobs: Vec<Job> = episodes
            .iter()
            .map(|&episode| Job {
                episode,
                controller: *controller,
            })
            .collect();
        let (rollouts, timing) = self.run(&jobs, msg)?;
        let stats = EvalStats::from_costs(rollouts.iter().map(|r| r.total_cost).collect())?;
        Ok((stats, rollouts, timing))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The protocol's car sets are the simulator's halves of the same name.
    #[test]
    fn each_protocol_car_set_is_the_simulators_of_its_name() {
        for set in CarSet::ALL {
            assert_eq!(sim_cars(set).name(), set.name());
            assert_eq!(set.name().parse::<SimCars>(), Ok(sim_cars(set)));
        }
        assert_eq!(SimCars::ALL.len(), CarSet::ALL.len());
    }
}
