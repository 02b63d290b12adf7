//! Decode the message types we understand, in either Foxglove protobuf or
//! ROS 2 CDR, into one neutral form.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use prost::Message as _;

use super::ros2;
use crate::camera::{Distortion, Intrinsics};

/// What kind of message a channel carries, decided from its schema.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChannelKind {
    CompressedImage,
    RawImage,
    Calibration,
    Transforms,
    PointCloud,
    Other,
}

/// Wire encoding of a channel we understand.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WireEncoding {
    Protobuf,
    Cdr,
}

/// Classify a channel from its message encoding and schema name.
pub fn classify(message_encoding: &str, schema_name: &str) -> (ChannelKind, Option<WireEncoding>) {
    let kind_of = |name: &str| match name {
        "foxglove.CompressedImage"
        | "sensor_msgs/msg/CompressedImage"
        | "sensor_msgs/CompressedImage" => ChannelKind::CompressedImage,
        "foxglove.RawImage" | "sensor_msgs/msg/Image" | "sensor_msgs/Image" => {
            ChannelKind::RawImage
        }
        "foxglove.CameraCalibration" | "sensor_msgs/msg/CameraInfo" | "sensor_msgs/CameraInfo" => {
            ChannelKind::Calibration
        }
        "foxglove.FrameTransform"
        | "foxglove.FrameTransforms"
        | "tf2_msgs/msg/TFMessage"
        | "tf2_msgs/TFMessage" => ChannelKind::Transforms,
        "foxglove.PointCloud" | "sensor_msgs/msg/PointCloud2" | "sensor_msgs/PointCloud2" => {
            ChannelKind::PointCloud
        }
        _ => ChannelKind::Other,
    };
    let encoding = match message_encoding {
        "protobuf" => Some(WireEncoding::Protobuf),
        "cdr" => Some(WireEncoding::Cdr),
        _ => None,
    };
    match encoding {
        Some(_) => (kind_of(schema_name), encoding),
        None => (ChannelKind::Other, None),
    }
}

/// An image payload before pixel decoding.
#[derive(Debug, Clone)]
pub struct ImagePayload {
    pub stamp_ns: u64,
    pub frame_id: String,
    pub format: ImageFormat,
    pub data: Vec<u8>,
}

#[derive(Debug, Clone, PartialEq)]
pub enum ImageFormat {
    /// Compressed with the given format string ("jpeg", "png", ...).
    Compressed(String),
    /// Raw pixels: width, height, row step in bytes, encoding, big-endian flag.
    Raw {
        width: u32,
        height: u32,
        step: u32,
        encoding: String,
        big_endian: bool,
    },
}

/// A camera calibration as logged.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    pub stamp_ns: u64,
    pub frame_id: String,
    pub intrinsics: Intrinsics,
}

/// One parent_from_child transform.
#[derive(Debug, Clone, PartialEq)]
pub struct StampedTransform {
    pub stamp_ns: u64,
    pub parent: String,
    pub child: String,
    pub parent_from_child: Isometry3<f64>,
}

/// A point cloud's point count and frame (points are read on demand by eval).
#[derive(Debug, Clone, PartialEq)]
pub struct PointCloudInfo {
    pub stamp_ns: u64,
    pub frame_id: String,
    pub points: Vec<[f32; 3]>,
}

pub fn decode_image(
    kind: ChannelKind,
    enc: WireEncoding,
    bytes: &[u8],
) -> Result<ImagePayload, String> {
    match (kind, enc) {
        (ChannelKind::CompressedImage, WireEncoding::Protobuf) => {
            let m =
                foxglove::messages::CompressedImage::decode(bytes).map_err(|e| e.to_string())?;
            Ok(ImagePayload {
                stamp_ns: m.timestamp.map(|t| t.total_nanos()).unwrap_or(0),
                frame_id: m.frame_id,
                format: ImageFormat::Compressed(m.format),
                data: m.data.to_vec(),
            })
        }
        (ChannelKind::CompressedImage, WireEncoding::Cdr) => {
            let m: ros2::CompressedImage = ros2::decode(bytes)?;
            Ok(ImagePayload {
                stamp_ns: m.header.stamp.to_ns(),
                frame_id: m.header.frame_id,
                format: ImageFormat::Compressed(m.format),
                data: m.data,
            })
        }
        (ChannelKind::RawImage, WireEncoding::Protobuf) => {
            let m = foxglove::messages::RawImage::decode(bytes).map_err(|e| e.to_string())?;
            Ok(ImagePayload {
                stamp_ns: m.timestamp.map(|t| t.total_nanos()).unwrap_or(0),
                frame_id: m.frame_id,
                format: ImageFormat::Raw {
                    width: m.width,
                    height: m.height,
                    step: m.step,
                    encoding: m.encoding,
                    big_endian: false,
                },
                data: m.data.to_vec(),
            })
        }
        (ChannelKind::RawImage, WireEncoding::Cdr) => {
            let m: ros2::Image = ros2::decode(bytes)?;
            Ok(ImagePayload {
                stamp_ns: m.header.stamp.to_ns(),
                frame_id: m.header.frame_id,
                format: ImageFormat::Raw {
                    width: m.width,
                    height: m.height,
                    step: m.step,
                    encoding: m.encoding,
                    big_endian: m.is_bigendian != 0,
                },
                data: m.data,
            })
        }
        _ => Err(format!("not an image channel ({kind:?})")),
    }
}

fn intrinsics_from(
    width: u32,
    height: u32,
    k: &[f64],
    model: &str,
    d: &[f64],
) -> Result<Intrinsics, String> {
    if k.len() != 9 {
        return Err(format!("K has {} values, expected 9", k.len()));
    }
    let (fx, fy, cx, cy) = (k[0], k[4], k[2], k[5]);
    if !(fx.is_finite() && fy.is_finite() && fx > 0.0 && fy > 0.0) {
        return Err(format!("focal lengths fx={fx}, fy={fy} are not positive"));
    }
    if !(cx.is_finite() && cy.is_finite()) {
        return Err(format!("principal point cx={cx}, cy={cy} is not finite"));
    }
    if width == 0 || height == 0 {
        return Err(format!("image size {width}x{height} is empty"));
    }
    Ok(Intrinsics {
        width,
        height,
        fx,
        fy,
        cx,
        cy,
        distortion: Distortion::from_model(model, d),
    })
}

pub fn decode_calibration(enc: WireEncoding, bytes: &[u8]) -> Result<Calibration, String> {
    match enc {
        WireEncoding::Protobuf => {
            let m =
                foxglove::messages::CameraCalibration::decode(bytes).map_err(|e| e.to_string())?;
            Ok(Calibration {
                stamp_ns: m.timestamp.map(|t| t.total_nanos()).unwrap_or(0),
                intrinsics: intrinsics_from(m.width, m.height, &m.k, &m.distortion_model, &m.d)?,
                frame_id: m.frame_id,
            })
        }
        WireEncoding::Cdr => {
            let m: ros2::CameraInfo = ros2::decode(bytes)?;
            Ok(Calibration {
                stamp_ns: m.header.stamp.to_ns(),
                intrinsics: intrinsics_from(m.width, m.height, &m.k, &m.distortion_model, &m.d)?,
                frame_id: m.header.frame_id,
            })
        }
    }
}

fn isometry(t: [f64; 3], q: [f64; 4]) -> Result<Isometry3<f64>, String> {
    let [x, y, z, w] = q;
    let norm = (x * x + y * y + z * z + w * w).sqrt();
    if !(norm.is_finite() && norm > 1e-9 && t.iter().all(|v| v.is_finite())) {
        return Err(format!(
            "invalid transform (translation {t:?}, rotation {q:?})"
        ));
    }
    let rotation = UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z));
    Ok(Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        rotation,
    ))
}

fn from_foxglove(t: foxglove::messages::FrameTransform) -> Result<StampedTransform, String> {
    let tr = t.translation.unwrap_or_default();
    // A missing rotation in protobuf means the default message: identity is what Foxglove assumes.
    let q = t
        .rotation
        .map(|q| [q.x, q.y, q.z, q.w])
        .unwrap_or([0.0, 0.0, 0.0, 1.0]);
    Ok(StampedTransform {
        stamp_ns: t.timestamp.map(|s| s.total_nanos()).unwrap_or(0),
        parent_from_child: isometry([tr.x, tr.y, tr.z], q)?,
        parent: t.parent_frame_id,
        child: t.child_frame_id,
    })
}

/// The transforms of a message, and a reason for each one left out: one bad
/// transform (say a zero quaternion on a lidar mount) must not take the
/// camera mounts of the same `/tf_static` message with it.
pub fn decode_transforms(
    schema_name: &str,
    enc: WireEncoding,
    bytes: &[u8],
) -> Result<(Vec<StampedTransform>, Vec<String>), String> {
    let mut rejected = Vec::new();
    let mut keep = |parent: &str, child: &str, t: Result<StampedTransform, String>| match t {
        Ok(t) => Some(t),
        Err(why) => {
            rejected.push(format!("transform {parent} -> {child} left out: {why}"));
            None
        }
    };
    let transforms = match enc {
        WireEncoding::Protobuf if schema_name == "foxglove.FrameTransform" => {
            let m = foxglove::messages::FrameTransform::decode(bytes).map_err(|e| e.to_string())?;
            vec![from_foxglove(m)?]
        }
        WireEncoding::Protobuf => {
            let m =
                foxglove::messages::FrameTransforms::decode(bytes).map_err(|e| e.to_string())?;
            m.transforms
                .into_iter()
                .filter_map(|t| {
                    let (parent, child) = (t.parent_frame_id.clone(), t.child_frame_id.clone());
                    keep(&parent, &child, from_foxglove(t))
                })
                .collect()
        }
        WireEncoding::Cdr => {
            let m: ros2::TfMessage = ros2::decode(bytes)?;
            m.transforms
                .into_iter()
                .filter_map(|t| {
                    let (tr, q) = (t.transform.translation, t.transform.rotation);
                    let pose = isometry([tr.x, tr.y, tr.z], [q.x, q.y, q.z, q.w]);
                    let (parent, child) = (t.header.frame_id, t.child_frame_id);
                    let decoded = pose.map(|parent_from_child| StampedTransform {
                        stamp_ns: t.header.stamp.to_ns(),
                        parent_from_child,
                        parent: parent.clone(),
                        child: child.clone(),
                    });
                    keep(&parent, &child, decoded)
                })
                .collect()
        }
    };
    Ok((transforms, rejected))
}

/// Read x, y, z as float32 from a packed point layout.
fn unpack_xyz(
    data: &[u8],
    stride: usize,
    offsets: [usize; 3],
    big_endian: bool,
) -> Result<Vec<[f32; 3]>, String> {
    if stride == 0 {
        return Err("point stride is 0".into());
    }
    if offsets.iter().any(|o| o + 4 > stride) {
        return Err(format!(
            "x/y/z offsets {offsets:?} do not fit the point stride {stride}"
        ));
    }
    let read = |b: &[u8]| {
        let raw = [b[0], b[1], b[2], b[3]];
        if big_endian {
            f32::from_be_bytes(raw)
        } else {
            f32::from_le_bytes(raw)
        }
    };
    Ok(data
        .chunks_exact(stride)
        .map(|p| {
            [
                read(&p[offsets[0]..]),
                read(&p[offsets[1]..]),
                read(&p[offsets[2]..]),
            ]
        })
        .collect())
}

pub fn decode_point_cloud(enc: WireEncoding, bytes: &[u8]) -> Result<PointCloudInfo, String> {
    match enc {
        WireEncoding::Protobuf => {
            let m = foxglove::messages::PointCloud::decode(bytes).map_err(|e| e.to_string())?;
            let offset = |name: &str| {
                m.fields
                    .iter()
                    .find(|f| {
                        f.name == name
                            && f.r#type
                                == foxglove::messages::packed_element_field::NumericType::Float32
                                    as i32
                    })
                    .map(|f| f.offset as usize)
                    .ok_or_else(|| format!("point cloud has no float32 field '{name}'"))
            };
            let offsets = [offset("x")?, offset("y")?, offset("z")?];
            let points = unpack_xyz(&m.data, m.point_stride as usize, offsets, false)?;
            Ok(PointCloudInfo {
                stamp_ns: m.timestamp.map(|t| t.total_nanos()).unwrap_or(0),
                frame_id: m.frame_id,
                points,
            })
        }
        WireEncoding::Cdr => {
            let m: ros2::PointCloud2 = ros2::decode(bytes)?;
            let offset = |name: &str| {
                m.fields
                    .iter()
                    .find(|f| f.name == name && f.datatype == 7)
                    .map(|f| f.offset as usize)
                    .ok_or_else(|| format!("point cloud has no float32 field '{name}'"))
            };
            let offsets = [offset("x")?, offset("y")?, offset("z")?];
            let points = unpack_xyz(&m.data, m.point_step as usize, offsets, m.is_bigendian)?;
            Ok(PointCloudInfo {
                stamp_ns: m.header.stamp.to_ns(),
                frame_id: m.header.frame_id,
                points,
            })
        }
    }
}

/// The stamp and frame_id fields of the Foxglove image messages (tags as in their schemas);
/// prost skips the pixel bytes instead of copying them.
#[derive(Clone, PartialEq, prost::Message)]
struct CompressedImageHeader {
    #[prost(message, optional, tag = "1")]
    timestamp: Option<foxglove::messages::Timestamp>,
    #[prost(string, tag = "4")]
    frame_id: String,
}

#[derive(Clone, PartialEq, prost::Message)]
struct RawImageHeader {
    #[prost(message, optional, tag = "1")]
    timestamp: Option<foxglove::messages::Timestamp>,
    #[prost(string, tag = "7")]
    frame_id: String,
}

#[derive(serde::Deserialize)]
struct CdrHeaderOnly {
    header: ros2::Header,
}

/// Stamp (ns, 0 when absent) and frame_id of an image message, without copying its pixels.
pub fn decode_image_header(
    kind: ChannelKind,
    enc: WireEncoding,
    bytes: &[u8],
) -> Result<(u64, String), String> {
    match (kind, enc) {
        (ChannelKind::CompressedImage, WireEncoding::Protobuf) => {
            let m = CompressedImageHeader::decode(bytes).map_err(|e| e.to_string())?;
            Ok((
                m.timestamp.map(|t| t.total_nanos()).unwrap_or(0),
                m.frame_id,
            ))
        }
        (ChannelKind::RawImage, WireEncoding::Protobuf) => {
            let m = RawImageHeader::decode(bytes).map_err(|e| e.to_string())?;
            Ok((
                m.timestamp.map(|t| t.total_nanos()).unwrap_or(0),
                m.frame_id,
            ))
        }
        (ChannelKind::CompressedImage | ChannelKind::RawImage, WireEncoding::Cdr) => {
            let m: CdrHeaderOnly = ros2::decode(bytes)?;
            Ok((m.header.stamp.to_ns(), m.header.frame_id))
        }
        _ => Err(format!("not an image channel ({kind:?})")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_bad_transform_leaves_the_others_of_its_message() {
        let fg_transform = |child: &str, w: f64| foxglove::messages::FrameTransform {
            timestamp: None,
            parent_frame_id: "base_link".into(),
            child_frame_id: child.into(),
            translation: Some(foxglove::messages::Vector3 {
                x: 1.0,
                y: 0.0,
                z: 2.0,
            }),
            rotation: Some(foxglove::messages::Quaternion {
                x: 0.0,
                y: 0.0,
                z: 0.0,
                w,
            }),
        };
        let protobuf = foxglove::messages::FrameTransforms {
            transforms: vec![
                fg_transform("cam_front", 1.0),
                fg_transform("lidar_top", 0.0),
            ],
        }
        .encode_to_vec();
        let ros_transform = |child: &str, w: f64| ros2::TransformStamped {
            header: ros2::Header {
                stamp: ros2::Time { sec: 1, nanosec: 0 },
                frame_id: "base_link".into(),
            },
            child_frame_id: child.into(),
            transform: ros2::Transform {
                translation: ros2::Vector3 {
                    x: 1.0,
                    y: 0.0,
                    z: 2.0,
                },
                rotation: ros2::Quaternion {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    w,
                },
            },
        };
        let cdr = ros2::encode(&ros2::TfMessage {
            transforms: vec![
                ros_transform("cam_front", 1.0),
                ros_transform("lidar_top", 0.0),
            ],
        });
        for (encoding, bytes) in [(WireEncoding::Protobuf, protobuf), (WireEncoding::Cdr, cdr)] {
            let (kept, rejected) =
                decode_transforms("foxglove.FrameTransforms", encoding, &bytes).unwrap();
            assert_eq!(kept.len(), 1, "{encoding:?}");
            assert_eq!(kept[0].child, "cam_front");
            assert_eq!(rejected.len(), 1, "{encoding:?}");
            assert!(rejected[0].contains("lidar_top"), "{rejected:?}");
        }
    }

    #[test]
    fn intrinsics_need_finite_values() {
        let k = |cx: f64| [500.0, 0.0, cx, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0];
        assert!(intrinsics_from(640, 480, &k(320.0), "", &[]).is_ok());
        for cx in [f64::NAN, f64::INFINITY] {
            let err = intrinsics_from(640, 480, &k(cx), "", &[]).unwrap_err();
            assert!(err.contains("principal point"), "{err}");
        }
    }

    #[test]
    fn header_only_decode_matches_full_decode() {
        let image = foxglove::messages::CompressedImage {
            timestamp: Some(foxglove::messages::Timestamp::new(12, 34)),
            frame_id: "cam_front".into(),
            data: vec![1u8; 1000].into(),
            format: "jpeg".into(),
        };
        let bytes = image.encode_to_vec();
        let (stamp, frame_id) =
            decode_image_header(ChannelKind::CompressedImage, WireEncoding::Protobuf, &bytes)
                .unwrap();
        assert_eq!((stamp, frame_id.as_str()), (12_000_000_034, "cam_front"));
        let cdr = ros2::encode(&ros2::CompressedImage {
            header: ros2::Header {
                stamp: ros2::Time { sec: 5, nanosec: 6 },
                frame_id: "f".into(),
            },
            format: "jpeg".into(),
            data: vec![0; 50],
        });
        let (stamp, frame_id) =
            decode_image_header(ChannelKind::CompressedImage, WireEncoding::Cdr, &cdr).unwrap();
        assert_eq!((stamp, frame_id.as_str()), (5_000_000_006, "f"));
    }
}
