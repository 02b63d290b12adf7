//! A rig calibration from rig discovery, for a second pass over a log that
//! has none: the first pass (no metadata) discovers the cameras and their
//! mountings from the predicted rig raymaps; the second gives the model
//! each frame's channel as camera id, its timestamp as time, and the
//! discovered mounting of its channel as the rig raymap, and places each
//! timestep's cameras as one rigid rig, as with a calibrated log.
//!
//! Discovery never sees channels; the second pass does. Each channel takes
//! the discovered camera most of its frames were assigned to, one to one.

use std::collections::BTreeMap;

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use serde::Serialize;

use crate::camera::Intrinsics;
use crate::discovery::DiscoveredRig;
use crate::log::CameraStream;
use crate::pipeline::RigCalibration;

/// Frame every discovered mounting is given in (camera 0 of the discovery).
pub const DISCOVERED_RIG_FRAME: &str = "rig3r_discovered_rig";

/// Horizontal field of view (degrees) assumed for a channel without
/// intrinsics in the log whose discovered camera has no focal length either.
const ASSUMED_HFOV_DEG: f64 = 60.0;

/// Centred pinhole intrinsics from a focal length over image width, or the
/// assumed field of view without one.
fn assumed_intrinsics(stream: &CameraStream, focal_per_width: Option<f64>) -> Intrinsics {
    let width = f64::from(stream.width);
    let focal = focal_per_width
        .filter(|f| f.is_finite() && *f > 0.0)
        .map(|f| f * width)
        .unwrap_or_else(|| 0.5 * width / (0.5 * ASSUMED_HFOV_DEG.to_radians()).tan());
    Intrinsics::centered(stream.width, stream.height, focal, focal)
}

/// Where a channel's mounting came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum MountingSource {
    /// The discovered camera most of its frames were assigned to.
    Discovered,
    /// The mean of its own frames' rig raymaps (no discovered camera was left for it).
    ChannelEstimate,
}

/// One channel's calibration as discovered.
#[derive(Debug, Clone, Serialize)]
pub struct ChannelCalibration {
    pub channel: String,
    pub source: MountingSource,
    /// The discovered camera it was matched to, and the share (percent) of
    /// the channel's assigned frames that went to it.
    pub discovered_camera: Option<usize>,
    pub share_percent: f64,
    /// Mounting in the discovered rig frame (`DiscoveredRig::units`).
    #[serde(skip)]
    pub rig_from_cam: Isometry3<f64>,
    /// The log's intrinsics where it has them, else from the discovered focal length.
    #[serde(skip)]
    pub intrinsics: Intrinsics,
    pub intrinsics_from_log: bool,
}

/// The calibration a second pass runs with.
#[derive(Debug, Clone, Serialize)]
pub struct SelfCalibration {
    pub channels: Vec<ChannelCalibration>,
    /// Whether the mountings are in metres ("rig units" otherwise: the mean
    /// distance of the other cameras from camera 0 is 1).
    pub metric: bool,
    pub units: String,
}

impl SelfCalibration {
    /// Match every channel of `cameras` to a discovered camera (greedy on
    /// frame counts, one to one). A channel left without a discovered camera
    /// of its own (discovery merged it into another) takes its mounting from
    /// `estimate`, the run's per-channel rig raymap means, moved into the
    /// discovered frame through the reference channel and scaled to its
    /// units. Fails, in words, when that cannot be done either.
    pub fn from_discovery(
        rig: &DiscoveredRig,
        estimate: &RigCalibration,
        cameras: &[CameraStream],
    ) -> Result<SelfCalibration, String> {
        let channel_index: BTreeMap<&str, usize> = cameras
            .iter()
            .enumerate()
            .map(|(i, c)| (c.name.as_str(), i))
            .collect();
        // (channel, discovered camera) → frames.
        let mut counts: BTreeMap<(usize, usize), usize> = BTreeMap::new();
        let mut assigned = vec![0usize; cameras.len()];
        for frame in &rig.frames {
            let (Some(&channel), Some(camera)) =
                (channel_index.get(frame.log_camera.as_str()), frame.camera)
            else {
                continue;
            };
            *counts.entry((channel, camera)).or_default() += 1;
            assigned[channel] += 1;
        }
        let mut pairs: Vec<((usize, usize), usize)> = counts.into_iter().collect();
        // Most frames first; ties by channel then camera, so the result is deterministic.
        pairs.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
        let mut camera_of: Vec<Option<(usize, usize)>> = vec![None; cameras.len()];
        let mut taken = vec![false; rig.cameras.len()];
        for ((channel, camera), frames) in pairs {
            if camera_of[channel].is_some() || taken.get(camera).copied().unwrap_or(true) {
                continue;
            }
            camera_of[channel] = Some((camera, frames));
            taken[camera] = true;
        }
        let estimated = estimated_mountings(estimate, cameras);
        let fallback = camera_of
            .iter()
            .any(Option::is_none)
            .then(|| estimate_in_discovered_frame(rig, &camera_of, &estimated, estimate, cameras))
            .transpose()?;
        let mut channels = Vec::with_capacity(cameras.len());
        for (channel, stream) in cameras.iter().enumerate() {
            let (rig_from_cam, source, discovered_camera, share_percent, focal_per_width) =
                match camera_of[channel] {
                    Some((camera, frames)) => {
                        let discovered = &rig.cameras[camera];
                        (
                            discovered.rig_from_cam(),
                            MountingSource::Discovered,
                            Some(camera),
                            100.0 * frames as f64 / assigned[channel].max(1) as f64,
                            discovered.focal_per_width,
                        )
                    }
                    None => {
                        let mounting = fallback
                            .as_ref()
                            .and_then(|f| f[channel])
                            .ok_or_else(|| {
                                format!(
                                    "rig discovery found {} camera(s) for {} channels and none is left for channel {}, which has no rig raymap estimate either",
                                    rig.cameras.len(),
                                    cameras.len(),
                                    stream.name
                                )
                            })?;
                        let focal = estimate
                            .cameras
                            .get(channel)
                            .and_then(|c| c.fx)
                            .map(|fx| fx / f64::from(stream.width.max(1)));
                        (mounting, MountingSource::ChannelEstimate, None, 0.0, focal)
                    }
                };
            let (intrinsics, intrinsics_from_log) = match &stream.intrinsics {
                Some(k) => (k.clone(), true),
                None => (assumed_intrinsics(stream, focal_per_width), false),
            };
            channels.push(ChannelCalibration {
                channel: stream.name.clone(),
                source,
                discovered_camera,
                share_percent,
                rig_from_cam,
                intrinsics,
                intrinsics_from_log,
            });
        }
        Ok(SelfCalibration {
            channels,
            metric: rig.metric,
            units: rig.units.clone(),
        })
    }

    /// Channels whose mounting came from the per-channel estimate.
    pub fn fallback_channels(&self) -> Vec<&str> {
        self.channels
            .iter()
            .filter(|c| c.source == MountingSource::ChannelEstimate)
            .map(|c| c.channel.as_str())
            .collect()
    }

    /// Give each camera stream its discovered calibration (in place of
    /// whatever extrinsics the log had; intrinsics are the log's where it had them).
    pub fn apply(&self, cameras: &mut [CameraStream]) -> Result<(), String> {
        if cameras.len() != self.channels.len() {
            return Err(format!(
                "the calibration has {} channels and the log {}",
                self.channels.len(),
                cameras.len()
            ));
        }
        for (stream, calibration) in cameras.iter_mut().zip(&self.channels) {
            if stream.name != calibration.channel {
                return Err(format!(
                    "the calibration's channel {} is not the log's {}",
                    calibration.channel, stream.name
                ));
            }
            stream.intrinsics = Some(calibration.intrinsics.clone());
            stream.base_frame = Some(DISCOVERED_RIG_FRAME.to_string());
            stream.base_from_cam = Some(calibration.rig_from_cam);
        }
        Ok(())
    }
}

/// Per channel, `ref_from_cam` of the run's rig raymap means (reference =
/// `estimate.reference_camera`), None where a channel has none.
fn estimated_mountings(
    estimate: &RigCalibration,
    cameras: &[CameraStream],
) -> Vec<Option<Isometry3<f64>>> {
    cameras
        .iter()
        .enumerate()
        .map(|(index, stream)| {
            let camera = estimate
                .cameras
                .get(index)
                .filter(|c| c.name == stream.name)?;
            let ([tx, ty, tz], [x, y, z, w]) = (camera.translation?, camera.rotation_xyzw?);
            let pose = Isometry3::from_parts(
                Translation3::new(tx, ty, tz),
                // A zero quaternion normalizes to NaN and is left out below.
                UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
            );
            let finite = pose.translation.vector.iter().all(|v| v.is_finite())
                && pose.rotation.coords.iter().all(|v| v.is_finite());
            finite.then_some(pose)
        })
        .collect()
}

/// The per-channel estimates in the discovered rig's frame and units: through
/// the reference channel's discovered mounting, scaled by the median ratio
/// of discovered to estimated distances from the reference over the
/// channels that have both.
fn estimate_in_discovered_frame(
    rig: &DiscoveredRig,
    camera_of: &[Option<(usize, usize)>],
    estimated: &[Option<Isometry3<f64>>],
    estimate: &RigCalibration,
    cameras: &[CameraStream],
) -> Result<Vec<Option<Isometry3<f64>>>, String> {
    let reference = cameras
        .iter()
        .position(|c| c.name == estimate.reference_camera)
        .ok_or_else(|| {
            format!(
                "no channel {} (the estimate's reference)",
                estimate.reference_camera
            )
        })?;
    let Some((reference_camera, _)) = camera_of[reference] else {
        return Err(format!(
            "rig discovery left the reference channel {} without a camera of its own",
            estimate.reference_camera
        ));
    };
    let rig_from_ref = rig.cameras[reference_camera].rig_from_cam();
    let mut ratios: Vec<f64> = (0..cameras.len())
        .filter(|&c| c != reference)
        .filter_map(|c| {
            let (camera, _) = camera_of[c]?;
            let discovered = (rig_from_ref.inverse() * rig.cameras[camera].rig_from_cam())
                .translation
                .vector
                .norm();
            let estimated = estimated[c]?.translation.vector.norm();
            (estimated > 1e-9 && discovered.is_finite()).then(|| discovered / estimated)
        })
        .collect();
    ratios.sort_by(f64::total_cmp);
    // Without a channel to compare, both are normalized to a mean distance of 1.
    let scale = ratios.get(ratios.len() / 2).copied().unwrap_or(1.0);
    Ok(estimated
        .iter()
        .map(|pose| {
            pose.map(|mut ref_from_cam| {
                ref_from_cam.translation.vector *= scale;
                rig_from_ref * ref_from_cam
            })
        })
        .collect())
}
