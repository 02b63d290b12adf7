//! Pre-norm ViT block and the sine-cosine embeddings shared by the encoder
//! and the metadata embedding.

use candle_core::{Device, Result, Tensor};
use candle_nn::VarBuilder;

use super::cpu_kernels;
use super::layers::{LayerNorm, Linear, Mlp};
use super::ops::{self, OpsMode};
use super::trainable_attention;

/// Multi-head self-attention over the token axis of (B, T, D).
#[derive(Debug, Clone)]
pub struct Attention {
    qkv: Linear,
    proj: Linear,
    heads: usize,
}

impl Attention {
    pub fn new(dim: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            qkv: Linear::new(dim, 3 * dim, vb.pp("qkv"))?,
            proj: Linear::new(dim, dim, vb.pp("proj"))?,
            heads,
        })
    }

    /// `residual + proj(attention(x))`; the residual add is fused into the
    /// output projection.
    pub fn forward(&self, xs: &Tensor, residual: &Tensor, mode: OpsMode) -> Result<Tensor> {
        let (batch, tokens, dim) = xs.dims3()?;
        let head_dim = dim / self.heads;
        let qkv = self.qkv.forward_with(xs, None, false, mode)?;
        if mode == OpsMode::Fused {
            if let Some(attended) = cpu_kernels::attention_from_qkv(&qkv, self.heads)? {
                // Same matmul FLOPs as `ops::attention` counts.
                ops::count_flops(4 * (batch * tokens * tokens * dim) as u64);
                return self
                    .proj
                    .forward_with(&attended, Some(residual), false, mode);
            }
        }
        if mode == OpsMode::Differentiable && trainable_attention::applies(&qkv, self.heads) {
            ops::count_flops(4 * (batch * tokens * tokens * dim) as u64);
            let attended = trainable_attention::attention(&qkv, self.heads)?;
            return self
                .proj
                .forward_with(&attended, Some(residual), false, mode);
        }
        // (B, T, 3, H, hd) -> (3, B, H, T, hd)
        let qkv = qkv
            .reshape((batch, tokens, 3, self.heads, head_dim))?
            .permute((2, 0, 3, 1, 4))?
            .contiguous()?;
        let q = qkv.get(0)?;
        let k = qkv.get(1)?;
        let v = qkv.get(2)?;
        let attended = ops::attention(&q, &k, &v, mode)?;
        let merged = attended.transpose(1, 2)?.reshape((batch, tokens, dim))?;
        self.proj.forward_with(&merged, Some(residual), false, mode)
    }
}

/// Pre-norm transformer block: `x + attn(norm1(x))`, then `x + mlp(norm2(x))`.
#[derive(Debug, Clone)]
pub struct Block {
    norm1: LayerNorm,
    attn: Attention,
    norm2: LayerNorm,
    mlp: Mlp,
}

impl Block {
    pub fn new(
        dim: usize,
        heads: usize,
        mlp_ratio: usize,
        eps: f64,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(Self {
            norm1: LayerNorm::new(dim, eps, vb.pp("norm1"))?,
            attn: Attention::new(dim, heads, vb.pp("attn"))?,
            norm2: LayerNorm::new(dim, eps, vb.pp("norm2"))?,
            mlp: Mlp::new(dim, dim * mlp_ratio, dim, vb.pp("mlp"))?,
        })
    }

    pub fn forward(&self, xs: &Tensor, mode: OpsMode) -> Result<Tensor> {
        let xs = self
            .attn
            .forward(&self.norm1.forward(xs, mode)?, xs, mode)?;
        self.mlp
            .forward_residual(&self.norm2.forward(&xs, mode)?, Some(&xs), mode)
    }
}

/// Maximum period of the sine-cosine embeddings (Transformer / MAE choice).
const SINCOS_MAX_PERIOD: f64 = 10_000.0;

/// 1D sine-cosine embedding of `value` into `dim` values (dim even):
/// `[sin(v w_0) .. sin(v w_{d/2-1}), cos(v w_0) .. cos(v w_{d/2-1})]` with
/// `w_k = 10000^(-k / (d/2))`. Computed in f64 so large integer labels keep
/// their precision; accepts any value, so frame indices and camera ids need
/// no lookup table.
pub fn sincos_1d(value: f64, dim: usize, out: &mut Vec<f32>) {
    let half = dim / 2;
    let omega = |k: usize| SINCOS_MAX_PERIOD.powf(-(k as f64) / half as f64);
    out.extend((0..half).map(|k| (value * omega(k)).sin() as f32));
    out.extend((0..half).map(|k| (value * omega(k)).cos() as f32));
}

/// 2D sine-cosine position embedding for a (rows, cols) patch grid, shape
/// (1, rows*cols, dim): first half embeds the row, second half the column.
pub fn sincos_2d(rows: usize, cols: usize, dim: usize, device: &Device) -> Result<Tensor> {
    let mut values = Vec::with_capacity(rows * cols * dim);
    for r in 0..rows {
        for c in 0..cols {
            sincos_1d(r as f64, dim / 2, &mut values);
            sincos_1d(c as f64, dim / 2, &mut values);
        }
    }
    Tensor::from_vec(values, (1, rows * cols, dim), device)
}
