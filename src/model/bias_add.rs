//! Per-channel bias add as one op with a backward pass, for training on the
//! CPU.
//!
//! `broadcast_add` of a bias gets its gradient from candle's reduce over
//! the broadcast axes, which for every axis but the last walks the gradient
//! element by element with strided indexing: about 15% of a training step,
//! mostly the DPT convs' and the linears' biases. Here the gradient is a
//! sum of contiguous runs.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::cpu_kernels::contiguous_f32;

/// Whether the CPU op runs for `xs` and `bias` on `axis`.
pub fn applies(xs: &Tensor, bias: &Tensor, axis: usize) -> bool {
    xs.device().is_cpu()
        && bias.device().is_cpu()
        && xs.dtype() == candle_core::DType::F32
        && bias.dtype() == candle_core::DType::F32
        && axis < xs.rank()
        && bias.dims() == [xs.dims()[axis]]
}

/// `xs + bias` with `bias` (C) along `axis` of `xs` (C = `xs.dims()[axis]`);
/// differentiable in both. Call where [`applies`] is true.
pub fn add_bias(xs: &Tensor, bias: &Tensor, axis: usize) -> Result<Tensor> {
    xs.contiguous()?
        .apply_op2(&bias.contiguous()?, BiasAdd { axis })
}

/// (outer, channels, inner) of `dims` split at `axis`.
fn split(dims: &[usize], axis: usize) -> (usize, usize, usize) {
    let outer = dims[..axis].iter().product();
    let inner = dims[axis + 1..].iter().product();
    (outer, dims[axis], inner)
}

struct BiasAdd {
    axis: usize,
}

impl CustomOp2 for BiasAdd {
    fn name(&self) -> &'static str {
        "rig3r-bias-add"
    }

    fn cpu_fwd(
        &self,
        xs_storage: &CpuStorage,
        xs_layout: &Layout,
        bias_storage: &CpuStorage,
        bias_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let xs = contiguous_f32(xs_storage, xs_layout, self.name())?;
        let bias = contiguous_f32(bias_storage, bias_layout, self.name())?;
        let (_, channels, inner) = split(xs_layout.dims(), self.axis);
        if bias.len() != channels {
            candle_core::bail!(
                "{}: {} biases for {channels} channels",
                self.name(),
                bias.len()
            );
        }
        let mut out = xs.to_vec();
        let block = (channels * inner).max(1);
        out.par_chunks_mut(block).for_each(|block| {
            for (run, &b) in block.chunks_mut(inner.max(1)).zip(bias) {
                run.iter_mut().for_each(|v| *v += b);
            }
        });
        Ok((CpuStorage::F32(out), xs_layout.shape().clone()))
    }

    fn bwd(
        &self,
        _xs: &Tensor,
        _bias: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let bias_grad = grad_res
            .contiguous()?
            .apply_op1_no_bwd(&ChannelSum { axis: self.axis })?;
        Ok((Some(grad_res.clone()), Some(bias_grad)))
    }
}

/// Sum over every axis but `axis`: (..., C, ...) -> (C).
struct ChannelSum {
    axis: usize,
}

impl CustomOp1 for ChannelSum {
    fn name(&self) -> &'static str {
        "rig3r-channel-sum"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let values = contiguous_f32(storage, layout, self.name())?;
        let (_, channels, inner) = split(layout.dims(), self.axis);
        let block = (channels * inner).max(1);
        // Partial sums per run of outer blocks, in f64 so the order of the
        // parallel reduction barely shows.
        let blocks_per_task = (16_384 / block).max(1);
        let sums = values
            .par_chunks(block * blocks_per_task)
            .map(|blocks| {
                let mut partial = vec![0f64; channels];
                for block in blocks.chunks(block) {
                    for (sum, run) in partial.iter_mut().zip(block.chunks(inner.max(1))) {
                        *sum += run.iter().map(|&v| v as f64).sum::<f64>();
                    }
                }
                partial
            })
            .reduce(
                || vec![0f64; channels],
                |mut a, b| {
                    a.iter_mut().zip(&b).for_each(|(x, y)| *x += y);
                    a
                },
            );
        Ok((
            CpuStorage::F32(sums.into_iter().map(|s| s as f32).collect()),
            Shape::from(channels),
        ))
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor, Var};

    use super::*;
    use crate::model::test_util::max_abs_diff;

    #[test]
    fn matches_broadcast_add_and_its_gradients() {
        let device = Device::Cpu;
        // A conv map's channel axis, a linear's last axis, a large map.
        for (dims, axis) in [
            (vec![3, 4, 5, 6], 1),
            (vec![7, 9], 1),
            (vec![2, 16, 64, 64], 1),
            (vec![5, 3, 2], 0),
        ] {
            let len: usize = dims.iter().product();
            let channels = dims[axis];
            let xs = Var::from_vec(
                (0..len).map(|i| (i % 13) as f32 * 0.1).collect(),
                dims.as_slice(),
                &device,
            )
            .expect("xs");
            let bias = Var::from_vec(
                (0..channels).map(|i| i as f32 - 1.5).collect(),
                channels,
                &device,
            )
            .expect("bias");
            assert!(applies(xs.as_tensor(), bias.as_tensor(), axis));
            let ours = add_bias(xs.as_tensor(), bias.as_tensor(), axis).expect("ours");
            let mut shape = vec![1; dims.len()];
            shape[axis] = channels;
            let reference = xs
                .as_tensor()
                .broadcast_add(&bias.as_tensor().reshape(shape).expect("reshape"))
                .expect("reference");
            assert_eq!(max_abs_diff(&ours, &reference), 0.0);
            let probe = Tensor::from_vec(
                (0..len)
                    .map(|i| ((i * 7919) % 101) as f32 / 50.0 - 1.0)
                    .collect(),
                dims.as_slice(),
                &device,
            )
            .expect("probe");
            let grads = |ys: &Tensor| {
                (ys * &probe)
                    .and_then(|t| t.sum_all()?.backward())
                    .expect("backward")
            };
            let (ours, reference) = (grads(&ours), grads(&reference));
            for var in [&xs, &bias] {
                let a = ours.get(var.as_tensor()).expect("our gradient");
                let b = reference.get(var.as_tensor()).expect("reference gradient");
                let scale = max_abs_diff(b, &b.zeros_like().expect("zeros"));
                assert!(scale > 0.1);
                // candle's reference sums in f32: its error grows with
                // the number of values summed per channel.
                let summed = (len / channels) as f32;
                let diff = max_abs_diff(a, b);
                assert!(
                    diff <= 1e-7 * summed + 1e-6 * scale,
                    "{dims:?}: {diff} (scale {scale})"
                );
            }
        }
    }

    #[test]
    fn a_bias_of_the_wrong_length_does_not_apply() {
        let xs = Tensor::zeros((2, 3), candle_core::DType::F32, &Device::Cpu).expect("xs");
        let bias = Tensor::zeros(2, candle_core::DType::F32, &Device::Cpu).expect("bias");
        assert!(!applies(&xs, &bias, 1));
        assert!(!applies(&xs, &bias, 2));
    }
}
