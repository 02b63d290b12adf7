//! How long a model's predicted translations are against the targets, on
//! training-distribution 24-frame samples (12 unless a count is given) with
//! every metadata field kept, or with none (`none`), how far apart it puts
//! the frames of different timesteps and of one timestep against the
//! targets, and the ego gains that divide its shrink of the ego motion out
//! (the model cards' ego-motion diagnosis, and their `ego_gain.json`):
//!   cargo run --release --example raymap_scale -- models/default
//!   cargo run --release --example raymap_scale -- models/metadata-free none 48
use nalgebra::Vector3;
use rig3r::model::Rig3r;
use rig3r::train::config::SynthSampleConfig;
use rig3r::train::sample::{SampleSource, SynthSource};
use rig3r::util::stats::median;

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
        for i in 0..frames {
            for j in i + 1..frames {
                let target =
                    (vector(&sample.pose_centres, i) - vector(&sample.pose_centres, j)).norm();
                if target < 0.01 {
                    continue;
                }
                let predicted = (centre(&pose_raymap, i) - centre(&pose_raymap, j)).norm();
                if sample.frames[i].timestep == sample.frames[j].timestep {
                    within_time.push(predicted / target);
                } else {
                    across_time.push(predicted / target);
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
