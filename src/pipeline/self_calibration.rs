//! A rig calibration from rig discovery, for a second pass over a log that
//! has none: the first pass (no metadata) discovers the cameras and their
//! mountings from the predicted rig raymaps; the second gives the model
//! each frame's channel as camera id, its timestamp as time, and the
//! discovered mounting of its channel as the rig raymap, and places each
//! timestep's cameras as one rigid rig, as with a calibrated log.
//!
//! Discovery never sees channels; the second pass does. Each channel takes
//! the discovered camera most of its frames were assigned to, one to one; a
//! channel left without one takes the mean of its own frames' rig raymaps.

use std::collections::BTreeMap;

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use serde::Serialize;

use crate::camera::Intrinsics;
use crate::discovery::DiscoveredRig;
use crate::log::CameraStream;
use crate::pipeline::{ProcessReport, RigCalibration};

/// Frame every discovered mounting is given in (camera 0 of the discovery).
pub const DISCOVERED_RIG_FRAME: &str = "rig3r_discovered_rig";

/// Centred pinhole intrinsics from a focal length over image width, or
/// decoding's assumed field of view without one.
fn assumed_intrinsics(stream: &CameraStream, focal_per_width: Option<f64>) -> Intrinsics {
    match focal_per_width.filter(|f| f.is_finite() && *f > 0.0) {
        Some(f) => {
            let focal = f * f64::from(stream.width);
            Intrinsics::centered(stream.width, stream.height, focal, focal)
        }
        None => super::decode::assumed_fov_intrinsics(stream.width, stream.height),
    }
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
    /// Mounting in the discovered rig frame (`DiscoveredRig::units`), as
    /// `translation` and `rotation_xyzw`.
    #[serde(serialize_with = "serialize_pose")]
    pub rig_from_cam: Isometry3<f64>,
    /// The log's intrinsics where it has them, else from the discovered focal length.
    pub intrinsics: Intrinsics,
    pub intrinsics_from_log: bool,
}

/// The calibration a second pass runs with.
#[derive(Debug, Clone, Serialize)]
pub struct SelfCalibration {
    pub channels: Vec<ChannelCalibration>,
    /// The first pass's discovered rig, written to the output with the second pass's results.
    #[serde(skip)]
    pub discovered_rig: Option<DiscoveredRig>,
    /// Whether the mountings are in metres ("rig units" otherwise: the mean
    /// distance of the other cameras from camera 0 is 1).
    pub metric: bool,
    pub units: String,
    /// Seconds the first (discovery) pass took.
    pub first_pass_s: f64,
    /// The first pass's rig calibration from the images alone (audited
    /// against the log's where it has one): the run reports it, since the
    /// second pass is given its rig and would only echo it back.
    #[serde(skip)]
    pub first_pass_rig_calibration: Option<RigCalibration>,
}

fn serialize_pose<S: serde::Serializer>(
    pose: &Isometry3<f64>,
    serializer: S,
) -> Result<S::Ok, S::Error> {
    use serde::ser::SerializeStruct;
    let (t, q) = (pose.translation.vector, pose.rotation);
    let mut out = serializer.serialize_struct("Pose", 2)?;
    out.serialize_field("translation", &[t.x, t.y, t.z])?;
    out.serialize_field("rotation_xyzw", &[q.i, q.j, q.k, q.w])?;
    out.end()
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
            discovered_rig: Some(rig.clone()),
            metric: rig.metric,
            units: rig.units.clone(),
            first_pass_s: 0.0,
            first_pass_rig_calibration: None,
        })
    }

    /// From a first pass's report (metadata none): its discovered rig and
    /// its per-channel rig raymap means.
    pub fn from_report(
        first_pass: &ProcessReport,
        cameras: &[CameraStream],
    ) -> Result<SelfCalibration, String> {
        let rig = first_pass
            .discovered_rig
            .as_ref()
            .ok_or("the first pass discovered no rig (it was given the rig metadata)")?;
        let mut calibration =
            SelfCalibration::from_discovery(rig, &first_pass.rig_calibration, cameras)?;
        calibration.first_pass_s = first_pass.times.total_s;
        calibration.first_pass_rig_calibration = Some(first_pass.rig_calibration.clone());
        Ok(calibration)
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
    let ratios = (0..cameras.len())
        .filter(|&c| c != reference)
        .filter_map(|c| {
            let (camera, _) = camera_of[c]?;
            let discovered = (rig_from_ref.inverse() * rig.cameras[camera].rig_from_cam())
                .translation
                .vector
                .norm();
            let estimated = estimated[c]?.translation.vector.norm();
            (estimated > 1e-9).then(|| discovered / estimated)
        });
    // Without a channel to compare, both are normalized to a mean distance of 1.
    let scale = crate::util::stats::median(ratios).unwrap_or(1.0);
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::discovery::{DiscoveredCamera, DiscoveryConfig, FrameAssignment};
    use crate::pipeline::calibration::RigCameraEstimate;
    use crate::rig::sync::tests::camera;
    use crate::rig::{MetadataSelection, RigGeometry};
    use nalgebra::Vector3;

    const CHANNELS: [&str; 3] = ["front", "left", "right"];

    /// Mountings in a frame that is not any camera's: the pass must not assume one.
    fn truth() -> [Isometry3<f64>; 3] {
        let yaw = |deg: f64| UnitQuaternion::from_axis_angle(&Vector3::y_axis(), deg.to_radians());
        [
            Isometry3::from_parts(Translation3::new(0.1, 0.0, 0.0), yaw(5.0)),
            Isometry3::from_parts(Translation3::new(-0.9, 0.0, 0.2), yaw(-60.0)),
            Isometry3::from_parts(Translation3::new(1.1, 0.1, -0.1), yaw(70.0)),
        ]
    }

    fn discovered_camera(id: usize, rig_from_cam: &Isometry3<f64>) -> DiscoveredCamera {
        let q = rig_from_cam.rotation;
        let t = rig_from_cam.translation.vector;
        DiscoveredCamera {
            id,
            frames: 4,
            translation: [t.x, t.y, t.z],
            rotation_xyzw: [q.i, q.j, q.k, q.w],
            focal_per_width: Some(0.8),
            rotation_spread_deg: 0.0,
            log_camera: None,
            log_camera_share_percent: None,
        }
    }

    /// A discovery whose camera `k` holds the frames of channel `order[k]`
    /// (4 each), and, with `merged`, channel 2's frames in camera 1 too.
    fn discovery(order: [usize; 3], merged: bool) -> DiscoveredRig {
        let truth = truth();
        let count = if merged { 2 } else { 3 };
        let cameras = (0..count)
            .map(|k| discovered_camera(k, &truth[order[k]]))
            .collect();
        let mut frames = Vec::new();
        for (channel, name) in CHANNELS.iter().enumerate() {
            let camera = order
                .iter()
                .position(|&c| c == channel)
                .unwrap()
                .min(count - 1);
            for t in 0..4u64 {
                frames.push(FrameAssignment {
                    timestamp_ns: t,
                    log_camera: name.to_string(),
                    camera: Some(camera),
                });
            }
        }
        DiscoveredRig {
            cameras,
            metric: false,
            units: "rig units".into(),
            windows: 1,
            channel_agreement_percent: None,
            dropped_cameras: 0,
            absorbed_cameras: 0,
            frames,
            clustering: DiscoveryConfig::default(),
        }
    }

    /// The run's per-channel means: the truth seen from channel 0, at half the scale.
    fn channel_means() -> RigCalibration {
        let truth = truth();
        let cameras = CHANNELS
            .iter()
            .enumerate()
            .map(|(c, name)| {
                let mut ref_from_cam = truth[0].inverse() * truth[c];
                ref_from_cam.translation.vector *= 0.5;
                let (q, t) = (ref_from_cam.rotation, ref_from_cam.translation.vector);
                RigCameraEstimate {
                    name: name.to_string(),
                    frame_id: name.to_string(),
                    frames: 4,
                    samples: 4,
                    translation: Some([t.x, t.y, t.z]),
                    rotation_xyzw: Some([q.i, q.j, q.k, q.w]),
                    fx: Some(50.0),
                    fy: Some(50.0),
                    audit: None,
                }
            })
            .collect();
        RigCalibration {
            reference_camera: "front".into(),
            metric: false,
            cameras,
        }
    }

    fn streams() -> Vec<CameraStream> {
        CHANNELS
            .iter()
            .map(|n| camera(n, vec![0, 1, 2, 3]))
            .collect()
    }

    /// Channel c's mounting seen from channel 0, as the second pass's rig raymaps see it.
    fn ref_from_cam(calibration: &SelfCalibration, c: usize) -> Isometry3<f64> {
        calibration.channels[0].rig_from_cam.inverse() * calibration.channels[c].rig_from_cam
    }

    fn assert_close(a: &Isometry3<f64>, b: &Isometry3<f64>, what: &str) {
        let angle = a.rotation.angle_to(&b.rotation).to_degrees();
        let offset = (a.translation.vector - b.translation.vector).norm();
        assert!(
            angle < 1e-6 && offset < 1e-9,
            "{what}: {angle} deg, {offset}"
        );
    }

    #[test]
    fn each_channel_takes_the_discovered_camera_that_holds_its_frames() {
        let mut cameras = streams();
        let calibration = SelfCalibration::from_discovery(
            &discovery([2, 0, 1], false),
            &channel_means(),
            &cameras,
        )
        .unwrap();
        let truth = truth();
        for (c, channel) in calibration.channels.iter().enumerate() {
            assert_eq!(channel.source, MountingSource::Discovered);
            assert_close(&channel.rig_from_cam, &truth[c], channel.channel.as_str());
            assert!(!channel.intrinsics_from_log);
            assert!((channel.intrinsics.fx - 0.8 * f64::from(cameras[c].width)).abs() < 1e-9);
        }
        assert_eq!(
            calibration
                .channels
                .iter()
                .map(|c| c.discovered_camera)
                .collect::<Vec<_>>(),
            vec![Some(1), Some(2), Some(0)]
        );
        assert!(calibration.fallback_channels().is_empty());
        // Applied, the log gives the rig metadata the second pass needs, with the discovered mountings.
        assert_eq!(
            MetadataSelection::default_for(&cameras, 0).0,
            MetadataSelection::NONE
        );
        calibration.apply(&mut cameras).unwrap();
        assert_eq!(
            MetadataSelection::default_for(&cameras, 0).0,
            MetadataSelection::ALL
        );
        let rig = RigGeometry::from_cameras(&cameras, 0);
        for c in 1..3 {
            let expected = truth[0].inverse() * truth[c];
            assert_close(&rig.ref_from_cam[c].unwrap(), &expected, CHANNELS[c]);
        }
    }

    #[test]
    fn a_channel_merged_into_another_takes_its_own_frames_mean_in_the_discovered_frame() {
        let calibration = SelfCalibration::from_discovery(
            &discovery([0, 1, 2], true),
            &channel_means(),
            &streams(),
        )
        .unwrap();
        assert_eq!(calibration.fallback_channels(), vec!["right"]);
        let right = &calibration.channels[2];
        assert_eq!(
            (right.source, right.discovered_camera),
            (MountingSource::ChannelEstimate, None)
        );
        // Moved through the front channel's discovered mounting and scaled by the left channel's
        // distance ratio (2: the means are at half scale), it lands on the truth.
        let truth = truth();
        assert_close(
            &ref_from_cam(&calibration, 2),
            &(truth[0].inverse() * truth[2]),
            "right",
        );
        assert_close(
            &right.rig_from_cam,
            &truth[2],
            "right in the discovered frame",
        );
    }

    #[test]
    fn no_calibration_without_a_mounting_for_every_channel() {
        let mut means = channel_means();
        means.cameras[2].rotation_xyzw = None;
        let error =
            SelfCalibration::from_discovery(&discovery([0, 1, 2], true), &means, &streams())
                .unwrap_err();
        assert!(
            error.contains("right") && error.contains("2 camera(s) for 3 channels"),
            "{error}"
        );
        // A channel list that is not the log's is refused, not applied in the wrong order.
        let calibration = SelfCalibration::from_discovery(
            &discovery([0, 1, 2], false),
            &channel_means(),
            &streams(),
        )
        .unwrap();
        let mut swapped = streams();
        swapped.swap(1, 2);
        assert!(calibration.apply(&mut swapped).is_err());
        assert!(calibration.apply(&mut streams()[..2].to_vec()).is_err());
    }
}
