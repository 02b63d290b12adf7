//! How long a model's predicted translations are against the targets, on
//! training-distribution 24-frame samples (12 unless a count is given) with
//! every metadata field kept, or with none (`none`), how far apart it puts
//! the frames of different timesteps and of one timestep against the
//! targets, and the ego gains that divide its shrink of the ego motion out
//! (the model cards' ego-motion diagnosis, and their `ego_gain.json`; the
//! calibrated gain also per number of cameras in a sample, for
//! `calibrated_by_cameras`), and
//! how the predicted ego motion follows the true one (frame pairs of
//! different timesteps binned by their true distance over the rig's size).
//!
//! It also prints the two terms of each raymap loss (direction and centre
//! errors, before beta), and the ego motion of centres refitted to the
//! model's own pointmap (each frame's centre scaled so that its points lie on
//! its rays): whether the pointmap holds a better ego motion than the raymap.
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
    let (mut fitted_across, mut fitted_within) = (Vec::new(), Vec::new());
    let mut fitted_by_displacement = vec![Vec::new(); DISPLACEMENT_EDGES.len() + 1];
    // Per displacement bin: predicted over true distance, and predicted
    // distance over the true rig size.
    let mut by_displacement = vec![(Vec::new(), Vec::new()); DISPLACEMENT_EDGES.len() + 1];
    // The same pairs binned by the predicted distance (in true rig sizes, as a
    // calibrated window is made metric): the true distance over the rig size,
    // what a correction of the predicted ego motion would map it to.
    let mut by_prediction = vec![Vec::new(); DISPLACEMENT_EDGES.len() + 1];
    // The two terms of each raymap loss (before beta): the mean direction
    // error over on-image pixels and the mean centre error over frames.
    let (mut pose_terms, mut rig_terms) = (LossTerms::default(), LossTerms::default());
    // Per camera count of a sample: its rig-raymap centre ratios and its
    // different-timestep distance ratios (the calibrated gain per rig size).
    let mut by_cameras: std::collections::BTreeMap<usize, (Vec<f64>, Vec<f64>)> =
        Default::default();
    for step in 0..samples {
        let sample = source.sample(77, 500_000 + step, 0)?;
        let cameras = sample
            .frames
            .iter()
            .map(|f| f.camera)
            .collect::<std::collections::BTreeSet<_>>()
            .len();
        let (rig_before, across_before) = (rig.len(), across_time.len());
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
        // Each frame's centre rescaled along itself so that its predicted
        // points lie on its predicted rays: s = sum c'P X / sum c'P c over the
        // valid pixels, P = I - d d' (d: the pixel's predicted direction).
        let fitted: Vec<Vector3<f64>> = (0..frames)
            .map(|k| {
                let c = centre(&pose_raymap, k);
                let (mut num, mut den) = (0.0, 0.0);
                for p in 0..pixels {
                    let i = k * pixels + p;
                    if sample.point_mask[i] == 0.0 {
                        continue;
                    }
                    let d = Vector3::new(
                        pose_raymap[i * 6] as f64,
                        pose_raymap[i * 6 + 1] as f64,
                        pose_raymap[i * 6 + 2] as f64,
                    );
                    let Some(d) = d.try_normalize(1e-9) else {
                        continue;
                    };
                    let x = vector(&pointmap, i);
                    let pc = c - d * d.dot(&c);
                    let px = x - d * d.dot(&x);
                    num += pc.dot(&px);
                    den += pc.dot(&pc);
                }
                if den > 1e-12 {
                    c * (num / den)
                } else {
                    c
                }
            })
            .collect();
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
                let fitted_distance = (fitted[i] - fitted[j]).norm();
                if same_timestep(i, j) {
                    within_time.push(predicted / target);
                    fitted_within.push(fitted_distance / target);
                } else {
                    across_time.push(predicted / target);
                    fitted_across.push(fitted_distance / target);
                    if let Some(size) = rig_size.filter(|s| *s > 0.01) {
                        fitted_by_displacement[displacement_bin(target / size)]
                            .push(fitted_distance / size);
                    }
                    if let Some(size) = rig_size.filter(|s| *s > 0.01) {
                        let bin = displacement_bin(target / size);
                        by_displacement[bin].0.push(predicted / target);
                        by_displacement[bin].1.push(predicted / size);
                        by_prediction[displacement_bin(predicted / size)].push(target / size);
                    }
                }
            }
        }
        pose_terms.add(
            &sample,
            &pose_raymap,
            &sample.pose_directions,
            &sample.pose_centres,
        );
        rig_terms.add(
            &sample,
            &rig_raymap,
            &sample.rig_directions,
            &sample.rig_centres,
        );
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
        let group = by_cameras.entry(cameras).or_default();
        group.0.extend_from_slice(&rig[rig_before..]);
        group.1.extend_from_slice(&across_time[across_before..]);
    }
    println!("calibrated ego gain by camera count of the sample: cameras, samples' frame pairs, rig-raymap centres, different-timestep distances, gain");
    for (cameras, (rig_ratios, across_ratios)) in &by_cameras {
        let (Some(r), Some(a)) = (
            median(rig_ratios.iter().copied()),
            median(across_ratios.iter().copied()),
        ) else {
            continue;
        };
        println!(
            "  {cameras}: {} pairs, {r:.2}, {a:.2}, gain {:.2}",
            across_ratios.len(),
            r / a
        );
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
    println!(
        "centres fitted to the pointmap, by true distance: median fitted distance (in rig sizes)"
    );
    for (bin, fitted) in fitted_by_displacement.into_iter().enumerate() {
        println!(
            "  {:>7}: {:.2}",
            range(bin),
            median(fitted).unwrap_or(f64::NAN)
        );
    }
    println!(
        "fitted / true distance: different timesteps {:.2}, one timestep {:.2}",
        median(fitted_across).unwrap_or(f64::NAN),
        median(fitted_within).unwrap_or(f64::NAN)
    );
    println!("the same pairs by predicted distance (in rig sizes): pairs, median true distance (in rig sizes)");
    for (bin, truth) in by_prediction.into_iter().enumerate() {
        let label = range(bin);
        println!(
            "  {label:>7}: {:>6} pairs, {:.2}",
            truth.len(),
            median(truth).unwrap_or(f64::NAN)
        );
    }
    println!(
        "raymap loss terms (before beta): pose directions {:.3}, pose centres {:.3}; rig directions {:.3}, rig centres {:.3}",
        pose_terms.direction_mean(),
        pose_terms.centre_mean(),
        rig_terms.direction_mean(),
        rig_terms.centre_mean()
    );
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

/// Sums of one raymap loss's two terms over samples (as `train::loss` takes
/// them: the centre is the pixel mean of the centre channels).
#[derive(Default)]
struct LossTerms {
    direction_sum: f64,
    pixels: f64,
    centre_sum: f64,
    frames: f64,
}

impl LossTerms {
    fn add(
        &mut self,
        sample: &rig3r::train::sample::TrainingSample,
        raymap: &[f32],
        directions: &[f32],
        centres: &[f32],
    ) {
        let pixels = sample.height * sample.width;
        // Three floats at `offset` of a flat buffer as a vector.
        let at = |values: &[f32], offset: usize| {
            Vector3::new(
                values[offset] as f64,
                values[offset + 1] as f64,
                values[offset + 2] as f64,
            )
        };
        for k in 0..sample.frames.len() {
            let mut centre = Vector3::zeros();
            for p in 0..pixels {
                let i = k * pixels + p;
                centre += at(raymap, 6 * i + 3);
                if sample.ray_mask[i] > 0.0 {
                    self.direction_sum += (at(raymap, 6 * i) - at(directions, 3 * i)).norm();
                    self.pixels += 1.0;
                }
            }
            centre /= pixels as f64;
            self.centre_sum += (centre - at(centres, 3 * k)).norm();
            self.frames += 1.0;
        }
    }

    fn direction_mean(&self) -> f64 {
        self.direction_sum / self.pixels.max(1.0)
    }

    fn centre_mean(&self) -> f64 {
        self.centre_sum / self.frames.max(1.0)
    }
}
