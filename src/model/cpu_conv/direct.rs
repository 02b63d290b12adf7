//! Direct k×k conv with AVX-512: each output tile (8 output channels × up
//! to 3 row segments of 16 pixels) stays in 24 registers for all k²·C_in
//! multiply-adds and is stored once, straight into NCHW. The tap-by-tap gemm
//! re-reads and re-writes its (pixels × C_out) accumulator k² times, which
//! with C_in = 16-32 capped it at ~30% of the matmul rate.

use std::arch::x86_64::*;

/// Output channels per register tile.
pub const OC_BLOCK: usize = 8;
/// Row segments (16 pixels each) per register tile.
const SEGMENTS: usize = 3;

pub fn available() -> bool {
    is_x86_feature_detected!("avx512f")
}

/// (C_out, C_in, taps) -> [oc block][ic][tap][OC_BLOCK], zero past C_out.
pub fn pack_weight(weight: &[f32], c_in: usize, c_out: usize, taps: usize) -> Vec<f32> {
    let blocks = c_out.div_ceil(OC_BLOCK);
    let mut packed = vec![0f32; blocks * c_in * taps * OC_BLOCK];
    for co in 0..c_out {
        let (block, lane) = (co / OC_BLOCK, co % OC_BLOCK);
        for ci in 0..c_in {
            for tap in 0..taps {
                packed[((block * c_in + ci) * taps + tap) * OC_BLOCK + lane] =
                    weight[(co * c_in + ci) * taps + tap];
            }
        }
    }
    packed
}

/// One frame's problem: kernel size, channels, output size.
pub struct Shape {
    pub kernel: usize,
    pub c_in: usize,
    pub c_out: usize,
    pub h: usize,
    pub w: usize,
}

/// One row segment of the output: row `y`, columns `x0..x0 + popcount(mask)`.
#[derive(Clone, Copy)]
struct Segment {
    y: usize,
    x0: usize,
    mask: __mmask16,
}

/// Output channel blocks `blocks` (of 8 channels) of one frame. `padded` is
/// (C_in, h+k-1, w+k-1) channel-major, `packed` every block's weights from
/// [`pack_weight`], `bias` C_out values; `out` (written, never read) and
/// `residual` hold the planes of the blocks' channels, from channel
/// `blocks.start * 8` on; every value of those planes is stored.
/// Every block of one tile of pixels runs before the next tile, so the
/// tile's input rows are read from L1 by all but the first block (block
/// by block, a 32-channel 32x32 input was streamed from L2 once per block).
///
/// # Safety
/// The CPU must have AVX-512F; slices and `out` must have the sizes above.
#[target_feature(enable = "avx512f")]
pub unsafe fn conv_blocks(
    padded: &[f32],
    packed: &[f32],
    bias: &[f32],
    shape: &Shape,
    blocks: std::ops::Range<usize>,
    residual: Option<&[f32]>,
    out: *mut f32,
) {
    let (h, w) = (shape.h, shape.w);
    let pixels = h * w;
    let block_weights = shape.c_in * shape.kernel * shape.kernel * OC_BLOCK;
    let segments: Vec<Segment> = (0..h)
        .flat_map(|y| {
            (0..w).step_by(16).map(move |x0| Segment {
                y,
                x0,
                mask: ((1u32 << (w - x0).min(16)) - 1) as __mmask16,
            })
        })
        .collect();
    // One block's slices: its weights, biases, lane count and the offset of
    // its first plane in `out` / `residual`.
    let block_operands = |block: usize| {
        let first = block * OC_BLOCK;
        let lanes = (shape.c_out - first).min(OC_BLOCK);
        (
            &packed[block * block_weights..(block + 1) * block_weights],
            &bias[first..first + lanes],
            lanes,
            (block - blocks.start) * OC_BLOCK * pixels,
        )
    };
    let mut chunks = segments.chunks_exact(SEGMENTS);
    for chunk in &mut chunks {
        for block in blocks.clone() {
            let (weights, bias, lanes, at) = block_operands(block);
            // SAFETY: forwarded from the caller.
            unsafe {
                tile::<SEGMENTS>(
                    padded,
                    weights,
                    bias,
                    lanes,
                    shape,
                    chunk,
                    residual.map(|r| &r[at..]),
                    out.add(at),
                )
            };
        }
    }
    for segment in chunks.remainder() {
        let one = std::slice::from_ref(segment);
        for block in blocks.clone() {
            let (weights, bias, lanes, at) = block_operands(block);
            // SAFETY: forwarded from the caller.
            unsafe {
                tile::<1>(
                    padded,
                    weights,
                    bias,
                    lanes,
                    shape,
                    one,
                    residual.map(|r| &r[at..]),
                    out.add(at),
                )
            };
        }
    }
}

#[target_feature(enable = "avx512f")]
#[inline]
// The tile's operands are separate slices the kernel reads in step.
#[allow(clippy::too_many_arguments)]
unsafe fn tile<const S: usize>(
    padded: &[f32],
    packed_block: &[f32],
    bias: &[f32],
    lanes: usize,
    shape: &Shape,
    segments: &[Segment],
    residual: Option<&[f32]>,
    out: *mut f32,
) {
    let (k, h, w) = (shape.kernel, shape.h, shape.w);
    let wp = w + k - 1;
    let plane = (h + k - 1) * wp;
    let taps = k * k;
    // Offset of each segment's top-left tap in a padded plane.
    let mut base = [0usize; S];
    let mut mask = [0 as __mmask16; S];
    for s in 0..S {
        base[s] = segments[s].y * wp + segments[s].x0;
        mask[s] = segments[s].mask;
    }
    let mut acc = [[_mm512_setzero_ps(); S]; OC_BLOCK];
    let input = padded.as_ptr();
    let kernel = packed_block.as_ptr();
    for ci in 0..shape.c_in {
        for kh in 0..k {
            for kw in 0..k {
                let offset = ci * plane + kh * wp + kw;
                // SAFETY: for every lane the mask keeps, base + offset is
                // at most ci*plane + (h-1+kh)*wp + w-1+kw < (ci+1)*plane;
                // masked lanes are not read.
                let values: [__m512; S] = std::array::from_fn(|s| unsafe {
                    _mm512_maskz_loadu_ps(mask[s], input.add(base[s] + offset))
                });
                // SAFETY: packed_block has C_in*k*k*8 values.
                let tap = unsafe { kernel.add((ci * taps + kh * k + kw) * OC_BLOCK) };
                for (o, row) in acc.iter_mut().enumerate() {
                    // SAFETY: as above.
                    let weight = _mm512_set1_ps(unsafe { *tap.add(o) });
                    for s in 0..S {
                        row[s] = _mm512_fmadd_ps(values[s], weight, row[s]);
                    }
                }
            }
        }
    }
    let pixels = h * w;
    for (o, row) in acc.iter().enumerate().take(lanes) {
        let b = _mm512_set1_ps(bias[o]);
        for s in 0..S {
            let at = o * pixels + segments[s].y * w + segments[s].x0;
            let mut value = _mm512_add_ps(row[s], b);
            if let Some(residual) = residual {
                // SAFETY: at + kept lanes <= lanes * pixels.
                let skip = unsafe { _mm512_maskz_loadu_ps(mask[s], residual.as_ptr().add(at)) };
                value = _mm512_add_ps(value, skip);
            }
            // SAFETY: as above, for `out`.
            unsafe { _mm512_mask_storeu_ps(out.add(at), mask[s], value) };
        }
    }
}
