//! Training Rig3R with candle autograd (paper §3.4).
//!
//! - [`sample`]: training windows with ground truth behind the
//!   [`SampleSource`] trait; [`SynthSource`] renders them on the fly from the
//!   procedural generator (scene seeds from [`TRAIN_SEED_START`], never the
//!   held-out evaluation seeds `0..100`), with shuffled reference frame,
//!   labels from a larger range, metadata dropout and augmentation.
//! - [`loss`]: confidence-weighted pointmap loss and the pose / rig raymap
//!   losses.
//! - [`adamw`]: our AdamW (moments we can checkpoint) with the warmup +
//!   cosine schedule in [`TrainConfig::learning_rate`].
//! - [`trainer`]: the model in `OpsMode::Differentiable` over a `VarMap`,
//!   training steps, checkpoints that resume bit-exactly.
//! - [`run`]: the CLI's run loop (`rig3r train`): loss.csv, loss.png,
//!   checkpoint-*/, model/.

pub mod adamw;
pub mod augment;
pub mod bench;
pub mod config;
pub mod log_source;
pub mod loss;
pub mod plot;
pub mod run;
pub mod sample;
pub mod trainer;

#[cfg(test)]
mod tests;

pub use adamw::AdamW;
pub use config::{
    LogSamplesConfig, LossWeights, OptimizerConfig, SynthSampleConfig, TrainConfig, EVAL_SEED_END,
    TRAIN_SEED_COUNT, TRAIN_SEED_START,
};
pub use log_source::{LogSource, MixedSource};
pub use loss::{compute_losses, LossValues, Losses, Targets};
pub use run::{run_training, StepProgress, TrainFlags, TrainOptions, TrainSummary};
pub use sample::{SampleSource, SynthSource, TrainingSample};
pub use trainer::{CheckpointState, SampleMix, StepRecord, Trainer};

use crate::model::ModelError;
use crate::rig::RigError;

/// Errors of the training stage.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("train config: {0}")]
    Config(String),
    #[error("training sample: {0}")]
    Sample(String),
    #[error("optimizer: {0}")]
    Optimizer(String),
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error(transparent)]
    Rig(#[from] RigError),
    #[error("training computation: {0}")]
    Candle(#[from] candle_core::Error),
}
