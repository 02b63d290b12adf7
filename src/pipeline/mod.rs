//! `process`: the main job. Log → rig windows → model → cameras → stitched
//! trajectory → a new MCAP with the input's channels plus /rig3r/ results.
//!
//! Everything streams: frames are decoded as the log is read, windows are
//! cut as timesteps complete, and each window's new frames are written as
//! soon as it is aligned, so memory stays flat however long the log is.

pub mod calibration;
pub mod decode;
pub mod ego_gain;
pub mod estimated_rig;
pub mod photometric;
pub mod predict;
pub mod rigid;
pub mod self_calibration;
#[cfg(test)]
mod test_util;

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::Instant;

use nalgebra::{Isometry3, Vector3};
use serde::Serialize;

use crate::discovery::{DiscoveredRig, DiscoveryConfig, RigDiscovery, WindowDiscovery};
use crate::log::{LogInfo, LogReader};
use crate::out::{ConfidenceFilter, OutputCamera, OutputFrame, OutputWriter, RigPose};
use crate::rig::{
    reference_camera, MetadataSelection, RigGeometry, RigStream, RigWindow, SyncConfig,
    Synchronizer, WindowConfig, WindowPlan, Windower,
};
use crate::stitch::{PlacedFrame, Stitcher, WindowAlignment, WindowFramePose, WindowPoses};
pub use calibration::{RigCalibration, RigCalibrationEstimator};
pub use decode::{decode_window, DecodedFrame, WindowCameras};
pub use ego_gain::EgoGain;
pub use predict::{GroundTruthPredictor, LoadedModel, ModelPredictor, WindowPredictor};
use rigid::PhotoDepth;
pub use self_calibration::SelfCalibration;

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error("{0}")]
    Log(#[from] crate::log::LogError),
    #[error("{0}")]
    Rig(#[from] crate::rig::RigError),
    #[error("{0}")]
    Output(#[from] crate::out::OutputError),
    #[error("{0}")]
    Input(String),
    #[error("model: {0}")]
    Model(String),
    #[error("internal error: {0}")]
    Internal(String),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// What `process` is asked to do.
#[derive(Debug, Clone, Default)]
pub struct ProcessOptions {
    /// Metadata fields the model gets; None: all with calibration, none without.
    pub metadata: Option<MetadataSelection>,
    pub window: WindowConfig,
    pub sync: SyncConfig,
    /// Which points go into the output clouds.
    pub point_filter: ConfidenceFilter,
    /// Model name and config as recorded in the output.
    pub model_name: String,
    /// Whether the cameras of each timestep are placed as one rigid body.
    pub rigid_rig: RigidRig,
    /// How far the fused rig trajectory is stretched (the model directory's `ego_gain.json`).
    pub ego_gain: EgoGain,
    /// Whether each calibrated window's trajectory length is chosen from its images.
    pub ego_length: EgoLength,
    /// Height (metres) of the road in the log's base frame, for
    /// `EgoLength::Ground`: 0 when the base frame is on the road
    /// (base_footprint), e.g. -0.3 for a base_link at the rear axle 0.3 m up.
    pub road_z_m: f64,
    /// Whether poses are refined by their images (metadata-free windows'
    /// trajectories, calibrated rigs' turn).
    pub pose_refinement: PoseRefinement,
    /// Clustering of rig discovery (runs without rig metadata); a model's
    /// own comes from its directory ([`DiscoveryConfig::for_model_dir`]).
    pub discovery: DiscoveryConfig,
    /// A rig calibration discovered by an earlier pass, in place of the
    /// log's (`self_calibration`): the model then gets it as rig metadata.
    pub self_calibration: Option<SelfCalibration>,
}

/// Whether poses are moved to where the frames' images agree best: those of
/// windows the model saw without metadata (`photometric::refine_window_poses`)
/// and the turn of a calibrated rig (`photometric::best_yaw_rate`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum PoseRefinement {
    /// The model's poses as they are.
    Off,
    /// Centres are searched for the best correlation of each image with
    /// every other frame's through the model's depth; the model's
    /// rotations stay. With a rig estimated by channel
    /// (`RigidRig::Estimated`, `--metadata none`) each timestep's rig moves
    /// as one after the rig is estimated, from three starts
    /// (`photometric::TRAJECTORY_STARTS`); otherwise each frame moves on its
    /// own. Held out it lifts the written metadata-free poses from 22.9 to
    /// 50.6 mAA@30 (docs/design-notes.md, "Metadata-free poses from the
    /// images"). A calibrated window is turned about the vertical (its
    /// base frame's, else its cameras' shared up,
    /// `rigid::level_cameras_up`) at the yaw rate its images choose
    /// (`rigid::fuse_rig_timesteps`): held out Calib 93.7 to 94.8
    /// (docs/design-notes.md, "The rig's turn from the images"). In every
    /// calibrated window, steps between timesteps whose cameras see their
    /// images again stand still (length 0, no turn; `photometric::step_motion`,
    /// a run of them end to end too; with `EgoLength::Images` or `Ground`
    /// also when refinement is off).
    #[default]
    Images,
}

/// How long a calibrated window's fused rig trajectory is made (its
/// direction is the model's).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum EgoLength {
    /// The model's ego gain (`ego_gain.json`), the same for every window.
    Gain,
    /// Per window, the stretch that makes frames of different timesteps
    /// agree best in the images through the model's depth
    /// (`photometric::best_stretch`); the ego gain where the images do not
    /// settle it. The trajectory then agrees with the points (sharper
    /// clouds), but inherits the model's depth scale error: on the held-out
    /// set its poses score lower than the gain's (docs/design-notes.md).
    Images,
    /// As `Images`, with each pixel's depth where its ray meets a flat road
    /// instead of the model's: the calibration says how high each camera
    /// sits above the base frame, whose z = 0 is taken for the road
    /// (REP 105's base_footprint; [`ProcessOptions::road_z_m`] moves it).
    /// Only pixels looking at least `photometric::GROUND_MIN_DEPRESSION_DEG`
    /// down are compared, and the window's points are scaled so that the
    /// model's own road lies there too (`rigid::ground_depth_scale`). Then
    /// each step between timesteps gets its own length from the road
    /// (`photometric::best_step_factors`): the model's steps barely follow
    /// the true ones; each then held to a speed the car reaches from the
    /// window before's (`rigid::fuse_rig_timesteps`). The default since 2026-12-23: held out Calib 94.8
    /// (gain) to 96.2, the sample log 73.1 to 92.1 (docs/design-notes.md,
    /// "Step lengths from the road"). Where the base frame is unknown (no
    /// extrinsics, or a rig discovered by a first pass) or the images do not
    /// settle a length, the ego gain's.
    #[default]
    Ground,
}

/// How the cameras of one timestep are tied together.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RigidRig {
    /// Every camera keeps its own pose estimate.
    Off,
    /// Where the model was given the rig calibration (a metric window),
    /// each timestep's cameras are placed from one fused rig pose
    /// (`rigid::fuse_rig_timesteps`); other windows keep the model's poses.
    Calibrated,
    /// As `Calibrated`, and a window without calibration is placed from
    /// per-timestep rig poses and per-channel mountings estimated from its
    /// own poses (`estimated_rig::fuse_estimated_rig`).
    #[default]
    Estimated,
}

/// Seconds spent per stage.
#[derive(Debug, Clone, Default, Serialize)]
pub struct StageTimes {
    pub demux_s: f64,
    pub preprocess_s: f64,
    pub model_s: f64,
    pub decode_s: f64,
    /// Pose refinement by the images (`PoseRefinement::Images`).
    pub refine_s: f64,
    pub stitch_s: f64,
    pub write_s: f64,
    pub total_s: f64,
}

impl StageTimes {
    /// (stage, seconds, share of the total) rows.
    pub fn shares(&self) -> Vec<(&'static str, f64, f64)> {
        let total = self.total_s.max(1e-12);
        [
            ("demux", self.demux_s),
            ("preprocess", self.preprocess_s),
            ("model", self.model_s),
            ("decode", self.decode_s),
            ("refine", self.refine_s),
            ("stitch", self.stitch_s),
            ("write", self.write_s),
        ]
        .into_iter()
        .map(|(name, s)| (name, s, s / total))
        .collect()
    }
}

/// The run's report (also written as MCAP metadata and `--report` JSON).
#[derive(Debug, Clone, Serialize)]
pub struct ProcessReport {
    pub input: String,
    pub output: String,
    pub model: String,
    pub model_config: crate::model::ModelConfig,
    pub metadata: String,
    pub metadata_reason: String,
    pub reference_camera: String,
    pub cameras: Vec<String>,
    pub window_plan: WindowPlan,
    pub sync: Vec<String>,
    pub windows: usize,
    pub frames_in_log: u64,
    pub frames_posed: u64,
    /// Frame poses placed from their timestep's fused rig pose (rig metadata, metric window;
    /// counted once per window, so frames of overlapping windows count more than once).
    pub rig_fused_frames: u64,
    /// Frame poses placed from a rig estimated from the window's own poses (no calibration
    /// given; counted as `rig_fused_frames` is).
    pub estimated_rig_frames: u64,
    /// The stretch of the fused rig trajectories (`EgoGain`).
    pub ego_gain: EgoGain,
    /// How calibrated windows' trajectory lengths were chosen.
    pub ego_length: EgoLength,
    /// Calibrated windows whose trajectory length the images chose (the rest used the gain).
    pub photometric_windows: usize,
    /// The median of those windows' stretches.
    pub photometric_stretch_median: Option<f64>,
    /// With `EgoLength::Ground`: windows whose points were scaled so the
    /// model's road lies at the calibrated camera height, and the median factor.
    pub ground_scaled_windows: usize,
    pub ground_depth_scale_median: Option<f64>,
    /// With `EgoLength::Ground`: steps between timesteps of calibrated windows
    /// whose own length the road's images were asked for, and those they set.
    pub road_steps: usize,
    pub road_steps_set: usize,
    /// Steps between timesteps of those windows then held to a speed a car
    /// reaches from the window before's (docs/design-notes.md, "Speed
    /// carried between windows").
    pub road_steps_held: usize,
    /// Steps between timesteps whose images say the rig stood still, placed
    /// at length 0: in calibrated windows, and in windows placed as a rig
    /// by channel (`--metadata none`).
    pub still_steps: usize,
    /// Steps between timesteps of turned windows whose own turn the images
    /// were asked for, and those they set.
    pub turn_steps: usize,
    pub turn_steps_set: usize,
    /// Calibrated windows whose rig the images turned (`--pose-refinement
    /// images`), and the median of their yaw rates' sizes (deg/s).
    pub turned_windows: usize,
    pub yaw_rate_median_deg_s: Option<f64>,
    /// Whether metadata-free windows' poses were refined by their images, in
    /// how many windows, and how many frames moved there.
    pub pose_refinement: PoseRefinement,
    pub refined_windows: usize,
    pub refined_frames: u64,
    /// Whether poses and points are in metres (from the rig calibration) or up to scale.
    pub metric: bool,
    pub scale_note: String,
    pub alignment: Vec<WindowAlignment>,
    pub rig_calibration: RigCalibration,
    /// The rig discovered from the predicted rig raymaps, with each frame's camera, when the
    /// model was not given the rig (metadata without `rig`).
    pub discovered_rig: Option<DiscoveredRig>,
    /// The calibration a first pass discovered and this run was given (two-pass runs).
    pub self_calibration: Option<SelfCalibration>,
    pub warnings: Vec<String>,
    pub times: StageTimes,
    pub images_per_s: f64,
    pub peak_rss_mb: Option<f64>,
}

/// Rig-frame pose of each camera from the nominal calibration, when every piece is there.
fn nominal_rig(info: &LogInfo, reference: usize) -> Option<RigGeometry> {
    let rig = RigGeometry::from_cameras(&info.cameras, reference);
    rig.ref_from_cam.iter().any(|p| p.is_some()).then_some(rig)
}

/// A short-lived summary of the most recent placed poses, for rig poses of timesteps whose
/// reference camera frame is missing.
fn world_from_rig(
    placed: &[(usize, usize, Isometry3<f64>)],
    timestep: usize,
    reference: usize,
    rig: Option<&RigGeometry>,
    metric: bool,
) -> Option<Isometry3<f64>> {
    let at: Vec<&(usize, usize, Isometry3<f64>)> =
        placed.iter().filter(|(t, _, _)| *t == timestep).collect();
    if let Some((_, _, world_from_ref)) = at.iter().find(|(_, c, _)| *c == reference) {
        return Some(*world_from_ref);
    }
    // Only a metric world can use the metric mounting of another camera.
    let rig = rig.filter(|_| metric)?;
    at.iter().find_map(|(_, camera, world_from_cam)| {
        let ref_from_cam = rig.ref_from_cam.get(*camera)?.as_ref()?;
        Some(world_from_cam * ref_from_cam.inverse())
    })
}

/// What one window produced, for callers that score or collect results in memory.
pub struct WindowOutput<'a> {
    pub window: &'a RigWindow,
    pub cameras: &'a WindowCameras,
    /// Frames this window placed in the world (the stitcher's, before the z-up turn).
    pub placed: &'a [PlacedFrame],
    /// The turn applied to every placed pose for the output (world = world_from_first · placed).
    pub world_from_first: Isometry3<f64>,
    /// Seconds the predictor took on this window.
    pub model_s: f64,
    /// This window's rig discovery, when the run discovers the rig.
    pub discovery: Option<&'a WindowDiscovery>,
}

/// Receives every window of a run as it completes (see [`process_with_sink`]).
pub trait WindowSink {
    fn window(&mut self, output: &WindowOutput<'_>) -> Result<(), PipelineError>;
    /// Whether the sink keeps what it is given. A run that keeps an earlier
    /// pass as its result (`process_self_calibrated`'s fallback) runs that
    /// pass again for a sink that does, since the sink saw none of it.
    fn keeps_windows(&self) -> bool {
        true
    }
}

/// No sink.
impl WindowSink for () {
    fn window(&mut self, _: &WindowOutput<'_>) -> Result<(), PipelineError> {
        Ok(())
    }
    fn keeps_windows(&self) -> bool {
        false
    }
}

/// Run the whole job. `on_window` is called after each window with (done, estimated total).
pub fn process(
    input: &Path,
    output: &Path,
    predictor: &mut dyn WindowPredictor,
    options: &ProcessOptions,
    on_window: impl FnMut(usize, usize),
) -> Result<ProcessReport, PipelineError> {
    process_with_sink(input, output, predictor, options, on_window, &mut ())
}

/// A log scanned once (channels, cameras, calibration), for a caller that
/// looks at it before it picks the model: [`process_scanned_with_sink`]
/// then does not read the log a second time to learn the same.
pub struct ScannedLog {
    pub reader: LogReader,
    /// When the scan began: the run's total time counts from here.
    pub started: Instant,
    /// Seconds the scan took (the report's demux stage).
    pub scan_s: f64,
}

impl ScannedLog {
    pub fn open(input: &Path) -> Result<ScannedLog, PipelineError> {
        let started = Instant::now();
        let reader = LogReader::open(input)?;
        Ok(ScannedLog {
            reader,
            started,
            scan_s: started.elapsed().as_secs_f64(),
        })
    }
}

/// [`process`], also handing every window's decoded cameras and placed frames to `sink`.
pub fn process_with_sink(
    input: &Path,
    output: &Path,
    predictor: &mut dyn WindowPredictor,
    options: &ProcessOptions,
    on_window: impl FnMut(usize, usize),
    sink: &mut dyn WindowSink,
) -> Result<ProcessReport, PipelineError> {
    let scanned = ScannedLog::open(input)?;
    process_scanned_with_sink(scanned, output, predictor, options, on_window, sink)
}

/// Which pass of [`process_self_calibrated`] a progress report is from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pass {
    /// No metadata: discovering the rig.
    Discovery,
    /// The model given the discovered rig; this pass writes the output.
    Calibrated,
    /// No calibration could be made of the first pass: it runs again, into
    /// the output, for a sink that keeps windows (it saw none of the first).
    DiscoveryAgain,
}

/// Two passes for a log without a rig calibration. The first runs
/// `discoverer` without metadata and discovers the rig; the second runs
/// `predictor` with every frame's channel and timestamp and the discovered
/// mountings as rig metadata (`self_calibration`), and writes `output`. Where
/// no calibration can be made of the first pass (a channel without frames,
/// say), its own output is kept as `output`, with a warning that says why;
/// a `sink` that keeps its windows then gets the first pass, run again.
#[allow(clippy::too_many_arguments)]
pub fn process_self_calibrated(
    scanned: ScannedLog,
    output: &Path,
    discoverer: &mut dyn WindowPredictor,
    discover_options: &ProcessOptions,
    predictor: &mut dyn WindowPredictor,
    options: &ProcessOptions,
    mut on_window: impl FnMut(Pass, usize, usize),
    sink: &mut dyn WindowSink,
) -> Result<ProcessReport, PipelineError> {
    let input = scanned.reader.info.path.clone();
    let scratch = first_pass_path(output);
    let first_options = ProcessOptions {
        metadata: Some(MetadataSelection::NONE),
        self_calibration: None,
        // Discovery reads the rig raymaps, which the refinement does not touch, and
        // the first pass's poses are thrown away (but where no calibration comes of
        // it: that output then keeps the model's poses, as its report says).
        pose_refinement: PoseRefinement::Off,
        ..discover_options.clone()
    };
    let first = process_scanned_with_sink(
        scanned,
        &scratch,
        discoverer,
        &first_options,
        |done, total| on_window(Pass::Discovery, done, total),
        &mut (),
    );
    let first = match first {
        Ok(report) => report,
        Err(e) => {
            let _ = std::fs::remove_file(&scratch);
            return Err(e);
        }
    };
    let rescanned = match ScannedLog::open(&input) {
        Ok(log) => log,
        Err(e) => {
            let _ = std::fs::remove_file(&scratch);
            return Err(e);
        }
    };
    let calibration = match SelfCalibration::from_report(&first, &rescanned.reader.info.cameras) {
        Ok(calibration) => calibration,
        Err(why) => {
            // Keep the first pass's result rather than nothing.
            let mut report = if sink.keeps_windows() {
                // The sink (a Rerun recording, say) saw none of the first pass.
                let _ = std::fs::remove_file(&scratch);
                process_scanned_with_sink(
                    rescanned,
                    output,
                    discoverer,
                    &first_options,
                    |done, total| on_window(Pass::DiscoveryAgain, done, total),
                    sink,
                )?
            } else {
                std::fs::rename(&scratch, output).map_err(|source| PipelineError::Io {
                    path: output.to_path_buf(),
                    source,
                })?;
                let mut report = first;
                report.output = output.display().to_string();
                report
            };
            report.warnings.push(format!(
                "no calibration from the discovered rig ({why}): this output is the metadata-none pass"
            ));
            return Ok(report);
        }
    };
    let _ = std::fs::remove_file(&scratch);
    let second_options = ProcessOptions {
        metadata: Some(MetadataSelection::ALL),
        self_calibration: Some(calibration),
        ..options.clone()
    };
    let mut report = process_scanned_with_sink(
        rescanned,
        output,
        predictor,
        &second_options,
        |done, total| on_window(Pass::Calibrated, done, total),
        sink,
    )?;
    // The log's own warnings come again from the second pass; the first pass's others are kept.
    let mut warnings: Vec<String> = first
        .warnings
        .into_iter()
        .filter(|w| !report.warnings.contains(w))
        .map(|w| format!("discovery pass: {w}"))
        .collect();
    if let Some(calibration) = &report.self_calibration {
        let fallback = calibration.fallback_channels();
        if !fallback.is_empty() {
            warnings.push(format!(
                "discovery found no camera of their own for {}: their mountings are the means of their frames' rig raymaps",
                fallback.join(", ")
            ));
        }
    }
    warnings.append(&mut report.warnings);
    report.warnings = warnings;
    Ok(report)
}

/// Where the first pass of [`process_self_calibrated`] writes: beside the output.
fn first_pass_path(output: &Path) -> PathBuf {
    let name = output
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "output".into());
    output.with_file_name(format!(".{name}.discovery-pass.mcap"))
}

/// [`process_with_sink`] on a log already scanned.
pub fn process_scanned_with_sink(
    scanned: ScannedLog,
    output: &Path,
    predictor: &mut dyn WindowPredictor,
    options: &ProcessOptions,
    mut on_window: impl FnMut(usize, usize),
    sink: &mut dyn WindowSink,
) -> Result<ProcessReport, PipelineError> {
    options
        .discovery
        .validate()
        .map_err(|reason| PipelineError::Input(format!("rig discovery config: {reason}")))?;
    let mut times = StageTimes::default();
    let ScannedLog {
        mut reader,
        started,
        scan_s,
    } = scanned;
    reader.require_cameras()?;
    if let Some(calibration) = &options.self_calibration {
        calibration
            .apply(&mut reader.info.cameras)
            .map_err(|why| PipelineError::Input(format!("discovered calibration: {why}")))?;
    }
    times.demux_s += scan_s;
    let input = reader.info.path.clone();
    let input = input.as_path();
    let info = &reader.info;
    let mut warnings: Vec<String> = info.warnings.clone();
    let reference = reference_camera(&info.cameras);
    let (metadata, metadata_reason) = match options.metadata {
        Some(selection) if options.self_calibration.is_some() => (
            selection,
            format!("metadata {selection}: camera ids and times from the log, the rig discovered by a first pass"),
        ),
        Some(selection) => (selection, format!("metadata {selection}: as requested")),
        None => MetadataSelection::default_for(&info.cameras, reference),
    };
    tracing::info!("{metadata_reason}");
    let cfg = predictor.config().clone();
    let windower = Windower::new(
        &info.cameras,
        reference,
        &options.window,
        cfg.image_width,
        cfg.image_height,
        metadata,
    )?;
    let plan = windower.plan().clone();
    for note in &plan.notes {
        warnings.push(format!("window plan: {note}"));
    }
    let synchronizer = Synchronizer::new(&info.cameras, reference, options.sync.clone());
    let mut rig_stream = RigStream::new(synchronizer, windower);
    let rig = nominal_rig(info, reference);

    let clock = Instant::now();
    let cameras: Vec<OutputCamera> = info
        .cameras
        .iter()
        .map(|c| OutputCamera::new(c.name.clone(), c.frame_id.clone()))
        .collect();
    let mut writer = OutputWriter::create(input, output, cameras, options.point_filter)?;
    times.write_s += clock.elapsed().as_secs_f64();

    let reference_frames = info.cameras[reference].frame_count as usize;
    let estimated_windows = if reference_frames <= plan.timesteps {
        1
    } else {
        (reference_frames - plan.timesteps).div_ceil(plan.stride) + 1
    };
    // The world is the rig frame at the first timestep, turned so z is up when the nominal
    // mounting of the reference camera is known (translation only when metric).
    let base_from_ref = info.cameras[reference].base_from_cam;
    let mut state = RunState {
        stitcher: Stitcher::new(),
        calibration: RigCalibrationEstimator::new(info.cameras.len(), reference),
        alignment: Vec::new(),
        frames_posed: 0,
        windows: 0,
        metric: None,
        recent: Vec::new(),
        world_from_first: None,
        last_rig_timestep: None,
        failures: 0,
        assumed_intrinsics: 0,
        // Without rig metadata the rig is discovered from the predicted rig raymaps.
        discovery: (!metadata.rig).then(|| RigDiscovery::new(options.discovery.clone())),
        rigid_rig: options.rigid_rig,
        ego_gain: options.ego_gain.clone(),
        ego_length: options.ego_length,
        pose_refinement: options.pose_refinement,
        refined_windows: 0,
        refined_frames: 0,
        // The road frame: the base frame lowered (or raised) to the road.
        road_from_base: Isometry3::translation(0.0, 0.0, -options.road_z_m),
        base_is_vehicle: options.self_calibration.is_none(),
        road_steps: 0,
        road_steps_set: 0,
        road_steps_held: 0,
        last_speed: None,
        still_steps: 0,
        turn_steps: 0,
        turn_steps_set: 0,
        photometric_stretches: Vec::new(),
        ground_depth_scales: Vec::new(),
        yaw_rates: Vec::new(),
        rig_fused_frames: 0,
        estimated_rig_frames: 0,
    };
    let mut frame_errors = 0u64;
    let mut frames = reader.frames()?;
    loop {
        let clock = Instant::now();
        let next = frames.next();
        times.demux_s += clock.elapsed().as_secs_f64();
        let clock = Instant::now();
        let (windows, end) = match next {
            Some(Ok(frame)) => (rig_stream.push(frame), false),
            Some(Err(error)) => {
                frame_errors += 1;
                if frame_errors <= 20 {
                    tracing::warn!("{error}");
                    warnings.push(error.to_string());
                }
                continue;
            }
            None => (rig_stream.finish(), true),
        };
        times.preprocess_s += clock.elapsed().as_secs_f64();
        for window in windows {
            state.run_window(
                &window,
                predictor,
                rig.as_ref(),
                reference,
                base_from_ref,
                &mut writer,
                &mut times,
                &mut warnings,
                sink,
            )?;
            on_window(state.windows, estimated_windows.max(state.windows));
        }
        if end {
            break;
        }
    }
    if state.assumed_intrinsics > 0 {
        warnings.push(format!(
            "{} frames: the focal length could not be read off the predicted raymap; posed with the log's calibration (or an assumed 60 degree field of view)",
            state.assumed_intrinsics
        ));
    }
    if options.ego_length == EgoLength::Ground && state.rig_fused_frames > 0 {
        // Without a base frame the turn takes the cameras' shared up (`rigid::level_cameras_up`).
        let turn = if state.yaw_rates.is_empty() {
            "and the rig was not turned by its images"
        } else {
            "the rig was turned by its images about its cameras' shared up"
        };
        if options.self_calibration.is_some() {
            warnings.push(format!(
                "trajectory length: a discovered rig has no base frame on the road, so the model's ego gain was used ({turn})"
            ));
        } else if base_from_ref.is_none() {
            warnings.push(format!(
                "trajectory length: the reference camera {} has no extrinsics to a base frame, so the road is not known; the model's ego gain was used ({turn})",
                info.cameras[reference].name
            ));
        }
    }
    if frame_errors > 20 {
        warnings.push(format!(
            "{} more frames could not be read",
            frame_errors - 20
        ));
    }
    let sync_report = rig_stream.synchronizer.report();
    warnings.extend(rig_stream.windower.warnings().iter().cloned());
    // Copying the input (an earlier run's /rig3r/ channels left out, a damaged tail).
    warnings.extend(writer.warnings().iter().cloned());
    if state.frames_posed == 0 {
        warnings.push(format!(
            "no frame of the {} windows was posed (no predicted raymap gave a camera): the output holds the input and no results",
            state.windows
        ));
    }
    if state.windows == 0 {
        return Err(PipelineError::Input(format!(
            "{}: not enough synchronized camera frames to make a single window ({})",
            input.display(),
            sync_report.summary(&info.cameras).join("; ")
        )));
    }
    let metric = state.metric.unwrap_or(false);
    // A discovered rig in rig units gives windows a scale, not metres.
    let metric_units = options.self_calibration.as_ref().is_none_or(|c| c.metric);
    let scale_note = if metric && !metric_units {
        "poses and points are in the units of the discovered rig (the mean distance of its cameras from camera 0 is 1)".to_string()
    } else if metric && options.self_calibration.is_some() {
        "poses and points are in metres: the scale comes from the discovered rig".to_string()
    } else if metric {
        "poses and points are in metres: the scale comes from the log's rig calibration".to_string()
    } else {
        "poses and points are up to scale: no metric rig calibration with two or more cameras"
            .to_string()
    };
    let mut rig_calibration =
        state
            .calibration
            .estimate(&info.cameras, reference, rig.as_ref(), metric);
    if let Some(calibration) = &options.self_calibration {
        // Given the discovered rig, the rig raymaps echo it: the discovery
        // pass's estimate from the images alone is the one to report.
        match &calibration.first_pass_rig_calibration {
            Some(first_pass) => rig_calibration = first_pass.clone(),
            None => rig_calibration
                .cameras
                .iter_mut()
                .for_each(|c| c.audit = None),
        }
    }
    let camera_names: Vec<String> = info.cameras.iter().map(|c| c.name.clone()).collect();
    // The report holds the discovered rig once: a second pass's is moved out
    // of its copy of the calibration.
    let mut self_calibration = options.self_calibration.clone();
    let discovered_rig = match state.discovery.take() {
        Some(discovery) => Some(discovery.finish(&camera_names)),
        None => self_calibration
            .as_mut()
            .and_then(|c| c.discovered_rig.take()),
    };
    let total_s = started.elapsed().as_secs_f64();
    times.total_s = total_s;
    let mut report = ProcessReport {
        input: input.display().to_string(),
        output: output.display().to_string(),
        model: predictor.name(),
        model_config: cfg,
        metadata: metadata.to_string(),
        metadata_reason,
        reference_camera: info.cameras[reference].name.clone(),
        cameras: info.cameras.iter().map(|c| c.name.clone()).collect(),
        window_plan: plan,
        sync: sync_report.summary(&info.cameras),
        windows: state.windows,
        frames_in_log: info.cameras.iter().map(|c| c.frame_count).sum(),
        frames_posed: state.frames_posed,
        rig_fused_frames: state.rig_fused_frames,
        estimated_rig_frames: state.estimated_rig_frames,
        ego_gain: options.ego_gain.clone(),
        ego_length: options.ego_length,
        photometric_windows: state.photometric_stretches.len(),
        photometric_stretch_median: crate::util::stats::median(
            state.photometric_stretches.iter().copied(),
        ),
        ground_scaled_windows: state.ground_depth_scales.len(),
        ground_depth_scale_median: crate::util::stats::median(
            state.ground_depth_scales.iter().copied(),
        ),
        road_steps: state.road_steps,
        road_steps_set: state.road_steps_set,
        road_steps_held: state.road_steps_held,
        still_steps: state.still_steps,
        turn_steps: state.turn_steps,
        turn_steps_set: state.turn_steps_set,
        turned_windows: state.yaw_rates.len(),
        yaw_rate_median_deg_s: crate::util::stats::median(
            state.yaw_rates.iter().map(|rate| rate.abs().to_degrees()),
        ),
        pose_refinement: options.pose_refinement,
        refined_windows: state.refined_windows,
        refined_frames: state.refined_frames,
        metric: metric && metric_units,
        scale_note,
        alignment: state.alignment,
        rig_calibration,
        discovered_rig,
        self_calibration,
        warnings,
        times: times.clone(),
        images_per_s: 0.0,
        peak_rss_mb: crate::log::bench::peak_rss_mb(),
    };
    report.images_per_s = report.frames_posed as f64 / total_s.max(1e-9);
    for alignment in &report.alignment {
        if let Some(problem) = &alignment.problem {
            report
                .warnings
                .push(format!("window {}: {problem}", alignment.window));
        }
    }
    let clock = Instant::now();
    let mut records = vec![
        ("rig3r.run".to_string(), run_record(&report)),
        (
            "rig3r.model".to_string(),
            BTreeMap::from([
                ("name".to_string(), report.model.clone()),
                ("config".to_string(), to_json(&report.model_config)),
            ]),
        ),
        (
            "rig3r.rig_calibration".to_string(),
            BTreeMap::from([("calibration".to_string(), to_json(&report.rig_calibration))]),
        ),
    ];
    if let Some(calibration) = &report.self_calibration {
        records.push((
            "rig3r.self_calibration".to_string(),
            BTreeMap::from([
                ("channels".to_string(), to_json(&calibration.channels)),
                ("units".to_string(), calibration.units.clone()),
                (
                    "first_pass_s".to_string(),
                    format!("{:.3}", calibration.first_pass_s),
                ),
            ]),
        ));
    }
    if let Some(rig) = &report.discovered_rig {
        records.push((
            "rig3r.discovered_rig".to_string(),
            BTreeMap::from([
                ("cameras".to_string(), to_json(&rig.cameras)),
                ("units".to_string(), rig.units.clone()),
                ("windows".to_string(), rig.windows.to_string()),
                ("frames".to_string(), to_json(&rig.frames)),
                ("clustering".to_string(), to_json(&rig.clustering)),
                (
                    "dropped_cameras".to_string(),
                    rig.dropped_cameras.to_string(),
                ),
                (
                    "absorbed_cameras".to_string(),
                    rig.absorbed_cameras.to_string(),
                ),
            ]),
        ));
    }
    if let Some(rig) = &report.discovered_rig {
        let cameras: Vec<(usize, Isometry3<f64>)> = rig
            .cameras
            .iter()
            .map(|c| (c.id, c.rig_from_cam()))
            .collect();
        for id in writer.write_discovered_rig(&cameras)? {
            report.warnings.push(format!(
                "discovered camera {id}: non-finite rig pose, left out of {}",
                crate::out::DISCOVERED_RIG_TOPIC
            ));
        }
    }
    writer.finish(&records)?;
    let write_finish = clock.elapsed().as_secs_f64();
    report.times.write_s += write_finish;
    report.times.total_s += write_finish;
    Ok(report)
}

fn run_record(report: &ProcessReport) -> BTreeMap<String, String> {
    BTreeMap::from([
        ("input".to_string(), report.input.clone()),
        ("metadata".to_string(), report.metadata.clone()),
        (
            "metadata_reason".to_string(),
            report.metadata_reason.clone(),
        ),
        (
            "reference_camera".to_string(),
            report.reference_camera.clone(),
        ),
        (
            "window_timesteps".to_string(),
            report.window_plan.timesteps.to_string(),
        ),
        (
            "window_stride".to_string(),
            report.window_plan.stride.to_string(),
        ),
        ("windows".to_string(), report.windows.to_string()),
        ("frames_posed".to_string(), report.frames_posed.to_string()),
        (
            "rig_fused_frames".to_string(),
            report.rig_fused_frames.to_string(),
        ),
        (
            "estimated_rig_frames".to_string(),
            report.estimated_rig_frames.to_string(),
        ),
        (
            // The gain of a window with every camera of the log.
            "ego_gain_calibrated".to_string(),
            report
                .ego_gain
                .calibrated_for(report.cameras.len())
                .to_string(),
        ),
        (
            "ego_gain_estimated".to_string(),
            report.ego_gain.estimated.to_string(),
        ),
        (
            "ego_length".to_string(),
            match report.ego_length {
                EgoLength::Gain => "gain",
                EgoLength::Images => "images",
                EgoLength::Ground => "ground",
            }
            .to_string(),
        ),
        (
            "photometric_windows".to_string(),
            report.photometric_windows.to_string(),
        ),
        (
            "ground_scaled_windows".to_string(),
            report.ground_scaled_windows.to_string(),
        ),
        (
            "turned_windows".to_string(),
            report.turned_windows.to_string(),
        ),
        (
            "road_steps_set".to_string(),
            format!("{}/{}", report.road_steps_set, report.road_steps),
        ),
        (
            "road_steps_held".to_string(),
            report.road_steps_held.to_string(),
        ),
        ("still_steps".to_string(), report.still_steps.to_string()),
        (
            "turn_steps_set".to_string(),
            format!("{}/{}", report.turn_steps_set, report.turn_steps),
        ),
        (
            "pose_refinement".to_string(),
            match report.pose_refinement {
                PoseRefinement::Off => "off",
                PoseRefinement::Images => "images",
            }
            .to_string(),
        ),
        (
            "refined_windows".to_string(),
            report.refined_windows.to_string(),
        ),
        ("metric".to_string(), report.metric.to_string()),
        ("scale_note".to_string(), report.scale_note.clone()),
        ("sync".to_string(), report.sync.join("; ")),
    ])
}

/// JSON text of a value for a metadata record (records are string maps).
fn to_json<T: Serialize>(value: &T) -> String {
    serde_json::to_string(value).unwrap_or_else(|e| format!("\"unserializable: {e}\""))
}

struct RunState {
    stitcher: Stitcher,
    calibration: RigCalibrationEstimator,
    alignment: Vec<WindowAlignment>,
    frames_posed: u64,
    windows: usize,
    metric: Option<bool>,
    /// Placed (timestep, camera, world_from_cam) that later rig poses may still need.
    recent: Vec<(usize, usize, Isometry3<f64>)>,
    /// world_from_ref0: the turn applied to every pose so the world is z-up.
    world_from_first: Option<Isometry3<f64>>,
    last_rig_timestep: Option<usize>,
    failures: usize,
    assumed_intrinsics: usize,
    discovery: Option<RigDiscovery>,
    rigid_rig: RigidRig,
    ego_gain: EgoGain,
    ego_length: EgoLength,
    pose_refinement: PoseRefinement,
    /// Metadata-free windows refined by their images, and their frames that moved.
    refined_windows: usize,
    refined_frames: u64,
    /// Base frame to the road frame (the road at z = 0), for `EgoLength::Ground`.
    road_from_base: Isometry3<f64>,
    /// Whether the log's base frame is the vehicle's (z up, the road below):
    /// not a rig discovered by a first pass, whose frame is a camera's.
    base_is_vehicle: bool,
    /// Steps between timesteps the road's images searched, and set.
    road_steps: usize,
    road_steps_set: usize,
    /// Steps the speed of the window before held (`rigid::fuse_rig_timesteps`).
    road_steps_held: usize,
    /// The last window's speed, where the road set its steps.
    last_speed: Option<rigid::RigSpeed>,
    still_steps: usize,
    /// Steps between timesteps of turned windows the images searched for their
    /// own turn, and set.
    turn_steps: usize,
    turn_steps_set: usize,
    /// Per calibrated window whose trajectory length the images chose, that stretch.
    photometric_stretches: Vec<f64>,
    /// Per window whose points the road scaled (`EgoLength::Ground`), the factor.
    ground_depth_scales: Vec<f64>,
    /// Per calibrated window whose rig the images turned, the yaw rate (rad/s).
    yaw_rates: Vec<f64>,
    /// Frames placed from a fused rig pose.
    rig_fused_frames: u64,
    /// Frames placed from an estimated rig (no calibration).
    estimated_rig_frames: u64,
}

impl RunState {
    /// `photometric::refine_window_poses` with the run's search, counted.
    fn refine(
        &mut self,
        cameras: &mut WindowCameras,
        window: &RigWindow,
        moves: photometric::Moves,
    ) {
        let moved = photometric::refine_window_poses(
            cameras,
            window,
            &photometric::IMAGE_POSE_SEARCH,
            moves,
        );
        self.refined_windows += 1;
        self.refined_frames += moved as u64;
    }

    /// The rig estimated by channel from the model's poses
    /// (`estimated_rig::fuse_estimated_rig`), then only its trajectory
    /// searched by the images, from each of `photometric::TRAJECTORY_STARTS`
    /// times the ego gain; the searched poses whose images agree best are
    /// kept. Returns how many frames the rig placed; 0 leaves the window as
    /// it was (one channel or one timestep).
    fn search_estimated_rig(&mut self, cameras: &mut WindowCameras, window: &RigWindow) -> usize {
        // Scored through the model's own depth, the same for every start.
        let views = photometric::window_views(cameras, window);
        let mut best: Option<(f64, WindowCameras, usize, usize)> = None;
        for start in photometric::TRAJECTORY_STARTS {
            let mut trial = cameras.clone();
            let placed = estimated_rig::fuse_estimated_rig(
                &mut trial.frames,
                self.ego_gain.estimated * start,
            );
            if placed == 0 {
                return 0;
            }
            let moved = photometric::refine_window_poses(
                &mut trial,
                window,
                &photometric::IMAGE_POSE_SEARCH,
                photometric::Moves::Timesteps,
            );
            let poses: Vec<Isometry3<f64>> = trial.frames.iter().map(|f| f.ref_from_cam).collect();
            let agreement =
                photometric::mean_agreement(&poses, &views).unwrap_or(f64::NEG_INFINITY);
            if best.as_ref().is_none_or(|(b, ..)| agreement > *b) {
                best = Some((agreement, trial, placed, moved));
            }
        }
        let Some((_, searched, placed, moved)) = best else {
            return 0;
        };
        *cameras = searched;
        // The search scores a standing step no better than a short one; the images alone tell.
        let greys: Vec<Option<photometric::GreyImage>> = cameras
            .frames
            .iter()
            .map(|decoded| {
                photometric::window_frame(window, decoded).and_then(photometric::GreyImage::of)
            })
            .collect();
        self.still_steps += estimated_rig::hold_standstills(&mut cameras.frames, &greys);
        self.refined_windows += 1;
        self.refined_frames += moved as u64;
        placed
    }

    #[allow(clippy::too_many_arguments)]
    fn run_window(
        &mut self,
        window: &RigWindow,
        predictor: &mut dyn WindowPredictor,
        rig: Option<&RigGeometry>,
        reference: usize,
        base_from_ref: Option<Isometry3<f64>>,
        writer: &mut OutputWriter,
        times: &mut StageTimes,
        warnings: &mut Vec<String>,
        sink: &mut dyn WindowSink,
    ) -> Result<(), PipelineError> {
        let clock = Instant::now();
        let predictions = predictor.predict(window)?;
        let model_s = clock.elapsed().as_secs_f64();
        times.model_s += model_s;

        let clock = Instant::now();
        let mut cameras = decode_window(window, &predictions, rig)?;
        times.decode_s += clock.elapsed().as_secs_f64();
        let clock = Instant::now();
        // Only where the model saw no metadata: those poses are the weak ones, and moving
        // frames of a window placed from the rig calibration would undo it.
        let metadata_free = window.frames.iter().all(|f| {
            f.metadata.camera_id.is_none()
                && f.metadata.time_s.is_none()
                && f.metadata.rig_raymap.is_none()
        });
        let refine = self.pose_refinement == PoseRefinement::Images
            && metadata_free
            && predictor.predicts_depth();
        // With a rig estimated by channel, the rig is estimated from the model's poses
        // first and only its trajectory is searched (below): frames moved one at a time
        // lose the shape of the rig, which the model's poses hold better than its ego
        // motion (docs/design-notes.md, "Metadata-free poses from the images").
        let refine_rig_trajectory = refine && self.rigid_rig == RigidRig::Estimated;
        if refine && !refine_rig_trajectory {
            self.refine(&mut cameras, window, photometric::Moves::Frames);
        }
        times.refine_s += clock.elapsed().as_secs_f64();
        let clock = Instant::now();
        let mut estimated_frames = 0;
        let mut rig_to_search = false;
        if self.rigid_rig != RigidRig::Off {
            // The model shrinks the ego motion by how many cameras the window has.
            let window_cameras: BTreeSet<usize> = window.frames.iter().map(|f| f.camera).collect();
            // The road and the vertical need the vehicle's base frame.
            let vehicle_from_ref = base_from_ref.filter(|_| self.base_is_vehicle);
            let fused = rigid::fuse_rig_timesteps(
                &mut cameras,
                window,
                self.ego_gain.calibrated_for(window_cameras.len()),
                match self.ego_length {
                    EgoLength::Gain => None,
                    EgoLength::Images => predictor.predicts_depth().then_some(PhotoDepth::Model),
                    EgoLength::Ground => vehicle_from_ref.map(|base_from_ref| {
                        PhotoDepth::Ground(self.road_from_base * base_from_ref)
                    }),
                },
                // The turn needs the model's depth and a vertical: the vehicle's, else
                // that of the rig's cameras, mounted about level (a discovered rig).
                vehicle_from_ref
                    .map(|base_from_ref| base_from_ref.rotation.inverse() * Vector3::z())
                    .or_else(|| rig.and_then(|rig| rigid::level_cameras_up(&rig.ref_from_cam)))
                    .filter(|_| {
                        self.pose_refinement == PoseRefinement::Images && predictor.predicts_depth()
                    }),
                // Wherever the images refine anything: a standstill needs no depth.
                self.pose_refinement == PoseRefinement::Images
                    || self.ego_length != EgoLength::Gain,
                self.last_speed,
            );
            // Windows come in log order; one without the road's steps leaves the last speed.
            self.last_speed = fused.speed.or(self.last_speed);
            self.road_steps_held += fused.steps_held;
            self.rig_fused_frames += fused.frames as u64;
            self.photometric_stretches.extend(fused.photometric_stretch);
            self.ground_depth_scales.extend(fused.depth_scale);
            self.yaw_rates.extend(fused.yaw_rate);
            self.road_steps += fused.steps_searched;
            self.road_steps_set += fused.steps_set;
            self.still_steps += fused.steps_still;
            self.turn_steps += fused.turn_steps_searched;
            self.turn_steps_set += fused.turn_steps_set;
            // The turn and the steps are refinements by the images: their time leaves this
            // stage's clock.
            times.refine_s += fused.search_s;
            times.decode_s -= fused.search_s;
            if fused.frames == 0 && self.rigid_rig == RigidRig::Estimated {
                if refine_rig_trajectory {
                    // fused and searched below, from each trajectory start
                    rig_to_search = true;
                } else {
                    estimated_frames = estimated_rig::fuse_estimated_rig(
                        &mut cameras.frames,
                        self.ego_gain.estimated,
                    );
                }
            }
        }
        times.decode_s += clock.elapsed().as_secs_f64();
        if refine_rig_trajectory {
            let clock = Instant::now();
            if rig_to_search {
                estimated_frames = self.search_estimated_rig(&mut cameras, window);
            }
            // A window the rig could not be estimated in (one channel, one timestep)
            // is refined frame by frame.
            if estimated_frames == 0 {
                self.refine(&mut cameras, window, photometric::Moves::Frames);
            }
            times.refine_s += clock.elapsed().as_secs_f64();
        }
        self.estimated_rig_frames += estimated_frames as u64;
        self.assumed_intrinsics += cameras.assumed_intrinsics;
        for failure in &cameras.failures {
            self.failures += 1;
            if self.failures <= 20 {
                warnings.push(failure.clone());
            }
        }
        // The world's units are fixed by the first window; a later window that cannot be made
        // metric is still stitched, by its measured scale.
        let metric = *self.metric.get_or_insert(cameras.metric);
        let world_from_first = *self
            .world_from_first
            .get_or_insert_with(|| match base_from_ref {
                Some(base_from_ref) if metric => base_from_ref,
                Some(base_from_ref) => {
                    Isometry3::from_parts(Default::default(), base_from_ref.rotation)
                }
                None => Isometry3::identity(),
            });

        let clock = Instant::now();
        let poses = WindowPoses {
            index: window.index,
            frames: cameras
                .frames
                .iter()
                .map(|f| WindowFramePose {
                    camera: f.camera,
                    timestep: f.timestep,
                    timestamp_ns: f.timestamp_ns,
                    ref_from_cam: f.ref_from_cam,
                })
                .collect(),
            metric: cameras.metric,
        };
        // The last window may start early to reach the log's end, so keep the whole window.
        let keep_from = window.first_timestep;
        let (placed, alignment) = self.stitcher.add(&poses, keep_from);
        // Without a rig in its input, the model's rig raymaps are in a frame of its own choosing.
        let model_chose_the_frame = window
            .frames
            .iter()
            .all(|f| f.metadata.rig_raymap.is_none());
        self.calibration.add(&cameras, model_chose_the_frame);
        let discovery = self.discovery.as_mut().map(|d| d.add(&cameras));
        times.stitch_s += clock.elapsed().as_secs_f64();
        sink.window(&WindowOutput {
            window,
            cameras: &cameras,
            placed: &placed,
            world_from_first,
            model_s,
            discovery: discovery.as_ref(),
        })?;

        let clock = Instant::now();
        let by_key: BTreeMap<(usize, usize), &DecodedFrame> = cameras
            .frames
            .iter()
            .map(|f| ((f.timestep, f.camera), f))
            .collect();
        let mut new_timesteps: Vec<(usize, u64)> = Vec::new();
        for frame in &placed {
            let Some(decoded) = by_key.get(&(frame.timestep, frame.camera)) else {
                continue;
            };
            let world_from_cam = world_from_first * frame.world_from_cam;
            // Points scale with the window's similarity (the pose keeps its rotation).
            let scale = frame.world_from_window.scale as f32;
            let points_cam: Vec<[f32; 3]> = decoded
                .points_cam
                .iter()
                .map(|p| [p[0] * scale, p[1] * scale, p[2] * scale])
                .collect();
            writer.write_frame(&OutputFrame {
                camera: frame.camera,
                timestamp_ns: frame.timestamp_ns,
                world_from_cam,
                intrinsics: decoded.intrinsics.clone(),
                points_cam,
                colors: decoded.colors.clone(),
                confidence: decoded.confidence.clone(),
            })?;
            self.frames_posed += 1;
            self.recent
                .push((frame.timestep, frame.camera, world_from_cam));
            if !new_timesteps.iter().any(|(t, _)| *t == frame.timestep) {
                new_timesteps.push((frame.timestep, frame.timestamp_ns));
            }
        }
        new_timesteps.sort();
        for (timestep, fallback_ns) in new_timesteps {
            if self.last_rig_timestep.is_some_and(|last| timestep <= last) {
                continue;
            }
            // The rig's time is its reference camera's; without that frame, any camera's.
            let timestamp_ns = window
                .frames
                .iter()
                .find(|f| f.timestep == timestep && f.camera == reference)
                .map_or(fallback_ns, |f| f.timestamp_ns);
            if let Some(world_from_rig) =
                world_from_rig(&self.recent, timestep, reference, rig, metric)
            {
                writer.write_rig_pose(&RigPose {
                    timestamp_ns,
                    world_from_rig,
                })?;
                self.last_rig_timestep = Some(timestep);
            }
        }
        self.recent.retain(|(t, _, _)| *t >= keep_from);
        times.write_s += clock.elapsed().as_secs_f64();
        self.alignment.push(alignment);
        self.windows += 1;
        Ok(())
    }
}
