//! Fused self-attention for AVX-512 (no backward: fused inference only).
//!
//! The gemm path of `cpu_kernels::attention_from_qkv` writes each (queries x
//! T) score block to memory, runs a softmax over it and reads it back for
//! P V. Here a tile of 8 queries walks the keys in blocks of 192: scores
//! 48 keys at a time in 24 registers (stored to an L1 scratch), then an
//! online softmax step per block (running max and sum per query, the output
//! rescaled when the max grows) and the block's P V product, so scores
//! never leave L1 and each query does one horizontal max and sum per block.

use std::arch::x86_64::*;

use rayon::prelude::*;

use super::par_buffer::par_zeroed;

/// Queries per register tile.
const QUERIES: usize = 8;
/// Vectors (of 16 keys) per register tile of scores.
const KEY_VECTORS: usize = 3;
const TILE_KEYS: usize = KEY_VECTORS * 16;
/// Keys per softmax block (4 register tiles).
const KEYS: usize = 4 * TILE_KEYS;
const BLOCK_VECTORS: usize = KEYS / 16;
/// Largest head dimension handled (4 vectors of output per query).
const MAX_HEAD_DIM: usize = 64;

/// Fewest tokens for which the kernel beats the gemm path: with the
/// encoder's 64 tokens per frame the transposed-K copy and the 192-key block
/// cost more than they save (0.92 vs 0.57 ms per layer, 24 frames).
const MIN_TOKENS: usize = 256;

/// Whether the kernel beats the gemm path at this token count.
pub fn pays(tokens: usize) -> bool {
    tokens >= MIN_TOKENS
}

/// Whether the kernel runs here (CPU) for this head size.
pub fn handles(head_dim: usize) -> bool {
    head_dim > 0
        && head_dim.is_multiple_of(16)
        && head_dim <= MAX_HEAD_DIM
        && is_x86_feature_detected!("avx512f")
}

/// Raw output pointer shared by tasks that write disjoint rows.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: each task writes its own (batch, head, query tile) region.
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

/// Shapes of one call: `qkv` is (batch, tokens, 3 * heads * head_dim).
#[derive(Clone, Copy)]
struct Shape {
    tokens: usize,
    heads: usize,
    head_dim: usize,
}

impl Shape {
    fn dim(&self) -> usize {
        self.heads * self.head_dim
    }
    fn row(&self) -> usize {
        3 * self.dim()
    }
    /// Keys per (batch, head) in the transposed-K buffer, padded to a block.
    fn padded(&self) -> usize {
        self.tokens.div_ceil(KEYS) * KEYS
    }
}

/// softmax(Q K^T / sqrt(d)) V from a (batch, tokens, 3 * dim) qkv buffer
/// laid out `[q | k | v]` per token, into `out` (batch, tokens, dim).
/// Call only where [`handles`] is true.
pub fn attention(
    qkv: &[f32],
    batch: usize,
    tokens: usize,
    heads: usize,
    head_dim: usize,
    out: &mut [f32],
) {
    let shape = Shape {
        tokens,
        heads,
        head_dim,
    };
    let (dim, row, padded) = (shape.dim(), shape.row(), shape.padded());
    assert!(
        handles(head_dim),
        "flash attention called where it does not apply"
    );
    assert_eq!(qkv.len(), batch * tokens * row, "qkv size");
    assert_eq!(out.len(), batch * tokens * dim, "output size");
    // K transposed per (batch, head): (head_dim, padded keys), zero padding,
    // so 16 consecutive keys of one dimension are one vector load.
    let keys_t = par_zeroed(
        batch * heads * head_dim * padded,
        head_dim * padded,
        |bh, chunk| {
            let (b, h) = (bh / heads, bh % heads);
            for t in 0..tokens {
                let src = &qkv[(b * tokens + t) * row + dim + h * head_dim..][..head_dim];
                for (d, &value) in src.iter().enumerate() {
                    chunk[d * padded + t] = value;
                }
            }
        },
    );
    let tiles = tokens.div_ceil(QUERIES);
    let out_ptr = OutPtr(out.as_mut_ptr());
    (0..batch * heads * tiles).into_par_iter().for_each(|task| {
        let (bh, tile) = (task / tiles, task % tiles);
        let keys_t = &keys_t[bh * head_dim * padded..(bh + 1) * head_dim * padded];
        // Rebinding captures the whole Send wrapper (edition-2021 disjoint capture).
        #[allow(clippy::redundant_locals)]
        let out_ptr = out_ptr;
        // SAFETY: AVX-512F checked by `handles`; sizes checked above; the
        // tile writes rows tile*8.. of (b, h) only.
        unsafe {
            match head_dim / 16 {
                1 => query_tile::<1>(qkv, keys_t, &shape, bh, tile, out_ptr),
                2 => query_tile::<2>(qkv, keys_t, &shape, bh, tile, out_ptr),
                3 => query_tile::<3>(qkv, keys_t, &shape, bh, tile, out_ptr),
                _ => query_tile::<4>(qkv, keys_t, &shape, bh, tile, out_ptr),
            }
        }
    });
}

/// exp(x) per lane, the polynomial of `cpu_kernels::fast_exp` with 2^n by
/// `vscalefps`.
#[target_feature(enable = "avx512f")]
#[inline]
fn exp512(x: __m512) -> __m512 {
    let x = _mm512_max_ps(
        _mm512_min_ps(x, _mm512_set1_ps(88.0)),
        _mm512_set1_ps(-87.0),
    );
    let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
        _mm512_mul_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E)),
    );
    let r = _mm512_fmadd_ps(n, _mm512_set1_ps(-0.693_359_4), x);
    let r = _mm512_fmadd_ps(n, _mm512_set1_ps(2.121_944_4e-4), r);
    let mut p = _mm512_set1_ps(1.0 / 720.0);
    for c in [1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
    }
    _mm512_scalef_ps(p, n)
}

/// One tile of up to 8 queries of one (batch, head) against all keys.
///
/// # Safety
/// AVX-512F; `keys_t` is this head's (head_dim, padded) transposed keys;
/// `qkv` and the output hold `shape`.
#[target_feature(enable = "avx512f")]
// Register tiles index several arrays in step; ranges read clearer.
#[allow(clippy::needless_range_loop)]
unsafe fn query_tile<const DV: usize>(
    qkv: &[f32],
    keys_t: &[f32],
    shape: &Shape,
    bh: usize,
    tile: usize,
    out: OutPtr,
) {
    let Shape {
        tokens,
        heads,
        head_dim,
        ..
    } = *shape;
    let (dim, row, padded) = (shape.dim(), shape.row(), shape.padded());
    let (b, h) = (bh / heads, bh % heads);
    let t0 = tile * QUERIES;
    let rows = QUERIES.min(tokens - t0);
    let scale = 1.0 / (head_dim as f32).sqrt();
    // Scaled queries; rows past the end stay 0 and are not stored.
    let mut q = [[0f32; MAX_HEAD_DIM]; QUERIES];
    for (r, q_row) in q.iter_mut().enumerate().take(rows) {
        let src = &qkv[(b * tokens + t0 + r) * row + h * head_dim..][..head_dim];
        for (d, &value) in src.iter().enumerate() {
            q_row[d] = value * scale;
        }
    }
    let mut acc = [[_mm512_setzero_ps(); DV]; QUERIES];
    let mut max = [f32::NEG_INFINITY; QUERIES];
    let mut sum = [0f32; QUERIES];
    let mut probs = [[0f32; KEYS]; QUERIES];
    let neg_inf = _mm512_set1_ps(f32::NEG_INFINITY);
    let keys_ptr = keys_t.as_ptr();
    for block in (0..tokens).step_by(KEYS) {
        let valid = (tokens - block).min(KEYS);
        let masks: [__mmask16; BLOCK_VECTORS] = std::array::from_fn(|j| {
            let lanes = valid.saturating_sub(j * 16).min(16);
            ((1u32 << lanes) - 1) as __mmask16
        });
        for sub in (0..valid).step_by(TILE_KEYS) {
            let mut scores = [[_mm512_setzero_ps(); KEY_VECTORS]; QUERIES];
            for d in 0..head_dim {
                // SAFETY: block + sub + 48 <= padded; d < head_dim.
                let k: [__m512; KEY_VECTORS] = std::array::from_fn(|j| unsafe {
                    _mm512_loadu_ps(keys_ptr.add(d * padded + block + sub + j * 16))
                });
                for (score_row, q_row) in scores.iter_mut().zip(&q) {
                    let qv = _mm512_set1_ps(q_row[d]);
                    for j in 0..KEY_VECTORS {
                        score_row[j] = _mm512_fmadd_ps(k[j], qv, score_row[j]);
                    }
                }
            }
            for (p_row, score_row) in probs.iter_mut().zip(&scores) {
                for j in 0..KEY_VECTORS {
                    // SAFETY: sub + 48 <= 192 values of the row.
                    unsafe { _mm512_storeu_ps(p_row.as_mut_ptr().add(sub + j * 16), score_row[j]) };
                }
            }
        }
        let vectors = valid.div_ceil(16);
        for r in 0..QUERIES {
            let p_row = probs[r].as_mut_ptr();
            // SAFETY (loads and stores below): vector j < vectors <= 12 of the 192-value row.
            let mut block_max = neg_inf;
            for j in 0..vectors {
                let s = _mm512_mask_mov_ps(neg_inf, masks[j], unsafe {
                    _mm512_loadu_ps(p_row.add(j * 16))
                });
                block_max = _mm512_max_ps(block_max, s);
            }
            let new_max = max[r].max(_mm512_reduce_max_ps(block_max));
            let shifted = _mm512_set1_ps(new_max);
            let mut block_sum = _mm512_setzero_ps();
            for j in 0..vectors {
                let s = unsafe { _mm512_loadu_ps(p_row.add(j * 16)) };
                let e = _mm512_maskz_mov_ps(masks[j], exp512(_mm512_sub_ps(s, shifted)));
                unsafe { _mm512_storeu_ps(p_row.add(j * 16), e) };
                block_sum = _mm512_add_ps(block_sum, e);
            }
            if new_max > max[r] {
                // exp(-inf) = 0 on the first block: acc and sum are 0 then.
                let alpha = (max[r] - new_max).exp();
                sum[r] *= alpha;
                let a = _mm512_set1_ps(alpha);
                for c in 0..DV {
                    acc[r][c] = _mm512_mul_ps(acc[r][c], a);
                }
                max[r] = new_max;
            }
            sum[r] += _mm512_reduce_add_ps(block_sum);
        }
        for key in 0..valid {
            // SAFETY: token block + key < tokens; v of head h is head_dim values.
            let v_row = unsafe {
                qkv.as_ptr()
                    .add((b * tokens + block + key) * row + 2 * dim + h * head_dim)
            };
            let v: [__m512; DV] =
                std::array::from_fn(|c| unsafe { _mm512_loadu_ps(v_row.add(c * 16)) });
            for (acc_row, p_row) in acc.iter_mut().zip(&probs) {
                let p = _mm512_set1_ps(p_row[key]);
                for c in 0..DV {
                    acc_row[c] = _mm512_fmadd_ps(v[c], p, acc_row[c]);
                }
            }
        }
    }
    for r in 0..rows {
        let inv = _mm512_set1_ps(1.0 / sum[r]);
        // SAFETY: row t0 + r < tokens of batch b, columns of head h.
        let dst = unsafe { out.0.add((b * tokens + t0 + r) * dim + h * head_dim) };
        for c in 0..DV {
            unsafe { _mm512_storeu_ps(dst.add(c * 16), _mm512_mul_ps(acc[r][c], inv)) };
        }
    }
}
