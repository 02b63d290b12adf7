//! Render a synthetic rig drive and write it as an MCAP log with ground truth.

use std::path::Path;

use image::RgbImage;
use nalgebra::Isometry3;
use rayon::prelude::*;

use super::render::render_view;
use super::rigs::{CameraSpec, RigPreset};
use super::scene::Scene;
use super::trajectory::{Trajectory, TrajectoryKind};
use crate::log::messages::WireEncoding;
use crate::log::write::{MessageType, TransformRecord, TypedWriter};
use crate::util::atomic_file::AtomicFile;

/// Log start time: a fixed, realistic epoch so logs are reproducible.
pub const START_NS: u64 = 1_700_000_000_000_000_000;
pub const BASE_FRAME: &str = "base_link";
pub const WORLD_FRAME: &str = "world";
pub const LIDAR_FRAME: &str = "lidar_top";
pub const LIDAR_TOPIC: &str = "/lidar/points";

/// Everything that determines a synthetic log.
#[derive(Debug, Clone)]
pub struct SynthConfig {
    pub rig: RigPreset,
    pub seed: u64,
    pub duration_s: f64,
    pub fps: f64,
    pub trajectory: TrajectoryKind,
    pub speed_mps: f64,
    pub encoding: WireEncoding,
    /// Image size scale of the rig preset (1.0 = the preset's small default sizes).
    pub resolution_scale: f64,
    /// Largest camera trigger skew in ms; None keeps the preset's lidar-sweep skews.
    pub max_trigger_skew_ms: Option<f64>,
    /// Lidar scans per second (0 disables the ground-truth point cloud).
    pub lidar_hz: f64,
    pub jpeg_quality: u8,
    /// Write camera calibration messages.
    pub calibration: bool,
    /// Write static camera extrinsics on /tf_static.
    pub extrinsics: bool,
    /// Keep every JPEG and rendered image in the manifest (tests).
    pub keep_images: bool,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            rig: RigPreset::Five,
            seed: 0,
            duration_s: 2.0,
            fps: 10.0,
            trajectory: TrajectoryKind::Straight,
            speed_mps: 10.0,
            encoding: WireEncoding::Protobuf,
            resolution_scale: 1.0,
            max_trigger_skew_ms: None,
            lidar_hz: 2.0,
            jpeg_quality: 90,
            calibration: true,
            extrinsics: true,
            keep_images: false,
        }
    }
}

/// One written camera frame.
#[derive(Debug, Clone)]
pub struct SynthFrame {
    pub camera: usize,
    pub timestamp_ns: u64,
    pub world_from_cam: Isometry3<f64>,
    /// Present with `keep_images`.
    pub jpeg: Option<Vec<u8>>,
    pub rendered: Option<RgbImage>,
}

/// What was written: the ground truth a reader must recover.
#[derive(Debug, Clone)]
pub struct SynthManifest {
    pub cameras: Vec<CameraSpec>,
    pub frames: Vec<SynthFrame>,
    pub ego: Vec<(u64, Isometry3<f64>)>,
    pub lidar_clouds: usize,
    pub lidar_points: usize,
    pub base_from_lidar: Isometry3<f64>,
}

#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    #[error("invalid synth option: {0}")]
    Invalid(String),
    #[error("{0}")]
    Io(#[from] std::io::Error),
    #[error("writing MCAP: {0}")]
    Mcap(#[from] mcap::McapError),
    #[error("encoding JPEG: {0}")]
    Jpeg(#[from] image::ImageError),
}

pub fn camera_topic(camera: &CameraSpec) -> String {
    format!("/camera/{}/compressed", camera.name)
}

pub fn calibration_topic(camera: &CameraSpec) -> String {
    format!("/camera/{}/camera_info", camera.name)
}

/// Cameras of the configured rig with the configured trigger skew.
pub fn rig_cameras(config: &SynthConfig) -> Vec<CameraSpec> {
    let mut cameras = config.rig.cameras(config.resolution_scale);
    if let Some(max_ms) = config.max_trigger_skew_ms {
        let largest = cameras
            .iter()
            .map(|c| c.trigger_skew_ns.unsigned_abs())
            .max()
            .unwrap_or(0);
        for camera in &mut cameras {
            camera.trigger_skew_ns = if largest == 0 {
                0
            } else {
                (camera.trigger_skew_ns as f64 / largest as f64 * max_ms * 1e6).round() as i64
            };
        }
    }
    cameras
}

fn validate(config: &SynthConfig) -> Result<(), SynthError> {
    let positive = |v: f64| v.is_finite() && v > 0.0;
    if !positive(config.duration_s) || config.duration_s > 3600.0 {
        return Err(SynthError::Invalid(format!(
            "duration {} s must be in (0, 3600]",
            config.duration_s
        )));
    }
    if !positive(config.fps) || config.fps > 100.0 {
        return Err(SynthError::Invalid(format!(
            "fps {} must be in (0, 100]",
            config.fps
        )));
    }
    if !(config.speed_mps.is_finite() && (0.0..=60.0).contains(&config.speed_mps)) {
        return Err(SynthError::Invalid(format!(
            "speed {} m/s must be in [0, 60]",
            config.speed_mps
        )));
    }
    if !positive(config.resolution_scale) || config.resolution_scale > 8.0 {
        return Err(SynthError::Invalid(format!(
            "resolution scale {} must be in (0, 8]",
            config.resolution_scale
        )));
    }
    if !(config.lidar_hz.is_finite() && config.lidar_hz >= 0.0) {
        return Err(SynthError::Invalid(format!(
            "lidar rate {} Hz must be >= 0",
            config.lidar_hz
        )));
    }
    if let Some(skew) = config.max_trigger_skew_ms {
        let period_ms = 1000.0 / config.fps;
        if !(skew.is_finite() && skew >= 0.0 && skew < period_ms / 2.0) {
            return Err(SynthError::Invalid(format!(
                "trigger skew {skew} ms must be in [0, half the frame period = {} ms)",
                period_ms / 2.0
            )));
        }
    }
    Ok(())
}

/// Render and write a synthetic log to `out` (atomically). `on_timestep` is called after each
/// rig timestep with (done, total) for progress reporting.
pub fn synthesize(
    config: &SynthConfig,
    out: &Path,
    mut on_timestep: impl FnMut(usize, usize),
) -> Result<SynthManifest, SynthError> {
    validate(config)?;
    let cameras = rig_cameras(config);
    let trajectory = Trajectory::new(config.trajectory, config.speed_mps, config.seed);
    let scene = Scene::generate(config.seed, &trajectory, config.duration_s);
    let (atomic, file) = AtomicFile::create(out, &[])?;
    let mut writer = TypedWriter::new(file, config.encoding)?;

    let image_channels: Vec<u16> = cameras
        .iter()
        .map(|c| writer.channel(&camera_topic(c), MessageType::CompressedImage))
        .collect::<Result<_, _>>()?;
    let calibration_channels: Vec<u16> = if config.calibration {
        cameras
            .iter()
            .map(|c| writer.channel(&calibration_topic(c), MessageType::Calibration))
            .collect::<Result<_, _>>()?
    } else {
        Vec::new()
    };
    let tf_static = writer.channel("/tf_static", MessageType::Transforms)?;
    let tf = writer.channel("/tf", MessageType::Transforms)?;
    let lidar_channel = if config.lidar_hz > 0.0 {
        Some(writer.channel(LIDAR_TOPIC, MessageType::PointCloud)?)
    } else {
        None
    };
    let base_from_lidar = super::rigs::base_from_lidar();

    // Static transforms first, as recorders do.
    let mut statics: Vec<TransformRecord> = Vec::new();
    if config.extrinsics {
        statics.extend(cameras.iter().map(|c| TransformRecord {
            stamp_ns: START_NS,
            parent: BASE_FRAME,
            child: &c.frame_id,
            parent_from_child: c.base_from_cam,
        }));
    }
    statics.push(TransformRecord {
        stamp_ns: START_NS,
        parent: BASE_FRAME,
        child: LIDAR_FRAME,
        parent_from_child: base_from_lidar,
    });
    writer.transforms(tf_static, START_NS, &statics)?;

    let period_ns = (1e9 / config.fps).round() as u64;
    let timesteps = ((config.duration_s * config.fps).floor() as usize).max(1);
    let lidar_every = if config.lidar_hz > 0.0 {
        (config.fps / config.lidar_hz).round().max(1.0) as usize
    } else {
        0
    };
    let mut manifest = SynthManifest {
        cameras: cameras.clone(),
        frames: Vec::new(),
        ego: Vec::new(),
        lidar_clouds: 0,
        lidar_points: 0,
        base_from_lidar,
    };
    let time_s = |ns: u64| (ns - START_NS) as f64 * 1e-9;
    for step in 0..timesteps {
        // Skews may be negative; start one period in so every timestamp is after START_NS.
        let nominal_ns = START_NS + period_ns + step as u64 * period_ns;
        let trigger_ns: Vec<u64> = cameras
            .iter()
            .map(|c| nominal_ns.saturating_add_signed(c.trigger_skew_ns))
            .collect();
        let views: Vec<(Isometry3<f64>, RgbImage, Vec<u8>)> = cameras
            .par_iter()
            .zip(trigger_ns.par_iter())
            .map(|(camera, &t_ns)| {
                let world_from_cam =
                    trajectory.world_from_base(time_s(t_ns)) * camera.base_from_cam;
                let view = render_view(&scene, &camera.intrinsics, &world_from_cam, time_s(t_ns));
                let mut jpeg = Vec::new();
                image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, config.jpeg_quality)
                    .encode_image(&view.rgb)?;
                Ok((world_from_cam, view.rgb, jpeg))
            })
            .collect::<Result<_, image::ImageError>>()?;

        // Ground-truth ego pose at every distinct trigger time, so each frame's pose is exact.
        let mut ego_times = trigger_ns.clone();
        ego_times.push(nominal_ns);
        ego_times.sort_unstable();
        ego_times.dedup();
        for &t_ns in &ego_times {
            let world_from_base = trajectory.world_from_base(time_s(t_ns));
            writer.transforms(
                tf,
                t_ns,
                &[TransformRecord {
                    stamp_ns: t_ns,
                    parent: WORLD_FRAME,
                    child: BASE_FRAME,
                    parent_from_child: world_from_base,
                }],
            )?;
            manifest.ego.push((t_ns, world_from_base));
        }
        for (camera_index, (camera, (world_from_cam, rgb, jpeg))) in
            cameras.iter().zip(views).enumerate()
        {
            let t_ns = trigger_ns[camera_index];
            if config.calibration {
                writer.calibration(
                    calibration_channels[camera_index],
                    t_ns,
                    &camera.frame_id,
                    &camera.intrinsics,
                )?;
            }
            writer.compressed_image(
                image_channels[camera_index],
                t_ns,
                &camera.frame_id,
                "jpeg",
                &jpeg,
            )?;
            manifest.frames.push(SynthFrame {
                camera: camera_index,
                timestamp_ns: t_ns,
                world_from_cam,
                jpeg: config.keep_images.then_some(jpeg),
                rendered: config.keep_images.then_some(rgb),
            });
        }
        if let Some(channel) = lidar_channel {
            if step % lidar_every == 0 {
                let world_from_lidar =
                    trajectory.world_from_base(time_s(nominal_ns)) * base_from_lidar;
                let points = scene.lidar_points(
                    &world_from_lidar,
                    time_s(nominal_ns),
                    config.seed ^ step as u64,
                );
                writer.point_cloud(channel, nominal_ns, LIDAR_FRAME, &points)?;
                manifest.lidar_clouds += 1;
                manifest.lidar_points += points.len();
            }
        }
        on_timestep(step + 1, timesteps);
    }
    let file = writer.finish()?;
    file.into_inner().map_err(|e| e.into_error())?.sync_all()?;
    atomic.commit()?;
    Ok(manifest)
}
