//! Analytic FLOP count of one forward pass (2 FLOPs per multiply-add of
//! every matmul and convolution; element-wise ops are not counted). A test
//! checks it against the counter the layers increment at run time.

use super::config::ModelConfig;

/// FLOPs of one forward pass over a window, by stage.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FlopCount {
    pub encoder: u64,
    pub metadata: u64,
    pub decoder: u64,
    pub point_head: u64,
    pub raymap_heads: u64,
}

impl FlopCount {
    pub fn total(&self) -> u64 {
        self.encoder + self.metadata + self.decoder + self.point_head + self.raymap_heads
    }
}

/// Linear layers plus attention of one pre-norm block.
fn block_flops(batch: u64, tokens: u64, dim: u64, mlp_ratio: u64) -> u64 {
    let rows = batch * tokens;
    let linears = 2 * rows * dim * (3 * dim + dim + 2 * mlp_ratio * dim);
    let attention = 4 * batch * tokens * tokens * dim;
    linears + attention
}

fn conv_flops(frames: u64, out_hw: (u64, u64), in_ch: u64, out_ch: u64, kernel: u64) -> u64 {
    2 * frames * out_hw.0 * out_hw.1 * in_ch * out_ch * kernel * kernel
}

/// FLOPs of a forward pass over `frames` frames.
pub fn flops_per_forward(cfg: &ModelConfig, frames: usize) -> FlopCount {
    let n = frames as u64;
    let (rows, cols) = cfg.grid();
    let (rows, cols) = (rows as u64, cols as u64);
    let patches = rows * cols;
    let p = cfg.patch_size as u64;
    let (de, dd) = (cfg.enc_dim as u64, cfg.dec_dim as u64);
    let ratio = cfg.mlp_ratio as u64;

    let encoder = 2 * n * patches * 3 * p * p * de
        + cfg.enc_depth as u64 * block_flops(n, patches, de, ratio);
    let metadata = 2 * n * patches * 6 * (de / 4);
    let decoder =
        2 * n * patches * de * dd + cfg.dec_depth as u64 * block_flops(1, n * patches, dd, ratio);

    let f = cfg.dpt_features as u64;
    let stage_hw = [
        (4 * rows, 4 * cols),
        (2 * rows, 2 * cols),
        (rows, cols),
        (rows.div_ceil(2), cols.div_ceil(2)),
    ];
    let mut point_head = 0;
    for (stage, &dim) in cfg.dpt_layer_dims.iter().enumerate() {
        let l = dim as u64;
        point_head += conv_flops(n, (rows, cols), dd, l, 1);
        point_head += match stage {
            0 => 2 * n * patches * l * l * 16,
            1 => 2 * n * patches * l * l * 4,
            2 => 0,
            _ => conv_flops(n, stage_hw[3], l, l, 3),
        };
        point_head += conv_flops(n, stage_hw[stage], l, f, 3);
        let units = if stage < 3 { 2 } else { 1 };
        point_head += units * 2 * conv_flops(n, stage_hw[stage], f, f, 3);
        // The 1x1 out conv runs before the upsampling (see heads.rs).
        point_head += conv_flops(n, stage_hw[stage], f, f, 1);
    }
    let image_hw = (cfg.image_height as u64, cfg.image_width as u64);
    let hidden = cfg.dpt_head_hidden as u64;
    point_head += conv_flops(n, (8 * rows, 8 * cols), f, f / 2, 3);
    point_head += conv_flops(n, image_hw, f / 2, hidden, 3);
    point_head += conv_flops(n, image_hw, hidden, 4, 1);

    let rh = cfg.ray_head_hidden as u64;
    let one_raymap_head = 2 * n * patches * (dd * rh + rh * 3 * p * p) + 2 * n * (dd * rh + rh * 3);
    FlopCount {
        encoder,
        metadata,
        decoder,
        point_head,
        raymap_heads: 2 * one_raymap_head,
    }
}
