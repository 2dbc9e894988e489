//! Ground-truth point and pose sources: what the simulator knows, turned into the inputs of
//! the laws in [`crate::law`].
//!
//! * IBVS on the 4 corners of the car's visible bounding box (instance-id render). Depth:
//!   every corner gets the car's ground-truth depth, the camera-frame Z of its origin (a
//!   box corner usually lies off the car, so the depth buffer there would be the road or a
//!   facade behind it). Goal: the corners of the goal image's box at the goal depth Z*.
//! * IBVS on the next frame's box: the car moves first in each step, so its next pose is
//!   known exactly by stepping a clone of its state with the task's car driver. Each corner,
//!   lifted to 3D at the car's depth, is shifted by the displacement of the car origin in the
//!   camera frame (the paper's translation bias for the car's displacement) and projected
//!   again; the law then servos those predicted points. Only the translation is applied: a
//!   box stays a box (rotating its corners with a turning car gives a quadrilateral that no
//!   camera pose matches, and the least-squares compromise saturates the action).
//! * PBVS on the car pose in the camera frame, current or next (same prediction), with and
//!   without the rotation part. Goal: the car pose in the camera frame at reset (from the
//!   task's stored goal view).
//!
//! A box source with no visible car pixel (occluded, or in the goal image) is blind for that
//! step: the controller outputs the zero action, and the step is counted.

use nalgebra::{Isometry3, Point3};
use serde::{Deserialize, Serialize};
use vs_protocol::FromInput;
use vs_sim::camera::CameraIntrinsics;
use vs_sim::car::{CarDriver, CarState};
use vs_sim::frame::Frame;
use vs_sim::task::{GroundTruth, TaskParams, TaskState};

use crate::law::{
    ibvs_action, pbvs_action, IbvsLaw, InteractionAt, PbvsLaw, PoseRotation, QuadKinematics,
};
use crate::BaselineError;

impl QuadKinematics {
    /// The kinematics the task applies: its dt, action bounds and camera mount.
    pub fn from_task(params: &TaskParams) -> Result<Self, BaselineError> {
        let high = params.bounds.high().map(f64::from);
        let mount = params.mount.mount().body_from_camera().cast::<f64>();
        Self::new(f64::from(params.dt), high, mount)
    }
}

/// The classical baselines run here (IBVS/PBVS on ground truth, and the zero action as a
/// reference).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// u = 0: the reference every table shows.
    Zero,
    /// IBVS on the corners of the ground-truth visible bounding box.
    IbvsBbox,
    /// IBVS on the corners of the next frame's ground-truth bounding box.
    IbvsNextBbox,
    /// PBVS on the current car pose, translation and yaw.
    PbvsPose,
    /// PBVS on the current car pose, translation only.
    PbvsPoseNoRotation,
    /// PBVS on the next frame's car pose, translation and yaw.
    PbvsNextPose,
    /// PBVS on the next frame's car pose, translation only.
    PbvsNextPoseNoRotation,
}

impl Variant {
    /// Every variant, in table order.
    pub const ALL: [Variant; 7] = [
        Variant::Zero,
        Variant::IbvsBbox,
        Variant::IbvsNextBbox,
        Variant::PbvsPose,
        Variant::PbvsPoseNoRotation,
        Variant::PbvsNextPose,
        Variant::PbvsNextPoseNoRotation,
    ];

    /// Command-line / JSON id.
    pub fn id(&self) -> &'static str {
        match self {
            Variant::Zero => "zero",
            Variant::IbvsBbox => "ibvs-bbox",
            Variant::IbvsNextBbox => "ibvs-next-bbox",
            Variant::PbvsPose => "pbvs-pose",
            Variant::PbvsPoseNoRotation => "pbvs-pose-no-rotation",
            Variant::PbvsNextPose => "pbvs-next-pose",
            Variant::PbvsNextPoseNoRotation => "pbvs-next-pose-no-rotation",
        }
    }

    /// Row label in the paper's words.
    pub fn label(&self) -> &'static str {
        match self {
            Variant::Zero => "zero action",
            Variant::IbvsBbox => "IBVS: corners of ground truth bounding box",
            Variant::IbvsNextBbox => "IBVS: corners of next frame's ground truth bounding box",
            Variant::PbvsPose => "PBVS: car pose, use rotation",
            Variant::PbvsPoseNoRotation => "PBVS: car pose, ignore rotation",
            Variant::PbvsNextPose => "PBVS: next frame's car pose, use rotation",
            Variant::PbvsNextPoseNoRotation => "PBVS: next frame's car pose, ignore rotation",
        }
    }

    /// Whether the variant has a gain to select.
    pub fn has_gain(&self) -> bool {
        !matches!(self, Variant::Zero)
    }

    /// Whether it servos on the visible box (IBVS).
    pub fn uses_box(&self) -> bool {
        matches!(self, Variant::IbvsBbox | Variant::IbvsNextBbox)
    }

    /// Whether it uses the car's next pose (known car motion).
    pub fn uses_next_frame(&self) -> bool {
        matches!(
            self,
            Variant::IbvsNextBbox | Variant::PbvsNextPose | Variant::PbvsNextPoseNoRotation
        )
    }
}

impl std::fmt::Display for Variant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.id())
    }
}

impl std::str::FromStr for Variant {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Variant::ALL
            .iter()
            .copied()
            .find(|v| v.id() == s)
            .ok_or_else(|| {
                let ids: Vec<&str> = Variant::ALL.iter().map(|v| v.id()).collect();
                format!("unknown variant {s:?}; known: {}", ids.join(", "))
            })
    }
}

/// A baseline policy: a variant with its gain.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Controller {
    pub variant: Variant,
    /// Gain of the law (ignored by [`Variant::Zero`]).
    pub gain: f64,
    /// Where IBVS evaluates its interaction matrix (ignored by PBVS).
    pub interaction: InteractionAt,
}

/// The goal of one episode, fixed at reset.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpisodeGoal {
    /// Corners of the goal image's visible car box (normalized image coordinates), or
    /// `None` when no car pixel is visible in the goal image.
    pub corners: Option<[[f64; 2]; 4]>,
    /// Depth of the car origin in the goal camera frame, Z*.
    pub depth: f64,
    /// Car pose in the camera frame at reset.
    pub car_in_camera: Isometry3<f64>,
}

impl EpisodeGoal {
    /// The goal of the episode that `state` belongs to; `goal_frame` is its goal image.
    pub fn new(state: &TaskState, goal_frame: &Frame, k: &CameraIntrinsics) -> Self {
        let v = &state.goal_view;
        let car_in_camera = (v.world_from_camera.inverse() * v.world_from_car).cast::<f64>();
        Self {
            corners: goal_frame.car_bbox().map(|b| bbox_corners(&b, k)),
            depth: f64::from(state.goal.z),
            car_in_camera,
        }
    }
}

/// The 4 corners of a pixel box [u_min, v_min, u_max, v_max] (inclusive pixel indices) in
/// normalized image coordinates, at the outer pixel edges, clockwise from the top left.
pub fn bbox_corners(b: &[u32; 4], k: &CameraIntrinsics) -> [[f64; 2]; 4] {
    let (fx, fy, cx, cy) = (
        f64::from(k.fx),
        f64::from(k.fy),
        f64::from(k.cx),
        f64::from(k.cy),
    );
    let (u0, v0) = (f64::from(b[0]), f64::from(b[1]));
    let (u1, v1) = (f64::from(b[2]) + 1.0, f64::from(b[3]) + 1.0);
    [[u0, v0], [u1, v0], [u1, v1], [u0, v1]].map(|[u, v]| [(u - cx) / fx, (v - cy) / fy])
}

/// Pixel coordinates to normalized image coordinates with the task's intrinsics.
pub fn normalize_pixels(points_px: &[[f64; 2]], k: &CameraIntrinsics) -> Vec<[f64; 2]> {
    crate::law::pixels_to_normalized(
        points_px,
        f64::from(k.fx),
        f64::from(k.fy),
        f64::from(k.cx),
        f64::from(k.cy),
    )
}

/// The car's pose after the next `dt` of driving: a clone of its state stepped by the
/// task's driver (the car moves first in each step, and deterministically).
pub fn next_car_pose(driver: &CarDriver, car: &CarState, dt: f32) -> Isometry3<f32> {
    let mut next = car.clone();
    driver.step(&mut next, dt);
    next.world_from_car()
}

/// What a source sees at one step.
#[derive(Clone, Copy, Debug)]
pub struct SourceInput<'a> {
    /// Ground truth of the current state (after the last step or the reset).
    pub truth: &'a GroundTruth,
    /// The car's current state (for the next-frame prediction).
    pub car: &'a CarState,
    /// The task's car driver.
    pub driver: &'a CarDriver,
    /// The task's step length.
    pub dt: f32,
}

/// A controller's decision for one step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ControlStep {
    /// Normalized action, clipped to the box.
    pub u: [f64; 4],
    /// The source had nothing to servo on (no visible box): u is zero.
    pub blind: bool,
    /// The law's action was outside the box and got clipped.
    pub clipped: bool,
}

impl ControlStep {
    fn zero(blind: bool) -> Self {
        Self {
            u: [0.0; 4],
            blind,
            clipped: false,
        }
    }
}

/// Current (or predicted next-frame) box corners with their depths, or `None` when the
/// car shows no pixel.
pub fn box_points(
    input: &SourceInput<'_>,
    k: &CameraIntrinsics,
    next_frame: bool,
) -> Option<([[f64; 2]; 4], [f64; 4])> {
    let bbox = input.truth.bbox?;
    let corners = bbox_corners(&bbox, k);
    let z = f64::from(input.truth.car_in_camera.z);
    if !(z.is_finite() && z > 0.0) {
        return None;
    }
    if !next_frame {
        return Some((corners, [z; 4]));
    }
    // The displacement of the car origin over the coming step, in the current camera frame.
    let w_c = input.truth.world_from_camera.cast::<f64>();
    let origin =
        |w_o: Isometry3<f32>| w_c.inverse_transform_point(&(w_o.cast::<f64>() * Point3::origin()));
    let next = next_car_pose(input.driver, input.car, input.dt);
    let shift = origin(next) - origin(input.truth.world_from_car);
    let mut pts = [[0.0; 2]; 4];
    let mut depths = [0.0; 4];
    for (i, c) in corners.iter().enumerate() {
        let p = Point3::new(c[0] * z, c[1] * z, z) + shift;
        if p.z <= 1e-6 {
            return None;
        }
        pts[i] = [p.x / p.z, p.y / p.z];
        depths[i] = p.z;
    }
    Some((pts, depths))
}

/// The car pose in the current camera frame, now or after the car's next step.
pub fn car_pose(input: &SourceInput<'_>, next_frame: bool) -> Isometry3<f64> {
    let w_c = input.truth.world_from_camera.cast::<f64>();
    let w_o = if next_frame {
        next_car_pose(input.driver, input.car, input.dt).cast::<f64>()
    } else {
        input.truth.world_from_car.cast::<f64>()
    };
    w_c.inverse() * w_o
}

impl Controller {
    /// Check the gain.
    pub fn validate(&self) -> Result<(), BaselineError> {
        if self.variant.has_gain() && !(self.gain.is_finite() && self.gain >= 0.0) {
            return Err(BaselineError::invalid(
                "gain",
                format!("{} for {}", self.gain, self.variant),
                "gain must be finite and >= 0",
            ));
        }
        Ok(())
    }

    /// The action for one step.
    pub fn act(
        &self,
        kin: &QuadKinematics,
        k: &CameraIntrinsics,
        goal: &EpisodeGoal,
        input: &SourceInput<'_>,
    ) -> Result<ControlStep, BaselineError> {
        let out = match self.variant {
            Variant::Zero => return Ok(ControlStep::zero(false)),
            Variant::IbvsBbox | Variant::IbvsNextBbox => {
                let next = self.variant == Variant::IbvsNextBbox;
                let (Some(goal_pts), Some((pts, depths))) =
                    (goal.corners, box_points(input, k, next))
                else {
                    return Ok(ControlStep::zero(true));
                };
                let law = IbvsLaw {
                    gain: self.gain,
                    interaction: self.interaction,
                };
                ibvs_action(kin, &law, &pts, &goal_pts, &depths, &[goal.depth; 4])?
            }
            Variant::PbvsPose
            | Variant::PbvsPoseNoRotation
            | Variant::PbvsNextPose
            | Variant::PbvsNextPoseNoRotation => {
                let rotation = match self.variant {
                    Variant::PbvsPose | Variant::PbvsNextPose => PoseRotation::Use,
                    _ => PoseRotation::Ignore,
                };
                let law = PbvsLaw {
                    gain: self.gain,
                    rotation,
                };
                let cur = car_pose(input, self.variant.uses_next_frame());
                pbvs_action(kin, &law, &cur, &goal.car_in_camera)?
            }
        };
        Ok(ControlStep {
            u: out.u,
            blind: false,
            clipped: out.u != out.unclipped,
        })
    }
}
