//! Transformer decoder with joint self-attention over the tokens of all
//! frames of the window (paper §3.3).

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use super::config::ModelConfig;
use super::layers::{LayerNorm, Linear};
use super::ops::OpsMode;
use super::transformer::Block;

#[derive(Debug, Clone)]
pub struct Decoder {
    embed: Linear,
    blocks: Vec<Block>,
    norm: LayerNorm,
    hooks: [usize; 4],
}

/// Decoder outputs, per frame: (N, P, dec_dim) each.
pub struct DecoderOutput {
    /// Final block output after the decoder norm.
    pub tokens: Tensor,
    /// Outputs of the DPT hook layers, fine to coarse.
    pub hooks: Vec<Tensor>,
}

impl Decoder {
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let blocks = (0..cfg.dec_depth)
            .map(|i| {
                Block::new(
                    cfg.dec_dim,
                    cfg.dec_heads,
                    cfg.mlp_ratio,
                    cfg.layer_norm_eps,
                    vb.pp(format!("blocks.{i}")),
                )
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            embed: Linear::new(cfg.enc_dim, cfg.dec_dim, vb.pp("embed"))?,
            blocks,
            norm: LayerNorm::new(cfg.dec_dim, cfg.layer_norm_eps, vb.pp("norm"))?,
            hooks: cfg.dpt_hooks,
        })
    }

    /// Tokens (N, P, enc_dim) with metadata added -> decoder outputs.
    pub fn forward(&self, tokens: &Tensor, mode: OpsMode) -> Result<DecoderOutput> {
        let (frames, patches, _) = tokens.dims3()?;
        // One sequence of all frames' tokens: joint attention across the window.
        let mut xs = self.embed.forward_with(tokens, None, false, mode)?;
        let dec_dim = xs.dim(2)?;
        xs = xs.reshape((1, frames * patches, dec_dim))?;
        let mut hook_outputs: Vec<Option<Tensor>> = vec![None; self.hooks.len()];
        let depth = self.blocks.len();
        for (i, block) in self.blocks.iter().enumerate() {
            xs = block.forward(&xs, mode)?;
            let layer = i + 1;
            if layer == depth {
                xs = self.norm.forward(&xs, mode)?;
            }
            for (slot, &hook) in hook_outputs.iter_mut().zip(&self.hooks) {
                if hook == layer {
                    *slot = Some(xs.reshape((frames, patches, dec_dim))?);
                }
            }
        }
        let hooks = hook_outputs
            .into_iter()
            .map(|h| h.ok_or_else(|| candle_core::Error::Msg("DPT hook outside decoder".into())))
            .collect::<Result<Vec<_>>>()?;
        Ok(DecoderOutput {
            tokens: xs.reshape((frames, patches, dec_dim))?,
            hooks,
        })
    }
}
