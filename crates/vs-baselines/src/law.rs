//! The classical control laws as pure math: no simulator, renderer or task state.
//!
//! Everything here works on the quad's 4 DOF. The action is the normalized body-frame
//! velocity u = (vx, vy, vz, wz) / high (body frame x forward, y left, z up), and one step
//! applies it as the simulator does (`vs_sim::quad::QuadState::step`): clip u to [-1, 1]^4,
//! then T <- T * [Rz(wz dt) | v dt], i.e. the body origin moves by v dt in the current body
//! frame and then yaws by wz dt about its new origin. The camera is fixed on the body by
//! `body_from_camera` (pitched down, slightly in front of the origin).
//!
//! * IBVS (Chaumette & Hutchinson 2006): points s in normalized image coordinates
//!   (x = X/Z, y = Y/Z in the camera frame X right, Y down, Z forward) with depths Z.
//!   L_6 is the point interaction matrix for the camera twist (v_c, w_c); M maps a body
//!   action to the camera twist through the mount, including the lever arm of the camera
//!   offset for wz; L_4 = L_6 M. Per step and in normalized units the image change is
//!   J u with J = L_4 diag(high) dt, and the law is u = -gain J^+ (s - s*), clipped to the
//!   box. Gain 1 nulls the (linearized) error in one step.
//! * PBVS: the car pose in the camera frame against the goal pose (the pose at reset).
//!   The error is the pose of the desired body frame in the current one, restricted to
//!   translation and yaw. This is the decoupled law of Chaumette & Hutchinson (2006,
//!   eq. 26-27, e = (b*t_b, theta u)): v = gain t / dt, wz = gain yaw / dt. Because the
//!   simulator composes exactly [Rz(wz dt) | v dt], gain 1 reaches the desired pose in one
//!   unclipped step, and gain g shrinks the error by (1 - g) per step.
//!
//! [`ibvs_action`] is the entry point for point sources outside Rust (OpenCV trackers and
//! keypoints through the Python bindings): image points, goal points and depths in, the
//! normalized action out.

use nalgebra::{DMatrix, DVector, Isometry3, Matrix2x6, Matrix6x4, Vector3};
use vs_protocol::FromInput;

use crate::BaselineError;

/// Number of controlled degrees of freedom: (vx, vy, vz, wz).
pub const N_DOF: usize = 4;

/// How the simulator turns a normalized action into motion: step length, action bounds and
/// the camera mount. Everything the laws need to know about the robot.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QuadKinematics {
    /// Step length, seconds.
    pub dt: f64,
    /// Bounds per action dimension (m/s, m/s, m/s, rad/s): a = u * high.
    pub high: [f64; 4],
    /// Pose of the camera frame (X right, Y down, Z forward) in the body frame (FLU).
    pub body_from_camera: Isometry3<f64>,
}

impl QuadKinematics {
    /// Checked constructor: `dt` and the bounds finite and positive, the mount finite.
    pub fn new(
        dt: f64,
        high: [f64; 4],
        body_from_camera: Isometry3<f64>,
    ) -> Result<Self, BaselineError> {
        if !(dt.is_finite() && dt > 0.0) {
            return Err(BaselineError::invalid(
                "dt",
                dt,
                "step length must be finite and > 0",
            ));
        }
        if let Some(h) = high.iter().find(|h| !(h.is_finite() && **h > 0.0)) {
            return Err(BaselineError::invalid(
                "action bounds",
                h,
                "every bound must be finite and > 0",
            ));
        }
        let t = body_from_camera.translation.vector;
        let q = body_from_camera.rotation.coords;
        if !(t.iter().all(|v| v.is_finite()) && q.iter().all(|v| v.is_finite())) {
            return Err(BaselineError::invalid(
                "body_from_camera",
                format!("{body_from_camera:?}"),
                "camera mount must be finite",
            ));
        }
        Ok(Self {
            dt,
            high,
            body_from_camera,
        })
    }

    /// M (6 x 4): the camera twist (v_c, w_c), in the camera frame, produced by a unit
    /// physical body action along each of (vx, vy, vz, wz). With R = R_body_camera and r the
    /// camera offset in the body: v_c = R^T (v + w x r), w_c = R^T w, w = (0, 0, wz).
    pub fn camera_twist_matrix(&self) -> Matrix6x4<f64> {
        let rt = self
            .body_from_camera
            .rotation
            .to_rotation_matrix()
            .transpose();
        let r = self.body_from_camera.translation.vector;
        let mut m = Matrix6x4::zeros();
        for j in 0..3 {
            let v = rt * Vector3::ith(j, 1.0);
            m.fixed_view_mut::<3, 1>(0, j).copy_from(&v);
        }
        let ez = Vector3::z();
        m.fixed_view_mut::<3, 1>(0, 3)
            .copy_from(&(rt * ez.cross(&r)));
        m.fixed_view_mut::<3, 1>(3, 3).copy_from(&(rt * ez));
        m
    }

    /// Physical action (m/s, rad/s) from a normalized one.
    pub fn denormalize(&self, u: &[f64; 4]) -> [f64; 4] {
        std::array::from_fn(|j| u[j] * self.high[j])
    }

    /// Normalized action from a physical one.
    pub fn normalize(&self, a: &[f64; 4]) -> [f64; 4] {
        std::array::from_fn(|j| a[j] / self.high[j])
    }
}

/// Clip a normalized action to the box [-1, 1]^4, per component (as the simulator does).
pub fn clip_box(u: &[f64; 4]) -> [f64; 4] {
    std::array::from_fn(|j| u[j].clamp(-1.0, 1.0))
}

/// L_6 of one point (Chaumette & Hutchinson 2006, eq. 11): the velocity of the normalized
/// image point (x, y) at depth z for a camera twist (v_c, w_c) expressed in the camera
/// frame, the point static in the world.
pub fn point_interaction(x: f64, y: f64, z: f64) -> Matrix2x6<f64> {
    let iz = 1.0 / z;
    Matrix2x6::new(
        -iz,
        0.0,
        x * iz,
        x * y,
        -(1.0 + x * x),
        y,
        0.0,
        -iz,
        y * iz,
        1.0 + y * y,
        -x * y,
        -x,
    )
}

fn check_points(
    what: &'static str,
    points: &[[f64; 2]],
    depths: &[f64],
) -> Result<(), BaselineError> {
    if points.is_empty() {
        return Err(BaselineError::empty("IBVS: no image points"));
    }
    if depths.len() != points.len() {
        return Err(BaselineError::shape(what, points.len(), depths.len()));
    }
    for (i, p) in points.iter().enumerate() {
        if let Some(v) = p.iter().find(|v| !v.is_finite()) {
            return Err(BaselineError::non_finite(what, i, *v));
        }
    }
    if let Some((i, &z)) = depths
        .iter()
        .enumerate()
        .find(|(_, z)| !(z.is_finite() && **z > 0.0))
    {
        return Err(BaselineError::invalid(
            "IBVS depth",
            format!("{z} at point {i}"),
            "depths must be finite and > 0 (points in front of the camera)",
        ));
    }
    Ok(())
}

/// L_4 = L_6 M for `points` (normalized image coordinates) at `depths`: 2 rows per point
/// (x then y), one column per physical body action (vx, vy, vz in m/s, wz in rad/s).
pub fn interaction_matrix(
    kin: &QuadKinematics,
    points: &[[f64; 2]],
    depths: &[f64],
) -> Result<DMatrix<f64>, BaselineError> {
    check_points("IBVS: depths per point", points, depths)?;
    let m = kin.camera_twist_matrix();
    let mut l = DMatrix::zeros(2 * points.len(), N_DOF);
    for (i, (p, &z)) in points.iter().zip(depths).enumerate() {
        let li = point_interaction(p[0], p[1], z) * m;
        l.view_mut((2 * i, 0), (2, N_DOF)).copy_from(&li);
    }
    Ok(l)
}

/// J = L_4 diag(high) dt: the change of the normalized image points over one step per unit
/// of normalized action.
pub fn step_jacobian(
    kin: &QuadKinematics,
    points: &[[f64; 2]],
    depths: &[f64],
) -> Result<DMatrix<f64>, BaselineError> {
    let mut j = interaction_matrix(kin, points, depths)?;
    for c in 0..N_DOF {
        j.column_mut(c).scale_mut(kin.high[c] * kin.dt);
    }
    Ok(j)
}

/// Where the interaction matrix is evaluated (Chaumette & Hutchinson 2006, section II-A).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InteractionAt {
    /// At the current points and depths (the classical choice).
    Current,
    /// At the goal points and depths.
    Desired,
    /// The mean of the two: the authors' code's default ("both"), and the lower validation
    /// cost here for both box sources (the box is whole pixels, and with the current matrix
    /// alone the quad drifts inside the rounding dead band, mostly in depth).
    #[default]
    Mean,
}

impl InteractionAt {
    /// Command-line id.
    pub fn id(&self) -> &'static str {
        match self {
            Self::Current => "current",
            Self::Desired => "desired",
            Self::Mean => "mean",
        }
    }
}

impl std::str::FromStr for InteractionAt {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "current" => Ok(Self::Current),
            "desired" => Ok(Self::Desired),
            "mean" => Ok(Self::Mean),
            other => Err(format!(
                "unknown interaction matrix choice {other:?} (current, desired, mean)"
            )),
        }
    }
}

/// Settings of the IBVS law.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct IbvsLaw {
    /// Fraction of the (linearized) image error removed per step.
    pub gain: f64,
    pub interaction: InteractionAt,
}

/// What a control law returns.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LawOutput {
    /// The normalized action, clipped to [-1, 1]^4.
    pub u: [f64; 4],
    /// The action before clipping.
    pub unclipped: [f64; 4],
    /// Norm of the error the law acted on (normalized image units for IBVS; for PBVS the
    /// translation part, metres).
    pub error: f64,
}

fn check_gain(gain: f64) -> Result<(), BaselineError> {
    if !(gain.is_finite() && gain >= 0.0) {
        return Err(BaselineError::invalid(
            "gain",
            gain,
            "gain must be finite and >= 0",
        ));
    }
    Ok(())
}

/// Minimum-norm least squares J^+ e through the SVD (singular values below 1e-9 of the
/// largest count as zero).
fn pinv_solve(j: DMatrix<f64>, e: &DVector<f64>) -> Result<DVector<f64>, BaselineError> {
    let svd = j.svd(true, true);
    let smax = svd.singular_values.max();
    if !(smax.is_finite() && smax > 0.0) {
        return Ok(DVector::zeros(N_DOF));
    }
    svd.solve(e, 1e-9 * smax).map_err(|why| {
        let value = format!("largest singular value {smax}");
        BaselineError::invalid("IBVS interaction matrix", value, why)
    })
}

/// The IBVS law u = -gain J^+ (s - s*) on given image points, clipped to the action box.
///
/// `points` and `goal_points` are normalized image coordinates (x = X/Z, y = Y/Z; see
/// [`pixels_to_normalized`]) in corresponding order; `depths` and `goal_depths` are their
/// camera-frame depths Z in metres (the goal depths matter only for
/// [`InteractionAt::Desired`] and [`InteractionAt::Mean`]). Any number of points >= 1 works;
/// with fewer than 2 the solve is the minimum-norm one.
pub fn ibvs_action(
    kin: &QuadKinematics,
    law: &IbvsLaw,
    points: &[[f64; 2]],
    goal_points: &[[f64; 2]],
    depths: &[f64],
    goal_depths: &[f64],
) -> Result<LawOutput, BaselineError> {
    check_gain(law.gain)?;
    if goal_points.len() != points.len() {
        return Err(BaselineError::shape(
            "IBVS: goal points per current point",
            points.len(),
            goal_points.len(),
        ));
    }
    check_points("IBVS: goal depths per goal point", goal_points, goal_depths)?;
    let j = match law.interaction {
        InteractionAt::Current => step_jacobian(kin, points, depths)?,
        InteractionAt::Desired => {
            check_points("IBVS: depths per point", points, depths)?;
            step_jacobian(kin, goal_points, goal_depths)?
        }
        InteractionAt::Mean => {
            (step_jacobian(kin, points, depths)? + step_jacobian(kin, goal_points, goal_depths)?)
                * 0.5
        }
    };
    let e = DVector::from_iterator(
        2 * points.len(),
        points
            .iter()
            .zip(goal_points)
            .flat_map(|(p, g)| [p[0] - g[0], p[1] - g[1]]),
    );
    let du = pinv_solve(j, &e)?;
    let unclipped: [f64; 4] = std::array::from_fn(|k| -law.gain * du[k]);
    if let Some((k, v)) = unclipped.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(BaselineError::non_finite("IBVS action", k, *v));
    }
    Ok(LawOutput {
        u: clip_box(&unclipped),
        unclipped,
        error: e.norm(),
    })
}

/// Pixel coordinates (pixel (u, v) has its centre at (u + 0.5, v + 0.5)) to normalized
/// image coordinates x = (u - cx) / fx, y = (v - cy) / fy.
pub fn pixels_to_normalized(
    points_px: &[[f64; 2]],
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
) -> Vec<[f64; 2]> {
    points_px
        .iter()
        .map(|p| [(p[0] - cx) / fx, (p[1] - cy) / fy])
        .collect()
}

/// Which part of the pose PBVS servos on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PoseRotation {
    /// Translation and the yaw part of rotation: the car's pose relative to the camera
    /// returns to the goal pose.
    Use,
    /// Translation only: the car's origin returns to its goal position in the camera
    /// frame and the quad keeps its heading (the cost ignores the car's orientation).
    Ignore,
}

/// Settings of the PBVS law.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PbvsLaw {
    /// Fraction of the pose error removed per step (1: one step).
    pub gain: f64,
    pub rotation: PoseRotation,
}

/// Yaw of a rotation: the heading of its x axis in the xy plane.
pub fn yaw_of(iso: &Isometry3<f64>) -> f64 {
    let x = iso.rotation * Vector3::x();
    x.y.atan2(x.x)
}

fn check_pose(what: &'static str, p: &Isometry3<f64>) -> Result<(), BaselineError> {
    let vals = p
        .translation
        .vector
        .iter()
        .chain(p.rotation.coords.iter())
        .copied();
    for (i, v) in vals.enumerate() {
        if !v.is_finite() {
            return Err(BaselineError::non_finite(what, i, v));
        }
    }
    Ok(())
}

/// The 4-DOF PBVS error: the desired body pose in the current body frame, as
/// (translation in metres, yaw in radians). `car_in_camera` is the car pose in the current
/// camera frame, `goal_in_camera` the car pose in the camera frame at the goal.
///
/// With rotation, the desired body frame b* is the one in which the car has its goal pose:
/// b_T_b* = b_T_o (b*_T_o)^-1 (translation and yaw of it). Without rotation, it is the current
/// orientation moved so that the car origin is at its goal position: t = p_b - p*_b, yaw 0.
pub fn pbvs_error(
    kin: &QuadKinematics,
    rotation: PoseRotation,
    car_in_camera: &Isometry3<f64>,
    goal_in_camera: &Isometry3<f64>,
) -> Result<([f64; 3], f64), BaselineError> {
    check_pose("PBVS: car pose in the camera", car_in_camera)?;
    check_pose("PBVS: goal pose in the camera", goal_in_camera)?;
    let b_o = kin.body_from_camera * car_in_camera;
    let bs_o = kin.body_from_camera * goal_in_camera;
    Ok(match rotation {
        PoseRotation::Use => {
            let d = b_o * bs_o.inverse();
            let t = d.translation.vector;
            ([t.x, t.y, t.z], yaw_of(&d))
        }
        PoseRotation::Ignore => {
            let t = b_o.translation.vector - bs_o.translation.vector;
            ([t.x, t.y, t.z], 0.0)
        }
    })
}

/// The PBVS law: a = gain (t, yaw) / dt for the error of [`pbvs_error`], normalized and
/// clipped to the box.
pub fn pbvs_action(
    kin: &QuadKinematics,
    law: &PbvsLaw,
    car_in_camera: &Isometry3<f64>,
    goal_in_camera: &Isometry3<f64>,
) -> Result<LawOutput, BaselineError> {
    check_gain(law.gain)?;
    let (t, yaw) = pbvs_error(kin, law.rotation, car_in_camera, goal_in_camera)?;
    let a = [t[0], t[1], t[2], yaw].map(|e| law.gain * e / kin.dt);
    let unclipped = kin.normalize(&a);
    Ok(LawOutput {
        u: clip_box(&unclipped),
        unclipped,
        error: Vector3::from(t).norm(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Point3, Translation3, UnitQuaternion};
    use vs_protocol::InputError;

    /// The simulator's pose update in f64: T <- T * [Rz(wz dt) | v dt].
    fn step(
        world_from_body: &Isometry3<f64>,
        kin: &QuadKinematics,
        u: &[f64; 4],
    ) -> Isometry3<f64> {
        let a = kin.denormalize(&clip_box(u));
        world_from_body
            * Isometry3::from_parts(
                Translation3::new(a[0] * kin.dt, a[1] * kin.dt, a[2] * kin.dt),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), a[3] * kin.dt),
            )
    }

    fn kin() -> QuadKinematics {
        // The default mount: 0.087 m forward, 0.05 m down, pitched down pi/6.
        let pitch =
            UnitQuaternion::from_axis_angle(&Vector3::y_axis(), std::f64::consts::FRAC_PI_6);
        let base = nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::new(
            0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0,
        ));
        let rot = pitch * UnitQuaternion::from_rotation_matrix(&base);
        let d = 0.05;
        QuadKinematics::new(
            0.1,
            [10.0, 10.0, 10.0, std::f64::consts::FRAC_PI_2],
            Isometry3::from_parts(Translation3::new(3f64.sqrt() * d, 0.0, -d), rot),
        )
        .unwrap()
    }

    fn project(
        world_from_body: &Isometry3<f64>,
        kin: &QuadKinematics,
        pts: &[Point3<f64>],
    ) -> (Vec<[f64; 2]>, Vec<f64>) {
        let cam = world_from_body * kin.body_from_camera;
        pts.iter()
            .map(|p| {
                let c = cam.inverse_transform_point(p);
                ([c.x / c.z, c.y / c.z], c.z)
            })
            .unzip()
    }

    /// Four corners of a car-sized box on the ground 30 m ahead along the optical axis.
    fn target(goal_body: &Isometry3<f64>, kin: &QuadKinematics) -> Vec<Point3<f64>> {
        let cam = goal_body * kin.body_from_camera;
        let centre = cam * Point3::new(0.0, 0.0, 30.0);
        [
            (-2.0, -1.0, 0.0),
            (2.0, -1.0, 0.0),
            (2.0, 1.0, 1.5),
            (-2.0, 1.0, 1.5),
        ]
        .iter()
        .map(|&(x, y, z)| Point3::new(centre.x + x, centre.y + y, centre.z + z))
        .collect()
    }

    #[test]
    fn camera_twist_of_the_default_mount_matches_hand_values() {
        let k = kin();
        let m = k.camera_twist_matrix();
        let (s, c) = std::f64::consts::FRAC_PI_6.sin_cos();
        // Forward motion: along the optical axis (Z) by cos 30 and up the image (-Y) by sin 30.
        assert!((m.column(0) - nalgebra::Vector6::new(0.0, -s, c, 0.0, 0.0, 0.0)).norm() < 1e-12);
        // Left motion: -X.
        assert!(
            (m.column(1) - nalgebra::Vector6::new(-1.0, 0.0, 0.0, 0.0, 0.0, 0.0)).norm() < 1e-12
        );
        // Up motion: up the image (-Y) by cos 30 and back along the optical axis by sin 30.
        assert!((m.column(2) - nalgebra::Vector6::new(0.0, -c, -s, 0.0, 0.0, 0.0)).norm() < 1e-12);
        // Yaw: about body z = camera (0, -cos 30, -sin 30), and the lever arm
        // r = (0.0866, 0, -0.05): z x r = (0, 0.0866, 0) = left, i.e. camera -X.
        let r = 3f64.sqrt() * 0.05;
        let want = nalgebra::Vector6::new(-r, 0.0, 0.0, 0.0, -c, -s);
        assert!((m.column(3) - want).norm() < 1e-12, "{}", m.column(3));
    }

    #[test]
    fn ibvs_drives_static_points_to_the_goal_monotonically() {
        let k = kin();
        let goal_body = Isometry3::from_parts(
            Translation3::new(5.0, -3.0, 15.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.4),
        );
        let pts = target(&goal_body, &k);
        let (goal_s, goal_z) = project(&goal_body, &k, &pts);
        for interaction in [
            InteractionAt::Current,
            InteractionAt::Desired,
            InteractionAt::Mean,
        ] {
            // Start displaced in all 4 DOF (small enough that no action saturates).
            let mut body = goal_body
                * Isometry3::from_parts(
                    Translation3::new(-1.5, 0.8, 1.0),
                    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.05),
                );
            let law = IbvsLaw {
                gain: 0.5,
                interaction,
            };
            let mut prev = f64::INFINITY;
            let mut first = None;
            for _ in 0..30 {
                let (s, z) = project(&body, &k, &pts);
                let out = ibvs_action(&k, &law, &s, &goal_s, &z, &goal_z).unwrap();
                assert!(out.error < prev, "{interaction:?}: {} !< {prev}", out.error);
                first.get_or_insert(out.error);
                prev = out.error;
                body = step(&body, &k, &out.u);
            }
            let first = first.unwrap();
            assert!(prev < 1e-6 * first, "{interaction:?}: {first} -> {prev}");
            // And the pose itself comes back (4 points fix all 4 DOF).
            let d = goal_body.inverse() * body;
            assert!(
                d.translation.vector.norm() < 1e-4 && yaw_of(&d).abs() < 1e-6,
                "{d:?}"
            );
        }
    }

    #[test]
    fn ibvs_with_gain_one_nearly_nulls_a_small_error_in_one_step() {
        let k = kin();
        let goal_body = Isometry3::translation(0.0, 0.0, 15.0);
        let pts = target(&goal_body, &k);
        let (goal_s, goal_z) = project(&goal_body, &k, &pts);
        let body = goal_body * Isometry3::translation(0.2, -0.1, 0.1);
        let (s, z) = project(&body, &k, &pts);
        let law = IbvsLaw {
            gain: 1.0,
            interaction: InteractionAt::Current,
        };
        let out = ibvs_action(&k, &law, &s, &goal_s, &z, &goal_z).unwrap();
        let (s1, z1) = project(&step(&body, &k, &out.u), &k, &pts);
        let after = ibvs_action(&k, &law, &s1, &goal_s, &z1, &goal_z).unwrap();
        assert!(
            after.error < 0.02 * out.error,
            "{} -> {}",
            out.error,
            after.error
        );
    }

    #[test]
    fn ibvs_rejects_bad_input() {
        let k = kin();
        let law = IbvsLaw {
            gain: 0.5,
            interaction: InteractionAt::Current,
        };
        let p = [[0.0, 0.0], [0.1, 0.0]];
        assert!(matches!(
            ibvs_action(&k, &law, &[], &[], &[], &[]),
            Err(BaselineError::Input(InputError::Empty(_)))
        ));
        assert!(matches!(
            ibvs_action(&k, &law, &p, &p[..1], &[30.0; 2], &[30.0]),
            Err(BaselineError::Input(InputError::Shape { .. }))
        ));
        assert!(matches!(
            ibvs_action(&k, &law, &p, &p, &[30.0], &[30.0; 2]),
            Err(BaselineError::Input(InputError::Shape { .. }))
        ));
        assert!(ibvs_action(&k, &law, &p, &p, &[30.0, -1.0], &[30.0; 2]).is_err());
        assert!(ibvs_action(
            &k,
            &law,
            &[[f64::NAN, 0.0], [0.1, 0.0]],
            &p,
            &[30.0; 2],
            &[30.0; 2]
        )
        .is_err());
        let bad = IbvsLaw { gain: -1.0, ..law };
        assert!(ibvs_action(&k, &bad, &p, &p, &[30.0; 2], &[30.0; 2]).is_err());
        // At the goal the action is zero; a single point works (minimum-norm solve).
        let out = ibvs_action(&k, &law, &p, &p, &[30.0; 2], &[30.0; 2]).unwrap();
        assert_eq!(out.u, [0.0; 4]);
        let one = ibvs_action(&k, &law, &[[0.05, 0.0]], &[[0.0, 0.0]], &[30.0], &[30.0]).unwrap();
        assert!(one.u.iter().any(|v| v.abs() > 1e-6));
        assert!(QuadKinematics::new(0.0, [1.0; 4], Isometry3::identity()).is_err());
        assert!(QuadKinematics::new(0.1, [1.0, 1.0, 0.0, 1.0], Isometry3::identity()).is_err());
    }

    #[test]
    fn pbvs_reduces_the_pose_error_of_a_static_car() {
        let k = kin();
        let goal_body = Isometry3::from_parts(
            Translation3::new(-4.0, 2.0, 15.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -1.0),
        );
        // The car 30 m down the optical axis, heading 0.3 rad off the quad's heading.
        let cam = goal_body * k.body_from_camera;
        let c = cam * Point3::new(0.0, 0.0, 30.0);
        let world_car = Isometry3::from_parts(
            Translation3::new(c.x, c.y, c.z),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -0.7),
        );
        let goal = cam.inverse() * world_car;
        for rotation in [PoseRotation::Use, PoseRotation::Ignore] {
            let mut body = goal_body
                * Isometry3::from_parts(
                    Translation3::new(1.0, -0.8, 0.5),
                    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.08),
                );
            let law = PbvsLaw {
                gain: 0.4,
                rotation,
            };
            let mut prev = f64::INFINITY;
            for _ in 0..40 {
                let cur = (body * k.body_from_camera).inverse() * world_car;
                let (t, yaw) = pbvs_error(&k, rotation, &cur, &goal).unwrap();
                let err = Vector3::from(t).norm() + yaw.abs();
                assert!(err < prev || err < 1e-9, "{rotation:?}: {err} !< {prev}");
                prev = err;
                body = step(&body, &k, &pbvs_action(&k, &law, &cur, &goal).unwrap().u);
            }
            assert!(prev < 1e-7, "{rotation:?}: final error {prev}");
            let cur = (body * k.body_from_camera).inverse() * world_car;
            // The car origin is back at its goal position in the camera frame either way.
            assert!((cur.translation.vector - goal.translation.vector).norm() < 1e-6);
            let yaw_left = yaw_of(&(goal_body.inverse() * body));
            match rotation {
                PoseRotation::Use => assert!(yaw_left.abs() < 1e-7, "{yaw_left}"),
                // Translation only: the heading offset of the start stays.
                PoseRotation::Ignore => assert!((yaw_left - 0.08).abs() < 1e-9, "{yaw_left}"),
            }
        }
        // Gain 1 lands exactly on the goal pose in one step when nothing saturates.
        let body = goal_body * Isometry3::translation(0.3, -0.2, 0.1);
        let cur = (body * k.body_from_camera).inverse() * world_car;
        let law = PbvsLaw {
            gain: 1.0,
            rotation: PoseRotation::Use,
        };
        let next = step(&body, &k, &pbvs_action(&k, &law, &cur, &goal).unwrap().u);
        assert!((goal_body.inverse() * next).translation.vector.norm() < 1e-9);
    }
}
