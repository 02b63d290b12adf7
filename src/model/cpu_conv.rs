//! 3×3 "same" convolution for f32 CPU tensors without im2col.
//!
//! candle 0.11's CPU conv2d builds im2col tiles with scalar scattered writes
//! and was ~60% of a small-model forward. Here each frame is copied once into
//! a zero-padded channels-last buffer; on that padded grid, output pixel `r`
//! of kernel tap (kh, kw) reads input row `r + kh*Wp + kw`, a contiguous row
//! range, so the conv is 9 accumulating gemm calls with no patch matrix.
//! No backward: used in `OpsMode::Fused` only.

use candle_core::{DType, Device, Result, Storage, Tensor};
use gemm::Parallelism;
use rayon::prelude::*;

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

/// Output of one frame: (c_out, h, w) values with bias added.
#[allow(clippy::too_many_arguments)]
fn conv_frame(
    input: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    c_in: usize,
    c_out: usize,
    h: usize,
    w: usize,
    parallelism: Parallelism,
    out: &mut [f32],
) {
    let (hp, wp) = (h + 2, w + 2);
    // Zero-padded input planes, channel-major like the input, so each row is
    // one memcpy and every tap's gemm operand is column-major with unit row
    // stride (gemm then reads it without repacking).
    let plane = hp * wp;
    let mut padded = vec![0f32; plane * c_in];
    for c in 0..c_in {
        let src = &input[c * h * w..(c + 1) * h * w];
        let dst = &mut padded[c * plane..(c + 1) * plane];
        for y in 0..h {
            dst[(y + 1) * wp + 1..(y + 1) * wp + 1 + w].copy_from_slice(&src[y * w..(y + 1) * w]);
        }
    }
    // Output on the padded grid, channel-major: (c_out, rows). Output pixel
    // r = y*wp + x of tap (kh, kw) reads padded pixel r + kh*wp + kw, so each
    // tap is one accumulating gemm over a shifted, contiguous pixel range.
    // Only r with y < h, x < w are kept.
    let rows = (h - 1) * wp + w;
    let mut grid = vec![0f32; c_out * rows];
    for kh in 0..3 {
        for kw in 0..3 {
            let tap = kh * 3 + kw;
            let offset = kh * wp + kw;
            // SAFETY: lhs is `rows` x c_in, element (r, c) at
            // offset + r + c*plane; the largest, offset + rows - 1 +
            // (c_in-1)*plane, is inside `padded` since offset + rows <= plane.
            // rhs is the (c_in x c_out) tap of the (c_out, c_in, 3, 3) weight
            // (strides 9 and 9*c_in). dst is (rows x c_out), column stride rows.
            unsafe {
                gemm::gemm(
                    rows,
                    c_out,
                    c_in,
                    grid.as_mut_ptr(),
                    rows as isize,
                    1,
                    tap != 0,
                    padded.as_ptr().add(offset),
                    plane as isize,
                    1,
                    weight.as_ptr().add(tap),
                    (9 * c_in) as isize,
                    9,
                    1.0,
                    1.0,
                    false,
                    false,
                    false,
                    parallelism,
                );
            }
        }
    }
    for co in 0..c_out {
        let b = bias.map_or(0.0, |b| b[co]);
        let src = &grid[co * rows..(co + 1) * rows];
        let dst = &mut out[co * h * w..(co + 1) * h * w];
        for y in 0..h {
            for (d, s) in dst[y * w..(y + 1) * w]
                .iter_mut()
                .zip(&src[y * wp..y * wp + w])
            {
                *d = s + b;
            }
        }
    }
}

/// 3×3 conv, stride 1, padding 1, of (N, C_in, H, W) by (C_out, C_in, 3, 3).
/// Returns `None` where it does not apply (not f32 on the CPU).
pub fn conv3x3_same(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Option<Tensor>> {
    let (n, c_in, h, w) = x.dims4()?;
    let (c_out, _, _, _) = weight.dims4()?;
    let x = x.contiguous()?;
    let weight = weight.contiguous()?;
    let bias_values: Option<Vec<f32>> = match bias {
        Some(b) => Some(b.to_vec1::<f32>()?),
        None => None,
    };
    let computed = with_cpu_slice(&x, |input| {
        with_cpu_slice(&weight, |kernel| {
            let mut out = vec![0f32; n * c_out * h * w];
            let frame_in = c_in * h * w;
            let frame_out = c_out * h * w;
            let bias = bias_values.as_deref();
            if n >= rayon::current_num_threads() {
                // Enough frames to keep every thread busy: one frame per task.
                out.par_chunks_mut(frame_out)
                    .zip(input.par_chunks(frame_in))
                    .for_each(|(o, i)| {
                        conv_frame(i, kernel, bias, c_in, c_out, h, w, Parallelism::None, o)
                    });
            } else {
                for (o, i) in out.chunks_mut(frame_out).zip(input.chunks(frame_in)) {
                    conv_frame(i, kernel, bias, c_in, c_out, h, w, Parallelism::Rayon(0), o);
                }
            }
            Ok(out)
        })
    })?;
    match computed.flatten() {
        Some(out) => Ok(Some(Tensor::from_vec(out, (n, c_out, h, w), &Device::Cpu)?)),
        None => Ok(None),
    }
}

/// 1×1 conv of (N, C_in, H, W) by (C_out, C_in, 1, 1) (+ bias) as one
/// gemm per frame: (C_out x C_in) (C_in x H*W). `None` where not f32 CPU.
pub fn conv1x1(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Option<Tensor>> {
    let (n, c_in, h, w) = x.dims4()?;
    let (c_out, _, _, _) = weight.dims4()?;
    let x = x.contiguous()?;
    let weight = weight.contiguous()?;
    let bias_values: Option<Vec<f32>> = match bias {
        Some(b) => Some(b.to_vec1::<f32>()?),
        None => None,
    };
    let pixels = h * w;
    let computed = with_cpu_slice(&x, |input| {
        with_cpu_slice(&weight, |kernel| {
            let mut out = vec![0f32; n * c_out * pixels];
            let run = |o: &mut [f32], i: &[f32], parallelism: Parallelism| {
                if let Some(b) = &bias_values {
                    for (plane, &bias) in o.chunks_mut(pixels).zip(b) {
                        plane.fill(bias);
                    }
                }
                // SAFETY: dst (c_out x pixels) row-major in `o`, lhs the
                // (c_out x c_in) row-major kernel, rhs (c_in x pixels) row-major
                // in `i`; slices have exactly these sizes.
                unsafe {
                    gemm::gemm(
                        c_out,
                        pixels,
                        c_in,
                        o.as_mut_ptr(),
                        1,
                        pixels as isize,
                        bias_values.is_some(),
                        kernel.as_ptr(),
                        1,
                        c_in as isize,
                        i.as_ptr(),
                        1,
                        pixels as isize,
                        1.0,
                        1.0,
                        false,
                        false,
                        false,
                        parallelism,
                    );
                }
            };
            let (frame_in, frame_out) = (c_in * pixels, c_out * pixels);
            if n >= rayon::current_num_threads() {
                out.par_chunks_mut(frame_out)
                    .zip(input.par_chunks(frame_in))
                    .for_each(|(o, i)| run(o, i, Parallelism::None));
            } else {
                for (o, i) in out.chunks_mut(frame_out).zip(input.chunks(frame_in)) {
                    run(o, i, Parallelism::Rayon(0));
                }
            }
            Ok(out)
        })
    })?;
    match computed.flatten() {
        Some(out) => Ok(Some(Tensor::from_vec(out, (n, c_out, h, w), &Device::Cpu)?)),
        None => Ok(None),
    }
}

/// Bilinear resize of (N, C, H, W) with align_corners = true, planes in
/// parallel (candle's CPU kernel is single-threaded scalar code).
pub fn resize_bilinear_align_corners(
    x: &Tensor,
    out_h: usize,
    out_w: usize,
) -> Result<Option<Tensor>> {
    let (n, c, h, w) = x.dims4()?;
    let x = x.contiguous()?;
    // Source coordinate of each output index: i * (in - 1) / (out - 1).
    let taps = |out_len: usize, in_len: usize| -> Vec<(usize, usize, f32)> {
        (0..out_len)
            .map(|i| {
                let src = if out_len > 1 {
                    i as f64 * (in_len - 1) as f64 / (out_len - 1) as f64
                } else {
                    0.0
                };
                let lo = (src.floor() as usize).min(in_len - 1);
                let hi = (lo + 1).min(in_len - 1);
                (lo, hi, (src - lo as f64) as f32)
            })
            .collect()
    };
    let (rows, cols) = (taps(out_h, h), taps(out_w, w));
    let computed = with_cpu_slice(&x, |input| {
        let mut out = vec![0f32; n * c * out_h * out_w];
        out.par_chunks_mut(out_h * out_w)
            .zip(input.par_chunks(h * w))
            .for_each(|(o, plane)| {
                for (o_row, &(y0, y1, wy)) in o.chunks_mut(out_w).zip(&rows) {
                    let (r0, r1) = (&plane[y0 * w..(y0 + 1) * w], &plane[y1 * w..(y1 + 1) * w]);
                    for (o, &(x0, x1, wx)) in o_row.iter_mut().zip(&cols) {
                        let top = r0[x0] + (r0[x1] - r0[x0]) * wx;
                        let bottom = r1[x0] + (r1[x1] - r1[x0]) * wx;
                        *o = top + (bottom - top) * wy;
                    }
                }
            });
        Ok(out)
    })?;
    match computed {
        Some(out) => Ok(Some(Tensor::from_vec(
            out,
            (n, c, out_h, out_w),
            &Device::Cpu,
        )?)),
        None => Ok(None),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(len: usize, salt: usize) -> Vec<f32> {
        (0..len)
            .map(|i| (((i * 7919 + salt * 31) % 211) as f32) / 105.0 - 1.0)
            .collect()
    }

    #[test]
    fn matches_candle_conv2d() {
        let dev = Device::Cpu;
        // (frames, c_in, c_out, h, w): batched and single-frame paths, non-square.
        for (n, c_in, c_out, h, w) in [(3, 5, 7, 6, 9), (1, 4, 3, 5, 4), (4, 2, 2, 1, 1)] {
            let x =
                Tensor::from_vec(values(n * c_in * h * w, 1), (n, c_in, h, w), &dev).expect("x");
            let k = Tensor::from_vec(values(c_out * c_in * 9, 2), (c_out, c_in, 3, 3), &dev)
                .expect("k");
            let b = Tensor::from_vec(values(c_out, 3), c_out, &dev).expect("b");
            let expected = x
                .conv2d(&k, 1, 1, 1, 1)
                .and_then(|y| y.broadcast_add(&b.reshape((1, c_out, 1, 1))?))
                .expect("candle");
            let got = conv3x3_same(&x, &k, Some(&b))
                .expect("conv")
                .expect("cpu f32");
            let diff = (expected - got)
                .and_then(|d| d.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>())
                .expect("diff");
            assert!(diff < 1e-4, "({n},{c_in},{c_out},{h},{w}): {diff}");

            let k1 =
                Tensor::from_vec(values(c_out * c_in, 4), (c_out, c_in, 1, 1), &dev).expect("k1");
            let expected = x
                .conv2d(&k1, 0, 1, 1, 1)
                .and_then(|y| y.broadcast_add(&b.reshape((1, c_out, 1, 1))?))
                .expect("candle 1x1");
            let got = conv1x1(&x, &k1, Some(&b))
                .expect("conv1x1")
                .expect("cpu f32");
            let diff = (expected - got)
                .and_then(|d| d.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>())
                .expect("diff");
            assert!(diff < 1e-4, "1x1 ({n},{c_in},{c_out},{h},{w}): {diff}");

            let expected = x
                .upsample_bilinear2d(2 * h + 1, 3 * w, true)
                .expect("candle resize");
            let got = resize_bilinear_align_corners(&x, 2 * h + 1, 3 * w)
                .expect("resize")
                .expect("cpu f32");
            let diff = (expected - got)
                .and_then(|d| d.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>())
                .expect("diff");
            assert!(diff < 1e-5, "resize ({n},{c_in},{h},{w}): {diff}");
        }
    }
}
