//! Uniform average of the weights of several model directories of one config
//! (e.g. the `model/` snapshots a run leaves at each checkpoint): with one
//! sample per step the weights wander from checkpoint to checkpoint, and
//! their mean is a smoother model (stochastic weight averaging).
//!
//! `cargo run --release --example average_weights -- OUT_DIR MODEL_DIR...`
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use candle_core::{DType, Device, Tensor};
use rig3r::model::{Rig3r, CONFIG_FILE, WEIGHTS_FILE};

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let out = PathBuf::from(args.next().context(
        "usage: average_weights OUT_DIR MODEL_DIR... (each with config.json + model.safetensors)",
    )?);
    let dirs: Vec<PathBuf> = args.map(PathBuf::from).collect();
    let Some(first) = dirs.first() else {
        bail!("no model directories to average");
    };
    let config = std::fs::read_to_string(first.join(CONFIG_FILE))
        .with_context(|| format!("reading {}", first.join(CONFIG_FILE).display()))?;
    let device = Device::Cpu;
    let mut sum: HashMap<String, Tensor> = HashMap::new();
    for (index, dir) in dirs.iter().enumerate() {
        let this_config = std::fs::read_to_string(dir.join(CONFIG_FILE))
            .with_context(|| format!("reading {}", dir.join(CONFIG_FILE).display()))?;
        let parse = |s: &str| serde_json::from_str::<serde_json::Value>(s);
        if parse(&this_config)? != parse(&config)? {
            bail!(
                "{} has another config than {}",
                dir.display(),
                first.display()
            );
        }
        let weights = dir.join(WEIGHTS_FILE);
        let tensors = candle_core::safetensors::load(&weights, &device)
            .with_context(|| format!("reading {}", weights.display()))?;
        if index > 0 && tensors.len() != sum.len() {
            bail!(
                "{}: {} tensors, the first model has {}",
                weights.display(),
                tensors.len(),
                sum.len()
            );
        }
        for (name, tensor) in tensors {
            // Summed in f64 so the order of the models barely changes the result.
            let tensor = tensor.to_dtype(DType::F64)?;
            let total = match (index, sum.remove(&name)) {
                (0, _) => tensor,
                (_, None) => {
                    bail!(
                        "{}: tensor {name} is not in the first model",
                        weights.display()
                    )
                }
                (_, Some(total)) => {
                    if total.shape() != tensor.shape() {
                        bail!(
                            "{}: tensor {name} is {:?}, in the first model {:?}",
                            weights.display(),
                            tensor.shape(),
                            total.shape()
                        );
                    }
                    (total + tensor)?
                }
            };
            sum.insert(name, total);
        }
    }
    let count = dirs.len() as f64;
    let mean: HashMap<String, Tensor> = sum
        .into_iter()
        .map(|(name, total)| Ok((name, (total / count)?.to_dtype(DType::F32)?)))
        .collect::<candle_core::Result<_>>()?;
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    std::fs::write(out.join(CONFIG_FILE), &config)?;
    candle_core::safetensors::save(&mean, out.join(WEIGHTS_FILE))?;
    // The result must load as a model of that config.
    Rig3r::load_dir(Path::new(&out), &device)
        .with_context(|| format!("loading the average back from {}", out.display()))?;
    println!(
        "averaged {} models ({} tensors) into {}",
        dirs.len(),
        mean.len(),
        out.display()
    );
    Ok(())
}
