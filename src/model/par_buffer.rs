//! Output buffers filled in parallel.
//!
//! `vec![0f32; n]` zeroes the whole buffer on the calling thread before the
//! parallel kernel runs: in a small-preset forward these serial memsets
//! were ~5% of all samples (on 2 cores, ~10% of the wall time) while the
//! other thread waited. Here each task zeroes its own chunk right before
//! writing it, so the zeroing is parallel and the lines are already in
//! cache when the kernel writes them.

use std::mem::MaybeUninit;

use rayon::prelude::*;

/// `len` values, chunk `i` (of `chunk` values, the last may be shorter)
/// zeroed and then passed to `fill(i, chunk)`, chunks in parallel.
pub fn par_zeroed(len: usize, chunk: usize, fill: impl Fn(usize, &mut [f32]) + Sync) -> Vec<f32> {
    let mut out: Vec<f32> = Vec::with_capacity(len);
    if len > 0 {
        out.spare_capacity_mut()[..len]
            .par_chunks_mut(chunk.max(1))
            .enumerate()
            .for_each(|(index, slots)| fill(index, zeroed(slots)));
    }
    // SAFETY: the chunks cover 0..len and `zeroed` wrote every one of them
    // (a panic in `fill` propagates before this line and drops an empty Vec).
    unsafe { out.set_len(len) };
    out
}

/// `len` values made by `fill(i, chunk_ptr, chunk_len)` for chunk `i` (of
/// `chunk` values, the last may be shorter), chunks in parallel, without
/// zeroing first: for kernels that store every value of their output
/// (zeroing 60-80 MB of outputs per small forward that the kernels then
/// overwrote was ~5% of the samples).
///
/// # Safety
/// `fill` must write every one of the `chunk_len` values at `chunk_ptr`
/// (and nothing outside them) before it returns.
pub unsafe fn par_written(
    len: usize,
    chunk: usize,
    fill: impl Fn(usize, *mut f32, usize) + Sync,
) -> Vec<f32> {
    let mut out: Vec<f32> = Vec::with_capacity(len);
    if len > 0 {
        out.spare_capacity_mut()[..len]
            .par_chunks_mut(chunk.max(1))
            .enumerate()
            .for_each(|(index, slots)| fill(index, slots.as_mut_ptr().cast::<f32>(), slots.len()));
    }
    // SAFETY: the chunks cover 0..len and the caller's `fill` wrote each.
    unsafe { out.set_len(len) };
    out
}

/// Writes 0 to every slot and returns them as initialized values.
fn zeroed(slots: &mut [MaybeUninit<f32>]) -> &mut [f32] {
    for slot in slots.iter_mut() {
        slot.write(0.0);
    }
    // SAFETY: every element was initialized above; MaybeUninit<f32> has the
    // layout of f32.
    unsafe { &mut *(slots as *mut [MaybeUninit<f32>] as *mut [f32]) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_chunk_is_zeroed_then_filled_once() {
        // 10 values in chunks of 4: the last chunk is shorter.
        let out = par_zeroed(10, 4, |index, chunk| {
            assert!(chunk.iter().all(|&v| v == 0.0), "chunk {index} not zeroed");
            for (offset, v) in chunk.iter_mut().enumerate() {
                *v += (index * 4 + offset) as f32;
            }
        });
        assert_eq!(out, (0..10).map(|i| i as f32).collect::<Vec<_>>());
    }

    #[test]
    fn written_chunks_cover_the_buffer() {
        // SAFETY: the closure writes every value of its chunk.
        let out = unsafe {
            par_written(10, 4, |index, ptr, len| {
                for offset in 0..len {
                    ptr.add(offset).write((index * 4 + offset) as f32);
                }
            })
        };
        assert_eq!(out, (0..10).map(|i| i as f32).collect::<Vec<_>>());
    }

    #[test]
    fn empty_buffer_calls_nothing() {
        let out = par_zeroed(0, 4, |_, _| panic!("no chunk to fill"));
        assert!(out.is_empty());
    }
}
