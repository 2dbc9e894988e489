//! The one episode loop of the project: a queue of episodes run on the N tasks of a
//! [`VecCarFollowing`], each task reset with the next episode the moment its last one ends
//! (so the batch stays full when episodes end early), step costs summed, early termination
//! and time limits applied, one outcome per episode in the order they were started.
//!
//! Two ways to use it, one implementation:
//! - [`run`] with an [`Agent`] (the Rust controllers: the learned servo of the pipeline, the
//!   classical IBVS/PBVS laws, the data policy, the onboard simulator mode);
//! - [`EpisodeQueue`] driven step by step (`refill`, then `running`, then `step`), which is
//!   what [`run`] does and what the Python bindings expose, so that a Python policy (OpenCV
//!   trackers, TRPO) runs in the same loop.
//!
//! Episode `k` is whatever the caller's `start(k, slot, env)` returns: the protocol's
//! (car set, seed) pairs, the data policy's perturbed starts. Nothing here depends on which
//! slot an episode runs in: a task's step depends only on its own state and actions.

use crate::task::{TaskError, TaskState, Termination};
use crate::vec_env::{VecCarFollowing, VecStep};

/// Why an episode loop stopped before its queue was empty.
#[derive(Debug, thiserror::Error)]
pub enum EpisodeError {
    /// The simulator refused a reset or a step.
    #[error(transparent)]
    Task(#[from] TaskError),
    /// A running episode's task was not stepped (it had ended without the queue seeing it).
    #[error("task {slot} (episode {episode}) did not advance in a step")]
    Stalled { slot: usize, episode: usize },
    /// The agent asked to stop (Ctrl-C from the Python bindings).
    #[error("cancelled")]
    Cancelled,
    /// The actions do not cover every task of the batch.
    #[error("{got} actions for {expected} tasks")]
    Actions { expected: usize, got: usize },
}

/// An error of [`run`] or [`EpisodeQueue::refill`]: the loop's own, or the agent's.
#[derive(Debug)]
pub enum RunError<E> {
    Episode(EpisodeError),
    Agent(E),
}

impl<E> From<EpisodeError> for RunError<E> {
    fn from(e: EpisodeError) -> Self {
        RunError::Episode(e)
    }
}

impl<E: std::fmt::Display> std::fmt::Display for RunError<E> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RunError::Episode(e) => e.fmt(f),
            RunError::Agent(e) => e.fmt(f),
        }
    }
}

impl<E: std::error::Error + 'static> std::error::Error for RunError<E> {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            RunError::Episode(e) => Some(e),
            RunError::Agent(e) => Some(e),
        }
    }
}

/// A running episode: the task (slot) of the batch it runs on and its index in the queue.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Running {
    pub slot: usize,
    pub episode: usize,
}

/// One running episode's step: the simulator's result and whether the episode ended with it
/// (the task's termination, or the queue's time limit).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Stepped {
    pub run: Running,
    pub step: VecStep,
    pub ended: bool,
}

/// What one episode did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EpisodeOutcome {
    /// The task's step costs c_t, in order (SPEC section 1).
    pub costs: Vec<f32>,
    /// Their sum in f64 (the undiscounted trajectory cost of the results tables).
    pub total_cost: f64,
    /// Why the task ended the episode; `None` when the queue's time limit cut it first.
    pub termination: Option<Termination>,
}

impl EpisodeOutcome {
    /// Steps taken.
    pub fn steps(&self) -> usize {
        self.costs.len()
    }

    /// Whether the task ended the episode early (car too close or out of view).
    pub fn failed(&self) -> bool {
        self.termination.is_some_and(|t| t.is_failure())
    }
}

/// Episodes waiting, running and done on the tasks of one [`VecCarFollowing`].
#[derive(Clone, Debug)]
pub struct EpisodeQueue {
    /// The episode each slot runs.
    slots: Vec<Option<usize>>,
    /// The running episodes' outcomes so far, by slot.
    acc: Vec<EpisodeOutcome>,
    /// Ended episodes, by episode index (`None`: not started or still running).
    done: Vec<Option<EpisodeOutcome>>,
    /// Episodes started so far (the next one's index).
    started: usize,
    /// Steps after which a running episode is cut (a time limit below the task's horizon).
    max_steps: Option<usize>,
}

impl EpisodeQueue {
    /// An empty queue over `n_slots` tasks.
    pub fn new(n_slots: usize) -> Self {
        Self {
            slots: vec![None; n_slots],
            acc: vec![EpisodeOutcome::default(); n_slots],
            done: Vec::new(),
            started: 0,
            max_steps: None,
        }
    }

    /// Cut every episode after `steps` steps (its outcome's termination stays `None`
    /// unless the task ended it on that step).
    pub fn with_max_steps(mut self, steps: usize) -> Self {
        self.max_steps = Some(steps);
        self
    }

    /// Start episodes on the free tasks, in slot order, as long as `start(k, slot, env)`
    /// gives episode `k`'s initial state (`None`: none to start now). All of them are reset
    /// in one render call. Returns the episodes started.
    pub fn refill<E>(
        &mut self,
        env: &mut VecCarFollowing,
        mut start: impl FnMut(usize, usize, &VecCarFollowing) -> Result<Option<TaskState>, E>,
    ) -> Result<Vec<Running>, RunError<E>> {
        let mut items = Vec::new();
        let mut fresh = Vec::new();
        for slot in 0..self.slots.len() {
            if self.slots[slot].is_some() {
                continue;
            }
            let Some(state) = start(self.started, slot, env).map_err(RunError::Agent)? else {
                break;
            };
            items.push((slot, state));
            fresh.push(Running {
                slot,
                episode: self.started,
            });
            self.slots[slot] = Some(self.started);
            self.acc[slot] = EpisodeOutcome::default();
            self.started += 1;
            self.done.push(None);
        }
        if !items.is_empty() {
            env.reset_at(items).map_err(EpisodeError::from)?;
        }
        Ok(fresh)
    }

    /// The running episodes, in slot order.
    pub fn running(&self) -> Vec<Running> {
        self.slots
            .iter()
            .enumerate()
            .filter_map(|(slot, e)| e.map(|episode| Running { slot, episode }))
            .collect()
    }

    /// Number of tasks.
    pub fn slots(&self) -> usize {
        self.slots.len()
    }

    /// The episode task `slot` runs, if any.
    pub fn episode_at(&self, slot: usize) -> Option<usize> {
        self.slots[slot]
    }

    /// The outcome so far of the episode task `slot` runs (`None`: the task is idle).
    pub fn progress(&self, slot: usize) -> Option<&EpisodeOutcome> {
        self.slots[slot].map(|_| &self.acc[slot])
    }

    /// Episodes started so far.
    pub fn started(&self) -> usize {
        self.started
    }

    /// Step every task: `actions[slot]` for the running ones (the others' are set to zero and
    /// ignored); add each step's cost to its episode and end the episodes the task ended or
    /// the time limit cuts. Returns the running episodes' steps, in slot order.
    pub fn step(
        &mut self,
        env: &mut VecCarFollowing,
        actions: &mut [[f32; 4]],
    ) -> Result<Vec<Stepped>, EpisodeError> {
        if actions.len() != self.slots.len() {
            return Err(EpisodeError::Actions {
                expected: self.slots.len(),
                got: actions.len(),
            });
        }
        for (a, e) in actions.iter_mut().zip(&self.slots) {
            if e.is_none() {
                *a = [0.0; 4];
            }
        }
        let results = env.step(actions)?;
        let mut out = Vec::with_capacity(self.slots.len());
        for (slot, e) in self.slots.iter_mut().enumerate() {
            let Some(episode) = *e else { continue };
            let step = results[slot];
            if !step.active {
                return Err(EpisodeError::Stalled { slot, episode });
            }
            let acc = &mut self.acc[slot];
            acc.costs.push(step.info.cost);
            acc.total_cost += f64::from(step.info.cost);
            let cut = self.max_steps.is_some_and(|m| acc.costs.len() >= m);
            let ended = step.info.done || cut;
            if ended {
                acc.termination = step.info.termination;
                self.done[episode] = Some(std::mem::take(acc));
                *e = None;
            }
            out.push(Stepped {
                run: Running { slot, episode },
                step,
                ended,
            });
        }
        Ok(out)
    }

    /// Episode `k`'s outcome, once it has ended.
    pub fn outcome(&self, k: usize) -> Option<&EpisodeOutcome> {
        self.done.get(k).and_then(Option::as_ref)
    }

    /// Every started episode's outcome, in start order (`None`: still running).
    pub fn into_outcomes(self) -> Vec<Option<EpisodeOutcome>> {
        self.done
    }
}

/// Where [`Agent::start`] is asked for an episode: its index in start order, the free task slot.
#[derive(Clone, Copy)]
pub struct Start<'a> {
    pub episode: usize,
    pub slot: usize,
    pub env: &'a VecCarFollowing,
}

/// One step of [`Agent::act`]: the running episodes and where their normalized actions go
/// (`actions[slot]`).
pub struct ActStep<'a> {
    pub env: &'a VecCarFollowing,
    pub running: &'a [Running],
    pub actions: &'a mut [[f32; 4]],
}

/// A controller of the episodes of [`run`]: where each episode starts, what to do when
/// episodes begin, the actions of the running ones, and what to record after a step.
pub trait Agent {
    type Error;

    /// Episode `at.episode`'s initial state on task `at.slot`, or `None` when no episode is to
    /// start now (the loop ends when nothing runs and nothing starts).
    fn start(&mut self, at: Start<'_>) -> Result<Option<TaskState>, Self::Error>;

    /// The episodes `fresh` were just reset (their first observation and goal are in `env`).
    fn begin(&mut self, _env: &VecCarFollowing, _fresh: &[Running]) -> Result<(), Self::Error> {
        Ok(())
    }

    /// Normalized actions of the `running` episodes, written at `actions[slot]`.
    fn act(&mut self, step: ActStep<'_>) -> Result<(), Self::Error>;

    /// After a step: each running episode's result (its new observation is in `env`).
    fn stepped(&mut self, _env: &VecCarFollowing, _steps: &[Stepped]) -> Result<(), Self::Error> {
        Ok(())
    }

    /// Checked before every step: stop with [`EpisodeError::Cancelled`].
    fn cancelled(&self) -> bool {
        false
    }
}

/// Run `agent`'s episodes on `env`'s tasks until none runs and none starts; outcomes in start
/// order. `max_steps` cuts episodes below the task's horizon.
pub fn run<A: Agent>(
    env: &mut VecCarFollowing,
    agent: &mut A,
    max_steps: Option<usize>,
) -> Result<Vec<EpisodeOutcome>, RunError<A::Error>> {
    let mut queue = EpisodeQueue::new(env.len());
    if let Some(m) = max_steps {
        queue = queue.with_max_steps(m);
    }
    let mut actions = vec![[0.0f32; 4]; env.len()];
    loop {
        if agent.cancelled() {
            return Err(EpisodeError::Cancelled.into());
        }
        let fresh = queue.refill(env, |episode, slot, env| {
            agent.start(Start { episode, slot, env })
        })?;
        if !fresh.is_empty() {
            agent.begin(env, &fresh).map_err(RunError::Agent)?;
        }
        let running = queue.running();
        if running.is_empty() {
            break;
        }
        agent
            .act(ActStep {
                env,
                running: &running,
                actions: &mut actions,
            })
            .map_err(RunError::Agent)?;
        let steps = queue.step(env, &mut actions)?;
        agent.stepped(env, &steps).map_err(RunError::Agent)?;
    }
    // Nothing runs: every started episode has ended.
    Ok(queue.into_outcomes().into_iter().flatten().collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cars::CarSet;
    use crate::task::TaskParams;

    fn env(n: usize) -> VecCarFollowing {
        let params = TaskParams {
            horizon: 12,
            ..TaskParams::default()
        };
        VecCarFollowing::new(params, n).unwrap()
    }

    /// Drives episodes of (car set, seed) with constant actions; records the first goal
    /// pixel sum and the costs through the hooks.
    struct Constant {
        episodes: Vec<(CarSet, u64)>,
        u: [f32; 4],
        begun: Vec<usize>,
        hook_costs: Vec<Vec<f32>>,
    }

    impl Agent for Constant {
        type Error = EpisodeError;
        fn start(&mut self, at: Start<'_>) -> Result<Option<TaskState>, EpisodeError> {
            match self.episodes.get(at.episode) {
                Some(&(set, seed)) => Ok(Some(at.env.initial_state(set, seed)?)),
                None => Ok(None),
            }
        }
        fn begin(&mut self, _env: &VecCarFollowing, fresh: &[Running]) -> Result<(), EpisodeError> {
            self.begun.extend(fresh.iter().map(|r| r.episode));
            Ok(())
        }
        fn act(&mut self, step: ActStep<'_>) -> Result<(), EpisodeError> {
            // Episode k pushes k/4 of `u`: the later ones lose the car sooner.
            for r in step.running {
                step.actions[r.slot] = self.u.map(|x| x * r.episode as f32 / 4.0);
            }
            Ok(())
        }
        fn stepped(
            &mut self,
            _env: &VecCarFollowing,
            steps: &[Stepped],
        ) -> Result<(), EpisodeError> {
            for s in steps {
                if self.hook_costs.len() <= s.run.episode {
                    self.hook_costs.resize(s.run.episode + 1, Vec::new());
                }
                self.hook_costs[s.run.episode].push(s.step.info.cost);
            }
            Ok(())
        }
    }

    fn episodes() -> Vec<(CarSet, u64)> {
        (0..5)
            .map(|i| {
                (
                    if i % 2 == 0 {
                        CarSet::Train
                    } else {
                        CarSet::Novel
                    },
                    40 + i,
                )
            })
            .collect()
    }

    /// The same episodes give the same outcomes whatever the batch size (2 tasks refilled
    /// five times, or 5 at once), and the queue's costs are the steps' costs.
    #[test]
    fn outcomes_do_not_depend_on_the_batch_or_the_slot() {
        // A sideways push loses the car in some episodes: the refill path is exercised.
        let mut outcomes = Vec::new();
        for n in [1, 2, 5] {
            let mut a = Constant {
                episodes: episodes(),
                u: [0.0, 0.6, 0.0, 0.3],
                begun: Vec::new(),
                hook_costs: Vec::new(),
            };
            let out = run(&mut env(n), &mut a, None).unwrap();
            assert_eq!(out.len(), 5);
            assert_eq!(a.begun, vec![0, 1, 2, 3, 4]);
            for (o, hc) in out.iter().zip(&a.hook_costs) {
                assert_eq!(&o.costs, hc);
                let sum: f64 = o.costs.iter().map(|&c| f64::from(c)).sum();
                assert_eq!(o.total_cost, sum);
                assert!(o.termination.is_some());
                assert!(o.steps() <= 12);
            }
            outcomes.push(out);
        }
        // Episodes of different lengths: a task was refilled while others still ran.
        let lengths: Vec<usize> = outcomes[0].iter().map(|o| o.steps()).collect();
        assert!(
            outcomes[0].iter().any(|o| o.failed()),
            "lengths {lengths:?}"
        );
        assert!(lengths.contains(&12), "lengths {lengths:?}");
        assert_eq!(outcomes[0], outcomes[1]);
        assert_eq!(outcomes[0], outcomes[2]);
    }

    #[test]
    fn a_time_limit_cuts_episodes_and_leaves_them_unterminated() {
        let mut a = Constant {
            episodes: episodes(),
            u: [0.0; 4],
            begun: Vec::new(),
            hook_costs: Vec::new(),
        };
        let out = run(&mut env(3), &mut a, Some(4)).unwrap();
        for o in &out {
            assert_eq!(o.steps(), 4);
            assert_eq!(o.termination, None);
            assert!(!o.failed());
        }
    }

    #[test]
    fn stepping_the_queue_by_hand_is_run() {
        let eps = episodes();
        let mut e = env(2);
        let mut q = EpisodeQueue::new(2);
        let mut actions = vec![[0.0f32; 4]; 2];
        loop {
            let fresh = q
                .refill(&mut e, |k, _slot, env| -> Result<_, EpisodeError> {
                    eps.get(k)
                        .map(|&(s, seed)| env.initial_state(s, seed))
                        .transpose()
                        .map_err(EpisodeError::from)
                })
                .unwrap();
            assert!(fresh
                .iter()
                .all(|r| q.episode_at(r.slot) == Some(r.episode)));
            if q.running().is_empty() {
                break;
            }
            for r in q.running() {
                actions[r.slot] = [0.0, 0.6, 0.0, 0.3].map(|x| x * r.episode as f32 / 4.0);
            }
            q.step(&mut e, &mut actions).unwrap();
        }
        assert_eq!(q.started(), 5);
        let by_hand: Vec<_> = q.into_outcomes().into_iter().map(Option::unwrap).collect();
        let mut a = Constant {
            episodes: eps,
            u: [0.0, 0.6, 0.0, 0.3],
            begun: Vec::new(),
            hook_costs: Vec::new(),
        };
        assert_eq!(run(&mut env(3), &mut a, None).unwrap(), by_hand);
        // Too few actions for the batch is an error, not a panic.
        let mut q = EpisodeQueue::new(2);
        assert!(matches!(
            q.step(&mut env(2), &mut [[0.0; 4]]),
            Err(EpisodeError::Actions {
                expected: 2,
                got: 1
            })
        ));
    }

    #[test]
    fn a_cancelled_agent_stops_before_the_next_step() {
        struct Stop;
        impl Agent for Stop {
            type Error = EpisodeError;
            fn start(&mut self, at: Start<'_>) -> Result<Option<TaskState>, EpisodeError> {
                Ok((at.episode == 0)
                    .then(|| at.env.initial_state(CarSet::Train, 1))
                    .transpose()?)
            }
            fn act(&mut self, _: ActStep<'_>) -> Result<(), EpisodeError> {
                Ok(())
            }
            fn cancelled(&self) -> bool {
                true
            }
        }
        assert!(matches!(
            run(&mut env(1), &mut Stop, None),
            Err(RunError::Episode(EpisodeError::Cancelled))
        ));
    }
}
