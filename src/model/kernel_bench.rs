//! Per-kernel timings (`rig3r bench kernels`): each fused CPU kernel of the
//! small preset's forward against the path it replaces, on the shapes of a
//! 24-frame window, the two interleaved pass by pass (best of N each), and
//! the f32 matmul reference of the same run.

use std::fmt;
use std::time::Instant;

use candle_core::{Device, Tensor};

use super::bench::{matmul_gflops, synthetic};
use super::cpu_conv;
use super::cpu_kernels::{self, AttentionPath};
use super::linear_kernel::PackedWeight;
use super::ModelError;

/// One kernel against its baseline.
#[derive(Debug, Clone)]
pub struct KernelRow {
    /// What runs, with its shape.
    pub name: String,
    /// The path it replaces.
    pub baseline: &'static str,
    pub flops: u64,
    /// Best seconds of the kernel and of the baseline.
    pub kernel_s: f64,
    pub baseline_s: f64,
}

/// Per-kernel timings; `Display` prints a table.
#[derive(Debug, Clone)]
pub struct KernelReport {
    /// f32 matmul 1024^3 GFLOP/s (best of 5 before and 5 after).
    pub matmul_gflops: f64,
    /// Whether this CPU has AVX-512F (without it both paths are the same).
    pub avx512: bool,
    pub rows: Vec<KernelRow>,
}

/// Best of `repeats` interleaved runs of `kernel` and `baseline`, each on a
/// rayon worker as in `Rig3r::forward`.
fn best_of(
    repeats: usize,
    kernel: impl Fn() -> Result<(), ModelError> + Sync,
    baseline: impl Fn() -> Result<(), ModelError> + Sync,
) -> Result<(f64, f64), ModelError> {
    let time = |f: &(dyn Fn() -> Result<(), ModelError> + Sync)| {
        rayon::scope(|_| {
            let start = Instant::now();
            f()?;
            Ok::<f64, ModelError>(start.elapsed().as_secs_f64())
        })
    };
    kernel()?;
    baseline()?;
    let (mut best_kernel, mut best_baseline) = (f64::INFINITY, f64::INFINITY);
    for _ in 0..repeats.max(1) {
        best_kernel = best_kernel.min(time(&kernel)?);
        best_baseline = best_baseline.min(time(&baseline)?);
    }
    Ok((best_kernel, best_baseline))
}

/// A CPU kernel's result; `None` (it did not apply) is an error here.
fn ran(result: candle_core::Result<Option<Tensor>>, what: &str) -> Result<(), ModelError> {
    match result? {
        Some(_) => Ok(()),
        None => Err(ModelError::Config(format!("{what}: no CPU kernel applied"))),
    }
}

/// Times the kernels on the CPU.
pub fn bench_kernels(repeats: usize) -> Result<KernelReport, ModelError> {
    let device = Device::Cpu;
    let matmul_before = matmul_gflops(&device, 1024, 5)?;
    let mut rows = Vec::new();
    // Linears of a 24-frame window (1536 tokens): qkv, fc1, fc2.
    for (in_dim, out_dim) in [(128, 384), (128, 512), (512, 128)] {
        let rows_n = 1536;
        let x = synthetic(&[rows_n, in_dim], 1, &device)?;
        let w = synthetic(&[out_dim, in_dim], 2, &device)?;
        let b = synthetic(&[out_dim], 3, &device)?;
        let packed = PackedWeight::default();
        let path = |allow_kernel: bool| {
            ran(
                cpu_kernels::linear_with(&x, &w, &b, None, false, &packed, allow_kernel),
                "linear",
            )
        };
        let (kernel_s, baseline_s) = best_of(repeats, || path(true), || path(false))?;
        rows.push(KernelRow {
            name: format!("linear {rows_n} x {in_dim} -> {out_dim}"),
            baseline: "gemm crate",
            flops: 2 * (rows_n * in_dim * out_dim) as u64,
            kernel_s,
            baseline_s,
        });
    }
    // Attention: the decoder's joint attention and the encoder's per frame.
    for (batch, tokens) in [(1, 1536), (24, 64)] {
        let (heads, head_dim) = (4, 32);
        let qkv = (synthetic(&[batch, tokens, 3 * heads * head_dim], 4, &device)? - 0.5)?;
        let path = |path: AttentionPath| {
            ran(
                cpu_kernels::attention_from_qkv_with(&qkv, heads, path),
                "attention",
            )
        };
        let (kernel_s, baseline_s) = best_of(
            repeats,
            || path(AttentionPath::Fused),
            || path(AttentionPath::Gemm),
        )?;
        rows.push(KernelRow {
            name: format!("attention {batch} x {tokens} tokens, {heads} heads of {head_dim}"),
            baseline: "gemm + softmax",
            flops: 4 * (batch * tokens * tokens * heads * head_dim) as u64,
            kernel_s,
            baseline_s,
        });
    }
    // DPT 3x3 convs (ReLU input, as in the residual units).
    for (c_in, c_out, side) in [(32, 32, 32), (32, 16, 64)] {
        let n = 24;
        let x = (synthetic(&[n, c_in, side, side], 5, &device)? - 0.5)?;
        let w = (synthetic(&[c_out, c_in, 3, 3], 6, &device)? - 0.5)?;
        let b = synthetic(&[c_out], 7, &device)?;
        let path = |direct: bool| {
            ran(
                cpu_conv::conv_same_on_path(&x, &w, Some(&b), true, direct),
                "conv",
            )
        };
        let (kernel_s, baseline_s) = best_of(repeats, || path(true), || path(false))?;
        rows.push(KernelRow {
            name: format!("conv 3x3 {n} x {c_in} -> {c_out} at {side}x{side}"),
            baseline: "gemm per tap",
            flops: 2 * (n * c_out * c_in * 9 * side * side) as u64,
            kernel_s,
            baseline_s,
        });
    }
    let matmul = matmul_before.max(matmul_gflops(&device, 1024, 5)?);
    Ok(KernelReport {
        matmul_gflops: matmul,
        avx512: avx512(),
        rows,
    })
}

fn avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

impl fmt::Display for KernelReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "f32 matmul 1024x1024: {:.1} GFLOP/s; AVX-512F: {}",
            self.matmul_gflops,
            if self.avx512 {
                "yes"
            } else {
                "no (kernel and baseline are the same path)"
            }
        )?;
        writeln!(
            f,
            "{:<44} {:>7} {:>9} {:>8} {:>8} {:>9} {:>8}  baseline",
            "kernel (best of N, interleaved)",
            "MFLOP",
            "kernel ms",
            "GFLOP/s",
            "/matmul",
            "base ms",
            "/matmul"
        )?;
        for row in &self.rows {
            let rate = |s: f64| row.flops as f64 / s.max(1e-12) / 1e9;
            writeln!(
                f,
                "{:<44} {:>7.1} {:>9.3} {:>8.1} {:>7.0}% {:>9.3} {:>7.0}%  {}",
                row.name,
                row.flops as f64 / 1e6,
                row.kernel_s * 1e3,
                rate(row.kernel_s),
                100.0 * rate(row.kernel_s) / self.matmul_gflops,
                row.baseline_s * 1e3,
                100.0 * rate(row.baseline_s) / self.matmul_gflops,
                row.baseline
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kernel_is_timed_against_its_baseline() {
        let report = bench_kernels(1).expect("bench");
        assert_eq!(report.rows.len(), 7);
        for row in &report.rows {
            assert!(row.flops > 0, "{}", row.name);
            assert!(
                row.kernel_s > 0.0 && row.kernel_s.is_finite(),
                "{}",
                row.name
            );
            assert!(
                row.baseline_s > 0.0 && row.baseline_s.is_finite(),
                "{}",
                row.name
            );
        }
        let text = report.to_string();
        assert!(
            text.contains("linear 1536 x 128 -> 384") && text.contains("gemm per tap"),
            "{text}"
        );
    }
}
