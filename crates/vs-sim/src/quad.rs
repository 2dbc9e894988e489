//! The quadcopter: a 4-DOF body (x, y, z, yaw) driven by a body-frame velocity action
//! (SPEC section 1). Pitch and roll are held at zero.
//!
//! Action a = (vx, vy, vz, wz) in the body frame (x forward, y left, z up), bounded by
//! |v| <= 10 m/s per axis and |wz| <= pi/2 rad/s. Learning uses the normalized action
//! u = a / bound in [-1, 1]^4. A step clips u to the box, then composes
//! T <- T * [Rz(wz dt) | v dt].

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use crate::camera::CameraMount;

/// Symmetric action bounds (SPEC section 1).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct ActionBounds {
    /// Bound on each body-frame linear velocity component, m/s.
    pub linear: [f32; 3],
    /// Bound on the yaw rate, rad/s.
    pub yaw_rate: f32,
}

impl Default for ActionBounds {
    fn default() -> Self {
        Self {
            linear: [10.0; 3],
            yaw_rate: std::f32::consts::FRAC_PI_2,
        }
    }
}

impl ActionBounds {
    /// Upper bounds per action dimension, [vx, vy, vz, wz].
    pub fn high(&self) -> [f32; 4] {
        [
            self.linear[0],
            self.linear[1],
            self.linear[2],
            self.yaw_rate,
        ]
    }

    /// Whether every bound is finite and positive.
    pub fn is_valid(&self) -> bool {
        self.high().iter().all(|b| b.is_finite() && *b > 0.0)
    }

    /// Physical action from a normalized one: a = u * high.
    pub fn denormalize(&self, u: &[f32; 4]) -> [f32; 4] {
        let h = self.high();
        std::array::from_fn(|i| u[i] * h[i])
    }

    /// Normalized action from a physical one: u = a / high.
    pub fn normalize(&self, a: &[f32; 4]) -> [f32; 4] {
        let h = self.high();
        std::array::from_fn(|i| a[i] / h[i])
    }
}

/// Clip a normalized action to [-1, 1]^4.
pub fn clip_normalized(u: &[f32; 4]) -> [f32; 4] {
    std::array::from_fn(|i| u[i].clamp(-1.0, 1.0))
}

/// Pose of the quad: position in the world and yaw (radians, counter-clockwise from +x).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct QuadState {
    /// World position of the body origin, metres.
    pub position: [f32; 3],
    /// Heading of the body x axis, radians.
    pub yaw: f32,
}

impl QuadState {
    /// Pose of the body frame (x forward, y left, z up) in the world.
    pub fn world_from_body(&self) -> Isometry3<f32> {
        let [x, y, z] = self.position;
        Isometry3::from_parts(
            Translation3::new(x, y, z),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw),
        )
    }

    /// Pose of the camera frame (X right, Y down, Z forward) in the world.
    pub fn world_from_camera(&self, mount: &CameraMount) -> Isometry3<f32> {
        self.world_from_body() * mount.body_from_camera()
    }

    /// Apply a normalized action for `dt` seconds: clip u to [-1, 1]^4, then
    /// T <- T * [Rz(wz dt) | v dt]. Returns the realized (clipped) normalized action.
    /// The caller checks that `u` is finite.
    pub fn step(&mut self, u: &[f32; 4], bounds: &ActionBounds, dt: f32) -> [f32; 4] {
        let u = clip_normalized(u);
        let a = bounds.denormalize(&u);
        let (s, c) = self.yaw.sin_cos();
        // Translation of the composed transform: p + Rz(yaw) v dt; rotation: yaw + wz dt.
        self.position[0] += (c * a[0] - s * a[1]) * dt;
        self.position[1] += (s * a[0] + c * a[1]) * dt;
        self.position[2] += a[2] * dt;
        self.yaw = crate::roads::wrap_angle(self.yaw + a[3] * dt);
        u
    }

    /// Body-frame velocity action (physical units) that moves this pose to `target` in
    /// exactly `dt` seconds under [`QuadState::step`], ignoring the bounds.
    pub fn velocity_to(&self, target: &QuadState, dt: f32) -> [f32; 4] {
        let dx = target.position[0] - self.position[0];
        let dy = target.position[1] - self.position[1];
        let (s, c) = self.yaw.sin_cos();
        [
            (c * dx + s * dy) / dt,
            (-s * dx + c * dy) / dt,
            (target.position[2] - self.position[2]) / dt,
            crate::roads::wrap_angle(target.yaw - self.yaw) / dt,
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    fn quad(position: [f32; 3], yaw: f32) -> QuadState {
        QuadState { position, yaw }
    }

    #[test]
    fn step_composes_body_frame_motion_like_isometries() {
        let bounds = ActionBounds::default();
        let mut q = quad([1.0, -2.0, 15.0], 0.7);
        let u = [0.3, -0.5, 0.2, 0.4];
        let before = q.world_from_body();
        let realized = q.step(&u, &bounds, 0.1);
        assert_eq!(realized, u);
        let a = bounds.denormalize(&u);
        let delta = Isometry3::from_parts(
            Translation3::new(a[0] * 0.1, a[1] * 0.1, a[2] * 0.1),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), a[3] * 0.1),
        );
        let expect = before * delta;
        let got = q.world_from_body();
        assert!((got.translation.vector - expect.translation.vector).norm() < 1e-5);
        assert!(got.rotation.angle_to(&expect.rotation) < 1e-5);
        // Forward velocity 3 m/s along heading 0.7 for 0.1 s.
        // Independent check: v = (3, -5) m/s in the body frame, rotated by yaw 0.7, for 0.1 s.
        let (s, c) = 0.7f32.sin_cos();
        assert!((got.translation.x - (1.0 + 0.1 * (3.0 * c + 5.0 * s))).abs() < 1e-5);
        assert!((got.translation.y - (-2.0 + 0.1 * (3.0 * s - 5.0 * c))).abs() < 1e-5);
    }

    #[test]
    fn actions_are_clipped_to_the_box() {
        let bounds = ActionBounds::default();
        let mut q = quad([0.0, 0.0, 10.0], 0.0);
        let realized = q.step(&[5.0, -3.0, 0.0, 2.0], &bounds, 0.1);
        assert_eq!(realized, [1.0, -1.0, 0.0, 1.0]);
        assert!((q.position[0] - 1.0).abs() < 1e-6 && (q.position[1] + 1.0).abs() < 1e-6);
        assert!((q.yaw - std::f32::consts::FRAC_PI_2 * 0.1).abs() < 1e-6);
    }

    #[test]
    fn velocity_to_reaches_the_target_in_one_step() {
        let bounds = ActionBounds::default();
        let mut q = quad([3.0, 4.0, 12.0], 3.1);
        let target = quad([3.4, 3.7, 12.3], -3.1);
        let a = q.velocity_to(&target, 0.1);
        q.step(&bounds.normalize(&a), &bounds, 0.1);
        for i in 0..3 {
            assert!((q.position[i] - target.position[i]).abs() < 1e-4);
        }
        assert!(crate::roads::wrap_angle(q.yaw - target.yaw).abs() < 1e-5);
    }

    #[test]
    fn camera_sits_in_front_of_the_body_and_looks_down() {
        let q = quad([0.0, 0.0, 15.0], std::f32::consts::FRAC_PI_2);
        let cam = q.world_from_camera(&CameraMount::default());
        let c = cam * Point3::origin();
        // Yawed to +y: the camera is ~0.087 m north of the body and 0.05 m below it.
        assert!((c.y - 0.0866).abs() < 1e-3 && (c.z - 14.95).abs() < 1e-4 && c.x.abs() < 1e-5);
        let axis = cam.rotation * Vector3::z();
        assert!(axis.y > 0.8 && (axis.z + 0.5).abs() < 1e-5);
    }
}
