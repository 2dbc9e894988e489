//! Episodes as ROS 2 bags (issue 36): the simulator's frames, the servo's actions and the
//! ground truth's poses mapped onto ROS 2 messages, stamped with simulation time. The bag
//! format itself (MCAP, CDR, the message types) is vs-bag's. `sim episode --bag` and the
//! run's strips (`strip_bags = true`) write through [`EpisodeBag`]; `onboard --bag` writes
//! its actions with [`twist`].

use std::path::{Path, PathBuf};

use anyhow::Result;
use nalgebra::Isometry3;
use vs_bag::{
    BagWriter, CameraInfo, Header, Image, PoseStamped, Quaternion, Topic, TwistStamped, Vector3,
};
use vs_sim::camera::{CameraIntrinsics, CameraMount};
use vs_sim::frame::Frame;
use vs_sim::quad::ActionBounds;
use vs_sim::task::GroundTruth;

/// The topics of an episode bag.
pub const IMAGE_TOPIC: &str = "/camera/image_raw";
pub const CAMERA_INFO_TOPIC: &str = "/camera/camera_info";
pub const CMD_VEL_TOPIC: &str = "/vservo/cmd_vel";
pub const QUAD_POSE_TOPIC: &str = "/quad/pose";
pub const CAR_POSE_TOPIC: &str = "/car/pose";

/// Frame ids: the camera (optical: X right, Y down, Z forward), the quad's body (x forward,
/// y left, z up: the frame of the action's velocities, as REP 103's base_link) and the world.
pub const CAMERA_FRAME: &str = "camera_optical";
pub const BODY_FRAME: &str = "base_link";
pub const WORLD_FRAME: &str = "world";

/// The simulation step in whole nanoseconds, rounded to the microsecond (dt = 0.1 s is
/// 100,000,000 ns exactly, not the f32's 100,000,001.49).
pub fn step_ns(dt: f32) -> u64 {
    (f64::from(dt) * 1e6).round() as u64 * 1000
}

/// A pose as `[x, y, z, qx, qy, qz, qw]` (what episode.json logs and PoseStamped carries).
pub fn pose7(iso: &Isometry3<f32>) -> [f32; 7] {
    let t = iso.translation.vector;
    let q = iso.rotation.coords; // (i, j, k, w)
    [t.x, t.y, t.z, q.x, q.y, q.z, q.w]
}

/// The servo's normalized action as a twist: linear m/s and yaw rate rad/s in the body frame.
pub fn twist(stamp_ns: u64, bounds: &ActionBounds, u: &[f32; 4]) -> TwistStamped {
    let a = bounds.denormalize(u);
    TwistStamped {
        header: Header::new(stamp_ns, BODY_FRAME),
        linear: Vector3 {
            x: f64::from(a[0]),
            y: f64::from(a[1]),
            z: f64::from(a[2]),
        },
        angular: Vector3 {
            x: 0.0,
            y: 0.0,
            z: f64::from(a[3]),
        },
    }
}

fn pose_msg(stamp_ns: u64, p: &[f32; 7]) -> PoseStamped {
    let f = |i: usize| f64::from(p[i]);
    PoseStamped {
        header: Header::new(stamp_ns, WORLD_FRAME),
        position: Vector3 {
            x: f(0),
            y: f(1),
            z: f(2),
        },
        orientation: Quaternion {
            x: f(3),
            y: f(4),
            z: f(5),
            w: f(6),
        },
    }
}

/// An episode as a ROS 2 bag: every frame with its camera info, every action, the quad's
/// and the car's poses, all stamped with simulation time (t * dt from 0).
pub struct EpisodeBag {
    w: BagWriter,
    image: Topic<Image>,
    info: Topic<CameraInfo>,
    cmd: Topic<TwistStamped>,
    quad: Topic<PoseStamped>,
    car: Topic<PoseStamped>,
    intrinsics: CameraIntrinsics,
    bounds: ActionBounds,
}

impl EpisodeBag {
    pub fn create(dir: &Path, intrinsics: CameraIntrinsics, bounds: ActionBounds) -> Result<Self> {
        let mut w = BagWriter::create(dir)?;
        Ok(Self {
            image: w.add_topic(IMAGE_TOPIC)?,
            info: w.add_topic(CAMERA_INFO_TOPIC)?,
            cmd: w.add_topic(CMD_VEL_TOPIC)?,
            quad: w.add_topic(QUAD_POSE_TOPIC)?,
            car: w.add_topic(CAR_POSE_TOPIC)?,
            w,
            intrinsics,
            bounds,
        })
    }

    /// The camera frame at `stamp_ns` (rgb8) and its camera info.
    pub fn frame(&mut self, stamp_ns: u64, frame: &Frame) -> Result<()> {
        self.rgb(stamp_ns, frame.rgb.clone())
    }

    /// RGB8 pixels of the task's image size at `stamp_ns` and their camera info.
    pub fn rgb(&mut self, stamp_ns: u64, rgb: Vec<u8>) -> Result<()> {
        let (width, height) = (self.intrinsics.width, self.intrinsics.height);
        anyhow::ensure!(
            rgb.len() == width as usize * height as usize * 3,
            "a frame of {} bytes is not {width}x{height} RGB8",
            rgb.len()
        );
        let h = Header::new(stamp_ns, CAMERA_FRAME);
        let img = Image::rgb8(h.clone(), width, height, rgb);
        self.w.write(self.image, stamp_ns, &img)?;
        let k = &self.intrinsics;
        let info = CameraInfo::pinhole(
            h,
            k.width,
            k.height,
            f64::from(k.fx),
            f64::from(k.fy),
            f64::from(k.cx),
            f64::from(k.cy),
        );
        self.w.write(self.info, stamp_ns, &info)?;
        Ok(())
    }

    /// The normalized action `u` decided at `stamp_ns` (the frame it was computed from).
    pub fn action(&mut self, stamp_ns: u64, u: &[f32; 4]) -> Result<()> {
        let m = twist(stamp_ns, &self.bounds, u);
        Ok(self.w.write(self.cmd, stamp_ns, &m)?)
    }

    /// The quad's body pose and the car's pose in the world at `stamp_ns`.
    pub fn poses(&mut self, stamp_ns: u64, quad: &[f32; 7], car: &[f32; 7]) -> Result<()> {
        self.w
            .write(self.quad, stamp_ns, &pose_msg(stamp_ns, quad))?;
        self.w.write(self.car, stamp_ns, &pose_msg(stamp_ns, car))?;
        Ok(())
    }

    pub fn finish(self) -> Result<PathBuf> {
        Ok(self.w.finish()?)
    }
}

/// The quad's body pose and the car's pose in the world, from the ground truth's camera pose
/// (each as [`pose7`]).
pub fn truth_poses(t: &GroundTruth, mount: &CameraMount) -> ([f32; 7], [f32; 7]) {
    let world_from_body = t.world_from_camera * mount.body_from_camera().inverse();
    (pose7(&world_from_body), pose7(&t.world_from_car))
}

/// A flown episode as a bag in `dir` (what `sim episode --bag` writes, for an episode kept
/// in memory: the run's strips): frame t stamped t * `dt`, the action computed from it at
/// the same stamp, the poses of each frame's state beside it. `poses` may be empty (then no
/// pose messages are written).
#[allow(clippy::too_many_arguments)]
pub fn write_episode(
    dir: &Path,
    intrinsics: CameraIntrinsics,
    bounds: ActionBounds,
    dt: f32,
    frames: &[Vec<u8>],
    actions: &[[f32; 4]],
    poses: &[([f32; 7], [f32; 7])],
) -> Result<PathBuf> {
    anyhow::ensure!(
        frames.len() == actions.len() + 1,
        "an episode of {} actions has {} frames, not one more",
        actions.len(),
        frames.len()
    );
    anyhow::ensure!(
        poses.is_empty() || poses.len() == frames.len(),
        "{} poses for {} frames",
        poses.len(),
        frames.len()
    );
    let dt_ns = step_ns(dt);
    let mut b = EpisodeBag::create(dir, intrinsics, bounds)?;
    for (t, rgb) in frames.iter().enumerate() {
        let stamp = t as u64 * dt_ns;
        b.rgb(stamp, rgb.clone())?;
        if let Some((quad, car)) = poses.get(t) {
            b.poses(stamp, quad, car)?;
        }
        if let Some(u) = actions.get(t) {
            b.action(stamp, u)?;
        }
    }
    b.finish()
}
