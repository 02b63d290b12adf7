//! `TrainConfig`: every training hyper-parameter in one serde struct, stored
//! as JSON in each checkpoint.

use serde::{Deserialize, Serialize};

use super::TrainError;

/// First scene seed of the training range. Held-out evaluation seeds are
/// `0..100`; training draws scene seeds from
/// `TRAIN_SEED_START..TRAIN_SEED_START + TRAIN_SEED_COUNT` only, so no
/// evaluation scene is ever trained on.
pub const TRAIN_SEED_START: u64 = 1000;
/// Number of distinct training scene seeds.
pub const TRAIN_SEED_COUNT: u64 = 1_000_000;
/// Scene seeds below this are reserved for evaluation.
pub const EVAL_SEED_END: u64 = 100;

/// Loss weights of paper §3.4.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LossWeights {
    /// λ_p: weight of the pose raymap loss.
    pub lambda_pose: f64,
    /// λ_r: weight of the rig raymap loss.
    pub lambda_rig: f64,
    /// α: weight of the −log C confidence regularizer.
    pub alpha: f64,
    /// β: weight of the camera centre term in each raymap loss.
    pub beta: f64,
    /// γ: weight of the pose head's pairwise centre-direction term (not in the paper; 0
    /// switches it off, and configs written before it existed read as 0). Tried at 1 on the
    /// metadata-free model and not adopted (its card, "The seventh run").
    #[serde(default)]
    pub gamma: f64,
}

impl Default for LossWeights {
    fn default() -> Self {
        // DUSt3R uses α = 0.2; unit weights for the raymap terms as a start.
        Self {
            lambda_pose: 1.0,
            lambda_rig: 1.0,
            alpha: 0.2,
            beta: 1.0,
            gamma: 0.0,
        }
    }
}

/// AdamW with a linear warmup and cosine decay.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OptimizerConfig {
    /// Peak learning rate (reached after warmup).
    pub lr: f64,
    /// Final learning rate as a fraction of `lr` at the last step.
    pub min_lr_ratio: f64,
    pub warmup_steps: u64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Decoupled weight decay, applied to tensors of rank >= 2 only (not to
    /// biases, norms and null embeddings).
    pub weight_decay: f64,
    /// Global gradient-norm clip; 0 turns clipping off.
    pub max_grad_norm: f64,
}

impl Default for OptimizerConfig {
    fn default() -> Self {
        Self {
            lr: 3e-4,
            min_lr_ratio: 0.05,
            warmup_steps: 200,
            beta1: 0.9,
            beta2: 0.95,
            eps: 1e-8,
            weight_decay: 0.05,
            max_grad_norm: 1.0,
        }
    }
}

/// How synthetic training samples are drawn.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SynthSampleConfig {
    /// Probability of dropping each metadata field (camera id, time, rig
    /// raymap) for a whole sample (paper §3.4: 0.5).
    pub metadata_dropout: f64,
    /// Frame indices and camera ids are labels drawn without repeats from
    /// `0..label_range` (paper §3.3); must be at least the frames per sample.
    pub label_range: usize,
    /// Per-frame colour jitter and blur.
    pub augment: bool,
    /// Probability that a camera's image is cropped to another aspect ratio.
    pub crop_probability: f64,
    /// Smallest kept fraction of the width or height in a crop.
    pub min_crop: f64,
    /// Focal lengths are multiplied by a factor in `[1/focal_jitter, focal_jitter]`.
    pub focal_jitter: f64,
    /// Largest stride between timesteps, in frames at 10 Hz.
    pub max_stride: u32,
    /// Source images are rendered with their longer side between 1x and
    /// this many times the model's width (letterboxing then downsamples).
    pub max_source_scale: f64,
    /// Probability that a sample drops every metadata field at once, on top
    /// of the per-field dropout: at `metadata_dropout` 0.5 only 1/8 of the
    /// samples are the metadata-free (Unstr) setting. 0 (the default, and
    /// what configs without the field get) draws nothing extra, so their
    /// samples stay exactly as before.
    #[serde(default)]
    pub no_metadata_probability: f64,
    /// Fewest frames of a sample: each sample's frame count is drawn
    /// uniformly from `min_frames..=frames_per_sample`, so that short
    /// windows (pairs of overlapping cameras) are in the mix. 0 (the
    /// default, and what configs without the field get) keeps every sample
    /// at `frames_per_sample` and draws nothing, so their samples stay
    /// exactly as before.
    #[serde(default)]
    pub min_frames: usize,
    /// Probability that a sample is a metadata-free pair of frames (two
    /// cameras of one timestep, or one camera at two) instead of a window
    /// of `frames_per_sample`: pair steps teach the cameras' yaw without
    /// metadata at a tenth of a 24-frame step's cost (model card, "Why
    /// Unstr stays low"). 0 (the default, and what configs without the
    /// field get) draws nothing, so their samples stay exactly as before.
    #[serde(default)]
    pub pair_fraction: f64,
}

impl Default for SynthSampleConfig {
    fn default() -> Self {
        Self {
            metadata_dropout: 0.5,
            label_range: 64,
            augment: true,
            crop_probability: 0.5,
            min_crop: 0.6,
            focal_jitter: 1.25,
            max_stride: 4,
            max_source_scale: 2.0,
            no_metadata_probability: 0.0,
            min_frames: 0,
            pair_fraction: 0.0,
        }
    }
}

/// MCAP logs with ground truth mixed into training.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct LogSamplesConfig {
    /// Logs with ego poses, extrinsics, calibration and lidar (`rig3r eval`'s
    /// ground truth). Empty: synthetic windows only.
    pub paths: Vec<std::path::PathBuf>,
    /// Fraction of samples drawn from the logs (the rest are synthetic).
    pub fraction: f64,
}

/// Everything a training run needs besides the model config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Seed of the model init and of every sample (samples are a pure
    /// function of `(seed, step)`).
    pub seed: u64,
    /// Total optimizer steps (the cosine schedule ends here).
    pub steps: u64,
    pub frames_per_sample: usize,
    /// Samples whose gradients are summed (averaged) into one step.
    pub samples_per_step: usize,
    pub loss: LossWeights,
    pub optimizer: OptimizerConfig,
    pub synth: SynthSampleConfig,
    /// Logs with ground truth; absent in configs written before logs were
    /// supported, which then train on synthetic windows only.
    #[serde(default)]
    pub logs: LogSamplesConfig,
    /// Steps between checkpoints (0: only at the end).
    pub checkpoint_every: u64,
    /// Checkpoints kept on disk (older ones are deleted); 0 keeps all.
    pub keep_checkpoints: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            steps: 10_000,
            frames_per_sample: 8,
            samples_per_step: 1,
            loss: LossWeights::default(),
            optimizer: OptimizerConfig::default(),
            synth: SynthSampleConfig::default(),
            logs: LogSamplesConfig::default(),
            checkpoint_every: 500,
            keep_checkpoints: 3,
        }
    }
}

impl TrainConfig {
    /// Checks values that would make training meaningless or panic.
    pub fn validate(&self) -> Result<(), TrainError> {
        let fail = |msg: String| Err(TrainError::Config(msg));
        if self.frames_per_sample == 0 {
            return fail("frames_per_sample must be at least 1".into());
        }
        if self.samples_per_step == 0 {
            return fail("samples_per_step must be at least 1".into());
        }
        if self.synth.label_range < self.frames_per_sample {
            return fail(format!(
                "label_range {} is smaller than frames_per_sample {} (labels do not repeat)",
                self.synth.label_range, self.frames_per_sample
            ));
        }
        if self.synth.min_frames > self.frames_per_sample {
            return fail(format!(
                "min_frames {} is larger than frames_per_sample {}",
                self.synth.min_frames, self.frames_per_sample
            ));
        }
        if !(0.0..=1.0).contains(&self.synth.metadata_dropout) {
            return fail("metadata_dropout must be in [0, 1]".into());
        }
        if !(0.0..=1.0).contains(&self.synth.no_metadata_probability) {
            return fail("no_metadata_probability must be in [0, 1]".into());
        }
        if !(0.0..=1.0).contains(&self.synth.pair_fraction) {
            return fail("pair_fraction must be in [0, 1]".into());
        }
        if self.synth.pair_fraction > 0.0 && !self.logs.paths.is_empty() {
            return fail(
                "pair_fraction is for synthetic windows only: set it to 0 with logs".into(),
            );
        }
        if !(self.synth.min_crop > 0.0 && self.synth.min_crop <= 1.0) {
            return fail("min_crop must be in (0, 1]".into());
        }
        if !(self.synth.focal_jitter >= 1.0 && self.synth.max_source_scale >= 1.0) {
            return fail("focal_jitter and max_source_scale must be >= 1".into());
        }
        if !(0.0..=1.0).contains(&self.logs.fraction) {
            return fail("logs.fraction must be in [0, 1]".into());
        }
        if !self.logs.paths.is_empty() && self.logs.fraction == 0.0 {
            return fail("training logs are given but logs.fraction is 0".into());
        }
        if self.logs.paths.is_empty() && self.logs.fraction > 0.0 {
            return fail(format!(
                "logs.fraction is {} but no training logs are given",
                self.logs.fraction
            ));
        }
        let opt = &self.optimizer;
        if !(opt.lr.is_finite() && opt.lr >= 0.0) {
            return fail(format!(
                "learning rate {} is not a finite non-negative number",
                opt.lr
            ));
        }
        // Outside [0, 1] the cosine would end below zero (a negative learning rate) or above lr.
        if !(0.0..=1.0).contains(&opt.min_lr_ratio) {
            return fail(format!(
                "min_lr_ratio {} must be in [0, 1]",
                opt.min_lr_ratio
            ));
        }
        if !(0.0..1.0).contains(&opt.beta1) || !(0.0..1.0).contains(&opt.beta2) || opt.eps <= 0.0 {
            return fail("AdamW needs 0 <= beta1, beta2 < 1 and eps > 0".into());
        }
        let loss = &self.loss;
        for (name, weight) in [
            ("lambda_pose", loss.lambda_pose),
            ("lambda_rig", loss.lambda_rig),
            ("alpha", loss.alpha),
            ("beta", loss.beta),
            ("gamma", loss.gamma),
        ] {
            // A negative weight would train the model to make that term worse.
            if !(weight.is_finite() && weight >= 0.0) {
                return fail(format!(
                    "loss weight {name} is {weight}: it must be a finite non-negative number"
                ));
            }
        }
        Ok(())
    }

    pub fn from_json(text: &str) -> Result<Self, TrainError> {
        let cfg: Self = serde_json::from_str(text)
            .map_err(|e| TrainError::Config(format!("train config JSON: {e}")))?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn to_json(&self) -> String {
        // Plain numbers and structs always serialize.
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// Learning rate at optimizer step `step` (0-based): linear warmup to
    /// `lr`, then cosine decay to `lr * min_lr_ratio` at `steps`.
    pub fn learning_rate(&self, step: u64) -> f64 {
        let opt = &self.optimizer;
        if step < opt.warmup_steps {
            return opt.lr * (step + 1) as f64 / opt.warmup_steps as f64;
        }
        let decay_steps = self.steps.saturating_sub(opt.warmup_steps).max(1);
        let progress = ((step - opt.warmup_steps) as f64 / decay_steps as f64).min(1.0);
        let cosine = 0.5 * (1.0 + (std::f64::consts::PI * progress).cos());
        opt.lr * (opt.min_lr_ratio + (1.0 - opt.min_lr_ratio) * cosine)
    }
}
