//! Forward-pass benchmark: time per window, analytic FLOPs, achieved
//! GFLOP/s, and the machine's f32 matmul rate measured in the same run.

use std::fmt;
use std::time::Instant;

use candle_core::{Device, Tensor};

use super::config::ModelConfig;
use super::flops::{flops_per_forward, FlopCount};
use super::metadata::FrameMetadata;
use super::rig3r::{ModelInput, Rig3r, StageSeconds};
use super::ModelError;

/// What to benchmark.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// Frames per window for the `small` preset (24 = the paper's window).
    pub small_frames: usize,
    /// Frames per window for `large`; `None` skips it (a CPU forward at
    /// 512×512 takes tens of seconds per frame).
    pub large_frames: Option<usize>,
    /// Timed forward passes per model, after one warm-up pass.
    pub repeats: usize,
    /// Side of the square matmul used as the reference rate.
    pub matmul_size: usize,
}

impl Default for BenchOptions {
    fn default() -> Self {
        Self {
            small_frames: 24,
            large_frames: Some(2),
            repeats: 5,
            matmul_size: 1024,
        }
    }
}

/// One benchmarked model.
#[derive(Debug, Clone)]
pub struct BenchRow {
    pub preset: String,
    pub frames: usize,
    pub params: usize,
    /// Analytic FLOPs of one forward.
    pub flops: u64,
    /// Median seconds per forward.
    pub median_s: f64,
    /// Fastest forward.
    pub min_s: f64,
    /// `flops / median_s` in GFLOP/s.
    pub gflops: f64,
    /// `flops / min_s` in GFLOP/s: best of N, like the matmul reference.
    pub best_gflops: f64,
    /// FLOPs by stage.
    pub stage_flops: FlopCount,
    /// Median seconds of each stage over the timed passes.
    pub stage_seconds: StageSeconds,
    /// Median over the timed passes of each pass's GFLOP/s divided by the
    /// matmul rate measured just before it: on a shared machine whose
    /// speed drifts within a run, this ratio compares like with like.
    pub paired_ratio: f64,
}

/// Benchmark results; `Display` prints a table.
#[derive(Debug, Clone)]
pub struct BenchReport {
    pub device: String,
    pub matmul_size: usize,
    /// f32 matmul GFLOP/s measured in this run (best of 5 before and 5
    /// after the model passes).
    pub matmul_gflops: f64,
    pub rows: Vec<BenchRow>,
}

/// f32 matmul rate of `size`×`size` by `size`×`size` (best of `repeats`,
/// after a warm-up).
pub fn matmul_gflops(device: &Device, size: usize, repeats: usize) -> Result<f64, ModelError> {
    let a = synthetic(&[size, size], 1, device)?;
    let b = synthetic(&[size, size], 2, device)?;
    a.matmul(&b)?;
    let mut best = f64::INFINITY;
    for _ in 0..repeats.max(1) {
        let start = Instant::now();
        let c = a.matmul(&b)?;
        device.synchronize()?;
        drop(c);
        best = best.min(start.elapsed().as_secs_f64());
    }
    Ok(2.0 * (size as f64).powi(3) / best / 1e9)
}

/// Deterministic values in [0, 1) without a random generator.
pub(super) fn synthetic(dims: &[usize], salt: u64, device: &Device) -> Result<Tensor, ModelError> {
    let count: usize = dims.iter().product();
    let values: Vec<f32> = (0..count as u64)
        .map(|i| {
            let h = (i ^ (salt << 40)).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40;
            h as f32 / (1u64 << 24) as f32
        })
        .collect();
    Ok(Tensor::from_vec(values, dims, device)?)
}

/// A window with every metadata field present.
fn bench_input(
    cfg: &ModelConfig,
    frames: usize,
    device: &Device,
) -> Result<ModelInput, ModelError> {
    let images = synthetic(&[frames, 3, cfg.image_height, cfg.image_width], 3, device)?;
    let pixels = cfg.image_height * cfg.image_width;
    let frames = (0..frames)
        .map(|i| FrameMetadata {
            frame_index: i,
            camera_id: Some(i % 6),
            time_s: Some((i / 6) as f64 * 0.1),
            rig_raymap: Some(
                (0..pixels)
                    .flat_map(|_| [0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
                    .collect(),
            ),
        })
        .collect();
    Ok(ModelInput { images, frames })
}

fn bench_model(
    preset: &str,
    cfg: &ModelConfig,
    frames: usize,
    repeats: usize,
    matmul_size: usize,
    device: &Device,
) -> Result<BenchRow, ModelError> {
    let params = Rig3r::param_count(cfg)?.total;
    let model = Rig3r::new_random(cfg, 0, device)?;
    let input = bench_input(cfg, frames, device)?;
    let run = || -> Result<f64, ModelError> {
        let start = Instant::now();
        let prediction = model.forward(&input)?;
        device.synchronize()?;
        let elapsed = start.elapsed().as_secs_f64();
        drop(prediction);
        Ok(elapsed)
    };
    run()?;
    let stage_flops = flops_per_forward(cfg, frames);
    let flops = stage_flops.total();
    // Each pass right after a short matmul measurement, for the paired ratio.
    let passes = (0..repeats.max(1))
        .map(|_| {
            let rate = matmul_gflops(device, matmul_size, 2)?;
            Ok((run()?, rate))
        })
        .collect::<Result<Vec<_>, ModelError>>()?;
    let mut ratios: Vec<f64> = passes
        .iter()
        .map(|&(seconds, rate)| flops as f64 / seconds / 1e9 / rate)
        .collect();
    ratios.sort_by(f64::total_cmp);
    let mut times: Vec<f64> = passes.iter().map(|&(seconds, _)| seconds).collect();
    times.sort_by(f64::total_cmp);
    let median_s = times[times.len() / 2];
    // Stage breakdown from separate passes, so the timed passes above stay
    // free of the extra clock reads.
    let stages = (0..repeats.max(1))
        .map(|_| model.forward_stage_seconds(&input))
        .collect::<Result<Vec<_>, _>>()?;
    let median = |pick: fn(&StageSeconds) -> f64| {
        let mut values: Vec<f64> = stages.iter().map(pick).collect();
        values.sort_by(f64::total_cmp);
        values[values.len() / 2]
    };
    let stage_seconds = StageSeconds {
        encoder: median(|s| s.encoder),
        metadata: median(|s| s.metadata),
        decoder: median(|s| s.decoder),
        point_head: median(|s| s.point_head),
        raymap_heads: median(|s| s.raymap_heads),
    };
    Ok(BenchRow {
        preset: preset.to_string(),
        frames,
        params,
        flops,
        median_s,
        min_s: times[0],
        gflops: flops as f64 / median_s / 1e9,
        best_gflops: flops as f64 / times[0] / 1e9,
        stage_flops,
        stage_seconds,
        paired_ratio: ratios[ratios.len() / 2],
    })
}

/// Times forward passes of the `small` (and optionally `large`) presets with
/// random weights, and the matmul reference rate, on `device`.
pub fn bench_forward(options: &BenchOptions, device: &Device) -> Result<BenchReport, ModelError> {
    // The reference rate is measured before and after the model passes and
    // the best kept: one measurement at the start swung between 210 and 310
    // GFLOP/s from run to run on a shared machine, and the ratio with it.
    let matmul_before = matmul_gflops(device, options.matmul_size, 5)?;
    let mut rows = vec![bench_model(
        "small",
        &ModelConfig::small(),
        options.small_frames,
        options.repeats,
        options.matmul_size,
        device,
    )?];
    if let Some(frames) = options.large_frames {
        // Large forwards are slow on CPU: fewer repeats.
        let repeats = options.repeats.min(2);
        rows.push(bench_model(
            "large",
            &ModelConfig::large(),
            frames,
            repeats,
            options.matmul_size,
            device,
        )?);
    }
    let matmul = matmul_before.max(matmul_gflops(device, options.matmul_size, 5)?);
    Ok(BenchReport {
        device: format!("{device:?}"),
        matmul_size: options.matmul_size,
        matmul_gflops: matmul,
        rows,
    })
}

impl fmt::Display for BenchReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "device {}: f32 matmul {n}x{n}: {:.1} GFLOP/s",
            self.device,
            self.matmul_gflops,
            n = self.matmul_size
        )?;
        writeln!(
            f,
            "{:<7} {:>6} {:>12} {:>9} {:>9} {:>9} {:>9} {:>9} {:>7} {:>7}",
            "preset",
            "frames",
            "params",
            "GFLOP",
            "median s",
            "min s",
            "GFLOP/s",
            "best",
            "median",
            "best"
        )?;
        writeln!(
            f,
            "{:<7} {:>6} {:>12} {:>9} {:>9} {:>9} {:>9} {:>9} {:>7} {:>7}",
            "", "", "", "/forward", "", "", "median", "GFLOP/s", "/matmul", "/matmul"
        )?;
        for row in &self.rows {
            writeln!(
                f,
                "{:<7} {:>6} {:>12} {:>9.2} {:>9.4} {:>9.4} {:>9.1} {:>9.1} {:>6.0}% {:>6.0}%",
                row.preset,
                row.frames,
                row.params,
                row.flops as f64 / 1e9,
                row.median_s,
                row.min_s,
                row.gflops,
                row.best_gflops,
                100.0 * row.gflops / self.matmul_gflops,
                100.0 * row.best_gflops / self.matmul_gflops
            )?;
        }
        for row in &self.rows {
            writeln!(
                f,
                "{} {} frames: median of per-pass ratios (each pass against the matmul rate measured just before it): {:.0}%",
                row.preset,
                row.frames,
                100.0 * row.paired_ratio
            )?;
        }
        for row in &self.rows {
            writeln!(
                f,
                "{} {} frames by stage (median):  {:>8} {:>6} {:>8} {:>8} {:>7}",
                row.preset, row.frames, "seconds", "share", "GFLOP", "GFLOP/s", "/matmul"
            )?;
            let (s, fl) = (&row.stage_seconds, &row.stage_flops);
            let total_s = s.encoder + s.metadata + s.decoder + s.point_head + s.raymap_heads;
            for (name, seconds, flops) in [
                ("encoder", s.encoder, fl.encoder),
                ("metadata", s.metadata, fl.metadata),
                ("decoder", s.decoder, fl.decoder),
                ("DPT point head", s.point_head, fl.point_head),
                ("raymap heads", s.raymap_heads, fl.raymap_heads),
            ] {
                let rate = flops as f64 / seconds.max(1e-12) / 1e9;
                writeln!(
                    f,
                    "  {:<30} {:>8.4} {:>5.0}% {:>8.2} {:>8.1} {:>6.0}%",
                    name,
                    seconds,
                    100.0 * seconds / total_s.max(1e-12),
                    flops as f64 / 1e9,
                    rate,
                    100.0 * rate / self.matmul_gflops
                )?;
            }
        }
        Ok(())
    }
}
