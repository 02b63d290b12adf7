//! AVX-512 linear layer `x W^T + b (+ residual)` for the transformer's
//! shapes (no backward: fused inference only).
//!
//! For the small preset's linears (1536 rows, k = 128 or 512, n = 128..512)
//! the gemm crate packs both operands per call and reloads the bias-filled
//! output: best of 30 it ran them at 227-284 GFLOP/s, this kernel at
//! 280-302. Here a register tile of 12 rows x 32 outputs (24 accumulators)
//! walks the whole k once, reading W^T from 32-wide panels packed once per
//! weight, and stores `acc + bias (+ residual)` once.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;
use std::sync::OnceLock;

use super::par_buffer::{par_written, par_zeroed};

/// Rows per register tile.
const ROWS: usize = 12;
/// Outputs per register tile (two vectors); the panel width of packed W^T.
const COLS: usize = 32;
/// Row tiles per task: one task's rows are reused across every panel.
const TILES_PER_TASK: usize = 4;

/// Largest k the kernel takes: each tile re-reads its whole (k, 32) panel,
/// which past ~512 no longer stays in L1, and the gemm crate's k blocking
/// wins (the large preset's k = 1024 linears ran at 44% of matmul here,
/// against 56-66% through gemm).
const MAX_IN_DIM: usize = 512;

/// Whether the kernel runs here for these sizes.
pub fn handles(in_dim: usize, out_dim: usize) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        in_dim <= MAX_IN_DIM
            && out_dim > 0
            && out_dim.is_multiple_of(COLS)
            && is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (in_dim, out_dim);
        false
    }
}

/// W (out, in) row-major as W^T panels: panel p holds `packed[(p * in + k)
/// * 32 + j] = W[p * 32 + j][k]`, so one (k, panel) row is two vector loads.
pub fn pack_weight(weight: &[f32], out_dim: usize, in_dim: usize) -> Vec<f32> {
    let panels = out_dim / COLS;
    par_zeroed(panels * in_dim * COLS, in_dim * COLS, |panel, dst| {
        for j in 0..COLS {
            let row = &weight[(panel * COLS + j) * in_dim..][..in_dim];
            for (k, &value) in row.iter().enumerate() {
                dst[k * COLS + j] = value;
            }
        }
    })
}

/// The packed form of one layer's weight, made on first use. A weight that
/// is a training `Var` can change between calls, so it is packed per call.
#[derive(Debug, Clone, Default)]
pub struct PackedWeight {
    cache: std::sync::Arc<OnceLock<Vec<f32>>>,
}

impl PackedWeight {
    /// Runs `f` on the packed weight.
    pub fn with<R>(
        &self,
        weight: &[f32],
        out_dim: usize,
        in_dim: usize,
        is_variable: bool,
        f: impl FnOnce(&[f32]) -> R,
    ) -> R {
        if is_variable {
            return f(&pack_weight(weight, out_dim, in_dim));
        }
        f(self
            .cache
            .get_or_init(|| pack_weight(weight, out_dim, in_dim)))
    }
}

/// Operands of one call.
pub struct LinearOperands<'a> {
    /// (rows, in_dim) row-major.
    pub x: &'a [f32],
    /// From [`pack_weight`].
    pub packed: &'a [f32],
    /// out_dim values.
    pub bias: &'a [f32],
    /// (rows, out_dim), added to the output.
    pub residual: Option<&'a [f32]>,
    pub rows: usize,
    pub in_dim: usize,
    pub out_dim: usize,
}

/// `x W^T + bias (+ residual)` as (rows, out_dim), with `finish` applied
/// to each task's block of whole output rows while it is in cache (the
/// MLP's GELU). Call only where [`handles`] is true for the sizes.
#[cfg(target_arch = "x86_64")]
pub fn linear(ops: &LinearOperands, finish: impl Fn(&mut [f32]) + Sync) -> Vec<f32> {
    assert!(
        handles(ops.in_dim, ops.out_dim),
        "linear kernel called where it does not apply"
    );
    assert_eq!(ops.x.len(), ops.rows * ops.in_dim, "x size");
    assert_eq!(
        ops.packed.len(),
        ops.out_dim * ops.in_dim,
        "packed weight size"
    );
    assert_eq!(ops.bias.len(), ops.out_dim, "bias size");
    if let Some(r) = ops.residual {
        assert_eq!(r.len(), ops.rows * ops.out_dim, "residual size");
    }
    let task_rows = ROWS * TILES_PER_TASK;
    let fill = |task: usize, out: *mut f32, len: usize| {
        let first = task * task_rows;
        let rows = len / ops.out_dim;
        // SAFETY: AVX-512F checked by `handles`; sizes checked above; `out`
        // is this task's rows x out_dim.
        unsafe { task_rows_avx512(ops, first, rows, out) };
        // SAFETY: every value was stored just above.
        finish(unsafe { std::slice::from_raw_parts_mut(out, len) });
    };
    // SAFETY: `fill` stores every value of its rows.
    unsafe { par_written(ops.rows * ops.out_dim, task_rows * ops.out_dim, fill) }
}

/// Rows `first..first + rows` (at most 4 tiles) into `out`, every value
/// of its rows x out_dim stored.
///
/// # Safety
/// AVX-512F; `ops` sizes consistent; `out` points to rows x out_dim values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn task_rows_avx512(ops: &LinearOperands, first: usize, rows: usize, out: *mut f32) {
    let in_dim = ops.in_dim;
    // A short last tile reads its rows from a zero-padded copy, so the
    // register tile always has 12 rows; only the real rows are stored.
    let mut padded_tail = Vec::new();
    let tiles: Vec<(usize, usize, &[f32])> = (0..rows.div_ceil(ROWS))
        .map(|tile| {
            let start = tile * ROWS;
            let count = ROWS.min(rows - start);
            (start, count)
        })
        .map(|(start, count)| {
            let src = &ops.x[(first + start) * in_dim..(first + start + count) * in_dim];
            (start, count, src)
        })
        .collect();
    if let Some(&(_, count, src)) = tiles.last() {
        if count < ROWS {
            padded_tail = vec![0f32; ROWS * in_dim];
            padded_tail[..src.len()].copy_from_slice(src);
        }
    }
    for panel in 0..ops.out_dim / COLS {
        let weights = &ops.packed[panel * in_dim * COLS..(panel + 1) * in_dim * COLS];
        for &(start, count, src) in &tiles {
            let x_rows = if count < ROWS { &padded_tail[..] } else { src };
            let acc = tile_product(x_rows, weights, in_dim);
            let col = panel * COLS;
            let bias = [
                _mm512_loadu_ps(ops.bias.as_ptr().add(col)),
                _mm512_loadu_ps(ops.bias.as_ptr().add(col + 16)),
            ];
            for (r, acc_row) in acc.iter().enumerate().take(count) {
                let at = (start + r) * ops.out_dim + col;
                let mut values = [
                    _mm512_add_ps(acc_row[0], bias[0]),
                    _mm512_add_ps(acc_row[1], bias[1]),
                ];
                if let Some(residual) = ops.residual {
                    let src = residual
                        .as_ptr()
                        .add((first + start + r) * ops.out_dim + col);
                    values[0] = _mm512_add_ps(values[0], _mm512_loadu_ps(src));
                    values[1] = _mm512_add_ps(values[1], _mm512_loadu_ps(src.add(16)));
                }
                let dst = out.add(at);
                _mm512_storeu_ps(dst, values[0]);
                _mm512_storeu_ps(dst.add(16), values[1]);
            }
        }
    }
}

/// The 12 x 32 product of 12 rows of x (row stride `in_dim`) with one
/// packed (in_dim, 32) panel.
///
/// # Safety
/// AVX-512F; `x_rows` holds 12 rows of `in_dim`, `weights` in_dim x 32.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn tile_product(x_rows: &[f32], weights: &[f32], in_dim: usize) -> [[__m512; 2]; ROWS] {
    debug_assert!(x_rows.len() >= ROWS * in_dim && weights.len() >= in_dim * COLS);
    let mut acc = [[_mm512_setzero_ps(); 2]; ROWS];
    let (x_ptr, w_ptr) = (x_rows.as_ptr(), weights.as_ptr());
    for k in 0..in_dim {
        let w0 = _mm512_loadu_ps(w_ptr.add(k * COLS));
        let w1 = _mm512_loadu_ps(w_ptr.add(k * COLS + 16));
        for (r, acc_row) in acc.iter_mut().enumerate() {
            let xv = _mm512_set1_ps(*x_ptr.add(r * in_dim + k));
            acc_row[0] = _mm512_fmadd_ps(w0, xv, acc_row[0]);
            acc_row[1] = _mm512_fmadd_ps(w1, xv, acc_row[1]);
        }
    }
    acc
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference(ops: &LinearOperands, weight: &[f32]) -> Vec<f32> {
        let mut out = vec![0f32; ops.rows * ops.out_dim];
        for r in 0..ops.rows {
            for o in 0..ops.out_dim {
                let mut sum = ops.bias[o] as f64;
                for k in 0..ops.in_dim {
                    sum += ops.x[r * ops.in_dim + k] as f64 * weight[o * ops.in_dim + k] as f64;
                }
                if let Some(res) = ops.residual {
                    sum += res[r * ops.out_dim + o] as f64;
                }
                out[r * ops.out_dim + o] = sum as f32;
            }
        }
        out
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn matches_a_plain_product_with_row_tails_and_residual() {
        if !handles(512, 32) {
            return;
        }
        let value = |i: usize, salt: usize| ((i * 7919 + salt * 104_729) % 97) as f32 / 48.0 - 1.0;
        // Row counts: below one tile, one tile, several tasks with a tail.
        for (rows, in_dim, out_dim) in [(5, 16, 32), (12, 128, 64), (101, 40, 96), (200, 512, 32)] {
            let x: Vec<f32> = (0..rows * in_dim).map(|i| value(i, 1)).collect();
            let weight: Vec<f32> = (0..out_dim * in_dim).map(|i| value(i, 2)).collect();
            let bias: Vec<f32> = (0..out_dim).map(|i| value(i, 3)).collect();
            let residual: Vec<f32> = (0..rows * out_dim).map(|i| value(i, 4)).collect();
            let packed = pack_weight(&weight, out_dim, in_dim);
            for with_residual in [false, true] {
                let ops = LinearOperands {
                    x: &x,
                    packed: &packed,
                    bias: &bias,
                    residual: with_residual.then_some(&residual[..]),
                    rows,
                    in_dim,
                    out_dim,
                };
                let got = linear(&ops, |_| {});
                let want = reference(&ops, &weight);
                let worst = got
                    .iter()
                    .zip(&want)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0f32, f32::max);
                assert!(
                    worst < 1e-4 * in_dim as f32,
                    "({rows}, {in_dim}, {out_dim}): {worst}"
                );
            }
        }
    }

    #[test]
    fn a_variable_weight_is_packed_afresh_each_call() {
        let packed = PackedWeight::default();
        let first = packed.with(&[1.0; 64], 32, 2, true, |p| p[0]);
        let second = packed.with(&[2.0; 64], 32, 2, true, |p| p[0]);
        assert_eq!((first, second), (1.0, 2.0));
        // A constant weight is packed once.
        let cached = packed.with(&[3.0; 64], 32, 2, false, |p| p[0]);
        let again = packed.with(&[4.0; 64], 32, 2, false, |p| p[0]);
        assert_eq!((cached, again), (3.0, 3.0));
    }
}
