//! N car-following tasks sharing one renderer: the states step in parallel (rayon), then
//! all views render in one batched [`crate::render::Renderer::render_into`] call. This is
//! what rollouts use (SPEC section 1: "batch many cameras per submit").
//!
//! A finished task is skipped (its result says `active: false, done: true`) until it is
//! reset. Buffers are reused: a step allocates nothing.

use std::sync::Arc;

use rayon::prelude::*;

use crate::cars::CarSet;
use crate::city::City;
use crate::frame::{Frame, View};
use crate::task::{
    build_driver, build_world, render_shared, validate_action, GroundTruth, SharedRenderer,
    StepInfo, TaskCore, TaskError, TaskParams, TaskState,
};

/// One task's result of a [`VecCarFollowing::step`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VecStep {
    /// What the step did; for a skipped task: cost 0, `done` true, zero action.
    pub info: StepInfo,
    /// Ground truth after the step (for a skipped task: its last ground truth).
    pub truth: Option<GroundTruth>,
    /// Whether the task was stepped (false: it had already finished, or was never reset).
    pub active: bool,
}

impl VecStep {
    fn idle(t: usize, truth: Option<GroundTruth>) -> Self {
        Self {
            info: StepInfo {
                t,
                cost: 0.0,
                done: true,
                termination: None,
                action: [0.0; 4],
            },
            truth,
            active: false,
        }
    }
}

/// N tasks in one city with one renderer.
pub struct VecCarFollowing {
    city: Arc<City>,
    renderer: SharedRenderer,
    cores: Vec<TaskCore>,
    results: Vec<VecStep>,
    /// Latest observation per task.
    obs: Vec<Frame>,
    /// Goal observation x* per task.
    goals: Vec<Frame>,
    // Scratch, reused every step.
    views: Vec<View>,
    slots: Vec<usize>,
    rendered: Vec<Frame>,
}

impl VecCarFollowing {
    /// `n` tasks with their own city and renderer.
    pub fn new(params: TaskParams, n: usize) -> Result<Self, TaskError> {
        let (city, renderer) = build_world(&params)?;
        Self::with_renderer(params, n, city, renderer)
    }

    /// `n` tasks drawing with a shared renderer; `city` must be the renderer's city.
    pub fn with_renderer(
        params: TaskParams,
        n: usize,
        city: Arc<City>,
        renderer: SharedRenderer,
    ) -> Result<Self, TaskError> {
        if n == 0 {
            return Err(TaskError::InvalidParam {
                name: "n",
                value: "0".into(),
                why: "need at least one task".into(),
            });
        }
        let driver = build_driver(&params, &city)?;
        let k = params.intrinsics;
        let params = Arc::new(params);
        let cores = (0..n)
            .map(|_| TaskCore::new(Arc::clone(&params), Arc::clone(&driver), &city))
            .collect::<Result<Vec<_>, _>>()?;
        let blank = Frame::new(k.width, k.height);
        Ok(Self {
            city,
            renderer,
            cores,
            results: vec![VecStep::idle(0, None); n],
            obs: vec![blank.clone(); n],
            goals: vec![blank; n],
            views: Vec::with_capacity(n),
            slots: Vec::with_capacity(n),
            rendered: Vec::with_capacity(n),
        })
    }

    /// Number of tasks.
    pub fn len(&self) -> usize {
        self.cores.len()
    }

    /// Always false: a vector env holds at least one task.
    pub fn is_empty(&self) -> bool {
        self.cores.is_empty()
    }

    /// The city.
    pub fn city(&self) -> &Arc<City> {
        &self.city
    }

    /// Task `i`'s render-free core (state, parameters).
    pub fn core(&self, i: usize) -> &TaskCore {
        &self.cores[i]
    }

    /// Task `i`'s latest observation.
    pub fn observation(&self, i: usize) -> &Frame {
        &self.obs[i]
    }

    /// Task `i`'s goal observation x*.
    pub fn goal(&self, i: usize) -> &Frame {
        &self.goals[i]
    }

    /// The latest per-task results (of the last step or reset).
    pub fn results(&self) -> &[VecStep] {
        &self.results
    }

    /// The initial state a reset of one task with (`car_set`, `seed`) produces.
    pub fn initial_state(&self, car_set: CarSet, seed: u64) -> Result<TaskState, TaskError> {
        self.cores[0].initial_state(car_set, seed)
    }

    /// Reset every task, task i with `episodes[i]` = (car set, seed).
    pub fn reset(&mut self, episodes: &[(CarSet, u64)]) -> Result<(), TaskError> {
        self.check_len(episodes.len())?;
        let states = episodes
            .iter()
            .map(|&(set, seed)| self.cores[0].initial_state(set, seed))
            .collect::<Result<Vec<_>, _>>()?;
        let items: Vec<(usize, TaskState)> = states.into_iter().enumerate().collect();
        self.reset_at(items)
    }

    /// Reset the listed tasks to the given states (one render call for all of them).
    /// Goal images are rendered from each state's `goal_view`.
    pub fn reset_at(&mut self, items: Vec<(usize, TaskState)>) -> Result<(), TaskError> {
        if let Some(&(i, _)) = items.iter().find(|(i, _)| *i >= self.cores.len()) {
            return Err(TaskError::BatchSize {
                expected: self.cores.len(),
                got: i + 1,
            });
        }
        self.views.clear();
        self.slots.clear();
        // Per item: index of its goal image in `views`, or None when the start view is
        // the goal view (a fresh reset), which is then rendered only once.
        let mut goal_at = Vec::with_capacity(items.len());
        for (i, state) in items {
            let goal_view = state.goal_view;
            let view = self.cores[i].reset_to(state)?;
            self.views.push(view);
            self.slots.push(i);
            if view == goal_view {
                goal_at.push(None);
            } else {
                goal_at.push(Some(self.views.len()));
                self.views.push(goal_view);
            }
        }
        render_shared(&self.renderer, &self.views, &mut self.rendered)?;
        let mut next = 0;
        for (&i, goal) in self.slots.iter().zip(&goal_at) {
            std::mem::swap(&mut self.obs[i], &mut self.rendered[next]);
            let core = &self.cores[i];
            let stress = &core.params().stress;
            if let Some(s) = core.state() {
                stress.apply_image(&mut self.obs[i].rgb, s.seed, s.t, 0);
            }
            match goal {
                Some(g) => {
                    std::mem::swap(&mut self.goals[i], &mut self.rendered[*g]);
                    if let Some(s) = core.state() {
                        stress.apply_image(&mut self.goals[i].rgb, s.seed, 0, 1);
                    }
                    next = g + 1;
                }
                None => {
                    self.goals[i].clone_from(&self.obs[i]);
                    next += 1;
                }
            }
            let truth = self.cores[i].ground_truth(&self.obs[i]);
            self.results[i] = VecStep {
                info: StepInfo {
                    t: 0,
                    cost: 0.0,
                    done: false,
                    termination: None,
                    action: [0.0; 4],
                },
                truth,
                active: true,
            };
        }
        Ok(())
    }

    fn check_len(&self, got: usize) -> Result<(), TaskError> {
        if got != self.cores.len() {
            return Err(TaskError::BatchSize {
                expected: self.cores.len(),
                got,
            });
        }
        Ok(())
    }

    fn is_live(core: &TaskCore) -> bool {
        core.state().is_some_and(|s| !s.done)
    }

    /// Step every unfinished task with its normalized action, then render all of them in
    /// one batch. Actions of finished tasks are ignored. An invalid action of a live task
    /// is an error and no task moves.
    pub fn step(&mut self, actions: &[[f32; 4]]) -> Result<&[VecStep], TaskError> {
        self.check_len(actions.len())?;
        for (core, u) in self.cores.iter().zip(actions) {
            if Self::is_live(core) {
                validate_action(u)?;
            }
        }
        self.cores
            .par_iter_mut()
            .zip(self.results.par_iter_mut())
            .zip(actions.par_iter())
            .try_for_each(|((core, res), u)| -> Result<(), TaskError> {
                if Self::is_live(core) {
                    let info = core.step(u)?;
                    *res = VecStep {
                        info,
                        truth: res.truth,
                        active: true,
                    };
                } else {
                    let t = core.state().map_or(0, |s| s.t);
                    *res = VecStep::idle(t, res.truth);
                }
                Ok(())
            })?;
        self.views.clear();
        self.slots.clear();
        for (i, (core, res)) in self.cores.iter().zip(&self.results).enumerate() {
            if res.active {
                self.views.extend(core.view());
                self.slots.push(i);
            }
        }
        if !self.views.is_empty() {
            render_shared(&self.renderer, &self.views, &mut self.rendered)?;
        }
        for (k, &i) in self.slots.iter().enumerate() {
            std::mem::swap(&mut self.obs[i], &mut self.rendered[k]);
        }
        let cores = &self.cores;
        if !cores[0].params().stress.image_untouched() {
            self.obs
                .par_iter_mut()
                .zip(self.results.par_iter())
                .enumerate()
                .filter(|(_, (_, r))| r.active)
                .for_each(|(i, (f, _))| {
                    if let Some(s) = cores[i].state() {
                        cores[i]
                            .params()
                            .stress
                            .apply_image(&mut f.rgb, s.seed, s.t, 0);
                    }
                });
        }
        let obs = &self.obs;
        self.results
            .par_iter_mut()
            .enumerate()
            .filter(|(_, r)| r.active)
            .for_each(|(i, r)| {
                r.truth = cores[i].ground_truth(&obs[i]);
            });
        Ok(&self.results)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::task::CarFollowing;

    #[test]
    fn vector_env_matches_single_tasks_and_skips_finished_ones() {
        let params = TaskParams {
            horizon: 4,
            ..TaskParams::default()
        };
        let (city, renderer) = build_world(&params).unwrap();
        let mut venv =
            VecCarFollowing::with_renderer(params.clone(), 3, city.clone(), renderer.clone())
                .unwrap();
        let mut single = CarFollowing::with_renderer(params, city, renderer).unwrap();
        let eps = [
            (CarSet::Train, 11),
            (CarSet::Novel, 12),
            (CarSet::Train, 13),
        ];
        venv.reset(&eps).unwrap();
        // Task 1 yaws away and fails at t = 2; the others hover to the horizon (4).
        let acts = [
            [0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [0.1, 0.0, 0.0, 0.0],
        ];
        let mut costs = [[0.0f32; 4]; 3];
        for t in 0..4 {
            let res = venv.step(&acts).unwrap().to_vec();
            for (i, (r, c)) in res.iter().zip(costs.iter_mut()).enumerate() {
                if t >= 2 && i == 1 {
                    assert!(!r.active && r.info.done && r.info.cost == 0.0);
                } else {
                    assert!(r.active);
                    c[t] = r.info.cost;
                }
            }
        }
        assert!(venv.step(&acts).unwrap().iter().all(|r| !r.active));
        for i in 0..3 {
            let obs = single.reset(eps[i].0, eps[i].1).unwrap();
            assert_eq!(obs.goal, venv.goal(i));
            let mut last = None;
            for (t, c) in costs[i].iter().enumerate() {
                let r = single.step(&acts[i]).unwrap();
                assert_eq!(r.info.cost.to_bits(), c.to_bits(), "task {i} step {t}");
                last = Some((r.observation.frame.clone(), r.observation.truth));
                if r.info.done {
                    break;
                }
            }
            let (frame, truth) = last.unwrap();
            assert_eq!(&frame, venv.observation(i), "task {i} final frame");
            assert_eq!(Some(truth), venv.results()[i].truth);
        }
        assert!(matches!(
            venv.step(&acts[..2]),
            Err(TaskError::BatchSize {
                expected: 3,
                got: 2
            })
        ));
        venv.reset(&eps).unwrap();
        let bad = [[0.0; 4], [f32::NAN, 0.0, 0.0, 0.0], [0.0; 4]];
        assert!(matches!(
            venv.step(&bad),
            Err(TaskError::NonFiniteAction { index: 0, .. })
        ));
        assert!(venv.results().iter().all(|r| r.info.t == 0));
        // A start away from the goal pose: the goal image is still the desired view's.
        let fresh_goal = venv.goal(2).clone();
        let mut moved = venv.initial_state(eps[2].0, eps[2].1).unwrap();
        moved.quad.position[2] += 2.0;
        venv.reset_at(vec![(2, moved)]).unwrap();
        assert_eq!(venv.goal(2), &fresh_goal);
        assert_ne!(venv.observation(2), &fresh_goal);
    }
}
