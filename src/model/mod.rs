//! Rig3R network in candle (paper §3.3): ViT encoder per image → metadata
//! embedding → joint-attention decoder → DPT pointmap head and pose / rig
//! raymap heads.
//!
//! Entry points: [`Rig3r`] (`new_random`, `load`, `load_dir`, `forward`,
//! `save`), [`ModelConfig`] presets, [`Prediction::to_frames`], and
//! [`bench_forward`]. Weight names are listed in docs/weights.md.
//!
//! Inference uses fused kernels that have no backward; see [`OpsMode`] for
//! training.

mod bench;
mod bias_add;
mod config;
mod cpu_conv;
mod cpu_kernels;
mod decoder;
mod encoder;
#[cfg(target_arch = "x86_64")]
mod flash_attention;
mod flops;
mod heads;
mod im2col;
mod init;
mod kernel_bench;
mod layers;
mod linear_kernel;
mod metadata;
mod ops;
mod par_buffer;
mod rig3r;
mod shipped;
mod trainable_attention;
mod trainable_layer_norm;
mod transformer;

#[cfg(test)]
mod test_util;
#[cfg(test)]
mod tests;

pub use bench::{bench_forward, matmul_gflops, BenchOptions, BenchReport, BenchRow};
pub use config::ModelConfig;
pub use flops::{flops_per_forward, FlopCount};
pub use kernel_bench::{bench_kernels, KernelReport, KernelRow};
pub use metadata::FrameMetadata;
pub use ops::OpsMode;
pub use rig3r::{
    FramePrediction, ModelInput, ParamCount, Prediction, Rig3r, StageSeconds, CONFIG_FILE,
    WEIGHTS_FILE,
};
pub use shipped::{default_model_dir, shipped_model_dir};

/// Errors of the model stage.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("model config: {0}")]
    Config(String),
    #[error("{origin}: tensor `{name}`: {reason}")]
    Tensor {
        /// The weights file (or "random init").
        origin: String,
        name: String,
        reason: String,
    },
    #[error("weights {origin}: {reason}")]
    Weights { origin: String, reason: String },
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("model input: {0}")]
    Input(String),
    #[error("model computation: {0}")]
    Candle(#[from] candle_core::Error),
}

/// Keeps freed memory in the process instead of returning it to the OS
/// after every op (glibc's default); measured ~3× faster training steps
/// (notes/candle-cpu.md). Call once at program start. No-op off Linux glibc.
pub fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator thresholds; it is safe to call
    // at any time and has no memory-safety preconditions.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}
