//! The rig calibration estimated over a whole run from the model's rig
//! raymaps (each camera's pose in the rig frame and its intrinsics), and its
//! audit against the log's nominal calibration.

use std::collections::BTreeSet;

use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use serde::Serialize;

use crate::geometry::rotation::project_to_so3;
use crate::log::CameraStream;
use crate::rig::RigGeometry;

use super::decode::WindowCameras;

/// How far the estimate is from the log's nominal calibration.
#[derive(Debug, Clone, Serialize)]
pub struct CalibrationAudit {
    pub rotation_error_deg: f64,
    /// In metres when the run is metric, else in the run's units.
    pub translation_error: f64,
    pub fx_error_percent: Option<f64>,
    pub fy_error_percent: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct RigCameraEstimate {
    pub name: String,
    pub frame_id: String,
    /// Distinct frames (timestamps) that contributed.
    pub frames: usize,
    /// Rig raymap estimates that contributed: a frame counts once per window
    /// it is in, and windows overlap (`--stride`).
    pub samples: usize,
    /// rig_from_cam (rig = reference camera frame): translation and rotation quaternion x, y, z, w.
    pub translation: Option<[f64; 3]>,
    pub rotation_xyzw: Option<[f64; 4]>,
    /// Median focal lengths at the source image size.
    pub fx: Option<f64>,
    pub fy: Option<f64>,
    pub audit: Option<CalibrationAudit>,
}

#[derive(Debug, Clone, Serialize)]
pub struct RigCalibration {
    pub reference_camera: String,
    pub metric: bool,
    pub cameras: Vec<RigCameraEstimate>,
}

#[derive(Debug, Clone, Default)]
struct CameraSamples {
    rotation_sum: Matrix3<f64>,
    translations: Vec<Vector3<f64>>,
    frame_timestamps_ns: BTreeSet<u64>,
    fx: Vec<f64>,
    fy: Vec<f64>,
}

/// Accumulates rig raymap estimates window by window (memory: a few numbers per frame).
pub struct RigCalibrationEstimator {
    cameras: Vec<CameraSamples>,
}

fn median(values: &mut [f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(|a, b| a.total_cmp(b));
    Some(values[values.len() / 2])
}

impl RigCalibrationEstimator {
    pub fn new(cameras: usize) -> Self {
        RigCalibrationEstimator {
            cameras: vec![CameraSamples::default(); cameras],
        }
    }

    pub fn add(&mut self, window: &WindowCameras) {
        for frame in &window.frames {
            let Some(samples) = self.cameras.get_mut(frame.camera) else {
                continue;
            };
            if let Some(rig_from_cam) = frame.rig_from_cam {
                samples.rotation_sum += rig_from_cam.rotation.to_rotation_matrix().into_inner();
                samples.translations.push(rig_from_cam.translation.vector);
                samples.frame_timestamps_ns.insert(frame.timestamp_ns);
            }
            if let Some(k) = &frame.rig_intrinsics {
                samples.fx.push(k.fx);
                samples.fy.push(k.fy);
            }
        }
    }

    pub fn estimate(
        &self,
        cameras: &[CameraStream],
        reference: usize,
        nominal: Option<&RigGeometry>,
        metric: bool,
    ) -> RigCalibration {
        let estimates = cameras
            .iter()
            .zip(&self.cameras)
            .enumerate()
            .map(|(index, (camera, samples))| {
                // Chordal mean of the rotations, per-axis median of the centres.
                let rotation = project_to_so3(&samples.rotation_sum, "rig camera rotation mean")
                    .ok()
                    .map(|r| UnitQuaternion::from_rotation_matrix(&r));
                let translation = (!samples.translations.is_empty()).then(|| {
                    let axis = |k: usize| {
                        let mut v: Vec<f64> = samples.translations.iter().map(|t| t[k]).collect();
                        median(&mut v).unwrap_or(0.0)
                    };
                    Vector3::new(axis(0), axis(1), axis(2))
                });
                let fx = median(&mut samples.fx.clone());
                let fy = median(&mut samples.fy.clone());
                let audit = match (
                    nominal.and_then(|n| n.ref_from_cam.get(index).copied().flatten()),
                    rotation,
                    translation,
                ) {
                    (Some(nominal_pose), Some(rotation), Some(translation)) => {
                        let percent =
                            |estimate: Option<f64>, truth: Option<f64>| match (estimate, truth) {
                                (Some(e), Some(t)) if t != 0.0 => Some((e - t) / t * 100.0),
                                _ => None,
                            };
                        Some(CalibrationAudit {
                            rotation_error_deg: rotation
                                .angle_to(&nominal_pose.rotation)
                                .to_degrees(),
                            translation_error: (translation - nominal_pose.translation.vector)
                                .norm(),
                            fx_error_percent: percent(fx, camera.intrinsics.as_ref().map(|k| k.fx)),
                            fy_error_percent: percent(fy, camera.intrinsics.as_ref().map(|k| k.fy)),
                        })
                    }
                    _ => None,
                };
                RigCameraEstimate {
                    name: camera.name.clone(),
                    frame_id: camera.frame_id.clone(),
                    frames: samples.frame_timestamps_ns.len(),
                    samples: samples.translations.len(),
                    translation: translation.map(|t| [t.x, t.y, t.z]),
                    rotation_xyzw: rotation.map(|q| [q.i, q.j, q.k, q.w]),
                    fx,
                    fy,
                    audit,
                }
            })
            .collect();
        RigCalibration {
            reference_camera: cameras
                .get(reference)
                .map(|c| c.name.clone())
                .unwrap_or_default(),
            metric,
            cameras: estimates,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Intrinsics;
    use crate::pipeline::decode::DecodedFrame;
    use nalgebra::Isometry3;

    fn window(index: usize, timestamps_ns: &[u64]) -> WindowCameras {
        let frames = timestamps_ns
            .iter()
            .enumerate()
            .map(|(timestep, &timestamp_ns)| DecodedFrame {
                camera: 0,
                timestep,
                timestamp_ns,
                ref_from_cam: Isometry3::identity(),
                intrinsics: Intrinsics::centered(64, 64, 50.0, 50.0),
                rig_from_cam: Some(Isometry3::translation(0.0, 0.0, 1.0)),
                rig_intrinsics: None,
                points_cam: Vec::new(),
                colors: Vec::new(),
                confidence: Vec::new(),
            })
            .collect();
        WindowCameras::unscaled(index, frames)
    }

    #[test]
    fn frames_count_each_frame_once_and_samples_each_window_observation() {
        let camera = CameraStream {
            name: "front".into(),
            topic: "/front".into(),
            frame_id: "front".into(),
            frame_count: 4,
            timestamps_ns: vec![10, 20, 30, 40],
            width: 64,
            height: 64,
            intrinsics: None,
            calibration_topic: None,
            calibration_changes: false,
            base_frame: None,
            base_from_cam: None,
        };
        let mut estimator = RigCalibrationEstimator::new(1);
        // Overlapping windows: frames 20 and 30 are in both.
        estimator.add(&window(0, &[10, 20, 30]));
        estimator.add(&window(1, &[20, 30, 40]));
        let calibration = estimator.estimate(&[camera], 0, None, false);
        let front = &calibration.cameras[0];
        assert_eq!((front.frames, front.samples), (4, 6));
        assert_eq!(front.translation, Some([0.0, 0.0, 1.0]));
    }
}
