//! Layer norm over the last dim as one op with a backward pass, for training
//! on the CPU.
//!
//! candle_nn's `layer_norm_slow` is composed of broadcast ops; the gradients
//! of its weight and bias come from candle's reduce over the token axes,
//! which walks the gradient element by element with strided indexing (perf on
//! `rig3r train`: ~7% of a step in `reduce_op` under backward). Here the
//! forward is the inference row kernel and the backward is one pass over the
//! rows that recomputes each row's mean and variance and writes the input
//! gradient and partial weight and bias gradients at once.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::cpu_kernels::{self, contiguous_f32, dispatch};

/// Whether the CPU op runs for these tensors: f32 on the CPU, weight and
/// bias as long as the last dim.
pub fn applies(xs: &Tensor, weight: &Tensor, bias: &Tensor) -> bool {
    let dim = xs.dims().last().copied().unwrap_or(0);
    [xs, weight, bias]
        .iter()
        .all(|t| t.device().is_cpu() && t.dtype() == candle_core::DType::F32)
        && dim > 0
        && weight.dims() == [dim]
        && bias.dims() == [dim]
}

/// `(xs - mean) / sqrt(var + eps) * weight + bias` over the last dim,
/// differentiable in all three. Call where [`applies`] is true.
pub fn layer_norm(xs: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    xs.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        TrainableLayerNorm { eps: eps as f32 },
    )
}

struct TrainableLayerNorm {
    eps: f32,
}

impl CustomOp3 for TrainableLayerNorm {
    fn name(&self) -> &'static str {
        "rig3r-trainable-layer-norm"
    }

    fn cpu_fwd(
        &self,
        xs_storage: &CpuStorage,
        xs_layout: &Layout,
        weight_storage: &CpuStorage,
        weight_layout: &Layout,
        bias_storage: &CpuStorage,
        bias_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let xs = contiguous_f32(xs_storage, xs_layout, self.name())?;
        let weight = contiguous_f32(weight_storage, weight_layout, self.name())?;
        let bias = contiguous_f32(bias_storage, bias_layout, self.name())?;
        let dim = xs_layout.dims().last().copied().unwrap_or(0);
        if weight.len() != dim || bias.len() != dim || dim == 0 {
            candle_core::bail!(
                "{}: {} weights and {} biases for rows of {dim}",
                self.name(),
                weight.len(),
                bias.len()
            );
        }
        let out = cpu_kernels::layer_norm_rows(xs, weight, bias, self.eps);
        Ok((CpuStorage::F32(out), xs_layout.shape().clone()))
    }

    fn bwd(
        &self,
        xs: &Tensor,
        weight: &Tensor,
        _bias: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dim = weight.elem_count();
        let rows = xs.elem_count() / dim.max(1);
        // One (rows + 2, dim) buffer: the input gradient, then the weight's
        // and the bias's.
        let packed = xs.detach().apply_op3_no_bwd(
            &weight.detach(),
            &grad_res.contiguous()?,
            &LayerNormGrad { eps: self.eps },
        )?;
        let grad_xs = packed.narrow(0, 0, rows)?.reshape(xs.shape())?;
        let grad_weight = packed.narrow(0, rows, 1)?.reshape(dim)?;
        let grad_bias = packed.narrow(0, rows + 1, 1)?.reshape(dim)?;
        Ok((Some(grad_xs), Some(grad_weight), Some(grad_bias)))
    }
}

/// Gradients of the layer norm for (xs, weight, grad of the output), packed
/// as (rows + 2, dim): d xs, then d weight, then d bias.
struct LayerNormGrad {
    eps: f32,
}

/// Rows per parallel task: enough work to amortize a task, few enough
/// partial (weight, bias) sums to add up.
const ROWS_PER_TASK_ELEMENTS: usize = 16_384;

impl CustomOp3 for LayerNormGrad {
    fn name(&self) -> &'static str {
        "rig3r-layer-norm-grad"
    }

    fn cpu_fwd(
        &self,
        xs_storage: &CpuStorage,
        xs_layout: &Layout,
        weight_storage: &CpuStorage,
        weight_layout: &Layout,
        grad_storage: &CpuStorage,
        grad_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let xs = contiguous_f32(xs_storage, xs_layout, self.name())?;
        let weight = contiguous_f32(weight_storage, weight_layout, self.name())?;
        let grad = contiguous_f32(grad_storage, grad_layout, self.name())?;
        let dim = weight.len();
        if dim == 0 || xs.len() % dim != 0 || grad.len() != xs.len() {
            candle_core::bail!(
                "{}: {} values, {} gradients, rows of {dim}",
                self.name(),
                xs.len(),
                grad.len()
            );
        }
        let rows = xs.len() / dim;
        let mut out = vec![0f32; (rows + 2) * dim];
        let (grad_xs, grad_params) = out.split_at_mut(rows * dim);
        let chunk = (ROWS_PER_TASK_ELEMENTS / dim).max(1) * dim;
        // Partial weight and bias gradients per task in f64, so that the
        // order of the parallel sum barely shows.
        let sums = grad_xs
            .par_chunks_mut(chunk)
            .zip(xs.par_chunks(chunk))
            .zip(grad.par_chunks(chunk))
            .map(|((dx, x), dy)| {
                let mut partial = vec![0f64; 2 * dim];
                let mut scratch = vec![0f32; 2 * dim];
                for ((dx, x), dy) in dx.chunks_mut(dim).zip(x.chunks(dim)).zip(dy.chunks(dim)) {
                    layer_norm_grad_row(x, weight, dy, self.eps, dx, &mut scratch);
                    for (p, &s) in partial.iter_mut().zip(&scratch) {
                        *p += s as f64;
                    }
                }
                partial
            })
            .reduce(
                || vec![0f64; 2 * dim],
                |mut a, b| {
                    a.iter_mut().zip(&b).for_each(|(x, y)| *x += y);
                    a
                },
            );
        for (g, s) in grad_params.iter_mut().zip(&sums) {
            *g = *s as f32;
        }
        Ok((CpuStorage::F32(out), Shape::from((rows + 2, dim))))
    }
}

/// One row: `dx` gets the input gradient, `params` (2 * dim) this row's
/// weight gradient (dy * x_hat) and bias gradient (dy).
#[inline(always)]
fn layer_norm_grad_row_body(
    x: &[f32],
    weight: &[f32],
    dy: &[f32],
    eps: f32,
    dx: &mut [f32],
    params: &mut [f32],
) {
    let n = x.len() as f32;
    // Mean and variance as the forward computes them (two passes).
    let mean = x.iter().sum::<f32>() / n;
    let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
    let inv_std = 1.0 / (var + eps).sqrt();
    let (grad_weight, grad_bias) = params.split_at_mut(x.len());
    let (mut sum_g, mut sum_g_xhat) = (0f32, 0f32);
    for ((((&v, &w), &d), gw), gb) in x
        .iter()
        .zip(weight)
        .zip(dy)
        .zip(grad_weight.iter_mut())
        .zip(grad_bias.iter_mut())
    {
        let x_hat = (v - mean) * inv_std;
        let g = d * w;
        sum_g += g;
        sum_g_xhat += g * x_hat;
        *gw = d * x_hat;
        *gb = d;
    }
    let (mean_g, mean_g_xhat) = (sum_g / n, sum_g_xhat / n);
    for (((o, &v), &w), &d) in dx.iter_mut().zip(x).zip(weight).zip(dy) {
        let x_hat = (v - mean) * inv_std;
        *o = inv_std * (d * w - mean_g - x_hat * mean_g_xhat);
    }
}

dispatch!(
    layer_norm_grad_row,
    layer_norm_grad_row_body,
    (x: &[f32], weight: &[f32], dy: &[f32], eps: f32, dx: &mut [f32], params: &mut [f32])
);

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor, Var};

    use super::*;
    use crate::model::test_util::max_abs_diff;

    fn values(len: usize, seed: u32, offset: f32) -> Vec<f32> {
        (0..len)
            .map(|i| {
                let h = (i as u32).wrapping_mul(2_654_435_761).wrapping_add(seed);
                ((h >> 8) % 2000) as f32 / 1000.0 - 1.0 + offset
            })
            .collect()
    }

    #[test]
    fn matches_layer_norm_slow_and_its_gradients() {
        let device = Device::Cpu;
        // Token rows of the small model, a short odd row, many rows.
        for dims in [vec![2, 7, 128], vec![3, 5, 24], vec![4096, 16]] {
            let dim = *dims.last().expect("dims");
            let len: usize = dims.iter().product();
            // An offset mean and an uneven scale, as activations have.
            let xs = Var::from_vec(values(len, 1, 0.3), dims.as_slice(), &device).expect("xs");
            let weight = Var::from_vec(values(dim, 2, 1.0), dim, &device).expect("weight");
            let bias = Var::from_vec(values(dim, 3, 0.0), dim, &device).expect("bias");
            // A probe that weights every output differently, so that every
            // gradient term shows.
            let probe =
                Tensor::from_vec(values(len, 4, 0.0), dims.as_slice(), &device).expect("probe");
            assert!(applies(&xs, &weight, &bias));
            let ours = layer_norm(&xs, &weight, &bias, 1e-6).expect("ours");
            let reference =
                candle_nn::ops::layer_norm_slow(&xs, &weight, &bias, 1e-6).expect("reference");
            assert!(max_abs_diff(&ours, &reference) < 1e-5, "{dims:?}");

            let grads = |ys: &Tensor| {
                let loss = (ys * &probe).and_then(|p| p.sum_all()).expect("loss");
                let store = loss.backward().expect("backward");
                [xs.as_tensor(), weight.as_tensor(), bias.as_tensor()]
                    .map(|v| store.get(v).expect("gradient").clone())
            };
            let got = grads(&ours);
            let want = grads(&reference);
            for (name, (g, w)) in ["xs", "weight", "bias"].iter().zip(got.iter().zip(&want)) {
                let scale = w
                    .abs()
                    .and_then(|a| a.flatten_all()?.max(0)?.to_scalar::<f32>())
                    .expect("scale")
                    .max(1.0);
                let diff = max_abs_diff(g, w);
                assert!(
                    diff < 1e-4 * scale,
                    "{dims:?} {name}: {diff} (scale {scale})"
                );
            }
        }
    }

    #[test]
    fn does_not_apply_to_other_shapes_or_dtypes() {
        let device = Device::Cpu;
        let xs = Tensor::zeros((2, 3, 8), candle_core::DType::F32, &device).expect("xs");
        let w8 = Tensor::ones(8, candle_core::DType::F32, &device).expect("w");
        let w4 = Tensor::ones(4, candle_core::DType::F32, &device).expect("w");
        assert!(applies(&xs, &w8, &w8));
        assert!(!applies(&xs, &w4, &w8));
        assert!(!applies(&xs, &w8, &w4));
        let half = xs.to_dtype(candle_core::DType::F16).expect("f16");
        assert!(!applies(&half, &w8, &w8));
    }
}
