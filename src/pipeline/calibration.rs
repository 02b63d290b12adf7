//! The rig calibration estimated over a whole run from the model's rig
//! raymaps (each camera's pose in the rig frame and its intrinsics), and its
//! audit against the log's nominal calibration.

use std::collections::BTreeSet;

use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3};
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
    /// The camera whose frame is the rig frame.
    reference: usize,
}

fn median(values: &mut [f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(|a, b| a.total_cmp(b));
    Some(values[values.len() / 2])
}

impl RigCalibrationEstimator {
    pub fn new(cameras: usize, reference: usize) -> Self {
        RigCalibrationEstimator {
            cameras: vec![CameraSamples::default(); cameras],
            reference,
        }
    }

    /// Adds a window's rig raymap estimates. With `model_chose_the_frame`
    /// (the model was not given the rig) the rig frame of its raymaps is
    /// the model's own guess, a few to 17 degrees from the reference camera
    /// for `models/metadata-free` (docs/design-notes.md, "The rig
    /// calibration's frame"), the same for every camera of the window: the
    /// window's estimates are then re-expressed in its reference camera's
    /// frame, the rig frame by definition. A window without a reference
    /// frame keeps the model's. A window given the rig keeps its frame: the
    /// reference camera's own estimate there is noise, not an offset.
    pub fn add(&mut self, window: &WindowCameras, model_chose_the_frame: bool) {
        let rig_from_model = if model_chose_the_frame {
            self.reference_in(window)
                .map(|model_from_ref| model_from_ref.inverse())
        } else {
            None
        };
        for frame in &window.frames {
            let Some(samples) = self.cameras.get_mut(frame.camera) else {
                continue;
            };
            let rig_from_cam = frame
                .rig_from_cam
                .map(|pose| rig_from_model.map_or(pose, |gauge| gauge * pose));
            if let Some(rig_from_cam) = rig_from_cam {
                samples.rotation_sum += rig_from_cam.rotation.to_rotation_matrix().into_inner();
                samples.translations.push(rig_from_cam.translation.vector);
                samples.frame_timestamps_ns.insert(frame.timestamp_ns);
            }
            if let Some(k) = &frame.raymap_intrinsics {
                samples.fx.push(k.fx);
                samples.fy.push(k.fy);
            }
        }
    }

    /// The reference camera's pose in the window's rig raymap frame: the
    /// chordal mean of its frames' rotations and the per-axis median of
    /// their centres. None without such a frame.
    fn reference_in(&self, window: &WindowCameras) -> Option<Isometry3<f64>> {
        let poses: Vec<Isometry3<f64>> = window
            .frames
            .iter()
            .filter(|f| f.camera == self.reference)
            .filter_map(|f| f.rig_from_cam)
            .collect();
        if poses.is_empty() {
            return None;
        }
        let rotation_sum: Matrix3<f64> = poses
            .iter()
            .map(|p| p.rotation.to_rotation_matrix().into_inner())
            .sum();
        let rotation = project_to_so3(&rotation_sum, "reference camera rotation mean").ok()?;
        let axis = |k: usize| {
            let mut v: Vec<f64> = poses.iter().map(|p| p.translation.vector[k]).collect();
            median(&mut v).unwrap_or(0.0)
        };
        Some(Isometry3::from_parts(
            Translation3::new(axis(0), axis(1), axis(2)),
            UnitQuaternion::from_rotation_matrix(&rotation),
        ))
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
    use crate::pipeline::decode::DecodedFrame;
    use crate::pipeline::test_util::frame;

    /// A frame of `camera` at `timestamp_ns` whose rig raymap put it at `rig_from_cam`.
    fn rig_frame(
        camera: usize,
        timestep: usize,
        timestamp_ns: u64,
        rig_from_cam: Isometry3<f64>,
    ) -> DecodedFrame {
        let mut decoded = frame(timestep, camera, Isometry3::identity());
        decoded.timestamp_ns = timestamp_ns;
        decoded.rig_from_cam = Some(rig_from_cam);
        decoded
    }

    /// A 64x64 channel `name` without calibration, with frames at `timestamps_ns`.
    fn stream(name: &str, timestamps_ns: &[u64]) -> CameraStream {
        CameraStream {
            name: name.to_string(),
            topic: format!("/{name}"),
            frame_id: name.to_string(),
            frame_count: timestamps_ns.len() as u64,
            timestamps_ns: timestamps_ns.to_vec(),
            width: 64,
            height: 64,
            intrinsics: None,
            calibration_topic: None,
            calibration_changes: false,
            base_frame: None,
            base_from_cam: None,
        }
    }

    fn window(index: usize, timestamps_ns: &[u64]) -> WindowCameras {
        let frames = timestamps_ns
            .iter()
            .enumerate()
            .map(|(timestep, &timestamp_ns)| {
                rig_frame(
                    0,
                    timestep,
                    timestamp_ns,
                    Isometry3::translation(0.0, 0.0, 1.0),
                )
            })
            .collect();
        WindowCameras::unscaled(index, frames)
    }

    #[test]
    fn rig_raymaps_in_a_frame_of_the_models_choosing_are_put_in_the_reference_cameras() {
        // The model put the whole rig 12 degrees off (and 0.1 forward) in
        // one window and 5 degrees the other way in the next.
        let right_of_front =
            Isometry3::new(Vector3::new(0.5, 0.0, 0.0), Vector3::new(0.0, 0.8, 0.0));
        let window = |index: usize, offset: Isometry3<f64>| {
            let frames = (0..2)
                .flat_map(|timestep| {
                    [(0, Isometry3::identity()), (1, right_of_front)].map(|(camera, pose)| {
                        let timestamp_ns = (10 * index + timestep) as u64;
                        rig_frame(camera, timestep, timestamp_ns, offset * pose)
                    })
                })
                .collect();
            WindowCameras::unscaled(index, frames)
        };
        let offsets = [
            Isometry3::new(Vector3::new(0.0, 0.0, 0.1), Vector3::new(0.0, 0.21, 0.0)),
            Isometry3::new(Vector3::zeros(), Vector3::new(0.0, -0.09, 0.0)),
        ];
        let streams = [
            stream("front", &[0, 1, 10, 11]),
            stream("right", &[0, 1, 10, 11]),
        ];
        let estimate = |model_chose_the_frame: bool| {
            let mut estimator = RigCalibrationEstimator::new(2, 0);
            for (index, offset) in offsets.iter().enumerate() {
                estimator.add(&window(index, *offset), model_chose_the_frame);
            }
            estimator.estimate(&streams, 0, None, false)
        };
        let pose_of = |camera: &RigCameraEstimate| {
            let [x, y, z] = camera.translation.expect("a translation");
            let [i, j, k, w] = camera.rotation_xyzw.expect("a rotation");
            Isometry3::from_parts(
                Translation3::new(x, y, z),
                UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, i, j, k)),
            )
        };
        let regauged = estimate(true);
        let front = pose_of(&regauged.cameras[0]);
        assert!(front.rotation.angle() < 1e-9 && front.translation.vector.norm() < 1e-9);
        let right = pose_of(&regauged.cameras[1]);
        assert!(right.rotation.angle_to(&right_of_front.rotation) < 1e-9);
        assert!((right.translation.vector - right_of_front.translation.vector).norm() < 1e-9);
        // Given the rig, the model's frame stays: here the offsets' mean remains.
        let kept = pose_of(&estimate(false).cameras[0]);
        assert!(kept.rotation.angle() > 0.05, "{kept}");
    }

    #[test]
    fn frames_count_each_frame_once_and_samples_each_window_observation() {
        let camera = stream("front", &[10, 20, 30, 40]);
        let mut estimator = RigCalibrationEstimator::new(1, 0);
        // Overlapping windows: frames 20 and 30 are in both.
        estimator.add(&window(0, &[10, 20, 30]), false);
        estimator.add(&window(1, &[20, 30, 40]), false);
        let calibration = estimator.estimate(&[camera], 0, None, false);
        let front = &calibration.cameras[0];
        assert_eq!((front.frames, front.samples), (4, 6));
        assert_eq!(front.translation, Some([0.0, 0.0, 1.0]));
    }
}
