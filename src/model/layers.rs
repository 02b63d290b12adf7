//! Basic layers with explicit init hints (used by the seeded init) and FLOP
//! accounting. Weight layouts follow PyTorch so that checkpoints port 1:1.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use super::bias_add;
use super::cpu_conv;
use super::cpu_kernels;
use super::im2col;
use super::linear_kernel::PackedWeight;
use super::ops::{self, count_flops, OpsMode};

/// Standard deviation of linear weights at init (ViT practice).
pub const LINEAR_INIT_STD: f64 = 0.02;

/// He-normal init for convs followed by ReLU.
fn conv_init(fan_in: usize) -> Init {
    Init::Randn {
        mean: 0.0,
        stdev: (2.0 / fan_in as f64).sqrt(),
    }
}

/// `xs + bias` along `axis`: the CPU op whose bias gradient is a plain sum
/// (`bias_add`), candle's broadcast add elsewhere.
fn channel_bias(xs: &Tensor, bias: &Tensor, axis: usize) -> Result<Tensor> {
    if bias_add::applies(xs, bias, axis) {
        return bias_add::add_bias(xs, bias, axis);
    }
    let mut shape = vec![1; xs.rank()];
    shape[axis] = bias.elem_count();
    xs.broadcast_add(&bias.reshape(shape)?)
}

/// `y = x W^T + b`; weight (out, in), bias (out).
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Tensor,
    /// The fused CPU kernel's layout of `weight`, made on first use.
    packed: PackedWeight,
}

impl Linear {
    pub fn new(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Self> {
        Self::with_std(in_dim, out_dim, LINEAR_INIT_STD, vb)
    }

    /// Weights drawn with standard deviation `stdev` (biases zero).
    pub fn with_std(in_dim: usize, out_dim: usize, stdev: f64, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(
            (out_dim, in_dim),
            "weight",
            Init::Randn { mean: 0.0, stdev },
        )?;
        let bias = vb.get_with_hints(out_dim, "bias", Init::Const(0.0))?;
        Ok(Self {
            weight,
            bias,
            packed: PackedWeight::default(),
        })
    }
}

impl Linear {
    /// `x W^T + b (+ residual)`, then GELU if `apply_gelu`. In `Fused` mode on
    /// the CPU, one accumulating gemm does it all (`cpu_kernels::linear`).
    pub fn forward_with(
        &self,
        xs: &Tensor,
        residual: Option<&Tensor>,
        apply_gelu: bool,
        mode: OpsMode,
    ) -> Result<Tensor> {
        if mode == OpsMode::Fused {
            if let Some(ys) = cpu_kernels::linear(
                xs,
                &self.weight,
                &self.bias,
                residual,
                apply_gelu,
                &self.packed,
            )? {
                let (out_dim, in_dim) = self.weight.dims2()?;
                count_flops(2 * (xs.elem_count() / in_dim.max(1) * in_dim * out_dim) as u64);
                return Ok(ys);
            }
        }
        let mut ys = self.forward(xs)?;
        if let Some(residual) = residual {
            ys = (ys + residual)?;
        }
        if apply_gelu {
            ys = ops::gelu(&ys, mode)?;
        }
        Ok(ys)
    }
}

impl Module for Linear {
    /// Any leading dims; one gemm over all of them.
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let dims = xs.dims().to_vec();
        let in_dim = *dims.last().unwrap_or(&0);
        let (out_dim, _) = self.weight.dims2()?;
        let rows = xs.elem_count() / in_dim.max(1);
        count_flops(2 * (rows * in_dim * out_dim) as u64);
        let flat = xs.reshape((rows, in_dim))?;
        let ys = channel_bias(&flat.matmul(&self.weight.t()?)?, &self.bias, 1)?;
        let mut out_dims = dims;
        if let Some(last) = out_dims.last_mut() {
            *last = out_dim;
        }
        ys.reshape(out_dims)
    }
}

/// Layer norm over the last dim with weight and bias.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(dim, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(dim, "bias", Init::Const(0.0))?,
            eps,
        })
    }

    pub fn forward(&self, xs: &Tensor, mode: OpsMode) -> Result<Tensor> {
        if mode == OpsMode::Fused {
            if let Some(ys) = cpu_kernels::layer_norm(xs, &self.weight, &self.bias, self.eps)? {
                return Ok(ys);
            }
        }
        ops::layer_norm(xs, &self.weight, &self.bias, self.eps, mode)
    }
}

/// 2D convolution, NCHW; weight (out, in, k, k), optional bias (out).
#[derive(Debug, Clone)]
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    padding: usize,
    stride: usize,
}

impl Conv2d {
    pub fn new(
        in_ch: usize,
        out_ch: usize,
        kernel: usize,
        stride: usize,
        bias: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        Self::with_init(
            in_ch,
            out_ch,
            kernel,
            stride,
            bias,
            conv_init(in_ch * kernel * kernel),
            vb,
        )
    }

    /// As `new`, with an explicit init of the weight.
    pub fn with_init(
        in_ch: usize,
        out_ch: usize,
        kernel: usize,
        stride: usize,
        bias: bool,
        init: Init,
        vb: VarBuilder,
    ) -> Result<Self> {
        let weight = vb.get_with_hints((out_ch, in_ch, kernel, kernel), "weight", init)?;
        let bias = if bias {
            Some(vb.get_with_hints(out_ch, "bias", Init::Const(0.0))?)
        } else {
            None
        };
        Ok(Self {
            weight,
            bias,
            // "same" padding for odd kernels.
            padding: kernel / 2,
            stride,
        })
    }
}

impl Conv2d {
    /// In `Fused` mode, CPU convs use `cpu_conv`'s kernels (no backward);
    /// everything else uses candle's conv2d.
    pub fn forward(&self, xs: &Tensor, mode: OpsMode) -> Result<Tensor> {
        self.forward_fused(xs, false, None, mode)
    }

    /// A 1×1 conv of patch tokens (N, rows*cols, C) as the (N, C, rows, cols)
    /// map they form; `None` where the CPU kernel does not apply (other
    /// modes, devices or kernel sizes: the caller builds the map).
    pub fn forward_tokens(
        &self,
        tokens: &Tensor,
        rows: usize,
        cols: usize,
        mode: OpsMode,
    ) -> Result<Option<Tensor>> {
        if mode != OpsMode::Fused || self.stride != 1 {
            return Ok(None);
        }
        let ys = cpu_conv::tokens_conv1x1(tokens, &self.weight, self.bias.as_ref(), rows, cols)?;
        if let Some(ys) = &ys {
            let (out_ch, in_ch, _, _) = self.weight.dims4()?;
            let (n, _, h, w) = ys.dims4()?;
            count_flops(2 * (n * h * w * out_ch * in_ch) as u64);
        }
        Ok(ys)
    }

    /// `conv(resize(x, out_hw))` with the bilinear (align_corners) resize
    /// inside the conv's input copy; `None` where the CPU kernel does not
    /// apply (the caller resizes, then convolves).
    pub fn forward_resized(
        &self,
        xs: &Tensor,
        out_hw: (usize, usize),
        mode: OpsMode,
    ) -> Result<Option<Tensor>> {
        if mode != OpsMode::Fused || self.stride != 1 {
            return Ok(None);
        }
        let ys = cpu_conv::conv_same_resized(xs, &self.weight, self.bias.as_ref(), out_hw)?;
        if let Some(ys) = &ys {
            let (out_ch, in_ch, k, _) = self.weight.dims4()?;
            let (n, _, h, w) = ys.dims4()?;
            count_flops(2 * (n * h * w * out_ch * in_ch * k * k) as u64);
        }
        Ok(ys)
    }

    /// `conv(relu_input ? relu(x) : x) + residual`; on the CPU in `Fused`
    /// mode the ReLU and the add happen inside the conv kernel.
    pub fn forward_fused(
        &self,
        xs: &Tensor,
        relu_input: bool,
        residual: Option<&Tensor>,
        mode: OpsMode,
    ) -> Result<Tensor> {
        let (out_ch, in_ch, k, _) = self.weight.dims4()?;
        let fast = match (mode, self.stride) {
            (OpsMode::Fused, 1) => cpu_conv::conv_same_fused(
                xs,
                &self.weight,
                self.bias.as_ref(),
                relu_input,
                residual,
            )?,
            (OpsMode::Fused, stride) if !relu_input && residual.is_none() => {
                cpu_conv::conv3x3_strided(xs, &self.weight, self.bias.as_ref(), stride)?
            }
            _ => None,
        };
        let ys = match fast {
            Some(ys) => ys,
            None => {
                let xs = if relu_input { xs.relu()? } else { xs.clone() };
                let ys = if mode == OpsMode::Differentiable && self.stride == 1 {
                    conv_same_by_matmul(&xs, &self.weight)?
                } else {
                    xs.contiguous()?
                        .conv2d(&self.weight, self.padding, self.stride, 1, 1)?
                };
                let ys = match &self.bias {
                    Some(b) => channel_bias(&ys, b, 1)?,
                    None => ys,
                };
                match residual {
                    Some(r) => (ys + r)?,
                    None => ys,
                }
            }
        };
        let (n, _, h, w) = ys.dims4()?;
        count_flops(2 * (n * h * w * out_ch * in_ch * k * k) as u64);
        Ok(ys)
    }
}

/// Stride-1 "same" convolution (odd square kernel, no bias) as one matmul
/// of the weight against the input's shifted copies stacked along channels
/// (im2col: the `im2col` op on the CPU, pad/narrow/cat elsewhere). For
/// training: candle 0.11's conv2d backward runs the input gradient through
/// its direct conv_transpose2d kernel, which took about a third of a
/// training step; the backward of im2col and matmul is gemm and one pass.
pub fn conv_same_by_matmul(xs: &Tensor, weight: &Tensor) -> Result<Tensor> {
    let (n, in_ch, h, w) = xs.dims4()?;
    let (out_ch, weight_in, k, k_w) = weight.dims4()?;
    if weight_in != in_ch || k != k_w || k.is_multiple_of(2) {
        candle_core::bail!(
            "conv_same_by_matmul: weight {:?} for input {:?}",
            weight.dims(),
            xs.dims()
        );
    }
    let columns = if k == 1 {
        xs.reshape((n, in_ch, h * w))?
    } else if im2col::applies(xs) {
        im2col::im2col(xs, k)?
    } else {
        let pad = k / 2;
        let padded = xs
            .pad_with_zeros(2, pad, pad)?
            .pad_with_zeros(3, pad, pad)?;
        let mut shifted = Vec::with_capacity(k * k);
        for dy in 0..k {
            let rows = padded.narrow(2, dy, h)?;
            for dx in 0..k {
                shifted.push(rows.narrow(3, dx, w)?);
            }
        }
        // (n, k*k*in, h*w), channel index (dy*k + dx)*in + c.
        Tensor::cat(&shifted, 1)?.reshape((n, k * k * in_ch, h * w))?
    };
    // weight (out, in, dy, dx) -> (out, dy, dx, in) to match the columns.
    let kernel = weight
        .permute((0, 2, 3, 1))?
        .reshape((1, out_ch, k * k * in_ch))?;
    kernel
        .broadcast_as((n, out_ch, k * k * in_ch))?
        .matmul(&columns)?
        .reshape((n, out_ch, h, w))
}

/// Transposed convolution with kernel == stride (non-overlapping), as in
/// DPT's upsampling reassemble stages. Weight (in, out, k, k) as in PyTorch.
/// Computed as one gemm plus a pixel shuffle, which is exact for this case.
#[derive(Debug, Clone)]
pub struct PatchUpsample {
    weight: Tensor,
    bias: Tensor,
}

impl PatchUpsample {
    pub fn new(in_ch: usize, out_ch: usize, factor: usize, vb: VarBuilder) -> Result<Self> {
        let weight =
            vb.get_with_hints((in_ch, out_ch, factor, factor), "weight", conv_init(in_ch))?;
        let bias = vb.get_with_hints(out_ch, "bias", Init::Const(0.0))?;
        Ok(Self { weight, bias })
    }
}

impl PatchUpsample {
    /// In `Fused` mode on the CPU, `cpu_conv::patch_upsample` (no backward).
    pub fn forward(&self, xs: &Tensor, mode: OpsMode) -> Result<Tensor> {
        if mode == OpsMode::Fused {
            if let Some(ys) = cpu_conv::patch_upsample(xs, &self.weight, &self.bias)? {
                self.count(xs)?;
                return Ok(ys);
            }
        }
        self.forward_graph(xs)
    }

    fn count(&self, xs: &Tensor) -> Result<()> {
        let (in_ch, out_ch, k, _) = self.weight.dims4()?;
        let (n, _, h, w) = xs.dims4()?;
        count_flops(2 * (n * h * w * in_ch * out_ch * k * k) as u64);
        Ok(())
    }

    fn forward_graph(&self, xs: &Tensor) -> Result<Tensor> {
        let (in_ch, out_ch, k, _) = self.weight.dims4()?;
        let (n, _, h, w) = xs.dims4()?;
        self.count(xs)?;
        // (n*h*w, in) @ (in, out*k*k)
        let rows = xs.permute((0, 2, 3, 1))?.reshape((n * h * w, in_ch))?;
        let kernel = self.weight.reshape((in_ch, out_ch * k * k))?;
        let ys = rows.matmul(&kernel)?;
        // (n, h, w, out, k, k) -> (n, out, h, k, w, k)
        let ys = ys
            .reshape((n, h, w, out_ch, k, k))?
            .permute((0, 3, 1, 4, 2, 5))?
            .reshape((n, out_ch, h * k, w * k))?;
        channel_bias(&ys, &self.bias, 1)
    }
}

/// Two-layer MLP with GELU.
#[derive(Debug, Clone)]
pub struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    pub fn new(in_dim: usize, hidden: usize, out_dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc1: Linear::new(in_dim, hidden, vb.pp("fc1"))?,
            fc2: Linear::new(hidden, out_dim, vb.pp("fc2"))?,
        })
    }
}

impl Mlp {
    pub fn forward(&self, xs: &Tensor, mode: OpsMode) -> Result<Tensor> {
        self.forward_residual(xs, None, mode)
    }

    /// `residual + fc2(gelu(fc1(x)))`, the residual add fused into fc2.
    pub fn forward_residual(
        &self,
        xs: &Tensor,
        residual: Option<&Tensor>,
        mode: OpsMode,
    ) -> Result<Tensor> {
        let hidden = self.fc1.forward_with(xs, None, true, mode)?;
        self.fc2.forward_with(&hidden, residual, false, mode)
    }
}
