//! ROS 2 bags of the binaries (issue 36): an episode recorded as a bag (`sim episode --bag`),
//! a camera bag as the onboard loop's frames, and its actions as a bag (`onboard --bag`).
//! The bag format itself (MCAP, CDR, the message types) is vs-bag's; this module maps the
//! simulator's and the servo's values onto those messages.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use nalgebra::Isometry3;
use vs_bag::{
    BagReader, BagWriter, CameraFrame, CameraInfo, Header, Image, PoseStamped, Quaternion,
    RgbFrame, Topic, TwistStamped, Vector3,
};
use vs_sim::camera::CameraIntrinsics;
use vs_sim::frame::Frame;
use vs_sim::quad::ActionBounds;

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
        let h = Header::new(stamp_ns, CAMERA_FRAME);
        let img = Image::rgb8(h.clone(), frame.width, frame.height, frame.rgb.clone());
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

/// The camera frames of a bag's image topic, decoded to RGB8 and resized to `size` where
/// they differ (bilinear; a frame of another aspect ratio is stretched, and said so once).
pub struct BagCamera<'a> {
    frames: Box<dyn Iterator<Item = Result<CameraFrame, vs_bag::BagError>> + 'a>,
    topic: String,
    size: (u32, u32),
    warned: bool,
}

impl<'a> BagCamera<'a> {
    pub fn new(bag: &'a BagReader, topic: &str, size: (u32, u32)) -> Result<Self> {
        let info = bag.topic(topic)?;
        if info.count == Some(0) {
            anyhow::bail!(
                "topic {topic:?} of the bag {} has no messages",
                bag.path().display()
            );
        }
        Ok(Self {
            frames: Box::new(bag.camera_frames(topic)?),
            topic: topic.to_string(),
            size,
            warned: false,
        })
    }

    /// The next frame: its log time, header stamp (ns) and RGB8 pixels at `size`.
    pub fn next_frame(&mut self) -> Result<Option<(u64, u64, Vec<u8>)>> {
        let Some(f) = self.frames.next().transpose()? else {
            return Ok(None);
        };
        let rgb = self.fit(f.frame)?;
        Ok(Some((f.log_time, f.header.stamp.as_nanos(), rgb)))
    }

    fn fit(&mut self, f: RgbFrame) -> Result<Vec<u8>> {
        if (f.width, f.height) == self.size {
            return Ok(f.rgb);
        }
        if !self.warned {
            let (w, h) = self.size;
            let stretched = u64::from(f.width) * u64::from(h) != u64::from(f.height) * u64::from(w);
            eprintln!(
                "onboard: frames of {} are {}x{}: resized to {w}x{h}{}",
                self.topic,
                f.width,
                f.height,
                if stretched {
                    " (another aspect ratio: stretched)"
                } else {
                    ""
                }
            );
            self.warned = true;
        }
        Ok(resize(f, self.size))
    }
}

/// RGB8 pixels resized to `size` (bilinear), or as they are when already that size.
pub fn resize(f: RgbFrame, size: (u32, u32)) -> Vec<u8> {
    if (f.width, f.height) == size {
        return f.rgb;
    }
    let img = image::RgbImage::from_raw(f.width, f.height, f.rgb)
        .expect("vs-bag's RgbFrame holds width x height x 3 bytes");
    image::imageops::resize(&img, size.0, size.1, image::imageops::FilterType::Triangle).into_raw()
}

/// An image file (PNG, JPEG) as RGB8 at `size`: the `--goal` image.
pub fn read_image(path: &Path, size: (u32, u32)) -> Result<Vec<u8>> {
    let img = image::open(path)
        .with_context(|| format!("reading the image {}", path.display()))?
        .to_rgb8();
    let f = RgbFrame {
        width: img.width(),
        height: img.height(),
        rgb: img.into_raw(),
    };
    Ok(resize(f, size))
}

/// One twist per frame, as a ROS 2 bag on [`CMD_VEL_TOPIC`]: each frame's log time, its
/// image's header stamp.
pub fn write_actions(
    out: &Path,
    stamps: &[(u64, u64)],
    actions: &[[f32; 4]],
    bounds: &ActionBounds,
) -> Result<PathBuf> {
    let mut w = BagWriter::create(out)?;
    let cmd = w.add_topic::<TwistStamped>(CMD_VEL_TOPIC)?;
    for (&(log_time, stamp), u) in stamps.iter().zip(actions) {
        w.write(cmd, log_time, &twist(stamp, bounds, u))?;
    }
    Ok(w.finish()?)
}
