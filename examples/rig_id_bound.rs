//! Whether rig ID is limited by the clustering or by the rig raymaps: runs
//! logs with no metadata (as `eval`'s discovery rows do) and scores each
//! window's frames several ways against their true cameras:
//! - `model's`: the clustering `process` would use with this model (its
//!   directory's `discovery.json`, else `DiscoveryConfig::default()`);
//! - `oracle k`: the same average-linkage clustering cut where it gives the
//!   window's true number of cameras (a bound no unsupervised cut can beat
//!   with this distance);
//! - `oracle k, rotation only`: as above with the centre and focal terms off;
//! - `cut only`: the model's clustering without its size refinement
//!   (`size_merge_threshold` 0), the average-linkage cut alone;
//! - `xS`: the model's clustering with its merge threshold times S (every
//!   tolerance scaled alike), for each S of `--scales` (default 2,3): a
//!   setting that could ship with a model whose frames of one camera spread
//!   wider;
//! - `K passes (mode)`, with `--passes K`: the model's clustering on pairwise
//!   distances averaged over K model runs of the window (the first as
//!   `process` runs it, the others varied by `--pass-mode`): whether test-time
//!   augmentation would help discovery.
//!
//! Each with the mean number of clusters per window, which must stay 1 on
//! monocular logs.
//!
//! `cargo run --release --example rig_id_bound -- MODEL_DIR [--passes K] [--pass-mode reference|labels|flip] [--scales 2,3,4] LOG...`
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rig3r::discovery::{
    cluster, cluster_distances, cluster_window, distance_matrix, observation, refine_by_size,
    rig_scale, Clustering, DiscoveryConfig, RigObservation,
};
use rig3r::eval::metrics::rig_id_accuracy;
use rig3r::model::Rig3r;
use rig3r::pipeline::predict::{ModelPredictor, WindowPredictor};
use rig3r::pipeline::{
    decode_window, process_with_sink, PipelineError, ProcessOptions, WindowOutput, WindowSink,
};
use rig3r::rig::MetadataSelection;

/// How the extra passes of `--passes` vary the model's input.
#[derive(Clone, Copy, PartialEq)]
enum PassMode {
    /// Another frame of the window first, as the reference.
    Reference,
    /// Same order; the other frames get other position labels (distinct, from
    /// 1..64, ascending, as in training).
    Labels,
    /// Every image mirrored left-right: the rig mirrors too, and a reflection
    /// keeps the distances between rotations and between centres.
    Flip,
}

/// Rig ID accuracies (percent) and cluster counts of the windows, for one clustering.
type Scores = (Vec<f64>, Vec<f64>);

/// Per camera count and clustering (the model's, oracle k, rotation-only oracle
/// k, then one per threshold scale): rig ID accuracies (percent) and cluster
/// counts of the windows.
struct Bound {
    config: DiscoveryConfig,
    scales: Vec<f64>,
    /// Model passes per window for the `passes` column (1: no such column).
    passes: usize,
    pass_mode: PassMode,
    /// A second copy of the model for the extra passes (the pipeline holds the
    /// first); only with `--passes` above 1.
    predictor: Option<ModelPredictor>,
    by_cameras: BTreeMap<usize, Vec<Scores>>,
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

impl Bound {
    /// The model's clustering on distances averaged over `passes` model runs,
    /// each with another frame of the window moved to the front as the
    /// reference: the rig raymaps of the runs are in different frames, but
    /// the distance between two frames' cameras does not depend on it.
    fn multi_pass(
        &mut self,
        output: &WindowOutput<'_>,
        decoded: &[usize],
        observations: &[RigObservation],
    ) -> Result<Clustering, PipelineError> {
        let window = output.window;
        let frames = &output.cameras.frames;
        let keys: Vec<(usize, usize)> = decoded
            .iter()
            .map(|&f| (frames[f].timestep, frames[f].camera))
            .collect();
        let scale = rig_scale(observations, self.config.min_rig_scale);
        let mut sum = distance_matrix(observations, scale, &self.config);
        let mut runs = 1.0;
        let n = window.frames.len();
        let Some(predictor) = self.predictor.as_mut() else {
            let cut = cluster_distances(observations, sum.clone(), scale, &self.config);
            return Ok(refine_by_size(observations, &sum, cut, &self.config));
        };
        for pass in 1..self.passes {
            let mut permuted = window.clone();
            match self.pass_mode {
                PassMode::Reference => {
                    let reference = pass * n / self.passes;
                    let mut order: Vec<usize> = vec![reference];
                    order.extend((0..n).filter(|&k| k != reference));
                    permuted.frames = order
                        .iter()
                        .enumerate()
                        .map(|(position, &k)| {
                            let mut frame = window.frames[k].clone();
                            frame.metadata.frame_index = position;
                            frame
                        })
                        .collect();
                }
                PassMode::Labels => {
                    // xorshift64, seeded by the pass: reproducible labels.
                    let mut state = (pass as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
                    let mut pool: Vec<usize> = (1..64).collect();
                    let mut labels = Vec::new();
                    for _ in 1..n.min(64) {
                        state ^= state << 13;
                        state ^= state >> 7;
                        state ^= state << 17;
                        let k = (state % pool.len() as u64) as usize;
                        labels.push(pool.swap_remove(k));
                    }
                    labels.sort_unstable();
                    for (frame, label) in permuted.frames.iter_mut().skip(1).zip(labels) {
                        frame.metadata.frame_index = label;
                    }
                }
                PassMode::Flip => {
                    let width = predictor.config().image_width;
                    for frame in permuted.frames.iter_mut() {
                        for row in frame.image.chunks_mut(width) {
                            row.reverse();
                        }
                        for row in frame.valid.chunks_mut(width) {
                            row.reverse();
                        }
                    }
                }
            }
            let predictions = predictor.predict(&permuted)?;
            let cameras = decode_window(&permuted, &predictions, None)?;
            let found: Option<Vec<RigObservation>> = keys
                .iter()
                .map(|key| {
                    cameras
                        .frames
                        .iter()
                        .find(|f| (f.timestep, f.camera) == *key)
                        .and_then(|f| observation(f, None))
                })
                .collect();
            let Some(pass_observations) = found else {
                continue;
            };
            let pass_scale = rig_scale(&pass_observations, self.config.min_rig_scale);
            let d = distance_matrix(&pass_observations, pass_scale, &self.config);
            for (row, pass_row) in sum.iter_mut().zip(&d) {
                for (value, pass_value) in row.iter_mut().zip(pass_row) {
                    *value += pass_value;
                }
            }
            runs += 1.0;
        }
        for row in &mut sum {
            for value in row.iter_mut() {
                *value /= runs;
            }
        }
        let cut = cluster_distances(observations, sum.clone(), scale, &self.config);
        Ok(refine_by_size(observations, &sum, cut, &self.config))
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
        let config = self.config.clone();
        let rotation_only = DiscoveryConfig {
            centre_tolerance: 1e9,
            focal_tolerance: 1e9,
            ..config.clone()
        };
        let cut_only = DiscoveryConfig {
            size_merge_threshold: 0.0,
            ..config.clone()
        };
        let mut clusterings = vec![
            discovery.clustering.clone(),
            cluster(&observations, &cut_only),
            cut_at(&observations, k, &config),
            cut_at(&observations, k, &rotation_only),
        ];
        if self.passes > 1 {
            clusterings.push(self.multi_pass(output, &discovery.frames, &observations)?);
        }
        for scale in &self.scales {
            let wider = DiscoveryConfig {
                threshold: config.threshold * scale,
                ..config.clone()
            };
            clusterings.push(cluster_window(&observations, &wider));
        }
        let entry = self
            .by_cameras
            .entry(k)
            .or_insert_with(|| vec![Default::default(); clusterings.len()]);
        for ((scores, counts), clustering) in entry.iter_mut().zip(clusterings) {
            if let Ok(accuracy) = rig_id_accuracy(&clustering.labels, &truth) {
                scores.push(accuracy * scored);
                counts.push(clustering.cameras.len() as f64);
            }
        }
        Ok(())
    }
}

fn main() -> anyhow::Result<()> {
    let usage = "usage: rig_id_bound MODEL_DIR [--passes K] [--pass-mode reference|labels|flip] [--scales 2,3,4] LOG...";
    let mut args = std::env::args().skip(1).peekable();
    let dir = args.next().ok_or_else(|| anyhow::anyhow!(usage))?;
    let mut scales = vec![2.0, 3.0];
    let mut passes = 1;
    if args.peek().map(String::as_str) == Some("--passes") {
        args.next();
        let value = args.next().ok_or_else(|| anyhow::anyhow!(usage))?;
        passes = value
            .parse::<usize>()
            .map_err(|e| anyhow::anyhow!("--passes {value}: {e}"))?;
        anyhow::ensure!(passes >= 1, "--passes {value}: at least 1");
    }
    let mut pass_mode = PassMode::Reference;
    if args.peek().map(String::as_str) == Some("--pass-mode") {
        args.next();
        pass_mode = match args.next().as_deref() {
            Some("reference") => PassMode::Reference,
            Some("labels") => PassMode::Labels,
            Some("flip") => PassMode::Flip,
            other => anyhow::bail!("--pass-mode {other:?}: reference, labels or flip; {usage}"),
        };
    }
    if args.peek().map(String::as_str) == Some("--scales") {
        args.next();
        let list = args.next().ok_or_else(|| anyhow::anyhow!(usage))?;
        scales = list
            .split(',')
            .map(|s| s.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|e| anyhow::anyhow!("--scales {list}: {e}"))?;
        anyhow::ensure!(
            scales.iter().all(|s| s.is_finite() && *s > 0.0),
            "--scales {list}: each scale must be a positive number"
        );
    }
    let logs: Vec<PathBuf> = args.map(PathBuf::from).collect();
    anyhow::ensure!(!logs.is_empty(), usage);
    let model = Rig3r::load_dir(Path::new(&dir), &candle_core::Device::Cpu)?;
    let mut predictor = ModelPredictor {
        model,
        name: dir.clone(),
    };
    let config = DiscoveryConfig::for_model_dir(Path::new(&dir))?;
    let mut bound = Bound {
        config: config.clone(),
        scales: scales.clone(),
        passes,
        pass_mode,
        predictor: if passes > 1 {
            Some(ModelPredictor {
                model: Rig3r::load_dir(Path::new(&dir), &candle_core::Device::Cpu)?,
                name: dir.clone(),
            })
        } else {
            None
        },
        by_cameras: BTreeMap::new(),
    };
    let scratch = std::env::temp_dir().join(format!("rig_id_bound-{}.mcap", std::process::id()));
    for log in &logs {
        let options = ProcessOptions {
            metadata: Some(MetadataSelection::NONE),
            discovery: config.clone(),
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
    let mut columns = vec![
        "model's".to_string(),
        "cut only".into(),
        "oracle k".into(),
        "oracle k, rotation only".into(),
    ];
    if passes > 1 {
        let mode = match pass_mode {
            PassMode::Reference => "references",
            PassMode::Labels => "labels",
            PassMode::Flip => "flip",
        };
        columns.push(format!("{passes} passes ({mode})"));
    }
    columns.extend(scales.iter().map(|s| format!("x{s}")));
    println!(
        "cameras  windows  rig ID % (mean clusters per window): {}",
        columns.join(" | ")
    );
    let mean = |v: &Vec<f64>| v.iter().sum::<f64>() / v.len().max(1) as f64;
    for (cameras, entry) in &bound.by_cameras {
        let cells: Vec<String> = entry
            .iter()
            .map(|(scores, counts)| format!("{:.1} ({:.2})", mean(scores), mean(counts)))
            .collect();
        println!(
            "{cameras:>7}  {:>7}  {}",
            entry.first().map_or(0, |(scores, _)| scores.len()),
            cells.join(" | ")
        );
    }
    Ok(())
}
