//! Encoding of the result messages that `TypedWriter` has no method for: the
//! coloured point cloud with confidence, and the trajectory.

use foxglove::messages as fg;
use nalgebra::Isometry3;
use prost::Message as _;

use super::{OutputFrame, RigPose};
use crate::log::write::timestamp;

/// Byte layout of one point: x, y, z float32, red, green, blue, alpha uint8,
/// confidence float32. Colours are separate uint8 fields because Rerun maps
/// only those to colours (a packed `rgb` field gets none).
pub const POINT_STRIDE: u32 = 20;

pub fn is_finite(pose: &Isometry3<f64>) -> bool {
    pose.translation.vector.iter().all(|v| v.is_finite())
        && pose.rotation.coords.iter().all(|v| v.is_finite())
}

pub fn pose(iso: &Isometry3<f64>) -> fg::Pose {
    let (t, q) = (iso.translation.vector, iso.rotation);
    fg::Pose {
        position: Some(fg::Vector3 {
            x: t.x,
            y: t.y,
            z: t.z,
        }),
        orientation: Some(fg::Quaternion {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        }),
    }
}

/// The PointCloud bytes of a frame's points with confidence >= threshold and
/// finite values, and how many points were kept. Lengths are checked by the caller.
pub fn point_cloud(frame: &OutputFrame, frame_id: &str, threshold: f32) -> (Vec<u8>, usize) {
    let mut data = Vec::with_capacity(frame.points_cam.len() * POINT_STRIDE as usize);
    let mut kept = 0;
    for ((p, c), &conf) in frame
        .points_cam
        .iter()
        .zip(&frame.colors)
        .zip(&frame.confidence)
    {
        // `>=` on a NaN confidence is false, so NaN confidences are dropped too.
        if !(conf >= threshold && p.iter().all(|v| v.is_finite())) {
            continue;
        }
        for v in p {
            data.extend_from_slice(&v.to_le_bytes());
        }
        data.extend_from_slice(&[c[0], c[1], c[2], 255]);
        data.extend_from_slice(&conf.to_le_bytes());
        kept += 1;
    }
    let field = |name: &str, offset, numeric: fg::packed_element_field::NumericType| {
        fg::PackedElementField {
            name: name.into(),
            offset,
            r#type: numeric as i32,
        }
    };
    use fg::packed_element_field::NumericType::{Float32, Uint8};
    let message = fg::PointCloud {
        timestamp: timestamp(frame.timestamp_ns),
        frame_id: frame_id.to_string(),
        pose: Some(pose(&Isometry3::identity())),
        point_stride: POINT_STRIDE,
        fields: vec![
            field("x", 0, Float32),
            field("y", 4, Float32),
            field("z", 8, Float32),
            field("red", 12, Uint8),
            field("green", 13, Uint8),
            field("blue", 14, Uint8),
            field("alpha", 15, Uint8),
            field("confidence", 16, Float32),
        ],
        data: data.into(),
    };
    (message.encode_to_vec(), kept)
}

/// The trajectory so far, thinned so that it never holds more than `max`
/// poses: it keeps every `stride`-th pose (stride doubling whenever the list
/// would overflow) plus the latest one. Kept poses never change between
/// messages, so the drawn trajectory does not flicker, and a message is
/// written only when a kept pose is added, so the number of messages grows
/// with the logarithm of the length once thinning starts.
#[derive(Debug)]
pub struct Trajectory {
    max: usize,
    /// (index of arrival, pose); indices are multiples of `stride`.
    kept: Vec<(u64, RigPose)>,
    stride: u64,
    count: u64,
    latest: Option<(u64, RigPose)>,
    /// Poses arrived since the last message.
    pending: bool,
}

impl Trajectory {
    pub fn new(max: usize) -> Self {
        Trajectory {
            max: max.max(2),
            kept: Vec::new(),
            stride: 1,
            count: 0,
            latest: None,
            pending: false,
        }
    }

    /// Add a pose; true when a message should be written now.
    pub fn push(&mut self, pose: RigPose) -> bool {
        let index = self.count;
        self.count += 1;
        self.latest = Some((index, pose));
        self.pending = true;
        if !index.is_multiple_of(self.stride) {
            return false;
        }
        self.kept.push((index, pose));
        if self.kept.len() > self.max {
            let stride = self.stride * 2;
            self.kept.retain(|(i, _)| i.is_multiple_of(stride));
            self.stride = stride;
        }
        true
    }

    pub fn pending(&self) -> bool {
        self.pending
    }

    pub fn mark_written(&mut self) {
        self.pending = false;
    }

    /// The poses of the next message: the kept ones, then the latest.
    pub fn poses(&self) -> Vec<RigPose> {
        let mut poses: Vec<RigPose> = self.kept.iter().map(|(_, p)| *p).collect();
        if let Some((index, latest)) = self.latest {
            if self.kept.last().map(|(i, _)| *i) != Some(index) {
                poses.push(latest);
            }
        }
        poses
    }

    /// (log time, PosesInFrame bytes) of the next message; None before any pose.
    pub fn encode(&self, frame_id: &str) -> Option<(u64, Vec<u8>)> {
        let (_, latest) = self.latest?;
        let message = fg::PosesInFrame {
            timestamp: timestamp(latest.timestamp_ns),
            frame_id: frame_id.to_string(),
            poses: self
                .poses()
                .iter()
                .map(|p| pose(&p.world_from_rig))
                .collect(),
        };
        Some((latest.timestamp_ns, message.encode_to_vec()))
    }
}
