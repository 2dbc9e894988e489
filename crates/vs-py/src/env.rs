//! The car-following task for the gymnasium environments of `vservo.env`: N tasks stepped
//! inside Rust in one call (rayon), their views rendered in one batch. The Python classes add
//! only gymnasium's conventions (spaces, seeding, autoreset).

use numpy::PyArrayMethods;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use vs_sim::cars::{car_models, CarSet};
use vs_sim::episodes::{EpisodeOutcome, EpisodeQueue};
use vs_sim::frame::{Frame, INSTANCE_CAR};
use vs_sim::task::{TaskParams, Termination};
use vs_sim::vec_env::VecCarFollowing;

use crate::arrays::{checked, to_numpy};
use crate::errors::{guard, value_err, IntoPy};
use crate::params::{from_json, merged};

/// N car-following tasks sharing one city and renderer (vs_sim::vec_env::VecCarFollowing).
#[pyclass(name = "VecTask", module = "vservo._core")]
pub struct PyVecTask {
    env: VecCarFollowing,
    sets: Vec<&'static str>,
    size: (usize, usize),
}

fn termination_name(t: Option<Termination>) -> Option<&'static str> {
    t.map(|t| match t {
        Termination::TooClose => "too_close",
        Termination::OutOfView => "out_of_view",
        Termination::Horizon => "horizon",
    })
}

#[pymethods]
impl PyVecTask {
    /// `n` tasks with the SPEC's task parameters overridden by `task` (e.g. {"car_speed": 2.5}).
    #[new]
    #[pyo3(signature = (n, task=None))]
    fn new(py: Python<'_>, n: usize, task: Option<&Bound<'_, PyDict>>) -> PyResult<Self> {
        let params: TaskParams = merged(task, "task")?;
        let size = (
            params.intrinsics.height as usize,
            params.intrinsics.width as usize,
        );
        let env = py.detach(|| VecCarFollowing::new(params, n)).py()?;
        Ok(Self {
            env,
            sets: vec!["train"; n],
            size,
        })
    }

    /// Number of tasks.
    fn __len__(&self) -> usize {
        self.env.len()
    }

    /// The task parameters as a dict.
    #[getter]
    fn params<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        from_json(py, self.env.core(0).params())
    }

    /// Reset tasks `indices` to fresh episodes of (car set, seed); one render for all.
    fn reset(
        &mut self,
        py: Python<'_>,
        indices: Vec<usize>,
        car_sets: Vec<String>,
        seeds: Vec<u64>,
    ) -> PyResult<()> {
        if indices.len() != car_sets.len() || indices.len() != seeds.len() {
            return Err(value_err(format!(
                "indices, car_sets and seeds must have the same length ({}, {}, {})",
                indices.len(),
                car_sets.len(),
                seeds.len()
            )));
        }
        let mut states = Vec::with_capacity(indices.len());
        for ((&i, set), &seed) in indices.iter().zip(&car_sets).zip(&seeds) {
            if i >= self.env.len() {
                return Err(value_err(format!(
                    "task index {i} out of range (n = {})",
                    self.env.len()
                )));
            }
            let cs = crate::learn::car_set(set)?;
            states.push((i, self.env.initial_state(cs, seed).py()?));
            self.sets[i] = if cs == CarSet::Train {
                "train"
            } else {
                "novel"
            };
        }
        let env = &mut self.env;
        guard(|| py.detach(|| env.reset_at(states)).py())
    }

    /// Step every unfinished task with its action (float32 (n, 4), finite; clipped to
    /// [-1, 1]). Returns (cost float32 (n,), done bool (n,), termination list of
    /// "too_close" / "out_of_view" / "horizon" / None, active bool (n,), t int (n,)).
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: &Bound<'py, PyAny>,
    ) -> PyResult<(
        Bound<'py, PyAny>,
        Bound<'py, PyAny>,
        Vec<Option<&'static str>>,
        Bound<'py, PyAny>,
        Vec<usize>,
    )> {
        let n = self.env.len();
        let a = checked::<f32>(
            actions,
            "actions",
            &format!("({n}, 4) float32"),
            &[Some(n), Some(4)],
        )?;
        let acts: Vec<[f32; 4]> = a
            .as_slice()
            .chunks_exact(4)
            .map(|c| [c[0], c[1], c[2], c[3]])
            .collect();
        let env = &mut self.env;
        let res = guard(|| py.detach(|| env.step(&acts).map(|r| r.to_vec())).py())?;
        let cost: Vec<f32> = res.iter().map(|r| r.info.cost).collect();
        let done: Vec<bool> = res.iter().map(|r| r.info.done).collect();
        let active: Vec<bool> = res.iter().map(|r| r.active).collect();
        let term = res
            .iter()
            .map(|r| termination_name(r.info.termination))
            .collect();
        let t = res.iter().map(|r| r.info.t).collect();
        Ok((
            to_numpy(py, cost, &[n])?.into_any(),
            to_numpy(py, done, &[n])?.into_any(),
            term,
            to_numpy(py, active, &[n])?.into_any(),
            t,
        ))
    }

    /// The latest images, uint8 (n, H, W, 3) (into `out` when given: a preallocated
    /// C-contiguous array of that shape, to avoid an allocation per step).
    #[pyo3(signature = (out=None))]
    fn observations<'py>(
        &self,
        py: Python<'py>,
        out: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        self.frames(py, out, false)
    }

    /// The goal images x*, uint8 (n, H, W, 3).
    #[pyo3(signature = (out=None))]
    fn goals<'py>(
        &self,
        py: Python<'py>,
        out: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        self.frames(py, out, true)
    }

    /// Per-pixel depth of the latest images (or, with `goal=True`, of the goal images):
    /// float32 (n, H, W), camera-frame Z in metres, inf where nothing was drawn.
    #[pyo3(signature = (goal=false))]
    fn depths<'py>(&self, py: Python<'py>, goal: bool) -> PyResult<Bound<'py, PyAny>> {
        self.planes(py, goal, |f, data| data.extend_from_slice(&f.depth))
    }

    /// Instance masks of the latest images (or of the goal images): uint8 (n, H, W), 1 where
    /// the target car is visible, 0 elsewhere (the instance-id render target).
    #[pyo3(signature = (goal=false))]
    fn instance_masks<'py>(&self, py: Python<'py>, goal: bool) -> PyResult<Bound<'py, PyAny>> {
        self.planes(py, goal, |f, data| {
            data.extend(f.instance.iter().map(|&v| u8::from(v == INSTANCE_CAR)))
        })
    }

    /// Ground truth of every task after the last step or reset, as a dict of arrays:
    /// car_in_camera float32 (n, 3) (car origin in the camera frame: X right, Y down, Z
    /// forward, metres), goal_in_camera (n, 3) (its value at reset), bbox int32 (n, 4)
    /// ([u_min, v_min, u_max, v_max] of the car's visible pixels, -1 where none), occluded
    /// and collided bool (n,), car_model (list of names), car_set (list), t (list).
    fn truth<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let n = self.env.len();
        let mut p = Vec::with_capacity(3 * n);
        let mut goal = Vec::with_capacity(3 * n);
        let mut bbox = Vec::with_capacity(4 * n);
        let mut occluded = Vec::with_capacity(n);
        let mut collided = Vec::with_capacity(n);
        let mut model = Vec::with_capacity(n);
        let mut t = Vec::with_capacity(n);
        for (i, r) in self.env.results().iter().enumerate() {
            match &r.truth {
                Some(g) => {
                    p.extend_from_slice(g.car_in_camera.coords.as_slice());
                    bbox.extend(match g.bbox {
                        Some(b) => b.map(|v| v as i32),
                        None => [-1; 4],
                    });
                    occluded.push(g.occluded);
                    collided.push(g.collided);
                }
                None => {
                    p.extend([f32::NAN; 3]);
                    bbox.extend([-1; 4]);
                    occluded.push(false);
                    collided.push(false);
                }
            }
            let state = self.env.core(i).state();
            goal.extend(
                state
                    .map(|s| [s.goal.x, s.goal.y, s.goal.z])
                    .unwrap_or([f32::NAN; 3]),
            );
            model.push(
                state
                    .and_then(|s| car_models().get(s.car_model))
                    .map(|m| m.name)
                    .unwrap_or(""),
            );
            t.push(state.map_or(0, |s| s.t));
        }
        let d = PyDict::new(py);
        d.set_item("car_in_camera", to_numpy(py, p, &[n, 3])?)?;
        d.set_item("goal_in_camera", to_numpy(py, goal, &[n, 3])?)?;
        d.set_item("bbox", to_numpy(py, bbox, &[n, 4])?)?;
        d.set_item("occluded", to_numpy(py, occluded, &[n])?)?;
        d.set_item("collided", to_numpy(py, collided, &[n])?)?;
        d.set_item("car_model", model)?;
        d.set_item("car_set", self.sets.clone())?;
        d.set_item("t", t)?;
        Ok(d)
    }
}

impl PyVecTask {
    fn frame(&self, i: usize, goal: bool) -> &Frame {
        if goal {
            self.env.goal(i)
        } else {
            self.env.observation(i)
        }
    }

    /// One (H, W) plane per task of the latest images (or of the goal images), stacked to
    /// (n, H, W): `plane` appends a frame's to the data.
    fn planes<'py, T: numpy::Element>(
        &self,
        py: Python<'py>,
        goal: bool,
        plane: impl Fn(&Frame, &mut Vec<T>),
    ) -> PyResult<Bound<'py, PyAny>> {
        let (n, (h, w)) = (self.env.len(), self.size);
        let mut data = Vec::with_capacity(n * h * w);
        for i in 0..n {
            plane(self.frame(i, goal), &mut data);
        }
        Ok(to_numpy(py, data, &[n, h, w])?.into_any())
    }

    fn frames<'py>(
        &self,
        py: Python<'py>,
        out: Option<&Bound<'py, PyAny>>,
        goal: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        let n = self.env.len();
        let (h, w) = self.size;
        let frame = |i: usize| &self.frame(i, goal).rgb;
        match out {
            Some(o) => {
                // Validate, then write in place.
                checked::<u8>(
                    o,
                    "out",
                    &format!("({n}, {h}, {w}, 3) uint8"),
                    &[Some(n), Some(h), Some(w), Some(3)],
                )?;
                let arr = o.cast::<numpy::PyArrayDyn<u8>>()?;
                let mut rw = arr
                    .try_readwrite()
                    .map_err(|e| value_err(format!("out: {e}")))?;
                let dst = rw
                    .as_slice_mut()
                    .map_err(|e| value_err(format!("out: {e}")))?;
                for (i, chunk) in dst.chunks_exact_mut(h * w * 3).enumerate() {
                    chunk.copy_from_slice(frame(i));
                }
                Ok(o.clone())
            }
            None => {
                let mut data = Vec::with_capacity(n * h * w * 3);
                for i in 0..n {
                    data.extend_from_slice(frame(i));
                }
                Ok(to_numpy(py, data, &[n, h, w, 3])?.into_any())
            }
        }
    }
}

/// Names of the car models and the set each belongs to, in model-index order.
#[pyfunction]
pub fn car_model_names() -> Vec<(&'static str, &'static str)> {
    car_models()
        .iter()
        .map(|m| {
            (
                m.name,
                if m.set == CarSet::Train {
                    "train"
                } else {
                    "novel"
                },
            )
        })
        .collect()
}

/// The project's one episode loop for a Python policy (vs_sim::episodes::EpisodeQueue): a
/// queue of episodes (car set, seed) run on the tasks of a `VecTask`, a task reset with the
/// next episode the moment its last one ends, step costs summed and episodes ended as the
/// Rust evaluation does. `refill`, then the policy's actions for `running`, then `step`.
#[pyclass(name = "EpisodeQueue", module = "vservo._core")]
pub struct PyEpisodeQueue {
    queue: EpisodeQueue,
    /// Episode k: `episodes[k]`, or with `stream` (car set, base + k), never ending.
    episodes: Vec<(CarSet, u64)>,
    stream: Option<(CarSet, u64)>,
}

type Outcome = (f64, usize, Option<&'static str>);

fn outcome(o: &EpisodeOutcome) -> Outcome {
    (o.total_cost, o.steps(), termination_name(o.termination))
}

impl PyEpisodeQueue {
    fn episode(&self, k: usize) -> Option<(CarSet, u64)> {
        match self.stream {
            Some((set, base)) => Some((set, base + k as u64)),
            None => self.episodes.get(k).copied(),
        }
    }

    fn check_task(&self, task: &PyVecTask) -> PyResult<()> {
        if task.env.len() != self.n_slots() {
            return Err(value_err(format!(
                "the queue runs on {} tasks, the VecTask has {}",
                self.n_slots(),
                task.env.len()
            )));
        }
        Ok(())
    }

    fn n_slots(&self) -> usize {
        self.queue.slots()
    }
}

#[pymethods]
impl PyEpisodeQueue {
    /// `n` tasks running the episodes (`car_sets[k]`, `seeds[k]`) in order.
    #[new]
    fn new(n: usize, car_sets: Vec<String>, seeds: Vec<u64>) -> PyResult<Self> {
        if car_sets.len() != seeds.len() {
            return Err(value_err(format!(
                "car_sets and seeds must have the same length ({}, {})",
                car_sets.len(),
                seeds.len()
            )));
        }
        if n == 0 {
            return Err(value_err("n must be >= 1"));
        }
        let episodes = car_sets
            .iter()
            .zip(seeds)
            .map(|(s, seed)| Ok((crate::learn::car_set(s)?, seed)))
            .collect::<PyResult<_>>()?;
        Ok(Self {
            queue: EpisodeQueue::new(n),
            episodes,
            stream: None,
        })
    }

    /// `n` tasks running an endless stream of episodes: episode k is (`car_set`,
    /// `seed_base` + k) (training episodes, e.g. TRPO's).
    #[staticmethod]
    fn stream(n: usize, car_set: &str, seed_base: u64) -> PyResult<Self> {
        if n == 0 {
            return Err(value_err("n must be >= 1"));
        }
        Ok(Self {
            queue: EpisodeQueue::new(n),
            episodes: Vec::new(),
            stream: Some((crate::learn::car_set(car_set)?, seed_base)),
        })
    }

    /// Reset the idle tasks of `task` with the next episodes (one render); returns the
    /// started ones as (task index, episode index).
    fn refill(
        &mut self,
        py: Python<'_>,
        task: &Bound<'_, PyVecTask>,
    ) -> PyResult<Vec<(usize, usize)>> {
        let mut t = task.try_borrow_mut()?;
        self.check_task(&t)?;
        let t = &mut *t;
        let queue = &mut self.queue;
        let (episodes, stream) = (&self.episodes, self.stream);
        let next = |k: usize| match stream {
            Some((set, base)) => Some((set, base + k as u64)),
            None => episodes.get(k).copied(),
        };
        let env = &mut t.env;
        let fresh = guard(|| {
            py.detach(|| {
                queue.refill(env, |k, _slot, env| {
                    next(k)
                        .map(|(set, seed)| env.initial_state(set, seed))
                        .transpose()
                })
            })
            .py()
        })?;
        for r in &fresh {
            if let Some((set, _)) = self.episode(r.episode) {
                t.sets[r.slot] = set.name();
            }
        }
        Ok(fresh.iter().map(|r| (r.slot, r.episode)).collect())
    }

    /// The running episodes as (task index, episode index), in task order.
    fn running(&self) -> Vec<(usize, usize)> {
        self.queue
            .running()
            .iter()
            .map(|r| (r.slot, r.episode))
            .collect()
    }

    /// Step every task of `task` (actions float32 (n, 4); idle tasks' rows are ignored).
    /// Returns per task (cost float32 (n,), ended bool (n,), termination list, episode index
    /// list); idle tasks give 0, False, None, None.
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        task: &Bound<'py, PyVecTask>,
        actions: &Bound<'py, PyAny>,
    ) -> PyResult<(
        Bound<'py, PyAny>,
        Bound<'py, PyAny>,
        Vec<Option<&'static str>>,
        Vec<Option<usize>>,
    )> {
        let mut t = task.try_borrow_mut()?;
        self.check_task(&t)?;
        let n = self.n_slots();
        let a = checked::<f32>(
            actions,
            "actions",
            &format!("({n}, 4) float32"),
            &[Some(n), Some(4)],
        )?;
        let mut acts: Vec<[f32; 4]> = a
            .as_slice()
            .chunks_exact(4)
            .map(|c| [c[0], c[1], c[2], c[3]])
            .collect();
        let (queue, env) = (&mut self.queue, &mut t.env);
        let steps = guard(|| py.detach(|| queue.step(env, &mut acts)).py())?;
        let (mut cost, mut ended) = (vec![0.0f32; n], vec![false; n]);
        let (mut term, mut episode) = (vec![None; n], vec![None; n]);
        for s in steps {
            let i = s.run.slot;
            cost[i] = s.step.info.cost;
            ended[i] = s.ended;
            term[i] = termination_name(s.step.info.termination);
            episode[i] = Some(s.run.episode);
        }
        Ok((
            to_numpy(py, cost, &[n])?.into_any(),
            to_numpy(py, ended, &[n])?.into_any(),
            term,
            episode,
        ))
    }

    /// Episode `k`'s outcome (total cost, steps, termination), None until it has ended.
    fn outcome(&self, k: usize) -> Option<Outcome> {
        self.queue.outcome(k).map(outcome)
    }

    /// Every started episode's outcome, in episode order (None: still running).
    fn outcomes(&self) -> Vec<Option<Outcome>> {
        (0..self.queue.started())
            .map(|k| self.queue.outcome(k).map(outcome))
            .collect()
    }

    /// Steps taken so far by each task's running episode (0 for an idle task).
    fn steps(&self) -> Vec<usize> {
        (0..self.n_slots())
            .map(|i| self.queue.progress(i).map_or(0, |o| o.steps()))
            .collect()
    }

    /// Episodes started so far.
    #[getter]
    fn started(&self) -> usize {
        self.queue.started()
    }

    /// Episodes ended so far.
    #[getter]
    fn ended(&self) -> usize {
        self.queue.started() - self.queue.running().len()
    }

    /// Number of tasks.
    fn __len__(&self) -> usize {
        self.n_slots()
    }
}
