//! `rig3r eval`: run the pipeline over held-out logs with ground truth and
//! print the paper's tables (§4): pose RRA/RTA/mAA for Unstr (metadata none),
//! Calib (all) and each metadata field alone (Tables 1 and 5), pointmap
//! accuracy / completeness / Chamfer (Table 2), rig discovery on 1/3/5/7
//! camera rigs (Fig. 5a), and the wall time per window. Beyond the paper,
//! each whole log's stitched trajectory as `process` writes it (metres;
//! [`super::trajectory`]).
//!
//! Protocol, per window of the pipeline (up to 24 frames, as the paper's
//! samples):
//! - pose: every frame pair of the window's decoded poses against the ground
//!   truth `world_from_base(t) · base_from_cam` (ego trajectory ∘ extrinsics);
//!   frames the pipeline could not decode count as wrong; metrics are averaged
//!   over windows; in metric windows also the ego-motion scale (predicted over
//!   true distance between camera centres of different timesteps), which the
//!   direction scores miss on same-camera pairs;
//! - points: the window's predicted points (confidence above the threshold)
//!   mapped to the world by the Sim(3) that aligns the predicted camera centres
//!   to the ground-truth ones, against the lidar scans of the window's time
//!   span in the world, kept where some camera of the window sees them;
//! - rig discovery (metadata none): the window's frames clustered by their rig
//!   raymaps, rig ID accuracy by Hungarian matching of clusters to cameras,
//!   rig mAA over the matched cameras' rig poses.
//!
//! Two reference rows use no image, only the first rig pose of each window and
//! the extrinsics: the rig standing still, and the rig driving straight ahead
//! at the mean training speed ([`reference_speed_mps`]).

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::time::Instant;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use serde::Serialize;

use super::metrics::{
    cluster_assignment, ego_motion_scale, point_metrics, pose_metrics_from_errors,
    pose_pair_errors, rig_id_accuracy, rig_maa, translation_accuracy_by_timestep, MetricsError,
    PointMetrics, PoseMetrics,
};
use super::trajectory::{mean_trajectory, trajectory_metrics, TrajectoryFrame, TrajectoryMetrics};
use super::truth::GroundTruth;
use crate::discovery::DiscoveryConfig;
use crate::geometry::{chordal_mean, umeyama_sim3, Sim3};
use crate::model::{ModelConfig, Rig3r};
use crate::pipeline::{
    process_with_sink, EgoLength, GroundTruthPredictor, LoadedModel, ModelPredictor, PipelineError,
    PoseRefinement, ProcessOptions, RigidRig, SelfCalibration, WindowOutput, WindowPredictor,
    WindowSink,
};
use crate::rig::{MetadataSelection, WindowConfig};
use crate::synth::{synthesize, RigPreset, SynthConfig, TrajectoryKind};
use crate::train::sample::mean_training_speed_mps;

/// Speed (m/s) of the constant-velocity reference row: the rig's mean speed
/// in the windows of the synthetic training sampler, which trained both
/// shipped models (`train::sample::mean_training_speed_mps`, about 7.8).
/// Until 2026-12-23 it was the synth default cruise speed, 10 m/s, which is
/// every held-out log's own: an oracle, not the prior.
pub fn reference_speed_mps() -> f64 {
    static SPEED: std::sync::OnceLock<f64> = std::sync::OnceLock::new();
    *SPEED.get_or_init(mean_training_speed_mps)
}

/// Held-out logs use synth seeds below this; training must use seeds >= it.
pub const TRAINING_MIN_SEED: u64 = 1000;

/// Frame rate of the held-out logs: with 5 cameras a 24-frame window holds 4
/// timesteps, which at 2 Hz span about 2 s of driving (the paper's samples).
pub const HELD_OUT_FPS: f64 = 2.0;

/// Seconds of driving per held-out log (small enough for CPU evaluation).
pub const HELD_OUT_DURATION_S: f64 = 3.0;

/// Most predicted / ground-truth points per window scored (a deterministic
/// subsample: nearest-neighbour queries stay fast).
const MAX_PREDICTED_POINTS: usize = 20_000;
const MAX_GROUND_TRUTH_POINTS: usize = 50_000;

/// Lidar scans up to this long before the window's first frame or after its
/// last belong to the window (half a held-out frame period).
const LIDAR_MARGIN_NS: u64 = 250_000_000;

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("{0}")]
    Pipeline(#[from] PipelineError),
    #[error("{0}")]
    Log(#[from] crate::log::LogError),
    #[error("{0}")]
    Input(String),
    #[error("model: {0}")]
    Model(String),
    #[error("synthesizing {path}: {why}")]
    Synth { path: PathBuf, why: String },
}

/// What stands in for the model.
#[derive(Debug, Clone)]
pub enum PredictorChoice {
    /// The shipped models, picked per setting as `process` picks them
    /// without `--model`: `models/metadata-free` for the metadata-none rows
    /// (Unstr, rig discovery), `models/default` for the rest.
    DefaultModel,
    ModelDir(PathBuf),
    /// A randomly initialized small model (plumbing only).
    RandomWeights,
    /// The ground-truth raymap test double.
    GroundTruth,
}

/// What the held-out set and the evaluated logs are used for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct LogRole {
    /// Pose, pointmap and ablation tables.
    pub pose: bool,
    /// Rig discovery (metadata none).
    pub discovery: bool,
}

impl LogRole {
    /// Every table: a log given on the command line.
    pub const EVERY: LogRole = LogRole {
        pose: true,
        discovery: true,
    };
}

/// One held-out log: the synth configuration that makes it.
#[derive(Debug, Clone)]
pub struct HeldOutLog {
    pub file_name: String,
    pub config: SynthConfig,
    pub role: LogRole,
}

/// The first speed-spread held-out log's synth seed (the others follow).
pub const SPEED_SPREAD_FIRST_SEED: u64 = 110;

/// Cruise speeds of the speed-spread held-out logs: the midpoints of eight
/// equal parts of the training sampler's range
/// ([`crate::train::sample::TRAINING_CRUISE_SPEED_MPS`], 3-15 m/s).
pub fn speed_spread_speeds_mps() -> [f64; 8] {
    let (low, high) = crate::train::sample::TRAINING_CRUISE_SPEED_MPS;
    std::array::from_fn(|i| low + (high - low) * (i as f64 + 0.5) / 8.0)
}

/// The fixed held-out set:
/// - seeds 0..4: four 5-camera logs at the synth default cruise speed
///   (10 m/s) for the pose and pointmap tables (and discovery);
/// - seeds 4..13: three 1-, 3- and 7-camera logs each for rig discovery;
/// - seeds 110..118: eight more 5-camera logs for every table, each at its
///   own cruise speed from [`speed_spread_speeds_mps`], the four trajectory
///   kinds twice over.
///
/// Each is [`HELD_OUT_DURATION_S`] at [`HELD_OUT_FPS`]. Seeds 7..13 (two
/// more logs per discovery rig) came later than 0..7, so that a rig-ID
/// percentage rests on more than one window. Seeds 110..118 came on
/// 2026-12-24: the first four drive at one speed, 10 m/s, within a quarter
/// of the no-image straight-ahead reference's, so the reference could not
/// tell a model that measures the motion from one that guesses it. The
/// earlier logs are unchanged.
pub fn held_out_set() -> Vec<HeldOutLog> {
    let both = LogRole::EVERY;
    let discovery = LogRole {
        pose: false,
        discovery: true,
    };
    let five = [
        TrajectoryKind::Curve,
        TrajectoryKind::LaneChange,
        TrajectoryKind::Straight,
        TrajectoryKind::StopAndGo,
    ];
    let mut logs: Vec<(RigPreset, TrajectoryKind, LogRole)> =
        five.iter().map(|&t| (RigPreset::Five, t, both)).collect();
    logs.push((RigPreset::Mono, TrajectoryKind::Curve, discovery));
    logs.push((RigPreset::Front3, TrajectoryKind::LaneChange, discovery));
    logs.push((RigPreset::Seven, TrajectoryKind::Curve, discovery));
    for (rig, trajectory) in [
        (RigPreset::Mono, TrajectoryKind::LaneChange),
        (RigPreset::Mono, TrajectoryKind::StopAndGo),
        (RigPreset::Front3, TrajectoryKind::Curve),
        (RigPreset::Front3, TrajectoryKind::Straight),
        (RigPreset::Seven, TrajectoryKind::LaneChange),
        (RigPreset::Seven, TrajectoryKind::Straight),
    ] {
        logs.push((rig, trajectory, discovery));
    }
    let held_out = |seed: u64, rig: RigPreset, trajectory: TrajectoryKind, speed_mps: f64| {
        SynthConfig {
            rig,
            seed,
            duration_s: HELD_OUT_DURATION_S,
            fps: HELD_OUT_FPS,
            trajectory,
            speed_mps,
            // One lidar scan per timestep for the pointmap ground truth.
            lidar_hz: HELD_OUT_FPS,
            ..SynthConfig::default()
        }
    };
    let default_speed = SynthConfig::default().speed_mps;
    let mut set: Vec<HeldOutLog> = logs
        .into_iter()
        .enumerate()
        .map(|(seed, (rig, trajectory, role))| HeldOutLog {
            file_name: format!("heldout-{seed}-{rig}-{trajectory}.mcap"),
            config: held_out(seed as u64, rig, trajectory, default_speed),
            role,
        })
        .collect();
    for (i, speed) in speed_spread_speeds_mps().into_iter().enumerate() {
        let seed = SPEED_SPREAD_FIRST_SEED + i as u64;
        let trajectory = five[i % five.len()];
        set.push(HeldOutLog {
            file_name: format!("heldout-{seed}-5cam-{trajectory}-{speed}mps.mcap"),
            config: held_out(seed, RigPreset::Five, trajectory, speed),
            role: both,
        });
    }
    set
}

/// The held-out logs in `dir`, synthesizing the missing ones.
pub fn ensure_held_out(
    dir: &Path,
    mut progress: impl FnMut(&str),
) -> Result<Vec<(PathBuf, LogRole)>, EvalError> {
    std::fs::create_dir_all(dir).map_err(|e| EvalError::Synth {
        path: dir.into(),
        why: e.to_string(),
    })?;
    let mut logs = Vec::new();
    for log in held_out_set() {
        debug_assert!(log.config.seed < TRAINING_MIN_SEED);
        let path = dir.join(&log.file_name);
        if !path.exists() {
            progress(&format!("synthesizing held-out log {}", path.display()));
            synthesize(&log.config, &path, |_, _| {}).map_err(|e| EvalError::Synth {
                path: path.clone(),
                why: e.to_string(),
            })?;
        }
        logs.push((path, log.role));
    }
    Ok(logs)
}

/// Everything `evaluate` needs.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    /// Logs to score, each with its role.
    pub logs: Vec<(PathBuf, LogRole)>,
    pub predictor: PredictorChoice,
    pub window: WindowConfig,
    /// Points below this confidence are left out of the pointmap metrics.
    pub confidence_threshold: f32,
    /// Clustering of the discovery rows instead of the model's own
    /// (`discovery.json` in its directory, else the defaults).
    pub discovery: Option<DiscoveryConfig>,
    /// How calibrated windows' trajectory lengths are chosen (as `process --ego-length`).
    pub ego_length: EgoLength,
    /// Refinement of metadata-free poses by the images in the rows that run
    /// as `process` (as `process --pose-refinement`); "none" stays the
    /// model's poses and "none-images" is always refined.
    pub pose_refinement: PoseRefinement,
}

/// Default confidence threshold of the pointmap table: every predicted
/// point on the image counts (confidences are 1 + exp(x) > 1), as a pointmap
/// benchmark scores the whole prediction; `process` keeps its own, higher
/// default for what it writes.
pub const EVAL_CONFIDENCE_THRESHOLD: f32 = 1.0;

impl EvalOptions {
    pub fn new(logs: Vec<(PathBuf, LogRole)>, predictor: PredictorChoice) -> Self {
        EvalOptions {
            logs,
            predictor,
            window: WindowConfig::default(),
            confidence_threshold: EVAL_CONFIDENCE_THRESHOLD,
            discovery: None,
            ego_length: EgoLength::default(),
            pose_refinement: PoseRefinement::default(),
        }
    }
}

/// A pose table row: metrics averaged over windows.
#[derive(Debug, Clone, Serialize)]
pub struct PoseRow {
    pub method: String,
    /// Metadata given to the model ("-" for the reference rows).
    pub metadata: String,
    /// The model (or test double) that ran this row ("-" for the reference rows).
    pub model: String,
    pub metrics: Option<PoseMetrics>,
    pub windows: usize,
    pub logs: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct PointRow {
    pub method: String,
    pub metadata: String,
    /// Metres.
    pub metrics: Option<PointMetrics>,
    pub windows: usize,
}

/// A whole-log trajectory row: each log's stitched trajectory, as `process`
/// writes it, against the truth; figures averaged over logs.
#[derive(Debug, Clone, Serialize)]
pub struct TrajectoryRow {
    pub method: String,
    pub metadata: String,
    pub metrics: Option<TrajectoryMetrics>,
    pub logs: usize,
    /// Logs whose run was metric (their `ate_metric_m` is in the mean).
    pub metric_logs: usize,
    /// Each scored log's own figures: which drive of a set is off.
    pub per_log: Vec<LogTrajectory>,
}

/// One log's whole-log trajectory figures.
#[derive(Debug, Clone, Serialize)]
pub struct LogTrajectory {
    /// The log's path, as given.
    pub log: String,
    pub metrics: TrajectoryMetrics,
}

#[derive(Debug, Clone, Serialize)]
pub struct DiscoveryRow {
    pub cameras: usize,
    pub logs: usize,
    pub windows: usize,
    /// Mean over windows, percent.
    pub rig_id_accuracy: Option<f64>,
    /// Mean over windows with two or more matched cameras; None for one camera.
    pub rig_maa: Option<f64>,
    pub mean_clusters: Option<f64>,
    /// Agreement of the run-level discovered rig with the log's channels (percent).
    pub run_agreement: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct TimeRow {
    pub metadata: String,
    pub windows: usize,
    /// Seconds of model (predictor) time per window.
    pub model_s_per_window: f64,
    /// Seconds of the whole pipeline per window (demux to output).
    pub total_s_per_window: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub predictor: String,
    pub logs: Vec<String>,
    pub pose: Vec<PoseRow>,
    pub points: Vec<PointRow>,
    /// Beyond the paper: each log's whole stitched trajectory.
    pub trajectory: Vec<TrajectoryRow>,
    pub discovery: Vec<DiscoveryRow>,
    /// The clustering the discovery rows used (the model directory's
    /// `discovery.json`, else the defaults).
    pub discovery_config: DiscoveryConfig,
    pub time: Vec<TimeRow>,
    pub notes: Vec<String>,
    pub total_s: f64,
    /// Points with confidence below this were left out of the pointmap table.
    pub point_confidence_threshold: f32,
    /// How calibrated windows' trajectory lengths were chosen.
    pub ego_length: EgoLength,
    /// Refinement of metadata-free poses in the rows that run as `process`.
    pub pose_refinement: PoseRefinement,
    /// Speed (m/s) of the no-image "straight ahead" row: the mean training
    /// speed ([`reference_speed_mps`]).
    pub reference_speed_mps: f64,
}

/// One run of the pipeline per held-out log: which metadata the model gets
/// and whether the cameras of a timestep are placed from one fused rig pose.
struct Setting {
    label: &'static str,
    method: &'static str,
    selection: MetadataSelection,
    rigid_rig: RigidRig,
    /// Refinement by the images; None: the evaluation's (as `process`).
    pose_refinement: Option<PoseRefinement>,
}

/// Settings whose points go into the pointmap table: the model's own (Unstr,
/// refined, Calib) and the clouds `process --metadata none` writes.
fn scores_points(label: &str) -> bool {
    matches!(label, "none" | "none-images" | "none-rigid" | "all")
}

/// The metadata settings of the tables. Every setting runs the pipeline as
/// `process` does where the rig is given (rig fusion); "all-raw" is Calib
/// with each camera's own pose, i.e. the model's poses as they are. The
/// paper's rows without the rig (Unstr and the ablation) keep the model's
/// poses; "none-rigid" is what `process --metadata none` writes: Unstr placed
/// from a rig estimated by channel and timestep, which the log tells the
/// pipeline (not the model). The paper's Unstr row is the model's poses as
/// they are; "none-images" is them refined by the images, frame by frame
/// (`PoseRefinement::Images`). "none-rigid" is refined too, unless the
/// evaluation turns the refinement off: the estimated rig's trajectory,
/// each timestep's rig as one.
fn settings() -> Vec<Setting> {
    let only = |f: &str| {
        f.parse::<MetadataSelection>()
            .unwrap_or(MetadataSelection::NONE)
    };
    let setting = |label, method, selection, rigid_rig| Setting {
        label,
        method,
        selection,
        rigid_rig,
        pose_refinement: None,
    };
    use RigidRig::{Calibrated, Estimated, Off};
    vec![
        Setting {
            pose_refinement: Some(PoseRefinement::Off),
            ..setting("none", "Rig3R Unstr", MetadataSelection::NONE, Calibrated)
        },
        Setting {
            pose_refinement: Some(PoseRefinement::Images),
            ..setting(
                "none-images",
                "  Unstr, refined by the images",
                MetadataSelection::NONE,
                Calibrated,
            )
        },
        setting(
            "none-rigid",
            "  Unstr, rig estimated by channel",
            MetadataSelection::NONE,
            Estimated,
        ),
        setting(
            "discovered",
            "  no calibration: rig discovered, then Calib",
            MetadataSelection::ALL,
            Calibrated,
        ),
        setting("all", "Rig3R Calib", MetadataSelection::ALL, Calibrated),
        setting(
            "all-raw",
            "  Calib, per-camera poses",
            MetadataSelection::ALL,
            Off,
        ),
        setting("cam", "  cam only", only("cam"), Calibrated),
        setting("time", "  time only", only("time"), Calibrated),
        setting("rig", "  rig only", only("rig"), Calibrated),
    ]
}

const STATIC_REFERENCE: &str = "reference: rig at its first pose (no image)";
/// The start of the constant-velocity row's name; its speed follows.
const VELOCITY_REFERENCE: &str = "reference: straight ahead at";

fn velocity_reference_name() -> String {
    format!(
        "{VELOCITY_REFERENCE} {:.1} m/s (no image)",
        reference_speed_mps()
    )
}

/// A pose that fails every threshold (for frames the pipeline did not pose).
fn missing_pose() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(f64::NAN, f64::NAN, f64::NAN),
        UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(f64::NAN, 0.0, 0.0, 0.0)),
    )
}

/// Per-window results of one run.
#[derive(Default)]
struct RunScores {
    pose: Vec<PoseMetrics>,
    static_reference: Vec<PoseMetrics>,
    velocity_reference: Vec<PoseMetrics>,
    points: Vec<PointMetrics>,
    rig_id: Vec<f64>,
    rig_maa: Vec<f64>,
    clusters: Vec<usize>,
    model_s: Vec<f64>,
    /// Per log: the whole stitched trajectory (the velocity reference's in
    /// the references' scores).
    trajectory: Vec<LogTrajectory>,
    notes: Vec<String>,
}

struct EvalSink<'a> {
    truth: &'a GroundTruth,
    scores: RunScores,
    /// The run's frames as `process` writes them (stitched), with their truth.
    written: Vec<TrajectoryFrame>,
    /// With `references`: the straight-ahead guess over the whole log, from
    /// the first window's first frame (its time and base pose), for every
    /// frame of every window.
    ahead_over_log: BTreeMap<(usize, u64), TrajectoryFrame>,
    ahead_start: Option<(u64, Isometry3<f64>)>,
    references: bool,
    points: bool,
    confidence_threshold: f32,
}

impl EvalSink<'_> {
    fn score_window(&mut self, output: &WindowOutput<'_>) {
        let truth = self.truth;
        let window = output.window;
        let decoded: BTreeMap<(usize, usize), &crate::pipeline::DecodedFrame> = output
            .cameras
            .frames
            .iter()
            .map(|f| ((f.timestep, f.camera), f))
            .collect();
        let mut predicted = Vec::new();
        let mut expected = Vec::new();
        let mut timesteps = Vec::new();
        for frame in &window.frames {
            let Some(gt) = truth.world_from_cam(frame.camera, frame.timestamp_ns) else {
                continue;
            };
            expected.push(gt);
            timesteps.push(frame.timestep);
            predicted.push(
                decoded
                    .get(&(frame.timestep, frame.camera))
                    .map_or_else(missing_pose, |d| d.ref_from_cam),
            );
        }
        for placed in output.placed {
            if let Some(truth) = truth.world_from_cam(placed.camera, placed.timestamp_ns) {
                self.written.push(TrajectoryFrame {
                    camera: placed.camera,
                    timestamp_ns: placed.timestamp_ns,
                    written: output.world_from_first * placed.world_from_cam,
                    truth,
                });
            }
        }
        match pose_metrics_by_timestep(&predicted, &expected, &timesteps) {
            Ok(mut m) => {
                // Only metric windows have a scale to compare (Unstr is up to scale).
                if output.cameras.metric {
                    m.ego_motion_scale = ego_motion_scale(&predicted, &expected, &timesteps);
                }
                self.scores.pose.push(m)
            }
            Err(e) => self
                .scores
                .notes
                .push(format!("window {}: pose metrics: {e}", window.index)),
        }
        if self.references {
            self.score_references(output);
        }
        if self.points {
            self.score_points(output);
        }
        if let Some(discovery) = output.discovery {
            let frames = &output.cameras.frames;
            let labels = &discovery.clustering.labels;
            let truth_labels: Vec<usize> =
                discovery.frames.iter().map(|&f| frames[f].camera).collect();
            if let Ok(accuracy) = rig_id_accuracy(labels, &truth_labels) {
                // Frames without a rig raymap (or not decoded at all) count as wrong.
                let scored = labels.len() as f64 / window.frames.len().max(1) as f64;
                self.scores.rig_id.push(accuracy * scored);
            }
            self.scores
                .clusters
                .push(discovery.clustering.cameras.len());
            if let Ok(matching) = cluster_assignment(labels, &truth_labels) {
                let pred: Vec<Isometry3<f64>> = matching
                    .iter()
                    .filter_map(|(p, _)| discovery.clustering.cameras.get(*p))
                    .map(|c| c.rig_from_cam)
                    .collect();
                let gt: Vec<Isometry3<f64>> = matching
                    .iter()
                    .filter_map(|(_, t)| truth.rig_from_cam.get(*t).copied())
                    .collect();
                if pred.len() >= 2 && pred.len() == gt.len() {
                    if let Ok(maa) = rig_maa(&pred, &gt) {
                        self.scores.rig_maa.push(maa);
                    }
                }
            }
        }
        self.scores.model_s.push(output.model_s);
    }

    /// The two no-image rows: the rig at the window's first pose, and the rig
    /// moving straight ahead (base +x, REP 103) at the reference speed.
    fn score_references(&mut self, output: &WindowOutput<'_>) {
        let truth = self.truth;
        let Some(first) = output.window.frames.first() else {
            return;
        };
        let t0 = first.timestamp_ns;
        let Some(world_from_base0) = truth.world_from_base(t0) else {
            return;
        };
        let mut expected = Vec::new();
        let mut timesteps = Vec::new();
        let mut still = Vec::new();
        let mut moving = Vec::new();
        let speed = reference_speed_mps();
        // Over the whole log the guess drives on from the log's first frame.
        let (log_t0, log_base0) = *self.ahead_start.get_or_insert((t0, world_from_base0));
        for frame in &output.window.frames {
            let (Some(gt), Some(base_from_cam)) = (
                truth.world_from_cam(frame.camera, frame.timestamp_ns),
                truth.base_from_cam.get(frame.camera),
            ) else {
                continue;
            };
            expected.push(gt);
            timesteps.push(frame.timestep);
            still.push(world_from_base0 * base_from_cam);
            let dt = (frame.timestamp_ns as f64 - t0 as f64) * 1e-9;
            moving.push(
                world_from_base0 * Isometry3::translation(speed * dt, 0.0, 0.0) * base_from_cam,
            );
            let since_start = (frame.timestamp_ns as f64 - log_t0 as f64) * 1e-9;
            self.ahead_over_log
                .entry((frame.camera, frame.timestamp_ns))
                .or_insert(TrajectoryFrame {
                    camera: frame.camera,
                    timestamp_ns: frame.timestamp_ns,
                    written: log_base0
                        * Isometry3::translation(speed * since_start, 0.0, 0.0)
                        * base_from_cam,
                    truth: gt,
                });
        }
        if let Ok(mut m) = pose_metrics_by_timestep(&still, &expected, &timesteps) {
            m.ego_motion_scale = ego_motion_scale(&still, &expected, &timesteps);
            self.scores.static_reference.push(m);
        }
        if let Ok(mut m) = pose_metrics_by_timestep(&moving, &expected, &timesteps) {
            m.ego_motion_scale = ego_motion_scale(&moving, &expected, &timesteps);
            self.scores.velocity_reference.push(m);
        }
    }

    fn score_points(&mut self, output: &WindowOutput<'_>) {
        let truth = self.truth;
        let index = output.window.index;
        let frames = &output.cameras.frames;
        let mut pred_centres = Vec::new();
        let mut gt_centres = Vec::new();
        let mut gt_poses = Vec::new();
        for frame in frames {
            if let Some(gt) = truth.world_from_cam(frame.camera, frame.timestamp_ns) {
                pred_centres.push(Point3::from(frame.ref_from_cam.translation.vector));
                gt_centres.push(Point3::from(gt.translation.vector));
                gt_poses.push((frame.camera, gt, frame.ref_from_cam));
            }
        }
        let Some(world_from_ref) = align_centres(&gt_poses, &pred_centres, &gt_centres) else {
            self.scores.notes.push(format!(
                "window {index}: no Sim(3) from predicted to ground-truth camera centres; points not scored"
            ));
            return;
        };
        let total: usize = frames
            .iter()
            .map(|f| {
                f.confidence
                    .iter()
                    .filter(|c| **c >= self.confidence_threshold)
                    .count()
            })
            .sum();
        let step = total.div_ceil(MAX_PREDICTED_POINTS).max(1);
        let mut predicted = Vec::with_capacity(total / step + 1);
        let mut counter = 0usize;
        for frame in frames {
            for (p, c) in frame.points_cam.iter().zip(&frame.confidence) {
                if *c < self.confidence_threshold {
                    continue;
                }
                counter += 1;
                if !counter.is_multiple_of(step) {
                    continue;
                }
                let in_ref =
                    frame.ref_from_cam * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                predicted.push(world_from_ref.apply(&in_ref));
            }
        }
        // Lidar scans of the window's time span, kept where a window camera sees them.
        let (Some(start), Some(end)) = (
            frames.iter().map(|f| f.timestamp_ns).min(),
            frames.iter().map(|f| f.timestamp_ns).max(),
        ) else {
            return;
        };
        let margin = LIDAR_MARGIN_NS;
        let mut ground_truth = Vec::new();
        for (stamp, points) in &truth.lidar_world {
            if *stamp + margin < start || *stamp > end + margin {
                continue;
            }
            for p in points {
                let seen = gt_poses.iter().any(|(camera, world_from_cam, _)| {
                    let Some(Some(k)) = truth.intrinsics.get(*camera) else {
                        return false;
                    };
                    let in_cam = world_from_cam.inverse() * p;
                    k.project(&in_cam.coords).is_some_and(|(u, v)| {
                        u >= 0.0 && v >= 0.0 && u < k.width as f64 && v < k.height as f64
                    })
                });
                if seen {
                    ground_truth.push(*p);
                }
            }
        }
        if ground_truth.len() > MAX_GROUND_TRUTH_POINTS {
            let step = ground_truth.len().div_ceil(MAX_GROUND_TRUTH_POINTS);
            ground_truth = ground_truth.into_iter().step_by(step).collect();
        }
        match point_metrics(&predicted, &ground_truth) {
            Ok(m) => self.scores.points.push(m),
            Err(e) => self
                .scores
                .notes
                .push(format!("window {index}: point metrics: {e}")),
        }
    }
}

impl WindowSink for EvalSink<'_> {
    fn window(&mut self, output: &WindowOutput<'_>) -> Result<(), PipelineError> {
        self.score_window(output);
        Ok(())
    }
}

/// world_from_ref: Umeyama Sim(3) of the predicted to the ground-truth camera
/// centres; when the centres are degenerate (collinear: one camera driving
/// straight), the rotation from the chordal mean of the per-frame rotation
/// offsets and the scale and translation from the centres.
fn align_centres(
    poses: &[(usize, Isometry3<f64>, Isometry3<f64>)],
    pred: &[Point3<f64>],
    gt: &[Point3<f64>],
) -> Option<Sim3> {
    if let Ok(sim) = umeyama_sim3(pred, gt, None) {
        if sim.scale.is_finite() && sim.scale > 0.0 {
            return Some(sim);
        }
    }
    let offsets: Vec<UnitQuaternion<f64>> = poses
        .iter()
        .map(|(_, world_from_cam, ref_from_cam)| {
            world_from_cam.rotation * ref_from_cam.rotation.inverse()
        })
        .collect();
    let rotation = chordal_mean(&offsets, None).ok()?;
    let n = pred.len().max(1) as f64;
    let pred_mean = pred.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
    let gt_mean = gt.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
    let (mut num, mut den) = (0.0, 0.0);
    for (p, g) in pred.iter().zip(gt) {
        let rp = rotation * (p.coords - pred_mean);
        num += rp.dot(&(g.coords - gt_mean));
        den += rp.norm_squared();
    }
    let scale = if den > 1e-18 && num > 0.0 {
        num / den
    } else {
        1.0
    };
    Some(Sim3 {
        scale,
        rotation,
        translation: gt_mean - scale * (rotation * pred_mean),
    })
}

/// `pose_metrics` with RTA@15 split into pairs of one timestep and pairs of
/// different timesteps (`timesteps[k]` of frame k).
fn pose_metrics_by_timestep(
    predicted: &[Isometry3<f64>],
    expected: &[Isometry3<f64>],
    timesteps: &[usize],
) -> Result<PoseMetrics, MetricsError> {
    let errors = pose_pair_errors(predicted, expected)?;
    let mut metrics = pose_metrics_from_errors(&errors)?;
    (metrics.rta15_one_timestep, metrics.rta15_across_timesteps) =
        translation_accuracy_by_timestep(&errors, timesteps, 15.0);
    Ok(metrics)
}

fn mean_pose(rows: &[PoseMetrics]) -> Option<PoseMetrics> {
    if rows.is_empty() {
        return None;
    }
    let n = rows.len() as f64;
    let average = |f: fn(&PoseMetrics) -> f64| rows.iter().map(f).sum::<f64>() / n;
    // Windows without the value (not metric, no such pair) are left out.
    let mean_of =
        |f: fn(&PoseMetrics) -> Option<f64>| mean(&rows.iter().filter_map(f).collect::<Vec<f64>>());
    Some(PoseMetrics {
        rra15: average(|m| m.rra15),
        rta15: average(|m| m.rta15),
        rra5: average(|m| m.rra5),
        rta5: average(|m| m.rta5),
        maa30: average(|m| m.maa30),
        rotation_error_median_deg: average(|m| m.rotation_error_median_deg),
        ego_motion_scale: mean_of(|m| m.ego_motion_scale),
        rta15_one_timestep: mean_of(|m| m.rta15_one_timestep),
        rta15_across_timesteps: mean_of(|m| m.rta15_across_timesteps),
        pairs: rows.iter().map(|m| m.pairs).sum(),
    })
}

fn mean_points(rows: &[PointMetrics]) -> Option<PointMetrics> {
    if rows.is_empty() {
        return None;
    }
    let n = rows.len() as f64;
    let mean = |f: fn(&PointMetrics) -> f64| rows.iter().map(f).sum::<f64>() / n;
    Some(PointMetrics {
        accuracy: mean(|m| m.accuracy),
        completeness: mean(|m| m.completeness),
        chamfer: mean(|m| m.chamfer),
    })
}

fn mean(values: &[f64]) -> Option<f64> {
    (!values.is_empty()).then(|| values.iter().sum::<f64>() / values.len() as f64)
}

/// The models, loaded once for all logs; the ground-truth double per log.
enum Predictors {
    Model {
        /// Runs every setting but the metadata-none one when `without_metadata` is there.
        with_metadata: Box<LoadedModel>,
        /// The shipped metadata-free model, for the metadata-none setting.
        without_metadata: Option<Box<LoadedModel>>,
    },
    GroundTruth,
}

impl Predictors {
    fn load(choice: &PredictorChoice) -> Result<Predictors, EvalError> {
        let device = candle_core::Device::Cpu;
        let only = |model: LoadedModel| Predictors::Model {
            with_metadata: Box::new(model),
            without_metadata: None,
        };
        Ok(match choice {
            PredictorChoice::GroundTruth => Predictors::GroundTruth,
            PredictorChoice::RandomWeights => {
                let model = Rig3r::new_random(&ModelConfig::small(), 0, &device)
                    .map_err(|e| EvalError::Model(e.to_string()))?;
                only(LoadedModel {
                    predictor: ModelPredictor {
                        model,
                        name: "small preset, random weights (seed 0)".into(),
                    },
                    discovery: DiscoveryConfig::default(),
                    ego_gain: Default::default(),
                })
            }
            PredictorChoice::ModelDir(dir) => only(LoadedModel::load_dir(dir, &device)?),
            PredictorChoice::DefaultModel => {
                let default = crate::model::default_model_dir();
                let metadata_free = crate::model::shipped_model_dir(true);
                Predictors::Model {
                    with_metadata: Box::new(LoadedModel::load_dir(&default, &device)?),
                    without_metadata: if metadata_free == default {
                        None
                    } else {
                        Some(Box::new(LoadedModel::load_dir(&metadata_free, &device)?))
                    },
                }
            }
        })
    }

    /// The model that runs a setting; None for the ground-truth double.
    fn for_selection(&mut self, selection: MetadataSelection) -> Option<&mut LoadedModel> {
        match self {
            Predictors::Model {
                with_metadata,
                without_metadata,
            } => Some(match without_metadata {
                Some(model) if selection == MetadataSelection::NONE => model.as_mut(),
                _ => with_metadata.as_mut(),
            }),
            Predictors::GroundTruth => None,
        }
    }

    fn name(&self) -> String {
        match self {
            Predictors::Model {
                with_metadata,
                without_metadata: None,
            } => with_metadata.predictor.name(),
            Predictors::Model {
                with_metadata,
                without_metadata: Some(metadata_free),
            } => format!(
                "{}; metadata none (Unstr, rig discovery): {}",
                with_metadata.predictor.name(),
                metadata_free.predictor.name()
            ),
            Predictors::GroundTruth => "ground-truth raymaps (test double)".into(),
        }
    }
}

/// Scratch output path for one pipeline run (removed afterwards): unique per
/// process, run and start time, so concurrent evals do not collide.
fn scratch_output(run: usize) -> PathBuf {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    std::env::temp_dir().join(format!(
        "rig3r-eval-{}-{run}-{now}.mcap",
        std::process::id()
    ))
}

/// Run every setting on every log and build the tables. `progress` gets a line
/// per pipeline run.
pub fn evaluate(
    options: &EvalOptions,
    progress: impl FnMut(&str),
) -> Result<EvalReport, EvalError> {
    let predictors = Predictors::load(&options.predictor)?;
    evaluate_loaded(options, predictors, progress)
}

/// [`evaluate`] with the models already loaded from `options.predictor`.
fn evaluate_loaded(
    options: &EvalOptions,
    mut predictors: Predictors,
    mut progress: impl FnMut(&str),
) -> Result<EvalReport, EvalError> {
    let started = Instant::now();
    // The override, else the directory's of the model that runs the
    // metadata-none setting; `process_with_sink` validates it.
    let discovery_for = |predictors: &mut Predictors, selection| match (
        &options.discovery,
        predictors.for_selection(selection),
    ) {
        (Some(config), _) => config.clone(),
        (None, Some(model)) => model.discovery.clone(),
        (None, None) => DiscoveryConfig::default(),
    };
    let discovery_config = discovery_for(&mut predictors, MetadataSelection::NONE);
    let mut notes = Vec::new();
    // Per setting label: (scores of all runs, logs, total seconds).
    let mut by_setting: BTreeMap<&str, (RunScores, usize, f64, usize)> = BTreeMap::new();
    let mut model_by_setting: BTreeMap<&str, String> = BTreeMap::new();
    let mut references = RunScores::default();
    let mut reference_logs = 0usize;
    // Per camera count: scores, logs, run-level agreement.
    let mut by_rig: BTreeMap<usize, (RunScores, usize, Vec<f64>)> = BTreeMap::new();
    let mut run_index = 0usize;
    for (path, role) in &options.logs {
        let (truth, info, log_notes) = GroundTruth::load(path)?;
        notes.extend(log_notes);
        let cameras = info.cameras.len();
        // The metadata-none run's report: the first pass of the "discovered" setting.
        let mut first_pass = None;
        for Setting {
            label,
            method,
            selection,
            rigid_rig,
            pose_refinement,
        } in settings()
        {
            // Rig discovery is scored once per log (estimating the rig does not touch the
            // rig raymaps it clusters).
            let discovery_run = label == "none" && role.discovery;
            if !role.pose && !discovery_run {
                continue;
            }
            let first_pose_run = role.pose && label == "none";
            let setting_discovery = discovery_for(&mut predictors, selection);
            let ego_gain = predictors
                .for_selection(selection)
                .map(|model| model.ego_gain.clone())
                .unwrap_or_default();
            let mut gt_predictor;
            let predictor: &mut dyn WindowPredictor = match predictors.for_selection(selection) {
                Some(model) => &mut model.predictor,
                None => {
                    gt_predictor = GroundTruthPredictor::new(&info, ModelConfig::small())?;
                    &mut gt_predictor
                }
            };
            let model_name = predictor.name();
            let mut sink = EvalSink {
                truth: &truth,
                scores: RunScores::default(),
                references: first_pose_run,
                points: role.pose && scores_points(label),
                confidence_threshold: options.confidence_threshold,
                written: Vec::new(),
                ahead_over_log: BTreeMap::new(),
                ahead_start: None,
            };
            let process_options = ProcessOptions {
                metadata: Some(selection),
                window: options.window.clone(),
                point_filter: crate::out::ConfidenceFilter::AtLeast(options.confidence_threshold),
                rigid_rig,
                ego_gain,
                ego_length: options.ego_length,
                pose_refinement: pose_refinement.unwrap_or(options.pose_refinement),
                discovery: setting_discovery,
                ..Default::default()
            };
            let self_calibration = if label == "discovered" {
                let Some(first_pass) = &first_pass else {
                    notes.push(format!(
                        "{} metadata {label}: skipped: no metadata-none run",
                        path.display()
                    ));
                    continue;
                };
                match SelfCalibration::from_report(first_pass, &info.cameras) {
                    Ok(calibration) => Some(calibration),
                    Err(why) => {
                        notes.push(format!(
                            "{} metadata {label}: skipped: {why}",
                            path.display()
                        ));
                        continue;
                    }
                }
            } else {
                None
            };
            let process_options = ProcessOptions {
                self_calibration,
                ..process_options
            };
            let output = scratch_output(run_index);
            run_index += 1;
            let result = process_with_sink(
                path,
                &output,
                predictor,
                &process_options,
                |_, _| {},
                &mut sink,
            );
            let _ = std::fs::remove_file(&output);
            let report = match result {
                Ok(report) => report,
                Err(PipelineError::Rig(e)) => {
                    // A setting the log cannot give (e.g. rig metadata without extrinsics).
                    notes.push(format!("{} metadata {label}: skipped: {e}", path.display()));
                    continue;
                }
                Err(e) => return Err(e.into()),
            };
            progress(&format!(
                "{} metadata {label} ({method}): {} windows in {:.1} s",
                path.display(),
                report.windows,
                report.times.total_s
            ));
            let mut scores = sink.scores;
            if role.pose {
                let mut whole_log =
                    |frames: &[TrajectoryFrame], metric, what: &str| match trajectory_metrics(
                        frames, metric,
                    ) {
                        Ok(metrics) => Some(LogTrajectory {
                            log: path.display().to_string(),
                            metrics,
                        }),
                        Err(e) => {
                            scores
                                .notes
                                .push(format!("{what}trajectory over the log: {e}"));
                            None
                        }
                    };
                let written = whole_log(&sink.written, report.metric, "");
                scores.trajectory.extend(written);
                if first_pose_run {
                    let ahead: Vec<TrajectoryFrame> = sink.ahead_over_log.into_values().collect();
                    let reference = whole_log(&ahead, true, "straight-ahead reference: ");
                    references.trajectory.extend(reference);
                }
            }
            for note in scores.notes.drain(..) {
                notes.push(format!("{} metadata {label}: {note}", path.display()));
            }
            if first_pose_run {
                references
                    .static_reference
                    .append(&mut scores.static_reference);
                references
                    .velocity_reference
                    .append(&mut scores.velocity_reference);
                reference_logs += 1;
            }
            if discovery_run {
                let entry = by_rig.entry(cameras).or_default();
                entry.0.rig_id.extend(scores.rig_id.iter().copied());
                entry.0.rig_maa.extend(scores.rig_maa.iter().copied());
                entry.0.clusters.extend(scores.clusters.iter().copied());
                entry.0.model_s.extend(scores.model_s.iter().copied());
                entry.1 += 1;
                if let Some(agreement) = report
                    .discovered_rig
                    .as_ref()
                    .and_then(|r| r.channel_agreement_percent)
                {
                    entry.2.push(agreement);
                }
            }
            if role.pose {
                model_by_setting.insert(label, model_name.clone());
                let entry = by_setting.entry(label).or_default();
                entry.0.pose.append(&mut scores.pose);
                entry.0.points.append(&mut scores.points);
                entry.0.trajectory.append(&mut scores.trajectory);
                entry.0.model_s.append(&mut scores.model_s);
                entry.1 += 1;
                entry.2 += report.times.total_s;
                entry.3 += report.windows;
            }
            // Kept for the "discovered" setting, which runs on pose logs only.
            if label == "none" && role.pose {
                first_pass = Some(report);
            }
        }
    }
    let mut pose = Vec::new();
    let mut points = Vec::new();
    let mut trajectory = Vec::new();
    let mut time = Vec::new();
    let trajectory_row = |method: String, metadata: &str, per_log: &[LogTrajectory]| {
        let logs: Vec<TrajectoryMetrics> = per_log.iter().map(|l| l.metrics).collect();
        TrajectoryRow {
            method,
            metadata: metadata.to_string(),
            metrics: mean_trajectory(&logs),
            logs: logs.len(),
            metric_logs: logs.iter().filter(|m| m.ate_metric_m.is_some()).count(),
            per_log: per_log.to_vec(),
        }
    };
    for Setting { label, method, .. } in settings() {
        let Some((scores, logs, total_s, windows)) = by_setting.get(label) else {
            continue;
        };
        pose.push(PoseRow {
            method: method.trim().to_string(),
            metadata: label.to_string(),
            model: model_by_setting.get(label).cloned().unwrap_or_default(),
            metrics: mean_pose(&scores.pose),
            windows: scores.pose.len(),
            logs: *logs,
        });
        if scores_points(label) {
            points.push(PointRow {
                method: method.to_string(),
                metadata: label.to_string(),
                metrics: mean_points(&scores.points),
                windows: scores.points.len(),
            });
        }
        trajectory.push(trajectory_row(
            method.to_string(),
            label,
            &scores.trajectory,
        ));
        time.push(TimeRow {
            metadata: label.to_string(),
            windows: *windows,
            model_s_per_window: mean(&scores.model_s).unwrap_or(0.0),
            total_s_per_window: total_s / (*windows).max(1) as f64,
        });
    }
    if reference_logs > 0 {
        for (method, rows) in [
            (STATIC_REFERENCE.to_string(), &references.static_reference),
            (velocity_reference_name(), &references.velocity_reference),
        ] {
            pose.push(PoseRow {
                method,
                metadata: "-".into(),
                model: "-".into(),
                metrics: mean_pose(rows),
                windows: rows.len(),
                logs: reference_logs,
            });
        }
        trajectory.push(trajectory_row(
            velocity_reference_name(),
            "-",
            &references.trajectory,
        ));
    }
    let discovery = by_rig
        .iter()
        .map(|(&cameras, (scores, logs, agreement))| DiscoveryRow {
            cameras,
            logs: *logs,
            windows: scores.clusters.len(),
            rig_id_accuracy: mean(&scores.rig_id),
            rig_maa: mean(&scores.rig_maa),
            mean_clusters: mean(
                &scores
                    .clusters
                    .iter()
                    .map(|&c| c as f64)
                    .collect::<Vec<_>>(),
            ),
            run_agreement: mean(agreement),
        })
        .collect();
    Ok(EvalReport {
        predictor: predictors.name(),
        logs: options
            .logs
            .iter()
            .map(|(p, _)| p.display().to_string())
            .collect(),
        pose,
        points,
        trajectory,
        discovery,
        discovery_config,
        time,
        notes,
        total_s: started.elapsed().as_secs_f64(),
        point_confidence_threshold: options.confidence_threshold,
        ego_length: options.ego_length,
        pose_refinement: options.pose_refinement,
        reference_speed_mps: reference_speed_mps(),
    })
}

impl EvalReport {
    /// The row of a pose table by its metadata label ("none", "all", ...) or reference name.
    pub fn pose_row(&self, key: &str) -> Option<&PoseRow> {
        self.pose
            .iter()
            .find(|r| r.metadata == key || r.method == key)
    }

    pub fn static_reference(&self) -> Option<&PoseRow> {
        self.pose_row(STATIC_REFERENCE)
    }

    pub fn velocity_reference(&self) -> Option<&PoseRow> {
        self.pose
            .iter()
            .find(|r| r.metadata == "-" && r.method.starts_with(VELOCITY_REFERENCE))
    }
}

/// A table's name column: wide enough for the longest name, so the columns
/// line up.
fn name_width(names: &[String]) -> usize {
    names
        .iter()
        .map(|n| n.chars().count())
        .max()
        .unwrap_or(0)
        .max(48)
}

/// One line of the trajectory table, under the header `EvalReport`'s
/// display writes.
fn trajectory_line(
    f: &mut fmt::Formatter<'_>,
    name: &str,
    width: usize,
    logs: usize,
    m: Option<&TrajectoryMetrics>,
) -> fmt::Result {
    writeln!(
        f,
        "{name:<width$} {logs:>5} {} {} {} {} {} {} {:>6}",
        cell(m.map(|m| m.path_m), 7, 1),
        cell(m.map(|m| m.ate_m), 7, 2),
        cell(m.and_then(|m| m.ate_percent), 6, 1),
        cell(m.and_then(|m| m.length_ratio), 6, 2),
        cell(m.map(|m| m.rotation_median_deg), 7, 1),
        cell(m.and_then(|m| m.ate_metric_m), 10, 2),
        m.map_or(0, |m| m.frames)
    )
}

fn cell(value: Option<f64>, width: usize, decimals: usize) -> String {
    match value {
        Some(v) => format!("{v:>width$.decimals$}"),
        None => format!("{:>width$}", "-"),
    }
}

impl fmt::Display for EvalReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "predictor: {}", self.predictor)?;
        writeln!(f, "logs: {}", self.logs.len())?;
        match self.ego_length {
            EgoLength::Gain => {}
            EgoLength::Images => writeln!(
                f,
                "calibrated trajectories: length chosen per window from the images (--ego-length images)"
            )?,
            EgoLength::Ground => writeln!(
                f,
                "calibrated trajectories: length chosen per window from the images of the road (--ego-length ground)"
            )?,
        }
        writeln!(f)?;
        writeln!(
            f,
            "Pose (Tables 1 and 5): percent over all frame pairs of each window, mean over windows; rot.med: median rotation error (deg); ego: predicted over true ego motion (metric runs); same-t / cross-t: RTA@15 over the pairs of one timestep (the rig's shape) / of different timesteps"
        )?;
        let names: Vec<String> = self
            .pose
            .iter()
            .map(|row| {
                if row.metadata == "-" {
                    row.method.clone()
                } else {
                    let indent = if matches!(row.metadata.as_str(), "cam" | "time" | "rig") {
                        "  "
                    } else {
                        ""
                    };
                    format!("{indent}{} ({})", row.method, row.metadata)
                }
            })
            .collect();
        let width = name_width(&names);
        writeln!(
            f,
            "{:<width$} {:>6} {:>6} {:>6} {:>6} {:>6} {:>7} {:>5} {:>7} {:>6} {:>6} {:>7}",
            "method (metadata)",
            "RRA@15",
            "RTA@15",
            "RRA@5",
            "RTA@5",
            "mAA@30",
            "rot.med",
            "ego",
            "windows",
            "pairs",
            "same-t",
            "cross-t"
        )?;
        for (row, name) in self.pose.iter().zip(&names) {
            let m = row.metrics.as_ref();
            writeln!(
                f,
                "{:<width$} {} {} {} {} {} {} {} {:>7} {:>6} {} {}",
                name,
                cell(m.map(|m| m.rra15), 6, 1),
                cell(m.map(|m| m.rta15), 6, 1),
                cell(m.map(|m| m.rra5), 6, 1),
                cell(m.map(|m| m.rta5), 6, 1),
                cell(m.map(|m| m.maa30), 6, 1),
                cell(m.map(|m| m.rotation_error_median_deg), 7, 1),
                cell(m.and_then(|m| m.ego_motion_scale), 5, 2),
                row.windows,
                m.map_or(0, |m| m.pairs),
                cell(m.and_then(|m| m.rta15_one_timestep), 6, 1),
                cell(m.and_then(|m| m.rta15_across_timesteps), 7, 1)
            )?;
        }
        writeln!(f)?;
        writeln!(
            f,
            "Pointmap (Table 2): metres, predicted points (confidence >= {}) Sim(3)-aligned by camera centres, against lidar",
            self.point_confidence_threshold
        )?;
        writeln!(
            f,
            "{:<48} {:>8} {:>8} {:>8} {:>7}",
            "method (metadata)", "Acc.", "Comp.", "Chamfer", "windows"
        )?;
        for row in &self.points {
            let m = row.metrics.as_ref();
            writeln!(
                f,
                "{:<48} {} {} {} {:>7}",
                format!("{} ({})", row.method.trim(), row.metadata),
                cell(m.map(|m| m.accuracy), 8, 3),
                cell(m.map(|m| m.completeness), 8, 3),
                cell(m.map(|m| m.chamfer), 8, 3),
                row.windows
            )?;
        }
        writeln!(f)?;
        writeln!(
            f,
            "Trajectory over each whole log (not in the paper): the windows stitched, as process writes them; camera centres against the truth, mean over logs"
        )?;
        writeln!(
            f,
            "ATE: RMS centre error (m) after the best similarity, % of the path; length: written over true (metric runs); rot.med: deg, orientations after their best common turn; metric ATE: after the best rigid motion alone (metric runs)"
        )?;
        let names: Vec<String> = self
            .trajectory
            .iter()
            .map(|row| format!("{} ({})", row.method.trim(), row.metadata))
            .collect();
        // Which drive of a set is off: each log's Calib row, what `process`
        // writes for a calibrated log.
        let calib = self
            .trajectory
            .iter()
            .find(|row| row.metadata == "all" && row.per_log.len() > 1);
        let log_names: Vec<String> = calib.map_or_else(Vec::new, |row| {
            row.per_log
                .iter()
                .map(|l| {
                    let name = Path::new(&l.log)
                        .file_name()
                        .map_or_else(|| l.log.clone(), |n| n.to_string_lossy().into_owned());
                    format!("  {name}")
                })
                .collect()
        });
        let width = name_width(&[names.as_slice(), log_names.as_slice()].concat());
        writeln!(
            f,
            "{:<width$} {:>5} {:>7} {:>7} {:>6} {:>6} {:>7} {:>10} {:>6}",
            "method (metadata)",
            "logs",
            "path m",
            "ATE m",
            "ATE %",
            "length",
            "rot.med",
            "metric ATE",
            "frames"
        )?;
        for (row, name) in self.trajectory.iter().zip(&names) {
            trajectory_line(f, name, width, row.logs, row.metrics.as_ref())?;
        }
        if let Some(calib) = calib {
            writeln!(f, "per log, {} (all):", calib.method.trim())?;
            for (log, name) in calib.per_log.iter().zip(&log_names) {
                trajectory_line(f, name, width, 1, Some(&log.metrics))?;
            }
        }
        writeln!(f)?;
        writeln!(
            f,
            "Rig discovery (Fig. 5a): metadata none, per window; run: the whole log's discovered rig"
        )?;
        let c = &self.discovery_config;
        let by_size = if c.size_merge_threshold > 0.0 {
            format!(
                ", then by cluster size (merge below {})",
                c.size_merge_threshold
            )
        } else {
            String::new()
        };
        writeln!(
            f,
            "clustering: merge below {} x (rotation {} deg, centre {} of the rig scale, focal {}%){by_size}; run: cameras in under {}% of the windows join the nearest",
            c.threshold,
            c.rotation_tolerance_deg,
            c.centre_tolerance,
            c.focal_tolerance * 100.0,
            c.min_window_share * 100.0
        )?;
        writeln!(
            f,
            "{:>7} {:>5} {:>7} {:>10} {:>8} {:>9} {:>10}",
            "cameras", "logs", "windows", "rig ID %", "rig mAA", "clusters", "run rig ID"
        )?;
        for row in &self.discovery {
            writeln!(
                f,
                "{:>7} {:>5} {:>7} {} {} {} {}",
                row.cameras,
                row.logs,
                row.windows,
                cell(row.rig_id_accuracy, 10, 1),
                cell(row.rig_maa, 8, 1),
                cell(row.mean_clusters, 9, 2),
                cell(row.run_agreement, 10, 1)
            )?;
        }
        writeln!(f)?;
        writeln!(f, "Wall time per window (s)")?;
        writeln!(
            f,
            "{:<9} {:>7} {:>9} {:>9}",
            "metadata", "windows", "model", "pipeline"
        )?;
        for row in &self.time {
            writeln!(
                f,
                "{:<9} {:>7} {:>9.3} {:>9.3}",
                row.metadata, row.windows, row.model_s_per_window, row.total_s_per_window
            )?;
        }
        for note in &self.notes {
            writeln!(f, "note: {note}")?;
        }
        writeln!(f, "evaluated in {:.1} s", self.total_s)
    }
}

/// The `rig3r eval` command: `options.logs` (each used for every table, see
/// [`LogRole::EVERY`]) plus the held-out set in `held_out` (synthesized when
/// missing); prints the tables or JSON.
pub fn run_cli(
    mut options: EvalOptions,
    held_out: Option<&Path>,
    json: bool,
) -> Result<(), EvalError> {
    crate::model::tune_allocator();
    // Loaded first: a model that cannot load fails before the held-out set is
    // synthesized and the logs are read.
    let predictors = Predictors::load(&options.predictor)?;
    if let Some(dir) = held_out {
        options
            .logs
            .extend(ensure_held_out(dir, |line| tracing::info!("{line}"))?);
    }
    if options.logs.is_empty() {
        return Err(EvalError::Input(
            "no logs to evaluate: give LOG files or --held-out DIR".into(),
        ));
    }
    for (path, _) in &options.logs {
        if !path.exists() {
            return Err(EvalError::Input(format!(
                "{}: no such file",
                path.display()
            )));
        }
    }
    let report = evaluate_loaded(&options, predictors, |line| tracing::info!("{line}"))?;
    if json {
        let text = serde_json::to_string_pretty(&report)
            .map_err(|e| EvalError::Input(format!("writing JSON: {e}")))?;
        println!("{text}");
    } else {
        print!("{report}");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_set_of_logs_lists_each_logs_calib_trajectory() {
        let metrics = |ate_m: f64| TrajectoryMetrics {
            frames: 60,
            path_m: 25.0,
            ate_m,
            ate_percent: Some(4.0 * ate_m),
            length_ratio: Some(1.0 + ate_m),
            rotation_median_deg: 0.5,
            ate_metric_m: Some(2.0 * ate_m),
        };
        let per_log = vec![
            LogTrajectory {
                log: "val/val-2003-5cam-stop-and-go.mcap".into(),
                metrics: metrics(0.25),
            },
            LogTrajectory {
                log: "val/val-2011-7cam-straight.mcap".into(),
                metrics: metrics(0.75),
            },
        ];
        let row = TrajectoryRow {
            method: "Rig3R Calib".into(),
            metadata: "all".into(),
            metrics: mean_trajectory(&[per_log[0].metrics, per_log[1].metrics]),
            logs: 2,
            metric_logs: 2,
            per_log,
        };
        let mut report = EvalReport {
            predictor: "test".into(),
            logs: Vec::new(),
            pose: Vec::new(),
            points: Vec::new(),
            trajectory: vec![row],
            discovery: Vec::new(),
            discovery_config: DiscoveryConfig::default(),
            time: Vec::new(),
            notes: Vec::new(),
            total_s: 0.0,
            point_confidence_threshold: 1.0,
            ego_length: EgoLength::Ground,
            pose_refinement: PoseRefinement::Images,
            reference_speed_mps: 7.8,
        };
        let text = report.to_string();
        let lines: Vec<&str> = text.lines().collect();
        let at = |needle: &str| {
            lines
                .iter()
                .position(|l| l.contains(needle))
                .unwrap_or_else(|| panic!("no {needle:?} in\n{text}"))
        };
        // The mean row, then each log under it with its own figures.
        let (mean, header, first, second) = (
            at("Rig3R Calib (all)"),
            at("per log, Rig3R Calib (all):"),
            at("val-2003-5cam-stop-and-go.mcap"),
            at("val-2011-7cam-straight.mcap"),
        );
        assert!(mean < header && header < first && first < second, "{text}");
        // Length and metric ATE: the mean 1.50 and 1.00, the logs 1.25 and 0.50, 1.75 and 1.50.
        assert!(
            lines[mean].contains(" 1.50 ") && lines[mean].ends_with(" 1.00    120"),
            "{text}"
        );
        assert!(
            lines[first].contains(" 1.25 ") && lines[first].ends_with(" 0.50     60"),
            "{text}"
        );
        assert!(
            lines[second].contains(" 1.75 ") && lines[second].ends_with(" 1.50     60"),
            "{text}"
        );
        assert!(!text.contains("val/val-"), "file names, not paths: {text}");
        // One log: its figures are the row's, no list.
        report.trajectory[0].per_log.truncate(1);
        assert!(!report.to_string().contains("per log"));
    }

    #[test]
    fn held_out_set_has_distinct_seeds_below_training_and_three_logs_per_discovery_rig() {
        let set = held_out_set();
        let mut seeds: Vec<u64> = set.iter().map(|l| l.config.seed).collect();
        seeds.sort_unstable();
        seeds.dedup();
        assert_eq!(seeds.len(), set.len(), "seeds repeat");
        assert!(seeds.iter().all(|&s| s < TRAINING_MIN_SEED));
        // Tests look logs up by rig, trajectory and speed: each once.
        for (i, a) in set.iter().enumerate() {
            for b in &set[i + 1..] {
                assert!(
                    (a.config.rig, a.config.trajectory, a.config.speed_mps)
                        != (b.config.rig, b.config.trajectory, b.config.speed_mps),
                    "{} and {} share rig, trajectory and speed",
                    a.file_name,
                    b.file_name
                );
            }
        }
        let discovery_logs = |rig: RigPreset| {
            set.iter()
                .filter(|l| l.config.rig == rig && l.role.discovery)
                .count()
        };
        for rig in [RigPreset::Mono, RigPreset::Front3, RigPreset::Seven] {
            assert_eq!(discovery_logs(rig), 3, "{rig}");
        }
        assert_eq!(set.iter().filter(|l| l.role.pose).count(), 12);
        // The first seven are the original set, unchanged in name.
        assert_eq!(set[6].file_name, "heldout-6-7cam-curve.mcap");
        // The speed-spread logs cover the training speeds evenly: their
        // mean is the sampler's mean cruise, and each trajectory kind
        // drives once in the slower half and once in the faster.
        let spread: Vec<&HeldOutLog> = set
            .iter()
            .filter(|l| l.config.seed >= SPEED_SPREAD_FIRST_SEED)
            .collect();
        assert_eq!(spread.len(), 8);
        let (low, high) = crate::train::sample::TRAINING_CRUISE_SPEED_MPS;
        let mean = spread.iter().map(|l| l.config.speed_mps).sum::<f64>() / 8.0;
        assert!((mean - 0.5 * (low + high)).abs() < 1e-9, "{mean}");
        assert!(spread
            .iter()
            .all(|l| l.config.speed_mps > low && l.config.speed_mps < high));
        for kind in TrajectoryKind::ALL {
            let speeds: Vec<f64> = spread
                .iter()
                .filter(|l| l.config.trajectory == kind)
                .map(|l| l.config.speed_mps)
                .collect();
            assert_eq!(speeds.len(), 2, "{kind}");
            assert!(speeds[0] < 0.5 * (low + high) && speeds[1] > 0.5 * (low + high));
        }
        assert_eq!(spread[0].file_name, "heldout-110-5cam-curve-3.75mps.mcap");
    }
}
