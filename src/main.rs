//! rig3r command line: thin clap front end over the library.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use rig3r::log::{LogReader, WireEncoding};
use rig3r::synth::{RigPreset, SynthConfig, TrajectoryKind};

#[derive(Parser)]
#[command(
    name = "rig3r",
    version,
    about = "Rig3R multi-camera reconstruction for MCAP drive logs",
    after_help = "Examples:\n  rig3r inspect sample-logs/5cam-15s.mcap\n  rig3r process sample-logs/5cam-15s.mcap -o out.mcap --report report.json\n  rig3r synth --rig 5cam --seed 1 --duration 15 -o drive.mcap\n  rig3r eval --held-out heldout/\n  rig3r bench demux sample-logs/5cam-15s.mcap"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum Encoding {
    /// Foxglove protobuf schemas
    Foxglove,
    /// ROS 2 CDR (sensor_msgs, tf2_msgs)
    Ros2,
}

/// How long a calibrated window's fused trajectory is made.
#[derive(Clone, Copy, ValueEnum)]
enum EgoLengthArg {
    /// The model's ego_gain.json, the same for every window
    Gain,
    /// Per window, the stretch that makes its frames of different timesteps agree best in the
    /// images through the model's depth (trajectory and points agree: sharper clouds); the
    /// gain where the images do not settle it
    Images,
    /// As images, with the depth of a flat road at z = 0 of the log's base frame instead of the
    /// model's (pixels looking down at the road only), then each step between timesteps its own
    /// length from the road, held to a speed the car reaches from the window before's at
    /// 5 m/s^2 (the best poses); the gain where the log has no base frame or the images do not
    /// settle it
    Ground,
}

impl From<EgoLengthArg> for rig3r::pipeline::EgoLength {
    fn from(arg: EgoLengthArg) -> Self {
        match arg {
            EgoLengthArg::Images => rig3r::pipeline::EgoLength::Images,
            EgoLengthArg::Gain => rig3r::pipeline::EgoLength::Gain,
            EgoLengthArg::Ground => rig3r::pipeline::EgoLength::Ground,
        }
    }
}

/// Whether poses are refined by their images.
#[derive(Clone, Copy, ValueEnum)]
enum PoseRefinementArg {
    /// The model's poses as they are
    Off,
    /// Moved to where the images agree best with the window's other frames through the model's
    /// depth. Windows the model saw without metadata: with a rig estimated by channel
    /// (`--metadata none`) each timestep's rig as one, else each frame's centre (rotations
    /// stay). Calibrated windows: the fused rig turned about the vertical (the base frame's, else
    /// the cameras' shared up) at one yaw rate per window, then each timestep's heading on its
    /// own (steps of at least 0.13 s); steps between timesteps whose cameras see their images
    /// again (a run of them also end to end) are standstills: length 0, no turn (with
    /// `--ego-length ground` or `images` also when off)
    Images,
}

impl From<PoseRefinementArg> for rig3r::pipeline::PoseRefinement {
    fn from(arg: PoseRefinementArg) -> Self {
        match arg {
            PoseRefinementArg::Off => rig3r::pipeline::PoseRefinement::Off,
            PoseRefinementArg::Images => rig3r::pipeline::PoseRefinement::Images,
        }
    }
}

#[derive(Subcommand)]
enum Command {
    /// Show a log's channels, cameras, calibration, extrinsics, skew and ground truth.
    #[command(after_help = "Example:\n  rig3r inspect sample-logs/5cam-15s.mcap --json")]
    Inspect {
        log: PathBuf,
        /// Print JSON for machines.
        #[arg(long)]
        json: bool,
    },
    /// Render a synthetic multi-camera drive log with ground truth.
    #[command(
        after_help = "Example:\n  rig3r synth --rig 5cam --seed 1 --duration 15 -o drive.mcap\n  rig3r synth --rig 7cam --trajectory curve --encoding ros2 -o ring.mcap"
    )]
    Synth {
        /// Rig preset: mono, stereo, 3cam, 5cam, 7cam.
        #[arg(long, default_value = "5cam")]
        rig: RigPreset,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Seconds of driving.
        #[arg(long, default_value_t = 10.0)]
        duration: f64,
        #[arg(long, value_enum, default_value = "foxglove")]
        encoding: Encoding,
        /// straight, curve, lane-change, stop-and-go.
        #[arg(long, default_value = "straight")]
        trajectory: TrajectoryKind,
        /// Cruise speed in m/s.
        #[arg(long, default_value_t = 10.0)]
        speed: f64,
        /// Camera frame rate in Hz.
        #[arg(long, default_value_t = 10.0)]
        fps: f64,
        /// Scale of the preset image sizes.
        #[arg(long, default_value_t = 1.0)]
        scale: f64,
        /// Largest camera trigger skew in ms (default: the preset's lidar-sweep skew).
        #[arg(long)]
        trigger_skew_ms: Option<f64>,
        /// Lidar scans per second for ground-truth points (0: none).
        #[arg(long, default_value_t = 2.0)]
        lidar_hz: f64,
        #[arg(long, default_value_t = 90)]
        jpeg_quality: u8,
        /// Leave out camera calibration messages.
        #[arg(long)]
        no_calibration: bool,
        /// Leave out static camera extrinsics.
        #[arg(long)]
        no_extrinsics: bool,
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Run Rig3R over a drive log and write poses, pointmaps and the rig calibration as MCAP.
    #[command(
        after_help = "Examples:\n  rig3r process sample-logs/5cam-15s.mcap -o out.mcap --report report.json\n  rig3r process drive.mcap -o out.mcap --metadata none   # discover the rig; the model gets no calibration\n  rig3r process drive.mcap -o out.mcap --self-calibrate   # discover the rig, then run the model given it (the default without calibration)\n  rig3r process drive.mcap -o out.mcap --random-weights  # check the plumbing without a model\n  rig3r process drive.mcap -o out.mcap --model models/my-model\n  rig3r process drive.mcap -o out.mcap --confidence 25%   # keep each frame's most confident 75% of points\n  rig3r process drive.mcap -o out.mcap --road-z -0.3   # the road is 0.3 m below the log's base frame (a base_link 0.3 m up)\n  rig3r process drive.mcap -o out.mcap --ego-length gain   # trajectory length from the model's ego gain, not the road\n\nThe output holds every input channel unchanged plus /rig3r/ channels that Foxglove\nand Rerun play (`rerun out.mcap`)."
    )]
    Process {
        log: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
        /// Model directory (config.json + model.safetensors; optional discovery.json: the clustering of rig discovery tuned for that model); default: the shipped models/metadata-free when the model gets no metadata (--metadata none, or a log without calibration), else models/default.
        #[arg(long)]
        model: Option<PathBuf>,
        /// Use a randomly initialized `small` model (plumbing checks only: its poses mean nothing).
        #[arg(long, conflicts_with = "model")]
        random_weights: bool,
        /// Replace the model by the log's ground-truth raymaps (a test double that checks the
        /// pipeline around the model; needs ground-truth poses in the log).
        #[arg(long, conflicts_with_all = ["model", "random_weights"])]
        ground_truth_raymaps: bool,
        /// Metadata the model gets: all, none, or a list of cam,time,rig (default: all when the
        /// log has calibration and extrinsics, none otherwise).
        #[arg(long)]
        metadata: Option<rig3r::rig::MetadataSelection>,
        /// Discover the rig in a first pass (the metadata-free model, no metadata), then run
        /// the model given each frame's channel, its timestamp and the discovered mountings.
        /// The default for a log without calibration when no model is named and the
        /// trajectory length is not from the road (`--metadata none` runs the first pass alone).
        #[arg(long, conflicts_with_all = ["metadata", "random_weights", "ground_truth_raymaps"])]
        self_calibrate: bool,
        /// Timesteps per window (default: as many as the frame budget allows).
        #[arg(long)]
        window_timesteps: Option<usize>,
        /// Timesteps between window starts (default: half a window; windows always overlap).
        #[arg(long)]
        stride: Option<usize>,
        /// Most frames per window.
        #[arg(long, default_value_t = rig3r::rig::DEFAULT_FRAME_BUDGET)]
        frame_budget: usize,
        /// Which points go into the point clouds: `50%` drops each frame's least confident
        /// half (the default: it suits any model's confidence scale), and all of a frame's
        /// points at its lowest confidence when others lie above it; a number such as `1.5`
        /// keeps the points with confidence at least that (confidence is 1 + exp(x) > 1).
        #[arg(long, default_value_t = rig3r::out::ConfidenceFilter::default())]
        confidence: rig3r::out::ConfidenceFilter,
        /// Keep every camera's own pose estimate. By default the cameras of each timestep are
        /// placed as one rigid body: from one fused rig pose and the calibrated mounting when the
        /// model is given the rig calibration, else from a rig pose per timestep and a mounting
        /// per channel estimated from the window's own poses.
        #[arg(long)]
        no_rigid_rig: bool,
        /// How long each calibrated window's fused rig trajectory is made (its direction is the
        /// model's).
        #[arg(long, value_enum, default_value = "ground")]
        ego_length: EgoLengthArg,
        /// Whether poses are refined by their images: the trajectory of windows the model saw
        /// without metadata (`--metadata none`, a first discovery pass), and the turn of
        /// calibrated rigs.
        #[arg(long, value_enum, default_value = "images")]
        pose_refinement: PoseRefinementArg,
        /// With --ego-length ground (the default): height of the road in the log's base frame,
        /// metres (0: the base frame is on the road, as base_footprint; -0.3 for a base_link 0.3 m
        /// up). A wrong height scales the trajectory by the cameras' true over assumed height
        #[arg(
            long,
            value_name = "M",
            default_value_t = 0.0,
            allow_negative_numbers = true
        )]
        road_z: f64,
        /// Rig discovery's clustering as JSON (any of rotation_tolerance_deg, centre_tolerance,
        /// focal_tolerance, threshold, min_rig_scale, min_window_share, size_merge_threshold), instead
        /// of the model directory's discovery.json or the defaults.
        #[arg(long, value_name = "FILE")]
        discovery: Option<PathBuf>,
        /// Also write the run report as JSON here.
        #[arg(long)]
        report: Option<PathBuf>,
        /// Also write a Rerun .rrd recording (needs the opt-in `rerun` cargo feature).
        #[arg(long)]
        rrd: Option<PathBuf>,
    },
    /// Score Rig3R against the ground truth of held-out logs: the paper's pose, pointmap,
    /// metadata-ablation and rig-discovery tables.
    #[command(
        after_help = "Examples:\n  rig3r eval --held-out heldout/   # the shipped models, as process runs them\n  rig3r eval --held-out heldout/ --model models/my-model\n  rig3r eval drive.mcap --ground-truth-raymaps --json\n\nThe held-out set (synthesized into DIR when missing) uses synth seeds 0..13 and 110..118; train on seeds >= 1000."
    )]
    Eval {
        /// Logs with ground truth (ego poses, extrinsics, calibration; lidar for the pointmap table).
        logs: Vec<PathBuf>,
        /// Also evaluate the fixed held-out set in this directory, synthesizing missing logs.
        #[arg(long)]
        held_out: Option<PathBuf>,
        /// Model directory (config.json + model.safetensors; optional discovery.json: the clustering of rig discovery tuned for that model) for every row; default: the shipped models as `process` picks them (models/metadata-free for the metadata-none rows, Unstr and rig discovery; models/default for the rest).
        #[arg(long)]
        model: Option<PathBuf>,
        /// Use a randomly initialized `small` model (a floor for the tables).
        #[arg(long, conflicts_with = "model")]
        random_weights: bool,
        /// Use the logs' ground-truth raymaps instead of a model (checks the evaluation itself).
        #[arg(long, conflicts_with_all = ["model", "random_weights"])]
        ground_truth_raymaps: bool,
        /// Pointmap table: leave out points below this confidence (1 + exp(x) > 1, so the
        /// default 1 scores every point on the image).
        #[arg(long, default_value_t = rig3r::eval::run::EVAL_CONFIDENCE_THRESHOLD)]
        confidence: f32,
        /// Rig discovery's clustering as JSON (any of rotation_tolerance_deg, centre_tolerance,
        /// focal_tolerance, threshold, min_rig_scale, min_window_share, size_merge_threshold), instead
        /// of the model directory's discovery.json or the defaults.
        #[arg(long, value_name = "FILE")]
        discovery: Option<PathBuf>,
        /// How long each calibrated window's fused rig trajectory is made (its direction is the
        /// model's).
        #[arg(long, value_enum, default_value = "ground")]
        ego_length: EgoLengthArg,
        /// Whether poses are refined by their images: the trajectory of windows the model saw
        /// without metadata (`--metadata none`, a first discovery pass), and the turn of
        /// calibrated rigs (the Calib rows).
        #[arg(long, value_enum, default_value = "images")]
        pose_refinement: PoseRefinementArg,
        /// Print JSON for machines.
        #[arg(long)]
        json: bool,
    },
    /// Benchmarks that print figures and ratios measured in one run.
    #[command(
        subcommand,
        after_help = "Examples:\n  rig3r bench model\n  rig3r bench kernels --repeat 30\n  rig3r bench demux sample-logs/5cam-15s.mcap\n  rig3r bench train"
    )]
    Bench(BenchCommand),
    /// Train Rig3R on synthetic rig windows rendered on the fly (paper §3.4 losses).
    #[command(
        after_help = "Examples:\n  rig3r train --out runs/small --steps 20000\n  rig3r train --out runs/small --resume runs/small --steps 40000\n  rig3r train --out runs/ft --resume models/default/checkpoint --train-config ft.json --steps 8000\n  rig3r train --out runs/mixed --steps 20000 --log drive1.mcap --log drive2.mcap --log-fraction 0.3\n\nWrites OUT/checkpoint-*/ (exact resume), OUT/loss.csv (per step: lr, loss terms, gradient\nnorm, seconds, frames and how many samples kept camera id, time, rig raymap), OUT/loss.png\nand OUT/model/ (config.json + model.safetensors, for `rig3r process --model`). Scene seeds\n1000.. are trained on; 0..100 are reserved for evaluation (the held-out set uses 0..12)."
    )]
    Train {
        /// Run directory.
        #[arg(long)]
        out: PathBuf,
        /// Continue from a checkpoint directory or a run directory's newest checkpoint, exactly
        /// as the run would have gone on (--steps still sets the total). With --train-config or
        /// any flag below that changes the training config, a fine-tune: weights, optimizer
        /// state, step and RNG continue, samples follow the changed config.
        #[arg(long)]
        resume: Option<PathBuf>,
        /// Total optimizer steps.
        #[arg(long)]
        steps: Option<u64>,
        /// Frames per training sample [default: 8].
        #[arg(long)]
        frames_per_sample: Option<usize>,
        /// Peak learning rate [default: 3e-4].
        #[arg(long)]
        lr: Option<f64>,
        /// Seed of samples and init [default: 0].
        #[arg(long)]
        seed: Option<u64>,
        /// Model preset (small, large) or a model config.json.
        #[arg(long, default_value = "small")]
        config: String,
        /// Full training config as JSON (TrainConfig); flags above override its fields.
        #[arg(long)]
        train_config: Option<PathBuf>,
        /// An MCAP log with ground truth (ego poses, extrinsics, calibration, lidar) to train
        /// on besides synthetic windows; repeat for several.
        #[arg(long = "log", value_name = "LOG")]
        logs: Vec<PathBuf>,
        /// Fraction of samples drawn from the --log logs [default: 0.5 with logs].
        #[arg(long)]
        log_fraction: Option<f64>,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Model forward time per window and achieved GFLOP/s against this machine's f32 matmul rate.
    #[command(after_help = "Example:\n  rig3r bench model --large-frames 2")]
    Model {
        /// Frames per window for the small preset.
        #[arg(long, default_value_t = 24)]
        small_frames: usize,
        /// Frames for the large (paper) preset; 0 skips it.
        #[arg(long, default_value_t = 2)]
        large_frames: usize,
        #[arg(long, default_value_t = 3)]
        repeat: usize,
    },
    /// Each fused CPU kernel of the small forward against the path it replaces, on a 24-frame
    /// window's shapes, with this machine's f32 matmul rate.
    #[command(after_help = "Example:\n  rig3r bench kernels --repeat 30")]
    Kernels {
        /// Interleaved passes per kernel and baseline (the best of each is reported).
        #[arg(long, default_value_t = 20)]
        repeat: usize,
    },
    /// Seconds per training step of the small preset (forward, backward, AdamW) and the FLOP
    /// rate that implies, against this machine's f32 matmul rate.
    #[command(after_help = "Example:\n  rig3r bench train --frames 12 --repeat 5")]
    Train {
        /// Frames per training sample (models/default was fine-tuned on 12, then on 24).
        #[arg(long, default_value_t = 12)]
        frames: usize,
        /// Timed steps after one warm-up step.
        #[arg(long, default_value_t = 5)]
        repeat: usize,
    },
    /// Demux + JPEG decode throughput against bare JPEG decoding of the same images.
    #[command(after_help = "Example:\n  rig3r bench demux sample-logs/5cam-15s.mcap --repeat 3")]
    Demux {
        log: PathBuf,
        #[arg(long, default_value_t = 3)]
        repeat: usize,
    },
}

/// Per camera, how far the calibration estimated from the rig raymaps is from
/// the log's (a fleet audit at a glance; the full record is in the report and
/// the `rig3r.rig_calibration` record). Nothing when the log has no
/// calibration to audit against.
fn print_calibration_audit(calibration: &rig3r::pipeline::RigCalibration) {
    // The reference camera alone is audited against the identity: nothing to show.
    if !calibration
        .cameras
        .iter()
        .any(|c| c.audit.is_some() && c.name != calibration.reference_camera)
    {
        return;
    }
    let unit = if calibration.metric { "m" } else { "units" };
    println!(
        "rig calibration from the images against the log's (rig = {}):",
        calibration.reference_camera
    );
    println!(
        "  {:<16} {:>7} {:>12} {:>16} {:>8} {:>8}",
        "camera", "frames", "rotation", "translation", "fx", "fy"
    );
    let percent = |p: Option<f64>| p.map_or_else(|| "-".to_string(), |p| format!("{p:+.1}%"));
    for camera in &calibration.cameras {
        let Some(audit) = &camera.audit else {
            let why = if camera.translation.is_none() {
                "no estimate"
            } else {
                "the log has no calibration for it"
            };
            println!("  {:<16} {:>7} ({why})", camera.name, camera.frames);
            continue;
        };
        println!(
            "  {:<16} {:>7} {:>8.2} deg {:>10.3} {unit:<5} {:>8} {:>8}",
            camera.name,
            camera.frames,
            audit.rotation_error_deg,
            audit.translation_error,
            percent(audit.fx_error_percent),
            percent(audit.fy_error_percent)
        );
    }
}

/// The shipped model `process` runs without `--model`: the metadata-free one
/// when the model gets no metadata (`--metadata none`, or a log without the
/// calibration the default needs), since without metadata it is much better
/// (models/metadata-free/README.md); else the default.
fn shipped_model_for(
    info: &rig3r::log::LogInfo,
    metadata: Option<rig3r::rig::MetadataSelection>,
) -> PathBuf {
    use rig3r::rig::MetadataSelection;
    let without_metadata = match metadata {
        Some(selection) => selection == MetadataSelection::NONE,
        None => {
            let reference = rig3r::rig::reference_camera(&info.cameras);
            MetadataSelection::default_for(&info.cameras, reference).0 == MetadataSelection::NONE
        }
    };
    let dir = rig3r::model::shipped_model_dir(without_metadata);
    if dir != rig3r::model::default_model_dir() {
        tracing::info!(
            "no metadata for the model: running {} (pass --model {} for the default)",
            dir.display(),
            rig3r::model::default_model_dir().display()
        );
    }
    dir
}

/// Whether a log lacks the calibration the model's rig metadata needs
/// (the case `process` self-calibrates by default; for one camera, its intrinsics).
fn without_rig_calibration(info: &rig3r::log::LogInfo) -> bool {
    use rig3r::rig::MetadataSelection;
    let reference = rig3r::rig::reference_camera(&info.cameras);
    !info.cameras.is_empty()
        && MetadataSelection::default_for(&info.cameras, reference).0 == MetadataSelection::NONE
}

/// A model directory for `process`, as a boxed predictor, its discovery clustering and its
/// ego gain.
fn load_model(
    dir: &Path,
) -> Result<(
    Box<dyn rig3r::pipeline::WindowPredictor>,
    rig3r::discovery::DiscoveryConfig,
    rig3r::pipeline::EgoGain,
)> {
    let loaded = rig3r::pipeline::LoadedModel::load_dir(dir, &candle_core::Device::Cpu)?;
    Ok((
        Box::new(loaded.predictor),
        loaded.discovery,
        loaded.ego_gain,
    ))
}

fn main() {
    // `rig3r inspect LOG | head` ends quietly, as other Unix tools do, instead of panicking
    // in println! on the closed pipe (Rust ignores SIGPIPE by default).
    #[cfg(unix)]
    // SAFETY: first thing in main, before any other thread exists; SIG_DFL is a valid action.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    rig3r::util::atomic_file::remove_partials_on_interrupt();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    if let Err(error) = run(Cli::parse()) {
        eprintln!("error: {}", error_chain(&error));
        std::process::exit(1);
    }
}

/// Writes the run report into the temporary file reserved before the run and renames it into place.
fn write_report(
    (file, mut writer): (
        rig3r::util::atomic_file::AtomicFile,
        std::io::BufWriter<std::fs::File>,
    ),
    json: &str,
) -> std::io::Result<()> {
    use std::io::Write;
    writer.write_all(json.as_bytes())?;
    writer
        .into_inner()
        .map_err(|e| e.into_error())?
        .sync_all()?;
    file.commit()
}

/// The error and its causes, leaving out each cause whose message the text so far already
/// holds: the library's errors repeat their source's message in their own.
fn error_chain(error: &anyhow::Error) -> String {
    let mut text = error.to_string();
    for cause in error.chain().skip(1) {
        let message = cause.to_string();
        if !text.contains(&message) {
            text.push_str(": ");
            text.push_str(&message);
        }
    }
    text
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Inspect { log, json } => inspect(&log, json),
        Command::Synth {
            rig,
            seed,
            duration,
            encoding,
            trajectory,
            speed,
            fps,
            scale,
            trigger_skew_ms,
            lidar_hz,
            jpeg_quality,
            no_calibration,
            no_extrinsics,
            output,
        } => {
            let config = SynthConfig {
                rig,
                seed,
                duration_s: duration,
                fps,
                trajectory,
                speed_mps: speed,
                encoding: match encoding {
                    Encoding::Foxglove => WireEncoding::Protobuf,
                    Encoding::Ros2 => WireEncoding::Cdr,
                },
                resolution_scale: scale,
                max_trigger_skew_ms: trigger_skew_ms,
                lidar_hz,
                jpeg_quality: jpeg_quality.clamp(1, 100),
                calibration: !no_calibration,
                extrinsics: !no_extrinsics,
                keep_images: false,
            };
            let started = std::time::Instant::now();
            let bar = rig3r::util::progress::bar(0, "timesteps");
            let manifest = rig3r::synth::synthesize(&config, &output, |done, total| {
                bar.set_length(total as u64);
                bar.set_position(done as u64);
                if bar.is_hidden() && (done % 50 == 0 || done == total) {
                    tracing::info!("synth: {done}/{total} timesteps");
                }
            })
            .with_context(|| format!("writing {}", output.display()))?;
            bar.finish_and_clear();
            let bytes = std::fs::metadata(&output).map(|m| m.len()).unwrap_or(0);
            println!(
                "wrote {}: {} cameras, {} frames, {} lidar scans, {:.1} MB in {:.1} s",
                output.display(),
                manifest.cameras.len(),
                manifest.frames.len(),
                manifest.lidar_clouds,
                bytes as f64 / 1e6,
                started.elapsed().as_secs_f64()
            );
            Ok(())
        }
        Command::Process {
            log,
            output,
            model,
            random_weights,
            ground_truth_raymaps,
            metadata,
            self_calibrate,
            window_timesteps,
            stride,
            frame_budget,
            confidence,
            no_rigid_rig,
            ego_length,
            pose_refinement,
            road_z,
            discovery,
            report,
            rrd,
        } => {
            let discovery = discovery
                .map(|path| rig3r::discovery::DiscoveryConfig::from_file(&path))
                .transpose()?;
            // Refused before the run, not after it: no output may replace the log or another output.
            let mut named: Vec<(&str, &Path)> = vec![("the log", &log), ("-o", &output)];
            named.extend(report.as_deref().map(|p| ("--report", p)));
            named.extend(rrd.as_deref().map(|p| ("--rrd", p)));
            for (k, (flag, path)) in named.iter().enumerate().skip(1) {
                if let Some((other, _)) = named[..k]
                    .iter()
                    .find(|(_, earlier)| rig3r::util::atomic_file::same_file(path, earlier))
                {
                    bail!(
                        "{flag} {} is also {other}; refusing to overwrite it",
                        path.display()
                    );
                }
            }
            if !road_z.is_finite() {
                bail!("--road-z {road_z}: the road's height in the base frame must be a number of metres");
            }
            // Created now, so an unwritable report path fails before the run, not after it.
            let report_file = report
                .as_deref()
                .map(|path| {
                    rig3r::util::atomic_file::AtomicFile::create(path, &[&log, &output])
                        .with_context(|| format!("the report {}", path.display()))
                })
                .transpose()?;
            #[cfg(not(feature = "rerun"))]
            if rrd.is_some() {
                bail!(
                    "--rrd needs the opt-in `rerun` cargo feature: build with `cargo build --release --features rerun`. Without it, Rerun opens the MCAP output directly: `rerun {}`",
                    output.display()
                );
            }
            rig3r::model::tune_allocator();
            // An explicit model is loaded before the scan, which reads the whole log: a bad
            // model directory fails at once (clap keeps --model apart from the two doubles).
            let explicit_model = model.as_deref().map(load_model).transpose()?;
            // The log is scanned once: the model choice, the ground-truth double and the
            // Rerun recording read what they need from this scan, and the pipeline runs on it.
            let scanned = rig3r::pipeline::ScannedLog::open(&log)?;
            #[cfg(feature = "rerun")]
            let mut rrd_sink = match &rrd {
                Some(path) => {
                    let info = &scanned.reader.info;
                    let reference = rig3r::rig::reference_camera(&info.cameras);
                    let names: Vec<String> = info.cameras.iter().map(|c| c.name.clone()).collect();
                    // The world is turned z-up when the reference camera's mounting is known.
                    // (`get`: a log without cameras fails in the pipeline, with the reason.)
                    let z_up = info
                        .cameras
                        .get(reference)
                        .is_some_and(|camera| camera.base_from_cam.is_some());
                    Some(rig3r::out::rrd::RrdSink::create(
                        path,
                        &[log.as_path(), output.as_path()],
                        &names,
                        reference,
                        z_up,
                        confidence,
                    )?)
                }
                None => None,
            };
            let mut options = rig3r::pipeline::ProcessOptions {
                metadata,
                window: rig3r::rig::WindowConfig {
                    timesteps: window_timesteps,
                    stride,
                    frame_budget,
                },
                point_filter: confidence,
                rigid_rig: if no_rigid_rig {
                    rig3r::pipeline::RigidRig::Off
                } else {
                    rig3r::pipeline::RigidRig::Estimated
                },
                ego_length: ego_length.into(),
                pose_refinement: pose_refinement.into(),
                road_z_m: road_z,
                ..Default::default()
            };
            // Two passes where asked, or by default for a log without calibration
            // run with the shipped models.
            let auto_self_calibrate = metadata.is_none()
                && explicit_model.is_none()
                && !random_weights
                && !ground_truth_raymaps
                && without_rig_calibration(&scanned.reader.info);
            let two_pass = self_calibrate || auto_self_calibrate;
            // --discovery, else the model directory's discovery.json, else the defaults.
            let mut model_discovery = None;
            let mut predictor: Box<dyn rig3r::pipeline::WindowPredictor> = if ground_truth_raymaps {
                Box::new(rig3r::pipeline::GroundTruthPredictor::new(
                    &scanned.reader.info,
                    rig3r::model::ModelConfig::small(),
                )?)
            } else if random_weights {
                let cfg = rig3r::model::ModelConfig::small();
                let model = rig3r::model::Rig3r::new_random(&cfg, 0, &candle_core::Device::Cpu)?;
                Box::new(rig3r::pipeline::ModelPredictor {
                    model,
                    name: "small preset, random weights (seed 0)".into(),
                })
            } else {
                let (predictor, clustering, ego_gain) = match explicit_model {
                    Some(loaded) => loaded,
                    // The second pass is given the rig metadata: the default model.
                    None if two_pass => load_model(&rig3r::model::default_model_dir())?,
                    None => load_model(&shipped_model_for(&scanned.reader.info, metadata))?,
                };
                model_discovery = Some(clustering);
                options.ego_gain = ego_gain;
                predictor
            };
            options.discovery = discovery.clone().or(model_discovery).unwrap_or_default();
            let discoverer = if two_pass {
                if auto_self_calibrate {
                    tracing::info!(
                        "no rig calibration in the log: discovering the rig first, then running the default model with it (--metadata none for the first pass alone)"
                    );
                }
                let (predictor, clustering, ego_gain) =
                    load_model(&rig3r::model::shipped_model_dir(true))?;
                let discover_options = rig3r::pipeline::ProcessOptions {
                    discovery: discovery.clone().unwrap_or(clustering),
                    ego_gain,
                    ..options.clone()
                };
                Some((predictor, discover_options))
            } else {
                None
            };
            let bar = rig3r::util::progress::bar(0, "windows");
            let mut shown: Option<rig3r::pipeline::Pass> = None;
            let mut progress = |pass: rig3r::pipeline::Pass, done: usize, total: usize| {
                use rig3r::pipeline::Pass;
                let what = match pass {
                    Pass::Discovery => " (pass 1: discovering the rig)",
                    // A log with calibration runs only this pass, unlabelled.
                    Pass::Calibrated if shown.is_none() => "",
                    Pass::Calibrated => " (pass 2)",
                    Pass::DiscoveryAgain => {
                        " (no calibration from pass 1: pass 1 again, for the recording)"
                    }
                };
                if shown != Some(pass) && !what.is_empty() {
                    shown = Some(pass);
                    bar.set_message(what.trim_start());
                }
                bar.set_length(total as u64);
                bar.set_position(done as u64);
                if bar.is_hidden() && (done.is_multiple_of(10) || done == total) {
                    tracing::info!("process: {done}/{total} windows{what}");
                }
            };
            let mut discoverer = discoverer;
            let run_with = |sink: &mut dyn rig3r::pipeline::WindowSink| match discoverer.as_mut() {
                Some((first, discover_options)) => rig3r::pipeline::process_self_calibrated(
                    scanned,
                    &output,
                    first.as_mut(),
                    discover_options,
                    predictor.as_mut(),
                    &options,
                    &mut progress,
                    sink,
                ),
                None => rig3r::pipeline::process_scanned_with_sink(
                    scanned,
                    &output,
                    predictor.as_mut(),
                    &options,
                    |done, total| progress(rig3r::pipeline::Pass::Calibrated, done, total),
                    sink,
                ),
            };
            #[cfg(feature = "rerun")]
            let result = match rrd_sink.as_mut() {
                Some(sink) => run_with(sink),
                None => run_with(&mut ()),
            };
            #[cfg(not(feature = "rerun"))]
            let result = run_with(&mut ());
            bar.finish_and_clear();
            let run = result?;
            #[cfg(feature = "rerun")]
            let rrd_done = match (rrd_sink, &rrd) {
                (Some(mut sink), Some(path)) => {
                    let rig_note = match &run.discovered_rig {
                        Some(rig) => format!(
                            ", the discovered rig ({} cameras)",
                            sink.log_discovered_rig(rig)?
                        ),
                        None => String::new(),
                    };
                    let (frames, points) = sink.counts();
                    sink.finish()?;
                    Some(format!(
                        "wrote {}: {frames} frames, {points} points{rig_note}",
                        path.display()
                    ))
                }
                _ => None,
            };
            for warning in &run.warnings {
                tracing::warn!("{warning}");
            }
            if let (Some(path), Some(file)) = (&report, report_file) {
                write_report(file, &serde_json::to_string_pretty(&run)?)
                    .with_context(|| format!("writing the report {}", path.display()))?;
            }
            println!(
                "wrote {}: {} windows, {} of {} frames posed, {:.1} images/s; metadata {}; {}",
                output.display(),
                run.windows,
                run.frames_posed,
                run.frames_in_log,
                run.images_per_s,
                run.metadata,
                run.scale_note
            );
            if let Some(rig) = &run.discovered_rig {
                let agreement = rig.channel_agreement_percent.map_or_else(String::new, |p| {
                    format!("; {p:.1}% of frames agree with their channels")
                });
                let plural = |n: usize| if n == 1 { "" } else { "s" };
                let mut dropped = String::new();
                if rig.absorbed_cameras > 0 {
                    let n = rig.absorbed_cameras;
                    dropped += &format!(
                        "; {n} cluster{} seen in too few windows joined the nearest camera",
                        plural(n)
                    );
                }
                if rig.dropped_cameras > 0 {
                    let n = rig.dropped_cameras;
                    dropped += &format!("; {n} cluster{} without frames left out", plural(n));
                }
                let (cameras, windows) = (rig.cameras.len(), rig.windows);
                println!(
                    "discovered rig: {cameras} camera{} over {windows} window{}, in {}{agreement}{dropped}",
                    plural(cameras),
                    plural(windows),
                    rig.units
                );
            }
            if let Some(calibration) = &run.self_calibration {
                let shares: Vec<String> = calibration
                    .channels
                    .iter()
                    .map(|c| match c.discovered_camera {
                        Some(id) => {
                            format!("{} = camera {id} ({:.0}%)", c.channel, c.share_percent)
                        }
                        None => format!("{} = its frames' mean", c.channel),
                    })
                    .collect();
                println!(
                    "self-calibrated: the model was given the rig discovered in a first pass ({:.1} s): {}",
                    calibration.first_pass_s,
                    shares.join(", ")
                );
            }
            // Only calibrated windows' lengths are chosen.
            if run.ego_length != rig3r::pipeline::EgoLength::Gain && run.rig_fused_frames > 0 {
                let through = if run.ego_length == rig3r::pipeline::EgoLength::Ground {
                    " of the road"
                } else {
                    ""
                };
                match run.photometric_stretch_median {
                    Some(median) => println!(
                        "trajectory length from the images{through} in {} window(s): median stretch {median:.2} (the model's ego gain is {:.2})",
                        run.photometric_windows, run.ego_gain.calibrated_for(run.cameras.len())
                    ),
                    None => println!(
                        "trajectory length: no calibrated window was settled by its images; the model's ego gain {:.2} was used",
                        run.ego_gain.calibrated_for(run.cameras.len())
                    ),
                }
                if let Some(median) = run.ground_depth_scale_median {
                    println!(
                        "points of {} window(s) scaled so the model's road lies at the calibrated camera heights: median factor {median:.2}",
                        run.ground_scaled_windows
                    );
                }
                if run.road_steps > 0 {
                    println!(
                        "step lengths from the road: {} of {} step(s) between timesteps set by their images",
                        run.road_steps_set, run.road_steps
                    );
                }
                if run.road_steps_held > 0 {
                    println!(
                        "step lengths held to speeds a car reaches from the window before ({} m/s^2, +-{} m/s): {} step(s)",
                        rig3r::pipeline::rigid::RAMP_ACCEL,
                        rig3r::pipeline::rigid::SPEED_SLACK,
                        run.road_steps_held
                    );
                }
            }
            if run.still_steps > 0 {
                println!(
                    "standstills: {} step(s) between timesteps whose images show the rig standing still",
                    run.still_steps
                );
            }
            if let Some(median) = run.yaw_rate_median_deg_s {
                println!(
                    "rig turned by its images in {} calibrated window(s): median yaw rate {median:.1} deg/s",
                    run.turned_windows
                );
            }
            if run.turn_steps > 0 {
                println!(
                    "turns between timesteps: {} of {} step(s) set by their images",
                    run.turn_steps_set, run.turn_steps
                );
            }
            if run.refined_windows > 0 {
                println!(
                    "poses of {} metadata-free window(s) refined by their images: {} frame(s) moved",
                    run.refined_windows, run.refined_frames
                );
            }
            print_calibration_audit(&run.rig_calibration);
            for (stage, seconds, share) in run.times.shares() {
                println!("  {stage:<11} {seconds:>8.3} s {:>5.1}%", share * 100.0);
            }
            #[cfg(feature = "rerun")]
            if let Some(line) = rrd_done {
                println!("{line}");
            }
            Ok(())
        }
        Command::Eval {
            logs,
            held_out,
            model,
            random_weights,
            ground_truth_raymaps,
            confidence,
            discovery,
            ego_length,
            pose_refinement,
            json,
        } => {
            use rig3r::eval::run::PredictorChoice;
            let discovery = discovery
                .map(|path| rig3r::discovery::DiscoveryConfig::from_file(&path))
                .transpose()?;
            let predictor = match (model, random_weights, ground_truth_raymaps) {
                (_, _, true) => PredictorChoice::GroundTruth,
                (_, true, _) => PredictorChoice::RandomWeights,
                (Some(dir), _, _) => PredictorChoice::ModelDir(dir),
                (None, _, _) => PredictorChoice::DefaultModel,
            };
            let logs = logs
                .into_iter()
                .map(|log| (log, rig3r::eval::run::LogRole::EVERY))
                .collect();
            let mut options = rig3r::eval::run::EvalOptions::new(logs, predictor);
            options.confidence_threshold = confidence;
            options.discovery = discovery;
            options.ego_length = ego_length.into();
            options.pose_refinement = pose_refinement.into();
            Ok(rig3r::eval::run::run_cli(
                options,
                held_out.as_deref(),
                json,
            )?)
        }
        Command::Bench(BenchCommand::Model {
            small_frames,
            large_frames,
            repeat,
        }) => {
            rig3r::model::tune_allocator();
            let options = rig3r::model::BenchOptions {
                small_frames: small_frames.max(1),
                large_frames: (large_frames > 0).then_some(large_frames),
                repeats: repeat.max(1),
                ..Default::default()
            };
            let report = rig3r::model::bench_forward(&options, &candle_core::Device::Cpu)?;
            println!("{report}");
            Ok(())
        }
        Command::Bench(BenchCommand::Train { frames, repeat }) => {
            rig3r::model::tune_allocator();
            let report = rig3r::train::bench::bench_training(
                &rig3r::model::ModelConfig::small(),
                frames.max(1),
                repeat.max(1),
            )?;
            println!("{report}");
            Ok(())
        }
        Command::Bench(BenchCommand::Kernels { repeat }) => {
            rig3r::model::tune_allocator();
            println!("{}", rig3r::model::bench_kernels(repeat.max(1))?);
            Ok(())
        }
        Command::Train {
            out,
            resume,
            steps,
            frames_per_sample,
            lr,
            seed,
            config,
            train_config,
            logs,
            log_fraction,
        } => {
            rig3r::model::tune_allocator();
            let options = rig3r::train::TrainFlags {
                out,
                resume,
                steps,
                frames_per_sample,
                lr,
                seed,
                model: config,
                train_config,
                logs,
                log_fraction,
            }
            .options()?;
            let summary = rig3r::train::run_training(&options, |p| {
                println!("{}", p.line());
            })?;
            println!("{summary}");
            Ok(())
        }
        Command::Bench(BenchCommand::Demux { log, repeat }) => {
            let report = rig3r::log::bench::bench_demux(&log, repeat.max(1))?;
            println!("{report}");
            Ok(())
        }
    }
}

fn inspect(path: &PathBuf, json: bool) -> Result<()> {
    if !path.exists() {
        bail!("{}: no such file", path.display());
    }
    let reader = LogReader::open(path)?;
    let info = &reader.info;
    if json {
        let report = rig3r::log::inspect::InspectReport::from(info);
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    print!("{}", rig3r::log::inspect::InspectReport::from(info));
    Ok(())
}
