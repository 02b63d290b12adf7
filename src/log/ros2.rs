//! ROS 2 CDR message types we read and write, and their `ros2msg` schema
//! texts (with dependencies, as ROS 2 bag recorders write them) so that
//! independent decoders such as mcap-ros2-support can read our files.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    pub fn from_ns(ns: u64) -> Self {
        Time {
            sec: (ns / 1_000_000_000) as i32,
            nanosec: (ns % 1_000_000_000) as u32,
        }
    }
    /// Nanoseconds; negative times (invalid in a drive log) clamp to zero.
    pub fn to_ns(self) -> u64 {
        (self.sec.max(0) as u64) * 1_000_000_000 + self.nanosec as u64
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CompressedImage {
    pub header: Header,
    pub format: String,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct RegionOfInterest {
    pub x_offset: u32,
    pub y_offset: u32,
    pub height: u32,
    pub width: u32,
    pub do_rectify: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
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

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Transform {
    pub translation: Vector3,
    pub rotation: Quaternion,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransformStamped {
    pub header: Header,
    pub child_frame_id: String,
    pub transform: Transform,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TfMessage {
    pub transforms: Vec<TransformStamped>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointField {
    pub name: String,
    pub offset: u32,
    pub datatype: u8,
    pub count: u32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointCloud2 {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub fields: Vec<PointField>,
    pub is_bigendian: bool,
    pub point_step: u32,
    pub row_step: u32,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
    pub is_dense: bool,
}

/// Decode a CDR message (with its 4-byte encapsulation header). Our own
/// reader, not the `cdr` crate's: it checks each length prefix before it
/// reads (`cdr_reader`).
pub fn decode<'de, T: Deserialize<'de>>(bytes: &'de [u8]) -> Result<T, String> {
    super::cdr_reader::decode::<T>(bytes).map_err(|e| e.to_string())
}

/// Encode as little-endian CDR with the encapsulation header.
pub fn encode<T: Serialize>(message: &T) -> Vec<u8> {
    // Infinite size bound: our types have no unbounded recursion; serialization of plain
    // structs into a Vec cannot fail.
    cdr::serialize::<_, _, cdr::CdrLe>(message, cdr::Infinite).unwrap_or_default()
}

const SEPARATOR: &str =
    "================================================================================\n";

fn definition(name: &str) -> &'static str {
    match name {
        "builtin_interfaces/Time" => include_str!("../../schemas/ros2/builtin_interfaces.Time.msg"),
        "std_msgs/Header" => include_str!("../../schemas/ros2/std_msgs.Header.msg"),
        "geometry_msgs/Vector3" => include_str!("../../schemas/ros2/geometry_msgs.Vector3.msg"),
        "geometry_msgs/Quaternion" => {
            include_str!("../../schemas/ros2/geometry_msgs.Quaternion.msg")
        }
        "geometry_msgs/Transform" => include_str!("../../schemas/ros2/geometry_msgs.Transform.msg"),
        "geometry_msgs/TransformStamped" => {
            include_str!("../../schemas/ros2/geometry_msgs.TransformStamped.msg")
        }
        "sensor_msgs/RegionOfInterest" => {
            include_str!("../../schemas/ros2/sensor_msgs.RegionOfInterest.msg")
        }
        "sensor_msgs/PointField" => include_str!("../../schemas/ros2/sensor_msgs.PointField.msg"),
        "sensor_msgs/CompressedImage" => {
            include_str!("../../schemas/ros2/sensor_msgs.CompressedImage.msg")
        }
        "sensor_msgs/Image" => include_str!("../../schemas/ros2/sensor_msgs.Image.msg"),
        "sensor_msgs/CameraInfo" => include_str!("../../schemas/ros2/sensor_msgs.CameraInfo.msg"),
        "sensor_msgs/PointCloud2" => include_str!("../../schemas/ros2/sensor_msgs.PointCloud2.msg"),
        "tf2_msgs/TFMessage" => include_str!("../../schemas/ros2/tf2_msgs.TFMessage.msg"),
        _ => "",
    }
}

/// The ROS 2 message types this crate writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ros2Type {
    CompressedImage,
    Image,
    CameraInfo,
    TfMessage,
    PointCloud2,
}

impl Ros2Type {
    /// Schema name as recorded by rosbag2 (`pkg/msg/Type`).
    pub fn schema_name(self) -> &'static str {
        match self {
            Ros2Type::CompressedImage => "sensor_msgs/msg/CompressedImage",
            Ros2Type::Image => "sensor_msgs/msg/Image",
            Ros2Type::CameraInfo => "sensor_msgs/msg/CameraInfo",
            Ros2Type::TfMessage => "tf2_msgs/msg/TFMessage",
            Ros2Type::PointCloud2 => "sensor_msgs/msg/PointCloud2",
        }
    }

    fn dependencies(self) -> &'static [&'static str] {
        const STAMPED: [&str; 2] = ["std_msgs/Header", "builtin_interfaces/Time"];
        match self {
            Ros2Type::CompressedImage | Ros2Type::Image => &STAMPED,
            Ros2Type::CameraInfo => &[
                "std_msgs/Header",
                "builtin_interfaces/Time",
                "sensor_msgs/RegionOfInterest",
            ],
            Ros2Type::TfMessage => &[
                "geometry_msgs/TransformStamped",
                "std_msgs/Header",
                "builtin_interfaces/Time",
                "geometry_msgs/Transform",
                "geometry_msgs/Vector3",
                "geometry_msgs/Quaternion",
            ],
            Ros2Type::PointCloud2 => &[
                "std_msgs/Header",
                "builtin_interfaces/Time",
                "sensor_msgs/PointField",
            ],
        }
    }

    /// Full `ros2msg` schema text: the type's definition, then each dependency after a
    /// separator line and `MSG: pkg/Type`.
    pub fn schema_text(self) -> String {
        let short = self.schema_name().replace("/msg/", "/");
        let mut text = definition(&short).to_string();
        for dep in self.dependencies() {
            text.push_str(SEPARATOR);
            text.push_str(&format!("MSG: {dep}\n"));
            text.push_str(definition(dep));
        }
        text
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_info_roundtrip() {
        let info = CameraInfo {
            header: Header {
                stamp: Time { sec: 3, nanosec: 7 },
                frame_id: "cam_front".into(),
            },
            height: 96,
            width: 160,
            distortion_model: "plumb_bob".into(),
            d: vec![0.1, 0.0, 0.0, 0.0, 0.0],
            k: [100.0, 0.0, 80.0, 0.0, 100.0, 48.0, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                100.0, 0.0, 80.0, 0.0, 0.0, 100.0, 48.0, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
            binning_x: 0,
            binning_y: 0,
            roi: RegionOfInterest::default(),
        };
        let bytes = encode(&info);
        assert_eq!(&bytes[..2], &[0, 1], "little-endian CDR encapsulation");
        let back: CameraInfo = decode(&bytes).unwrap();
        assert_eq!(back, info);
    }

    #[test]
    fn image_bytes_roundtrip_and_truncation_is_an_error() {
        let image = CompressedImage {
            header: Header {
                stamp: Time::from_ns(1_500_000_001),
                frame_id: "f".into(),
            },
            format: "jpeg".into(),
            data: (0..=255).collect(),
        };
        let bytes = encode(&image);
        let back: CompressedImage = decode(&bytes).unwrap();
        assert_eq!(back, image);
        assert_eq!(back.header.stamp.to_ns(), 1_500_000_001);
        assert!(decode::<CompressedImage>(&bytes[..bytes.len() - 10]).is_err());
    }

    #[test]
    fn schema_text_lists_dependencies() {
        let text = Ros2Type::TfMessage.schema_text();
        assert!(text.starts_with("geometry_msgs/TransformStamped[] transforms\n"));
        assert!(text.contains("MSG: geometry_msgs/Quaternion\nfloat64 x"));
        assert_eq!(text.matches("MSG: ").count(), 6);
    }
}
