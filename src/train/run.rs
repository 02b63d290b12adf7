//! A whole training run as the CLI drives it: output directory, loss CSV and
//! plot, periodic checkpoints, and samples rendered one step ahead on a
//! second thread while the current step trains.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::Instant;

use candle_core::Device;

use super::config::{SynthSampleConfig, TrainConfig};
use super::log_source::{LogSource, MixedSource};
use super::loss::LossValues;
use super::plot::write_loss_plot;
use super::sample::{SampleSource, SynthSource, TrainingSample};
use super::trainer::{
    checkpoint_name, list_checkpoints, read_checkpoint_state, resolve_checkpoint, samples_for_step,
    SampleMix, StepRecord, Trainer,
};
use super::TrainError;
use crate::model::ModelConfig;

pub const LOSS_CSV: &str = "loss.csv";
pub const LOSS_PNG: &str = "loss.png";
pub const MODEL_DIR: &str = "model";

/// What `rig3r train` asks for.
#[derive(Debug, Clone)]
pub struct TrainOptions {
    /// Run directory: checkpoint-*/, loss.csv, loss.png, model/.
    pub out: PathBuf,
    /// A checkpoint directory, or a run directory (its newest checkpoint).
    /// The checkpoint's configs are used; `config` and `model` are ignored.
    pub resume: Option<PathBuf>,
    /// Replaces the total step count (fresh runs: `config.steps`).
    pub steps: Option<u64>,
    pub config: TrainConfig,
    /// With `resume`: replaces the checkpoint's training config (a
    /// fine-tune; None continues the original run exactly).
    pub resume_config: Option<TrainConfig>,
    pub model: ModelConfig,
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct TrainSummary {
    pub first_step: u64,
    pub last_step: u64,
    pub last_loss: Option<LossValues>,
    pub samples_per_s: f64,
    pub model_dir: PathBuf,
}

/// Progress of one step for the caller to print.
#[derive(Debug, Clone, Copy)]
pub struct StepProgress {
    pub record: StepRecord,
    pub total_steps: u64,
    /// Samples per second of wall time over this step, waiting included.
    pub samples_per_s: f64,
}

fn io_error(path: &Path, source: std::io::Error) -> TrainError {
    TrainError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// Rows of an existing loss.csv up to `max_step` (a resumed run rewrites
/// the rest); malformed rows are skipped. Rows of files written before the
/// sample-mix columns (8 fields) are kept, without a mix.
fn read_loss_csv(path: &Path, max_step: u64) -> Vec<StepRecord> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Vec::new();
    };
    text.lines()
        .skip(1)
        .filter_map(|line| {
            let fields: Vec<&str> = line.split(',').map(str::trim).collect();
            if fields.len() != 8 && fields.len() != 12 {
                return None;
            }
            let f: Vec<f64> = fields[..8]
                .iter()
                .map(|v| v.parse::<f64>())
                .collect::<Result<_, _>>()
                .ok()?;
            let counts: Option<Vec<u32>> =
                fields[8..].iter().map(|v| v.parse::<u32>().ok()).collect();
            let samples = match counts.as_deref() {
                Some([frames, kept_camera, kept_time, kept_rig]) => Some(SampleMix {
                    frames: *frames,
                    kept_camera: *kept_camera,
                    kept_time: *kept_time,
                    kept_rig: *kept_rig,
                }),
                _ => None,
            };
            Some(StepRecord {
                step: f[0] as u64,
                lr: f[1],
                loss: LossValues {
                    total: f[2],
                    pointmap: f[3],
                    pose: f[4],
                    rig: f[5],
                },
                grad_norm: f[6],
                seconds: f[7],
                samples,
            })
        })
        .filter(|r| r.step <= max_step)
        .collect()
}

fn write_loss_csv(path: &Path, records: &[StepRecord]) -> Result<(), TrainError> {
    let mut text = String::from(StepRecord::CSV_HEADER);
    text.push('\n');
    for r in records {
        text.push_str(&r.csv_row());
        text.push('\n');
    }
    std::fs::write(path, text).map_err(|e| io_error(path, e))
}

/// Deletes all but the newest `keep` checkpoints (0 keeps all).
fn prune_checkpoints(run_dir: &Path, keep: usize) -> Result<(), TrainError> {
    if keep == 0 {
        return Ok(());
    }
    let found = list_checkpoints(run_dir)?;
    let excess = found.len().saturating_sub(keep);
    for (_, path) in found.into_iter().take(excess) {
        std::fs::remove_dir_all(&path).map_err(|e| io_error(&path, e))?;
    }
    Ok(())
}

/// Trains until the configured step count, writing everything under
/// `options.out`; `on_step` sees every step.
pub fn run_training(
    options: &TrainOptions,
    mut on_step: impl FnMut(&StepProgress),
) -> Result<TrainSummary, TrainError> {
    let device = Device::Cpu;
    let out = &options.out;
    std::fs::create_dir_all(out).map_err(|e| io_error(out, e))?;
    let mut trainer = match &options.resume {
        Some(path) => {
            let checkpoint = resolve_checkpoint(path)?;
            let state = read_checkpoint_state(&checkpoint)?;
            let train_config = options
                .resume_config
                .clone()
                .unwrap_or_else(|| state.train_config.clone());
            let source = sample_source(&train_config, &state.model_config)?;
            if options.resume_config.is_some() {
                tracing::info!(
                    "fine-tuning from {} at step {} with a changed training config",
                    checkpoint.display(),
                    state.step
                );
            } else {
                tracing::info!("resuming {} at step {}", checkpoint.display(), state.step);
            }
            Trainer::resume(
                &checkpoint,
                source,
                options.steps,
                options.resume_config.clone(),
                &device,
            )?
        }
        None => {
            // A fresh run into an earlier run's directory would mix the two: its loss
            // history cut, its checkpoints interleaved with the new ones and pruned.
            let earlier = list_checkpoints(out)?;
            if !earlier.is_empty() || out.join(LOSS_CSV).exists() {
                return Err(TrainError::Config(format!(
                    "{} already holds a run ({} checkpoints, the newest at step {}); continue it with --resume {}, or train into another --out",
                    out.display(),
                    earlier.len(),
                    earlier.last().map_or(0, |(step, _)| *step),
                    out.display()
                )));
            }
            let mut config = options.config.clone();
            if let Some(steps) = options.steps {
                config.steps = steps;
            }
            let source = sample_source(&config, &options.model)?;
            Trainer::new(config, options.model.clone(), source, &device)?
        }
    };
    tracing::info!("training on {}", trainer.source().describe());
    let config = trainer.config().clone();
    let first_step = trainer.step();
    let csv_path = out.join(LOSS_CSV);
    let mut records = read_loss_csv(&csv_path, first_step);
    write_loss_csv(&csv_path, &records)?;
    let mut csv = std::fs::OpenOptions::new()
        .append(true)
        .open(&csv_path)
        .map_err(|e| io_error(&csv_path, e))?;

    // Samples are pure functions of (seed, step): rendering them ahead on
    // another thread changes timing only, never the result.
    let (sender, receiver) = mpsc::sync_channel::<Result<Vec<TrainingSample>, TrainError>>(2);
    let producer = {
        let source = trainer.source().clone();
        let config = config.clone();
        std::thread::spawn(move || {
            for step in first_step..config.steps {
                let samples = samples_for_step(source.as_ref(), &config, step);
                if sender.send(samples).is_err() {
                    break;
                }
            }
        })
    };

    let started = Instant::now();
    let mut last_loss = None;
    let mut last_tick = Instant::now();
    while trainer.step() < config.steps {
        let samples = receiver
            .recv()
            .map_err(|_| TrainError::Sample("the sample thread stopped".into()))??;
        let record = trainer.train_step(&samples)?;
        writeln!(csv, "{}", record.csv_row()).map_err(|e| io_error(&csv_path, e))?;
        records.push(record);
        last_loss = Some(record.loss);
        let now = Instant::now();
        let samples_per_s =
            config.samples_per_step as f64 / now.duration_since(last_tick).as_secs_f64().max(1e-9);
        last_tick = now;
        on_step(&StepProgress {
            record,
            total_steps: config.steps,
            samples_per_s,
        });
        let step = trainer.step();
        let due = config.checkpoint_every > 0 && step.is_multiple_of(config.checkpoint_every);
        if due || step == config.steps {
            trainer.save_checkpoint(&out.join(checkpoint_name(step)))?;
            prune_checkpoints(out, config.keep_checkpoints)?;
            write_loss_plot(&records, &out.join(LOSS_PNG))?;
            trainer.save_model(&out.join(MODEL_DIR))?;
        }
    }
    drop(receiver);
    // The producer ends at its next send; its result holds nothing we need.
    let _ = producer.join();
    write_loss_plot(&records, &out.join(LOSS_PNG))?;
    let model_dir = out.join(MODEL_DIR);
    trainer.save_model(&model_dir)?;
    let trained = (trainer.step() - first_step) as f64 * config.samples_per_step as f64;
    Ok(TrainSummary {
        first_step,
        last_step: trainer.step(),
        last_loss,
        samples_per_s: trained / started.elapsed().as_secs_f64().max(1e-9),
        model_dir,
    })
}

/// The synthetic sample source for a config: windows of
/// `frames_per_sample`, with metadata-free pairs mixed in when
/// `synth.pair_fraction` is set.
pub fn synth_source(config: &TrainConfig, model: &ModelConfig) -> Arc<dyn SampleSource> {
    let windows = SynthSource::new(model, config.frames_per_sample, config.synth.clone());
    if config.synth.pair_fraction <= 0.0 {
        return Arc::new(windows);
    }
    let pairs = SynthSource::new(
        model,
        2,
        SynthSampleConfig {
            min_frames: 0,
            no_metadata_probability: 1.0,
            pair_fraction: 0.0,
            ..config.synth.clone()
        },
    );
    Arc::new(PairMixSource {
        windows,
        pairs,
        pair_fraction: config.synth.pair_fraction,
    })
}

/// Metadata-free pairs for a fraction of the samples, windows for the rest;
/// the choice per sample is a pure function of `(seed, step, index)`.
pub struct PairMixSource {
    pub windows: SynthSource,
    pub pairs: SynthSource,
    /// Probability that a sample is a pair.
    pub pair_fraction: f64,
}

impl SampleSource for PairMixSource {
    fn sample(&self, seed: u64, step: u64, index: usize) -> Result<TrainingSample, TrainError> {
        let mut rng = SynthSource::rng(seed ^ 0x5041_4952, step, index);
        if rng.chance(self.pair_fraction) {
            self.pairs.sample(seed, step, index)
        } else {
            self.windows.sample(seed, step, index)
        }
    }

    fn describe(&self) -> String {
        format!(
            "{:.0}% metadata-free pairs; {:.0}% {}",
            100.0 * self.pair_fraction,
            100.0 * (1.0 - self.pair_fraction),
            self.windows.describe()
        )
    }
}

/// The config's sample source: synthetic windows, mixed with windows from
/// the configured logs when there are any (the logs are decoded here).
pub fn sample_source(
    config: &TrainConfig,
    model: &ModelConfig,
) -> Result<Arc<dyn SampleSource>, TrainError> {
    if config.logs.paths.is_empty() {
        return Ok(synth_source(config, model));
    }
    let logs = LogSource::open(
        &config.logs.paths,
        model,
        config.frames_per_sample,
        config.synth.clone(),
    )?;
    Ok(Arc::new(MixedSource {
        synth: SynthSource::new(model, config.frames_per_sample, config.synth.clone()),
        logs,
        log_fraction: config.logs.fraction,
    }))
}

/// The `rig3r train` flags, turned into [`TrainOptions`] by [`TrainFlags::options`].
#[derive(Debug, Clone)]
pub struct TrainFlags {
    pub out: PathBuf,
    pub resume: Option<PathBuf>,
    pub steps: Option<u64>,
    /// These three, the logs and `train_config` replace the fields they set
    /// (of the file, else of the checkpoint when resuming, else the defaults).
    pub frames_per_sample: Option<usize>,
    pub lr: Option<f64>,
    pub seed: Option<u64>,
    /// Preset name (`small`, `large`) or a path to a model config.json.
    pub model: String,
    /// A TrainConfig JSON file; the flags override its fields.
    pub train_config: Option<PathBuf>,
    /// Logs with ground truth to mix in (replace the config's when given).
    pub logs: Vec<PathBuf>,
    /// Fraction of samples from `logs` (default 0.5 when logs are given).
    pub log_fraction: Option<f64>,
}

impl TrainFlags {
    pub fn options(&self) -> Result<TrainOptions, TrainError> {
        let changes_config = self.train_config.is_some()
            || self.frames_per_sample.is_some()
            || self.lr.is_some()
            || self.seed.is_some()
            || !self.logs.is_empty()
            || self.log_fraction.is_some();
        let mut config = match (&self.train_config, &self.resume) {
            (Some(path), _) => {
                let text = std::fs::read_to_string(path).map_err(|e| io_error(path, e))?;
                TrainConfig::from_json(&text)
                    .map_err(|e| TrainError::Config(format!("{}: {e}", path.display())))?
            }
            (None, Some(resume)) => {
                read_checkpoint_state(&resolve_checkpoint(resume)?)?.train_config
            }
            (None, None) => TrainConfig::default(),
        };
        if let Some(frames) = self.frames_per_sample {
            config.frames_per_sample = frames;
        }
        if let Some(lr) = self.lr {
            config.optimizer.lr = lr;
        }
        if let Some(seed) = self.seed {
            config.seed = seed;
        }
        if !self.logs.is_empty() {
            config.logs.paths = self.logs.clone();
            config.logs.fraction = self.log_fraction.unwrap_or(0.5);
        } else if let Some(fraction) = self.log_fraction {
            config.logs.fraction = fraction;
        }
        config.validate()?;
        let model = match ModelConfig::preset(&self.model) {
            Ok(model) => model,
            Err(_) if Path::new(&self.model).is_file() => {
                let path = Path::new(&self.model);
                let text = std::fs::read_to_string(path).map_err(|e| io_error(path, e))?;
                ModelConfig::from_json(&text)
                    .map_err(|e| TrainError::Config(format!("{}: {e}", path.display())))?
            }
            Err(e) => {
                return Err(TrainError::Config(format!(
                    "--config {}: {e}, and no such config file",
                    self.model
                )))
            }
        };
        Ok(TrainOptions {
            out: self.out.clone(),
            resume: self.resume.clone(),
            steps: self.steps,
            resume_config: (self.resume.is_some() && changes_config).then(|| config.clone()),
            config,
            model,
        })
    }
}

impl StepProgress {
    /// One log line: step, learning rate, loss terms, gradient norm, speed.
    pub fn line(&self) -> String {
        let r = &self.record;
        format!(
            "step {:>6}/{} lr {:.2e} loss {:.4} (pmap {:.4} pose {:.4} rig {:.4}) |g| {:.3} {:.3} s/step {:.2} samples/s",
            r.step,
            self.total_steps,
            r.lr,
            r.loss.total,
            r.loss.pointmap,
            r.loss.pose,
            r.loss.rig,
            r.grad_norm,
            r.seconds,
            self.samples_per_s
        )
    }
}

impl std::fmt::Display for TrainSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "trained steps {}..{} at {:.2} samples/s; model in {}",
            self.first_step,
            self.last_step,
            self.samples_per_s,
            self.model_dir.display()
        )?;
        if let Some(loss) = &self.last_loss {
            write!(
                f,
                "; last loss {:.4} (pmap {:.4} pose {:.4} rig {:.4})",
                loss.total, loss.pointmap, loss.pose, loss.rig
            )?;
        }
        Ok(())
    }
}
