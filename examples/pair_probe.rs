//! What yaw a model predicts between two frames of different cameras with no
//! metadata: renders metadata-free two-frame training samples (scene seeds
//! from the training range) and prints, per pair, the true yaw of the second
//! frame's mean ray in the reference camera and the yaw of the predicted
//! pose raymap's mean ray, then the least-squares slope of predicted over
//! true yaw (1: the model tells the cameras apart, 0: it puts every camera
//! where the reference looks) and the median error.
//!
//! `cargo run --release --example pair_probe -- MODEL_DIR [PAIRS [SEED [LAST_STEP]]]`
//!
//! Samples are `(SEED, step)` for steps 1, 2, ... (pairs of one camera are
//! skipped). With `PROBE_TRAIN_CONFIG=train-config.json` they are drawn with
//! that run's sample config, so that `SEED` = its seed gives the very pairs
//! it trained on; without it, the default sample config (seed 77 is not a
//! training seed of any run in models/).
use std::path::Path;

use candle_core::Device;
use rig3r::model::Rig3r;
use rig3r::train::config::SynthSampleConfig;
use rig3r::train::{SampleSource, SynthSource};

/// Yaw (degrees, left positive as seen from the reference camera: -x) of the
/// mean of the rays of one frame whose mask is set.
fn mean_ray_yaw(directions: &[f32], mask: &[f32]) -> f64 {
    let mut sum = [0f64; 3];
    for (ray, m) in directions.chunks_exact(3).zip(mask) {
        if *m > 0.0 {
            for (s, r) in sum.iter_mut().zip(ray) {
                *s += *r as f64;
            }
        }
    }
    (-sum[0]).atan2(sum[2]).to_degrees()
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let dir = args
        .next()
        .ok_or_else(|| anyhow::anyhow!("usage: pair_probe MODEL_DIR [PAIRS [SEED [LAST_STEP]]]"))?;
    let wanted: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(40);
    let seed: u64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(77);
    let last_step: u64 = args
        .next()
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(100 * wanted as u64);
    let model = Rig3r::load_dir(Path::new(&dir), &Device::Cpu)?;
    // The training run's sample config (so that seed and step give its
    // samples), with every metadata field dropped.
    let config = match std::env::var_os("PROBE_TRAIN_CONFIG") {
        Some(path) => {
            let train: rig3r::train::config::TrainConfig =
                serde_json::from_str(&std::fs::read_to_string(path)?)?;
            SynthSampleConfig {
                no_metadata_probability: 1.0,
                min_frames: 2,
                ..train.synth
            }
        }
        None => SynthSampleConfig {
            metadata_dropout: 1.0,
            ..SynthSampleConfig::default()
        },
    };
    let source = SynthSource::new(model.config(), 2, config);
    let (mut true_yaws, mut predicted_yaws) = (Vec::new(), Vec::new());
    println!("true yaw  predicted yaw  (second frame, degrees)  sample");
    let mut step = 0u64;
    while true_yaws.len() < wanted && step < last_step {
        step += 1;
        let sample = source.sample(seed, step, 0)?;
        if sample.frames[0].camera == sample.frames[1].camera {
            continue;
        }
        let prediction = model.forward(&sample.to_input(&Device::Cpu)?)?;
        let frames = prediction.to_frames()?;
        let pixels = sample.height * sample.width;
        let mask = &sample.ray_mask[pixels..2 * pixels];
        let truth = mean_ray_yaw(&sample.pose_directions[3 * pixels..6 * pixels], mask);
        let rays: Vec<f32> = frames[1]
            .pose_raymap
            .chunks_exact(6)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect();
        let predicted = mean_ray_yaw(&rays, mask);
        println!("{truth:>8.1}  {predicted:>13.1}  {}", sample.description);
        true_yaws.push(truth);
        predicted_yaws.push(predicted);
    }
    let dot: f64 = true_yaws
        .iter()
        .zip(&predicted_yaws)
        .map(|(t, p)| t * p)
        .sum();
    let norm: f64 = true_yaws.iter().map(|t| t * t).sum();
    let error: Vec<f64> = true_yaws
        .iter()
        .zip(&predicted_yaws)
        // Wrapped: 153 and -153 degrees are 54 apart.
        .map(|(t, p)| ((t - p + 540.0) % 360.0 - 180.0).abs())
        .collect();
    // Left or right of the reference, for pairs more than 10 degrees apart.
    let turned: Vec<(f64, f64)> = true_yaws
        .iter()
        .zip(&predicted_yaws)
        .filter(|(t, _)| t.abs() > 10.0)
        .map(|(t, p)| (*t, *p))
        .collect();
    let side_right = turned.iter().filter(|(t, p)| t * p > 0.0).count();
    let mut sorted = error;
    sorted.sort_by(|a, b| a.total_cmp(b));
    println!(
        "{} pairs: slope predicted/true {:.2}, median |error| {:.1} deg, side right {side_right}/{}",
        true_yaws.len(),
        dot / norm.max(1e-12),
        sorted.get(sorted.len() / 2).copied().unwrap_or(f64::NAN),
        turned.len()
    );
    Ok(())
}
