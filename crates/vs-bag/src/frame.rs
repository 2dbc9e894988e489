//! Camera messages to RGB8 pixels: `sensor_msgs/msg/Image` (8-bit encodings) and
//! `sensor_msgs/msg/CompressedImage` (jpeg, png).

use crate::bag::BagReader;
use crate::msg::{CompressedImage, Header, Image, RosMessage};
use crate::{BagError, FrameError};

/// The raw `Image` encodings read (sensor_msgs/image_encodings.hpp names).
pub const RAW_ENCODINGS: &[&str] = &["rgb8", "bgr8", "mono8", "rgba8", "bgra8"];

/// An RGB8 image, rows top to bottom, `3 * width` bytes each.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbFrame {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

/// One camera frame of a bag: its log time, its header (stamp, frame id) and pixels.
#[derive(Clone, Debug)]
pub struct CameraFrame {
    pub log_time: u64,
    pub header: Header,
    pub frame: RgbFrame,
}

impl Image {
    /// An `rgb8` image of `width` x `height` pixels.
    pub fn rgb8(header: Header, width: u32, height: u32, rgb: Vec<u8>) -> Self {
        Self {
            header,
            height,
            width,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: 3 * width,
            data: rgb,
        }
    }

    /// Its pixels as RGB8 (rgb8 as they are; bgr8, bgra8 and rgba8 reordered; mono8 grey).
    pub fn to_rgb8(&self) -> Result<RgbFrame, FrameError> {
        let enc = self.encoding.as_str();
        let channels = match enc {
            "rgb8" | "bgr8" => 3,
            "rgba8" | "bgra8" => 4,
            "mono8" | "8UC1" => 1,
            "8UC3" => 3,
            _ => {
                return Err(FrameError::Encoding {
                    encoding: self.encoding.clone(),
                })
            }
        };
        let size = |why| FrameError::Size {
            width: self.width,
            height: self.height,
            step: self.step,
            len: self.data.len(),
            why,
        };
        let (w, h, step) = (
            self.width as usize,
            self.height as usize,
            self.step as usize,
        );
        if w == 0 || h == 0 {
            return Err(size("an empty image"));
        }
        let row = w.checked_mul(channels).ok_or_else(|| size("too large"))?;
        if step < row {
            return Err(size("step is shorter than a row"));
        }
        let need = step
            .checked_mul(h - 1)
            .and_then(|n| n.checked_add(row))
            .ok_or_else(|| size("too large"))?;
        if self.data.len() < need {
            return Err(size("data is shorter than height x step"));
        }
        let mut rgb = Vec::with_capacity(3 * w * h);
        for r in 0..h {
            let line = &self.data[r * step..r * step + row];
            match enc {
                "rgb8" | "8UC3" if step == row && r == 0 => {
                    // Tightly packed rgb8: the whole image in one copy.
                    rgb.extend_from_slice(&self.data[..3 * w * h]);
                    break;
                }
                "rgb8" | "8UC3" => rgb.extend_from_slice(line),
                "bgr8" => line
                    .chunks_exact(3)
                    .for_each(|p| rgb.extend_from_slice(&[p[2], p[1], p[0]])),
                "rgba8" => line
                    .chunks_exact(4)
                    .for_each(|p| rgb.extend_from_slice(&p[..3])),
                "bgra8" => line
                    .chunks_exact(4)
                    .for_each(|p| rgb.extend_from_slice(&[p[2], p[1], p[0]])),
                _ => line.iter().for_each(|&g| rgb.extend_from_slice(&[g, g, g])),
            }
        }
        Ok(RgbFrame {
            width: self.width,
            height: self.height,
            rgb,
        })
    }
}

impl CompressedImage {
    /// The codec its `format` names: `jpeg`/`jpg` or `png`, alone or as image_transport
    /// writes it (`bgr8; jpeg compressed bgr8`).
    pub fn codec(&self) -> Result<image::ImageFormat, FrameError> {
        let f = self.format.to_ascii_lowercase();
        if f.contains("jpeg") || f.contains("jpg") {
            Ok(image::ImageFormat::Jpeg)
        } else if f.contains("png") {
            Ok(image::ImageFormat::Png)
        } else {
            Err(FrameError::Format {
                format: self.format.clone(),
            })
        }
    }

    /// Decode to RGB8 (a JPEG/PNG is RGB or grey whatever its ROS format string says).
    pub fn to_rgb8(&self) -> Result<RgbFrame, FrameError> {
        let codec = self.codec()?;
        let name = if codec == image::ImageFormat::Png {
            "png"
        } else {
            "jpeg"
        };
        let img = image::load_from_memory_with_format(&self.data, codec)
            .map_err(|error| FrameError::Codec {
                format: name,
                error,
            })?
            .into_rgb8();
        Ok(RgbFrame {
            width: img.width(),
            height: img.height(),
            rgb: img.into_raw(),
        })
    }
}

impl BagReader {
    /// The camera frames on `topic` (`sensor_msgs/msg/Image` or `CompressedImage`) as RGB8,
    /// in recorded order; an error for another message type, an unsupported encoding or a
    /// malformed image names the topic and the message's index.
    pub fn camera_frames<'a>(
        &'a self,
        topic: &str,
    ) -> Result<impl Iterator<Item = Result<CameraFrame, BagError>> + 'a, BagError> {
        let info = self.topic(topic)?;
        let compressed = match info.type_name.as_str() {
            t if t == Image::TYPE => false,
            t if t == CompressedImage::TYPE => true,
            other => {
                return Err(BagError::TopicType {
                    topic: topic.into(),
                    found: other.into(),
                    expected: format!("{} or {}", Image::TYPE, CompressedImage::TYPE),
                })
            }
        };
        let name = topic.to_string();
        Ok(self.messages(topic)?.enumerate().map(move |(index, m)| {
            let m = m?;
            let decode = |error| BagError::Decode {
                topic: name.clone(),
                index,
                error,
            };
            let frame = |error| BagError::Frame {
                topic: name.clone(),
                index,
                error,
            };
            let (header, rgb) = if compressed {
                let c = CompressedImage::from_cdr(&m.data).map_err(decode)?;
                let f = c.to_rgb8().map_err(frame)?;
                (c.header, f)
            } else {
                let i = Image::from_cdr(&m.data).map_err(decode)?;
                // 8-bit encodings only: is_bigendian changes nothing.
                let f = i.to_rgb8().map_err(frame)?;
                (i.header, f)
            };
            Ok(CameraFrame {
                log_time: m.log_time,
                header,
                frame: rgb,
            })
        }))
    }
}
