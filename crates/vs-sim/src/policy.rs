//! Policies that drive the quad without learning: the dynamics-data policy of SPEC
//! section 1 / paper appendix C (reference notes section 3, "Data policy") and a zero
//! policy.
//!
//! The data policy works in the car's horizontal frame (car pose with z up). A pose
//! around the car is (height h, horizontal radius r, azimuth phi from the car's back):
//! the quad sits at (-r cos phi, -r sin phi, h) in that frame, yawed by phi so that it
//! faces the car. With r = sqrt(3) h the car is seen 30 deg below the horizon, exactly
//! along the camera's pitched optical axis, i.e. in the image centre.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::car::CarState;
use crate::frame::Frame;
use crate::quad::{clip_normalized, ActionBounds, QuadState};
use crate::roads::wrap_angle;
use crate::task::{TaskCore, TaskParams, TaskState};

/// A controller of the quad: normalized action from the observation and the state.
pub trait Policy {
    /// Called at the start of every episode with its initial state.
    fn reset(&mut self, state: &TaskState);
    /// Normalized action in [-1, 1]^4 for the current observation and state.
    fn act(&mut self, obs: &Frame, state: &TaskState) -> [f32; 4];
}

/// Always the zero action (hover in place).
#[derive(Clone, Copy, Debug, Default)]
pub struct ZeroPolicy;

impl Policy for ZeroPolicy {
    fn reset(&mut self, _state: &TaskState) {}
    fn act(&mut self, _obs: &Frame, _state: &TaskState) -> [f32; 4] {
        [0.0; 4]
    }
}

/// A quad pose relative to the car's horizontal frame.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RelPose {
    /// Height above the ground, metres.
    pub height: f32,
    /// Horizontal distance from the car origin, metres.
    pub radius: f32,
    /// Azimuth from the car's back, radians: 0 = straight behind; positive turns the
    /// quad counter-clockwise about the car, toward its right-rear.
    pub azimuth: f32,
}

impl RelPose {
    /// The quad pose for a car at `position` with `heading`, facing the car.
    pub fn quad(&self, position: [f32; 2], heading: f32) -> QuadState {
        let ang = heading + self.azimuth;
        let (s, c) = ang.sin_cos();
        QuadState {
            position: [
                position[0] - self.radius * c,
                position[1] - self.radius * s,
                self.height,
            ],
            yaw: wrap_angle(ang),
        }
    }

    /// The pose of `quad` relative to a car at `position` with `heading` (its yaw is ignored).
    pub fn of(quad: &QuadState, position: [f32; 2], heading: f32) -> Self {
        let dx = position[0] - quad.position[0];
        let dy = position[1] - quad.position[1];
        Self {
            height: quad.position[2],
            radius: (dx * dx + dy * dy).sqrt(),
            azimuth: wrap_angle(dy.atan2(dx) - heading),
        }
    }

    /// Move a fraction `k` of the way to `target` (heights, radii and angles interpolated).
    pub fn toward(&self, target: &RelPose, k: f32) -> Self {
        Self {
            height: self.height + k * (target.height - self.height),
            radius: self.radius + k * (target.radius - self.radius),
            azimuth: wrap_angle(self.azimuth + k * wrap_angle(target.azimuth - self.azimuth)),
        }
    }
}

/// Knobs of the data policy (authors' `random_quad_back.yaml` and `additive_normal_policy`).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct DataPolicyParams {
    /// Height range, metres.
    pub height: [f32; 2],
    /// Azimuth range from the car's back, radians.
    pub azimuth: [f32; 2],
    /// Horizontal radius per metre of height (sqrt 3: car in the image centre).
    pub radius_per_height: f32,
    /// Fraction of the remaining way to the target pose covered per step.
    pub tightness: f32,
    /// Std of the additive Gaussian noise in normalized action units (truncated to the bounds).
    pub noise_std: f32,
    /// Redraw start and target poses (up to `max_redraws` times) whose camera would not
    /// see the car past the buildings or whose quad would sit inside one. The authors'
    /// city rarely hid the car; in ours a side azimuth often puts the quad over a block.
    /// `false` gives the authors' plain uniform draw.
    pub avoid_occlusion: bool,
    /// See `avoid_occlusion`.
    pub max_redraws: usize,
}

impl Default for DataPolicyParams {
    fn default() -> Self {
        let h = std::f32::consts::FRAC_PI_2;
        Self {
            height: [12.0, 18.0],
            azimuth: [-h, h],
            radius_per_height: 3.0_f32.sqrt(),
            tightness: 0.1,
            noise_std: 0.2,
            avoid_occlusion: true,
            max_redraws: 100,
        }
    }
}

/// The dynamics-data policy: start at a random pose around the car, fly toward a second
/// random pose, plus truncated Gaussian noise. Deterministic given its seed.
#[derive(Clone, Debug)]
pub struct DataPolicy {
    params: DataPolicyParams,
    dt: f32,
    bounds: ActionBounds,
    rng: ChaCha8Rng,
    target: RelPose,
}

impl DataPolicy {
    /// A data policy for tasks with `task` parameters, seeded with `seed`.
    pub fn new(params: DataPolicyParams, task: &TaskParams, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let target = Self::draw(&params, &mut rng);
        Self {
            params,
            dt: task.dt,
            bounds: task.bounds,
            rng,
            target,
        }
    }

    fn draw(p: &DataPolicyParams, rng: &mut ChaCha8Rng) -> RelPose {
        let uniform = |rng: &mut ChaCha8Rng, r: [f32; 2]| {
            if r[1] > r[0] {
                rng.random_range(r[0]..r[1])
            } else {
                r[0]
            }
        };
        let height = uniform(rng, p.height);
        let azimuth = uniform(rng, p.azimuth);
        RelPose {
            height,
            radius: p.radius_per_height * height,
            azimuth,
        }
    }

    /// A random pose around the car (height, azimuth uniform; radius from the height).
    pub fn random_pose(&mut self) -> RelPose {
        Self::draw(&self.params, &mut self.rng)
    }

    /// The pose the policy is flying toward.
    pub fn target(&self) -> RelPose {
        self.target
    }

    /// Turn a task's initial state into a data-collection start: the quad at a random
    /// pose around the car. Also draws this episode's target pose. With
    /// `avoid_occlusion`, poses from which `core` reports no clear view of the car are
    /// redrawn.
    pub fn start(&mut self, mut state: TaskState, core: &TaskCore) -> TaskState {
        state.quad = self
            .clear_pose(&state, core)
            .quad(state.car.position, state.car.heading);
        self.target = self.clear_pose(&state, core);
        state
    }

    fn clear_pose(&mut self, state: &TaskState, core: &TaskCore) -> RelPose {
        let mut pose = self.random_pose();
        if self.params.avoid_occlusion {
            for _ in 0..self.params.max_redraws {
                let quad = pose.quad(state.car.position, state.car.heading);
                if core.clear_view(&quad, &state.car, state.car_model) {
                    break;
                }
                pose = self.random_pose();
            }
        }
        pose
    }

    /// Noise-free action: the body-frame velocity that moves the quad a `tightness`
    /// fraction toward the target pose around the car's predicted next pose, normalized
    /// (not yet clipped).
    pub fn mean_action(&self, quad: &QuadState, car: &CarState) -> [f32; 4] {
        let now = RelPose::of(quad, car.position, car.heading);
        let next = now.toward(&self.target, self.params.tightness);
        // The car moves first in a step; predict its next position at constant velocity.
        let (s, c) = car.heading.sin_cos();
        let d = car.speed * self.dt;
        let desired = next.quad(
            [car.position[0] + d * c, car.position[1] + d * s],
            car.heading,
        );
        self.bounds.normalize(&quad.velocity_to(&desired, self.dt))
    }

    /// Add N(0, std^2) noise to each component of `u` (clipped first), truncated so that
    /// the result stays in [-1, 1] (rejection sampling).
    fn add_noise(&mut self, u: &[f32; 4]) -> [f32; 4] {
        let u = clip_normalized(u);
        let std = self.params.noise_std;
        if std <= 0.0 {
            return u;
        }
        std::array::from_fn(|i| {
            for _ in 0..64 {
                let n: f32 = StandardNormal.sample(&mut self.rng);
                let v = u[i] + std * n;
                if (-1.0..=1.0).contains(&v) {
                    return v;
                }
            }
            u[i]
        })
    }
}

impl Policy for DataPolicy {
    /// Nothing to do: [`DataPolicy::start`] places the quad and draws the target.
    fn reset(&mut self, _state: &TaskState) {}

    fn act(&mut self, _obs: &Frame, state: &TaskState) -> [f32; 4] {
        let mean = self.mean_action(&state.quad, &state.car);
        self.add_noise(&mean)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cars::CarSet;
    use crate::task::tests::core_with;
    use nalgebra::Point3;

    #[test]
    fn random_start_poses_keep_the_car_in_the_image_centre() {
        let params = TaskParams::default();
        let c = core_with(params.clone());
        let k = params.intrinsics;
        let mut pol = DataPolicy::new(DataPolicyParams::default(), &params, 3);
        let mut azimuths = Vec::new();
        for seed in 0..20 {
            let s = pol.start(c.initial_state(CarSet::Train, seed).unwrap(), &c);
            let rel = RelPose::of(&s.quad, s.car.position, s.car.heading);
            assert!(
                (12.0..18.0).contains(&rel.height)
                    && rel.azimuth.abs() <= std::f32::consts::FRAC_PI_2
            );
            assert!((rel.radius - 3f32.sqrt() * rel.height).abs() < 1e-3);
            azimuths.push(rel.azimuth);
            assert!(
                c.clear_view(&s.quad, &s.car, s.car_model),
                "seed {seed}: start hides the car"
            );
            let cam = s.quad.world_from_camera(&params.mount.mount());
            let p = cam.inverse_transform_point(&(s.car.world_from_car() * Point3::origin()));
            let [u, v] = k.project(&p).unwrap();
            // The camera sits 0.1 m off the body origin: the car lands within ~1 px of centre.
            assert!(
                (u - 64.0).abs() < 1.5 && (v - 64.0).abs() < 1.5,
                "({u}, {v})"
            );
        }
        assert!(azimuths.iter().any(|a| *a < -0.5) && azimuths.iter().any(|a| *a > 0.5));
        // Without the redraw, some uniform draws do hide the car in this city.
        let plain = DataPolicyParams {
            avoid_occlusion: false,
            ..DataPolicyParams::default()
        };
        let mut pol = DataPolicy::new(plain, &params, 3);
        let hidden = (0..40)
            .filter(|&seed| {
                let s = pol.start(c.initial_state(CarSet::Train, seed).unwrap(), &c);
                !c.clear_view(&s.quad, &s.car, s.car_model)
            })
            .count();
        assert!(hidden > 0, "no uniform start was occluded");
    }

    #[test]
    fn noise_free_policy_converges_to_the_target_around_a_moving_car() {
        let params = TaskParams::default();
        let mut c = core_with(params.clone());
        let mut pol = DataPolicy::new(
            DataPolicyParams {
                noise_std: 0.0,
                ..DataPolicyParams::default()
            },
            &params,
            9,
        );
        let s0 = pol.start(c.initial_state(CarSet::Train, 5).unwrap(), &c);
        c.reset_to(s0).unwrap();
        let frame = Frame::new(1, 1);
        let target = pol.target();
        let mut first_gap = None;
        for _ in 0..60 {
            let s = c.state().unwrap().clone();
            let rel = RelPose::of(&s.quad, s.car.position, s.car.heading);
            first_gap.get_or_insert(
                (rel.height - target.height).abs() + (rel.radius - target.radius).abs(),
            );
            let u = pol.act(&frame, &s);
            assert!(u.iter().all(|x| x.abs() <= 1.0));
            if c.step(&u).unwrap().done {
                break;
            }
        }
        let s = c.state().unwrap();
        let rel = RelPose::of(&s.quad, s.car.position, s.car.heading);
        // 0.9^60 = 0.2% of the initial gap remains (the car may turn, so allow a margin).
        assert!(
            (rel.height - target.height).abs() < 0.3,
            "{rel:?} vs {target:?}"
        );
        assert!(
            (rel.radius - target.radius).abs() < 0.5,
            "{rel:?} vs {target:?}"
        );
        assert!(
            wrap_angle(rel.azimuth - target.azimuth).abs() < 0.05,
            "{rel:?} vs {target:?}"
        );
        assert!(first_gap.unwrap() > 0.0);
    }

    #[test]
    fn noisy_actions_are_bounded_seeded_and_have_the_right_spread() {
        let params = TaskParams::default();
        let c = core_with(params.clone());
        let s = c.initial_state(CarSet::Train, 2).unwrap();
        let mut a = DataPolicy::new(DataPolicyParams::default(), &params, 77);
        let mut b = DataPolicy::new(DataPolicyParams::default(), &params, 77);
        let s = a.start(s, &c);
        let _ = b.start(s.clone(), &c);
        let frame = Frame::new(1, 1);
        let mean = a.mean_action(&s.quad, &s.car);
        let n = 2000;
        let mut sq = [0.0f64; 4];
        for _ in 0..n {
            let u = a.act(&frame, &s);
            assert_eq!(u, b.act(&frame, &s));
            for i in 0..4 {
                assert!(u[i].abs() <= 1.0);
                sq[i] += ((u[i] - mean[i].clamp(-1.0, 1.0)) as f64).powi(2);
            }
        }
        // Mean actions here are small, so truncation at +-1 barely matters: std ~ 0.2.
        for (i, v) in sq.iter().enumerate() {
            if mean[i].abs() < 0.5 {
                let std = (v / n as f64).sqrt();
                assert!((std - 0.2).abs() < 0.02, "dim {i}: std {std}");
            }
        }
        let mut z = ZeroPolicy;
        assert_eq!(z.act(&frame, &s), [0.0; 4]);
    }
}
