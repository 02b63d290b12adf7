//! Training windows from MCAP logs with ground truth, read with the same
//! loader as `rig3r eval` ([`GroundTruth`]): ego trajectory, extrinsics and
//! calibration give exact pose and rig raymaps; the lidar scans, projected
//! into each frame, give a sparse depth (pointmap targets only where a lidar
//! point lands; every other on-image pixel still has its raymap target).
//!
//! Each log is decoded once when the source is opened and every frame is
//! kept letterboxed at the model size as RGB8 (12 KB per frame at 64x64), so
//! a sample costs no decoding. Samples are a pure function of
//! `(seed, step, index)` like the synthetic ones, so resumed runs see the
//! same windows.

use std::path::{Path, PathBuf};

use image::RgbImage;
use nalgebra::Point3;

use super::augment::augment_image;
use super::config::SynthSampleConfig;
use super::sample::{
    sample_frame_count, shuffle, shuffle_and_assemble, window_slots, RenderedFrame, RenderedWindow,
    SampleFrame, SampleSource, SynthSource, TrainingSample,
};
use super::TrainError;
use crate::camera::Intrinsics;
use crate::eval::truth::GroundTruth;
use crate::log::LogReader;
use crate::model::ModelConfig;
use crate::rig::{reference_camera, Letterbox};
use crate::synth::scene::Rng;

/// The scans nearest in time to a frame that are projected into it: several
/// densify the sparse depth, and as the points are in the world, ego motion
/// between scan and frame does not matter for static geometry.
const LIDAR_SCANS_PER_FRAME: usize = 2;
/// Scans further than this from a frame's time are not used (ns): moving
/// objects would be too far from where the frame saw them.
const LIDAR_MAX_OFFSET_NS: u64 = 1_000_000_000;

/// Points nearer than this to the camera are ignored (m).
const MIN_LIDAR_DEPTH_M: f64 = 0.3;

/// One camera of a training log, frames letterboxed to the model size.
#[derive(Debug, Clone)]
struct LogCamera {
    name: String,
    /// Source calibration size -> model size.
    letterbox: Letterbox,
    model_intrinsics: Intrinsics,
    /// H×W, 1 on the source image.
    valid: Vec<u8>,
    /// Sorted by timestamp.
    frames: Vec<(u64, RgbImage)>,
}

impl LogCamera {
    /// The frame nearest to `t_ns`, if within `tolerance_ns`.
    fn nearest(&self, t_ns: u64, tolerance_ns: u64) -> Option<&(u64, RgbImage)> {
        let i = self.frames.partition_point(|(t, _)| *t < t_ns);
        [i.checked_sub(1), Some(i)]
            .into_iter()
            .flatten()
            .filter_map(|j| self.frames.get(j))
            .min_by_key(|(t, _)| t.abs_diff(t_ns))
            .filter(|(t, _)| t.abs_diff(t_ns) <= tolerance_ns)
    }
}

/// One log: its ground truth and its frames.
#[derive(Debug)]
struct TrainingLog {
    path: PathBuf,
    truth: GroundTruth,
    cameras: Vec<LogCamera>,
    reference: usize,
}

/// Training windows drawn from MCAP logs with ground truth.
#[derive(Debug)]
pub struct LogSource {
    logs: Vec<TrainingLog>,
    height: usize,
    width: usize,
    frames_per_sample: usize,
    config: SynthSampleConfig,
}

fn sample_error(path: &Path, why: impl std::fmt::Display) -> TrainError {
    TrainError::Sample(format!("{}: {why}", path.display()))
}

impl TrainingLog {
    fn open(path: &Path, height: usize, width: usize) -> Result<TrainingLog, TrainError> {
        let (truth, info, notes) = GroundTruth::load(path).map_err(|e| sample_error(path, e))?;
        for note in notes {
            tracing::warn!("{note}");
        }
        if truth.lidar_world.is_empty() {
            return Err(sample_error(
                path,
                "no lidar point clouds placed in the world: pointmap targets need them",
            ));
        }
        let mut cameras = Vec::with_capacity(info.cameras.len());
        for (index, camera) in info.cameras.iter().enumerate() {
            let intrinsics = truth.intrinsics[index].clone().ok_or_else(|| {
                sample_error(
                    path,
                    format!(
                        "camera {} has no calibration; training needs it",
                        camera.name
                    ),
                )
            })?;
            let letterbox = Letterbox::new(
                intrinsics.width,
                intrinsics.height,
                width as u32,
                height as u32,
            )?;
            let valid = (0..height as u32)
                .flat_map(|v| (0..width as u32).map(move |u| (u, v)))
                .map(|(u, v)| letterbox.is_valid_pixel(u, v) as u8)
                .collect();
            cameras.push(LogCamera {
                name: camera.name.clone(),
                letterbox,
                model_intrinsics: letterbox.intrinsics_to_model(&intrinsics),
                valid,
                frames: Vec::with_capacity(camera.frame_count as usize),
            });
        }
        let reader = LogReader::open(path).map_err(|e| sample_error(path, e))?;
        let mut skipped = 0usize;
        for frame in reader.frames().map_err(|e| sample_error(path, e))? {
            let Ok(frame) = frame else {
                skipped += 1;
                continue;
            };
            let camera = &info.cameras[frame.camera];
            let Some(intrinsics) = &truth.intrinsics[frame.camera] else {
                continue;
            };
            if (frame.image.width(), frame.image.height()) != (intrinsics.width, intrinsics.height)
            {
                tracing::warn!(
                    "{}: a {} frame is {}x{}, its calibration {}x{}; skipped",
                    path.display(),
                    camera.name,
                    frame.image.width(),
                    frame.image.height(),
                    intrinsics.width,
                    intrinsics.height
                );
                skipped += 1;
                continue;
            }
            let boxed = cameras[frame.camera].letterbox.apply(&frame.image)?;
            cameras[frame.camera]
                .frames
                .push((frame.timestamp_ns, boxed.colors));
        }
        if skipped > 0 {
            tracing::warn!("{}: {skipped} frames could not be used", path.display());
        }
        for camera in &mut cameras {
            camera.frames.sort_by_key(|(t, _)| *t);
        }
        let reference = reference_camera(&info.cameras);
        if cameras[reference].frames.is_empty() {
            return Err(sample_error(
                path,
                format!(
                    "reference camera {} has no readable frames",
                    cameras[reference].name
                ),
            ));
        }
        Ok(TrainingLog {
            path: path.to_path_buf(),
            truth,
            cameras,
            reference,
        })
    }

    /// Sparse z-depth of the lidar points near `t_ns` seen by a camera at
    /// `world_from_cam` (nearest point per pixel; infinite where none).
    fn lidar_depth(
        &self,
        camera: &LogCamera,
        world_from_cam: &nalgebra::Isometry3<f64>,
        t_ns: u64,
        height: usize,
        width: usize,
    ) -> Vec<f32> {
        let cam_from_world = world_from_cam.inverse();
        let mut depth = vec![f32::INFINITY; height * width];
        let mut scans: Vec<&(u64, Vec<Point3<f64>>)> = self
            .truth
            .lidar_world
            .iter()
            .filter(|(stamp, _)| stamp.abs_diff(t_ns) <= LIDAR_MAX_OFFSET_NS)
            .collect();
        scans.sort_by_key(|(stamp, _)| stamp.abs_diff(t_ns));
        for (_, points) in scans.into_iter().take(LIDAR_SCANS_PER_FRAME) {
            for point in points {
                let p: Point3<f64> = cam_from_world * point;
                if p.z < MIN_LIDAR_DEPTH_M {
                    continue;
                }
                let Some((x, y)) = camera.model_intrinsics.project(&p.coords) else {
                    continue;
                };
                if !(x >= 0.0 && y >= 0.0 && x < width as f64 && y < height as f64) {
                    continue;
                }
                let index = y as usize * width + x as usize;
                if camera.valid[index] != 0 {
                    depth[index] = depth[index].min(p.z as f32);
                }
            }
        }
        depth
    }
}

impl LogSource {
    /// Opens and decodes `paths` for a model of `model`'s input size.
    pub fn open(
        paths: &[PathBuf],
        model: &ModelConfig,
        frames_per_sample: usize,
        config: SynthSampleConfig,
    ) -> Result<LogSource, TrainError> {
        if paths.is_empty() {
            return Err(TrainError::Sample("no training logs given".into()));
        }
        let (height, width) = (model.image_height, model.image_width);
        let logs = paths
            .iter()
            .map(|p| TrainingLog::open(p, height, width))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(LogSource {
            logs,
            height,
            width,
            frames_per_sample,
            config,
        })
    }

    /// Phase 1 for logs: draws a log, cameras and timesteps from `rng` and
    /// gathers their frames and targets (rig order, not yet shuffled).
    pub fn gather_frames(&self, rng: &mut Rng) -> Result<RenderedWindow, TrainError> {
        let log = &self.logs[(rng.next_u64() % self.logs.len() as u64) as usize];
        let reference = &log.cameras[log.reference];
        let others: Vec<usize> = (0..log.cameras.len())
            .filter(|&c| c != log.reference && !log.cameras[c].frames.is_empty())
            .collect();
        let frames = sample_frame_count(rng, &self.config, self.frames_per_sample);
        let camera_count = 1 + (rng.next_u64() % (others.len() + 1).min(frames) as u64) as usize;
        let mut chosen = vec![log.reference];
        let mut pool = others;
        shuffle(rng, &mut pool);
        chosen.extend(pool.into_iter().take(camera_count - 1));
        chosen.sort_unstable();

        let ref_times: Vec<u64> = reference.frames.iter().map(|(t, _)| *t).collect();
        let period_ns = crate::rig::sync::median_period_ns(&ref_times).unwrap_or(100_000_000);
        let tolerance_ns = period_ns / 2;
        let timesteps = frames.div_ceil(chosen.len()).min(ref_times.len());
        let max_stride = if timesteps > 1 {
            ((ref_times.len() - 1) / (timesteps - 1)).max(1)
        } else {
            1
        };
        let stride = 1
            + (rng.next_u64() % (self.config.max_stride.max(1) as usize).min(max_stride) as u64)
                as usize;
        let span = (timesteps - 1) * stride;
        let start = (rng.next_u64() % (ref_times.len() - span) as u64) as usize;

        let slots = window_slots(rng, timesteps, &chosen, frames);

        let mut gathered = Vec::with_capacity(slots.len());
        for (timestep, camera_index) in slots {
            let camera = &log.cameras[camera_index];
            let trigger_ns = ref_times[start + timestep * stride];
            let Some((t_ns, image)) = camera.nearest(trigger_ns, tolerance_ns) else {
                continue;
            };
            let Some(world_from_cam) = log.truth.world_from_cam(camera_index, *t_ns) else {
                continue;
            };
            let mut image = image.clone();
            if self.config.augment {
                augment_image(&mut image, rng);
            }
            let pixels = self.height * self.width;
            let mut chw = vec![0f32; 3 * pixels];
            for (index, pixel) in image.pixels().enumerate() {
                if camera.valid[index] != 0 {
                    for c in 0..3 {
                        chw[c * pixels + index] = pixel[c] as f32 / 255.0;
                    }
                }
            }
            let depth = log.lidar_depth(camera, &world_from_cam, *t_ns, self.height, self.width);
            gathered.push(RenderedFrame {
                info: SampleFrame {
                    camera: camera_index,
                    timestep,
                    time_s: *t_ns as f64 * 1e-9,
                    world_from_cam,
                    base_from_cam: log.truth.base_from_cam[camera_index],
                    model_intrinsics: camera.model_intrinsics.clone(),
                },
                image: chw,
                valid: camera.valid.clone(),
                depth,
            });
        }
        if gathered.is_empty() {
            return Err(sample_error(
                &log.path,
                "no frame of the drawn window has a ground-truth pose",
            ));
        }
        // The reference camera's frame of the first timestep leads in rig
        // order, as in synthetic windows (shuffling then picks the reference).
        let names: Vec<&str> = chosen
            .iter()
            .map(|&c| log.cameras[c].name.as_str())
            .collect();
        Ok(RenderedWindow {
            frames: gathered,
            scene_seed: 0,
            description: format!(
                "log {} cameras {:?}, frames {}.. stride {stride}",
                log.path.display(),
                names,
                start
            ),
        })
    }
}

impl SampleSource for LogSource {
    fn sample(&self, seed: u64, step: u64, index: usize) -> Result<TrainingSample, TrainError> {
        // A stream distinct from the synthetic source's for the same triple.
        let mut rng = SynthSource::rng(seed ^ 0x4C4F_4753, step, index);
        let window = self.gather_frames(&mut rng)?;
        shuffle_and_assemble(&mut rng, window, &self.config, self.height, self.width)
    }

    fn describe(&self) -> String {
        let frames: usize = self
            .logs
            .iter()
            .flat_map(|l| l.cameras.iter().map(|c| c.frames.len()))
            .sum();
        format!(
            "{} logs with ground truth ({frames} frames), {} frames per sample at {}x{}",
            self.logs.len(),
            self.frames_per_sample,
            self.width,
            self.height
        )
    }
}

/// Logs for a fraction of the samples, synthetic windows for the rest; the
/// choice per sample is a pure function of `(seed, step, index)`.
pub struct MixedSource {
    pub synth: SynthSource,
    pub logs: LogSource,
    /// Probability that a sample comes from the logs.
    pub log_fraction: f64,
}

impl SampleSource for MixedSource {
    fn sample(&self, seed: u64, step: u64, index: usize) -> Result<TrainingSample, TrainError> {
        let mut rng = SynthSource::rng(seed ^ 0x4D49_5844, step, index);
        if rng.chance(self.log_fraction) {
            self.logs.sample(seed, step, index)
        } else {
            self.synth.sample(seed, step, index)
        }
    }

    fn describe(&self) -> String {
        format!(
            "{:.0}% {}; {:.0}% {}",
            100.0 * self.log_fraction,
            self.logs.describe(),
            100.0 * (1.0 - self.log_fraction),
            self.synth.describe()
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::render::render_view;
    use crate::synth::scene::Scene;
    use crate::synth::trajectory::{Trajectory, TrajectoryKind};
    use crate::synth::write::START_NS;
    use crate::synth::{synthesize, RigPreset, SynthConfig};

    fn model() -> ModelConfig {
        ModelConfig {
            image_height: 32,
            image_width: 48,
            ..ModelConfig::small()
        }
    }

    fn synth_log(dir: &Path, lidar_hz: f64) -> (PathBuf, SynthConfig) {
        let config = SynthConfig {
            rig: RigPreset::Five,
            seed: 4242,
            duration_s: 2.0,
            trajectory: TrajectoryKind::Curve,
            lidar_hz,
            ..SynthConfig::default()
        };
        let path = dir.join("train.mcap");
        synthesize(&config, &path, |_, _| {}).expect("synthesize");
        (path, config)
    }

    #[test]
    fn log_samples_carry_the_logs_ground_truth() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (path, synth) = synth_log(dir.path(), 5.0);
        let cfg = model();
        let source = LogSource::open(
            std::slice::from_ref(&path),
            &cfg,
            6,
            SynthSampleConfig::default(),
        )
        .expect("open");
        assert!(
            source.describe().contains("1 logs"),
            "{}",
            source.describe()
        );
        let trajectory = Trajectory::new(synth.trajectory, synth.speed_mps, synth.seed);
        let scene = Scene::generate(synth.seed, &trajectory, synth.duration_s);
        let (h, w) = (cfg.image_height, cfg.image_width);
        let mut depth_errors = Vec::new();
        let mut multi_camera = 0;
        for step in 0..6 {
            let sample = source.sample(3, step, 0).expect("sample");
            let n = sample.frame_count();
            assert!((1..=6).contains(&n), "{n} frames");
            if sample
                .frames
                .iter()
                .any(|f| f.camera != sample.frames[0].camera)
            {
                multi_camera += 1;
            }
            let reference = &sample.frames[0];
            for (i, frame) in sample.frames.iter().enumerate() {
                // Rig centres are the extrinsics relative to the reference camera, / z̄.
                let rig_from_cam = reference.base_from_cam.inverse() * frame.base_from_cam;
                let centre = rig_from_cam.translation.vector / sample.mean_depth;
                for k in 0..3 {
                    assert!((sample.rig_centres[i * 3 + k] as f64 - centre[k]).abs() < 1e-5);
                }
                // Lidar depth against the depth the scene renders at the same pixels.
                let time_s = frame.time_s - START_NS as f64 * 1e-9;
                let rendered = render_view(
                    &scene,
                    &frame.model_intrinsics,
                    &frame.world_from_cam,
                    time_s,
                );
                for p in 0..h * w {
                    let index = i * h * w + p;
                    if sample.point_mask[index] == 0.0 {
                        continue;
                    }
                    let point = Point3::new(
                        sample.pointmap[index * 3] as f64,
                        sample.pointmap[index * 3 + 1] as f64,
                        sample.pointmap[index * 3 + 2] as f64,
                    ) * sample.mean_depth;
                    let cam_from_ref = frame.world_from_cam.inverse() * reference.world_from_cam;
                    let z = (cam_from_ref * point).z;
                    let truth = rendered.depth[p] as f64;
                    if truth.is_finite() {
                        depth_errors.push((z - truth).abs() / truth);
                    }
                }
            }
            // The reference frame's pose rays are its own camera's rays.
            for v in 0..h as u32 {
                for u in 0..w as u32 {
                    let ray = reference.model_intrinsics.pixel_ray(u, v);
                    let index = (v as usize * w + u as usize) * 3;
                    for k in 0..3 {
                        assert!((sample.pose_directions[index + k] as f64 - ray[k]).abs() < 1e-5);
                    }
                }
            }
            // The same triple gives the same sample (resumable runs).
            let again = source.sample(3, step, 0).expect("sample again");
            assert_eq!(again.images, sample.images);
            assert_eq!(again.pointmap, sample.pointmap);
        }
        assert!(multi_camera > 0, "no sample had more than one camera");
        assert!(
            depth_errors.len() > 100,
            "only {} lidar pixels in 6 samples",
            depth_errors.len()
        );
        depth_errors.sort_by(f64::total_cmp);
        let median = depth_errors[depth_errors.len() / 2];
        assert!(median < 0.05, "median relative lidar depth error {median}");
    }

    #[test]
    fn logs_without_lidar_or_calibration_are_refused_by_name() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (path, _) = synth_log(dir.path(), 0.0);
        let err = LogSource::open(
            std::slice::from_ref(&path),
            &model(),
            6,
            SynthSampleConfig::default(),
        )
        .expect_err("no lidar");
        let text = err.to_string();
        assert!(
            text.contains("train.mcap") && text.contains("lidar"),
            "{text}"
        );
        let err =
            LogSource::open(&[], &model(), 6, SynthSampleConfig::default()).expect_err("no logs");
        assert!(err.to_string().contains("no training logs"), "{err}");
    }

    #[test]
    fn mixed_source_draws_from_both() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (path, _) = synth_log(dir.path(), 5.0);
        let cfg = model();
        let mixed = MixedSource {
            synth: SynthSource::new(&cfg, 4, SynthSampleConfig::default()),
            logs: LogSource::open(&[path], &cfg, 4, SynthSampleConfig::default()).expect("open"),
            log_fraction: 0.5,
        };
        let from_logs = (0..16)
            .map(|step| mixed.sample(1, step, 0).expect("sample"))
            .filter(|s| s.description.starts_with("log "))
            .count();
        assert!((1..16).contains(&from_logs), "{from_logs} of 16 from logs");
    }
}
