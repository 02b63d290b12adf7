//! Training-step benchmark (`rig3r bench train`): seconds per optimizer
//! step of the `small` preset on synthetic samples, the FLOP rate that
//! implies, and this machine's f32 matmul rate measured in the same run.

use std::fmt;
use std::sync::Arc;

use candle_core::Device;

use super::config::TrainConfig;
use super::sample::SynthSource;
use super::trainer::Trainer;
use super::TrainError;
use crate::model::{flops_per_forward, matmul_gflops, ModelConfig};

/// Side of the reference matmul.
const MATMUL_SIZE: usize = 1024;

/// Benchmark results; `Display` prints them.
#[derive(Debug, Clone)]
pub struct TrainBenchReport {
    pub frames_per_sample: usize,
    /// Timed steps (after one warm-up step).
    pub steps: usize,
    pub median_s: f64,
    pub min_s: f64,
    /// Forward + backward FLOPs per step, counted as three forwards (the
    /// backward of a matmul is two matmuls of the same size).
    pub flops_per_step: u64,
    /// Best f32 matmul GFLOP/s, before and after the steps.
    pub matmul_gflops: f64,
    /// Median over the steps of each step's GFLOP/s divided by the matmul
    /// rate measured just before it.
    pub paired_ratio: f64,
}

/// Times `steps` training steps of `model` with `frames_per_sample`-frame
/// synthetic samples (the samples of steps 1.. of seed 0).
pub fn bench_training(
    model: &ModelConfig,
    frames_per_sample: usize,
    steps: usize,
) -> Result<TrainBenchReport, TrainError> {
    let device = Device::Cpu;
    let config = TrainConfig {
        frames_per_sample,
        ..TrainConfig::default()
    };
    let source = Arc::new(SynthSource::new(
        model,
        frames_per_sample,
        config.synth.clone(),
    ));
    let mut trainer = Trainer::new(config, model.clone(), source, &device)?;
    let matmul_before = matmul_gflops(&device, MATMUL_SIZE, 5)?;
    trainer.step_once()?;
    let flops_per_step = 3 * flops_per_forward(model, frames_per_sample).total();
    let mut passes = Vec::with_capacity(steps.max(1));
    for _ in 0..steps.max(1) {
        let rate = matmul_gflops(&device, MATMUL_SIZE, 2)?;
        // Samples are rendered outside the timed step.
        let samples = trainer.next_samples()?;
        let record = trainer.train_step(&samples)?;
        passes.push((record.seconds, rate));
    }
    let matmul = matmul_before.max(matmul_gflops(&device, MATMUL_SIZE, 5)?);
    let mut ratios: Vec<f64> = passes
        .iter()
        .map(|&(seconds, rate)| flops_per_step as f64 / seconds / 1e9 / rate)
        .collect();
    ratios.sort_by(f64::total_cmp);
    let mut times: Vec<f64> = passes.iter().map(|&(seconds, _)| seconds).collect();
    times.sort_by(f64::total_cmp);
    Ok(TrainBenchReport {
        frames_per_sample,
        steps: times.len(),
        median_s: times[times.len() / 2],
        min_s: times[0],
        flops_per_step,
        matmul_gflops: matmul,
        paired_ratio: ratios[ratios.len() / 2],
    })
}

impl fmt::Display for TrainBenchReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let rate = |seconds: f64| self.flops_per_step as f64 / seconds / 1e9;
        writeln!(
            f,
            "device Cpu: f32 matmul {MATMUL_SIZE}x{MATMUL_SIZE}: {:.1} GFLOP/s",
            self.matmul_gflops
        )?;
        writeln!(
            f,
            "training step, small preset, {} frames per sample, {} steps after a warm-up:",
            self.frames_per_sample, self.steps
        )?;
        writeln!(
            f,
            "  median {:.3} s ({:.0} samples/h), best {:.3} s; {:.2} GFLOP per step (3 forwards)",
            self.median_s,
            3600.0 / self.median_s,
            self.min_s,
            self.flops_per_step as f64 / 1e9
        )?;
        writeln!(
            f,
            "  median {:.1} GFLOP/s = {:.0}% of matmul, best {:.0}%; median of per-step ratios (each against the matmul rate just before it): {:.0}%",
            rate(self.median_s),
            100.0 * rate(self.median_s) / self.matmul_gflops,
            100.0 * rate(self.min_s) / self.matmul_gflops,
            100.0 * self.paired_ratio
        )
    }
}
