//! Self-attention from the fused qkv projection as one op with a backward
//! pass, for training on the CPU.
//!
//! Composed of candle primitives, attention's softmax is five passes over
//! the (heads, T, T) scores forward and about a dozen backward, each op
//! recording its own graph node. Here the forward is the inference kernel
//! (`cpu_kernels::attention_from_qkv`) and the backward recomputes the
//! probabilities and applies the softmax gradient directly:
//! `dV = P^T dO`, `dS = P * (dO V^T - rowsum(dO * O))`, `dQ = dS K / sqrt(d)`,
//! `dK = dS^T Q / sqrt(d)`: five gemms and two passes over the scores.

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor, D};

use super::cpu_kernels;

/// Largest (batch, heads, T, T) score tensor the backward materializes;
/// above it `applies` is false and the composed path (which chunks queries)
/// runs instead.
const SCORE_BUDGET_BYTES: usize = 256 << 20;

/// Whether [`attention`] runs for this qkv (B, T, 3D) on this device.
pub fn applies(qkv: &Tensor, heads: usize) -> bool {
    let Ok((batch, tokens, three_dim)) = qkv.dims3() else {
        return false;
    };
    qkv.device().is_cpu()
        && qkv.dtype() == candle_core::DType::F32
        && heads > 0
        && three_dim.is_multiple_of(3 * heads)
        && batch * heads * tokens * tokens * 4 <= SCORE_BUDGET_BYTES
}

/// softmax(Q K^T / sqrt(d)) V with heads concatenated, (B, T, D), from qkv
/// (B, T, 3D) laid out `[q | k | v]` per token; differentiable. Call where
/// [`applies`] is true.
pub fn attention(qkv: &Tensor, heads: usize) -> Result<Tensor> {
    qkv.contiguous()?.apply_op1(TrainableAttention { heads })
}

struct TrainableAttention {
    heads: usize,
}

impl CustomOp1 for TrainableAttention {
    fn name(&self) -> &'static str {
        "rig3r-trainable-attention"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (batch, tokens, three_dim) = layout.shape().dims3()?;
        let input = cpu_kernels::contiguous_f32(storage, layout, self.name())?;
        let out = cpu_kernels::attention_on_slice(
            input,
            batch,
            tokens,
            self.heads,
            cpu_kernels::AttentionPath::Auto,
        );
        Ok((
            CpuStorage::F32(out),
            Shape::from((batch, tokens, three_dim / 3)),
        ))
    }

    fn bwd(&self, qkv: &Tensor, out: &Tensor, grad_out: &Tensor) -> Result<Option<Tensor>> {
        let (batch, tokens, three_dim) = qkv.dims3()?;
        let dim = three_dim / 3;
        let heads = self.heads;
        let head_dim = dim / heads;
        let scale = 1.0 / (head_dim as f64).sqrt();
        // (B, T, 3, H, hd) -> (3, B, H, T, hd)
        let split = qkv
            .detach()
            .reshape((batch, tokens, 3, heads, head_dim))?
            .permute((2, 0, 3, 1, 4))?
            .contiguous()?;
        let q = (split.get(0)? * scale)?;
        let k = split.get(1)?;
        let v = split.get(2)?;
        let per_head = |xs: &Tensor| -> Result<Tensor> {
            xs.reshape((batch, tokens, heads, head_dim))?
                .transpose(1, 2)?
                .contiguous()
        };
        let d_out = per_head(grad_out)?;
        let out = per_head(&out.detach())?;
        let scores = q.matmul(&k.t()?)?;
        let probs = match cpu_kernels::softmax_last_dim(&scores)? {
            Some(probs) => probs,
            None => candle_nn::ops::softmax_last_dim(&scores)?,
        };
        let d_v = probs.t()?.matmul(&d_out)?;
        let row_dot = (&d_out * &out)?.sum_keepdim(D::Minus1)?;
        let d_scores = (probs * d_out.matmul(&v.t()?)?.broadcast_sub(&row_dot)?)?;
        let d_q = (d_scores.matmul(&k)? * scale)?;
        // q is already scaled.
        let d_k = d_scores.t()?.matmul(&q)?;
        // (3, B, H, T, hd) -> (B, T, 3, H, hd), the layout of qkv.
        let grad = Tensor::stack(&[d_q, d_k, d_v], 0)?
            .permute((1, 3, 0, 2, 4))?
            .reshape((batch, tokens, three_dim))?;
        Ok(Some(grad))
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor, Var};

    use super::*;
    use crate::model::ops::{self, OpsMode};
    use crate::model::test_util::max_abs_diff;

    /// The composed reference: split heads, `ops::attention`, merge.
    fn composed(qkv: &Tensor, heads: usize) -> Tensor {
        let (batch, tokens, three_dim) = qkv.dims3().expect("dims");
        let dim = three_dim / 3;
        let split = qkv
            .reshape((batch, tokens, 3, heads, dim / heads))
            .and_then(|t| t.permute((2, 0, 3, 1, 4)))
            .and_then(|t| t.contiguous())
            .expect("split");
        let part = |i| split.get(i).expect("part");
        ops::attention(&part(0), &part(1), &part(2), OpsMode::Differentiable)
            .and_then(|t| t.transpose(1, 2))
            .and_then(|t| t.reshape((batch, tokens, dim)))
            .expect("attention")
    }

    #[test]
    fn matches_the_composed_attention_and_its_gradient() {
        let device = Device::Cpu;
        // 300 tokens run the flash kernel where AVX-512 is present, 40 the
        // gemm path; head sizes 32 and 8.
        for (batch, tokens, heads, head_dim) in [(1, 300, 4, 32), (3, 40, 2, 8)] {
            let three_dim = 3 * heads * head_dim;
            let len = batch * tokens * three_dim;
            let values: Vec<f32> = (0..len)
                .map(|i| ((i * 7919 % 1013) as f32 / 1013.0 - 0.5) * 2.0)
                .collect();
            let qkv = Var::from_vec(values, (batch, tokens, three_dim), &device).expect("qkv");
            assert!(applies(qkv.as_tensor(), heads));
            let ours = attention(qkv.as_tensor(), heads).expect("ours");
            let reference = composed(qkv.as_tensor(), heads);
            assert!(max_abs_diff(&ours, &reference) < 1e-5, "outputs differ");
            let probe: Vec<f32> = (0..ours.elem_count())
                .map(|i| (i * 104_729 % 997) as f32 / 997.0 - 0.5)
                .collect();
            let probe = Tensor::from_vec(probe, ours.dims(), &device).expect("probe");
            let grad_of = |ys: Tensor| {
                let grads = (ys * &probe)
                    .and_then(|t| t.sum_all())
                    .and_then(|t| t.backward())
                    .expect("backward");
                grads.get(qkv.as_tensor()).expect("gradient").clone()
            };
            let ours = grad_of(ours);
            let reference = grad_of(reference);
            let scale = max_abs_diff(&reference, &reference.zeros_like().expect("zeros"));
            assert!(scale > 1e-3, "the probe gives a non-trivial gradient");
            assert!(
                max_abs_diff(&ours, &reference) < 1e-4 * scale.max(1.0),
                "gradients differ: {} (scale {scale})",
                max_abs_diff(&ours, &reference)
            );
        }
    }

    #[test]
    fn does_not_apply_past_its_memory_budget_or_to_bad_shapes() {
        let device = Device::Cpu;
        let big = Tensor::zeros((4, 8192, 3 * 64), candle_core::DType::F32, &device).expect("qkv");
        assert!(!applies(&big, 2));
        let odd = Tensor::zeros((1, 8, 10), candle_core::DType::F32, &device).expect("qkv");
        assert!(!applies(&odd, 2));
    }
}
