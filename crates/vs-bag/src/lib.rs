//! vs-bag: ROS 2 bags in and out, for the simulator's episodes (`sim episode --bag`) and the
//! onboard controller (`onboard --bag`).
//!
//! A ROS 2 bag is what `ros2 bag record -s mcap` makes: a directory holding `metadata.yaml`
//! (rosbag2's bag information, version 5 here, the newest Humble reads) and one MCAP file
//! (profile `ros2`), each message CDR-serialized, each topic's schema the full `ros2msg`
//! definition, so `ros2 bag info/play`, Foxglove and the rosbags library read it without the
//! ROS message packages.
//!
//! * [`cdr`] - the CDR encoder/decoder (hand-written; little endian out, either order in).
//! * [`msg`] - `Image`, `CompressedImage`, `CameraInfo`, `TwistStamped`, `PoseStamped` and
//!   their definitions, behind [`RosMessage`].
//! * [`bag`] - [`BagWriter`] (zstd-compressed chunks, as `ros2 bag record` writes by
//!   default) and [`BagReader`] (chunked or not, zstd/lz4/uncompressed; a bag directory or
//!   a bare `.mcap` file).
//! * [`frame`] - camera messages (rgb8, bgr8, mono8, rgba8, bgra8; jpeg, png) to RGB8.
//!
//! MCAP framing is the `mcap` crate's; this crate depends on no vs-* crate. Each error's
//! message carries its cause (the errors below name no `source()`, so a chain prints once).

pub mod bag;
pub mod cdr;
pub mod frame;
pub mod msg;

use std::path::PathBuf;

pub use bag::{BagMessage, BagReader, BagWriter, Topic, TopicInfo};
pub use frame::{CameraFrame, RgbFrame};
pub use msg::{
    CameraInfo, CompressedImage, Header, Image, PoseStamped, Quaternion, RosMessage, Time,
    TwistStamped, Vector3,
};

/// A CDR payload that does not decode.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum CdrError {
    #[error("CDR data ends while reading {what} at byte {at}: {need} bytes needed, {have} left")]
    Truncated {
        what: &'static str,
        at: usize,
        need: usize,
        have: usize,
    },
    #[error("not a CDR encapsulation header: {0:02x?} (expected 00 01 00 00 or 00 00 00 00)")]
    Header([u8; 4]),
    #[error("{what} is not UTF-8")]
    Utf8 { what: &'static str },
}

/// A camera message that gives no RGB frame.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    #[error("image encoding {encoding:?} is not supported (supported: {})", frame::RAW_ENCODINGS.join(", "))]
    Encoding { encoding: String },
    #[error("image size {width}x{height} with step {step} and {len} data bytes: {why}")]
    Size {
        width: u32,
        height: u32,
        step: u32,
        len: usize,
        why: &'static str,
    },
    #[error("compressed image format {format:?} is not supported (supported: jpeg, png)")]
    Format { format: String },
    #[error("decoding a {format} compressed image: {error}")]
    Codec {
        format: &'static str,
        error: image::ImageError,
    },
}

/// Everything that goes wrong reading or writing a bag; each names the path or topic.
#[derive(Debug, thiserror::Error)]
pub enum BagError {
    #[error("{}: {error}", path.display())]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{}: MCAP: {error}", path.display())]
    Mcap {
        path: PathBuf,
        error: mcap::McapError,
    },
    #[error("{} is not a ROS 2 bag: {why}", path.display())]
    NotABag { path: PathBuf, why: String },
    #[error("{} exists already (ros2 bag record refuses to overwrite a bag too): remove it or name another", path.display())]
    Exists { path: PathBuf },
    #[error("{topic:?} is not a ROS 2 topic name (e.g. /camera/image_raw)")]
    TopicName { topic: String },
    #[error("the bag {} has no topic {topic:?}; its topics: {available}", path.display())]
    UnknownTopic {
        path: PathBuf,
        topic: String,
        available: String,
    },
    #[error("topic {topic:?} carries {found}, not {expected}")]
    TopicType {
        topic: String,
        found: String,
        expected: String,
    },
    #[error("topic {topic:?} is serialized as {encoding:?}; only cdr is supported")]
    Serialization { topic: String, encoding: String },
    #[error("topic {topic:?}, message {index}: {error}")]
    Decode {
        topic: String,
        index: usize,
        error: CdrError,
    },
    #[error("topic {topic:?}, message {index}: {error}")]
    Frame {
        topic: String,
        index: usize,
        error: FrameError,
    },
    #[error("the bag writer is finished")]
    Finished,
}
