//! Write typed messages into an MCAP file in either Foxglove protobuf or
//! ROS 2 CDR, the two encodings the demux reads. Used by `synth` and `out`.

use std::collections::BTreeMap;
use std::io::{Seek, Write};

use foxglove::messages as fg;
use foxglove::Encode;
use nalgebra::Isometry3;
use prost::Message as _;

use super::messages::WireEncoding;
use super::ros2::{self, Ros2Type};
use crate::camera::Intrinsics;

/// Message types we write.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum MessageType {
    CompressedImage,
    Calibration,
    Transforms,
    PointCloud,
}

/// Name and bytes of a Foxglove message type's protobuf schema.
pub fn foxglove_schema<T: Encode>() -> (String, Vec<u8>) {
    match T::get_schema() {
        Some(schema) => (schema.name, schema.data.to_vec()),
        None => (String::new(), Vec::new()),
    }
}

/// A Foxglove timestamp from nanoseconds since the epoch.
pub fn timestamp(ns: u64) -> Option<fg::Timestamp> {
    Some(fg::Timestamp::new(
        (ns / 1_000_000_000) as u32,
        (ns % 1_000_000_000) as u32,
    ))
}

fn ros_header(stamp_ns: u64, frame_id: &str) -> ros2::Header {
    ros2::Header {
        stamp: ros2::Time::from_ns(stamp_ns),
        frame_id: frame_id.to_string(),
    }
}

/// A transform to write: parent_from_child at a time.
#[derive(Debug, Clone)]
pub struct TransformRecord<'a> {
    pub stamp_ns: u64,
    pub parent: &'a str,
    pub child: &'a str,
    pub parent_from_child: Isometry3<f64>,
}

/// Typed writer over an `mcap::Writer`.
pub struct TypedWriter<W: Write + Seek> {
    pub mcap: mcap::Writer<W>,
    pub encoding: WireEncoding,
    schemas: BTreeMap<MessageType, u16>,
    sequence: u32,
}

impl<W: Write + Seek> TypedWriter<W> {
    pub fn new(writer: W, encoding: WireEncoding) -> mcap::McapResult<Self> {
        let profile = match encoding {
            WireEncoding::Protobuf => "",
            WireEncoding::Cdr => "ros2",
        };
        let mcap = mcap::WriteOptions::new()
            .profile(profile)
            .library(concat!("rig3r ", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            .create(writer)?;
        Ok(TypedWriter {
            mcap,
            encoding,
            schemas: BTreeMap::new(),
            sequence: 0,
        })
    }

    /// Register a channel for a message type on a topic.
    pub fn channel(&mut self, topic: &str, message_type: MessageType) -> mcap::McapResult<u16> {
        let schema_id = match self.schemas.get(&message_type) {
            Some(id) => *id,
            None => {
                let (name, encoding, data) = match self.encoding {
                    WireEncoding::Protobuf => {
                        let (name, data) = match message_type {
                            MessageType::CompressedImage => {
                                foxglove_schema::<fg::CompressedImage>()
                            }
                            MessageType::Calibration => foxglove_schema::<fg::CameraCalibration>(),
                            MessageType::Transforms => foxglove_schema::<fg::FrameTransforms>(),
                            MessageType::PointCloud => foxglove_schema::<fg::PointCloud>(),
                        };
                        (name, "protobuf", data)
                    }
                    WireEncoding::Cdr => {
                        let ros_type = match message_type {
                            MessageType::CompressedImage => Ros2Type::CompressedImage,
                            MessageType::Calibration => Ros2Type::CameraInfo,
                            MessageType::Transforms => Ros2Type::TfMessage,
                            MessageType::PointCloud => Ros2Type::PointCloud2,
                        };
                        (
                            ros_type.schema_name().to_string(),
                            "ros2msg",
                            ros_type.schema_text().into_bytes(),
                        )
                    }
                };
                let id = self.mcap.add_schema(&name, encoding, &data)?;
                self.schemas.insert(message_type, id);
                id
            }
        };
        let message_encoding = match self.encoding {
            WireEncoding::Protobuf => "protobuf",
            WireEncoding::Cdr => "cdr",
        };
        self.mcap
            .add_channel(schema_id, topic, message_encoding, &BTreeMap::new())
    }

    /// Write already-encoded bytes on a channel, with this writer's running sequence number.
    pub fn write(
        &mut self,
        channel_id: u16,
        log_time_ns: u64,
        data: &[u8],
    ) -> mcap::McapResult<()> {
        self.sequence = self.sequence.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: self.sequence,
            log_time: log_time_ns,
            publish_time: log_time_ns,
        };
        self.mcap.write_to_known_channel(&header, data)
    }

    pub fn compressed_image(
        &mut self,
        channel_id: u16,
        stamp_ns: u64,
        frame_id: &str,
        format: &str,
        data: &[u8],
    ) -> mcap::McapResult<()> {
        let bytes = match self.encoding {
            WireEncoding::Protobuf => fg::CompressedImage {
                timestamp: timestamp(stamp_ns),
                frame_id: frame_id.to_string(),
                data: data.to_vec().into(),
                format: format.to_string(),
            }
            .encode_to_vec(),
            WireEncoding::Cdr => ros2::encode(&ros2::CompressedImage {
                header: ros_header(stamp_ns, frame_id),
                format: format.to_string(),
                data: data.to_vec(),
            }),
        };
        self.write(channel_id, stamp_ns, &bytes)
    }

    pub fn calibration(
        &mut self,
        channel_id: u16,
        stamp_ns: u64,
        frame_id: &str,
        intrinsics: &Intrinsics,
    ) -> mcap::McapResult<()> {
        let (model, d) = intrinsics.distortion.to_model();
        let k = intrinsics.k_row_major();
        let r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        let p = [
            k[0], 0.0, k[2], 0.0, 0.0, k[4], k[5], 0.0, 0.0, 0.0, 1.0, 0.0,
        ];
        let bytes = match self.encoding {
            WireEncoding::Protobuf => fg::CameraCalibration {
                timestamp: timestamp(stamp_ns),
                frame_id: frame_id.to_string(),
                width: intrinsics.width,
                height: intrinsics.height,
                distortion_model: model,
                d,
                k: k.to_vec(),
                r: r.to_vec(),
                p: p.to_vec(),
            }
            .encode_to_vec(),
            WireEncoding::Cdr => ros2::encode(&ros2::CameraInfo {
                header: ros_header(stamp_ns, frame_id),
                height: intrinsics.height,
                width: intrinsics.width,
                distortion_model: model,
                d,
                k,
                r,
                p,
                binning_x: 0,
                binning_y: 0,
                roi: ros2::RegionOfInterest::default(),
            }),
        };
        self.write(channel_id, stamp_ns, &bytes)
    }

    pub fn transforms(
        &mut self,
        channel_id: u16,
        log_time_ns: u64,
        list: &[TransformRecord],
    ) -> mcap::McapResult<()> {
        let bytes = match self.encoding {
            WireEncoding::Protobuf => fg::FrameTransforms {
                transforms: list
                    .iter()
                    .map(|t| {
                        let (tr, q) = (
                            t.parent_from_child.translation.vector,
                            t.parent_from_child.rotation,
                        );
                        fg::FrameTransform {
                            timestamp: timestamp(t.stamp_ns),
                            parent_frame_id: t.parent.to_string(),
                            child_frame_id: t.child.to_string(),
                            translation: Some(fg::Vector3 {
                                x: tr.x,
                                y: tr.y,
                                z: tr.z,
                            }),
                            rotation: Some(fg::Quaternion {
                                x: q.i,
                                y: q.j,
                                z: q.k,
                                w: q.w,
                            }),
                        }
                    })
                    .collect(),
            }
            .encode_to_vec(),
            WireEncoding::Cdr => ros2::encode(&ros2::TfMessage {
                transforms: list
                    .iter()
                    .map(|t| {
                        let (tr, q) = (
                            t.parent_from_child.translation.vector,
                            t.parent_from_child.rotation,
                        );
                        ros2::TransformStamped {
                            header: ros_header(t.stamp_ns, t.parent),
                            child_frame_id: t.child.to_string(),
                            transform: ros2::Transform {
                                translation: ros2::Vector3 {
                                    x: tr.x,
                                    y: tr.y,
                                    z: tr.z,
                                },
                                rotation: ros2::Quaternion {
                                    x: q.i,
                                    y: q.j,
                                    z: q.k,
                                    w: q.w,
                                },
                            },
                        }
                    })
                    .collect(),
            }),
        };
        self.write(channel_id, log_time_ns, &bytes)
    }

    /// A point cloud of x, y, z float32 in `frame_id`.
    pub fn point_cloud(
        &mut self,
        channel_id: u16,
        stamp_ns: u64,
        frame_id: &str,
        points: &[[f32; 3]],
    ) -> mcap::McapResult<()> {
        let mut data = Vec::with_capacity(points.len() * 12);
        for p in points {
            for v in p {
                data.extend_from_slice(&v.to_le_bytes());
            }
        }
        let bytes = match self.encoding {
            WireEncoding::Protobuf => {
                let float32 = fg::packed_element_field::NumericType::Float32 as i32;
                let field = |name: &str, offset| fg::PackedElementField {
                    name: name.into(),
                    offset,
                    r#type: float32,
                };
                fg::PointCloud {
                    timestamp: timestamp(stamp_ns),
                    frame_id: frame_id.to_string(),
                    pose: Some(fg::Pose {
                        position: Some(fg::Vector3 {
                            x: 0.0,
                            y: 0.0,
                            z: 0.0,
                        }),
                        orientation: Some(fg::Quaternion {
                            x: 0.0,
                            y: 0.0,
                            z: 0.0,
                            w: 1.0,
                        }),
                    }),
                    point_stride: 12,
                    fields: vec![field("x", 0), field("y", 4), field("z", 8)],
                    data: data.into(),
                }
                .encode_to_vec()
            }
            WireEncoding::Cdr => {
                let field = |name: &str, offset| ros2::PointField {
                    name: name.into(),
                    offset,
                    datatype: 7,
                    count: 1,
                };
                ros2::encode(&ros2::PointCloud2 {
                    header: ros_header(stamp_ns, frame_id),
                    height: 1,
                    width: points.len() as u32,
                    fields: vec![field("x", 0), field("y", 4), field("z", 8)],
                    is_bigendian: false,
                    point_step: 12,
                    row_step: 12 * points.len() as u32,
                    data,
                    is_dense: true,
                })
            }
        };
        self.write(channel_id, stamp_ns, &bytes)
    }

    /// Write the summary and hand back the underlying writer.
    pub fn finish(mut self) -> mcap::McapResult<W> {
        self.mcap.finish()?;
        Ok(self.mcap.into_inner())
    }
}
