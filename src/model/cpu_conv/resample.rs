//! DPT reassembly and resampling on the CPU: patch tokens to feature maps,
//! kernel == stride transposed convs, bilinear resizing. No backward.

use candle_core::{Result, Tensor};
use gemm::Parallelism;

use super::{bias_values, cpu_tensor, fill_bias, gemm_f32, with_cpu_slice, Strides};
use crate::model::par_buffer::par_zeroed;

/// 1×1 conv of patch tokens (N, P, C), read as the (N, C, rows, cols) map
/// they form, by (C_out, C, 1, 1): per frame one gemm whose right operand
/// is the frame's tokens as a transposed view, so the map is never
/// transposed into memory. Returns (N, C_out, rows, cols); `None` where not
/// f32 CPU.
pub fn tokens_conv1x1(
    tokens: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    rows: usize,
    cols: usize,
) -> Result<Option<Tensor>> {
    let (n, p, c) = tokens.dims3()?;
    let (c_out, c_w, k, k_w) = weight.dims4()?;
    if p != rows * cols || c_w != c || k != 1 || k_w != 1 {
        return Ok(None);
    }
    let tokens = tokens.contiguous()?;
    let weight = weight.contiguous()?;
    let bias_values = bias_values(bias)?;
    let computed = with_cpu_slice(&tokens, |input| {
        with_cpu_slice(&weight, |kernel| {
            let out = par_zeroed(n * c_out * p, c_out * p, |index, o| {
                let frame = &input[index * p * c..(index + 1) * p * c];
                fill_bias(o, p, bias_values.as_deref());
                // SAFETY: dst (c_out x p) row-major in `o`; lhs the
                // (c_out x c) row-major kernel; rhs (c x p) with element
                // (ci, t) at t*c + ci in the frame's (p, c) tokens.
                unsafe {
                    gemm_f32(
                        (c_out, p, c),
                        o.as_mut_ptr(),
                        Strides::row_major(p),
                        bias_values.is_some(),
                        kernel.as_ptr(),
                        Strides::row_major(c),
                        frame.as_ptr(),
                        Strides::col_major(c),
                        Parallelism::None,
                    );
                }
            });
            Ok(out)
        })
    })?;
    cpu_tensor(computed.flatten(), &[n, c_out, rows, cols])
}

/// Transposed conv with kernel == stride == `k` (DPT's reassemble
/// upsampling) of (N, C, h, w) by (C, C_out, k, k) + bias: per frame one
/// gemm into (C_out*k*k, h*w) and one pass that scatters each tap to its
/// pixel of the (C_out, h*k, w*k) output with the bias added. `None` where
/// not f32 CPU.
pub fn patch_upsample(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Option<Tensor>> {
    let (n, c, h, w) = x.dims4()?;
    let (c_w, c_out, k, k_w) = weight.dims4()?;
    if c_w != c || k != k_w {
        return Ok(None);
    }
    let x = x.contiguous()?;
    let weight = weight.contiguous()?;
    let bias_values = bias.to_vec1::<f32>()?;
    let (pixels, taps) = (h * w, k * k);
    let (out_w, out_plane) = (w * k, h * w * taps);
    let computed = with_cpu_slice(&x, |input| {
        with_cpu_slice(&weight, |kernel| {
            let out = par_zeroed(n * c_out * out_plane, c_out * out_plane, |index, o| {
                let frame = &input[index * c * pixels..(index + 1) * c * pixels];
                let rows = c_out * taps;
                let mut grid = vec![0f32; rows * pixels];
                // SAFETY: dst (rows x pixels) row-major; lhs (rows x c)
                // with element (r, ci) at ci*rows + r in the (c, c_out,
                // k, k) weight; rhs the frame's (c x pixels) planes.
                unsafe {
                    gemm_f32(
                        (rows, pixels, c),
                        grid.as_mut_ptr(),
                        Strides::row_major(pixels),
                        false,
                        kernel.as_ptr(),
                        Strides::col_major(rows),
                        frame.as_ptr(),
                        Strides::row_major(pixels),
                        Parallelism::None,
                    );
                }
                for (co, plane) in o.chunks_mut(out_plane).enumerate() {
                    let b = bias_values[co];
                    for ky in 0..k {
                        for kx in 0..k {
                            let src = &grid[(co * taps + ky * k + kx) * pixels..][..pixels];
                            for y in 0..h {
                                let dst_row = (y * k + ky) * out_w + kx;
                                for x in 0..w {
                                    plane[dst_row + x * k] = src[y * w + x] + b;
                                }
                            }
                        }
                    }
                }
            });
            Ok(out)
        })
    })?;
    cpu_tensor(computed.flatten(), &[n, c_out, h * k, w * k])
}

/// One output sample of a bilinear resize along an axis: the two input
/// samples it blends and the weight of the second.
pub(super) type Tap = (usize, usize, f32);

/// The taps of `out_len` output samples: source coordinate
/// i * (in - 1) / (out - 1) (bilinear with align_corners = true).
pub(super) fn align_corners_taps(out_len: usize, in_len: usize) -> Vec<Tap> {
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
}

/// One (h, w) plane resized to `rows.len()` x `cols.len()`, output row y
/// written at `out[offset + y * stride..]`; separable: every input row is
/// resized along x once into `wide`, then each output row is one blend of
/// two such rows (vectorizes).
pub(super) fn resize_plane(
    plane: &[f32],
    w: usize,
    (rows, cols): (&[Tap], &[Tap]),
    wide: &mut Vec<f32>,
    (out, offset, stride): (&mut [f32], usize, usize),
) {
    let out_w = cols.len();
    wide.clear();
    for row in plane.chunks(w) {
        wide.extend(
            cols.iter()
                .map(|&(x0, x1, wx)| row[x0] + (row[x1] - row[x0]) * wx),
        );
    }
    for (y, &(y0, y1, wy)) in rows.iter().enumerate() {
        let top = &wide[y0 * out_w..(y0 + 1) * out_w];
        let bottom = &wide[y1 * out_w..(y1 + 1) * out_w];
        let o_row = &mut out[offset + y * stride..][..out_w];
        for ((v, t), b) in o_row.iter_mut().zip(top).zip(bottom) {
            *v = t + (b - t) * wy;
        }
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
    let (rows, cols) = (align_corners_taps(out_h, h), align_corners_taps(out_w, w));
    let computed = with_cpu_slice(&x, |input| {
        let out = par_zeroed(n * c * out_h * out_w, out_h * out_w, |index, o| {
            let plane = &input[index * h * w..(index + 1) * h * w];
            let mut wide = Vec::with_capacity(h * out_w);
            resize_plane(plane, w, (&rows, &cols), &mut wide, (o, 0, out_w));
        });
        Ok(out)
    })?;
    cpu_tensor(computed, &[n, c, out_h, out_w])
}
