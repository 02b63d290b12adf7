//! `ModelConfig`: every size of the network in one serde struct, stored as
//! JSON beside the weights.

use serde::{Deserialize, Serialize};

use super::ModelError;

/// Sizes of the Rig3R network (paper §3.3).
///
/// The metadata embedding splits `enc_dim` into four equal parts (frame
/// index, camera id, time, rig raymap), so `enc_dim` must be a multiple of 8
/// (each part holds sine/cosine pairs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Input image height in pixels (a multiple of `patch_size`).
    pub image_height: usize,
    /// Input image width in pixels (a multiple of `patch_size`).
    pub image_width: usize,
    /// Side of the square ViT patch in pixels.
    pub patch_size: usize,
    /// Encoder token width.
    pub enc_dim: usize,
    /// Number of encoder blocks.
    pub enc_depth: usize,
    /// Encoder attention heads.
    pub enc_heads: usize,
    /// Decoder token width.
    pub dec_dim: usize,
    /// Number of decoder blocks (joint attention over all frames).
    pub dec_depth: usize,
    /// Decoder attention heads.
    pub dec_heads: usize,
    /// MLP hidden width as a multiple of the block width.
    pub mlp_ratio: usize,
    /// Epsilon of every layer norm.
    pub layer_norm_eps: f64,
    /// Decoder layers (1-based block index; `dec_depth` = final normed output)
    /// that feed the DPT head, coarse resolution last.
    pub dpt_hooks: [usize; 4],
    /// Channels of the four DPT reassemble stages.
    pub dpt_layer_dims: [usize; 4],
    /// Channel width of the DPT fusion path.
    pub dpt_features: usize,
    /// Channels of the last hidden conv of the DPT output head.
    pub dpt_head_hidden: usize,
    /// Hidden width of the raymap heads' MLPs.
    pub ray_head_hidden: usize,
    /// Timestamps (seconds) are multiplied by this before the sine-cosine
    /// embedding, so that sub-second offsets give distinct embeddings.
    pub time_embed_scale: f64,
}

impl ModelConfig {
    /// The paper's model: ViT-L encoder and decoder, patch 16, 512×512 input.
    pub fn large() -> Self {
        Self {
            image_height: 512,
            image_width: 512,
            patch_size: 16,
            enc_dim: 1024,
            enc_depth: 24,
            enc_heads: 16,
            dec_dim: 1024,
            dec_depth: 24,
            dec_heads: 16,
            mlp_ratio: 4,
            layer_norm_eps: 1e-6,
            dpt_hooks: [6, 12, 18, 24],
            dpt_layer_dims: [256, 512, 1024, 1024],
            dpt_features: 256,
            dpt_head_hidden: 128,
            ray_head_hidden: 1024,
            time_embed_scale: 10.0,
        }
    }

    /// A model that runs on a laptop CPU: 64×64 input, patch 8, width 128,
    /// 4 + 4 blocks (the size measured in notes/candle-cpu.md).
    pub fn small() -> Self {
        Self {
            image_height: 64,
            image_width: 64,
            patch_size: 8,
            enc_dim: 128,
            enc_depth: 4,
            enc_heads: 4,
            dec_dim: 128,
            dec_depth: 4,
            dec_heads: 4,
            mlp_ratio: 4,
            layer_norm_eps: 1e-6,
            dpt_hooks: [1, 2, 3, 4],
            dpt_layer_dims: [32, 64, 128, 128],
            dpt_features: 32,
            dpt_head_hidden: 16,
            ray_head_hidden: 128,
            time_embed_scale: 10.0,
        }
    }

    /// A preset by name (`"small"` or `"large"`).
    pub fn preset(name: &str) -> Result<Self, ModelError> {
        match name {
            "small" => Ok(Self::small()),
            "large" => Ok(Self::large()),
            other => Err(ModelError::Config(format!(
                "unknown preset `{other}` (known: small, large)"
            ))),
        }
    }

    /// Patch grid (rows, columns).
    pub fn grid(&self) -> (usize, usize) {
        (
            self.image_height / self.patch_size,
            self.image_width / self.patch_size,
        )
    }

    /// Tokens per frame.
    pub fn patches_per_frame(&self) -> usize {
        let (rows, cols) = self.grid();
        rows * cols
    }

    /// Width of each of the four metadata embedding parts.
    pub fn meta_part_dim(&self) -> usize {
        self.enc_dim / 4
    }

    /// Checks the divisibility constraints the architecture relies on.
    pub fn validate(&self) -> Result<(), ModelError> {
        let fail = |msg: String| Err(ModelError::Config(msg));
        if self.patch_size == 0 || self.image_height == 0 || self.image_width == 0 {
            return fail("image size and patch size must be positive".into());
        }
        if !self.image_height.is_multiple_of(self.patch_size)
            || !self.image_width.is_multiple_of(self.patch_size)
        {
            return fail(format!(
                "image {}x{} is not a multiple of patch {}",
                self.image_height, self.image_width, self.patch_size
            ));
        }
        if self.enc_dim == 0 || !self.enc_dim.is_multiple_of(8) {
            return fail(format!(
                "enc_dim {} must be a positive multiple of 8 (four sine-cosine metadata parts)",
                self.enc_dim
            ));
        }
        if self.enc_heads == 0 || !self.enc_dim.is_multiple_of(self.enc_heads) {
            return fail(format!(
                "enc_dim {} not divisible by enc_heads {}",
                self.enc_dim, self.enc_heads
            ));
        }
        if self.dec_heads == 0 || self.dec_dim == 0 || !self.dec_dim.is_multiple_of(self.dec_heads)
        {
            return fail(format!(
                "dec_dim {} not divisible by dec_heads {}",
                self.dec_dim, self.dec_heads
            ));
        }
        if self.dec_depth == 0 {
            return fail("dec_depth must be at least 1".into());
        }
        for (i, &hook) in self.dpt_hooks.iter().enumerate() {
            if hook == 0 || hook > self.dec_depth {
                return fail(format!(
                    "dpt_hooks[{i}] = {hook} outside 1..={}",
                    self.dec_depth
                ));
            }
        }
        if self.dpt_layer_dims.contains(&0) || self.dpt_features < 2 || self.dpt_head_hidden == 0 {
            return fail("DPT widths must be positive (dpt_features >= 2)".into());
        }
        if self.ray_head_hidden == 0 || self.mlp_ratio == 0 {
            return fail("ray_head_hidden and mlp_ratio must be positive".into());
        }
        // A zero or negative epsilon turns every normalized token into NaN.
        if !(self.layer_norm_eps.is_finite() && self.layer_norm_eps > 0.0) {
            return fail(format!(
                "layer_norm_eps {} must be a positive number",
                self.layer_norm_eps
            ));
        }
        if !self.time_embed_scale.is_finite() {
            return fail(format!(
                "time_embed_scale {} must be finite",
                self.time_embed_scale
            ));
        }
        Ok(())
    }

    /// Reads a config from JSON text.
    pub fn from_json(text: &str) -> Result<Self, ModelError> {
        let cfg: Self = serde_json::from_str(text)
            .map_err(|e| ModelError::Config(format!("config JSON: {e}")))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Pretty JSON of this config.
    pub fn to_json(&self) -> String {
        // Serializing plain numbers and arrays cannot fail.
        serde_json::to_string_pretty(self).unwrap_or_default()
    }
}
