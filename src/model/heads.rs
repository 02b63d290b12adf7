//! Prediction heads (paper §3.3): a DPT pointmap + confidence head and two
//! raymap heads (pose, rig) with shared structure.

use candle_core::{Result, Tensor, D};
use candle_nn::{Init, VarBuilder};

use super::config::ModelConfig;
use super::cpu_conv;
use super::layers::{Conv2d, Mlp, PatchUpsample, LINEAR_INIT_STD};
use super::ops::{self, OpsMode};

/// Tokens (N, P, C) -> feature map (N, C, rows, cols).
fn tokens_to_map(tokens: &Tensor, rows: usize, cols: usize) -> Result<Tensor> {
    let (n, _, c) = tokens.dims3()?;
    tokens.transpose(1, 2)?.reshape((n, c, rows, cols))
}

/// Bilinear resize, align_corners as in DPT's fusion blocks.
fn resize(xs: &Tensor, h: usize, w: usize, mode: OpsMode) -> Result<Tensor> {
    let (_, _, cur_h, cur_w) = xs.dims4()?;
    if (cur_h, cur_w) == (h, w) {
        return Ok(xs.clone());
    }
    if mode == OpsMode::Fused {
        if let Some(ys) = cpu_conv::resize_bilinear_align_corners(xs, h, w)? {
            return Ok(ys);
        }
        return xs.upsample_bilinear2d(h, w, true);
    }
    // candle 0.11's upsample_bilinear2d has no backward: for training, the
    // same interpolation as two matmuls with (out x in) weight matrices.
    let rows = interpolation_matrix(h, cur_h, xs.device())?;
    let cols_t = interpolation_matrix(w, cur_w, xs.device())?.t()?;
    rows.broadcast_matmul(&xs.broadcast_matmul(&cols_t)?)
}

/// Bilinear align_corners weights from `input` to `output` samples along one axis.
fn interpolation_matrix(
    output: usize,
    input: usize,
    device: &candle_core::Device,
) -> Result<Tensor> {
    let mut weights = vec![0f32; output * input];
    let step = if output > 1 {
        (input - 1) as f64 / (output - 1) as f64
    } else {
        0.0
    };
    for o in 0..output {
        let source = o as f64 * step;
        let i0 = (source.floor() as usize).min(input - 1);
        let i1 = (i0 + 1).min(input - 1);
        let frac = (source - i0 as f64) as f32;
        weights[o * input + i0] += 1.0 - frac;
        weights[o * input + i1] += frac;
    }
    Tensor::from_vec(weights, (output, input), device)
}

/// Reassemble stage: project tokens to `out_ch` and resample by a power of two.
#[derive(Debug, Clone)]
enum Resample {
    Up(PatchUpsample),
    Identity,
    Down(Conv2d),
}

#[derive(Debug, Clone)]
struct Reassemble {
    project: Conv2d,
    resample: Resample,
}

impl Reassemble {
    /// `stage` 0..4: upsample x4, x2, keep, downsample x2 (DPT).
    fn new(in_ch: usize, out_ch: usize, stage: usize, vb: VarBuilder) -> Result<Self> {
        let project = Conv2d::new(in_ch, out_ch, 1, 1, true, vb.pp("project"))?;
        let resample = match stage {
            0 => Resample::Up(PatchUpsample::new(out_ch, out_ch, 4, vb.pp("resample"))?),
            1 => Resample::Up(PatchUpsample::new(out_ch, out_ch, 2, vb.pp("resample"))?),
            2 => Resample::Identity,
            _ => Resample::Down(Conv2d::new(out_ch, out_ch, 3, 2, true, vb.pp("resample"))?),
        };
        Ok(Self { project, resample })
    }

    /// Tokens (N, rows*cols, dec_dim) -> resampled map (N, out_ch, ., .).
    fn forward(&self, tokens: &Tensor, grid: (usize, usize), mode: OpsMode) -> Result<Tensor> {
        let (rows, cols) = grid;
        let xs = match self.project.forward_tokens(tokens, rows, cols, mode)? {
            Some(xs) => xs,
            None => self
                .project
                .forward(&tokens_to_map(tokens, rows, cols)?, mode)?,
        };
        match &self.resample {
            Resample::Up(up) => up.forward(&xs, mode),
            Resample::Identity => Ok(xs),
            Resample::Down(down) => down.forward(&xs, mode),
        }
    }
}

/// Residual conv unit: `x + conv2(relu(conv1(relu(x))))`.
#[derive(Debug, Clone)]
struct ResidualConvUnit {
    conv1: Conv2d,
    conv2: Conv2d,
}

impl ResidualConvUnit {
    fn new(features: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            conv1: Conv2d::new(features, features, 3, 1, true, vb.pp("conv1"))?,
            conv2: Conv2d::new(features, features, 3, 1, true, vb.pp("conv2"))?,
        })
    }

    fn forward(&self, xs: &Tensor, mode: OpsMode) -> Result<Tensor> {
        let hidden = self.conv1.forward_fused(xs, true, None, mode)?;
        self.conv2.forward_fused(&hidden, true, Some(xs), mode)
    }
}

/// DPT feature fusion block: add the skip (through a residual unit), refine,
/// upsample to the next stage's size, 1x1 conv.
#[derive(Debug, Clone)]
struct FusionBlock {
    /// Absent on the coarsest stage, which has no incoming path.
    skip_unit: Option<ResidualConvUnit>,
    refine_unit: ResidualConvUnit,
    out_conv: Conv2d,
}

impl FusionBlock {
    fn new(features: usize, has_path: bool, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            skip_unit: if has_path {
                Some(ResidualConvUnit::new(features, vb.pp("rcu1"))?)
            } else {
                None
            },
            refine_unit: ResidualConvUnit::new(features, vb.pp("rcu2"))?,
            out_conv: Conv2d::new(features, features, 1, 1, true, vb.pp("out_conv"))?,
        })
    }

    fn forward(
        &self,
        path: Option<&Tensor>,
        skip: &Tensor,
        out_hw: (usize, usize),
        mode: OpsMode,
    ) -> Result<Tensor> {
        resize(
            &self.forward_unresized(path, skip, mode)?,
            out_hw.0,
            out_hw.1,
            mode,
        )
    }

    /// The block before its final resize.
    fn forward_unresized(
        &self,
        path: Option<&Tensor>,
        skip: &Tensor,
        mode: OpsMode,
    ) -> Result<Tensor> {
        let merged = match (path, &self.skip_unit) {
            (Some(path), Some(unit)) => (path + unit.forward(skip, mode)?)?,
            _ => skip.clone(),
        };
        let refined = self.refine_unit.forward(&merged, mode)?;
        // DPT resizes, then applies the 1x1 conv. Both are linear per channel
        // / per pixel and the interpolation weights sum to 1, so the conv goes
        // first here: same result, computed at the lower resolution.
        self.out_conv.forward(&refined, mode)
    }
}

/// DPT pointmap head: 3D point (first image's frame) and confidence per pixel.
#[derive(Debug, Clone)]
pub struct DptHead {
    reassemble: Vec<Reassemble>,
    layer_rn: Vec<Conv2d>,
    /// Index i = DPT's refinenet(i+1); fusion[3] is the coarsest.
    fusion: Vec<FusionBlock>,
    head_conv1: Conv2d,
    head_conv2: Conv2d,
    head_conv3: Conv2d,
    grid: (usize, usize),
    image_hw: (usize, usize),
}

impl DptHead {
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let f = cfg.dpt_features;
        let mut reassemble = Vec::with_capacity(4);
        let mut layer_rn = Vec::with_capacity(4);
        let mut fusion = Vec::with_capacity(4);
        for (stage, &dim) in cfg.dpt_layer_dims.iter().enumerate() {
            reassemble.push(Reassemble::new(
                cfg.dec_dim,
                dim,
                stage,
                vb.pp(format!("reassemble.{stage}")),
            )?);
            layer_rn.push(Conv2d::new(
                dim,
                f,
                3,
                1,
                false,
                vb.pp(format!("layer_rn.{stage}")),
            )?);
            fusion.push(FusionBlock::new(
                f,
                stage < 3,
                vb.pp(format!("fusion.{stage}")),
            )?);
        }
        Ok(Self {
            reassemble,
            layer_rn,
            fusion,
            head_conv1: Conv2d::new(f, f / 2, 3, 1, true, vb.pp("head.conv1"))?,
            head_conv2: Conv2d::new(f / 2, cfg.dpt_head_hidden, 3, 1, true, vb.pp("head.conv2"))?,
            // Small output init keeps random-init points and confidences O(1).
            head_conv3: Conv2d::with_init(
                cfg.dpt_head_hidden,
                4,
                1,
                1,
                true,
                Init::Randn {
                    mean: 0.0,
                    stdev: LINEAR_INIT_STD,
                },
                vb.pp("head.conv3"),
            )?,
            grid: cfg.grid(),
            image_hw: (cfg.image_height, cfg.image_width),
        })
    }

    /// Hook tokens (4 × (N, P, dec_dim)) -> (pointmap (N,H,W,3), confidence (N,H,W)).
    pub fn forward(&self, hooks: &[Tensor], mode: OpsMode) -> Result<(Tensor, Tensor)> {
        let mut stages = Vec::with_capacity(4);
        for ((tokens, reassemble), rn) in hooks.iter().zip(&self.reassemble).zip(&self.layer_rn) {
            stages.push(rn.forward(&reassemble.forward(tokens, self.grid, mode)?, mode)?);
        }
        // Coarse to fine; each block upsamples to the next finer stage's size,
        // the finest to twice its own size.
        let (_, _, h0, w0) = stages[0].dims4()?;
        let mut path: Option<Tensor> = None;
        for stage in (1..4).rev() {
            let (_, _, h, w) = stages[stage - 1].dims4()?;
            path = Some(self.fusion[stage].forward(path.as_ref(), &stages[stage], (h, w), mode)?);
        }
        // The finest block's output is resized to twice its size for the
        // head's first conv; on the CPU the resize happens inside that
        // conv's input copy.
        let finest = self.fusion[0].forward_unresized(path.as_ref(), &stages[0], mode)?;
        let head_hw = (2 * h0, 2 * w0);
        let xs = match self.head_conv1.forward_resized(&finest, head_hw, mode)? {
            Some(xs) => xs,
            None => self
                .head_conv1
                .forward(&resize(&finest, head_hw.0, head_hw.1, mode)?, mode)?,
        };
        let xs = resize(&xs, self.image_hw.0, self.image_hw.1, mode)?;
        let xs = self.head_conv2.forward(&xs, mode)?;
        if mode == OpsMode::Fused {
            // conv3(relu(x)) with the ReLU fused into the conv's input copy,
            // then points and confidences in one pass.
            let planes = self.head_conv3.forward_fused(&xs, true, None, mode)?;
            if let Some(outputs) = super::cpu_kernels::assemble_pointmap(&planes)? {
                return Ok(outputs);
            }
            return split_point_planes(&planes.permute((0, 2, 3, 1))?);
        }
        split_point_planes(
            &self
                .head_conv3
                .forward(&xs.relu()?, mode)?
                .permute((0, 2, 3, 1))?,
        )
    }
}

/// The point head's (N, H, W, 4) output -> pointmap (N, H, W, 3) and
/// confidence (N, H, W).
fn split_point_planes(out: &Tensor) -> Result<(Tensor, Tensor)> {
    let pointmap = out.narrow(3, 0, 3)?.contiguous()?;
    // Confidence 1 + exp(x) > 1 (DUSt3R); the clamp keeps it finite.
    let confidence = (out.narrow(3, 3, 1)?.squeeze(3)?.clamp(-80.0, 80.0)?.exp()? + 1.0)?;
    Ok((pointmap, confidence))
}

/// Raymap head: per-pixel ray directions from each patch token, and one
/// camera centre per frame from the average-pooled tokens.
#[derive(Debug, Clone)]
pub struct RaymapHead {
    rays: Mlp,
    center: Mlp,
    patch: usize,
    grid: (usize, usize),
}

impl RaymapHead {
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let p = cfg.patch_size;
        Ok(Self {
            rays: Mlp::new(cfg.dec_dim, cfg.ray_head_hidden, p * p * 3, vb.pp("rays"))?,
            center: Mlp::new(cfg.dec_dim, cfg.ray_head_hidden, 3, vb.pp("center"))?,
            patch: p,
            grid: cfg.grid(),
        })
    }

    /// Tokens (N, P, dec_dim) -> raymap (N, H, W, 6) `[dx, dy, dz, cx, cy, cz]`.
    pub fn forward(&self, tokens: &Tensor, mode: OpsMode) -> Result<Tensor> {
        let (n, _, _) = tokens.dims3()?;
        let (rows, cols) = self.grid;
        let p = self.patch;
        let rays = self.rays.forward(tokens, mode)?;
        let pooled = match mode {
            OpsMode::Fused => super::cpu_kernels::mean_tokens(tokens)?,
            OpsMode::Differentiable => None,
        };
        let pooled = match pooled {
            Some(pooled) => pooled,
            None => tokens.mean(1)?,
        };
        let center = self.center.forward(&pooled, mode)?;
        if mode == OpsMode::Fused {
            if let Some(raymap) = super::cpu_kernels::assemble_raymap(&rays, &center, self.grid, p)?
            {
                return Ok(raymap);
            }
        }
        // (N, rows, cols, p, p, 3) -> (N, rows, p, cols, p, 3) = (N, H, W, 3)
        let directions = rays
            .reshape((n, rows, cols, p, p, 3))?
            .permute((0, 1, 3, 2, 4, 5))?
            .reshape((n, rows * p, cols * p, 3))?;
        let directions = ops::normalize_last_dim(&directions)?;
        let center = center
            .reshape((n, 1, 1, 3))?
            .broadcast_as((n, rows * p, cols * p, 3))?;
        Tensor::cat(&[directions, center.contiguous()?], D::Minus1)
    }
}
