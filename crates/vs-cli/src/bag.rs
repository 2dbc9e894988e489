//! ROS 2 bags of the binaries (issue 36): an episode recorded as a bag (`sim episode --bag`),
//! a camera bag as the onboard loop's frames, and its actions as a bag (`onboard --bag`).
//! The bag format itself (MCAP, CDR, the message types) is vs-bag's; this module maps the
//! simulator's and the servo's values onto those messages (the writer of episodes is
//! vs-experiment's [`vs_experiment::episode_bag`], which the run's strips share).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use vs_bag::{BagReader, BagWriter, CameraFrame, RgbFrame, TwistStamped};
pub use vs_experiment::episode_bag::{
    pose7, step_ns, truth_poses, twist, EpisodeBag, BODY_FRAME, CAMERA_FRAME, CAMERA_INFO_TOPIC,
    CAR_POSE_TOPIC, CMD_VEL_TOPIC, IMAGE_TOPIC, QUAD_POSE_TOPIC, WORLD_FRAME,
};
use vs_sim::quad::ActionBounds;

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
