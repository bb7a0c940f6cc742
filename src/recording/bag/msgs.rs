//! The ROS 2 messages a bag of the contract carries, as serde types over CDR.
//!
//! Field order and types follow the `.msg` definitions exactly: CDR has no field names, so a
//! struct here is its message's layout. Byte arrays borrow from the message buffer.

use serde::{Deserialize, Serialize};

/// The schema names (`package/msg/Type`) the reader recognises.
pub mod schema {
    pub const COMPRESSED_IMAGE: &str = "sensor_msgs/msg/CompressedImage";
    pub const IMAGE: &str = "sensor_msgs/msg/Image";
    pub const CAMERA_INFO: &str = "sensor_msgs/msg/CameraInfo";
    pub const AUDIO_DATA_STAMPED: &str = "audio_common_msgs/msg/AudioDataStamped";
    pub const AUDIO_DATA: &str = "audio_common_msgs/msg/AudioData";
    pub const AUDIO_INFO: &str = "audio_common_msgs/msg/AudioInfo";
    pub const TF_MESSAGE: &str = "tf2_msgs/msg/TFMessage";
}

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    pub fn seconds(self) -> f64 {
        f64::from(self.sec) + f64::from(self.nanosec) * 1e-9
    }

    /// The stamp of `ns` nanoseconds since the epoch (a log time).
    pub fn from_nanos(ns: u64) -> Self {
        Self {
            sec: (ns / 1_000_000_000) as i32,
            nanosec: (ns % 1_000_000_000) as u32,
        }
    }
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// `sensor_msgs/msg/CompressedImage`.
#[derive(Debug, Serialize, Deserialize)]
pub struct CompressedImage<'a> {
    pub header: Header,
    pub format: String,
    #[serde(with = "serde_bytes", borrow)]
    pub data: &'a [u8],
}

/// `sensor_msgs/msg/Image`.
#[derive(Debug, Serialize, Deserialize)]
pub struct Image<'a> {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    #[serde(with = "serde_bytes", borrow)]
    pub data: &'a [u8],
}

/// `sensor_msgs/msg/RegionOfInterest`.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct RegionOfInterest {
    pub x_offset: u32,
    pub y_offset: u32,
    pub height: u32,
    pub width: u32,
    pub do_rectify: bool,
}

/// `sensor_msgs/msg/CameraInfo`.
#[derive(Debug, Clone, Serialize, Deserialize)]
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

/// `audio_common_msgs/msg/AudioData`.
#[derive(Debug, Serialize, Deserialize)]
pub struct AudioData<'a> {
    #[serde(with = "serde_bytes", borrow)]
    pub data: &'a [u8],
}

/// `audio_common_msgs/msg/AudioDataStamped`.
#[derive(Debug, Serialize, Deserialize)]
pub struct AudioDataStamped<'a> {
    pub header: Header,
    #[serde(borrow)]
    pub audio: AudioData<'a>,
}

/// `audio_common_msgs/msg/AudioInfo`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct AudioInfo {
    pub channels: u8,
    pub sample_rate: u32,
    pub sample_format: String,
    pub bitrate: u32,
    pub coding_format: String,
}

/// `geometry_msgs/msg/Vector3`.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/msg/Quaternion`.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

/// `geometry_msgs/msg/Transform`.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct Transform {
    pub translation: Vector3,
    pub rotation: Quaternion,
}

/// `geometry_msgs/msg/TransformStamped`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TransformStamped {
    pub header: Header,
    pub child_frame_id: String,
    pub transform: Transform,
}

/// `tf2_msgs/msg/TFMessage`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TfMessage {
    pub transforms: Vec<TransformStamped>,
}

/// Why a message's bytes are not its schema.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    #[error("shorter than the 4-byte CDR encapsulation header")]
    NoHeader,
    #[error("encapsulation {0:#06x} is not plain CDR (0x0000 big or 0x0001 little endian)")]
    Encapsulation(u16),
    #[error("{0}")]
    Cdr(String),
}

/// Decodes one message: the 4-byte encapsulation header (`00 01` little endian, `00 00` big)
/// and the CDR body, whose alignment counts from the byte after the header.
pub fn decode<'a, T: Deserialize<'a>>(bytes: &'a [u8]) -> Result<T, DecodeError> {
    let (header, body) = bytes.split_at_checked(4).ok_or(DecodeError::NoHeader)?;
    let kind = u16::from_be_bytes([header[0], header[1]]);
    let decoded = match kind {
        0x0001 => cdr_encoding::from_bytes::<T, byteorder::LittleEndian>(body),
        0x0000 => cdr_encoding::from_bytes::<T, byteorder::BigEndian>(body),
        other => return Err(DecodeError::Encapsulation(other)),
    };
    decoded
        .map(|(value, _)| value)
        .map_err(|e| DecodeError::Cdr(e.to_string()))
}

/// Encodes one message as rosbag2 writes it: little-endian CDR behind its header.
pub fn encode<T: Serialize>(value: &T) -> Result<Vec<u8>, DecodeError> {
    let body = cdr_encoding::to_vec::<T, byteorder::LittleEndian>(value)
        .map_err(|e| DecodeError::Cdr(e.to_string()))?;
    let mut out = Vec::with_capacity(body.len() + 4);
    out.extend_from_slice(&[0x00, 0x01, 0x00, 0x00]);
    out.extend_from_slice(&body);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_compressed_image_round_trips_with_its_bytes_borrowed() {
        let image = CompressedImage {
            header: Header {
                stamp: Time {
                    sec: 1_700_000_000,
                    nanosec: 5,
                },
                frame_id: "camera_optical_frame".into(),
            },
            format: "jpeg".into(),
            data: &[0xff, 0xd8, 0xff, 1, 2, 3],
        };
        let bytes = encode(&image).unwrap();
        let back: CompressedImage = decode(&bytes).unwrap();
        assert_eq!(back.header, image.header);
        assert_eq!(back.format, "jpeg");
        assert_eq!(back.data, image.data);
    }

    #[test]
    fn a_cut_message_is_an_error_not_a_panic() {
        let info = AudioInfo {
            channels: 2,
            sample_rate: 44_100,
            sample_format: "S16LE".into(),
            bitrate: 0,
            coding_format: "wave".into(),
        };
        let bytes = encode(&info).unwrap();
        for cut in 0..bytes.len() - 1 {
            assert!(decode::<AudioInfo>(&bytes[..cut]).is_err(), "cut at {cut}");
        }
        assert!(matches!(
            decode::<AudioInfo>(&[0, 7, 0, 0]),
            Err(DecodeError::Encapsulation(7))
        ));
    }
}
