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
    // Padded channels-last input; one extra row of padding at the end so that
    // the last tap's row range stays in bounds.
    let mut padded = vec![0f32; (hp * wp + 2) * c_in];
    for c in 0..c_in {
        let plane = &input[c * h * w..(c + 1) * h * w];
        for y in 0..h {
            let dst_row = (y + 1) * wp + 1;
            for (x, &v) in plane[y * w..(y + 1) * w].iter().enumerate() {
                padded[(dst_row + x) * c_in + c] = v;
            }
        }
    }
    // Output on the padded grid, channel-major: (c_out, rows). Only rows
    // r = y*wp + x with y < h, x < w are kept.
    let rows = (h - 1) * wp + w;
    let mut grid = vec![0f32; c_out * rows];
    for kh in 0..3 {
        for kw in 0..3 {
            let tap = kh * 3 + kw;
            let offset = (kh * wp + kw) * c_in;
            // SAFETY: lhs is `rows` x `c_in` at row stride c_in starting at
            // `offset`; its last element (offset + rows*c_in - 1) is below
            // (hp*wp + 2)*c_in since kh*wp + kw + rows <= hp*wp. rhs is the
            // (c_in x c_out) tap of the (c_out, c_in, 3, 3) weight (strides 9
            // and 9*c_in). dst is (rows x c_out) with column stride `rows`.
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
                    1,
                    c_in as isize,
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
        }
    }
}
