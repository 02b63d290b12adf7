//! Whether rig ID is limited by the clustering or by the rig raymaps: runs
//! logs with no metadata (as `eval`'s discovery rows do) and scores each
//! window's frames three ways against their true cameras:
//! - `default`: the shipped clustering (`DiscoveryConfig::default()`);
//! - `oracle k`: the same average-linkage clustering cut where it gives the
//!   window's true number of cameras (a bound no unsupervised cut can beat
//!   with this distance);
//! - `oracle k, rotation only`: as above with the centre and focal terms off.
//!
//! `cargo run --release --example rig_id_bound -- MODEL_DIR LOG...`
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rig3r::discovery::{cluster, observation, Clustering, DiscoveryConfig, RigObservation};
use rig3r::eval::metrics::rig_id_accuracy;
use rig3r::model::Rig3r;
use rig3r::pipeline::predict::ModelPredictor;
use rig3r::pipeline::{process_with_sink, PipelineError, ProcessOptions, WindowOutput, WindowSink};
use rig3r::rig::MetadataSelection;

/// Per camera count: accuracies (percent) of default, oracle k, rotation-only oracle k.
#[derive(Default)]
struct Bound {
    by_cameras: BTreeMap<usize, [Vec<f64>; 3]>,
}

/// Threshold bisection: average-linkage merge heights grow monotonically, so
/// the cluster count falls as the threshold rises. The last trial when no
/// threshold gives exactly k (ties in the merge heights).
fn cut_at(observations: &[RigObservation], k: usize, config: &DiscoveryConfig) -> Clustering {
    let (mut low, mut high) = (1e-6, 1e6f64);
    let mut trial = config.clone();
    loop {
        trial.threshold = (low * high).sqrt();
        let clustering = cluster(observations, &trial);
        let n = clustering.cameras.len();
        if n == k || high / low < 1.0 + 1e-9 {
            return clustering;
        }
        if n > k {
            low = trial.threshold;
        } else {
            high = trial.threshold;
        }
    }
}

impl WindowSink for Bound {
    fn window(&mut self, output: &WindowOutput<'_>) -> Result<(), PipelineError> {
        let Some(discovery) = output.discovery else {
            return Ok(());
        };
        let frames = &output.cameras.frames;
        let truth: Vec<usize> = discovery.frames.iter().map(|&f| frames[f].camera).collect();
        let observations: Vec<RigObservation> = discovery
            .frames
            .iter()
            .filter_map(|&f| observation(&frames[f], output.cameras.metres_per_unit))
            .collect();
        if observations.len() != truth.len() || truth.is_empty() {
            return Ok(());
        }
        let mut cameras: Vec<usize> = truth.clone();
        cameras.sort_unstable();
        cameras.dedup();
        let k = cameras.len();
        // Frames without a rig raymap count as wrong, as in eval.
        let scored = truth.len() as f64 / output.window.frames.len().max(1) as f64;
        let config = DiscoveryConfig::default();
        let rotation_only = DiscoveryConfig {
            centre_tolerance: 1e9,
            focal_tolerance: 1e9,
            ..config.clone()
        };
        let entry = self.by_cameras.entry(k).or_default();
        let labels = [
            discovery.clustering.labels.clone(),
            cut_at(&observations, k, &config).labels,
            cut_at(&observations, k, &rotation_only).labels,
        ];
        for (scores, labels) in entry.iter_mut().zip(labels) {
            if let Ok(accuracy) = rig_id_accuracy(&labels, &truth) {
                scores.push(accuracy * scored);
            }
        }
        Ok(())
    }
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let dir = args
        .next()
        .ok_or_else(|| anyhow::anyhow!("usage: rig_id_bound MODEL_DIR LOG..."))?;
    let logs: Vec<PathBuf> = args.map(PathBuf::from).collect();
    let model = Rig3r::load_dir(Path::new(&dir), &candle_core::Device::Cpu)?;
    let mut predictor = ModelPredictor {
        model,
        name: dir.clone(),
    };
    let mut bound = Bound::default();
    let scratch = std::env::temp_dir().join(format!("rig_id_bound-{}.mcap", std::process::id()));
    for log in &logs {
        let options = ProcessOptions {
            metadata: Some(MetadataSelection::NONE),
            ..Default::default()
        };
        let result = process_with_sink(
            log,
            &scratch,
            &mut predictor,
            &options,
            |_, _| {},
            &mut bound,
        );
        let _ = std::fs::remove_file(&scratch);
        result?;
    }
    println!("cameras  windows  rig ID %: default  oracle k  oracle k, rotation only");
    for (cameras, [default, oracle, rotation]) in &bound.by_cameras {
        let m = |v: &Vec<f64>| v.iter().sum::<f64>() / v.len() as f64;
        println!(
            "{cameras:>7}  {:>7}  {:>17.1}  {:>8.1}  {:>23.1}",
            default.len(),
            m(default),
            m(oracle),
            m(rotation)
        );
    }
    Ok(())
}
