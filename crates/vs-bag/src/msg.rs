//! The ROS 2 message types vservo reads and writes, their CDR layouts and their full
//! `ros2msg` definitions (the schema text a bag carries so that Foxglove, `ros2 bag` and
//! rosbags decode the messages without the ROS packages installed).

use crate::cdr::{CdrReader, CdrWriter};
use crate::CdrError;

/// A message type: its ROS 2 name, its definition (dependencies included, in the
/// `ros2msg` schema format rosbag2 writes) and its CDR layout.
pub trait RosMessage: Sized {
    /// e.g. `sensor_msgs/msg/Image`.
    const TYPE: &'static str;
    /// The `.msg` text of the type, then each nested type after a `===` line and `MSG: pkg/Name`.
    const DEFINITION: &'static str;

    fn write(&self, w: &mut CdrWriter);
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError>;

    /// The serialized message, encapsulation header included.
    fn to_cdr(&self) -> Vec<u8> {
        let mut w = CdrWriter::default();
        self.write(&mut w);
        w.finish()
    }

    /// Decode a serialized message (trailing padding bytes are allowed, as CDR writers pad).
    fn from_cdr(data: &[u8]) -> Result<Self, CdrError> {
        Self::read(&mut CdrReader::new(data)?)
    }
}

// The definitions as macros: `concat!` takes only literals (and macros that expand to them).
macro_rules! sep {
    () => {
        "================================================================================\n"
    };
}
macro_rules! time_def {
    () => {
        "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
    };
}
macro_rules! header_def {
    () => {
        concat!(
            "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n",
            sep!(),
            time_def!()
        )
    };
}
macro_rules! vector3_def {
    () => {
        "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n"
    };
}

/// `builtin_interfaces/msg/Time`: seconds and nanoseconds (ROS time, here simulation time).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// From nanoseconds since the clock's zero (seconds past i32::MAX saturate).
    pub fn from_nanos(ns: u64) -> Self {
        let sec = (ns / 1_000_000_000).min(i32::MAX as u64) as i32;
        Self {
            sec,
            nanosec: (ns % 1_000_000_000) as u32,
        }
    }

    /// Nanoseconds since the clock's zero (a negative time is 0).
    pub fn as_nanos(&self) -> u64 {
        (self.sec.max(0) as u64) * 1_000_000_000 + u64::from(self.nanosec)
    }

    fn write(&self, w: &mut CdrWriter) {
        w.i32(self.sec);
        w.u32(self.nanosec);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            sec: r.i32("header.stamp.sec")?,
            nanosec: r.u32("header.stamp.nanosec")?,
        })
    }
}

/// `std_msgs/msg/Header`.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

impl Header {
    pub fn new(stamp_ns: u64, frame_id: &str) -> Self {
        Self {
            stamp: Time::from_nanos(stamp_ns),
            frame_id: frame_id.to_string(),
        }
    }

    fn write(&self, w: &mut CdrWriter) {
        self.stamp.write(w);
        w.string(&self.frame_id);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            stamp: Time::read(r)?,
            frame_id: r.string("header.frame_id")?,
        })
    }
}

/// `sensor_msgs/msg/Image`: an uncompressed image, `step` bytes per row.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    /// e.g. `rgb8`, `bgr8`, `mono8` (sensor_msgs/image_encodings.hpp).
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    pub data: Vec<u8>,
}

impl RosMessage for Image {
    const TYPE: &'static str = "sensor_msgs/msg/Image";
    const DEFINITION: &'static str = concat!(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n",
        sep!(), header_def!()
    );

    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.u32(self.height);
        w.u32(self.width);
        w.string(&self.encoding);
        w.u8(self.is_bigendian);
        w.u32(self.step);
        w.bytes(&self.data);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            header: Header::read(r)?,
            height: r.u32("height")?,
            width: r.u32("width")?,
            encoding: r.string("encoding")?,
            is_bigendian: r.u8("is_bigendian")?,
            step: r.u32("step")?,
            data: r.bytes("data")?.to_vec(),
        })
    }
}

/// `sensor_msgs/msg/CompressedImage`: `format` names the codec (`jpeg`, `png`, or
/// image_transport's `bgr8; jpeg compressed bgr8`).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct CompressedImage {
    pub header: Header,
    pub format: String,
    pub data: Vec<u8>,
}

impl RosMessage for CompressedImage {
    const TYPE: &'static str = "sensor_msgs/msg/CompressedImage";
    const DEFINITION: &'static str = concat!(
        "std_msgs/Header header\nstring format\nuint8[] data\n",
        sep!(),
        header_def!()
    );

    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.string(&self.format);
        w.bytes(&self.data);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            header: Header::read(r)?,
            format: r.string("format")?,
            data: r.bytes("data")?.to_vec(),
        })
    }
}

/// `sensor_msgs/msg/RegionOfInterest`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RegionOfInterest {
    pub x_offset: u32,
    pub y_offset: u32,
    pub height: u32,
    pub width: u32,
    pub do_rectify: bool,
}

/// `sensor_msgs/msg/CameraInfo`: the pinhole intrinsics K, rectification R, projection P.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CameraInfo {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
    pub binning_x: u32,
    pub binning_y: u32,
    pub roi: RegionOfInterest,
}

impl CameraInfo {
    /// An ideal pinhole camera (no distortion: `plumb_bob` with zero coefficients).
    pub fn pinhole(
        header: Header,
        width: u32,
        height: u32,
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
    ) -> Self {
        Self {
            header,
            height,
            width,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            k: [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
            binning_x: 0,
            binning_y: 0,
            roi: RegionOfInterest::default(),
        }
    }
}

impl RosMessage for CameraInfo {
    const TYPE: &'static str = "sensor_msgs/msg/CameraInfo";
    const DEFINITION: &'static str = concat!(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nsensor_msgs/RegionOfInterest roi\n",
        sep!(), header_def!(), sep!(), "MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n"
    );

    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.u32(self.height);
        w.u32(self.width);
        w.string(&self.distortion_model);
        w.f64_seq(&self.d);
        w.f64_array(&self.k);
        w.f64_array(&self.r);
        w.f64_array(&self.p);
        w.u32(self.binning_x);
        w.u32(self.binning_y);
        w.u32(self.roi.x_offset);
        w.u32(self.roi.y_offset);
        w.u32(self.roi.height);
        w.u32(self.roi.width);
        w.bool(self.roi.do_rectify);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            header: Header::read(r)?,
            height: r.u32("height")?,
            width: r.u32("width")?,
            distortion_model: r.string("distortion_model")?,
            d: r.f64_seq("d")?,
            k: r.f64_array("k")?,
            r: r.f64_array("r")?,
            p: r.f64_array("p")?,
            binning_x: r.u32("binning_x")?,
            binning_y: r.u32("binning_y")?,
            roi: RegionOfInterest {
                x_offset: r.u32("roi.x_offset")?,
                y_offset: r.u32("roi.y_offset")?,
                height: r.u32("roi.height")?,
                width: r.u32("roi.width")?,
                do_rectify: r.bool("roi.do_rectify")?,
            },
        })
    }
}

/// `geometry_msgs/msg/Vector3` (also the layout of `Point`).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl Vector3 {
    fn write(&self, w: &mut CdrWriter) {
        w.f64(self.x);
        w.f64(self.y);
        w.f64(self.z);
    }

    fn read(r: &mut CdrReader<'_>, what: &'static str) -> Result<Self, CdrError> {
        Ok(Self {
            x: r.f64(what)?,
            y: r.f64(what)?,
            z: r.f64(what)?,
        })
    }
}

/// `geometry_msgs/msg/Quaternion` (x, y, z, w).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Self {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }
    }
}

/// `geometry_msgs/msg/TwistStamped`: linear (m/s) and angular (rad/s) velocity.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TwistStamped {
    pub header: Header,
    pub linear: Vector3,
    pub angular: Vector3,
}

impl RosMessage for TwistStamped {
    const TYPE: &'static str = "geometry_msgs/msg/TwistStamped";
    const DEFINITION: &'static str = concat!(
        "std_msgs/Header header\ngeometry_msgs/Twist twist\n",
        sep!(),
        header_def!(),
        sep!(),
        "MSG: geometry_msgs/Twist
geometry_msgs/Vector3 linear
geometry_msgs/Vector3 angular
",
        sep!(),
        vector3_def!()
    );

    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        self.linear.write(w);
        self.angular.write(w);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            header: Header::read(r)?,
            linear: Vector3::read(r, "twist.linear")?,
            angular: Vector3::read(r, "twist.angular")?,
        })
    }
}

/// `geometry_msgs/msg/PoseStamped`: a position (m) and an orientation in `header.frame_id`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PoseStamped {
    pub header: Header,
    pub position: Vector3,
    pub orientation: Quaternion,
}

impl RosMessage for PoseStamped {
    const TYPE: &'static str = "geometry_msgs/msg/PoseStamped";
    const DEFINITION: &'static str = concat!(
        "std_msgs/Header header\ngeometry_msgs/Pose pose\n",
        sep!(),
        header_def!(),
        sep!(),
        "MSG: geometry_msgs/Pose
geometry_msgs/Point position
geometry_msgs/Quaternion orientation
",
        sep!(),
        "MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
",
        sep!(),
        "MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
"
    );

    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        self.position.write(w);
        let q = &self.orientation;
        for v in [q.x, q.y, q.z, q.w] {
            w.f64(v);
        }
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            header: Header::read(r)?,
            position: Vector3::read(r, "pose.position")?,
            orientation: Quaternion {
                x: r.f64("pose.orientation")?,
                y: r.f64("pose.orientation")?,
                z: r.f64("pose.orientation")?,
                w: r.f64("pose.orientation")?,
            },
        })
    }
}
