//! rig3r command line: thin clap front end over the library.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use rig3r::log::{LogReader, WireEncoding};
use rig3r::synth::{RigPreset, SynthConfig, TrajectoryKind};

#[derive(Parser)]
#[command(
    name = "rig3r",
    version,
    about = "Rig3R multi-camera reconstruction for MCAP drive logs",
    after_help = "Examples:\n  rig3r inspect sample-logs/5cam-15s.mcap\n  rig3r synth --rig 5cam --seed 1 --duration 15 -o drive.mcap\n  rig3r bench demux sample-logs/5cam-15s.mcap"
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
    /// Benchmarks that print figures and ratios measured in one run.
    #[command(subcommand)]
    Bench(BenchCommand),
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Demux + JPEG decode throughput against bare JPEG decoding of the same images.
    #[command(after_help = "Example:\n  rig3r bench demux sample-logs/5cam-15s.mcap --repeat 3")]
    Demux {
        log: PathBuf,
        #[arg(long, default_value_t = 3)]
        repeat: usize,
    },
}

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    if let Err(error) = run(Cli::parse()) {
        eprintln!("error: {error:#}");
        std::process::exit(1);
    }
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
