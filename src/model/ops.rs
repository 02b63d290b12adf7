//! The few numeric kernels the network uses, switchable between fused
//! inference kernels and differentiable ones.
//!
//! candle's fused `softmax_last_dim` and `layer_norm` have no backward pass:
//! training through them silently drops gradients (notes/candle-cpu.md). Every
//! block takes an [`OpsMode`] in `forward`; inference uses
//! [`OpsMode::Fused`], a training loop must pass [`OpsMode::Differentiable`].

use std::cell::Cell;

use candle_core::{DType, Result, Tensor, D};

use super::{cpu_kernels, trainable_layer_norm};

/// Which kernels the forward pass uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum OpsMode {
    /// Fused CPU/GPU kernels without backward: inference only.
    #[default]
    Fused,
    /// Kernels composed of differentiable primitives: for training.
    Differentiable,
}

thread_local! {
    /// Multiply-add FLOPs of matmuls and convolutions run on this thread;
    /// lets tests check the analytic count in `flops.rs`.
    static FLOPS: Cell<u64> = const { Cell::new(0) };
}

/// Adds to this thread's FLOP counter.
pub(crate) fn count_flops(flops: u64) {
    FLOPS.with(|c| c.set(c.get() + flops));
}

/// Reads and resets this thread's FLOP counter.
pub(crate) fn take_flop_count() -> u64 {
    FLOPS.with(|c| c.replace(0))
}

/// Layer norm over the last dimension.
pub fn layer_norm(
    xs: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    eps: f64,
    mode: OpsMode,
) -> Result<Tensor> {
    match mode {
        OpsMode::Fused => candle_nn::ops::layer_norm(&xs.contiguous()?, weight, bias, eps as f32),
        OpsMode::Differentiable if trainable_layer_norm::applies(xs, weight, bias) => {
            trainable_layer_norm::layer_norm(xs, weight, bias, eps)
        }
        OpsMode::Differentiable => candle_nn::ops::layer_norm_slow(xs, weight, bias, eps as f32),
    }
}

/// Softmax over the last dimension.
pub fn softmax_last_dim(xs: &Tensor, mode: OpsMode) -> Result<Tensor> {
    match mode {
        OpsMode::Fused => match cpu_kernels::softmax_last_dim(xs)? {
            Some(ys) => Ok(ys),
            None => candle_nn::ops::softmax_last_dim(&xs.contiguous()?),
        },
        OpsMode::Differentiable => candle_nn::ops::softmax(xs, D::Minus1),
    }
}

/// GELU (tanh approximation): the vectorized CPU kernel (in Differentiable
/// mode with its own backward), candle's op elsewhere.
pub fn gelu(xs: &Tensor, mode: OpsMode) -> Result<Tensor> {
    let fast = match mode {
        OpsMode::Fused => cpu_kernels::gelu(xs)?,
        OpsMode::Differentiable => cpu_kernels::trainable_gelu(xs)?,
    };
    match fast {
        Some(ys) => Ok(ys),
        None => xs.gelu(),
    }
}

/// Bytes one attention score block may take before queries are processed in
/// chunks; keeps the large model at 24 frames (24 576 tokens) within memory.
const ATTENTION_SCORE_BUDGET_BYTES: usize = 256 << 20;

/// Scaled dot-product attention. `q`, `k`, `v`: (B, heads, T, head_dim).
/// Queries are processed in chunks so that the (B, heads, Tq, T) score
/// block stays below a fixed budget: memory grows with the window only.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, mode: OpsMode) -> Result<Tensor> {
    let (batch, heads, tokens, head_dim) = q.dims4()?;
    let q = (q * (1.0 / (head_dim as f64).sqrt()))?;
    let k_t = k.t()?;
    let bytes_per_query_row = batch * heads * tokens * DType::F32.size_in_bytes();
    let chunk = (ATTENTION_SCORE_BUDGET_BYTES / bytes_per_query_row.max(1)).clamp(1, tokens);
    // Two matmuls of (Tq x head_dim) by (head_dim x T) per batch and head.
    count_flops(4 * (batch * heads * tokens * tokens * head_dim) as u64);
    if chunk >= tokens {
        let scores = q.matmul(&k_t)?;
        let probs = softmax_last_dim(&scores, mode)?;
        return probs.matmul(v);
    }
    let mut outputs = Vec::with_capacity(tokens.div_ceil(chunk));
    let mut start = 0;
    while start < tokens {
        let len = chunk.min(tokens - start);
        let q_chunk = q.narrow(2, start, len)?;
        let scores = q_chunk.matmul(&k_t)?;
        let probs = softmax_last_dim(&scores, mode)?;
        outputs.push(probs.matmul(v)?);
        start += len;
    }
    Tensor::cat(&outputs, 2)
}

/// Normalizes the last dimension to unit length.
pub fn normalize_last_dim(xs: &Tensor) -> Result<Tensor> {
    let norm = (xs.sqr()?.sum_keepdim(D::Minus1)? + 1e-12)?.sqrt()?;
    xs.broadcast_div(&norm)
}
