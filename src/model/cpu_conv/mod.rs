//! Convolutions for f32 CPU tensors without candle's im2col.
//!
//! candle 0.11's CPU conv2d builds im2col tiles with scalar scattered writes
//! and was ~60% of a small-model forward. Here the DPT's "same" 1×1 and 3×3
//! convs run as a direct AVX-512 kernel (register-tiled, see `direct`), or
//! where that is missing as accumulating gemm calls on a zero-padded copy;
//! strided 3×3 convs as one gemm over a small patch matrix.
//! No backward: used in `OpsMode::Fused` only.

use std::borrow::Cow;

use candle_core::{DType, Device, Result, Storage, Tensor};
use gemm::Parallelism;
use rayon::prelude::*;

use super::par_buffer::{par_written, par_zeroed};

#[cfg(target_arch = "x86_64")]
mod direct;
mod resample;
#[cfg(test)]
mod tests;

pub use resample::{patch_upsample, resize_bilinear_align_corners, tokens_conv1x1};

/// Borrows a contiguous f32 CPU tensor's values.
fn with_cpu_slice<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<Option<R>> {
    let (storage, layout) = t.storage_and_layout();
    let Storage::Cpu(cpu) = &*storage else {
        return Ok(None);
    };
    if t.dtype() != DType::F32 {
        return Ok(None);
    }
    let Some((start, end)) = layout.contiguous_offsets() else {
        return Ok(None);
    };
    let values = cpu.as_slice::<f32>()?;
    f(&values[start..end]).map(Some)
}

/// A bias tensor's values, when there is one.
fn bias_values(bias: Option<&Tensor>) -> Result<Option<Vec<f32>>> {
    bias.map(|b| b.to_vec1::<f32>()).transpose()
}

/// Fills each `plane`-sized chunk of `out` with its channel's bias, so a
/// gemm can accumulate onto it; no-op without bias.
fn fill_bias(out: &mut [f32], plane: usize, bias: Option<&[f32]>) {
    if let Some(bias) = bias {
        for (chunk, &b) in out.chunks_mut(plane).zip(bias) {
            chunk.fill(b);
        }
    }
}

/// The kernels' output as a CPU tensor; `None` (the kernel did not apply)
/// passes through.
fn cpu_tensor(values: Option<Vec<f32>>, shape: &[usize]) -> Result<Option<Tensor>> {
    values
        .map(|v| Tensor::from_vec(v, shape, &Device::Cpu))
        .transpose()
}

/// Column and row stride of a gemm operand, in elements.
#[derive(Clone, Copy)]
struct Strides {
    col: isize,
    row: isize,
}

impl Strides {
    /// Row-major with `row` elements per row.
    fn row_major(row: usize) -> Self {
        Strides {
            col: 1,
            row: row as isize,
        }
    }

    /// Column-major with `col` elements per column: the transpose of a
    /// row-major matrix with rows of `col` values.
    fn col_major(col: usize) -> Self {
        Strides {
            col: col as isize,
            row: 1,
        }
    }
}

/// `dst (m x n) = [dst +] lhs (m x k) * rhs (k x n)` in f32, each operand
/// given by its pointer and strides.
///
/// # Safety
/// Every element the strides address for these sizes must be inside its
/// buffer, and `dst` must not overlap the operands.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_f32(
    (m, n, k): (usize, usize, usize),
    dst: *mut f32,
    dst_strides: Strides,
    accumulate: bool,
    lhs: *const f32,
    lhs_strides: Strides,
    rhs: *const f32,
    rhs_strides: Strides,
    parallelism: Parallelism,
) {
    // SAFETY: forwarded from the caller.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            dst_strides.col,
            dst_strides.row,
            accumulate,
            lhs,
            lhs_strides.col,
            lhs_strides.row,
            rhs,
            rhs_strides.col,
            rhs_strides.row,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        )
    }
}

/// One frame's (C_in, h, w) planes zero-padded by `pad` pixels, channel-major,
/// so each row is one memcpy; `relu` applies ReLU on the way (fused: the
/// DPT's residual units convolve relu(x)). Built by appending, so each
/// value is written once (zeroing the whole buffer first, then copying the
/// interior, was a second pass over it).
fn pad_frame(input: &[f32], c_in: usize, h: usize, w: usize, pad: usize, relu: bool) -> Vec<f32> {
    let (hp, wp) = (h + 2 * pad, w + 2 * pad);
    if h == 0 || w == 0 {
        return vec![0f32; hp * wp * c_in];
    }
    let mut padded = Vec::with_capacity(hp * wp * c_in);
    let border = vec![0f32; pad * wp + pad];
    for c in 0..c_in {
        let src = &input[c * h * w..(c + 1) * h * w];
        // Top rows and the first row's left edge.
        padded.extend_from_slice(&border);
        for (y, row) in src.chunks_exact(w).enumerate() {
            if y > 0 {
                // Right edge of the previous row, left edge of this one.
                padded.extend_from_slice(&border[..2 * pad]);
            }
            if relu {
                padded.extend(row.iter().map(|v| v.max(0.0)));
            } else {
                padded.extend_from_slice(row);
            }
        }
        // Last row's right edge and the bottom rows.
        padded.extend_from_slice(&border);
    }
    debug_assert_eq!(padded.len(), hp * wp * c_in);
    padded
}

/// One frame's (C_in, h_in, w_in) planes bilinearly resized (align_corners)
/// to (h, w) straight into the zero-padded layout of [`pad_frame`], so a
/// conv of a resized map never writes the resized map itself.
fn pad_frame_resized(
    input: &[f32],
    c_in: usize,
    (h_in, w_in): (usize, usize),
    (h, w): (usize, usize),
    pad: usize,
) -> Vec<f32> {
    let (hp, wp) = (h + 2 * pad, w + 2 * pad);
    let mut padded = vec![0f32; hp * wp * c_in];
    if h_in == 0 || w_in == 0 {
        return padded;
    }
    let (rows, cols) = (
        resample::align_corners_taps(h, h_in),
        resample::align_corners_taps(w, w_in),
    );
    let mut wide = Vec::with_capacity(h_in * w);
    for (c, dst) in padded.chunks_mut(hp * wp).enumerate() {
        let plane = &input[c * h_in * w_in..(c + 1) * h_in * w_in];
        resample::resize_plane(
            plane,
            w_in,
            (&rows, &cols),
            &mut wide,
            (dst, pad * wp + pad, wp),
        );
    }
    padded
}

/// How a conv reads its input frames.
#[derive(Clone, Copy)]
struct InputPrep {
    /// ReLU on the way in.
    relu: bool,
    /// The input planes' size when they are to be resized to the output's.
    resize_from: Option<(usize, usize)>,
}

/// A frame as the kernels read it: resized, padded and ReLU'd where asked;
/// a 1×1 conv without ReLU or resize reads its input as it is.
fn prepare_frame(
    frame: &[f32],
    c_in: usize,
    h: usize,
    w: usize,
    pad: usize,
    prep: InputPrep,
) -> Cow<'_, [f32]> {
    match prep.resize_from {
        Some(from) => Cow::Owned(pad_frame_resized(frame, c_in, from, (h, w), pad)),
        None if pad == 0 && !prep.relu => Cow::Borrowed(frame),
        None => Cow::Owned(pad_frame(frame, c_in, h, w, pad, prep.relu)),
    }
}

/// The values a conv call works on, borrowed from contiguous f32 CPU tensors.
struct ConvOperands<'a> {
    /// (C_out, C_in, k, k).
    weight: &'a [f32],
    bias: Option<&'a [f32]>,
    /// Added to the output; the output's shape.
    residual: Option<&'a [f32]>,
    /// Kernel size, 1 or 3 ("same" padding k/2).
    kernel: usize,
    c_in: usize,
    c_out: usize,
    h: usize,
    w: usize,
}

/// Copies one frame's (c_out, rows) gemm result on a grid of row stride
/// `grid_w` into (c_out, h, w) with bias and residual added.
fn store_frame(
    grid: &[f32],
    grid_w: usize,
    ops: &ConvOperands,
    residual: Option<&[f32]>,
    out: &mut [f32],
) {
    let (h, w) = (ops.h, ops.w);
    let rows = grid.len() / ops.c_out;
    for co in 0..ops.c_out {
        let b = ops.bias.map_or(0.0, |b| b[co]);
        let src = &grid[co * rows..(co + 1) * rows];
        let plane = co * h * w..(co + 1) * h * w;
        let skip = residual.map(|r| &r[plane.clone()]);
        let dst = &mut out[plane];
        for y in 0..h {
            let row = &mut dst[y * w..(y + 1) * w];
            for (d, s) in row.iter_mut().zip(&src[y * grid_w..y * grid_w + w]) {
                *d = s + b;
            }
            if let Some(skip) = skip {
                for (d, s) in row.iter_mut().zip(&skip[y * w..(y + 1) * w]) {
                    *d += s;
                }
            }
        }
    }
}

/// One frame by gemm, the fallback where the direct kernel is missing.
/// 3×3: on the padded grid (row stride wp = w+2), output pixel r = y*wp + x
/// of tap (kh, kw) reads padded pixel r + kh*wp + kw, so each tap is one
/// accumulating gemm over a shifted, contiguous pixel range and no patch
/// matrix is built; only r with y < h, x < w are kept. 1×1: one gemm.
fn gemm_conv_frame(
    prepared: &[f32],
    ops: &ConvOperands,
    residual: Option<&[f32]>,
    parallelism: Parallelism,
    out: &mut [f32],
) {
    let (c_in, c_out, h, w, k) = (ops.c_in, ops.c_out, ops.h, ops.w, ops.kernel);
    let wp = w + k - 1;
    let plane = (h + k - 1) * wp;
    let rows = (h - 1) * wp + w;
    let mut grid = vec![0f32; c_out * rows];
    for kh in 0..k {
        for kw in 0..k {
            let tap = kh * k + kw;
            let offset = kh * wp + kw;
            // SAFETY: lhs is `rows` x c_in, element (r, c) at
            // offset + r + c*plane; the largest, offset + rows - 1 +
            // (c_in-1)*plane, is inside `prepared` since offset + rows <= plane.
            // rhs is the (c_in x c_out) tap of the (c_out, c_in, k, k) weight
            // (strides k*k and k*k*c_in). dst is (rows x c_out), column stride rows.
            unsafe {
                gemm_f32(
                    (rows, c_out, c_in),
                    grid.as_mut_ptr(),
                    Strides::col_major(rows),
                    tap != 0,
                    prepared.as_ptr().add(offset),
                    Strides::col_major(plane),
                    ops.weight.as_ptr().add(tap),
                    Strides {
                        col: (k * k * c_in) as isize,
                        row: (k * k) as isize,
                    },
                    parallelism,
                );
            }
        }
    }
    store_frame(&grid, wp, ops, residual, out);
}

/// `conv(relu_input ? relu(x) : x) + bias + residual` for a k×k conv (k = 1
/// or 3, stride 1, "same" padding) of (N, C_in, H, W) by (C_out, C_in, k, k),
/// the ReLU fused into the input copy and the add into the output store.
/// `None` where it does not apply (not f32 on the CPU, other kernel sizes).
pub fn conv_same_fused(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    relu_input: bool,
    residual: Option<&Tensor>,
) -> Result<Option<Tensor>> {
    conv_same_with(x, weight, bias, relu_input, residual, true, None)
}

/// [`conv_same_fused`] without a residual, on the register-tiled kernel
/// or (`direct` false) the tap-by-tap gemm path (`bench kernels` times
/// both).
pub(in crate::model) fn conv_same_on_path(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    relu_input: bool,
    direct: bool,
) -> Result<Option<Tensor>> {
    conv_same_with(x, weight, bias, relu_input, None, direct, None)
}

/// `conv(resize(x, out_hw)) + bias`, the bilinear (align_corners) resize
/// done inside the conv's padded input copy (DPT's last fusion output feeds
/// the head's first conv this way). `None` where it does not apply.
pub fn conv_same_resized(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    out_hw: (usize, usize),
) -> Result<Option<Tensor>> {
    conv_same_with(x, weight, bias, false, None, true, Some(out_hw))
}

fn conv_same_with(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    relu_input: bool,
    residual: Option<&Tensor>,
    allow_direct: bool,
    out_hw: Option<(usize, usize)>,
) -> Result<Option<Tensor>> {
    let (n, c_in, h_in, w_in) = x.dims4()?;
    let (h, w) = out_hw.unwrap_or((h_in, w_in));
    let prep = InputPrep {
        relu: relu_input,
        resize_from: ((h, w) != (h_in, w_in)).then_some((h_in, w_in)),
    };
    if prep.relu && prep.resize_from.is_some() {
        return Ok(None);
    }
    let (c_out, _, k, k_w) = weight.dims4()?;
    if k != k_w || (k != 1 && k != 3) {
        return Ok(None);
    }
    if let Some(r) = residual {
        if r.dims4()? != (n, c_out, h, w) {
            return Err(candle_core::Error::Msg(format!(
                "conv residual {:?} does not match output ({n}, {c_out}, {h}, {w})",
                r.dims()
            )));
        }
    }
    let x = x.contiguous()?;
    let weight = weight.contiguous()?;
    let residual = residual.map(Tensor::contiguous).transpose()?;
    let bias_values = bias_values(bias)?;
    let computed = with_cpu_slice(&x, |input| {
        with_cpu_slice(&weight, |kernel| {
            let run = |residual_values: Option<&[f32]>| {
                let ops = ConvOperands {
                    weight: kernel,
                    bias: bias_values.as_deref(),
                    residual: residual_values,
                    kernel: k,
                    c_in,
                    c_out,
                    h,
                    w,
                };
                conv_frames(input, &ops, n, prep, allow_direct)
            };
            match &residual {
                Some(r) => with_cpu_slice(r, |values| Ok(run(Some(values)))),
                None => Ok(Some(run(None))),
            }
        })
    })?;
    cpu_tensor(computed.flatten().flatten(), &[n, c_out, h, w])
}

/// All frames of a "same" conv: frames in parallel where there are enough
/// to keep every thread busy, else each frame's work split across threads.
/// `allow_direct` false takes the gemm path even where AVX-512 is there (tests).
fn conv_frames(
    input: &[f32],
    ops: &ConvOperands,
    n: usize,
    prep: InputPrep,
    allow_direct: bool,
) -> Vec<f32> {
    let (c_in, c_out, h, w) = (ops.c_in, ops.c_out, ops.h, ops.w);
    let (h_in, w_in) = prep.resize_from.unwrap_or((h, w));
    let frame_in = c_in * h_in * w_in;
    let frame_out = c_out * h * w;
    let pad = ops.kernel / 2;
    let prepared = |frame| prepare_frame(frame, c_in, h, w, pad, prep);
    let parallel_frames = n >= rayon::current_num_threads();
    #[cfg(target_arch = "x86_64")]
    // Rows narrower than a 16-lane segment leave lanes idle; a 1×1 conv,
    // which has no taps to amortize that over, is faster by gemm there.
    let direct_pays = ops.kernel == 3 || w >= 16;
    if allow_direct && direct_pays && direct::available() {
        let taps = ops.kernel * ops.kernel;
        let packed = direct::pack_weight(ops.weight, c_in, c_out, taps);
        let bias: Vec<f32> = match ops.bias {
            Some(b) => b.to_vec(),
            None => vec![0.0; c_out],
        };
        let block_len = direct::OC_BLOCK * h * w;
        let blocks = c_out.div_ceil(direct::OC_BLOCK);
        let shape = direct::Shape {
            kernel: ops.kernel,
            c_in,
            c_out,
            h,
            w,
        };
        // Blocks `range` of one frame into `o`, the planes of `range`;
        // `frame` indexes input and residual.
        let run = |frame: usize, padded: &[f32], range: std::ops::Range<usize>, o: *mut f32| {
            let planes = frame * frame_out + range.start * block_len
                ..frame * frame_out + (range.end * block_len).min(frame_out);
            let residual = ops.residual.map(|r| &r[planes]);
            // SAFETY: AVX-512F checked above; `padded` is (c_in, h+k-1,
            // w+k-1), `packed` every block's c_in*k*k*8 weights, `bias`
            // c_out values, `o` and `residual` the planes of `range`.
            unsafe { direct::conv_blocks(padded, &packed, &bias, &shape, range, residual, o) };
        };
        if parallel_frames {
            // SAFETY: conv_blocks stores every value of the frame's planes.
            return unsafe {
                par_written(n * frame_out, frame_out, |frame, o, len| {
                    debug_assert_eq!(len, frame_out);
                    let padded = prepared(&input[frame * frame_in..(frame + 1) * frame_in]);
                    run(frame, &padded, 0..blocks, o);
                })
            };
        }
        // Few frames: each frame's oc blocks across the threads.
        let mut out = vec![0f32; n * frame_out];
        for (frame, (o, i)) in out
            .chunks_mut(frame_out)
            .zip(input.chunks(frame_in))
            .enumerate()
        {
            let padded = prepared(i);
            o.par_chunks_mut(block_len)
                .enumerate()
                .for_each(|(index, o)| run(frame, &padded, index..index + 1, o.as_mut_ptr()));
        }
        return out;
    }
    let frame_residual = |frame: usize| {
        ops.residual
            .map(|r| &r[frame * frame_out..(frame + 1) * frame_out])
    };
    if parallel_frames {
        return par_zeroed(n * frame_out, frame_out, |frame, o| {
            gemm_conv_frame(
                &prepared(&input[frame * frame_in..(frame + 1) * frame_in]),
                ops,
                frame_residual(frame),
                Parallelism::None,
                o,
            )
        });
    }
    let mut out = vec![0f32; n * frame_out];
    for (frame, (o, i)) in out
        .chunks_mut(frame_out)
        .zip(input.chunks(frame_in))
        .enumerate()
    {
        gemm_conv_frame(
            &prepared(i),
            ops,
            frame_residual(frame),
            Parallelism::Rayon(0),
            o,
        );
    }
    out
}

/// 3×3 conv with padding 1 and stride > 1 of (N, C_in, H, W): one patch
/// matrix of every frame's output pixels (N*pixels x C_in*9) and one gemm
/// with the (C_out, C_in*9) weight for the whole window, then a transpose
/// into NCHW. The DPT's one strided conv has 16 output pixels per frame:
/// a gemm per frame that narrow ran at ~70 GFLOP/s. `None` where not f32
/// CPU.
pub fn conv3x3_strided(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
) -> Result<Option<Tensor>> {
    let (n, c_in, h, w) = x.dims4()?;
    let (c_out, _, k, k_w) = weight.dims4()?;
    if k != 3 || k_w != 3 || stride == 0 {
        return Ok(None);
    }
    let (out_h, out_w) = ((h + 2 - 3) / stride + 1, (w + 2 - 3) / stride + 1);
    let pixels = out_h * out_w;
    let depth = c_in * 9;
    let columns = n * pixels;
    let x = x.contiguous()?;
    let weight = weight.contiguous()?;
    let bias_values = bias_values(bias)?;
    let computed = with_cpu_slice(&x, |input| {
        with_cpu_slice(&weight, |kernel| {
            // patches[(frame * pixels + p) * depth + ci*9 + tap], zero
            // outside the image.
            let patches = par_zeroed(columns * depth, pixels * depth, |frame, rows| {
                let frame_in = &input[frame * c_in * h * w..(frame + 1) * c_in * h * w];
                for (p, row) in rows.chunks_exact_mut(depth).enumerate() {
                    let (oy, ox) = (p / out_w, p % out_w);
                    for (ci, plane) in frame_in.chunks_exact(h * w).enumerate() {
                        for kh in 0..3 {
                            let y = (oy * stride + kh).wrapping_sub(1);
                            if y >= h {
                                continue;
                            }
                            for kw in 0..3 {
                                let x = (ox * stride + kw).wrapping_sub(1);
                                if x < w {
                                    row[ci * 9 + kh * 3 + kw] = plane[y * w + x];
                                }
                            }
                        }
                    }
                }
            });
            // (c_out x columns): channel-major over the whole window.
            let mut grid = vec![0f32; c_out * columns];
            fill_bias(&mut grid, columns, bias_values.as_deref());
            // SAFETY: dst (c_out x columns) row-major in `grid`, lhs the
            // (c_out x depth) row-major kernel, rhs (depth x columns) with
            // element (d, j) at j*depth + d in `patches`; sizes as allocated.
            unsafe {
                gemm_f32(
                    (c_out, columns, depth),
                    grid.as_mut_ptr(),
                    Strides::row_major(columns),
                    bias_values.is_some(),
                    kernel.as_ptr(),
                    Strides::row_major(depth),
                    patches.as_ptr(),
                    Strides::col_major(depth),
                    Parallelism::Rayon(0),
                );
            }
            // (c_out, frame, p) -> (frame, c_out, p).
            Ok(par_zeroed(
                n * c_out * pixels,
                c_out * pixels,
                |frame, out| {
                    for (co, plane) in out.chunks_exact_mut(pixels).enumerate() {
                        plane.copy_from_slice(&grid[co * columns + frame * pixels..][..pixels]);
                    }
                },
            ))
        })
    })?;
    cpu_tensor(computed.flatten(), &[n, c_out, out_h, out_w])
}
