//! Opt-in Rerun recording (`rig3r process ... --rrd OUT.rrd`, cargo feature
//! `rerun`): the same results as the MCAP's `/rig3r/` channels, logged with
//! the rerun SDK into an `.rrd` file.
//!
//! Entities (`<cam>` is the camera name, sanitised like the MCAP topics):
//!
//! | entity | archetype |
//! |---|---|
//! | `world` | ViewCoordinates RIGHT_HAND_Z_UP (static; only when the world is z-up) |
//! | `world/cam/<cam>` | Transform3D world_from_cam |
//! | `world/cam/<cam>/image` | Pinhole (RDF) and the letterboxed model-input Image |
//! | `world/cam/<cam>/points` | Points3D in the camera frame, coloured, confidence-filtered |
//! | `world/trajectory` | LineStrips3D: the reference camera's centres so far |
//! | `discovered_rig` | ViewCoordinates RDF, Points3D (camera centres, labelled) and Arrows3D (optical axes); static, only after rig discovery |
//!
//! `discovered_rig` is a space of its own: the rig that discovery found
//! (`--metadata none`), in the frame of discovered camera 0, in the units of
//! the MCAP's `/rig3r/discovered_rig` (metres when the run is metric).
//!
//! The image is the model's letterboxed input, so the pinhole is the estimated
//! camera taken through the same letterbox (model-size resolution), which keeps
//! image and frustum consistent. Timelines: `time` (the frame's log time, ns
//! since the epoch) and `timestep` (the synchronized timestep index).
//!
//! The recording is written to a temporary file beside the destination and
//! renamed into place by [`RrdSink::finish`]; dropping the sink without
//! `finish` removes the temporary file.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rerun::components::ViewCoordinates as ViewCoordinatesComponent;
use rerun::{
    Arrows3D, Image, LineStrips3D, Pinhole, Points3D, Quaternion, RecordingStream,
    RecordingStreamBuilder, Transform3D, ViewCoordinates,
};

use crate::discovery::DiscoveredRig;
use crate::out::{sanitize_name, ConfidenceFilter};
use crate::pipeline::{DecodedFrame, PipelineError, WindowOutput, WindowSink};
use crate::util::atomic_file::AtomicFile;

/// Logs every window of a run into a Rerun recording.
pub struct RrdSink {
    rec: Option<RecordingStream>,
    /// The recording's file until `finish` renames it into place (dropped unfinished: removed).
    file: Option<AtomicFile>,
    destination: PathBuf,
    /// Entity path per camera index, e.g. "world/cam/front".
    entities: Vec<String>,
    reference: usize,
    point_filter: ConfidenceFilter,
    trajectory: Vec<[f32; 3]>,
    last_reference_timestep: Option<usize>,
    frames: u64,
    points: u64,
}

/// A recording error, said once (an error with a `source` is printed with its chain).
fn io_error(path: &Path, what: impl std::fmt::Display) -> PipelineError {
    PipelineError::Input(format!("{}: rerun recording: {what}", path.display()))
}

impl RrdSink {
    /// Start a recording for cameras `camera_names` (indexed like
    /// `LogInfo::cameras`) whose reference camera is `reference`. `z_up`: the
    /// world is z-up (the vehicle mounting of the reference camera is known).
    /// Refuses a destination that is one of `inputs`.
    pub fn create(
        destination: &Path,
        inputs: &[&Path],
        camera_names: &[String],
        reference: usize,
        z_up: bool,
        point_filter: ConfidenceFilter,
    ) -> Result<Self, PipelineError> {
        let file =
            AtomicFile::reserve(destination, inputs).map_err(|e| io_error(destination, e))?;
        let temporary = file.temporary_path().to_path_buf();
        let rec = RecordingStreamBuilder::new("rig3r")
            .save(&temporary)
            .map_err(|e| io_error(&temporary, e))?;

        let mut entities = Vec::with_capacity(camera_names.len());
        let mut seen = BTreeMap::new();
        for (i, camera) in camera_names.iter().enumerate() {
            let mut clean = sanitize_name(camera);
            if seen.insert(clean.clone(), i).is_some() {
                clean = format!("{clean}_{i}");
            }
            entities.push(format!("world/cam/{clean}"));
        }
        let sink = RrdSink {
            rec: Some(rec),
            file: Some(file),
            destination: destination.to_path_buf(),
            entities,
            reference,
            point_filter,
            trajectory: Vec::new(),
            last_reference_timestep: None,
            frames: 0,
            points: 0,
        };
        if z_up {
            sink.rec()
                .log_static("world", &ViewCoordinates::RIGHT_HAND_Z_UP())
                .map_err(|e| sink.error(e))?;
        }
        Ok(sink)
    }

    fn rec(&self) -> &RecordingStream {
        self.rec.as_ref().expect("recording open until finish")
    }

    fn error(&self, what: impl std::fmt::Display) -> PipelineError {
        io_error(&self.destination, what)
    }

    /// Frames and points logged so far.
    pub fn counts(&self) -> (u64, u64) {
        (self.frames, self.points)
    }

    /// Log one camera frame: its pose, pinhole and image, and its points.
    /// `scale` multiplies the points (the window's similarity scale).
    #[allow(clippy::too_many_arguments)]
    fn log_frame(
        &mut self,
        entity: &str,
        timestep: usize,
        timestamp_ns: u64,
        world_from_cam: &nalgebra::Isometry3<f64>,
        decoded: &DecodedFrame,
        image: Option<(&image::RgbImage, &crate::rig::Letterbox)>,
        scale: f32,
    ) -> Result<(), PipelineError> {
        let rec = self.rec();
        rec.set_timestamp_nanos_since_epoch("time", timestamp_ns.min(i64::MAX as u64) as i64);
        rec.set_time_sequence("timestep", timestep as i64);
        let t = world_from_cam.translation.vector;
        let q = world_from_cam.rotation.coords; // [x, y, z, w]
        rec.log(
            entity,
            &Transform3D::from_translation_rotation(
                [t.x as f32, t.y as f32, t.z as f32],
                Quaternion::from_xyzw([q.x as f32, q.y as f32, q.z as f32, q.w as f32]),
            ),
        )
        .map_err(|e| self.error(e))?;

        if let Some((colors, letterbox)) = image {
            // The image is the letterboxed model input: take the estimated
            // camera through the same letterbox.
            let k = letterbox.intrinsics_to_model(&decoded.intrinsics);
            let (w, h) = colors.dimensions();
            let pinhole = Pinhole::new([
                [k.fx as f32, 0.0, 0.0],
                [0.0, k.fy as f32, 0.0],
                [k.cx as f32, k.cy as f32, 1.0],
            ])
            .with_resolution([w as f32, h as f32])
            .with_camera_xyz(ViewCoordinatesComponent::RDF);
            let path = format!("{entity}/image");
            rec.log(path.as_str(), &pinhole)
                .map_err(|e| self.error(e))?;
            rec.log(
                path.as_str(),
                &Image::from_rgb24(colors.as_raw().clone(), [w, h]),
            )
            .map_err(|e| self.error(e))?;
        }

        let threshold = self.point_filter.frame_threshold(&decoded.confidence);
        let mut positions = Vec::new();
        let mut colors = Vec::new();
        for ((p, c), conf) in decoded
            .points_cam
            .iter()
            .zip(&decoded.colors)
            .zip(&decoded.confidence)
        {
            if *conf >= threshold && p.iter().all(|v| v.is_finite()) {
                positions.push([p[0] * scale, p[1] * scale, p[2] * scale]);
                colors.push(*c);
            }
        }
        let kept = positions.len() as u64;
        rec.log(
            format!("{entity}/points").as_str(),
            &Points3D::new(positions).with_colors(colors),
        )
        .map_err(|e| self.error(e))?;
        self.frames += 1;
        self.points += kept;
        Ok(())
    }

    /// Log the rig that discovery found as the static space `discovered_rig`:
    /// each camera's centre, labelled with its id, the channel most of its frames
    /// came from and its frame count, and its optical axis as an arrow. Returns
    /// the cameras logged (a camera with a non-finite pose is left out).
    pub fn log_discovered_rig(&mut self, rig: &DiscoveredRig) -> Result<usize, PipelineError> {
        let cameras: Vec<_> = rig
            .cameras
            .iter()
            .map(|camera| (camera, camera.rig_from_cam()))
            .filter(|(_, pose)| {
                pose.translation.vector.iter().all(|v| v.is_finite())
                    && pose.rotation.coords.iter().all(|v| v.is_finite())
            })
            .collect();
        if cameras.is_empty() {
            return Ok(0);
        }
        // Arrows a third of the rig's mean camera distance long (1 rig unit for one camera).
        let extent = cameras
            .iter()
            .map(|(_, pose)| pose.translation.vector.norm())
            .filter(|d| *d > 1e-9)
            .collect::<Vec<_>>();
        let extent = if extent.is_empty() {
            1.0
        } else {
            extent.iter().sum::<f64>() / extent.len() as f64
        };
        let mut centres = Vec::new();
        let mut axes = Vec::new();
        let mut labels = Vec::new();
        for (camera, pose) in &cameras {
            let c = pose.translation.vector;
            let axis = pose.rotation * nalgebra::Vector3::z() * (extent / 3.0);
            centres.push([c.x as f32, c.y as f32, c.z as f32]);
            axes.push([axis.x as f32, axis.y as f32, axis.z as f32]);
            labels.push(
                match (&camera.log_camera, camera.log_camera_share_percent) {
                    (Some(channel), Some(share)) => format!(
                        "cam {}: {channel} {share:.0}% ({} frames)",
                        camera.id, camera.frames
                    ),
                    _ => format!("cam {} ({} frames)", camera.id, camera.frames),
                },
            );
        }
        let rec = self.rec();
        rec.log_static("discovered_rig", &ViewCoordinates::RDF())
            .map_err(|e| self.error(e))?;
        rec.log_static(
            "discovered_rig/cameras",
            &Points3D::new(centres.clone())
                .with_labels(labels)
                .with_radii([(extent / 20.0) as f32]),
        )
        .map_err(|e| self.error(e))?;
        rec.log_static(
            "discovered_rig/optical_axes",
            &Arrows3D::from_vectors(axes).with_origins(centres),
        )
        .map_err(|e| self.error(e))?;
        Ok(cameras.len())
    }

    /// Flush the recording, close the file and rename it into place.
    pub fn finish(mut self) -> Result<(), PipelineError> {
        let rec = self.rec.take().expect("finish once");
        rec.flush_blocking().map_err(|e| self.error(e))?;
        // The last handle: dropping it closes the file sink (writes the footer, joins its thread).
        drop(rec);
        match self.file.take() {
            Some(file) => file.commit().map_err(|e| self.error(e)),
            None => Ok(()),
        }
    }
}

impl Drop for RrdSink {
    fn drop(&mut self) {
        // Close the recording before the unfinished file is removed.
        drop(self.rec.take());
        drop(self.file.take());
    }
}

impl WindowSink for RrdSink {
    fn window(&mut self, output: &WindowOutput<'_>) -> Result<(), PipelineError> {
        let decoded: BTreeMap<(usize, usize), &DecodedFrame> = output
            .cameras
            .frames
            .iter()
            .map(|f| ((f.timestep, f.camera), f))
            .collect();
        let images: BTreeMap<(usize, usize), _> = output
            .window
            .frames
            .iter()
            .map(|f| ((f.timestep, f.camera), (&f.colors, &f.letterbox)))
            .collect();
        let mut placed: Vec<_> = output.placed.iter().collect();
        placed.sort_by_key(|f| (f.timestep, f.camera));
        let mut trajectory_grew = None;
        for frame in placed {
            let Some(decoded) = decoded.get(&(frame.timestep, frame.camera)) else {
                continue;
            };
            let Some(entity) = self.entities.get(frame.camera).cloned() else {
                return Err(self.error(format!(
                    "frame of camera {} but only {} cameras",
                    frame.camera,
                    self.entities.len()
                )));
            };
            let world_from_cam = output.world_from_first * frame.world_from_cam;
            let image = images.get(&(frame.timestep, frame.camera)).copied();
            self.log_frame(
                &entity,
                frame.timestep,
                frame.timestamp_ns,
                &world_from_cam,
                decoded,
                image,
                frame.world_from_window.scale as f32,
            )?;
            if frame.camera == self.reference
                && self
                    .last_reference_timestep
                    .is_none_or(|t| frame.timestep > t)
            {
                let c = world_from_cam.translation.vector;
                self.trajectory.push([c.x as f32, c.y as f32, c.z as f32]);
                self.last_reference_timestep = Some(frame.timestep);
                trajectory_grew = Some((frame.timestep, frame.timestamp_ns));
            }
        }
        // Once per window, at the time of the newest reference frame.
        if let Some((timestep, timestamp_ns)) = trajectory_grew {
            let rec = self.rec();
            rec.set_timestamp_nanos_since_epoch("time", timestamp_ns.min(i64::MAX as u64) as i64);
            rec.set_time_sequence("timestep", timestep as i64);
            rec.log(
                "world/trajectory",
                &LineStrips3D::new([self.trajectory.clone()]),
            )
            .map_err(|e| self.error(e))?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Intrinsics;
    use crate::geometry::Sim3;
    use crate::pipeline::WindowCameras;
    use crate::rig::{Letterbox, RigWindow, WindowFrame};
    use crate::stitch::PlacedFrame;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};

    fn window_output_parts() -> (RigWindow, WindowCameras, Vec<PlacedFrame>) {
        let (w, h) = (8u32, 6u32);
        let letterbox = Letterbox::new(16, 12, w, h).unwrap();
        let intrinsics = Intrinsics::centered(16, 12, 10.0, 10.0);
        let mut frames = Vec::new();
        let mut decoded = Vec::new();
        let mut placed = Vec::new();
        for timestep in 0..2usize {
            for camera in 0..2usize {
                let timestamp_ns = 1_700_000_000_000_000_000 + timestep as u64 * 100_000_000;
                frames.push(WindowFrame {
                    camera,
                    timestep,
                    timestamp_ns,
                    image: vec![0.5; (3 * w * h) as usize],
                    valid: vec![1; (w * h) as usize],
                    letterbox,
                    source_intrinsics: Some(intrinsics.clone()),
                    model_intrinsics: Some(letterbox.intrinsics_to_model(&intrinsics)),
                    ref_from_cam_rig: None,
                    metadata: Default::default(),
                    colors: image::RgbImage::from_pixel(w, h, image::Rgb([200, 100, 50])),
                });
                decoded.push(DecodedFrame {
                    camera,
                    timestep,
                    timestamp_ns,
                    ref_from_cam: Isometry3::identity(),
                    intrinsics: intrinsics.clone(),
                    raymap_intrinsics: None,
                    rig_from_cam: None,
                    rig_intrinsics: None,
                    points_cam: vec![[0.0, 0.0, 1.0], [0.1, 0.0, 2.0], [f32::NAN, 0.0, 1.0]],
                    colors: vec![[255, 0, 0], [0, 255, 0], [0, 0, 255]],
                    confidence: vec![2.0, 1.0, 3.0],
                });
                placed.push(PlacedFrame {
                    camera,
                    timestep,
                    timestamp_ns,
                    world_from_cam: Isometry3::from_parts(
                        Translation3::new(camera as f64, 0.0, timestep as f64),
                        UnitQuaternion::identity(),
                    ),
                    window: 0,
                    world_from_window: Sim3::identity(),
                });
            }
        }
        let window = RigWindow {
            index: 0,
            first_timestep: 0,
            timesteps: vec![0, 1],
            frames,
        };
        let cameras = WindowCameras {
            window: 0,
            frames: decoded,
            metres_per_unit: None,
            metric: false,
            failures: Vec::new(),
            assumed_intrinsics: 0,
        };
        (window, cameras, placed)
    }

    #[test]
    fn writes_a_recording_and_renames_it_into_place() {
        let dir = tempfile::tempdir().unwrap();
        let dest = dir.path().join("tiny.rrd");
        let input = dir.path().join("in.mcap");
        std::fs::write(&input, b"not really an mcap").unwrap();
        let names = vec!["front".to_string(), "left".to_string()];
        let mut sink = RrdSink::create(
            &dest,
            &[&input],
            &names,
            0,
            true,
            ConfidenceFilter::AtLeast(1.5),
        )
        .unwrap();
        let (window, cameras, placed) = window_output_parts();
        sink.window(&WindowOutput {
            window: &window,
            cameras: &cameras,
            placed: &placed,
            world_from_first: Isometry3::identity(),
            model_s: 0.0,
            discovery: None,
        })
        .unwrap();
        // Two points per frame pass: one is below the threshold, one is NaN.
        assert_eq!(sink.counts(), (4, 4));
        assert_eq!(sink.trajectory.len(), 2);
        assert!(
            !dest.exists(),
            "only the temporary file exists before finish"
        );
        sink.finish().unwrap();
        let size = std::fs::metadata(&dest).unwrap().len();
        assert!(size > 0, "empty recording");
        let leftovers: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
            .filter(|n| n.ends_with(".partial"))
            .collect();
        assert!(leftovers.is_empty(), "{leftovers:?}");

        let rerun_cli = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/rerun");
        if rerun_cli.exists() {
            let out = std::process::Command::new(&rerun_cli)
                .args(["rrd", "verify"])
                .arg(&dest)
                .output()
                .unwrap();
            assert!(
                out.status.success(),
                "rerun rrd verify failed: {}{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            );
        }
    }

    #[test]
    fn logs_the_discovered_rig_as_its_own_space() {
        use crate::discovery::{DiscoveredCamera, DiscoveryConfig};
        let dir = tempfile::tempdir().unwrap();
        let dest = dir.path().join("rig.rrd");
        let mut sink = RrdSink::create(
            &dest,
            &[],
            &["front".into(), "left".into()],
            0,
            true,
            ConfidenceFilter::AtLeast(1.5),
        )
        .unwrap();
        let camera = |id: usize, translation: [f64; 3], channel: Option<&str>| DiscoveredCamera {
            id,
            frames: 10 + id,
            translation,
            rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
            focal_per_width: Some(0.8),
            rotation_spread_deg: 1.0,
            log_camera: channel.map(str::to_string),
            log_camera_share_percent: channel.map(|_| 96.0),
        };
        let rig = DiscoveredRig {
            cameras: vec![
                camera(0, [0.0, 0.0, 0.0], Some("front")),
                camera(1, [1.5, 0.0, -0.5], None),
                // A non-finite pose is left out, as in the MCAP.
                camera(2, [f64::NAN, 0.0, 0.0], Some("left")),
            ],
            metric: true,
            units: "metres".into(),
            windows: 3,
            channel_agreement_percent: Some(96.0),
            dropped_cameras: 0,
            absorbed_cameras: 0,
            frames: Vec::new(),
            clustering: DiscoveryConfig::default(),
        };
        assert_eq!(sink.log_discovered_rig(&rig).unwrap(), 2);
        sink.finish().unwrap();

        let python = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
        if !python.exists() {
            eprintln!("no .venv/bin/python: the recording's values are not read back");
            return;
        }
        let helper = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/rrd_rig3r.py");
        let out = std::process::Command::new(&python)
            .arg(&helper)
            .arg(&dest)
            .arg("/discovered_rig")
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let loaded: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let cameras = &loaded["/discovered_rig/cameras"]["values"];
        let positions = cameras["Points3D:positions"][0].as_array().unwrap();
        assert_eq!(positions.len(), 2, "{loaded}");
        assert_eq!(positions[1], serde_json::json!([1.5, 0.0, -0.5]));
        let labels = cameras["Points3D:labels"][0].as_array().unwrap();
        assert_eq!(labels[0], "cam 0: front 96% (10 frames)");
        assert_eq!(labels[1], "cam 1 (11 frames)");
        let axes = &loaded["/discovered_rig/optical_axes"]["values"]["Arrows3D:vectors"][0];
        // Identity rotations look along +z; a third of the mean distance (1.58 m) long.
        let axis = axes[1].as_array().unwrap();
        assert_eq!(axis[0], 0.0);
        assert!(
            (axis[2].as_f64().unwrap() - 1.5811 / 3.0).abs() < 1e-3,
            "{axes}"
        );
    }

    #[test]
    fn refuses_to_overwrite_an_input_and_cleans_up_without_finish() {
        let dir = tempfile::tempdir().unwrap();
        let input = dir.path().join("in.mcap");
        std::fs::write(&input, b"x").unwrap();
        assert!(RrdSink::create(
            &input,
            &[&input],
            &[],
            0,
            false,
            ConfidenceFilter::AtLeast(1.5)
        )
        .is_err());
        assert_eq!(std::fs::read(&input).unwrap(), b"x");

        let dest = dir.path().join("dropped.rrd");
        let sink = RrdSink::create(
            &dest,
            &[&input],
            &["a".into()],
            0,
            false,
            ConfidenceFilter::AtLeast(1.5),
        )
        .unwrap();
        drop(sink);
        assert!(!dest.exists());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}
