//! The training loop state: model in differentiable ops mode over a
//! `VarMap`, our AdamW, the sample source, and exact checkpoints.
//!
//! Checkpoint layout (`checkpoint-00001234/`):
//! - `state.safetensors`: `param.{name}`, `adam_m.{name}`, `adam_v.{name}`
//!   for every parameter (f32, bit-exact).
//! - `state.json`: [`CheckpointState`]: step, sample-stream position, the
//!   train and model configs.
//!
//! Samples are a pure function of `(seed, step, index)`, so the generator
//! state to restore is the pair (seed, next step).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use super::adamw::AdamW;
use super::config::TrainConfig;
use super::loss::{compute_losses, LossValues, Targets};
use super::sample::{SampleSource, TrainingSample};
use super::TrainError;
use crate::model::{FrameMetadata, ModelConfig, OpsMode, Rig3r, CONFIG_FILE, WEIGHTS_FILE};

pub const CHECKPOINT_STATE_FILE: &str = "state.json";
pub const CHECKPOINT_TENSORS_FILE: &str = "state.safetensors";
const CHECKPOINT_FORMAT: u32 = 1;

/// Position of the sample stream: the next step's samples are
/// `source.sample(seed, next_step, 0..samples_per_step)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SampleRngState {
    pub seed: u64,
    pub next_step: u64,
}

/// `state.json` of a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointState {
    pub format: u32,
    /// Optimizer updates applied.
    pub step: u64,
    pub rng: SampleRngState,
    pub train_config: TrainConfig,
    pub model_config: ModelConfig,
}

/// One optimizer step's figures (a row of loss.csv).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StepRecord {
    /// Updates applied after this step (1 for the first step).
    pub step: u64,
    pub lr: f64,
    pub loss: LossValues,
    pub grad_norm: f64,
    /// Wall time of forward, backward and update.
    pub seconds: f64,
    /// What the step's samples were; `None` in rows of loss.csv files
    /// written before these columns existed.
    pub samples: Option<SampleMix>,
}

/// Frames and kept metadata of one step's samples, so that loss.csv can be
/// split by metadata setting (e.g. the pose loss of samples without a rig
/// raymap, the Unstr-like case).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct SampleMix {
    /// Frames over all samples of the step.
    pub frames: u32,
    /// Samples that kept the camera id, the time, the rig raymap.
    pub kept_camera: u32,
    pub kept_time: u32,
    pub kept_rig: u32,
}

impl SampleMix {
    pub fn of(samples: &[TrainingSample]) -> Self {
        let kept = |has: fn(&FrameMetadata) -> bool| {
            samples
                .iter()
                .filter(|s| s.metadata.first().is_some_and(has))
                .count() as u32
        };
        Self {
            frames: samples.iter().map(|s| s.frame_count() as u32).sum(),
            kept_camera: kept(|m| m.camera_id.is_some()),
            kept_time: kept(|m| m.time_s.is_some()),
            kept_rig: kept(|m| m.rig_raymap.is_some()),
        }
    }
}

impl StepRecord {
    pub const CSV_HEADER: &'static str =
        "step,lr,total,pointmap,pose,rig,grad_norm,seconds,frames,kept_camera,kept_time,kept_rig";

    pub fn csv_row(&self) -> String {
        let samples = match &self.samples {
            Some(m) => format!(
                "{},{},{},{}",
                m.frames, m.kept_camera, m.kept_time, m.kept_rig
            ),
            None => ",,,".to_string(),
        };
        format!(
            "{},{:e},{},{},{},{},{},{:.4},{samples}",
            self.step,
            self.lr,
            self.loss.total,
            self.loss.pointmap,
            self.loss.pose,
            self.loss.rig,
            self.grad_norm,
            self.seconds
        )
    }
}

/// Model, optimizer and sample source of one run.
pub struct Trainer {
    config: TrainConfig,
    model_config: ModelConfig,
    model: Rig3r,
    optimizer: AdamW,
    source: Arc<dyn SampleSource>,
    device: Device,
}

fn io_error(path: &Path, source: std::io::Error) -> TrainError {
    TrainError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// A training model over `varmap`: differentiable ops so that every
/// parameter gets its gradient (fused ops have no backward).
fn training_model(
    model_config: &ModelConfig,
    varmap: &VarMap,
    device: &Device,
) -> Result<Rig3r, TrainError> {
    let vb = VarBuilder::from_varmap(varmap, DType::F32, device);
    let mut model = Rig3r::from_var_builder(model_config, vb)?;
    model.set_ops_mode(OpsMode::Differentiable);
    Ok(model)
}

fn varmap_vars(varmap: &VarMap) -> Result<Vec<(String, Var)>, TrainError> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| TrainError::Optimizer("VarMap lock poisoned".into()))?;
    Ok(data.iter().map(|(k, v)| (k.clone(), v.clone())).collect())
}

impl Trainer {
    /// A fresh run: random weights from `config.seed`, zero moments.
    pub fn new(
        config: TrainConfig,
        model_config: ModelConfig,
        source: Arc<dyn SampleSource>,
        device: &Device,
    ) -> Result<Self, TrainError> {
        config.validate()?;
        let init = Rig3r::new_random(&model_config, config.seed, device)?;
        let varmap = init.to_varmap()?;
        let model = training_model(&model_config, &varmap, device)?;
        let optimizer = AdamW::new(varmap_vars(&varmap)?, config.optimizer.clone())?;
        Ok(Self {
            config,
            model_config,
            model,
            optimizer,
            source,
            device: device.clone(),
        })
    }

    /// Continues the run saved in `checkpoint` exactly. `steps` replaces
    /// the total step count (and so the cosine schedule's end) when given.
    /// `config`: None continues the checkpoint's training config exactly;
    /// Some fine-tunes (weights, optimizer state, step and RNG continue,
    /// samples and hyperparameters follow the new config).
    pub fn resume(
        checkpoint: &Path,
        source: Arc<dyn SampleSource>,
        steps: Option<u64>,
        config: Option<TrainConfig>,
        device: &Device,
    ) -> Result<Self, TrainError> {
        let state = read_checkpoint_state(checkpoint)?;
        let mut config = config.unwrap_or_else(|| state.train_config.clone());
        if let Some(steps) = steps {
            config.steps = steps;
        }
        let mut trainer = Self::new(config, state.model_config.clone(), source, device)?;
        let tensors_path = checkpoint.join(CHECKPOINT_TENSORS_FILE);
        let tensors = candle_core::safetensors::load(&tensors_path, device)
            .map_err(|e| TrainError::Checkpoint(format!("{}: {e}", tensors_path.display())))?;
        let origin = tensors_path.display().to_string();
        let expected = trainer.optimizer.params.len() * 3;
        if tensors.len() != expected {
            return Err(TrainError::Checkpoint(format!(
                "{origin}: {} tensors, the model config needs {expected} (param, adam_m, adam_v per parameter)",
                tensors.len()
            )));
        }
        for param in &mut trainer.optimizer.params {
            let fetch = |prefix: &str| -> Result<Tensor, TrainError> {
                let key = format!("{prefix}.{}", param.name);
                let tensor = tensors.get(&key).ok_or_else(|| {
                    TrainError::Checkpoint(format!("{origin}: tensor `{key}` is missing"))
                })?;
                if tensor.dims() != param.var.as_tensor().dims() || tensor.dtype() != DType::F32 {
                    return Err(TrainError::Checkpoint(format!(
                        "{origin}: tensor `{key}` is {:?} {:?}, expected f32 {:?}",
                        tensor.dtype(),
                        tensor.dims(),
                        param.var.as_tensor().dims()
                    )));
                }
                Ok(tensor.clone())
            };
            param.var.set(&fetch("param")?)?;
            param.m = fetch("adam_m")?;
            param.v = fetch("adam_v")?;
        }
        trainer.optimizer.step = state.step;
        Ok(trainer)
    }

    pub fn config(&self) -> &TrainConfig {
        &self.config
    }

    pub fn model_config(&self) -> &ModelConfig {
        &self.model_config
    }

    /// The training model (differentiable ops, weights in Vars).
    pub fn model(&self) -> &Rig3r {
        &self.model
    }

    /// Optimizer updates applied so far.
    pub fn step(&self) -> u64 {
        self.optimizer.step
    }

    pub fn optimizer(&self) -> &AdamW {
        &self.optimizer
    }

    pub fn source(&self) -> &Arc<dyn SampleSource> {
        &self.source
    }

    /// Current parameter values by name (detached copies).
    pub fn weights(&self) -> BTreeMap<String, Tensor> {
        self.optimizer
            .params
            .iter()
            .map(|p| (p.name.clone(), p.var.as_tensor().detach()))
            .collect()
    }

    /// The samples of the next step (a pure function of seed and step).
    pub fn next_samples(&self) -> Result<Vec<TrainingSample>, TrainError> {
        samples_for_step(self.source.as_ref(), &self.config, self.step())
    }

    /// Loss values and per-parameter gradients (in optimizer order),
    /// averaged over `samples`, without updating anything.
    pub fn loss_and_grads(
        &self,
        samples: &[TrainingSample],
    ) -> Result<(LossValues, Vec<Tensor>), TrainError> {
        if samples.is_empty() {
            return Err(TrainError::Sample(
                "a step needs at least one sample".into(),
            ));
        }
        let scale = 1.0 / samples.len() as f64;
        let mut summed: Option<Vec<Tensor>> = None;
        let mut values = LossValues::default();
        for sample in samples {
            let input = sample.to_input(&self.device)?;
            let targets = Targets::new(sample, &self.device)?;
            let prediction = self.model.forward(&input)?;
            let losses = compute_losses(&prediction, &targets, &self.config.loss)?;
            let v = losses.values()?;
            values.total += v.total * scale;
            values.pointmap += v.pointmap * scale;
            values.pose += v.pose * scale;
            values.rig += v.rig * scale;
            let grads = self.optimizer.collect_grads(&losses.total.backward()?)?;
            summed = Some(match summed {
                None => grads,
                Some(acc) => acc
                    .iter()
                    .zip(&grads)
                    .map(|(a, g)| a + g)
                    .collect::<candle_core::Result<Vec<_>>>()?,
            });
        }
        let grads = summed.unwrap_or_default();
        let grads = if samples.len() > 1 {
            grads
                .iter()
                .map(|g| g * scale)
                .collect::<candle_core::Result<Vec<_>>>()?
        } else {
            grads
        };
        Ok((values, grads))
    }

    /// Parameter names in optimizer order (matches [`Trainer::loss_and_grads`]).
    pub fn param_names(&self) -> Vec<String> {
        self.optimizer
            .params
            .iter()
            .map(|p| p.name.clone())
            .collect()
    }

    /// One optimizer step on `samples`.
    pub fn train_step(&mut self, samples: &[TrainingSample]) -> Result<StepRecord, TrainError> {
        let started = Instant::now();
        let lr = self.config.learning_rate(self.step());
        let (loss, grads) = self.loss_and_grads(samples)?;
        if !loss.total.is_finite() {
            return Err(TrainError::Optimizer(format!(
                "loss is {} at step {}",
                loss.total,
                self.step()
            )));
        }
        let stats = self.optimizer.update(&grads, lr)?;
        Ok(StepRecord {
            step: self.step(),
            lr,
            loss,
            grad_norm: stats.grad_norm,
            seconds: started.elapsed().as_secs_f64(),
            samples: Some(SampleMix::of(samples)),
        })
    }

    /// Generates the next step's samples and trains on them.
    pub fn step_once(&mut self) -> Result<StepRecord, TrainError> {
        let samples = self.next_samples()?;
        self.train_step(&samples)
    }

    /// The checkpoint's JSON state.
    pub fn checkpoint_state(&self) -> CheckpointState {
        CheckpointState {
            format: CHECKPOINT_FORMAT,
            step: self.step(),
            rng: SampleRngState {
                seed: self.config.seed,
                next_step: self.step(),
            },
            train_config: self.config.clone(),
            model_config: self.model_config.clone(),
        }
    }

    /// Writes `dir` (created; replaced if it exists) with weights, moments
    /// and state. Written to a sibling temporary directory first and renamed,
    /// so an interrupted save never leaves a half checkpoint under `dir`.
    pub fn save_checkpoint(&self, dir: &Path) -> Result<(), TrainError> {
        let tmp = dir.with_extension("partial");
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(|e| io_error(&tmp, e))?;
        }
        std::fs::create_dir_all(&tmp).map_err(|e| io_error(&tmp, e))?;
        let mut tensors: HashMap<String, Tensor> = HashMap::new();
        for param in &self.optimizer.params {
            tensors.insert(
                format!("param.{}", param.name),
                param.var.as_tensor().detach(),
            );
            tensors.insert(format!("adam_m.{}", param.name), param.m.clone());
            tensors.insert(format!("adam_v.{}", param.name), param.v.clone());
        }
        let tensors_path = tmp.join(CHECKPOINT_TENSORS_FILE);
        candle_core::safetensors::save(&tensors, &tensors_path)
            .map_err(|e| TrainError::Checkpoint(format!("{}: {e}", tensors_path.display())))?;
        let state_path = tmp.join(CHECKPOINT_STATE_FILE);
        let json = serde_json::to_string_pretty(&self.checkpoint_state())
            .map_err(|e| TrainError::Checkpoint(format!("state JSON: {e}")))?;
        std::fs::write(&state_path, json).map_err(|e| io_error(&state_path, e))?;
        if dir.exists() {
            std::fs::remove_dir_all(dir).map_err(|e| io_error(dir, e))?;
        }
        std::fs::rename(&tmp, dir).map_err(|e| io_error(dir, e))?;
        Ok(())
    }

    /// Writes a model directory (`config.json` + `model.safetensors`) that
    /// `Rig3r::load_dir` reads.
    pub fn save_model(&self, dir: &Path) -> Result<(), TrainError> {
        std::fs::create_dir_all(dir).map_err(|e| io_error(dir, e))?;
        let config_path = dir.join(CONFIG_FILE);
        std::fs::write(&config_path, self.model_config.to_json())
            .map_err(|e| io_error(&config_path, e))?;
        let weights: HashMap<String, Tensor> = self.weights().into_iter().collect();
        let weights_path = dir.join(WEIGHTS_FILE);
        candle_core::safetensors::save(&weights, &weights_path)
            .map_err(|e| TrainError::Checkpoint(format!("{}: {e}", weights_path.display())))?;
        Ok(())
    }
}

/// The samples of optimizer step `step`.
pub fn samples_for_step(
    source: &dyn SampleSource,
    config: &TrainConfig,
    step: u64,
) -> Result<Vec<TrainingSample>, TrainError> {
    (0..config.samples_per_step)
        .map(|index| source.sample(config.seed, step, index))
        .collect()
}

/// Reads and checks a checkpoint's `state.json`.
pub fn read_checkpoint_state(checkpoint: &Path) -> Result<CheckpointState, TrainError> {
    let path = checkpoint.join(CHECKPOINT_STATE_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| io_error(&path, e))?;
    let state: CheckpointState = serde_json::from_str(&text)
        .map_err(|e| TrainError::Checkpoint(format!("{}: {e}", path.display())))?;
    if state.format != CHECKPOINT_FORMAT {
        return Err(TrainError::Checkpoint(format!(
            "{}: checkpoint format {} (this build reads {CHECKPOINT_FORMAT})",
            path.display(),
            state.format
        )));
    }
    state.train_config.validate()?;
    state
        .model_config
        .validate()
        .map_err(|e| TrainError::Checkpoint(format!("{}: {e}", path.display())))?;
    Ok(state)
}

/// Directory name of the checkpoint after `step` updates.
pub fn checkpoint_name(step: u64) -> String {
    format!("checkpoint-{step:08}")
}

/// Checkpoints under a run directory, oldest first, with their steps.
pub fn list_checkpoints(run_dir: &Path) -> Result<Vec<(u64, PathBuf)>, TrainError> {
    let mut found = Vec::new();
    let entries = match std::fs::read_dir(run_dir) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(found),
        Err(e) => return Err(io_error(run_dir, e)),
    };
    for entry in entries {
        let entry = entry.map_err(|e| io_error(run_dir, e))?;
        let name = entry.file_name().to_string_lossy().to_string();
        let Some(step) = name
            .strip_prefix("checkpoint-")
            .and_then(|s| s.parse::<u64>().ok())
        else {
            continue;
        };
        if entry.path().join(CHECKPOINT_STATE_FILE).is_file() {
            found.push((step, entry.path()));
        }
    }
    found.sort();
    Ok(found)
}

/// `path` itself when it is a checkpoint, else its newest checkpoint.
pub fn resolve_checkpoint(path: &Path) -> Result<PathBuf, TrainError> {
    if path.join(CHECKPOINT_STATE_FILE).is_file() {
        return Ok(path.to_path_buf());
    }
    list_checkpoints(path)?
        .pop()
        .map(|(_, p)| p)
        .ok_or_else(|| {
            TrainError::Checkpoint(format!(
                "{}: neither a checkpoint (no {CHECKPOINT_STATE_FILE}) nor a run directory with checkpoint-* inside",
                path.display()
            ))
        })
}
