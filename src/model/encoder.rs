//! ViT image encoder, applied to each image independently (paper §3.3).

use candle_core::{Result, Tensor};
use candle_nn::{Init, VarBuilder};

use super::config::ModelConfig;
use super::cpu_kernels;
use super::layers::LayerNorm;
use super::linear_kernel::PackedWeight;
use super::ops::{count_flops, OpsMode};
use super::transformer::{sincos_2d, Block};

/// Non-overlapping patch embedding; weight (dim, 3, p, p) like a stride-p
/// conv, computed as one gemm over flattened patches.
#[derive(Debug, Clone)]
pub struct PatchEmbed {
    weight: Tensor,
    bias: Tensor,
    patch: usize,
    /// The fused CPU kernel's layout of the (dim, C*p*p) weight.
    packed: PackedWeight,
}

impl PatchEmbed {
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let p = cfg.patch_size;
        let weight = vb.get_with_hints(
            (cfg.enc_dim, 3, p, p),
            "weight",
            Init::Randn {
                mean: 0.0,
                stdev: (1.0 / (3 * p * p) as f64).sqrt(),
            },
        )?;
        let bias = vb.get_with_hints(cfg.enc_dim, "bias", Init::Const(0.0))?;
        Ok(Self {
            weight,
            bias,
            patch: p,
            packed: PackedWeight::default(),
        })
    }

    /// (N, 3, H, W) -> (N, rows*cols, dim), plus the (1, rows*cols, dim)
    /// position embedding.
    pub fn forward(&self, images: &Tensor, pos_embed: &Tensor, mode: OpsMode) -> Result<Tensor> {
        let (n, c, h, w) = images.dims4()?;
        let p = self.patch;
        let (rows, cols) = (h / p, w / p);
        let dim = self.weight.dim(0)?;
        let patch_len = c * p * p;
        count_flops(2 * (n * rows * cols * patch_len * dim) as u64);
        // (N, C, rows, p, cols, p) -> (N, rows, cols, C, p, p): each row of the
        // gemm input is one patch in the weight's (C, p, p) order.
        let patches = images
            .reshape((n, c, rows, p, cols, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .reshape((n * rows * cols, patch_len))?;
        let kernel = self.weight.reshape((dim, patch_len))?;
        // The reshaped weight is a new tensor, so a trainable weight keeps
        // the candle path (the packed cache is for fixed weights).
        if mode == OpsMode::Fused && !self.weight.is_variable() {
            let positions = pos_embed
                .broadcast_as((n, rows * cols, dim))?
                .reshape((n * rows * cols, dim))?;
            // One kernel for the product, the bias and the position add.
            if let Some(tokens) = cpu_kernels::linear(
                &patches,
                &kernel,
                &self.bias,
                Some(&positions),
                false,
                &self.packed,
            )? {
                return tokens.reshape((n, rows * cols, dim));
            }
        }
        patches
            .matmul(&kernel.t()?)?
            .broadcast_add(&self.bias)?
            .reshape((n, rows * cols, dim))?
            .broadcast_add(pos_embed)
    }
}

#[derive(Debug, Clone)]
pub struct Encoder {
    patch_embed: PatchEmbed,
    /// Fixed 2D sine-cosine position embedding (1, P, dim); not a parameter.
    pos_embed: Tensor,
    blocks: Vec<Block>,
    norm: LayerNorm,
}

impl Encoder {
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let (rows, cols) = cfg.grid();
        let patch_embed = PatchEmbed::new(cfg, vb.pp("patch_embed"))?;
        let blocks = (0..cfg.enc_depth)
            .map(|i| {
                Block::new(
                    cfg.enc_dim,
                    cfg.enc_heads,
                    cfg.mlp_ratio,
                    cfg.layer_norm_eps,
                    vb.pp(format!("blocks.{i}")),
                )
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            patch_embed,
            pos_embed: sincos_2d(rows, cols, cfg.enc_dim, vb.device())?,
            blocks,
            norm: LayerNorm::new(cfg.enc_dim, cfg.layer_norm_eps, vb.pp("norm"))?,
        })
    }

    /// Images (N, 3, H, W) normalized to [-1, 1] -> tokens (N, P, enc_dim).
    /// Attention runs within each image (batch axis = frame).
    pub fn forward(&self, images: &Tensor, mode: OpsMode) -> Result<Tensor> {
        let mut xs = self.patch_embed.forward(images, &self.pos_embed, mode)?;
        for block in &self.blocks {
            xs = block.forward(&xs, mode)?;
        }
        self.norm.forward(&xs, mode)
    }
}
