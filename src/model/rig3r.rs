//! The assembled Rig3R network, its inputs and outputs, and weight I/O.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{VarBuilder, VarMap};

use super::config::ModelConfig;
use super::decoder::Decoder;
use super::encoder::Encoder;
use super::heads::{DptHead, RaymapHead};
use super::init::{Record, Recorder, SeededInit, ShapeOnly};
use super::metadata::{FrameMetadata, MetadataEmbedding};
use super::ops::{count_flops, take_flop_count, OpsMode};
use super::ModelError;

/// File names of a model directory.
pub const CONFIG_FILE: &str = "config.json";
pub const WEIGHTS_FILE: &str = "model.safetensors";

/// One window of frames for the model.
#[derive(Debug, Clone)]
pub struct ModelInput {
    /// (N, 3, H, W) f32 RGB in [0, 1] at the config's size; the model maps
    /// it to [-1, 1] itself.
    pub images: Tensor,
    /// One entry per image, same order.
    pub frames: Vec<FrameMetadata>,
}

/// Batched network outputs for a window of N frames, all f32.
#[derive(Debug, Clone)]
pub struct Prediction {
    /// (N, H, W, 3) points in the first frame's camera frame.
    pub pointmap: Tensor,
    /// (N, H, W) confidence, > 1.
    pub confidence: Tensor,
    /// (N, H, W, 6) `[dx, dy, dz, cx, cy, cz]` relative to the first frame.
    pub pose_raymap: Tensor,
    /// (N, H, W, 6) `[dx, dy, dz, cx, cy, cz]` in the rig frame.
    pub rig_raymap: Tensor,
}

/// One frame's outputs as plain row-major vectors for geometry code.
#[derive(Debug, Clone, PartialEq)]
pub struct FramePrediction {
    pub height: usize,
    pub width: usize,
    /// H×W×3.
    pub pointmap: Vec<f32>,
    /// H×W.
    pub confidence: Vec<f32>,
    /// H×W×6 `[dx, dy, dz, cx, cy, cz]`.
    pub pose_raymap: Vec<f32>,
    /// H×W×6 `[dx, dy, dz, cx, cy, cz]`.
    pub rig_raymap: Vec<f32>,
}

impl Prediction {
    /// Splits the batched tensors into one plain record per frame.
    pub fn to_frames(&self) -> Result<Vec<FramePrediction>, ModelError> {
        let (n, height, width, _) = self.pointmap.dims4()?;
        let flat = |t: &Tensor| -> Result<Vec<f32>, ModelError> {
            Ok(t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?)
        };
        let pointmap = flat(&self.pointmap)?;
        let confidence = flat(&self.confidence)?;
        let pose = flat(&self.pose_raymap)?;
        let rig = flat(&self.rig_raymap)?;
        let pixels = height * width;
        Ok((0..n)
            .map(|i| FramePrediction {
                height,
                width,
                pointmap: pointmap[i * pixels * 3..(i + 1) * pixels * 3].to_vec(),
                confidence: confidence[i * pixels..(i + 1) * pixels].to_vec(),
                pose_raymap: pose[i * pixels * 6..(i + 1) * pixels * 6].to_vec(),
                rig_raymap: rig[i * pixels * 6..(i + 1) * pixels * 6].to_vec(),
            })
            .collect())
    }
}

/// The Rig3R network. Tensor names mirror the fields: `encoder.*`,
/// `metadata.*`, `decoder.*`, `point_head.*`, `pose_head.*`, `rig_head.*`
/// (docs/weights.md).
#[derive(Debug)]
pub struct Rig3r {
    cfg: ModelConfig,
    device: Device,
    encoder: Encoder,
    metadata: MetadataEmbedding,
    decoder: Decoder,
    point_head: DptHead,
    pose_head: RaymapHead,
    rig_head: RaymapHead,
    /// Every parameter by name, as fetched at construction (for saving).
    params: BTreeMap<String, Tensor>,
    ops_mode: OpsMode,
}

/// Wall time of each stage of one forward pass (seconds; CPU timings are
/// exact, GPU ones only where each stage synchronizes).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageSeconds {
    pub encoder: f64,
    pub metadata: f64,
    pub decoder: f64,
    pub point_head: f64,
    pub raymap_heads: f64,
}

/// Parameter counts of one model.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ParamCount {
    pub total: usize,
    pub encoder: usize,
    pub metadata: usize,
    pub decoder: usize,
    pub point_head: usize,
    pub raymap_heads: usize,
}

impl Rig3r {
    /// Builds the module tree from any VarBuilder (weights file, seeded init,
    /// or a training `VarMap`).
    pub fn from_var_builder(cfg: &ModelConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            cfg: cfg.clone(),
            device: vb.device().clone(),
            encoder: Encoder::new(cfg, vb.pp("encoder"))?,
            metadata: MetadataEmbedding::new(cfg, vb.pp("metadata"))?,
            decoder: Decoder::new(cfg, vb.pp("decoder"))?,
            point_head: DptHead::new(cfg, vb.pp("point_head"))?,
            pose_head: RaymapHead::new(cfg, vb.pp("pose_head"))?,
            rig_head: RaymapHead::new(cfg, vb.pp("rig_head"))?,
            params: BTreeMap::new(),
            ops_mode: OpsMode::Fused,
        })
    }

    /// Builds through a recording backend; returns the model with its
    /// parameter map, or an error naming the first tensor that failed.
    fn build_recorded<B: SimpleBackend + 'static>(
        cfg: &ModelConfig,
        backend: B,
        device: &Device,
        source: &str,
    ) -> Result<Self, ModelError> {
        cfg.validate()?;
        let record = Arc::new(Mutex::new(Record::default()));
        let recorder = Recorder {
            inner: backend,
            record: record.clone(),
        };
        let vb = VarBuilder::from_backend(Box::new(recorder), DType::F32, device.clone());
        let built = Self::from_var_builder(cfg, vb);
        let mut record = record
            .lock()
            .map_err(|_| ModelError::Config("weight recorder lock poisoned".into()))?;
        match built {
            Ok(mut model) => {
                model.params = std::mem::take(&mut record.tensors);
                Ok(model)
            }
            Err(err) => match record.first_failure.take() {
                Some((name, reason)) => Err(ModelError::Tensor {
                    origin: source.to_string(),
                    name,
                    reason,
                }),
                None => Err(err.into()),
            },
        }
    }

    /// Random weights, deterministic in `seed` (drawn by a seeded generator,
    /// per tensor name).
    pub fn new_random(cfg: &ModelConfig, seed: u64, device: &Device) -> Result<Self, ModelError> {
        Self::build_recorded(cfg, SeededInit { seed }, device, "random init")
    }

    /// Loads weights from a safetensors file (memory-mapped, as
    /// `VarBuilder::from_mmaped_safetensors`). Errors name the missing or
    /// mis-shaped tensor, and any tensor in the file the config does not use.
    pub fn load(cfg: &ModelConfig, weights: &Path, device: &Device) -> Result<Self, ModelError> {
        let source = weights.display().to_string();
        // SAFETY: the file is mapped read-only; as with every mmap, it must not
        // be truncated by another process while loading (tensors are copied
        // out of the map during construction).
        let tensors = unsafe { candle_core::safetensors::MmapedSafetensors::new(weights) }
            .map_err(|e| ModelError::Weights {
                origin: source.clone(),
                reason: e.to_string(),
            })?;
        let names: Vec<String> = tensors.tensors().into_iter().map(|(n, _)| n).collect();
        let model = Self::build_recorded(cfg, tensors, device, &source)?;
        model.check_no_extra_tensors(names, &source)?;
        Ok(model)
    }

    /// Loads weights from an in-memory safetensors buffer (e.g. an embedded model).
    pub fn load_from_bytes(
        cfg: &ModelConfig,
        bytes: Vec<u8>,
        device: &Device,
    ) -> Result<Self, ModelError> {
        let source = "embedded weights";
        let tensors = candle_core::safetensors::BufferedSafetensors::new(bytes).map_err(|e| {
            ModelError::Weights {
                origin: source.into(),
                reason: e.to_string(),
            }
        })?;
        let names: Vec<String> = tensors.tensors().into_iter().map(|(n, _)| n).collect();
        let model = Self::build_recorded(cfg, tensors, device, source)?;
        model.check_no_extra_tensors(names, source)?;
        Ok(model)
    }

    /// Loads `config.json` and `model.safetensors` from a model directory.
    pub fn load_dir(dir: &Path, device: &Device) -> Result<Self, ModelError> {
        let config_path = dir.join(CONFIG_FILE);
        let text = std::fs::read_to_string(&config_path).map_err(|e| ModelError::Io {
            path: config_path.display().to_string(),
            source: e,
        })?;
        let cfg = ModelConfig::from_json(&text)
            .map_err(|e| ModelError::Config(format!("{}: {e}", config_path.display())))?;
        Self::load(&cfg, &dir.join(WEIGHTS_FILE), device)
    }

    fn check_no_extra_tensors(&self, names: Vec<String>, source: &str) -> Result<(), ModelError> {
        let mut extra: Vec<String> = names
            .into_iter()
            .filter(|n| !self.params.contains_key(n))
            .collect();
        extra.sort();
        match extra.first() {
            Some(name) => Err(ModelError::Tensor {
                origin: source.to_string(),
                name: name.clone(),
                reason: format!(
                    "present in the file but not used by the config ({} unused tensors)",
                    extra.len()
                ),
            }),
            None => Ok(()),
        }
    }

    /// Writes all parameters to a safetensors file.
    pub fn save(&self, weights: &Path) -> Result<(), ModelError> {
        let map: HashMap<&str, Tensor> = self
            .params
            .iter()
            .map(|(k, v)| (k.as_str(), v.clone()))
            .collect();
        candle_core::safetensors::save(&map, weights).map_err(|e| ModelError::Weights {
            origin: weights.display().to_string(),
            reason: e.to_string(),
        })
    }

    /// Writes `config.json` and `model.safetensors` into `dir` (created).
    pub fn save_dir(&self, dir: &Path) -> Result<(), ModelError> {
        std::fs::create_dir_all(dir).map_err(|e| ModelError::Io {
            path: dir.display().to_string(),
            source: e,
        })?;
        let config_path = dir.join(CONFIG_FILE);
        std::fs::write(&config_path, self.cfg.to_json()).map_err(|e| ModelError::Io {
            path: config_path.display().to_string(),
            source: e,
        })?;
        self.save(&dir.join(WEIGHTS_FILE))
    }

    /// A `VarMap` holding copies of the parameters as trainable `Var`s; build
    /// a training model with `from_var_builder(cfg, VarBuilder::from_varmap(..))`
    /// and `set_ops_mode(OpsMode::Differentiable)`.
    pub fn to_varmap(&self) -> Result<VarMap, ModelError> {
        let varmap = VarMap::new();
        {
            let mut data = varmap
                .data()
                .lock()
                .map_err(|_| ModelError::Config("VarMap lock poisoned".into()))?;
            for (name, tensor) in &self.params {
                data.insert(name.clone(), Var::from_tensor(tensor)?);
            }
        }
        Ok(varmap)
    }

    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Parameters by name (empty for a model built by `from_var_builder`).
    pub fn params(&self) -> &BTreeMap<String, Tensor> {
        &self.params
    }

    pub fn ops_mode(&self) -> OpsMode {
        self.ops_mode
    }

    /// Fused kernels for inference (default); differentiable ones for training.
    pub fn set_ops_mode(&mut self, mode: OpsMode) {
        self.ops_mode = mode;
    }

    /// Checks the input against the config.
    fn validate_input(&self, input: &ModelInput) -> Result<(), ModelError> {
        let (n, c, h, w) = input.images.dims4().map_err(|_| {
            ModelError::Input(format!(
                "images must be (N, 3, H, W), got {:?}",
                input.images.dims()
            ))
        })?;
        let cfg = &self.cfg;
        if c != 3 || h != cfg.image_height || w != cfg.image_width {
            return Err(ModelError::Input(format!(
                "images are {c}x{h}x{w}, the model takes 3x{}x{}",
                cfg.image_height, cfg.image_width
            )));
        }
        if n == 0 {
            return Err(ModelError::Input("window has no frames".into()));
        }
        if n != input.frames.len() {
            return Err(ModelError::Input(format!(
                "{n} images but {} frame metadata entries",
                input.frames.len()
            )));
        }
        let raymap_len = h * w * 6;
        for (i, frame) in input.frames.iter().enumerate() {
            if let Some(raymap) = &frame.rig_raymap {
                if raymap.len() != raymap_len {
                    return Err(ModelError::Input(format!(
                        "frame {i}: rig raymap has {} values, expected {h}x{w}x6 = {raymap_len}",
                        raymap.len()
                    )));
                }
            }
        }
        Ok(())
    }

    /// Runs the network on one window.
    pub fn forward(&self, input: &ModelInput) -> Result<Prediction, ModelError> {
        // On a rayon worker: every parallel kernel then starts on this
        // thread and only wakes the others, instead of parking the caller
        // and waking every worker per op (~600 context switches per
        // 24-frame small forward when called from outside the pool).
        in_pool(|| self.forward_in_pool(input))
    }

    fn forward_in_pool(&self, input: &ModelInput) -> Result<Prediction, ModelError> {
        self.validate_input(input)?;
        let mode = self.ops_mode;
        let images = input.images.to_device(&self.device)?.to_dtype(DType::F32)?;
        // [0, 1] -> [-1, 1], the range DUSt3R-style encoders expect.
        let images = images.affine(2.0, -1.0)?;
        let tokens = self.encoder.forward(&images, mode)?;
        let meta = self.metadata.forward(&input.frames, &self.device)?;
        let tokens = (tokens + meta)?;
        let decoded = self.decoder.forward(&tokens, mode)?;
        let (pointmap, confidence) = self.point_head.forward(&decoded.hooks, mode)?;
        let pose_raymap = self.pose_head.forward(&decoded.tokens, mode)?;
        let rig_raymap = self.rig_head.forward(&decoded.tokens, mode)?;
        Ok(Prediction {
            pointmap,
            confidence,
            pose_raymap,
            rig_raymap,
        })
    }

    /// Seconds spent in each stage of one forward (the same computation as
    /// [`Rig3r::forward`]), for the benchmark's breakdown.
    pub fn forward_stage_seconds(&self, input: &ModelInput) -> Result<StageSeconds, ModelError> {
        in_pool(|| self.stage_seconds_in_pool(input))
    }

    fn stage_seconds_in_pool(&self, input: &ModelInput) -> Result<StageSeconds, ModelError> {
        self.validate_input(input)?;
        let mode = self.ops_mode;
        let clock = Instant::now();
        let images = input.images.to_device(&self.device)?.to_dtype(DType::F32)?;
        let images = images.affine(2.0, -1.0)?;
        let tokens = self.encoder.forward(&images, mode)?;
        let encoder = clock.elapsed().as_secs_f64();
        let meta = self.metadata.forward(&input.frames, &self.device)?;
        let tokens = (tokens + meta)?;
        let metadata = clock.elapsed().as_secs_f64() - encoder;
        let decoded = self.decoder.forward(&tokens, mode)?;
        let decoder = clock.elapsed().as_secs_f64() - encoder - metadata;
        let point_head_out = self.point_head.forward(&decoded.hooks, mode)?;
        let point_head = clock.elapsed().as_secs_f64() - encoder - metadata - decoder;
        let pose = self.pose_head.forward(&decoded.tokens, mode)?;
        let rig = self.rig_head.forward(&decoded.tokens, mode)?;
        let raymap_heads =
            clock.elapsed().as_secs_f64() - encoder - metadata - decoder - point_head;
        self.device.synchronize()?;
        drop((point_head_out, pose, rig));
        Ok(StageSeconds {
            encoder,
            metadata,
            decoder,
            point_head,
            raymap_heads,
        })
    }

    /// Parameter counts of a config, from the module tree built on zero-stride
    /// views (no weights are allocated, so this is cheap for `large`).
    pub fn param_count(cfg: &ModelConfig) -> Result<ParamCount, ModelError> {
        let model = Self::build_recorded(cfg, ShapeOnly, &Device::Cpu, "shape-only")?;
        let mut count = ParamCount::default();
        for (name, tensor) in &model.params {
            let n = tensor.elem_count();
            count.total += n;
            let slot = match name.split('.').next().unwrap_or_default() {
                "encoder" => &mut count.encoder,
                "metadata" => &mut count.metadata,
                "decoder" => &mut count.decoder,
                "point_head" => &mut count.point_head,
                _ => &mut count.raymap_heads,
            };
            *slot += n;
        }
        Ok(count)
    }
}

/// Runs `f` on a rayon worker (this thread where it is one) and moves the
/// FLOPs it counted to the calling thread's counter, which is thread-local.
fn in_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    let (result, flops) = rayon::scope(|_| {
        let earlier = take_flop_count();
        let result = f();
        let counted = take_flop_count();
        count_flops(earlier);
        (result, counted)
    });
    count_flops(flops);
    result
}
