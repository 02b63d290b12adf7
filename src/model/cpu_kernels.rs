//! Vectorized f32 CPU kernels for softmax and GELU (no backward: fused
//! inference mode only).
//!
//! candle 0.11 computes these element by element through libm `expf` /
//! `tanhf`, which were ~25% of a small-model forward. Here exp is a
//! branch-free polynomial that LLVM vectorizes, compiled for AVX-512 / AVX2
//! when the CPU has them (chosen at run time).

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// exp(x) for f32 with relative error ~2e-7 over the clamped range.
#[inline(always)]
fn fast_exp(x: f32) -> f32 {
    // exp(x) = 2^n * exp(r), n = round(x / ln 2), |r| <= ln2 / 2.
    let x = x.clamp(-87.0, 88.0);
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    // Adding 1.5 * 2^23 rounds to an integer held in the low mantissa bits;
    // avoids a float-to-int cast, which blocks vectorization.
    const ROUND: f32 = 12_582_912.0;
    let shifted = x.mul_add(LOG2E, ROUND);
    let n = shifted - ROUND;
    // ln 2 split in two for an exact-enough reduction.
    let r = n.mul_add(-0.693_359_4, x);
    let r = n.mul_add(2.121_944_4e-4, r);
    // Degree-6 Taylor/minimax polynomial of exp on [-ln2/2, ln2/2].
    let p: f32 = 1.0 / 720.0;
    let p = p.mul_add(r, 1.0 / 120.0);
    let p = p.mul_add(r, 1.0 / 24.0);
    let p = p.mul_add(r, 1.0 / 6.0);
    let p = p.mul_add(r, 0.5);
    let p = p.mul_add(r, 1.0);
    let p = p.mul_add(r, 1.0);
    // 2^n from the integer in the low mantissa bits of `shifted`.
    let bits = shifted.to_bits().wrapping_sub(ROUND.to_bits());
    let scale = f32::from_bits(bits.wrapping_add(127) << 23);
    p * scale
}

#[inline(always)]
fn softmax_row_body(row: &[f32], out: &mut [f32]) {
    // Max with 16 independent lanes so the loop vectorizes.
    let mut lanes = [f32::NEG_INFINITY; 16];
    let chunks = row.chunks_exact(16);
    let tail = chunks.remainder();
    for chunk in chunks {
        for (m, &v) in lanes.iter_mut().zip(chunk) {
            *m = if v > *m { v } else { *m };
        }
    }
    let mut max = tail
        .iter()
        .fold(f32::NEG_INFINITY, |m, &v| if v > m { v } else { m });
    for m in lanes {
        max = if m > max { m } else { max };
    }
    let mut sums = [0f32; 16];
    let mut out_chunks = out.chunks_exact_mut(16);
    for (o, chunk) in (&mut out_chunks).zip(row.chunks_exact(16)) {
        for ((o, &v), s) in o.iter_mut().zip(chunk).zip(sums.iter_mut()) {
            let e = fast_exp(v - max);
            *o = e;
            *s += e;
        }
    }
    let mut sum: f32 = sums.iter().sum();
    for (o, &v) in out_chunks.into_remainder().iter_mut().zip(tail) {
        let e = fast_exp(v - max);
        *o = e;
        sum += e;
    }
    let inv = 1.0 / sum;
    for o in out.iter_mut() {
        *o *= inv;
    }
}

/// tanh-approximated GELU, written as `x * sigmoid(2u)`,
/// `u = sqrt(2/pi) (x + 0.044715 x^3)`: equal to `0.5 x (1 + tanh u)`.
#[inline(always)]
fn gelu_body(input: &[f32], out: &mut [f32]) {
    const TWO_SQRT_2_OVER_PI: f32 = 2.0 * 0.797_884_6;
    for (o, &x) in out.iter_mut().zip(input) {
        let two_u = TWO_SQRT_2_OVER_PI * x * (0.044_715 * x).mul_add(x, 1.0);
        *o = x / (1.0 + fast_exp(-two_u));
    }
}

/// Instantiates `body` for AVX-512 and AVX2 and picks one at run time.
macro_rules! dispatch {
    ($name:ident, $body:ident) => {
        fn $name(input: &[f32], out: &mut [f32]) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx2,fma")]
                unsafe fn avx512(input: &[f32], out: &mut [f32]) {
                    $body(input, out)
                }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2(input: &[f32], out: &mut [f32]) {
                    $body(input, out)
                }
                if is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU supports the enabled features (checked above).
                    return unsafe { avx512(input, out) };
                }
                if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                    // SAFETY: as above.
                    return unsafe { avx2(input, out) };
                }
            }
            $body(input, out)
        }
    };
}

dispatch!(softmax_row, softmax_row_body);
dispatch!(gelu_slice, gelu_body);

/// Contiguous f32 values of a CPU storage, or an error.
fn contiguous_f32<'a>(storage: &'a CpuStorage, layout: &Layout, op: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(values) = storage else {
        candle_core::bail!("{op}: only f32 is supported");
    };
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&values[start..end]),
        None => candle_core::bail!("{op}: input must be contiguous"),
    }
}

struct SoftmaxLastDim;

impl CustomOp1 for SoftmaxLastDim {
    fn name(&self) -> &'static str {
        "rig3r-softmax-last-dim"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let input = contiguous_f32(storage, layout, self.name())?;
        let row_len = layout.dims().last().copied().unwrap_or(1).max(1);
        let mut out = vec![0f32; input.len()];
        // Rows in parallel, a few hundred at a time to amortize scheduling.
        let rows_per_task = (16_384 / row_len).max(1);
        out.par_chunks_mut(row_len * rows_per_task)
            .zip(input.par_chunks(row_len * rows_per_task))
            .for_each(|(o, i)| {
                for (o, i) in o.chunks_mut(row_len).zip(i.chunks(row_len)) {
                    softmax_row(i, o);
                }
            });
        Ok((CpuStorage::F32(out), layout.shape().clone()))
    }
}

struct Gelu;

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "rig3r-gelu"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let input = contiguous_f32(storage, layout, self.name())?;
        let mut out = vec![0f32; input.len()];
        out.par_chunks_mut(16_384)
            .zip(input.par_chunks(16_384))
            .for_each(|(o, i)| gelu_slice(i, o));
        Ok((CpuStorage::F32(out), layout.shape().clone()))
    }
}

/// Whether the vectorized CPU kernels apply to `xs`.
fn applies(xs: &Tensor) -> bool {
    xs.device().is_cpu() && xs.dtype() == candle_core::DType::F32
}

/// Softmax over the last dim; `None` where the CPU kernel does not apply.
pub fn softmax_last_dim(xs: &Tensor) -> Result<Option<Tensor>> {
    if !applies(xs) {
        return Ok(None);
    }
    xs.contiguous()?.apply_op1_no_bwd(&SoftmaxLastDim).map(Some)
}

/// tanh-approximated GELU; `None` where the CPU kernel does not apply.
pub fn gelu(xs: &Tensor) -> Result<Option<Tensor>> {
    if !applies(xs) {
        return Ok(None);
    }
    xs.contiguous()?.apply_op1_no_bwd(&Gelu).map(Some)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn fast_exp_is_accurate() {
        for i in -8700..=8800 {
            let x = i as f32 * 0.01;
            let (got, want) = (fast_exp(x), x.exp());
            assert!(
                ((got - want) / want).abs() < 1e-6,
                "exp({x}): {got} vs {want}"
            );
        }
    }

    #[test]
    fn kernels_match_candle() {
        let values: Vec<f32> = (0..3 * 37)
            .map(|i| ((i * 7919) % 113) as f32 / 9.0 - 6.0)
            .collect();
        let xs = Tensor::from_vec(values, (3, 37), &Device::Cpu).expect("xs");
        let diff = |a: Tensor, b: Tensor| {
            (a - b)
                .and_then(|d| d.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>())
                .expect("diff")
        };
        let softmax = softmax_last_dim(&xs).expect("softmax").expect("cpu");
        let reference = candle_nn::ops::softmax_last_dim(&xs).expect("candle");
        assert!(diff(softmax, reference) < 1e-6);
        let gelu_out = gelu(&xs).expect("gelu").expect("cpu");
        let reference = xs.gelu().expect("candle gelu");
        assert!(diff(gelu_out, reference) < 1e-5);
    }
}
