//! Vectorized f32 CPU kernels for softmax and GELU (no backward: fused
//! inference mode only).
//!
//! candle 0.11 computes these element by element through libm `expf` /
//! `tanhf`, which were ~25% of a small-model forward. Here exp is a
//! branch-free polynomial that LLVM vectorizes, compiled for AVX-512 / AVX2
//! when the CPU has them (chosen at run time).

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::linear_kernel::{self, PackedWeight};
use super::par_buffer::par_zeroed;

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

/// `row = exp(row - max row)`; returns the sum (softmax before the division).
#[inline(always)]
fn exp_row_body(row: &mut [f32]) -> f32 {
    // Max with 16 independent lanes so the loop vectorizes.
    let mut lanes = [f32::NEG_INFINITY; 16];
    let mut chunks = row.chunks_exact_mut(16);
    for chunk in &mut chunks {
        for (m, &v) in lanes.iter_mut().zip(chunk.iter()) {
            *m = if v > *m { v } else { *m };
        }
    }
    let tail = chunks.into_remainder();
    let mut max = tail
        .iter()
        .fold(f32::NEG_INFINITY, |m, &v| if v > m { v } else { m });
    for m in lanes {
        max = if m > max { m } else { max };
    }
    let mut sums = [0f32; 16];
    let mut chunks = row.chunks_exact_mut(16);
    for chunk in &mut chunks {
        for (v, s) in chunk.iter_mut().zip(sums.iter_mut()) {
            *v = fast_exp(*v - max);
            *s += *v;
        }
    }
    let mut sum: f32 = sums.iter().sum();
    for v in chunks.into_remainder() {
        *v = fast_exp(*v - max);
        sum += *v;
    }
    sum
}

#[inline(always)]
fn softmax_row_body(row: &mut [f32]) {
    let inv = 1.0 / exp_row_body(row);
    for v in row.iter_mut() {
        *v *= inv;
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

/// `out = grad * d gelu(x) / dx` for the form in [`gelu_body`]: with
/// `s = sigmoid(2u)`, `d(x s)/dx = s + x s (1 - s) 2u'`.
#[inline(always)]
fn gelu_grad_body(input: &[f32], grad: &[f32], out: &mut [f32]) {
    const TWO_SQRT_2_OVER_PI: f32 = 2.0 * 0.797_884_6;
    for ((o, &x), &g) in out.iter_mut().zip(input).zip(grad) {
        let two_u = TWO_SQRT_2_OVER_PI * x * (0.044_715 * x).mul_add(x, 1.0);
        let s = 1.0 / (1.0 + fast_exp(-two_u));
        let two_du = TWO_SQRT_2_OVER_PI * (3.0 * 0.044_715 * x).mul_add(x, 1.0);
        *o = g * (x * s * (1.0 - s)).mul_add(two_du, s);
    }
}

/// Instantiates `body` for AVX-512 and AVX2 and picks one at run time.
macro_rules! dispatch {
    ($name:ident, $body:ident, ($($arg:ident: $ty:ty),*)) => {
        dispatch!($name, $body, ($($arg: $ty),*) -> ());
    };
    ($name:ident, $body:ident, ($($arg:ident: $ty:ty),*) -> $ret:ty) => {
        fn $name($($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx2,fma")]
                unsafe fn avx512($($arg: $ty),*) -> $ret {
                    $body($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) -> $ret {
                    $body($($arg),*)
                }
                if is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU supports the enabled features (checked above).
                    return unsafe { avx512($($arg),*) };
                }
                if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                    // SAFETY: as above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            $body($($arg),*)
        }
    };
}

// Sibling modules (the training ops) build their row kernels with it too.
pub(super) use dispatch;

dispatch!(softmax_row, softmax_row_body, (row: &mut [f32]));
dispatch!(exp_row, exp_row_body, (row: &mut [f32]) -> f32);
dispatch!(gelu_slice, gelu_body, (input: &[f32], out: &mut [f32]));
dispatch!(gelu_grad_slice, gelu_grad_body, (input: &[f32], grad: &[f32], out: &mut [f32]));

/// Contiguous f32 values of a CPU storage, or an error.
pub(super) fn contiguous_f32<'a>(
    storage: &'a CpuStorage,
    layout: &Layout,
    op: &str,
) -> Result<&'a [f32]> {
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
        let mut out = input.to_vec();
        // Rows in parallel, a few hundred at a time to amortize scheduling.
        let rows_per_task = (16_384 / row_len).max(1);
        out.par_chunks_mut(row_len * rows_per_task)
            .for_each(|rows| rows.chunks_mut(row_len).for_each(softmax_row));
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
        let out = par_zeroed(input.len(), 16_384, |index, o| {
            gelu_slice(&input[index * 16_384..][..o.len()], o)
        });
        Ok((CpuStorage::F32(out), layout.shape().clone()))
    }
}

/// GELU with a backward pass (for training): the forward kernel of
/// [`Gelu`], the gradient in one pass ([`GeluGrad`]). candle's own GELU
/// backward is about ten tensor ops, powf and tanh among them.
struct TrainableGelu;

impl CustomOp1 for TrainableGelu {
    fn name(&self) -> &'static str {
        "rig3r-trainable-gelu"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        Gelu.cpu_fwd(storage, layout)
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        arg.detach()
            .contiguous()?
            .apply_op2_no_bwd(&grad_res.contiguous()?, &GeluGrad)
            .map(Some)
    }
}

/// `(x, grad) -> grad * gelu'(x)`.
struct GeluGrad;

impl CustomOp2 for GeluGrad {
    fn name(&self) -> &'static str {
        "rig3r-gelu-grad"
    }

    fn cpu_fwd(
        &self,
        input_storage: &CpuStorage,
        input_layout: &Layout,
        grad_storage: &CpuStorage,
        grad_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        if input_layout.shape() != grad_layout.shape() {
            candle_core::bail!("{}: input and gradient shapes differ", self.name());
        }
        let input = contiguous_f32(input_storage, input_layout, self.name())?;
        let grad = contiguous_f32(grad_storage, grad_layout, self.name())?;
        let out = par_zeroed(input.len(), 16_384, |index, o| {
            let start = index * 16_384;
            gelu_grad_slice(&input[start..][..o.len()], &grad[start..][..o.len()], o)
        });
        Ok((CpuStorage::F32(out), input_layout.shape().clone()))
    }
}

/// Differentiable tanh-approximated GELU; `None` where the CPU kernel does
/// not apply.
pub fn trainable_gelu(xs: &Tensor) -> Result<Option<Tensor>> {
    if !applies(xs) {
        return Ok(None);
    }
    xs.contiguous()?.apply_op1(TrainableGelu).map(Some)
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

/// Raw output pointer shared by attention tasks that write disjoint parts.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: each task writes a distinct (batch, head, query block) region.
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

/// Queries per attention task: the (block x T) score buffer stays in L2.
const QUERY_BLOCK: usize = 128;

/// Multi-head self-attention straight from the fused qkv projection.
///
/// `qkv`: (B, T, 3*D) with per token `[q | k | v]`, each `heads` × `head_dim`
/// (the layout of `reshape(B, T, 3, heads, head_dim)`). Returns (B, T, D),
/// heads concatenated. Per (batch, head, query block) it computes the score
/// block with one gemm (strided views of qkv, no copies), a softmax in
/// place, and one gemm into the output, so the (heads, T, T) score tensor is
/// never materialized. `None` where the CPU kernel does not apply.
pub fn attention_from_qkv(qkv: &Tensor, heads: usize) -> Result<Option<Tensor>> {
    attention_from_qkv_with(qkv, heads, AttentionPath::Auto)
}

/// Which attention kernel runs: the AVX-512 one (`flash_attention`) where it
/// handles the head size and pays at the token count, or either one always
/// (tests compare the two).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum AttentionPath {
    Auto,
    Gemm,
    Fused,
}

pub(super) fn attention_from_qkv_with(
    qkv: &Tensor,
    heads: usize,
    path: AttentionPath,
) -> Result<Option<Tensor>> {
    if !applies(qkv) {
        return Ok(None);
    }
    let (batch, tokens, three_dim) = qkv.dims3()?;
    let qkv = qkv.contiguous()?;
    let (storage, layout) = qkv.storage_and_layout();
    let candle_core::Storage::Cpu(cpu) = &*storage else {
        return Ok(None);
    };
    let input = contiguous_f32(cpu, layout, "rig3r-attention")?;
    let out = attention_on_slice(input, batch, tokens, heads, path);
    drop(storage);
    Ok(Some(Tensor::from_vec(
        out,
        (batch, tokens, three_dim / 3),
        qkv.device(),
    )?))
}

/// Attention over a contiguous (B, T, 3D) qkv buffer: the (B, T, D) output.
/// The slice-level entry lets a `CustomOp` forward run it on its input
/// storage without wrapping it in a tensor and copying the result back.
pub(super) fn attention_on_slice(
    input: &[f32],
    batch: usize,
    tokens: usize,
    heads: usize,
    path: AttentionPath,
) -> Vec<f32> {
    let three_dim = input.len() / (batch * tokens).max(1);
    let dim = three_dim / 3;
    let head_dim = dim / heads;
    let mut out = vec![0f32; batch * tokens * dim];
    #[cfg(target_arch = "x86_64")]
    {
        let fused = match path {
            AttentionPath::Auto => super::flash_attention::pays(tokens),
            AttentionPath::Gemm => false,
            AttentionPath::Fused => true,
        };
        if fused && super::flash_attention::handles(head_dim) {
            super::flash_attention::attention(input, batch, tokens, heads, head_dim, &mut out);
            return out;
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = path;
    let out_ptr = OutPtr(out.as_mut_ptr());
    let block = QUERY_BLOCK.min(tokens);
    let blocks = tokens.div_ceil(block);
    let scale = 1.0 / (head_dim as f32).sqrt();
    let row = three_dim as isize;
    (0..batch * heads * blocks).into_par_iter().for_each_init(
        || (vec![0f32; block * tokens], vec![0f32; block]),
        |(scores, sums), task| {
            let (bh, qb) = (task / blocks, task % blocks);
            let (b, h) = (bh / heads, bh % heads);
            let t0 = qb * block;
            let rows = block.min(tokens - t0);
            let base = b * tokens * three_dim + h * head_dim;
            let q = &input[base + t0 * three_dim..];
            let k = &input[base + dim..];
            let v = &input[base + 2 * dim..];
            // Rebinding makes the closure capture the whole Send wrapper, not
            // its raw-pointer field (edition-2021 disjoint capture).
            #[allow(clippy::redundant_locals)]
            let out_ptr = out_ptr;
            // SAFETY: q/k/v are strided views inside `input`: the last element
            // read is at row (tokens - 1) * 3D + head_dim - 1 past each start,
            // within the (B, T, 3D) buffer. `scores` holds rows x tokens. The
            // output region (rows of b, t0.., columns h*head_dim..+head_dim)
            // belongs to this task only.
            unsafe {
                // scores = scale * Q_block K^T: (rows x head_dim) (head_dim x T)
                gemm::gemm(
                    rows,
                    tokens,
                    head_dim,
                    scores.as_mut_ptr(),
                    1,
                    tokens as isize,
                    false,
                    q.as_ptr(),
                    1,
                    row,
                    k.as_ptr(),
                    row,
                    1,
                    0.0,
                    scale,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                );
                // Unnormalized: the division by each row's sum is applied to
                // the (rows x head_dim) output instead of the (rows x T) scores.
                for (score_row, sum) in scores[..rows * tokens]
                    .chunks_mut(tokens)
                    .zip(sums.iter_mut())
                {
                    *sum = exp_row(score_row);
                }
                // out_block = P V: (rows x T) (T x head_dim)
                let dst = out_ptr.0.add((b * tokens + t0) * dim + h * head_dim);
                gemm::gemm(
                    rows,
                    head_dim,
                    tokens,
                    dst,
                    1,
                    dim as isize,
                    false,
                    scores.as_ptr(),
                    1,
                    tokens as isize,
                    v.as_ptr(),
                    1,
                    row,
                    0.0,
                    1.0,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                );
                for (r, sum) in sums[..rows].iter().enumerate() {
                    let out_row = std::slice::from_raw_parts_mut(dst.add(r * dim), head_dim);
                    let inv = 1.0 / sum;
                    out_row.iter_mut().for_each(|v| *v *= inv);
                }
            }
        },
    );
    out
}

/// A read guard on a contiguous f32 CPU tensor's values.
pub struct CpuView<'a> {
    guard: candle_core::StorageRef<'a>,
    start: usize,
    end: usize,
}

impl CpuView<'_> {
    pub fn values(&self) -> &[f32] {
        match &*self.guard {
            candle_core::Storage::Cpu(CpuStorage::F32(v)) => &v[self.start..self.end],
            // `cpu_view` only builds views of f32 CPU storage.
            _ => &[],
        }
    }
}

/// A view of `t`'s values if it is a contiguous f32 CPU tensor.
pub fn cpu_view(t: &Tensor) -> Option<CpuView<'_>> {
    if !applies(t) {
        return None;
    }
    let (guard, layout) = t.storage_and_layout();
    let (start, end) = layout.contiguous_offsets()?;
    if !matches!(&*guard, candle_core::Storage::Cpu(CpuStorage::F32(_))) {
        return None;
    }
    Some(CpuView { guard, start, end })
}

/// `x W^T + b (+ residual)`, then optionally GELU, on f32 CPU tensors.
/// `x`: (.., in), `weight`: (out, in), `bias`: (out), `residual`: (.., out).
/// The output buffer starts as `residual + bias`, and one accumulating gemm
/// adds the product: no separate bias or residual pass, no zeroed matmul
/// output. Where `linear_kernel` handles the sizes it runs instead. `None`
/// where no CPU kernel applies.
pub fn linear(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    residual: Option<&Tensor>,
    apply_gelu: bool,
    packed: &PackedWeight,
) -> Result<Option<Tensor>> {
    linear_with(x, weight, bias, residual, apply_gelu, packed, true)
}

/// [`linear`], with the AVX-512 kernel allowed or not (`bench kernels`
/// times both paths).
pub(super) fn linear_with(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    residual: Option<&Tensor>,
    apply_gelu: bool,
    packed: &PackedWeight,
    allow_kernel: bool,
) -> Result<Option<Tensor>> {
    let (out_dim, in_dim) = weight.dims2()?;
    let mut dims = x.dims().to_vec();
    let rows = x.elem_count() / in_dim.max(1);
    if let Some(last) = dims.last_mut() {
        *last = out_dim;
    }
    let x = x.contiguous()?;
    let residual = match residual {
        Some(r) => Some(r.contiguous()?),
        None => None,
    };
    let (Some(xv), Some(wv), Some(bv)) = (cpu_view(&x), cpu_view(weight), cpu_view(bias)) else {
        return Ok(None);
    };
    let rv = match &residual {
        Some(r) => match cpu_view(r) {
            Some(view) => Some(view),
            None => return Ok(None),
        },
        None => None,
    };
    let (xs, ws, bs) = (xv.values(), wv.values(), bv.values());
    if xs.len() != rows * in_dim || ws.len() != out_dim * in_dim || bs.len() != out_dim {
        candle_core::bail!("linear: shapes do not match the weight ({out_dim}, {in_dim})");
    }
    if let Some(rv) = &rv {
        if rv.values().len() != rows * out_dim {
            candle_core::bail!(
                "linear: residual has {} values, expected {}",
                rv.values().len(),
                rows * out_dim
            );
        }
    }
    #[cfg(target_arch = "x86_64")]
    if allow_kernel && linear_kernel::handles(in_dim, out_dim) {
        let out = packed.with(ws, out_dim, in_dim, weight.is_variable(), |packed| {
            let ops = linear_kernel::LinearOperands {
                x: xs,
                packed,
                bias: bs,
                residual: rv.as_ref().map(|r| r.values()),
                rows,
                in_dim,
                out_dim,
            };
            linear_kernel::linear(&ops, |block| {
                if apply_gelu {
                    gelu_in_place(block)
                }
            })
        });
        drop((xv, wv, bv, rv));
        return Ok(Some(Tensor::from_vec(out, dims, x.device())?));
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (packed, allow_kernel);
    let rows_per_task = (16_384 / out_dim.max(1)).max(1);
    let chunk = rows_per_task * out_dim;
    let mut out = match &rv {
        Some(rv) => {
            let rs = rv.values();
            par_zeroed(rows * out_dim, chunk, |index, o| {
                let r = &rs[index * chunk..][..o.len()];
                for (o_row, r_row) in o.chunks_mut(out_dim).zip(r.chunks(out_dim)) {
                    for ((o, &r), &b) in o_row.iter_mut().zip(r_row).zip(bs) {
                        *o = r + b;
                    }
                }
            })
        }
        None => par_zeroed(rows * out_dim, chunk, |_, o| {
            for o_row in o.chunks_mut(out_dim) {
                o_row.copy_from_slice(bs);
            }
        }),
    };
    // SAFETY: dst is rows x out_dim row-major (`out`), lhs rows x in_dim
    // row-major (`xs`), rhs = W^T with W (out_dim, in_dim) row-major; lengths
    // checked above.
    unsafe {
        gemm::gemm(
            rows,
            out_dim,
            in_dim,
            out.as_mut_ptr(),
            1,
            out_dim as isize,
            true,
            xs.as_ptr(),
            1,
            in_dim as isize,
            ws.as_ptr(),
            in_dim as isize,
            1,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::Rayon(0),
        );
    }
    if apply_gelu {
        out.par_chunks_mut(16_384).for_each(gelu_in_place);
    }
    drop((xv, wv, bv, rv));
    Ok(Some(Tensor::from_vec(out, dims, x.device())?))
}

#[inline(always)]
fn layer_norm_row_body(row: &[f32], weight: &[f32], bias: &[f32], eps: f32, out: &mut [f32]) {
    let n = row.len() as f32;
    // Sums in 16 independent lanes: a single f32 accumulator is a chain of
    // dependent adds that does not vectorize (it was ~4% of a forward).
    let mut lanes = [0f32; 16];
    let mut chunks = row.chunks_exact(16);
    for chunk in &mut chunks {
        for (l, &v) in lanes.iter_mut().zip(chunk) {
            *l += v;
        }
    }
    let mean = (lanes.iter().sum::<f32>() + chunks.remainder().iter().sum::<f32>()) / n;
    let mut lanes = [0f32; 16];
    let mut chunks = row.chunks_exact(16);
    for chunk in &mut chunks {
        for (l, &v) in lanes.iter_mut().zip(chunk) {
            *l += (v - mean) * (v - mean);
        }
    }
    let tail: f32 = chunks
        .remainder()
        .iter()
        .map(|v| (v - mean) * (v - mean))
        .sum();
    let var = (lanes.iter().sum::<f32>() + tail) / n;
    let inv_std = 1.0 / (var + eps).sqrt();
    for (((o, &v), &w), &b) in out.iter_mut().zip(row).zip(weight).zip(bias) {
        *o = (v - mean) * inv_std * w + b;
    }
}

dispatch!(
    layer_norm_row,
    layer_norm_row_body,
    (row: &[f32], weight: &[f32], bias: &[f32], eps: f32, out: &mut [f32])
);

#[inline(always)]
fn gelu_in_place_body(values: &mut [f32]) {
    const TWO_SQRT_2_OVER_PI: f32 = 2.0 * 0.797_884_6;
    for v in values.iter_mut() {
        let x = *v;
        let two_u = TWO_SQRT_2_OVER_PI * x * (0.044_715 * x).mul_add(x, 1.0);
        *v = x / (1.0 + fast_exp(-two_u));
    }
}

dispatch!(gelu_in_place, gelu_in_place_body, (values: &mut [f32]));

/// Layer norm over the last dim (two-pass mean/variance, as candle's).
/// `None` where the CPU kernel does not apply.
pub fn layer_norm(xs: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Option<Tensor>> {
    let xs = xs.contiguous()?;
    let (Some(xv), Some(wv), Some(bv)) = (cpu_view(&xs), cpu_view(weight), cpu_view(bias)) else {
        return Ok(None);
    };
    let dim = xs.dims().last().copied().unwrap_or(1).max(1);
    let (x, w, b) = (xv.values(), wv.values(), bv.values());
    if w.len() != dim || b.len() != dim {
        candle_core::bail!("layer_norm: weight has {} values, rows have {dim}", w.len());
    }
    let out = layer_norm_rows(x, w, b, eps as f32);
    drop((xv, wv, bv));
    Ok(Some(Tensor::from_vec(out, xs.dims(), xs.device())?))
}

/// Layer norm of each `weight.len()`-long row of `x`, in parallel chunks.
pub(super) fn layer_norm_rows(x: &[f32], weight: &[f32], bias: &[f32], eps: f32) -> Vec<f32> {
    let dim = weight.len().max(1);
    let chunk = (16_384 / dim).max(1) * dim;
    par_zeroed(x.len(), chunk, |index, o| {
        let i = &x[index * chunk..][..o.len()];
        for (o, i) in o.chunks_mut(dim).zip(i.chunks(dim)) {
            layer_norm_row(i, weight, bias, eps, o);
        }
    })
}

/// Mean over the token axis of (N, P, C) -> (N, C). candle's reduce over
/// a middle axis took ~0.7 ms per raymap head on (24, 64, 128). `None`
/// where the CPU kernel does not apply.
pub fn mean_tokens(tokens: &Tensor) -> Result<Option<Tensor>> {
    let (n, p, c) = tokens.dims3()?;
    let tokens = tokens.contiguous()?;
    let Some(view) = cpu_view(&tokens) else {
        return Ok(None);
    };
    let values = view.values();
    let scale = 1.0 / p.max(1) as f32;
    let means = par_zeroed(n * c, c.max(1), |frame, mean| {
        for token in values[frame * p * c..(frame + 1) * p * c].chunks_exact(c) {
            for (m, &v) in mean.iter_mut().zip(token) {
                *m += v;
            }
        }
        mean.iter_mut().for_each(|m| *m *= scale);
    });
    drop(view);
    Ok(Some(Tensor::from_vec(means, (n, c), tokens.device())?))
}

/// Point head output in one pass: the final conv's (N, 4, H, W) planes ->
/// pointmap (N, H, W, 3) and confidence (N, H, W) = 1 + exp(clamp(x, ±80)),
/// the same as permute + narrow + contiguous + clamp + exp + add, which as
/// separate candle ops took ~6 ms of a 24-frame small forward. `None`
/// where the CPU kernel does not apply.
pub fn assemble_pointmap(planes: &Tensor) -> Result<Option<(Tensor, Tensor)>> {
    let (n, channels, h, w) = planes.dims4()?;
    if channels != 4 {
        candle_core::bail!("point head: expected 4 output channels, got {channels}");
    }
    let Some(view) = cpu_view(planes) else {
        return Ok(None);
    };
    let values = view.values();
    let pixels = h * w;
    let points = par_zeroed(n * pixels * 3, pixels * 3, |frame, frame_points| {
        let frame_planes = &values[frame * 4 * pixels..][..3 * pixels];
        for (pixel, point) in frame_points.chunks_exact_mut(3).enumerate() {
            for (axis, value) in point.iter_mut().enumerate() {
                *value = frame_planes[axis * pixels + pixel];
            }
        }
    });
    let confidence = par_zeroed(n * pixels, pixels, |frame, frame_confidence| {
        let logits = &values[(frame * 4 + 3) * pixels..][..pixels];
        for (c, &x) in frame_confidence.iter_mut().zip(logits) {
            *c = 1.0 + fast_exp(x.clamp(-80.0, 80.0));
        }
    });
    drop(view);
    let device = planes.device();
    Ok(Some((
        Tensor::from_vec(points, (n, h, w, 3), device)?,
        Tensor::from_vec(confidence, (n, h, w), device)?,
    )))
}

/// Raymap head output in one pass: per-patch ray values (N, P, p*p*3) and
/// one centre per frame (N, 3) -> (N, H, W, 6) `[unit direction, centre]`,
/// the same as reshape + permute + normalize + broadcast + cat, which as
/// separate candle ops cost more than the head's matmuls. `None` where the
/// CPU kernel does not apply.
pub fn assemble_raymap(
    rays: &Tensor,
    centres: &Tensor,
    grid: (usize, usize),
    patch: usize,
) -> Result<Option<Tensor>> {
    let (n, patches, per_patch) = rays.dims3()?;
    let (rows, cols) = grid;
    if patches != rows * cols || per_patch != patch * patch * 3 || centres.dims() != [n, 3] {
        candle_core::bail!(
            "raymap head: rays {:?} and centres {:?} do not fit a {rows}x{cols} grid of {patch}-pixel patches",
            rays.dims(),
            centres.dims()
        );
    }
    let (Some(rays_view), Some(centres_view)) = (cpu_view(rays), cpu_view(centres)) else {
        return Ok(None);
    };
    let (ray_values, centre_values) = (rays_view.values(), centres_view.values());
    let (h, w) = (rows * patch, cols * patch);
    let out = par_zeroed(n * h * w * 6, h * w * 6, |frame, frame_out| {
        let centre = &centre_values[frame * 3..frame * 3 + 3];
        let frame_rays =
            &ray_values[frame * patches * per_patch..(frame + 1) * patches * per_patch];
        for y in 0..h {
            let (r, py) = (y / patch, y % patch);
            for x in 0..w {
                let (c, px) = (x / patch, x % patch);
                let at = (r * cols + c) * per_patch + (py * patch + px) * 3;
                let d = &frame_rays[at..at + 3];
                // Same epsilon as ops::normalize_last_dim.
                let norm = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2] + 1e-12).sqrt();
                let o = &mut frame_out[(y * w + x) * 6..(y * w + x + 1) * 6];
                o[0] = d[0] / norm;
                o[1] = d[1] / norm;
                o[2] = d[2] / norm;
                o[3..6].copy_from_slice(centre);
            }
        }
    });
    Ok(Some(Tensor::from_vec(out, (n, h, w, 6), rays.device())?))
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
    fn fused_attention_matches_the_gemm_path() {
        // (batch, tokens, heads, head_dim): key and query tails, one token,
        // several 192-key blocks, every head size the AVX-512 kernel takes,
        // and one it does not.
        for (batch, tokens, heads, head_dim) in [
            (2, 64, 4, 32),
            (1, 401, 2, 32),
            (1, 250, 1, 64),
            (2, 385, 1, 16),
            (1, 100, 2, 16),
            (1, 7, 1, 64),
            (1, 131, 3, 48),
            (2, 64, 2, 48),
            (3, 1, 2, 32),
            (1, 20, 2, 24),
        ] {
            let len = batch * tokens * 3 * heads * head_dim;
            // Large-range scores so the online softmax's max changes often.
            let values: Vec<f32> = (0..len)
                .map(|i| ((i * 7919 + 13) % 211) as f32 / 35.0 - 3.0)
                .collect();
            let qkv = Tensor::from_vec(values, (batch, tokens, 3 * heads * head_dim), &Device::Cpu)
                .expect("qkv");
            let fused = attention_from_qkv_with(&qkv, heads, AttentionPath::Fused)
                .expect("fused")
                .expect("cpu");
            let gemm = attention_from_qkv_with(&qkv, heads, AttentionPath::Gemm)
                .expect("gemm")
                .expect("cpu");
            let diff = (fused - gemm)
                .and_then(|d| d.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>())
                .expect("diff");
            assert!(
                diff < 5e-5, // O(1) outputs summed in f32 in different orders
                "({batch}, {tokens}, {heads}, {head_dim}): {diff}"
            );
        }
    }

    #[test]
    fn mean_tokens_matches_candle() {
        let values: Vec<f32> = (0..3 * 5 * 7)
            .map(|i| ((i * 7919) % 113) as f32 / 9.0 - 6.0)
            .collect();
        let tokens = Tensor::from_vec(values, (3, 5, 7), &Device::Cpu).expect("tokens");
        let ours = mean_tokens(&tokens).expect("mean").expect("cpu");
        let reference = tokens.mean(1).expect("candle");
        assert_eq!(ours.dims(), &[3, 7]);
        let diff = (ours - reference)
            .and_then(|d| d.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>())
            .expect("diff");
        assert!(diff < 1e-5, "{diff}");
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
        // Linear with residual and GELU, and layer norm, against candle:
        // 5 outputs take the gemm path, 64 the AVX-512 kernel (where the
        // CPU has it).
        for out_dim in [5, 64] {
            let w = Tensor::from_vec(
                (0..out_dim * 37)
                    .map(|i| ((i * 31) % 17) as f32 / 17.0 - 0.5)
                    .collect::<Vec<f32>>(),
                (out_dim, 37),
                &Device::Cpu,
            )
            .expect("w");
            let bias = Tensor::from_vec(
                (0..out_dim)
                    .map(|i| 0.1 * (i % 7) as f32 - 0.3)
                    .collect::<Vec<f32>>(),
                out_dim,
                &Device::Cpu,
            )
            .expect("b");
            let res =
                Tensor::ones((3, out_dim), candle_core::DType::F32, &Device::Cpu).expect("res");
            let packed = PackedWeight::default();
            for _ in 0..2 {
                // The second call reads the cached packed weight.
                let got = linear(&xs, &w, &bias, Some(&res), true, &packed)
                    .expect("linear")
                    .expect("cpu");
                let reference = xs
                    .matmul(&w.t().expect("t"))
                    .and_then(|y| y.broadcast_add(&bias)?.add(&res)?.gelu())
                    .expect("reference");
                assert!(diff(got, reference) < 1e-4, "{out_dim} outputs");
            }
        }
        let ln_w = Tensor::from_vec(
            (0..37).map(|i| i as f32 / 37.0).collect::<Vec<f32>>(),
            37,
            &Device::Cpu,
        )
        .expect("lnw");
        let ln_b = Tensor::from_vec(
            (0..37).map(|i| 0.5 - i as f32 / 37.0).collect::<Vec<f32>>(),
            37,
            &Device::Cpu,
        )
        .expect("lnb");
        let got = layer_norm(&xs, &ln_w, &ln_b, 1e-6)
            .expect("ln")
            .expect("cpu");
        let reference =
            candle_nn::ops::layer_norm_slow(&xs, &ln_w, &ln_b, 1e-6).expect("reference");
        assert!(diff(got, reference) < 1e-5);
        let gelu_out = gelu(&xs).expect("gelu").expect("cpu");
        let reference_gelu = xs.gelu().expect("candle gelu");
        assert!(diff(gelu_out, reference_gelu) < 1e-5);
        // Attention from a (B, T, 3D) qkv against the composed ops.
        let (b, t, heads, hd) = (2, 150, 3, 4);
        let values: Vec<f32> = (0..b * t * 3 * heads * hd)
            .map(|i| ((i * 7919) % 97) as f32 / 40.0 - 1.2)
            .collect();
        let qkv = Tensor::from_vec(values, (b, t, 3 * heads * hd), &Device::Cpu).expect("qkv");
        let split = qkv
            .reshape((b, t, 3, heads, hd))
            .and_then(|x| x.permute((2, 0, 3, 1, 4))?.contiguous())
            .expect("split");
        let (q, k, v) = (
            split.get(0).expect("q"),
            split.get(1).expect("k"),
            split.get(2).expect("v"),
        );
        let reference =
            crate::model::ops::attention(&q, &k, &v, crate::model::ops::OpsMode::Differentiable)
                .and_then(|o| o.transpose(1, 2)?.reshape((b, t, heads * hd)))
                .expect("reference");
        let got = attention_from_qkv(&qkv, heads)
            .expect("attention")
            .expect("cpu");
        assert!(diff(got, reference) < 1e-5);
        let gelu_out = gelu(&xs).expect("gelu").expect("cpu");
        let reference = xs.gelu().expect("candle gelu");
        assert!(diff(gelu_out, reference) < 1e-5);
    }

    #[test]
    fn trainable_gelu_matches_candle_gelu_and_its_gradient() {
        // Wide range (saturated tails too), odd length for the tails of
        // the vector loops and the parallel chunks.
        let len = 40_001;
        let values: Vec<f32> = (0..len)
            .map(|i| (i as f32 / len as f32 - 0.5) * 16.0)
            .collect();
        let xs = candle_core::Var::from_vec(values, len, &Device::Cpu).expect("xs");
        let probe: Vec<f32> = (0..len)
            .map(|i| ((i * 7919) % 101) as f32 / 50.0 - 1.0)
            .collect();
        let probe = Tensor::from_vec(probe, len, &Device::Cpu).expect("probe");
        let ours = trainable_gelu(xs.as_tensor()).expect("gelu").expect("cpu");
        let reference = xs.as_tensor().gelu().expect("candle gelu");
        let max_diff = |a: &Tensor, b: &Tensor| {
            (a - b)
                .and_then(|d| d.abs()?.max(0)?.to_scalar::<f32>())
                .expect("diff")
        };
        assert!(max_diff(&ours, &reference) < 1e-5);
        let gradient = |ys: &Tensor| {
            let grads = (ys * &probe)
                .and_then(|t| t.sum_all()?.backward())
                .expect("backward");
            grads.get(xs.as_tensor()).expect("gradient").clone()
        };
        let (ours, reference) = (gradient(&ours), gradient(&reference));
        // candle's backward rounds its constants to 6 digits.
        assert!(
            max_diff(&ours, &reference) < 1e-4,
            "{}",
            max_diff(&ours, &reference)
        );
        assert!(max_diff(&reference, &reference.zeros_like().expect("zeros")) > 0.5);
    }
}
