//! The car-following task (SPEC section 1): a quadcopter keeps a car at a fixed place in
//! its camera image while the car drives through the city.
//!
//! An episode picks a car model uniformly from a [`CarSet`], places the car on a road,
//! puts the quad exactly at the desired pose relative to the car's horizontal frame and
//! renders: that first image is the goal observation x*, and the car origin in the camera
//! frame at that moment is p*. Each step the car moves first (and the distractor cars of
//! `stress.traffic`, [`crate::traffic`]), then the quad (clipped body-frame velocity
//! action), then the camera renders. The transition cost is
//!
//! ```text
//! c_t = sqrt((X/Z - X*/Z*)^2 + (Y/Z - Y*/Z*)^2 + (1/Z - 1/Z*)^2)
//! ```
//!
//! with p = (X, Y, Z) the car origin in the camera frame. The episode ends early when
//! |p| < `min_distance` or p leaves the field of view; the terminating step's own cost is
//! multiplied by (T - t + 1) (t counted from 1). It ends at t = T otherwise.
//!
//! The state machine ([`TaskCore`]) is separate from rendering, so that
//! [`crate::vec_env::VecCarFollowing`] can step many episodes in parallel and render all of
//! their views in one batch.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};

use nalgebra::{Isometry3, Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::camera::{CameraIntrinsics, CameraMount};
use crate::car::{CarDriver, CarError, CarParams, CarState};
use crate::cars::{car_models, models_in, CarSet};
use crate::city::{City, CityParams};
use crate::frame::{Frame, View};
use crate::physics::{Physics, PhysicsError, PhysicsParams};
use crate::quad::{ActionBounds, QuadState};
use crate::render::{RenderError, Renderer};
use crate::stress::StressParams;
use crate::traffic::{Traffic, TrafficSpawn};

/// Errors of the task.
#[derive(Debug, thiserror::Error)]
pub enum TaskError {
    /// The action does not have 4 components.
    #[error("action must have 4 components (vx, vy, vz, wz), got {got}")]
    ActionLength { got: usize },
    /// An action component is NaN or infinite.
    #[error("action component {index} is not finite: {value}")]
    NonFiniteAction { index: usize, value: f32 },
    /// `step` was called after the episode ended.
    #[error("episode is done (t = {t}); call reset first")]
    EpisodeDone { t: usize },
    /// `step` was called before any reset.
    #[error("task has not been reset")]
    NotReset,
    /// A task parameter is invalid.
    #[error("invalid task parameter {name} = {value}: {why}")]
    InvalidParam {
        /// The key, dotted below the task (e.g. `horizon`, `physics.quad_radius`).
        name: &'static str,
        /// The value found, as text.
        value: String,
        /// The valid range, or the rule the value breaks.
        why: String,
    },
    /// A car set holds no models.
    #[error("car set {0:?} has no models")]
    EmptyCarSet(CarSet),
    /// A state refers to a car model that does not exist.
    #[error("car model index {0} out of range")]
    BadCarModel(usize),
    /// The batch has the wrong number of entries.
    #[error("batch has {got} entries, expected {expected}")]
    BatchSize { expected: usize, got: usize },
    #[error(transparent)]
    Car(#[from] CarError),
    #[error(transparent)]
    Physics(#[from] PhysicsError),
    #[error(transparent)]
    Render(#[from] RenderError),
    /// The shared renderer's lock was poisoned by a panic elsewhere.
    #[error("renderer lock poisoned")]
    RendererPoisoned,
}

/// Serializable mirror of [`CameraMount`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MountParams {
    /// Camera position in the quad body frame (FLU), metres.
    pub offset: [f32; 3],
    /// Downward pitch, radians.
    pub pitch: f32,
}

impl Default for MountParams {
    fn default() -> Self {
        let m = CameraMount::default();
        Self {
            offset: [m.offset.x, m.offset.y, m.offset.z],
            pitch: m.pitch,
        }
    }
}

impl MountParams {
    /// The mount as the camera module's type.
    pub fn mount(&self) -> CameraMount {
        CameraMount {
            offset: Vector3::from(self.offset),
            pitch: self.pitch,
        }
    }
}

/// All knobs of the task, with the SPEC's values as defaults.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct TaskParams {
    /// Step length, seconds (SPEC: 0.1).
    pub dt: f32,
    /// Episode horizon T (SPEC: 100).
    pub horizon: usize,
    /// Car speed, m/s (paper: 1.0; the authors' code used 2.5).
    pub car_speed: f32,
    /// Lane offset range right of the centre line, metres (authors: U(2, 6)).
    pub lane_offset: [f32; 2],
    /// The episode ends when the car origin is closer than this to the camera, metres.
    pub min_distance: f32,
    /// Desired quad position in the car's horizontal frame (x forward, y left, z up),
    /// metres: (0, -sqrt 3, 1) * 15.05 in the authors' frame, i.e. 26.07 m behind, 15.05 m up.
    pub desired_offset: [f32; 3],
    /// Action bounds (SPEC: 10 m/s per axis, pi/2 rad/s).
    pub bounds: ActionBounds,
    /// Camera intrinsics (128 x 128, f = 277.1 px).
    pub intrinsics: CameraIntrinsics,
    /// Camera mount on the quad.
    pub mount: MountParams,
    /// The city.
    pub city: CityParams,
    /// At reset the car starts at least this far past the start of its edge, metres.
    pub reset_margin_start: f32,
    /// ... and at least this far before its end (never less than the turning-arc start).
    /// 0 by default: a car that starts near an intersection turns during the episode, as
    /// in the paper, instead of every test episode being a straight drive.
    pub reset_margin_end: f32,
    /// Collision sizes.
    pub physics: PhysicsParams,
    /// Stress conditions (issue 36: action delay, image noise, exposure, traffic), all off by
    /// default. Kept the last field: the data's cache key leaves it out while it is off
    /// (`vs_experiment::artifacts::cache_keys`), as the task serialized before it existed.
    pub stress: StressParams,
}

impl Default for TaskParams {
    fn default() -> Self {
        let h = 15.05_f32;
        Self {
            dt: 0.1,
            horizon: 100,
            car_speed: 1.0,
            lane_offset: [2.0, 6.0],
            min_distance: 4.0,
            desired_offset: [-3.0_f32.sqrt() * h, 0.0, h],
            bounds: ActionBounds::default(),
            intrinsics: CameraIntrinsics::default(),
            mount: MountParams::default(),
            city: CityParams::default(),
            reset_margin_start: 30.0,
            reset_margin_end: 0.0,
            physics: PhysicsParams::default(),
            stress: StressParams::default(),
        }
    }
}

impl TaskParams {
    /// The longest episode horizon T.
    pub const MAX_HORIZON: usize = 100_000;
    /// The fastest car, m/s.
    pub const MAX_CAR_SPEED: f32 = 30.0;

    /// Check every value that the task relies on: the first one out of its range is the
    /// error, naming its key (dotted below the task) and the valid range. (The city's own
    /// parameters are checked by [`CityParams::validate`].)
    pub fn validate(&self) -> Result<(), TaskError> {
        fn bad(
            name: &'static str,
            value: impl std::fmt::Debug,
            why: &str,
        ) -> Result<(), TaskError> {
            Err(TaskError::InvalidParam {
                name,
                value: format!("{value:?}"),
                why: why.to_string(),
            })
        }
        let positive = |name, v: f32| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                bad(name, v, "> 0 (finite)")
            }
        };
        let non_negative = |name, v: f32| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                bad(name, v, ">= 0 (finite)")
            }
        };
        positive("dt", self.dt)?;
        if !(1..=Self::MAX_HORIZON).contains(&self.horizon) {
            return bad(
                "horizon",
                self.horizon,
                &format!("1..={}", Self::MAX_HORIZON),
            );
        }
        if !(self.car_speed.is_finite() && (0.0..=Self::MAX_CAR_SPEED).contains(&self.car_speed)) {
            return bad(
                "car_speed",
                self.car_speed,
                &format!("0..={} (m/s)", Self::MAX_CAR_SPEED),
            );
        }
        let [lo, hi] = self.lane_offset;
        if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
            return bad(
                "lane_offset",
                self.lane_offset,
                "finite [lo, hi] with lo <= hi",
            );
        }
        non_negative("min_distance", self.min_distance)?;
        non_negative("reset_margin_start", self.reset_margin_start)?;
        non_negative("reset_margin_end", self.reset_margin_end)?;
        positive("physics.quad_radius", self.physics.quad_radius)?;
        if !self.desired_offset.iter().all(|v| v.is_finite()) {
            return bad("desired_offset", self.desired_offset, "finite");
        }
        if !self.bounds.is_valid() {
            return bad("bounds", self.bounds, "every bound finite and > 0");
        }
        let k = self.intrinsics;
        if ![k.fx, k.fy, k.cx, k.cy, k.near, k.far]
            .iter()
            .all(|v| v.is_finite())
        {
            return bad("intrinsics", k, "finite fx, fy, cx, cy, near and far");
        }
        if k.width == 0
            || k.height == 0
            || !(k.fx > 0.0 && k.fy > 0.0 && k.near > 0.0 && k.far > k.near)
        {
            return bad(
                "intrinsics",
                k,
                "a non-empty image, positive focal lengths and 0 < near < far",
            );
        }
        if !(self.mount.pitch.is_finite() && self.mount.offset.iter().all(|v| v.is_finite())) {
            return bad("mount", self.mount, "finite");
        }
        if let Err((name, value, why)) = self.stress.check() {
            return Err(TaskError::InvalidParam { name, value, why });
        }
        Ok(())
    }

    /// The car parameters implied by these task parameters.
    pub fn car_params(&self) -> CarParams {
        CarParams {
            speed: self.car_speed,
            lane_offset_min: self.lane_offset[0],
            lane_offset_max: self.lane_offset[1],
            corner_distance: None,
        }
    }

    /// The desired quad pose for a car at `car` (quad at `desired_offset` in the car's
    /// horizontal frame, yawed to face the car).
    pub fn desired_quad(&self, car: &CarState) -> QuadState {
        let [ox, oy, oz] = self.desired_offset;
        let (s, c) = car.heading.sin_cos();
        QuadState {
            position: [
                car.position[0] + c * ox - s * oy,
                car.position[1] + s * ox + c * oy,
                oz,
            ],
            yaw: crate::roads::wrap_angle(car.heading + (-oy).atan2(-ox)),
        }
    }
}

/// The transition cost of SPEC section 1 relative to a goal point p*.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CostFn {
    /// p*: the car origin in the camera frame at reset.
    pub goal: Point3<f32>,
}

/// Depth below which a point counts as being at the camera plane (avoids a division by 0).
const MIN_DEPTH: f32 = 1e-4;

fn safe_depth(z: f32) -> f32 {
    if z.abs() < MIN_DEPTH {
        MIN_DEPTH.copysign(z)
    } else {
        z
    }
}

impl CostFn {
    /// Cost relative to `goal`.
    pub fn new(goal: Point3<f32>) -> Self {
        Self { goal }
    }

    /// c = |(X/Z - X*/Z*, Y/Z - Y*/Z*, 1/Z - 1/Z*)|. Depths with |Z| < 1e-4 are replaced by
    /// +-1e-4 so that the cost stays finite (the episode terminates there anyway).
    pub fn cost(&self, p: &Point3<f32>) -> f32 {
        let (z, zs) = (safe_depth(p.z), safe_depth(self.goal.z));
        let a = p.x / z - self.goal.x / zs;
        let b = p.y / z - self.goal.y / zs;
        let c = 1.0 / z - 1.0 / zs;
        (a * a + b * b + c * c).sqrt()
    }
}

/// Why an episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Termination {
    /// The car origin came closer than `min_distance` to the camera.
    TooClose,
    /// The car origin left the camera's field of view.
    OutOfView,
    /// t reached the horizon T.
    Horizon,
}

impl Termination {
    /// Whether this is an early failure (penalized by T - t + 1).
    pub fn is_failure(&self) -> bool {
        !matches!(self, Termination::Horizon)
    }
}

/// Whether the episode ends at step `t` (counted from 1) with the car at `p` in the camera frame.
pub fn termination(
    p: &Point3<f32>,
    t: usize,
    horizon: usize,
    min_distance: f32,
    intrinsics: &CameraIntrinsics,
) -> Option<Termination> {
    if p.coords.norm() < min_distance {
        Some(Termination::TooClose)
    } else if !intrinsics.in_view(p) {
        Some(Termination::OutOfView)
    } else if t >= horizon {
        Some(Termination::Horizon)
    } else {
        None
    }
}

/// Cost of step `t` (from 1): `base` times (T - t + 1) when the step terminates the
/// episode (which is 1 at t = T), `base` otherwise.
pub fn step_cost(base: f32, t: usize, horizon: usize, done: bool) -> f32 {
    if done {
        base * (horizon.saturating_sub(t) + 1) as f32
    } else {
        base
    }
}

/// Undiscounted sum of the step costs.
pub fn trajectory_cost(costs: &[f32]) -> f32 {
    costs.iter().sum()
}

/// Ground truth for baselines and tests.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GroundTruth {
    pub world_from_car: Isometry3<f32>,
    pub world_from_camera: Isometry3<f32>,
    /// Car origin in the camera frame (p).
    pub car_in_camera: Point3<f32>,
    /// Bounding box [u_min, v_min, u_max, v_max] of the car's visible pixels.
    pub bbox: Option<[u32; 4]>,
    /// The line of sight to the car's centre is blocked by a building.
    pub occluded: bool,
    /// The quad touches a building or the ground.
    pub collided: bool,
}

/// Everything that defines an episode's state: cloneable, so the same initial state can
/// be replayed for several methods ([`CarFollowing::reset_to`]).
#[derive(Clone, Debug, PartialEq)]
pub struct TaskState {
    pub car: CarState,
    pub quad: QuadState,
    /// Index into [`car_models`].
    pub car_model: usize,
    /// Steps taken so far.
    pub t: usize,
    /// p*: the car origin in the camera frame at the episode's reset.
    pub goal: Point3<f32>,
    /// The view that produced the goal image x*.
    pub goal_view: View,
    /// Whether the episode has ended.
    pub done: bool,
    /// Seed the episode was reset with.
    pub seed: u64,
    /// The distractor cars (`stress.traffic`; none in the paper's task).
    pub traffic: Traffic,
}

/// What one step did (no rendering involved).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepInfo {
    /// Step index, counted from 1.
    pub t: usize,
    /// This step's cost (with the terminal factor applied).
    pub cost: f32,
    pub done: bool,
    pub termination: Option<Termination>,
    /// The realized (clipped) normalized action: the one applied, which with
    /// `stress.action_delay` = k is the action given k steps earlier (zero for the first k).
    pub action: [f32; 4],
}

/// Check an action: 4 finite components.
pub fn validate_action(u: &[f32]) -> Result<[f32; 4], TaskError> {
    let u: [f32; 4] = u
        .try_into()
        .map_err(|_| TaskError::ActionLength { got: u.len() })?;
    if let Some((index, &value)) = u.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(TaskError::NonFiniteAction { index, value });
    }
    Ok(u)
}

/// The render-free part of one task: car, quad, physics, cost and termination.
pub struct TaskCore {
    params: Arc<TaskParams>,
    driver: Arc<CarDriver>,
    physics: Physics,
    state: Option<TaskState>,
    mount: CameraMount,
    intrinsics: CameraIntrinsics,
    /// Actions waiting to be applied (`stress.action_delay` of them after a reset).
    pending: VecDeque<[f32; 4]>,
}

impl TaskCore {
    /// A task core in `city` (only its buildings matter here).
    pub fn new(
        params: Arc<TaskParams>,
        driver: Arc<CarDriver>,
        city: &City,
    ) -> Result<Self, TaskError> {
        params.validate()?;
        let physics = Physics::new(
            city.buildings.iter().map(|b| (b.min, b.max)),
            params.physics,
        )?;
        Ok(Self {
            mount: params.mount.mount(),
            intrinsics: params.intrinsics,
            params,
            driver,
            physics,
            state: None,
            pending: VecDeque::new(),
        })
    }

    /// The parameters.
    pub fn params(&self) -> &TaskParams {
        &self.params
    }

    /// The current state, if reset.
    pub fn state(&self) -> Option<&TaskState> {
        self.state.as_ref()
    }

    /// The physics world (static city geometry, car and quad bodies).
    pub fn physics(&self) -> &Physics {
        &self.physics
    }

    /// Whether a quad at `quad` would be clear of buildings and the ground, and would see
    /// the centre of car model `car_model` at `car` with no building in between.
    pub fn clear_view(&self, quad: &QuadState, car: &CarState, car_model: usize) -> bool {
        let height = car_models().get(car_model).map_or(0.0, |m| m.height);
        let cam = quad.world_from_camera(&self.mount) * Point3::origin();
        let centre = Point3::new(car.position[0], car.position[1], 0.5 * height);
        !self.physics.collides_at(&Point3::from(quad.position))
            && !self.physics.occluded(&cam, &centre)
    }

    /// The car driver (road network and car behaviour).
    pub fn driver(&self) -> &CarDriver {
        &self.driver
    }

    /// A fresh initial state for (`car_set`, `seed`): car model uniform in the set, car
    /// at a random place on a road, quad at the desired pose. Does not change `self`.
    pub fn initial_state(&self, car_set: CarSet, seed: u64) -> Result<TaskState, TaskError> {
        let models = models_in(car_set);
        if models.is_empty() {
            return Err(TaskError::EmptyCarSet(car_set));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let car_model = models[rng.random_range(0..models.len())];
        let car = self.driver.reset(
            &mut rng,
            self.params.reset_margin_start,
            self.params.reset_margin_end,
        )?;
        let quad = self.params.desired_quad(&car);
        let world_from_camera = quad.world_from_camera(&self.mount);
        let world_from_car = car.world_from_car();
        let goal = world_from_camera.inverse_transform_point(&(world_from_car * Point3::origin()));
        // From a stream of its own: the draws above are the paper's task's.
        let traffic = Traffic::spawn(
            self.driver.roads(),
            &car,
            car_model,
            &TrafficSpawn {
                count: self.params.stress.traffic,
                speed: self.params.car_speed,
                lane_offset: self.params.lane_offset,
            },
            seed,
        );
        Ok(TaskState {
            goal_view: View {
                world_from_camera,
                car_model,
                world_from_car,
                others: traffic.others(),
            },
            traffic,
            car,
            quad,
            car_model,
            t: 0,
            goal,
            done: false,
            seed,
        })
    }

    /// Reset to a fresh episode; returns the view to render (also the goal view).
    pub fn reset(&mut self, car_set: CarSet, seed: u64) -> Result<View, TaskError> {
        let state = self.initial_state(car_set, seed)?;
        self.reset_to(state)
    }

    /// Reset to a given state (e.g. a stored initial state); returns the view to render.
    pub fn reset_to(&mut self, state: TaskState) -> Result<View, TaskError> {
        let model = car_models()
            .get(state.car_model)
            .ok_or(TaskError::BadCarModel(state.car_model))?;
        self.driver.validate(&state.car)?;
        let q = &state.quad;
        if !(q.position.iter().all(|v| v.is_finite())
            && q.yaw.is_finite()
            && state.goal.coords.iter().all(|v| v.is_finite()))
        {
            return Err(TaskError::InvalidParam {
                name: "state",
                value: format!("quad {:?}, yaw {}", q.position, q.yaw),
                why: "non-finite quad pose or goal".into(),
            });
        }
        if !state.traffic.is_valid() {
            return Err(TaskError::InvalidParam {
                name: "state",
                value: format!("{} distractor cars", state.traffic.cars.len()),
                why: "distractors need known car models, finite lanes and speeds, and at most \
                      the largest `stress.traffic`"
                    .into(),
            });
        }
        let (lo, hi) = model.bbox();
        self.physics.set_car_box(lo, hi);
        self.state = Some(state);
        self.pending.clear();
        self.pending.extend(std::iter::repeat_n(
            [0.0; 4],
            self.params.stress.action_delay,
        ));
        self.sync_physics(&[0.0; 4]);
        Ok(self.view().expect("state was just set"))
    }

    fn sync_physics(&mut self, a: &[f32; 4]) {
        if let Some(s) = &self.state {
            self.physics.set_car_pose(&s.car.world_from_car());
            self.physics.set_quad(&s.quad.world_from_body(), a);
            self.physics.sync();
        }
    }

    /// The current camera view (`None` before the first reset).
    pub fn view(&self) -> Option<View> {
        self.state.as_ref().map(|s| self.view_of(s))
    }

    /// Car origin in the current camera frame.
    pub fn car_in_camera(&self) -> Option<Point3<f32>> {
        self.view().map(|v| {
            v.world_from_camera
                .inverse_transform_point(&(v.world_from_car * Point3::origin()))
        })
    }

    /// Advance one step with the normalized action `u`: car first, then the quad; cost and
    /// termination as in SPEC section 1. Invalid actions and stepping a finished episode
    /// are errors that leave the state unchanged.
    pub fn step(&mut self, u: &[f32]) -> Result<StepInfo, TaskError> {
        let u = validate_action(u)?;
        let params = Arc::clone(&self.params);
        let state = self.state.as_mut().ok_or(TaskError::NotReset)?;
        if state.done {
            return Err(TaskError::EpisodeDone { t: state.t });
        }
        // With an action delay, `u` joins the queue and the oldest waiting action is applied.
        let u = if self.pending.is_empty() {
            u
        } else {
            self.pending.push_back(u);
            self.pending.pop_front().expect("queue is not empty")
        };
        self.driver.step(&mut state.car, params.dt);
        state.traffic.step(params.dt);
        let action = state.quad.step(&u, &params.bounds, params.dt);
        state.t += 1;
        let t = state.t;
        let world_from_camera = state.quad.world_from_camera(&self.mount);
        let p = world_from_camera
            .inverse_transform_point(&(state.car.world_from_car() * Point3::origin()));
        let term = termination(&p, t, params.horizon, params.min_distance, &self.intrinsics);
        let done = term.is_some();
        state.done = done;
        let cost = step_cost(CostFn::new(state.goal).cost(&p), t, params.horizon, done);
        self.sync_physics(&params.bounds.denormalize(&action));
        Ok(StepInfo {
            t,
            cost,
            done,
            termination: term,
            action,
        })
    }

    /// Ground truth at the current state; `frame` is the image rendered from [`Self::view`].
    pub fn ground_truth(&self, frame: &Frame) -> Option<GroundTruth> {
        let v = self.view()?;
        let camera = v.world_from_camera * Point3::origin();
        Some(GroundTruth {
            world_from_car: v.world_from_car,
            world_from_camera: v.world_from_camera,
            car_in_camera: v
                .world_from_camera
                .inverse_transform_point(&(v.world_from_car * Point3::origin())),
            bbox: frame.car_bbox(),
            occluded: self.physics.car_occluded(&camera),
            collided: self.physics.quad_collides(),
        })
    }
}

/// A renderer shared by several tasks.
pub type SharedRenderer = Arc<Mutex<Renderer>>;

/// Draw `views` into `frames` with a shared renderer, held for this call only.
pub(crate) fn render_shared(
    renderer: &SharedRenderer,
    views: &[View],
    frames: &mut Vec<Frame>,
) -> Result<(), TaskError> {
    let mut r = renderer.lock().map_err(|_| TaskError::RendererPoisoned)?;
    r.render_into(views, frames)?;
    Ok(())
}

/// Build the city of `params` and a renderer for it.
pub fn build_world(params: &TaskParams) -> Result<(Arc<City>, SharedRenderer), TaskError> {
    params.validate()?;
    let city = Arc::new(City::generate(&params.city));
    let renderer = Renderer::new(&city, params.intrinsics)?;
    Ok((city, Arc::new(Mutex::new(renderer))))
}

/// Build the car driver for `city` under `params`.
pub fn build_driver(params: &TaskParams, city: &City) -> Result<Arc<CarDriver>, TaskError> {
    Ok(Arc::new(CarDriver::new(
        city.roads.clone(),
        params.car_params(),
    )?))
}

/// An observation: the rendered image plus ground truth.
#[derive(Clone, Copy, Debug)]
pub struct Observation<'a> {
    /// The current image.
    pub frame: &'a Frame,
    /// The goal image x* (the first image of the episode).
    pub goal: &'a Frame,
    pub truth: GroundTruth,
}

/// The result of [`CarFollowing::step`].
#[derive(Clone, Copy, Debug)]
pub struct StepResult<'a> {
    pub observation: Observation<'a>,
    pub info: StepInfo,
}

impl StepResult<'_> {
    /// This step's cost.
    pub fn cost(&self) -> f32 {
        self.info.cost
    }
    /// Whether the episode ended.
    pub fn done(&self) -> bool {
        self.info.done
    }
}

/// One car-following task with its own (or a shared) renderer.
pub struct CarFollowing {
    core: TaskCore,
    city: Arc<City>,
    renderer: SharedRenderer,
    views: Vec<View>,
    frames: Vec<Frame>,
    goal: Frame,
}

impl CarFollowing {
    /// A task with its own city and renderer.
    pub fn new(params: TaskParams) -> Result<Self, TaskError> {
        let (city, renderer) = build_world(&params)?;
        Self::with_renderer(params, city, renderer)
    }

    /// A task drawing with a shared renderer; `city` must be the renderer's city.
    pub fn with_renderer(
        params: TaskParams,
        city: Arc<City>,
        renderer: SharedRenderer,
    ) -> Result<Self, TaskError> {
        let driver = build_driver(&params, &city)?;
        let k = params.intrinsics;
        let core = TaskCore::new(Arc::new(params), driver, &city)?;
        Ok(Self {
            core,
            city,
            renderer,
            views: Vec::with_capacity(2),
            frames: Vec::new(),
            goal: Frame::new(k.width, k.height),
        })
    }

    /// The city.
    pub fn city(&self) -> &Arc<City> {
        &self.city
    }

    /// The shared renderer.
    pub fn renderer(&self) -> &SharedRenderer {
        &self.renderer
    }

    /// The render-free core (state, parameters, driver).
    pub fn core(&self) -> &TaskCore {
        &self.core
    }

    /// The parameters.
    pub fn params(&self) -> &TaskParams {
        self.core.params()
    }

    /// The current state (`None` before the first reset).
    pub fn state(&self) -> Option<&TaskState> {
        self.core.state()
    }

    /// The state a fresh reset with (`car_set`, `seed`) would produce, without resetting.
    pub fn initial_state(&self, car_set: CarSet, seed: u64) -> Result<TaskState, TaskError> {
        self.core.initial_state(car_set, seed)
    }

    fn render_current(&mut self, with_goal: bool) -> Result<(), TaskError> {
        self.views.clear();
        self.views.extend(self.core.view());
        if with_goal {
            if let Some(s) = self.core.state() {
                self.views.push(s.goal_view);
            }
        }
        render_shared(&self.renderer, &self.views, &mut self.frames)?;
        let stress = &self.core.params().stress;
        if let Some(s) = self.core.state() {
            for (i, f) in self.frames.iter_mut().enumerate().take(self.views.len()) {
                let (t, stream) = if i == 0 { (s.t, 0) } else { (0, 1) };
                stress.apply_image(&mut f.rgb, s.seed, t, stream);
            }
        }
        Ok(())
    }

    fn observation(&self) -> Result<Observation<'_>, TaskError> {
        let frame = self.frames.first().ok_or(TaskError::NotReset)?;
        let truth = self.core.ground_truth(frame).ok_or(TaskError::NotReset)?;
        Ok(Observation {
            frame,
            goal: &self.goal,
            truth,
        })
    }

    /// Start an episode: car from `car_set`, place chosen by `seed`; returns the first
    /// observation, which is also the goal x*.
    pub fn reset(&mut self, car_set: CarSet, seed: u64) -> Result<Observation<'_>, TaskError> {
        let state = self.core.initial_state(car_set, seed)?;
        self.reset_to(state)
    }

    /// Restart from a stored state (its goal image is re-rendered from `goal_view`).
    pub fn reset_to(&mut self, state: TaskState) -> Result<Observation<'_>, TaskError> {
        let same = self.core.view_of(&state) == state.goal_view;
        self.core.reset_to(state)?;
        self.render_current(!same)?;
        let src = if same { 0 } else { 1 };
        self.goal.clone_from(&self.frames[src]);
        self.observation()
    }

    /// One step with the normalized action `u` (4 finite numbers; clipped to [-1, 1]).
    pub fn step(&mut self, u: &[f32]) -> Result<StepResult<'_>, TaskError> {
        let info = self.core.step(u)?;
        self.render_current(false)?;
        Ok(StepResult {
            observation: self.observation()?,
            info,
        })
    }
}

impl TaskCore {
    /// The view a state would render.
    pub fn view_of(&self, s: &TaskState) -> View {
        View {
            world_from_camera: s.quad.world_from_camera(&self.mount),
            car_model: s.car_model,
            world_from_car: s.car.world_from_car(),
            others: s.traffic.others(),
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use std::sync::OnceLock;

    /// A core with its own city (the policy tests use it too).
    pub(crate) fn core_with(params: TaskParams) -> TaskCore {
        let city = City::generate(&params.city);
        let driver = build_driver(&params, &city).unwrap();
        TaskCore::new(Arc::new(params), driver, &city).unwrap()
    }

    /// One city and renderer shared by the rendering tests (device creation is slow).
    fn world() -> (Arc<City>, SharedRenderer) {
        static W: OnceLock<(Arc<City>, SharedRenderer)> = OnceLock::new();
        W.get_or_init(|| build_world(&TaskParams::default()).expect("renderer"))
            .clone()
    }

    #[test]
    fn cost_is_zero_at_the_goal_and_matches_hand_values() {
        let f = CostFn::new(Point3::new(0.0, 0.0, 30.0));
        assert_eq!(f.cost(&Point3::new(0.0, 0.0, 30.0)), 0.0);
        assert!((f.cost(&Point3::new(3.0, 0.0, 30.0)) - 0.1).abs() < 1e-6);
        assert!((f.cost(&Point3::new(0.0, 0.0, 15.0)) - 1.0 / 30.0).abs() < 1e-6);
        let g = CostFn::new(Point3::new(1.0, 2.0, 20.0));
        // (0.05 - 0.05, -0.1 - 0.1, 1/60 - 1/20) -> sqrt(0.04 + 1/900).
        let expect = (0.04f32 + 1.0 / 900.0).sqrt();
        assert!((g.cost(&Point3::new(3.0, -6.0, 60.0)) - expect).abs() < 1e-6);
        assert!(f.cost(&Point3::new(1.0, 1.0, 0.0)).is_finite());
        assert_eq!(step_cost(0.5, 3, 100, true), 0.5 * 98.0);
        assert_eq!(step_cost(0.5, 100, 100, true), 0.5);
        assert_eq!(step_cost(0.5, 3, 100, false), 0.5);
        assert_eq!(trajectory_cost(&[0.5, 0.25, 1.0]), 1.75);
    }

    #[test]
    fn reset_puts_the_car_30m_down_the_optical_axis() {
        let core = core_with(TaskParams::default());
        for seed in 0..5 {
            let s = core.initial_state(CarSet::Train, seed).unwrap();
            assert!(s.car_model < 5);
            assert!(
                (s.goal.x).abs() < 1e-3 && s.goal.y.abs() < 1e-3,
                "{:?}",
                s.goal
            );
            assert!((s.goal.z - 30.0).abs() < 0.01, "{:?}", s.goal);
            let crate::car::CarPhase::Straight { s: along } = s.car.phase else {
                panic!("starts turning")
            };
            let len = core.driver().roads().edges[s.car.edge].length;
            // Straight, past the start margin, not yet in the turning arc (which begins one
            // corner distance, half the road width by default, before the intersection).
            let p = TaskParams::default();
            let end = p.reset_margin_end.max(p.city.roads.half_width());
            assert!(
                along >= p.reset_margin_start && along <= len - end,
                "{along} of {len}"
            );
            let n = core.initial_state(CarSet::Novel, seed).unwrap();
            assert!((5..10).contains(&n.car_model));
        }
        // Models are drawn uniformly from the set: 200 draws hit each of the 5 ~40 times.
        let mut counts = [0usize; 10];
        for seed in 0..200 {
            counts[core.initial_state(CarSet::Novel, seed).unwrap().car_model] += 1;
        }
        assert!(counts[..5].iter().all(|&c| c == 0));
        assert!(
            counts[5..].iter().all(|&c| (20..=60).contains(&c)),
            "{counts:?}"
        );
    }

    #[test]
    fn flying_at_the_car_ends_too_close_with_the_terminal_penalty() {
        // A parked car, so that the camera flies exactly down its optical axis.
        let mut core = core_with(TaskParams {
            car_speed: 0.0,
            ..TaskParams::default()
        });
        core.reset(CarSet::Train, 3).unwrap();
        // Full speed along the optical axis (forward 10 m/s, down 10 tan 30 m/s).
        let u = [1.0, 0.0, -(30f32.to_radians().tan()), 0.0];
        let (mut last, mut prev) = (None, 0.0);
        for _ in 0..100 {
            let info = core.step(&u).unwrap();
            if info.done {
                last = Some(info);
                break;
            }
            // Approaching the car, the error (1/Z and the car's drift in the image) only grows.
            assert!(info.cost > prev, "{info:?}");
            prev = info.cost;
        }
        let info = last.expect("never got close");
        assert_eq!(info.termination, Some(Termination::TooClose));
        let p = core.car_in_camera().unwrap();
        assert!(p.coords.norm() < 4.0);
        let base = CostFn::new(core.state().unwrap().goal).cost(&p);
        assert!((info.cost - base * (100 - info.t + 1) as f32).abs() < 1e-4 * info.cost.max(1.0));
        assert!(info.t > 15 && info.t < 40, "t = {}", info.t);
        assert!(matches!(
            core.step(&[0.0; 4]),
            Err(TaskError::EpisodeDone { .. })
        ));
    }

    #[test]
    fn yawing_away_ends_out_of_view() {
        let mut core = core_with(TaskParams::default());
        core.reset(CarSet::Novel, 4).unwrap();
        // 9 deg per step; the half field of view is 13 deg, so the car leaves at t = 2.
        let a = core.step(&[0.0, 0.0, 0.0, 1.0]).unwrap();
        assert!(!a.done && a.cost > 0.0);
        let b = core.step(&[0.0, 0.0, 0.0, 1.0]).unwrap();
        assert_eq!((b.t, b.termination), (2, Some(Termination::OutOfView)));
        let p = core.car_in_camera().unwrap();
        let base = CostFn::new(core.state().unwrap().goal).cost(&p);
        assert!(
            (b.cost - 99.0 * base).abs() < 1e-4,
            "{} vs {}",
            b.cost,
            99.0 * base
        );
    }

    #[test]
    fn a_parked_car_and_a_hovering_quad_reach_the_horizon_at_zero_cost() {
        let mut core = core_with(TaskParams {
            car_speed: 0.0,
            horizon: 20,
            ..TaskParams::default()
        });
        core.reset(CarSet::Train, 1).unwrap();
        let mut costs = Vec::new();
        for t in 1..=20 {
            let info = core.step(&[0.0; 4]).unwrap();
            assert_eq!(info.t, t);
            assert_eq!(info.done, t == 20);
            costs.push(info.cost);
        }
        assert!(trajectory_cost(&costs) < 1e-5);
        assert!(core.state().unwrap().done);
        assert!(matches!(
            core.step(&[0.0; 4]),
            Err(TaskError::EpisodeDone { t: 20 })
        ));
    }

    #[test]
    fn bad_actions_are_rejected_and_change_nothing() {
        let mut core = core_with(TaskParams::default());
        assert!(matches!(core.step(&[0.0; 4]), Err(TaskError::NotReset)));
        core.reset(CarSet::Train, 0).unwrap();
        let before = core.state().unwrap().clone();
        assert!(matches!(
            core.step(&[0.0; 3]),
            Err(TaskError::ActionLength { got: 3 })
        ));
        assert!(matches!(
            core.step(&[0.0; 5]),
            Err(TaskError::ActionLength { got: 5 })
        ));
        assert!(matches!(
            core.step(&[0.0, f32::NAN, 0.0, 0.0]),
            Err(TaskError::NonFiniteAction { index: 1, .. })
        ));
        assert!(matches!(
            core.step(&[0.0, 0.0, 0.0, f32::INFINITY]),
            Err(TaskError::NonFiniteAction { index: 3, .. })
        ));
        assert_eq!(core.state().unwrap(), &before);
        // Out-of-box but finite actions are clipped, as the SPEC says.
        let info = core.step(&[3.0, 0.0, 0.0, 0.0]).unwrap();
        assert_eq!(info.action, [1.0, 0.0, 0.0, 0.0]);
        let bad = TaskParams {
            dt: 0.0,
            ..TaskParams::default()
        };
        assert!(matches!(
            bad.validate(),
            Err(TaskError::InvalidParam { name: "dt", .. })
        ));
    }

    #[test]
    fn same_seed_same_trajectory_and_replay_from_a_state() {
        let run = |core: &mut TaskCore| -> Vec<f32> {
            (0..30)
                .map(|k| {
                    core.step(&[0.05 * (k as f32 * 0.2).sin(), 0.01, -0.01, 0.02])
                        .unwrap()
                        .cost
                })
                .collect()
        };
        let mut a = core_with(TaskParams::default());
        let mut b = core_with(TaskParams::default());
        a.reset(CarSet::Train, 42).unwrap();
        let init = a.state().unwrap().clone();
        b.reset(CarSet::Train, 42).unwrap();
        let ca = run(&mut a);
        assert_eq!(ca, run(&mut b));
        assert_eq!(a.state(), b.state());
        b.reset_to(init).unwrap();
        assert_eq!(ca, run(&mut b));
        let mut c = core_with(TaskParams::default());
        c.reset(CarSet::Train, 43).unwrap();
        assert_ne!(c.state().unwrap().car, a.state().unwrap().car);
    }

    #[test]
    fn rendered_episode_is_centred_deterministic_and_has_truth() {
        let (city, renderer) = world();
        let mut a =
            CarFollowing::with_renderer(TaskParams::default(), city.clone(), renderer.clone())
                .unwrap();
        let mut b = CarFollowing::with_renderer(TaskParams::default(), city, renderer).unwrap();
        let k = a.params().intrinsics;
        for seed in [7u64, 8] {
            let model = a.initial_state(CarSet::Train, seed).unwrap().car_model;
            let model = &car_models()[model];
            let obs = a.reset(CarSet::Train, seed).unwrap();
            let truth = obs.truth;
            assert_eq!(obs.frame, obs.goal);
            let bbox = truth.bbox.expect("car visible at reset");
            let (cu, cv) = (k.width / 2, k.height / 2);
            assert!(
                bbox[0] <= cu && cu <= bbox[2] && bbox[1] <= cv && cv <= bbox[3],
                "{bbox:?}"
            );
            // The visible box agrees with the projection of the model's 3D box corners.
            let (mut lo, mut hi) = ([f32::MAX; 2], [f32::MIN; 2]);
            for c in model.bbox_corners() {
                let w = truth.world_from_car * Point3::from(c);
                let [u, v] = k
                    .project(&truth.world_from_camera.inverse_transform_point(&w))
                    .unwrap();
                lo = [lo[0].min(u), lo[1].min(v)];
                hi = [hi[0].max(u), hi[1].max(v)];
            }
            let got = bbox.map(|x| x as f32);
            assert!(
                got[0] >= lo[0] - 1.0 && got[1] >= lo[1] - 1.0,
                "{got:?} vs {lo:?}..{hi:?}"
            );
            assert!(
                got[2] <= hi[0] + 1.0 && got[3] <= hi[1] + 1.0,
                "{got:?} vs {lo:?}..{hi:?}"
            );
            if !truth.occluded {
                let area = |a: [f32; 4]| (a[2] - a[0]).max(0.0) * (a[3] - a[1]).max(0.0);
                let ratio = area(got) / area([lo[0], lo[1], hi[0], hi[1]]);
                assert!(
                    ratio > 0.5,
                    "visible box covers only {ratio} of the projected box"
                );
            }
            assert!(!truth.collided);
            let first = obs.frame.clone();
            let obs_b = b.reset(CarSet::Train, seed).unwrap();
            assert_eq!(obs_b.frame, &first);
            for _ in 0..3 {
                let u = [0.2, -0.1, 0.05, 0.1];
                let ra = a.step(&u).unwrap();
                let (fa, ca) = (ra.observation.frame.clone(), ra.info.cost);
                let rb = b.step(&u).unwrap();
                assert_eq!(rb.observation.frame, &fa);
                assert_eq!(rb.info.cost.to_bits(), ca.to_bits());
                assert_ne!(rb.observation.frame, rb.observation.goal);
            }
        }
    }
}
