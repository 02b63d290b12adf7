//! im2col for stride-1 "same" convolutions as one op with a backward pass
//! (col2im), for training on the CPU.
//!
//! Built from pad, narrow and cat, the columns of a k x k conv are k*k + 3
//! graph nodes, and candle's backward of each narrow writes a zeroed tensor
//! of the whole padded input plus an accumulating add: most of the DPT
//! head's backward time. Here the forward copies shifted rows and the
//! backward adds them back, each one pass.

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::cpu_kernels::contiguous_f32;

/// Whether the CPU op runs for `xs`.
pub fn applies(xs: &Tensor) -> bool {
    xs.device().is_cpu() && xs.dtype() == candle_core::DType::F32 && xs.rank() == 4
}

/// (N, C, H, W) -> columns (N, k*k*C, H*W) of a stride-1 conv with odd
/// kernel `k` and zero padding k/2; channel index `(dy*k + dx)*C + c`.
/// Differentiable. Call where [`applies`] is true.
pub fn im2col(xs: &Tensor, kernel: usize) -> Result<Tensor> {
    if kernel.is_multiple_of(2) {
        candle_core::bail!("im2col: kernel {kernel} is not odd");
    }
    xs.contiguous()?.apply_op1(Im2Col { kernel })
}

/// The dimensions of one call.
#[derive(Clone, Copy)]
struct Dims {
    channels: usize,
    height: usize,
    width: usize,
    kernel: usize,
}

impl Dims {
    fn plane(&self) -> usize {
        self.height * self.width
    }

    /// For kernel offset `d` along an axis of length `len`: the output
    /// positions whose source `o + d - pad` is inside, as (first, end).
    fn valid(&self, d: usize, len: usize) -> (usize, usize) {
        let pad = self.kernel / 2;
        let first = pad.saturating_sub(d);
        let end = (len + pad).saturating_sub(d).min(len);
        (first, end.max(first))
    }
}

/// One column row: input plane `source` shifted by (dy, dx), zero outside.
fn shifted_plane(dims: Dims, source: &[f32], dy: usize, dx: usize, row: &mut [f32]) {
    let pad = dims.kernel / 2;
    let (y0, y1) = dims.valid(dy, dims.height);
    let (x0, x1) = dims.valid(dx, dims.width);
    row.fill(0.0);
    for y in y0..y1 {
        let sy = y + dy - pad;
        let out = &mut row[y * dims.width..][x0..x1];
        let start = sy * dims.width + x0 + dx - pad;
        out.copy_from_slice(&source[start..start + (x1 - x0)]);
    }
}

struct Im2Col {
    kernel: usize,
}

impl CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "rig3r-im2col"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, channels, height, width) = layout.shape().dims4()?;
        let input = contiguous_f32(storage, layout, self.name())?;
        let k = self.kernel;
        let dims = Dims {
            channels,
            height,
            width,
            kernel: k,
        };
        let plane = dims.plane();
        let mut out = vec![0f32; n * k * k * channels * plane];
        if plane > 0 {
            // Row r of image i: kernel offset (dy, dx) = divmod(r / C, k), channel r % C.
            out.par_chunks_mut(plane)
                .enumerate()
                .for_each(|(row, values)| {
                    let (image, r) = (row / (k * k * channels), row % (k * k * channels));
                    let (offset, c) = (r / channels, r % channels);
                    let source = &input[(image * channels + c) * plane..][..plane];
                    shifted_plane(dims, source, offset / k, offset % k, values);
                });
        }
        Ok((
            CpuStorage::F32(out),
            Shape::from((n, k * k * channels, plane)),
        ))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let (_, channels, height, width) = arg.dims4()?;
        let op = Col2Im {
            dims: Dims {
                channels,
                height,
                width,
                kernel: self.kernel,
            },
        };
        grad_res.contiguous()?.apply_op1_no_bwd(&op).map(Some)
    }
}

/// The adjoint of [`Im2Col`]: (N, k*k*C, H*W) -> (N, C, H, W), each input
/// pixel the sum of the column entries that copied it.
struct Col2Im {
    dims: Dims,
}

impl CustomOp1 for Col2Im {
    fn name(&self) -> &'static str {
        "rig3r-col2im"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, rows, plane) = layout.shape().dims3()?;
        let dims = self.dims;
        let k = dims.kernel;
        let pad = k / 2;
        if rows != k * k * dims.channels || plane != dims.plane() {
            candle_core::bail!("{}: columns {:?} do not match", self.name(), layout.dims());
        }
        let columns = contiguous_f32(storage, layout, self.name())?;
        let mut out = vec![0f32; n * dims.channels * plane];
        if plane > 0 {
            out.par_chunks_mut(plane)
                .enumerate()
                .for_each(|(index, target)| {
                    let (image, c) = (index / dims.channels, index % dims.channels);
                    for dy in 0..k {
                        let (y0, y1) = dims.valid(dy, dims.height);
                        for dx in 0..k {
                            let (x0, x1) = dims.valid(dx, dims.width);
                            let row = (image * k * k + dy * k + dx) * dims.channels + c;
                            let column = &columns[row * plane..][..plane];
                            for y in y0..y1 {
                                let sy = y + dy - pad;
                                let start = sy * dims.width + x0 + dx - pad;
                                let target = &mut target[start..start + (x1 - x0)];
                                let source = &column[y * dims.width + x0..y * dims.width + x1];
                                for (t, s) in target.iter_mut().zip(source) {
                                    *t += s;
                                }
                            }
                        }
                    }
                });
        }
        Ok((
            CpuStorage::F32(out),
            Shape::from((n, dims.channels, dims.height, dims.width)),
        ))
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor, Var};

    use super::*;
    use crate::model::test_util::max_abs_diff;

    /// The same columns from pad, narrow and cat.
    fn composed(xs: &Tensor, k: usize) -> Tensor {
        let (n, c, h, w) = xs.dims4().expect("dims");
        let pad = k / 2;
        let padded = xs
            .pad_with_zeros(2, pad, pad)
            .and_then(|t| t.pad_with_zeros(3, pad, pad))
            .expect("pad");
        let mut shifted = Vec::new();
        for dy in 0..k {
            for dx in 0..k {
                shifted.push(
                    padded
                        .narrow(2, dy, h)
                        .and_then(|t| t.narrow(3, dx, w))
                        .expect("narrow"),
                );
            }
        }
        Tensor::cat(&shifted, 1)
            .and_then(|t| t.reshape((n, k * k * c, h * w)))
            .expect("cat")
    }

    #[test]
    fn matches_pad_narrow_cat_and_its_gradient() {
        let device = Device::Cpu;
        // Kernel 5 on a 2-pixel-high map: offsets with no valid row at all.
        for (n, c, h, w, k) in [(2, 3, 5, 7, 3), (1, 2, 4, 4, 1), (2, 2, 2, 6, 5)] {
            let len = n * c * h * w;
            let values: Vec<f32> = (0..len).map(|i| (i * 7919 % 101) as f32 / 10.0).collect();
            let xs = Var::from_vec(values, (n, c, h, w), &device).expect("xs");
            let ours = im2col(xs.as_tensor(), k).expect("im2col");
            let reference = composed(xs.as_tensor(), k);
            assert_eq!(ours.dims(), reference.dims());
            assert_eq!(
                max_abs_diff(&ours, &reference),
                0.0,
                "k {k}: columns differ"
            );
            let probe: Vec<f32> = (0..ours.elem_count())
                .map(|i| (i * 104_729 % 97) as f32 / 97.0 - 0.5)
                .collect();
            let probe = Tensor::from_vec(probe, ours.dims(), &device).expect("probe");
            let gradient = |ys: Tensor| {
                let grads = (ys * &probe)
                    .and_then(|t| t.sum_all()?.backward())
                    .expect("backward");
                grads.get(xs.as_tensor()).expect("gradient").clone()
            };
            let (ours, reference) = (gradient(ours), gradient(reference));
            assert!(
                max_abs_diff(&ours, &reference) < 1e-5,
                "k {k}: gradients differ"
            );
            assert!(max_abs_diff(&reference, &reference.zeros_like().expect("zeros")) > 0.1);
        }
    }

    #[test]
    fn even_kernels_are_an_error() {
        let xs = Tensor::zeros((1, 1, 4, 4), candle_core::DType::F32, &Device::Cpu).expect("xs");
        assert!(im2col(&xs, 2).is_err());
    }
}
