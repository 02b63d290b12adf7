//! How long a model's predicted translations are against the targets, on
//! training-distribution 24-frame samples (12 unless a count is given) with
//! every metadata field kept, or with none (`none`), how far apart it puts
//! the frames of different timesteps and of one timestep against the
//! targets, and the ego gains that divide its shrink of the ego motion out
//! (the model cards' ego-motion diagnosis, and their `ego_gain.json`), and
//! how the predicted ego motion follows the true one (frame pairs of
//! different timesteps binned by their true distance over the rig's size):
//!   cargo run --release --example raymap_scale -- models/default
//!   cargo run --release --example raymap_scale -- models/metadata-free none 48
use nalgebra::Vector3;
use rig3r::model::Rig3r;
use rig3r::train::config::SynthSampleConfig;
use rig3r::train::sample::{SampleSource, SynthSource};
use rig3r::util::stats::median;

/// Bin edges of the true distance between two timesteps' frames, in units of
/// the sample's rig size (the median true distance between frames of one
/// timestep).
const DISPLACEMENT_EDGES: [f64; 7] = [0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0];

/// The bin of `DISPLACEMENT_EDGES` a distance (in rig sizes) falls in.
fn displacement_bin(rig_sizes: f64) -> usize {
    DISPLACEMENT_EDGES
        .iter()
        .take_while(|&&edge| rig_sizes > edge)
        .count()
}

fn main() -> anyhow::Result<()> {
    let dir = std::env::args()
        .nth(1)
        .ok_or_else(|| anyhow::anyhow!("usage: raymap_scale MODEL_DIR [all|none] [SAMPLES]"))?;
    let metadata_dropout = match std::env::args().nth(2).as_deref() {
        None | Some("all") => 0.0,
        Some("none") => 1.0,
        Some(other) => anyhow::bail!("metadata is all or none, not {other}"),
    };
    let samples: u64 = match std::env::args().nth(3) {
        None => 12,
        Some(n) => n
            .parse()
            .map_err(|_| anyhow::anyhow!("SAMPLES is a count, not {n}"))?,
    };
    let device = candle_core::Device::Cpu;
    let model = Rig3r::load_dir(std::path::Path::new(&dir), &device)?;
    let config = SynthSampleConfig {
        metadata_dropout,
        augment: false,
        crop_probability: 0.0,
        max_stride: 8,
        ..Default::default()
    };
    let source = SynthSource::new(model.config(), 24, config);
    let (mut rig, mut pose, mut points) = (Vec::new(), Vec::new(), Vec::new());
    // Distances between predicted centres over the targets', for frame pairs
    // of different timesteps (ego motion) and of one timestep (the rig).
    let (mut across_time, mut within_time) = (Vec::new(), Vec::new());
    // Per displacement bin: predicted over true distance, and predicted
    // distance over the true rig size.
    let mut by_displacement = vec![(Vec::new(), Vec::new()); DISPLACEMENT_EDGES.len() + 1];
    // The same pairs binned by the predicted distance (in true rig sizes, as a
    // calibrated window is made metric): the true distance over the rig size,
    // what a correction of the predicted ego motion would map it to.
    let mut by_prediction = vec![Vec::new(); DISPLACEMENT_EDGES.len() + 1];
    for step in 0..samples {
        let sample = source.sample(77, 500_000 + step, 0)?;
        let prediction = model.forward(&sample.to_input(&device)?)?;
        let pixels = sample.height * sample.width;
        let pose_raymap: Vec<f32> = prediction.pose_raymap.flatten_all()?.to_vec1()?;
        let rig_raymap: Vec<f32> = prediction.rig_raymap.flatten_all()?.to_vec1()?;
        let pointmap: Vec<f32> = prediction.pointmap.flatten_all()?.to_vec1()?;
        // The loss's predicted centre: the pixel mean of the centre channels.
        let centre = |raymap: &[f32], k: usize| {
            (0..pixels)
                .map(|p| {
                    let i = (k * pixels + p) * 6;
                    Vector3::new(
                        raymap[i + 3] as f64,
                        raymap[i + 4] as f64,
                        raymap[i + 5] as f64,
                    )
                })
                .sum::<Vector3<f64>>()
                / pixels as f64
        };
        let vector = |v: &[f32], k: usize| {
            Vector3::new(v[3 * k] as f64, v[3 * k + 1] as f64, v[3 * k + 2] as f64)
        };
        let frames = sample.frames.len();
        let same_timestep =
            |i: usize, j: usize| sample.frames[i].timestep == sample.frames[j].timestep;
        let target_distance = |i: usize, j: usize| {
            (vector(&sample.pose_centres, i) - vector(&sample.pose_centres, j)).norm()
        };
        let rig_size = median(
            (0..frames)
                .flat_map(|i| (i + 1..frames).map(move |j| (i, j)))
                .filter(|&(i, j)| same_timestep(i, j))
                .map(|(i, j)| target_distance(i, j)),
        );
        for i in 0..frames {
            for j in i + 1..frames {
                let target = target_distance(i, j);
                if target < 0.01 {
                    continue;
                }
                let predicted = (centre(&pose_raymap, i) - centre(&pose_raymap, j)).norm();
                if same_timestep(i, j) {
                    within_time.push(predicted / target);
                } else {
                    across_time.push(predicted / target);
                    if let Some(size) = rig_size.filter(|s| *s > 0.01) {
                        let bin = displacement_bin(target / size);
                        by_displacement[bin].0.push(predicted / target);
                        by_displacement[bin].1.push(predicted / size);
                        by_prediction[displacement_bin(predicted / size)].push(target / size);
                    }
                }
            }
        }
        for k in 0..frames {
            let rig_target = vector(&sample.rig_centres, k);
            let pose_target = vector(&sample.pose_centres, k);
            if rig_target.norm() > 0.01 {
                rig.push(centre(&rig_raymap, k).norm() / rig_target.norm());
            }
            if pose_target.norm() > 0.05 {
                pose.push(centre(&pose_raymap, k).norm() / pose_target.norm());
            }
            for p in 0..pixels {
                let i = k * pixels + p;
                let target = vector(&sample.pointmap, i);
                if sample.point_mask[i] > 0.0 && target.norm() > 0.05 {
                    points.push(vector(&pointmap, i).norm() / target.norm());
                }
            }
        }
    }
    println!("frame pairs of different timesteps by true distance (in rig sizes): pairs, median predicted / true distance, median predicted distance (in rig sizes)");
    let range = |bin: usize| {
        let low = if bin == 0 {
            0.0
        } else {
            DISPLACEMENT_EDGES[bin - 1]
        };
        match DISPLACEMENT_EDGES.get(bin) {
            Some(high) => format!("{low}-{high}"),
            None => format!("> {low}"),
        }
    };
    for (bin, (ratios, predicted)) in by_displacement.into_iter().enumerate() {
        let label = range(bin);
        println!(
            "  {label:>7}: {:>6} pairs, {:.2}, {:.2}",
            ratios.len(),
            median(ratios).unwrap_or(f64::NAN),
            median(predicted).unwrap_or(f64::NAN)
        );
    }
    println!("the same pairs by predicted distance (in rig sizes): pairs, median true distance (in rig sizes)");
    for (bin, truth) in by_prediction.into_iter().enumerate() {
        let label = range(bin);
        println!(
            "  {label:>7}: {:>6} pairs, {:.2}",
            truth.len(),
            median(truth).unwrap_or(f64::NAN)
        );
    }
    let (across_pairs, within_pairs) = (across_time.len(), within_time.len());
    let [pose, rig, points, across, within] = [pose, rig, points, across_time, within_time]
        .map(|ratios| median(ratios).unwrap_or(f64::NAN));
    println!(
        "median |predicted| / |target| over {samples} samples: pose-raymap centres {pose:.2}, rig-raymap centres {rig:.2}, points {points:.2}"
    );
    println!(
        "median predicted / target distance between pose-raymap centres: frames of different timesteps {across:.2} ({across_pairs} pairs), of one timestep {within:.2} ({within_pairs} pairs)"
    );
    // A calibrated window is made metric by its rig-raymap baselines, so its
    // ego motion comes out `across / rig` of the truth; a window placed from an
    // estimated rig keeps the pose raymap's spread of one timestep.
    println!(
        "ego gains: calibrated {:.2} (rig-raymap centres over different-timestep distances), estimated {:.2} (one timestep's distances over different timesteps')",
        rig / across,
        within / across
    );
    Ok(())
}
