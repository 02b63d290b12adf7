//! Decode a window's predictions into cameras: intrinsics and pose from each
//! pose raymap (closed form, geometry module), the letterbox undone, points
//! moved into their camera's frame, the rig pose from each rig raymap, and
//! metric scale restored from the known rig calibration when there is one.

use nalgebra::{Isometry3, Point3};

use crate::camera::Intrinsics;
use crate::geometry::{
    recover_camera, recover_centre, recover_rotation, GeometryError, Raymap, RecoveredCamera,
};
use crate::model::FramePrediction;
use crate::rig::{RigGeometry, RigWindow};

use super::PipelineError;

/// One frame's decoded camera, in the window's reference frame.
#[derive(Debug, Clone)]
pub struct DecodedFrame {
    pub camera: usize,
    pub timestep: usize,
    pub timestamp_ns: u64,
    /// Pose in the window's reference frame, in metres when `WindowCameras::metric`.
    pub ref_from_cam: Isometry3<f64>,
    /// Intrinsics the frame is posed with, at the source image size: the
    /// pose raymap's, else (rays that fit no pinhole camera) the log's or
    /// an assumed field of view.
    pub intrinsics: Intrinsics,
    /// The pose raymap's intrinsics at the source image size; None where
    /// they could not be read off it. The rig calibration's focal lengths
    /// and rig discovery's come from these: on the held-out logs without
    /// metadata they are nearer the log's than the rig raymap's
    /// (docs/design-notes.md, "Focal lengths from the pose raymap").
    pub raymap_intrinsics: Option<Intrinsics>,
    /// Pose in the rig frame (reference camera) from the rig raymap, same units.
    pub rig_from_cam: Option<Isometry3<f64>>,
    /// Estimated intrinsics from the rig raymap, at the source image size;
    /// None where they could not be read off it.
    pub rig_intrinsics: Option<Intrinsics>,
    /// Valid (non-padding) pixels' points in this camera's frame, colours and confidence.
    pub points_cam: Vec<[f32; 3]>,
    pub colors: Vec<[u8; 3]>,
    pub confidence: Vec<f32>,
}

/// All decoded frames of one window.
#[derive(Debug, Clone)]
pub struct WindowCameras {
    pub window: usize,
    pub frames: Vec<DecodedFrame>,
    /// Metres per predicted unit, when a metric rig calibration gave it.
    pub metres_per_unit: Option<f64>,
    pub metric: bool,
    /// Frames whose raymap could not be decoded, with the reason.
    pub failures: Vec<String>,
    /// Frames whose focal length could not be read off the raymap, posed with the calibration's
    /// (or an assumed 60 degree) intrinsics instead.
    pub assumed_intrinsics: usize,
}

#[cfg(test)]
impl WindowCameras {
    /// A window of decoded frames without a metric scale (tests of the stages after decoding).
    pub(crate) fn unscaled(window: usize, frames: Vec<DecodedFrame>) -> WindowCameras {
        WindowCameras {
            window,
            frames,
            metres_per_unit: None,
            metric: false,
            failures: Vec::new(),
            assumed_intrinsics: 0,
        }
    }
}

/// Horizontal field of view assumed when neither the raymap nor the log gives intrinsics.
const ASSUMED_HFOV_DEG: f64 = 60.0;

/// Centred intrinsics with the assumed horizontal field of view.
pub(crate) fn assumed_fov_intrinsics(width: u32, height: u32) -> Intrinsics {
    let focal = f64::from(width) / 2.0 / (ASSUMED_HFOV_DEG.to_radians() / 2.0).tan();
    Intrinsics::centered(width, height, focal, focal)
}

/// Camera from a raymap: intrinsics and pose in closed form; when the rays do not fit a pinhole
/// camera (an untrained model, say), the rotation alone with `fallback` intrinsics.
fn recover_or_assume(
    raymap: &Raymap,
    weights: &[f64],
    fallback: &Intrinsics,
) -> Result<(RecoveredCamera, bool), GeometryError> {
    match recover_camera(raymap, Some(weights)) {
        Ok(camera) => Ok((camera, false)),
        Err(_) => {
            let rotation = recover_rotation(raymap, fallback, Some(weights))?;
            let centre = recover_centre(raymap, Some(weights))?;
            let ref_from_cam = Isometry3::from_parts(centre.into(), rotation);
            Ok((
                RecoveredCamera {
                    intrinsics: fallback.clone(),
                    ref_from_cam,
                },
                true,
            ))
        }
    }
}

/// Least distance (m) between two cameras of the rig for their baseline to set the scale.
const MIN_BASELINE_M: f64 = 0.05;

pub fn decode_window(
    window: &RigWindow,
    predictions: &[FramePrediction],
    rig: Option<&RigGeometry>,
) -> Result<WindowCameras, PipelineError> {
    if predictions.len() != window.frames.len() {
        return Err(PipelineError::Internal(format!(
            "window {}: {} predictions for {} frames",
            window.index,
            predictions.len(),
            window.frames.len()
        )));
    }
    let mut frames = Vec::with_capacity(window.frames.len());
    let mut failures = Vec::new();
    let mut assumed_intrinsics = 0;
    for (frame, prediction) in window.frames.iter().zip(predictions) {
        let (w, h) = (prediction.width, prediction.height);
        let weights: Vec<f64> = frame
            .valid
            .iter()
            .map(|&v| if v > 0 { 1.0 } else { 0.0 })
            .collect();
        let fallback = frame
            .model_intrinsics
            .clone()
            .unwrap_or_else(|| assumed_fov_intrinsics(w as u32, h as u32));
        let decoded = Raymap::from_f32(w, h, &prediction.pose_raymap)
            .and_then(|raymap| recover_or_assume(&raymap, &weights, &fallback));
        let (pose, pose_intrinsics_assumed) = match decoded {
            Ok((pose, assumed)) => {
                assumed_intrinsics += assumed as usize;
                (pose, assumed)
            }
            Err(e) => {
                failures.push(format!(
                    "window {} camera {} timestep {}: pose raymap: {e}",
                    window.index, frame.camera, frame.timestep
                ));
                continue;
            }
        };
        let rig_pose = Raymap::from_f32(w, h, &prediction.rig_raymap)
            .and_then(|raymap| recover_or_assume(&raymap, &weights, &fallback))
            .ok();
        let cam_from_ref = pose.ref_from_cam.inverse();
        let mut points_cam = Vec::new();
        let mut colors = Vec::new();
        let mut confidence = Vec::new();
        for v in 0..h {
            for u in 0..w {
                let i = v * w + u;
                if weights.get(i).copied().unwrap_or(0.0) == 0.0 {
                    continue;
                }
                let p = &prediction.pointmap[3 * i..3 * i + 3];
                let in_cam = cam_from_ref * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                points_cam.push([in_cam.x as f32, in_cam.y as f32, in_cam.z as f32]);
                let rgb = frame
                    .colors
                    .get_pixel_checked(u as u32, v as u32)
                    .map(|p| p.0)
                    .unwrap_or([0, 0, 0]);
                colors.push(rgb);
                confidence.push(prediction.confidence.get(i).copied().unwrap_or(0.0));
            }
        }
        frames.push(DecodedFrame {
            camera: frame.camera,
            timestep: frame.timestep,
            timestamp_ns: frame.timestamp_ns,
            ref_from_cam: pose.ref_from_cam,
            intrinsics: frame.letterbox.intrinsics_to_source(&pose.intrinsics),
            // Fallback intrinsics are the log's (or assumed): reporting them would echo the log.
            raymap_intrinsics: (!pose_intrinsics_assumed)
                .then(|| frame.letterbox.intrinsics_to_source(&pose.intrinsics)),
            rig_from_cam: rig_pose.as_ref().map(|(r, _)| r.ref_from_cam),
            rig_intrinsics: rig_pose
                .filter(|(_, assumed)| !assumed)
                .map(|(r, _)| frame.letterbox.intrinsics_to_source(&r.intrinsics)),
            points_cam,
            colors,
            confidence,
        });
    }
    let metres_per_unit = rig.and_then(|rig| metric_scale(&frames, rig));
    if let Some(scale) = metres_per_unit {
        for frame in &mut frames {
            frame.ref_from_cam.translation.vector *= scale;
            if let Some(rig_from_cam) = frame.rig_from_cam.as_mut() {
                rig_from_cam.translation.vector *= scale;
            }
            let s = scale as f32;
            for p in &mut frame.points_cam {
                p.iter_mut().for_each(|c| *c *= s);
            }
        }
    }
    Ok(WindowCameras {
        window: window.index,
        frames,
        metres_per_unit,
        metric: metres_per_unit.is_some(),
        failures,
        assumed_intrinsics,
    })
}

/// Metres per predicted unit: the median, over frames of non-reference cameras, of the camera's
/// calibrated distance from the reference camera over the distance the rig raymap predicts.
/// The rig raymap is free of ego motion (paper §3.1), so trigger skew between cameras does not
/// bias it the way comparing cameras of one timestep would. None without a calibrated baseline.
fn metric_scale(frames: &[DecodedFrame], rig: &RigGeometry) -> Option<f64> {
    let mut ratios: Vec<f64> = frames
        .iter()
        .filter_map(|frame| {
            let metric = rig
                .ref_from_cam
                .get(frame.camera)?
                .as_ref()?
                .translation
                .vector
                .norm();
            let predicted = frame.rig_from_cam?.translation.vector.norm();
            (metric >= MIN_BASELINE_M && predicted > 1e-9 && predicted.is_finite())
                .then(|| metric / predicted)
        })
        .collect();
    if ratios.is_empty() {
        return None;
    }
    ratios.sort_by(|x, y| x.total_cmp(y));
    Some(ratios[ratios.len() / 2])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::FramePrediction;
    use crate::rig::{Letterbox, WindowFrame};

    const SIZE: u32 = 16;

    /// One frame whose log calibration has focal `log_focal`, predicted with
    /// the given pose and rig raymaps.
    fn decoded_frame(log_focal: f64, pose_raymap: Vec<f32>, rig_raymap: Vec<f32>) -> WindowCameras {
        let letterbox = Letterbox::new(SIZE, SIZE, SIZE, SIZE).expect("square letterbox");
        let calibration = Intrinsics::centered(SIZE, SIZE, log_focal, log_focal);
        let pixels = (SIZE * SIZE) as usize;
        let window = RigWindow {
            index: 0,
            first_timestep: 0,
            timesteps: vec![0],
            frames: vec![WindowFrame {
                camera: 0,
                timestep: 0,
                timestamp_ns: 0,
                image: vec![0.5; 3 * pixels],
                valid: vec![1; pixels],
                letterbox,
                source_intrinsics: Some(calibration.clone()),
                model_intrinsics: Some(letterbox.intrinsics_to_model(&calibration)),
                ref_from_cam_rig: None,
                metadata: Default::default(),
                colors: image::RgbImage::new(SIZE, SIZE),
            }],
        };
        let prediction = FramePrediction {
            height: SIZE as usize,
            width: SIZE as usize,
            pointmap: vec![1.0; 3 * pixels],
            confidence: vec![1.0; pixels],
            pose_raymap,
            rig_raymap,
        };
        decode_window(&window, &[prediction], None).expect("one frame decodes")
    }

    fn pinhole_raymap(focal: f64) -> Vec<f32> {
        let intrinsics = Intrinsics::centered(SIZE, SIZE, focal, focal);
        Raymap::from_camera(&intrinsics, &Isometry3::identity()).to_f32()
    }

    #[test]
    fn focal_lengths_are_read_off_each_raymap() {
        let cameras = decoded_frame(20.0, pinhole_raymap(12.0), pinhole_raymap(9.0));
        let frame = &cameras.frames[0];
        let fx = |k: &Option<Intrinsics>| k.as_ref().map(|k| k.fx);
        assert!((frame.intrinsics.fx - 12.0).abs() < 1e-6);
        assert!(fx(&frame.raymap_intrinsics).is_some_and(|f| (f - 12.0).abs() < 1e-6));
        assert!(fx(&frame.rig_intrinsics).is_some_and(|f| (f - 9.0).abs() < 1e-6));
        assert_eq!(cameras.assumed_intrinsics, 0);
    }

    #[test]
    fn rays_that_fit_no_pinhole_leave_no_estimate_to_echo_the_log() {
        // A mirror image (rays' x flipped) is no rotation of a pinhole camera.
        let mut mirrored = pinhole_raymap(12.0);
        mirrored.chunks_mut(6).for_each(|ray| ray[0] = -ray[0]);
        let cameras = decoded_frame(20.0, mirrored.clone(), mirrored);
        assert_eq!(
            cameras.assumed_intrinsics, 1,
            "failures: {:?}",
            cameras.failures
        );
        let frame = &cameras.frames[0];
        // Posed with the log's calibration, which is not reported as an estimate.
        assert!((frame.intrinsics.fx - 20.0).abs() < 1e-6);
        assert!(frame.raymap_intrinsics.is_none());
        assert!(frame.rig_intrinsics.is_none());
    }
}
