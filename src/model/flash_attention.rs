//! Fused self-attention for AVX-512 (no backward: fused inference only).
//!
//! The gemm path of `cpu_kernels::attention_from_qkv` writes each (queries x
//! T) score block to memory, runs a softmax over it and reads it back for
//! P V. Here a tile of queries walks the keys in blocks of 192: a score
//! tile in 24 registers (12 queries x 32 keys for 32-wide heads; the tile
//! shape is chosen so the queries' output accumulators also fit in 24
//! registers), whose row maxima are taken before it is stored to an L1
//! scratch, then an online softmax step per block (running max and sum per
//! query, the output rescaled when the max grows) and the block's P V
//! product over V packed per head, so scores never leave L1 and each query
//! does one horizontal max and sum per block.

use std::arch::x86_64::*;

use rayon::prelude::*;

use super::par_buffer::par_zeroed;

/// Keys per softmax block: a multiple of every register tile's keys (16,
/// 32, 48, 64).
const KEYS: usize = 192;
const BLOCK_VECTORS: usize = KEYS / 16;
/// Largest head dimension handled (4 vectors of output per query).
const MAX_HEAD_DIM: usize = 64;
/// Keys of the widest score tile (4 vectors, for 64-wide heads).
const MAX_TILE_KEYS: usize = 64;
/// Largest query tile (the one for 16-wide heads).
const MAX_QUERIES: usize = 24;

/// Fewest tokens for which the kernel beats the gemm path: with the
/// encoder's 64 tokens per frame the K and V copies and the per-tile setup
/// cost more than they save (0.60-0.82 vs 0.44-0.59 ms per layer, 24
/// frames, best of 40).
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
    /// Keys per (batch, head) in the transposed-K buffer: a score tile of
    /// at most 64 keys starts at a multiple of 16 below `tokens`, so the
    /// tokens rounded up to 16, plus 48, cover the last one.
    fn padded(&self) -> usize {
        self.tokens.div_ceil(16) * 16 + MAX_TILE_KEYS - 16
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
    // V per (batch, head) as (tokens, head_dim): the P V loop walks it
    // sequentially instead of striding over whole qkv rows.
    let values = par_zeroed(
        batch * heads * tokens * head_dim,
        tokens * head_dim,
        |bh, chunk| {
            let (b, h) = (bh / heads, bh % heads);
            for (t, dst) in chunk.chunks_mut(head_dim).enumerate() {
                dst.copy_from_slice(
                    &qkv[(b * tokens + t) * row + 2 * dim + h * head_dim..][..head_dim],
                );
            }
        },
    );
    // Queries per tile: as many as keep the tile's output accumulators
    // (queries x head vectors) and its score tile in 24 of the 32 registers.
    let queries = MAX_QUERIES / (head_dim / 16);
    let tiles = tokens.div_ceil(queries);
    let out_ptr = OutPtr(out.as_mut_ptr());
    // Tiles in runs of at least `min_run` per rayon job: with the encoder's
    // 64 tokens a tile is ~50k FLOPs, less than a job's scheduling cost.
    let total = batch * heads * tiles;
    let min_run = (total / (8 * rayon::current_num_threads())).max(1);
    (0..total)
        .into_par_iter()
        .with_min_len(min_run)
        .for_each(|task| {
            let (bh, tile) = (task / tiles, task % tiles);
            let head = HeadData {
                qkv,
                keys_t: &keys_t[bh * head_dim * padded..(bh + 1) * head_dim * padded],
                values: &values[bh * tokens * head_dim..(bh + 1) * tokens * head_dim],
                bh,
            };
            // Rebinding captures the whole Send wrapper (edition-2021 disjoint capture).
            #[allow(clippy::redundant_locals)]
            let out_ptr = out_ptr;
            // SAFETY: AVX-512F checked by `handles`; sizes checked above; the
            // tile writes rows tile*queries.. of (b, h) only.
            unsafe {
                match head_dim / 16 {
                    1 => query_tile::<1, 24, 1>(&head, &shape, tile, out_ptr),
                    2 => query_tile::<2, 12, 2>(&head, &shape, tile, out_ptr),
                    3 => query_tile::<3, 8, 3>(&head, &shape, tile, out_ptr),
                    _ => query_tile::<4, 6, 4>(&head, &shape, tile, out_ptr),
                }
            }
        });
}

/// What one (batch, head) task reads.
struct HeadData<'a> {
    /// The whole (batch, tokens, 3 * dim) input (queries are read from it).
    qkv: &'a [f32],
    /// This head's (head_dim, padded) transposed keys.
    keys_t: &'a [f32],
    /// This head's (tokens, head_dim) values.
    values: &'a [f32],
    /// batch * heads + head.
    bh: usize,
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

/// One tile of up to `Q` queries of one (batch, head) against all keys;
/// `DV` = head_dim / 16, `KV` vectors of 16 keys per score tile, with
/// `Q * DV` and `Q * KV` at most 24 registers.
///
/// # Safety
/// AVX-512F; `head` holds `shape`'s sizes for head_dim = 16 * DV.
#[target_feature(enable = "avx512f")]
// Register tiles index several arrays in step; ranges read clearer.
#[allow(clippy::needless_range_loop)]
unsafe fn query_tile<const DV: usize, const Q: usize, const KV: usize>(
    head: &HeadData,
    shape: &Shape,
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
    let tile_keys = KV * 16;
    let (b, h) = (head.bh / heads, head.bh % heads);
    let t0 = tile * Q;
    let rows = Q.min(tokens - t0);
    let scale = 1.0 / (head_dim as f32).sqrt();
    // Scaled queries; rows past the end stay 0 and are not stored.
    let mut q = [[0f32; MAX_HEAD_DIM]; Q];
    for (r, q_row) in q.iter_mut().enumerate().take(rows) {
        let src = &head.qkv[(b * tokens + t0 + r) * row + h * head_dim..][..head_dim];
        for (d, &value) in src.iter().enumerate() {
            q_row[d] = value * scale;
        }
    }
    let mut acc = [[_mm512_setzero_ps(); DV]; Q];
    let mut max = [f32::NEG_INFINITY; Q];
    let mut sum = [0f32; Q];
    let mut probs = [[0f32; KEYS]; Q];
    let neg_inf = _mm512_set1_ps(f32::NEG_INFINITY);
    let keys_ptr = head.keys_t.as_ptr();
    let values_ptr = head.values.as_ptr();
    for block in (0..tokens).step_by(KEYS) {
        let valid = (tokens - block).min(KEYS);
        let masks: [__mmask16; BLOCK_VECTORS] = std::array::from_fn(|j| {
            let lanes = valid.saturating_sub(j * 16).min(16);
            ((1u32 << lanes) - 1) as __mmask16
        });
        // Per-lane running max of each row's scores in this block, taken
        // while the scores are in registers (padding keys masked out).
        let mut block_max = [neg_inf; Q];
        for sub in (0..valid).step_by(tile_keys) {
            let mut scores = [[_mm512_setzero_ps(); KV]; Q];
            for d in 0..head_dim {
                // SAFETY: block + sub + tile_keys <= padded (see Shape::padded); d < head_dim.
                let k: [__m512; KV] = std::array::from_fn(|j| unsafe {
                    _mm512_loadu_ps(keys_ptr.add(d * padded + block + sub + j * 16))
                });
                for (score_row, q_row) in scores.iter_mut().zip(&q) {
                    let qv = _mm512_set1_ps(q_row[d]);
                    for j in 0..KV {
                        score_row[j] = _mm512_fmadd_ps(k[j], qv, score_row[j]);
                    }
                }
            }
            for r in 0..Q {
                for j in 0..KV {
                    let lane_mask = masks[(sub / 16) + j];
                    block_max[r] =
                        _mm512_mask_max_ps(block_max[r], lane_mask, block_max[r], scores[r][j]);
                    // SAFETY: sub + tile_keys <= 192 values of the row.
                    unsafe {
                        _mm512_storeu_ps(probs[r].as_mut_ptr().add(sub + j * 16), scores[r][j])
                    };
                }
            }
        }
        let vectors = valid.div_ceil(16);
        // Each row's new running max, and the factors exp(old - new) that
        // rescale its sum and output, 16 rows per vector exp (a scalar expf
        // per row and block was ~30% of a tile's time at 64 tokens).
        // Rounded up to whole vectors.
        let mut new_max = [0f32; 32];
        let mut old_max = [0f32; 32];
        for r in 0..Q {
            new_max[r] = max[r].max(_mm512_reduce_max_ps(block_max[r]));
            old_max[r] = max[r];
        }
        let mut alpha = [0f32; 32];
        for first in (0..Q).step_by(16) {
            // exp(-inf) on the first block is exp512's clamp, ~1e-38: it
            // multiplies a zero sum and zero outputs.
            let factors = exp512(_mm512_sub_ps(
                _mm512_loadu_ps(old_max.as_ptr().add(first)),
                _mm512_loadu_ps(new_max.as_ptr().add(first)),
            ));
            _mm512_storeu_ps(alpha.as_mut_ptr().add(first), factors);
        }
        for r in 0..Q {
            let p_row = probs[r].as_mut_ptr();
            let new_max = new_max[r];
            let shifted = _mm512_set1_ps(new_max);
            let mut block_sum = _mm512_setzero_ps();
            // SAFETY (loads and stores): vector j < vectors <= 12 of the 192-value row.
            for j in 0..vectors {
                let s = unsafe { _mm512_loadu_ps(p_row.add(j * 16)) };
                let e = _mm512_maskz_mov_ps(masks[j], exp512(_mm512_sub_ps(s, shifted)));
                unsafe { _mm512_storeu_ps(p_row.add(j * 16), e) };
                block_sum = _mm512_add_ps(block_sum, e);
            }
            if new_max > max[r] {
                sum[r] *= alpha[r];
                let a = _mm512_set1_ps(alpha[r]);
                for c in 0..DV {
                    acc[r][c] = _mm512_mul_ps(acc[r][c], a);
                }
                max[r] = new_max;
            }
            sum[r] += _mm512_reduce_add_ps(block_sum);
        }
        for key in 0..valid {
            // SAFETY: token block + key < tokens; a value row is head_dim values.
            let v_row = unsafe { values_ptr.add((block + key) * head_dim) };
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
